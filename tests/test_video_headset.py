"""The headset sink end to end on loopback: a receiver plays the headset (OPEN_CAMERA, decode with PyAV).

Every bad input of the issue is sent to a live sink, and after each one the next OPEN_CAMERA must
still produce a decodable stream. Frames are small (320x180) so the whole file runs in seconds.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
import threading
import time

import pytest

from xrtk.devices.video import protocol as P
from xrtk.devices.video.codec import nal_types
from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings
from xrtk.devices.video.loopback import StreamReceiver
from xrtk.devices.video.pattern import PatternGenerator
from xrtk.devices.video.sources import PicoCameraSettings, PicoCameraSource
from xrtk.interfaces import VideoFrame
from xrtk.settings import from_dict

W, H = 320, 180


class Feeder:
    """Puts synthetic frames into a sink at ``fps`` from its own thread (what the VideoHub does)."""

    def __init__(self, sink, fps: float = 60.0, camera: str = "cam", width: int = W, height: int = H):
        self.sink, self.period, self.camera = sink, 1.0 / fps, camera
        self.gen = PatternGenerator(width, height)
        self.stop = threading.Event()
        self.seq = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.is_set():
            t = time.monotonic_ns()
            self.sink.put(VideoFrame(self.gen.frame(self.seq, t), t, self.seq, self.camera, "sbs"))
            self.seq += 1
            time.sleep(self.period)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2.0)


def wait_for(pred, timeout=5.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


def make_sink(**kw) -> HeadsetSink:
    base = {"bind": "127.0.0.1", "port": 0, "stall_timeout_s": 0.5, "connect_timeout_s": 1.0}
    base.update(kw)
    return HeadsetSink(from_dict(HeadsetSinkSettings, base))


@pytest.fixture
def sink():
    s = make_sink()
    s.connect()
    with Feeder(s):
        yield s
    s.close()


def receive(sink, n=10, **kw) -> StreamReceiver:
    """Open a stream with a fresh receiver and wait for ``n`` frames with a readable code."""
    rx = StreamReceiver()
    args = {"width": W, "height": H, "fps": 60, "bitrate": 300_000}
    args.update(kw)
    try:
        rx.request("127.0.0.1", sink.port, **args)
        wait_for(
            lambda: len(rx.records) >= n, what=lambda: f"{n} decoded frames ({rx.health()}, {sink.health()})"
        )
    except BaseException:
        rx.close()  # a failing test must not leave sockets for the interpreter's exit to report
        raise
    return rx


def control(sink) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", sink.port), timeout=2.0)
    return c


def request_for(rx: StreamReceiver, **kw) -> P.CameraRequest:
    args = {
        "width": W,
        "height": H,
        "fps": 60,
        "bitrate": 300_000,
        "port": rx.port,
        "camera": "ZED",
        "ip": "127.0.0.1",
    }
    args.update(kw)
    return P.CameraRequest(**args)


def listening_receiver(width=W) -> StreamReceiver:
    rx = StreamReceiver()
    rx.code_width = width // 2
    rx.start()
    return rx


def test_end_to_end_stream_decodes_with_pyav(sink):
    with receive(sink, n=30) as rx:
        recs = rx.snapshot()
        assert rx.decode_errors == 0 and rx.unreadable == 0
        # one access unit per chunk: every chunk decoded to exactly one picture
        assert rx.decoded == rx.chunks
        seqs = [r.seq for r in recs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert all(r.decoded_ns >= r.received_ns >= r.capture_ns for r in recs)
        # Annex-B, SPS and PPS in band before the first IDR
        assert rx.first_chunk.startswith(b"\x00\x00\x00\x01")
        types = nal_types(rx.first_chunk)
        assert types.index(7) < types.index(8) < types.index(5)
        stream = sink.streams[0]
        assert stream.health()["state"] == "streaming"
        assert stream.request.camera == "ZED" and stream.source == "cam"
        rx.close_camera()
        wait_for(lambda: not sink.streams, what="CLOSE_CAMERA to stop the stream")
        wait_for(rx.ended.is_set, what="the receiver to see the end")
    assert sink.ended[-1]["end_reason"] == "CLOSE_CAMERA"
    assert sink.counters["open"] == 1 and sink.counters["close"] == 1


def test_requested_size_is_honoured(sink):
    with receive(sink, width=640, height=360, n=5) as rx:
        assert rx.unreadable == 0  # the code is found again after scaling
        assert sink.streams[0].health()["size"] == "640x360"


def test_several_headsets_at_once(sink):
    with receive(sink, n=5) as a, receive(sink, width=256, height=144, n=5) as b:
        assert len(sink.streams) == 2
        na, nb = len(a.records), len(b.records)
        wait_for(
            lambda: len(a.records) > na + 5 and len(b.records) > nb + 5, what="both streams to keep going"
        )


def test_new_request_on_same_connection_restarts(sink):
    rx1, rx2 = listening_receiver(), listening_receiver(256)
    with control(sink) as c, rx1, rx2:
        c.sendall(P.open_camera(request_for(rx1)))
        wait_for(lambda: len(rx1.records) >= 3, what="first stream")
        c.sendall(P.open_camera(request_for(rx2, width=256, height=144)))
        wait_for(lambda: len(rx2.records) >= 3, what="second stream")
        wait_for(rx1.ended.is_set, what="first stream to be stopped")
        assert len(sink.streams) == 1 and sink.streams[0].target == ("127.0.0.1", rx2.port)
        assert any(e["end_reason"] == "replaced by a new OPEN_CAMERA" for e in sink.ended)


def test_new_request_for_same_target_from_another_connection_restarts(sink):
    rx = listening_receiver()
    with control(sink) as c1, control(sink) as c2, rx:
        c1.sendall(P.open_camera(request_for(rx)))
        wait_for(lambda: len(rx.records) >= 2, what="first stream")
        first = sink.streams[0]
        c2.sendall(P.open_camera(request_for(rx, bitrate=200_000)))
        wait_for(lambda: sink.streams and sink.streams[0] is not first, what="the replacement stream")
        assert not first.alive or first.end_reason


def bad_then_good(sink, caplog, payload: bytes, log_text: str, counter: str, same_connection: bool = True):
    """Send ``payload``; check the log line and counter; then a good OPEN_CAMERA must stream."""
    with caplog.at_level(logging.WARNING, logger="xrtk.video.headset"), contextlib.ExitStack() as stack:
        rx = stack.enter_context(listening_receiver())
        c = stack.enter_context(control(sink))
        c.sendall(payload)
        wait_for(lambda: sink.counters[counter] >= 1, what=f"counter {counter}")
        assert log_text in caplog.text  # the sink logs before it counts: no wait needed
        assert not sink.streams
        if not same_connection:
            assert c.recv(1) == b""  # the sink closed the broken connection
            c = stack.enter_context(control(sink))
        c.sendall(P.open_camera(request_for(rx)))
        wait_for(lambda: len(rx.records) >= 3, what="the next OPEN_CAMERA to stream")


def _req_bytes(**kw) -> bytes:
    return P.CameraRequest(
        **{
            "width": W,
            "height": H,
            "fps": 60,
            "bitrate": 300_000,
            "port": 1,
            "camera": "ZED",
            "ip": "127.0.0.1",
            **kw,
        }
    ).pack()


def test_wrong_magic(sink, caplog):
    bad_then_good(
        sink,
        caplog,
        P.encode_message("OPEN_CAMERA", b"\xbe\xef" + _req_bytes()[2:]),
        "magic is BE EF, expected CA FE",
        "bad_request",
    )


def test_wrong_version(sink, caplog):
    bad_then_good(
        sink,
        caplog,
        P.encode_message("OPEN_CAMERA", _req_bytes()[:2] + b"\x07" + _req_bytes()[3:]),
        "version is 7",
        "bad_request",
    )


def test_overlong_string_length_byte(sink, caplog):
    data = _req_bytes()[:31] + b"\xff" + b"ZED" + b"\x09127.0.0.1"
    bad_then_good(
        sink, caplog, P.encode_message("OPEN_CAMERA", data), "camera string says 255", "bad_request"
    )


def test_unknown_command(sink, caplog):
    bad_then_good(
        sink,
        caplog,
        P.encode_message("SELF_DESTRUCT", b"\x00"),
        "unknown command 'SELF_DESTRUCT'",
        "unknown_command",
    )


def test_camera_this_pc_does_not_have(sink, caplog):
    bad_then_good(
        sink,
        caplog,
        P.encode_message("OPEN_CAMERA", _req_bytes(camera="KINECT")),
        "camera 'KINECT', which this PC does not have (it offers: ZED, VR)",
        "unknown_camera",
    )


def test_unusable_request_values(sink, caplog):
    bad_then_good(
        sink,
        caplog,
        P.encode_message("OPEN_CAMERA", _req_bytes(width=321, fps=0, ip="nope")),
        "unusable width 321",
        "bad_request",
    )


def test_bad_inner_lengths_keep_the_connection(sink, caplog):
    body = struct.pack("<i", 11) + b"OPEN_CAMERA" + struct.pack("<i", 999) + b"xx"
    bad_then_good(sink, caplog, struct.pack(">I", len(body)) + body, "data length 999", "bad_message")


@pytest.mark.parametrize("length", [0, P.MAX_MESSAGE_BYTES + 1])
def test_bad_outer_length_closes_only_that_connection(sink, caplog, length):
    bad_then_good(
        sink, caplog, struct.pack(">I", length), "outer length", "bad_framing", same_connection=False
    )


def test_headset_unreachable(sink, caplog):
    # bound but not listening: connecting there is refused, and no other process can take the port meanwhile
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    with closed, caplog.at_level(logging.WARNING, logger="xrtk.video.headset"), control(sink) as c:
        c.sendall(
            P.open_camera(
                P.CameraRequest(
                    width=W, height=H, fps=60, bitrate=300_000, port=port, camera="ZED", ip="127.0.0.1"
                )
            )
        )
        wait_for(lambda: sink.ended, what="the stream to give up")
    assert "cannot connect to the headset" in sink.ended[-1]["end_reason"]
    with receive(sink, n=3):
        pass


def crash(rx: StreamReceiver) -> None:
    """The headset vanishes: its video socket is reset (RST), like a crashed app."""
    rx._video.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    rx.close()


def test_headset_vanishing_mid_stream(sink):
    with receive(sink, n=5) as rx:
        crash(rx)
        wait_for(lambda: not sink.streams, what="the sink to notice")
    assert "closed the video connection" in sink.ended[-1]["end_reason"]
    with receive(sink, n=5):
        pass


@pytest.mark.parametrize("how", ["CLOSE_CAMERA", "vanished"])
def test_a_stream_leaves_streams_together_with_its_ended_record(sink, monkeypatch, how):
    """Whoever sees a stream gone from ``streams`` finds its record in ``ended`` (the test above raced on it).

    Making the end record is held up on purpose: meanwhile the stream must still be listed.
    """
    from xrtk.devices.video.headset import HeadsetStream

    recording, release = threading.Event(), threading.Event()
    real_health = HeadsetStream.health

    def slow_health(self):
        if self.state == "ended" and not release.is_set():
            recording.set()
            release.wait(5.0)
        return real_health(self)

    monkeypatch.setattr(HeadsetStream, "health", slow_health)
    try:
        with receive(sink, n=3) as rx:
            rx.close_camera() if how == "CLOSE_CAMERA" else crash(rx)
            assert recording.wait(5.0)
            seen = (len(sink.streams), len(sink.ended))
    finally:
        release.set()
    assert seen == (1, 0)
    wait_for(lambda: not sink.streams, what="the stream to leave")
    assert len(sink.ended) == 1


def test_bad_input_is_logged_before_it_is_counted(sink):
    """A counter that moved means its warning line is already out (the outer-length test raced on it)."""
    probe_log: list[tuple[str, int]] = []

    class Probe(logging.Handler):
        def emit(self, record):
            probe_log.append((record.getMessage(), sum(sink.counters.values())))

    inputs = [
        (P.encode_message("SELF_DESTRUCT", b"\x00"), "unknown_command"),
        (P.encode_message("OPEN_CAMERA", b"\xbe\xef" + _req_bytes()[2:]), "bad_request"),
        (P.encode_message("OPEN_CAMERA", _req_bytes(camera="KINECT")), "unknown_camera"),
        (P.encode_message("OPEN_CAMERA", _req_bytes(width=321)), "bad_request"),
        (struct.pack(">I", 8) + struct.pack("<i", 99) + b"ABCD", "bad_message"),
        (struct.pack(">I", 0), "bad_framing"),
    ]
    logger = logging.getLogger("xrtk.video.headset")
    probe = Probe(logging.WARNING)
    logger.addHandler(probe)
    try:
        for i, (payload, counter) in enumerate(inputs):
            with control(sink) as c:
                c.sendall(payload)
                wait_for(lambda n=i: sum(sink.counters.values()) > n, what=f"counter {counter}")
            assert sink.counters[counter] >= 1
    finally:
        logger.removeHandler(probe)
    # each warning was emitted while the counters still showed only the inputs before it
    assert [n for _, n in probe_log] == list(range(len(inputs))), probe_log


def test_receiver_that_stops_reading_is_bounded_and_dropped():
    s = make_sink(send_buffer_bytes=16384, max_queued_bytes=4096, stall_timeout_s=0.4)
    s.connect()
    try:
        with (
            Feeder(s, fps=120, width=640, height=360) as feeder,
            StreamReceiver(recv_buffer_bytes=8192) as rx,
        ):
            rx.request("127.0.0.1", s.port, width=640, height=360, fps=120, bitrate=4_000_000)
            wait_for(lambda: len(rx.records) >= 3, what="stream start")
            stream = s.streams[0]
            rx.pause()
            wait_for(lambda: not s.streams, timeout=10.0, what="the stalled headset to be dropped")
            h = stream.health()
            assert "read nothing for 0.4 s" in h["end_reason"]
            assert h["dropped_backlog"] > 0  # frames were skipped before encoding, not queued
            # bounded: never more in the socket than its (kernel-doubled) send buffer, one frame pending
            assert h["queued_max"] <= 2 * 16384 + 4096
            assert h["frames_in"] - h["frames_sent"] - h["dropped_backlog"] - h["dropped_busy"] <= 1
            assert feeder.seq > h["frames_sent"]
            rx.close()
            with receive(s, n=3):  # and the next OPEN_CAMERA works
                pass
    finally:
        s.close()


def test_max_streams(caplog):
    s = make_sink(max_streams=1)
    s.connect()
    try:
        with Feeder(s), receive(s, n=2):
            rx = listening_receiver()
            with caplog.at_level(logging.WARNING, logger="xrtk.video.headset"), control(s) as c, rx:
                c.sendall(P.open_camera(request_for(rx)))
                wait_for(lambda: s.counters["refused_full"] == 1, what="refusal")
            assert "already 1 streams" in caplog.text
    finally:
        s.close()


def test_camera_mapping_routes_sources():
    s = make_sink(cameras={"ZED": "left_cam", "VR": "other"})
    s.connect()
    try:
        with Feeder(s, camera="left_cam"), Feeder(s, camera="noise"), receive(s, n=10) as rx:
            assert s.streams[0].source == "left_cam"
            assert rx.unreadable == 0
    finally:
        s.close()


def test_close_while_streaming_is_clean():
    s = make_sink()
    s.connect()
    with Feeder(s), receive(s, n=3) as rx:
        s.close()
        wait_for(rx.ended.is_set, what="the receiver to see the sink go")
        assert not s.streams and s.ended[-1]["end_reason"] == "sink closed"
    s.close()  # twice is fine
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", s.port), timeout=0.5).close()


def test_settings_validation():
    from xrtk.errors import ConfigError

    with pytest.raises(ConfigError, match="cameras"):
        from_dict(HeadsetSinkSettings, {"cameras": {"": "x"}})
    with pytest.raises(ConfigError, match="port"):
        from_dict(HeadsetSinkSettings, {"port": 70000})
    d = HeadsetSinkSettings()
    assert (d.bind, d.port) == ("0.0.0.0", 13579)  # what the headset app connects to


def test_pico_camera_source_against_the_sink():
    """The pico-camera source asks for camera VR and decodes; our own sink plays the robot's PICO."""
    s = make_sink(cameras={"VR": ""})
    s.connect()
    try:
        with Feeder(s):
            src = PicoCameraSource(
                from_dict(
                    PicoCameraSettings,
                    {
                        "host": "127.0.0.1",
                        "control_port": s.port,
                        "listen_host": "127.0.0.1",
                        "listen_port": 0,
                        "width": W,
                        "height": H,
                        "bitrate": 300_000,
                    },
                )
            )
            src.name = "pico"
            src.connect()
            try:
                frames = [f for f in (src.read(timeout=2.0) for _ in range(5)) if f is not None]
                assert frames and frames[-1].image.shape == (H, W, 3) and frames[-1].layout == "sbs"
                assert s.streams[0].request.camera == "VR" and s.streams[0].request.ip == "127.0.0.1"
            finally:
                src.close()
            wait_for(lambda: not s.streams, what="CLOSE_CAMERA from the source")
    finally:
        s.close()


def test_pico_camera_source_needs_a_host():
    with pytest.raises(ValueError, match="host"):
        PicoCameraSource(PicoCameraSettings())


def test_frame_rate_cap_thins_a_faster_source_and_passes_jitter():
    """limit_fps: a 60 fps source for a 30 fps request is halved; a jittery 60 fps source passes whole."""
    import numpy as np

    from xrtk.devices.video.headset import HeadsetStream

    img = np.zeros((H, W, 3), np.uint8)

    def accepted(fps: int, gaps_ms: list[float]) -> int:
        st = HeadsetStream(request_for(_FakeRx(), fps=fps), "cam", HeadsetSinkSettings(), 0)
        t = 1_000_000_000
        for gap in gaps_ms:
            t += int(gap * 1e6)
            st.offer(VideoFrame(img, t, 0, "cam"))
            st._pending = None  # as if the encoder took it at once
        return st.frames_in

    steady = [1000 / 60] * 120
    assert 58 <= accepted(30, steady) <= 62
    assert accepted(60, steady) == 120
    jitter = [1000 / 60 + (6 if i % 2 else -6) for i in range(120)]
    assert accepted(60, jitter) == 120
    assert accepted(120, steady) == 120  # never adds frames


class _FakeRx:
    port = 9
