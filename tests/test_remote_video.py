"""Video over the link: access units encoded once near the camera, forwarded byte for byte to the
headset, dropped (never queued) under congestion. Loopback only: Zenoh on tcp/127.0.0.1 port 0 with
multicast scouting off, the headset played by a socket of the test. Every wait is on a condition
(a chunk arrived, a frame decoded, a clock probe answered) with a generous timeout."""

from __future__ import annotations

import socket
import threading

import fakes
import numpy as np
import pytest

from xrtk.devices import synthetic
from xrtk.devices.video import protocol as P
from xrtk.devices.video.codec import EncoderConfig, H264Encoder, nal_types, rgb_to_i420
from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings, HeadsetStream
from xrtk.devices.video.loopback import StreamReceiver
from xrtk.devices.video.sources import SyntheticVideoSettings, SyntheticVideoSource
from xrtk.errors import ConfigError
from xrtk.interfaces import BuildContext
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.remote import video as rv
from xrtk.plugins.remote.clock import ClockProbe
from xrtk.plugins.remote.schema import Codec, Stamper
from xrtk.plugins.remote.session import ZenohSettings, close_session, listening_endpoints, open_session
from xrtk.registry import Registry
from xrtk.video import EncodedFrame, VideoHub

TIMEOUT_S = 10.0
W, H = 64, 48


def _units(n: int, idr_interval: int = 4) -> list[bytes]:
    """``n`` access units of a moving picture (an IDR every ``idr_interval``)."""
    enc = H264Encoder(EncoderConfig(W, H, 30, 500_000, idr_interval))
    out = []
    for i in range(n):
        img = np.zeros((H, W, 3), np.uint8)
        img[:, (i * 3) % W] = 255
        (au,) = enc.encode(rgb_to_i420(img), i * 33_000_000)
        out.append(au)
    return out


class _Asked:
    """Keyframe requests a stream made, by the seq of the access unit that could not be forwarded."""

    def __init__(self):
        self.seqs: list[int] = []
        self.cv = threading.Condition()

    def callback(self, seq: int):
        def ask():
            with self.cv:
                self.seqs.append(seq)
                self.cv.notify_all()

        return ask

    def wait(self, seq: int) -> None:
        with self.cv:
            assert self.cv.wait_for(lambda: seq in self.seqs, TIMEOUT_S), self.seqs


def _frame(au: bytes, seq: int, keyframe: bool, asked: _Asked | None = None) -> EncodedFrame:
    return EncodedFrame(au, 0, seq, keyframe, W, H, "cam", "mono", asked.callback(seq) if asked else None)


class _Headset:
    """The headset's decoder side: accepts the sink's video connection and collects the chunks."""

    def __init__(self):
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.chunks: list[bytes] = []
        self.cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        self.server.settimeout(TIMEOUT_S)
        try:
            conn, _ = self.server.accept()
        except OSError:
            return
        with conn:
            while True:
                try:
                    chunk = bytes(P.read_chunk(conn))
                except (OSError, P.ConnectionClosed, P.ProtocolError):
                    return
                with self.cv:
                    self.chunks.append(chunk)
                    self.cv.notify_all()

    def wait_chunks(self, n: int) -> list[bytes]:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.chunks) >= n, TIMEOUT_S), self.chunks
            return list(self.chunks)

    def close(self):
        self.server.close()


@pytest.fixture
def headset_stream():
    """A headset sink on loopback with one stream open to a test headset (camera ZED -> cam)."""
    sink = HeadsetSink(HeadsetSinkSettings(bind="127.0.0.1", port=0, cameras={"ZED": "cam"}))
    sink.connect()
    headset = _Headset()
    req = P.CameraRequest(W, H, 30, 1_000_000, headset.port, "ZED", "127.0.0.1")
    sink.handle_command(1, "test", P.OPEN_CAMERA, req.pack())
    (st,) = sink.streams
    try:
        yield sink, st, headset
    finally:
        sink.close()
        headset.close()


def _forward_in_turn(
    sink: HeadsetSink, headset: _Headset, asked: _Asked, frames: list[EncodedFrame], forwarded
):
    """Offer each frame once the stream has dealt with the previous one (forwarded: its chunk arrived;
    held back: it asked for a keyframe), so no frame replaces another in the stream's slot."""
    n = 0
    for f in frames:
        sink.put_encoded(f)
        if f.seq in forwarded:
            n += 1
            headset.wait_chunks(n)
        else:
            asked.wait(f.seq)


def test_access_units_are_forwarded_byte_identical_from_a_keyframe_on(headset_stream):
    sink, st, headset = headset_stream
    units = _units(8, idr_interval=4)  # keyframes: units 0 and 4
    asked = _Asked()
    frames = [_frame(units[i], i + 10, i % 4 == 0, asked) for i in range(1, 8)]  # the stream starts at unit 1
    _forward_in_turn(sink, headset, asked, frames, forwarded={14, 15, 16, 17})
    assert headset.wait_chunks(4) == units[4:8]
    assert asked.seqs == [11, 12, 13] and st.waiting_keyframe == 3
    assert st.health()["waiting_keyframe"] == 3


def test_after_a_lost_access_unit_the_stream_waits_for_the_next_keyframe(headset_stream):
    sink, st, headset = headset_stream
    units = _units(9, idr_interval=4)  # keyframes: units 0, 4, 8
    asked = _Asked()
    frames = [_frame(units[i], i, i % 4 == 0, asked) for i in (0, 1, 3, 4, 5, 6, 8)]  # 2 and 7 lost
    _forward_in_turn(sink, headset, asked, frames, forwarded={0, 1, 4, 5, 6, 8})
    assert headset.wait_chunks(6) == [units[i] for i in (0, 1, 4, 5, 6, 8)]
    assert asked.seqs == [3] and st.waiting_keyframe == 1


def test_the_stream_slot_drops_rather_than_queues():
    req = P.CameraRequest(W, H, 30, 1_000_000, 9, "ZED", "127.0.0.1")
    st = HeadsetStream(req, "cam", HeadsetSinkSettings(), 1)  # never started: nothing takes the slot
    units = _units(3)
    for i, au in enumerate(units):
        st.offer(_frame(au, i, i == 0))
    assert st.dropped_busy == 2 and st.frames_in == 3 and st.skipped_rate == 0  # no fps cap on forwarding
    item = st._take()
    assert item is not None and item[0].access_unit == units[2]


# --- the remote source alone ---------------------------------------------------------------------
def _offline_source() -> rv.RemoteVideoSource:
    src = rv.RemoteVideoSource(rv.RemoteVideoSourceSettings(key="robot", camera="cam"), BuildContext())
    src.probe = ClockProbe(None, "test/clock")  # never started: the sender's clock reads 5 us more than ours
    src.probe.add("robot-pc", 0, 5_000, 0)
    return src


def _unit_payload(st: Stamper, au: bytes, **change) -> bytes:
    fields = {
        "camera": "cam",
        "capture_mono_ns": 105_000,
        "sent_mono_ns": 106_000,
        "width": W,
        "height": H,
        "keyframe": rv.IDR_NAL in nal_types(au),
        "data": au,
    }
    return Codec(rv.VideoUnit).encode(st.stamp(rv.VideoUnit(**(fields | change))))


def test_the_source_keeps_only_the_newest_access_unit_and_counts_the_rest():
    src = _offline_source()
    st = Stamper("robot-pc")
    units = _units(5)
    for au in units:
        assert src.receive(_unit_payload(st, au), 200_000) is not None
    got = src.read(timeout=0)
    assert got is not None and got.access_unit == units[-1] and got.seq == 5
    assert got.capture_ns == 100_000  # the sender's 105_000 on our clock
    assert src.read(timeout=0) is None
    assert src.drops.get("superseded") == 4


def test_garbage_and_malformed_access_units_are_dropped_and_counted():
    src = _offline_source()
    st = Stamper("robot-pc")
    key, p = _units(2)
    bad = [
        b"garbage",
        _unit_payload(st, key, v=99),
        _unit_payload(st, b"\x01\x02\x03\x04"),  # no start code
        _unit_payload(st, p, keyframe=True),  # the flag lies
        _unit_payload(st, key, width=7),
        _unit_payload(st, key, layout="upside-down"),
    ]
    for payload in bad:
        assert src.receive(payload, 1) is None
    report = src.codec.report()["dropped"]
    assert report["malformed"] == 1 and report["version"] == 1 and report["invalid"] == 4
    assert src.read(timeout=0) is None
    first = _unit_payload(Stamper("robot-pc"), key)
    assert src.receive(first, 2) is not None  # the link still works
    assert src.receive(first, 3) is None  # the same seq again: stale
    assert src.drops.get("stale") == 1


# --- over Zenoh on loopback ----------------------------------------------------------------------
def _ctx(endpoint: str | None) -> BuildContext:
    """The build context of a pipeline whose zenoh: section connects to ``endpoint`` (None: no section)."""
    zenoh = f"zenoh: {{connect: [{endpoint}]}}\n" if endpoint else ""
    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(fakes, name="tests:fakes", distribution="tests", version="0")
    text = "xr: {type: synthetic}\nrobot: {type: fake-robot}\n" + zenoh
    return BuildContext(spec=load_pipeline(text=text, registry=reg))


@pytest.fixture
def robot_session():
    s = open_session(ZenohSettings(listen=["tcp/127.0.0.1:0"]))
    try:
        yield s, listening_endpoints(s)[0]
    finally:
        close_session(s)


def test_access_units_cross_the_link_byte_identical(robot_session):
    session, endpoint = robot_session
    cam = rv.CameraPublisher(
        session, rv.video_key(ZenohSettings(), "robot", "cam"), rv.RemoteVideoSinkSettings(key="robot")
    )
    src = rv.RemoteVideoSource(rv.RemoteVideoSourceSettings(key="robot", camera="cam"), _ctx(endpoint))
    units = _units(60)
    try:
        src.connect()
        assert src.probe is not None and src.probe.wait_synced(cam.sender, TIMEOUT_S)
        got = None
        for i, au in enumerate(units):  # until the subscriber matched: earlier units are lost by design
            cam.put_unit(au, i, W, H, "mono", "cam")
            got = src.read(timeout=0.05)
            if got is not None:
                break
        assert got is not None
        i = units.index(got.access_unit)
        for j in range(i + 1, min(i + 6, len(units))):
            cam.put_unit(units[j], j, W, H, "mono", "cam")
            nxt = src.read(timeout=TIMEOUT_S)
            assert nxt is not None and nxt.access_unit == units[j] and nxt.seq == got.seq + (j - i)
        assert src.health()["schema"]["dropped"] == dict.fromkeys(src.health()["schema"]["dropped"], 0)
    finally:
        src.close()
        cam.close()


def test_a_camera_on_the_robot_reaches_the_headset_encoded_once(robot_session):
    """Robot: synthetic camera -> hub -> remote sink (encodes). Operator: remote source -> hub ->
    headset sink (forwards) -> a receiver that decodes. The headset joins long after the stream's
    only scheduled IDR, so the first picture it decodes came from a keyframe it asked for."""
    session, endpoint = robot_session
    robot_hub, operator_hub = VideoHub(), VideoHub()
    camera = SyntheticVideoSource(SyntheticVideoSettings(width=128, height=64, fps=30, layout="mono"))
    robot_hub.add_source("cam", camera)
    sink = rv.RemoteVideoSink(
        rv.RemoteVideoSinkSettings(key="robot", idr_interval=3600, min_idr_gap_s=0.0), _ctx(None)
    )
    sink.attach(session)
    robot_hub.add_sink(sink)
    src = rv.RemoteVideoSource(rv.RemoteVideoSourceSettings(key="robot", camera="cam"), _ctx(endpoint))
    operator_hub.add_source("head", src)
    headset = HeadsetSink(
        HeadsetSinkSettings(bind="127.0.0.1", port=0, cameras={"ZED": "head"}),
        BuildContext(video=operator_hub),
    )
    operator_hub.add_sink(headset)
    decoded = threading.Event()
    receiver = StreamReceiver(read_codes=False, on_frame=lambda f, t: decoded.set())
    try:
        camera.connect()
        src.connect()
        headset.connect()
        robot_hub.start()
        operator_hub.start()
        with src._cv:  # the remote stream runs (its first IDR long gone) before the headset asks
            assert src._cv.wait_for(lambda: src.accepted >= 10, TIMEOUT_S)
        receiver.request("127.0.0.1", headset.port, width=128, height=64, fps=30, camera="ZED", sbs=False)
        assert decoded.wait(TIMEOUT_S), (headset.health(), src.health(), sink.health())
        (st,) = headset.streams
        h = st.health()
        assert h["frames_sent"] >= 1 and src.keyframe_requests >= 1
        assert sink.health()["cameras"]["cam"]["keyframes"] >= 2  # the first and the one asked for
        assert receiver.decode_errors == 0
    finally:
        receiver.close()
        operator_hub.stop()
        robot_hub.stop()
        headset.close()
        src.close()
        sink.close()
        camera.close()


def _registry() -> Registry:
    from xrtk.devices.video import headset

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(fakes, name="tests:fakes", distribution="tests", version="0")
    reg.register(rv, name="xrtk:remote-video", distribution="xrtk", version="test")
    reg.register(headset, name="xrtk:headset", distribution="xrtk", version="test")
    return reg


def test_an_operator_pipeline_names_the_remote_camera_for_its_headset():
    text = (
        "xr: {type: synthetic}\nrobot: {type: fake-robot}\n"
        "video:\n  sources: [{type: remote, name: head, key: robot, camera: cam}]\n"
        "  sinks: [{type: headset, bind: 127.0.0.1, port: 0, cameras: {ZED: head}}]\n"
        "zenoh: {connect: [tcp/127.0.0.1:7447]}\n"
    )
    pipe = build_pipeline(load_pipeline(text=text, registry=_registry()))
    (src,) = pipe.video_sources
    assert isinstance(src, rv.RemoteVideoSource) and src.key == "xrtk/robot/video/cam"
    with pytest.raises(ConfigError, match=r"<pipeline>:4:\d+ video\.sources\[0\]\.camera: field required"):
        load_pipeline(text=text.replace(", camera: cam", ""), registry=_registry())
    with pytest.raises(ConfigError, match=r"video\.sinks\[0\].*'a/b' is not a plain name"):
        load_pipeline(
            text="xr: {type: synthetic}\nrobot: {type: fake-robot}\nvideo: {sinks: [{type: remote, key: a/b}]}\n",
            registry=_registry(),
        )


class _Render:
    """A robot-side source that runs at the rate asked of it (AdjustableRate), recording the asks."""

    name = "cam"

    def __init__(self):
        self.asked: list[float | None] = []
        self.cv = threading.Condition()

    def request_fps(self, fps):
        with self.cv:
            self.asked.append(fps)
            self.cv.notify_all()
        return fps or 30.0

    def read(self, timeout=1.0):
        return None


def test_the_fps_a_headset_asks_reaches_the_render_on_the_robot_side(robot_session):
    session, endpoint = robot_session
    robot_hub = VideoHub()
    render = _Render()
    robot_hub.add_source("cam", render)  # type: ignore[arg-type]
    key = rv.video_key(ZenohSettings(), "robot", "cam")
    cam = rv.CameraPublisher(
        session, key, rv.RemoteVideoSinkSettings(key="robot"), camera="cam", hub=robot_hub
    )
    src = rv.RemoteVideoSource(rv.RemoteVideoSourceSettings(key="robot", camera="cam"), _ctx(endpoint))
    operator_hub = VideoHub()
    operator_hub.add_source("head", src)
    try:
        src.connect()
        with render.cv:
            for _ in range(200):  # until the request publisher matched (earlier requests are lost)
                assert operator_hub.request_fps("head", "a headset stream", 72.0) == 72.0
                if render.cv.wait_for(lambda: 72.0 in render.asked, 0.05):
                    break
            assert 72.0 in render.asked
            operator_hub.request_fps("head", "a headset stream", None)  # the stream ended
            assert render.cv.wait_for(lambda: render.asked[-1] is None, TIMEOUT_S)
        assert cam.summary()["rates_asked"] == {}
    finally:
        src.close()
        cam.close()


def test_xrtk_serve_publishes_the_cameras_of_its_pipeline(tmp_path, monkeypatch):
    """The serve pipeline's camera (a video source and the remote sink in its video: section) reaches a
    remote video source on the operator side: serve starts its VideoHub like xrtk run."""
    import remote_helpers

    text = (
        remote_helpers.serve_yaml()
        + "video:\n  sources: [{type: synthetic, name: head, width: 128, height: 64, fps: 30, layout: mono}]\n"
        + "  sinks: [{type: remote, key: arm}]\n"
    )
    monkeypatch.setattr(remote_helpers, "serve_yaml", lambda **kw: text)
    with remote_helpers.served(tmp_path) as server:
        src = rv.RemoteVideoSource(
            rv.RemoteVideoSourceSettings(key="arm", camera="head"), _ctx(remote_helpers.endpoint(server))
        )
        try:
            src.connect()
            got = src.read(timeout=TIMEOUT_S)
            assert got is not None and (got.width, got.height) == (128, 64)
            assert got.access_unit.startswith((b"\0\0\1", b"\0\0\0\1"))
        finally:
            src.close()
