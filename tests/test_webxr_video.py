"""The ``webxr`` video sink over its WebSocket, with a Python client playing the page.

The page server runs on 127.0.0.1 with an ephemeral port and plain HTTP; frames are small (320x180)
and come from a feeder thread, as the VideoHub hands them. Waiting is on conditions, never on sleeps.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from xrtk.devices.video.codec import H264Decoder, nal_types
from xrtk.devices.webxr.server import WebXRServer, WebXRServerSettings
from xrtk.devices.webxr.video import HEADER, PATH, WebXRVideoSettings, WebXRVideoSink, unpack_header
from xrtk.interfaces import BuildContext, VideoFrame
from xrtk.settings import from_dict

W, H = 320, 180


def wait_for(pred, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")
        time.sleep(0.01)


class Feeder:
    """Puts frames made by ``make(seq)`` into ``sink`` at ``fps`` from its own thread."""

    def __init__(self, sink, make, fps=60.0, camera="cam", layout="sbs"):
        self.sink, self.make, self.period = sink, make, 1.0 / fps
        self.camera, self.layout = camera, layout
        self.stop = threading.Event()
        self.seq = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.is_set():
            t = time.monotonic_ns()
            self.sink.put(VideoFrame(self.make(self.seq), t, self.seq, self.camera, self.layout))
            self.seq += 1
            self.stop.wait(self.period)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2.0)


def noise(seq: int) -> np.ndarray:
    """A picture that changes every frame (x264 never gets an all-skip frame)."""
    return np.random.default_rng(seq).integers(0, 255, (H, W, 3), dtype=np.uint8)


def red_blue(seq: int, w: int = W, h: int = H) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2, 0] = 230  # left eye red
    img[:, w // 2 :, 2] = 230  # right eye blue
    img[(seq % h), :, 1] = 128  # a moving line
    return img


@contextlib.contextmanager
def running_sink(ctx: BuildContext | None = None, **settings):
    srv = WebXRServer.acquire(WebXRServerSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False))
    base = {"width": W, "height": H, "stall_timeout_s": 1.0}
    base.update(settings)
    sink = WebXRVideoSink(from_dict(WebXRVideoSettings, base), ctx)
    sink.name = "webxr"
    try:
        sink.connect()
        yield srv, sink
    finally:
        sink.close()
        srv.release()


def page_url(srv, **query) -> str:
    extra = "".join(f"&{k}={v}" for k, v in query.items())
    return f"ws://127.0.0.1:{srv.port}{PATH}?token={srv.token}{extra}"


class Page:
    """A page's /ws/video in Python: hello, then binary frames and text messages apart."""

    def __init__(self, srv, hello=None, **query):
        self.ws = connect(page_url(srv, **query), max_size=None, open_timeout=20)
        self.ws.send(json.dumps({"type": "hello", "codec": "h264", **(hello or {})}))
        self.hello = self.text(lambda m: m["type"] in ("hello", "refused"))

    def recv(self, timeout=20.0):
        return self.ws.recv(timeout=timeout)

    def text(self, pred, timeout=20.0):
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str) and pred(json.loads(msg)):
                return json.loads(msg)

    def frame(self, timeout=20.0) -> tuple[dict, bytes]:
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(0.1, deadline - time.monotonic()))
            if isinstance(msg, bytes):
                return unpack_header(msg), msg[HEADER.size :]

    def send(self, obj) -> None:
        self.ws.send(obj if isinstance(obj, (str, bytes)) else json.dumps(obj))

    def close(self) -> None:
        self.ws.close()


def test_page_gets_the_headset_stream_with_its_header():
    with running_sink() as (srv, sink), Feeder(sink, noise):
        page = Page(srv)
        try:
            assert page.hello["codec"] == "h264" and page.hello["codec_string"] == "avc1.42E01F"
            assert (page.hello["width"], page.hello["height"]) == (W, H)
            dec = H264Decoder()
            first, au = page.frame()
            assert first["keyframe"] and not first["jpeg"] and first["sbs"]
            assert nal_types(au)[:2] == [7, 8]  # SPS, PPS in band before the IDR: Annex-B, no description
            seqs, decoded = [first["seq"]], len(dec.decode(au))
            for _ in range(20):
                hdr, au = page.frame()
                seqs.append(hdr["seq"])
                decoded += len(dec.decode(au))
                assert (hdr["width"], hdr["height"], hdr["camera"]) == (W, H, 0)
                assert abs(hdr["send_us"] - time.time_ns() // 1000) < 60e6  # epoch us
            assert seqs == list(range(seqs[0], seqs[0] + 21))
            assert decoded == 21 and dec.errors == 0
        finally:
            page.close()


def test_keyframe_on_request_and_on_join():
    with running_sink(idr_interval=3600) as (srv, sink), Feeder(sink, noise):
        page = Page(srv)
        try:
            assert page.frame()[0]["keyframe"]
            for _ in range(3):
                assert not page.frame()[0]["keyframe"]
            page.send({"type": "keyframe"})
            for _ in range(120):  # with an IDR interval of 3600 only the request makes one
                if page.frame()[0]["keyframe"]:
                    break
            else:
                raise AssertionError("no keyframe within 120 frames of the request")
            second = Page(srv)  # a page joining mid-stream starts with a keyframe of its own
            try:
                assert second.frame()[0]["keyframe"]
            finally:
                second.close()
            assert sink.counters["keyframe_requests"] == 1
        finally:
            page.close()


def test_reports_become_latency_in_health():
    with running_sink() as (srv, sink), Feeder(sink, noise):
        page = Page(srv)
        try:
            ping = page.text(lambda m: m["type"] == "ping")
            page.send({"type": "pong", "sent": ping["sent"], "page": time.time_ns() / 1000})
            frames = []
            for _ in range(10):
                hdr, _ = page.frame()
                t = hdr["send_us"]
                frames.append([hdr["seq"], t + 1000, t + 3000, t + 10_000])  # 1 ms, +2 ms, +7 ms
            frames.append([frames[-1][0], frames[-1][1], None, None])  # received, never decoded
            frames.append(["x", 1, 2, 3])  # malformed: counted
            frames.append([frames[0][0], float("inf"), None, None])
            page.send({"type": "report", "frames": frames})
            st = sink.streams[0]
            wait_for(lambda: st.page_counts["received"] >= 11, what=lambda: st.page_counts)
            h = sink.health()["streams"][0]
            assert h["page"]["decoded"] == 10 and h["page"]["drawn"] == 10
            assert h["page"]["not_decoded"] == 1 and h["page"]["bad_report"] == 2
            lat = h["latency_us"]
            assert lat["send_to_decoded"]["count"] == 10
            assert lat["send_to_decoded"]["p50_us"] == pytest.approx(3000, rel=0.05)
            assert lat["send_to_drawn"]["p50_us"] == pytest.approx(10_000, rel=0.05)
            stages = h["stages_us"]
            assert list(stages)[-3:] == ["deliver", "decode", "draw"]  # after capture ... send
            assert stages["decode"]["p50_us"] == pytest.approx(2000, rel=0.05)
            assert h["clock"]["same"] is True and h["clock"]["rtt_us"] is not None
        finally:
            page.close()


def test_a_page_elsewhere_is_moved_by_the_ping_offset():
    from xrtk.devices.webxr.video import PageStream

    st = PageStream(None, ("192.0.2.7", 5000), "cam", 0, "h264", 60, from_dict(WebXRVideoSettings, {}))
    st.pong(1_000_000, 1_000_500 + 250_000, 1_001_000)  # rtt 1 ms, page clock 250 ms ahead
    st.pong(2_000_000, 2_002_500 + 250_000, 2_005_000)  # slower exchange: not the one used
    assert st.clock() == (250_000.0, 1000)
    st._sent[0] = (time.monotonic_ns(), 5_000_000)
    st.report([[0, 5_001_000 + 250_000, 5_004_000 + 250_000, None]])
    assert st.latency["send_to_decoded"].summary_us()["p50_us"] == pytest.approx(4000, rel=0.05)


def test_fps_requests_reach_the_source():
    from xrtk.video import VideoHub

    class RateSource:
        name, fps = "cam", 30.0

        def __init__(self):
            self.asked = []

        def request_fps(self, fps):
            self.asked.append(fps)
            return fps or 30.0

        def read(self, timeout=1.0):
            return None

    hub = VideoHub()
    src = RateSource()
    hub.add_source("cam", src)
    with running_sink(BuildContext(video=hub), cameras=["cam"], fps=60) as (srv, sink), Feeder(sink, noise):
        page = Page(srv, hello={"fps": 45})
        try:
            assert page.hello["fps"] == 45 and page.hello["cameras"] == ["cam"]
            wait_for(lambda: src.asked[-1:] == [45.0], what=lambda: src.asked)
            page.send({"type": "fps", "fps": 50})
            wait_for(lambda: src.asked[-1:] == [50.0], what=lambda: src.asked)
            page.send({"type": "fps", "fps": 500})  # above the sink's fps: refused
            wait_for(lambda: sink.counters["bad_message"] == 1, what=lambda: sink.counters)
        finally:
            page.close()
        wait_for(lambda: src.asked[-1:] == [None], what=lambda: src.asked)  # withdrawn when the page goes


def test_bad_messages_are_dropped_and_counted_and_the_stream_goes_on():
    with running_sink() as (srv, sink), Feeder(sink, noise):
        page = Page(srv)
        try:
            page.frame()
            for bad in (b"\x00binary", "not json", "[1, 2]", json.dumps({"type": "nonsense"}), "x" * 20_000):
                page.send(bad)
            page.send({"type": "report", "frames": "no list"})
            wait_for(lambda: sink.counters["bad_message"] >= 6, what=lambda: sink.counters)
            n = sink.streams[0].frames_sent
            wait_for(lambda: sink.streams[0].frames_sent > n + 5, what="more frames after the bad input")
        finally:
            page.close()
        no_hello = connect(page_url(srv), open_timeout=20)
        no_hello.send("{}")  # no hello first
        with pytest.raises(Exception):  # noqa: B017 - the sink closes the socket
            while True:
                no_hello.recv(timeout=20)
        assert sink.counters["bad_hello"] == 1


def test_a_page_that_stops_reading_skips_frames_then_is_dropped():
    big = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)

    def heavy(seq):
        return np.roll(big, seq * 7, axis=1)  # noise at a high bitrate: ~40 kB a frame

    with running_sink(bitrate=20_000_000, max_queued_bytes=65536, stall_timeout_s=1.0) as (srv, sink):
        with Feeder(sink, heavy):
            page = Page(srv)  # ... and never reads again
            try:
                st = sink.streams[0]
                wait_for(lambda: st.dropped_backlog > 0, what=lambda: st.health())
                wait_for(lambda: not sink.streams, what="the stalled page to be dropped")
                record = sink.ended[-1]
                assert "read nothing" in record["end_reason"]
                # never more queued than the bound plus the frames in flight when it was crossed
                assert record["queued_max"] < 65536 + 8 * 60_000
            finally:
                page.close()


def test_max_pages_refused():
    with running_sink(max_pages=1) as (srv, sink), Feeder(sink, noise):
        first = Page(srv)
        try:
            first.frame()
            second = Page(srv)
            assert second.hello["type"] == "refused"
            second.close()
            assert sink.counters["refused_full"] == 1
        finally:
            first.close()


def test_jpeg_for_a_page_without_h264():
    import cv2

    with running_sink() as (srv, sink), Feeder(sink, red_blue):
        page = Page(srv, hello={"codec": "jpeg"})
        try:
            assert page.hello["codec"] == "jpeg"
            hdr, data = page.frame()
            assert hdr["jpeg"] and hdr["keyframe"]
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (H, W, 3)
            assert (
                img[H // 2, W // 4, 2] > 180 and img[H // 2, 3 * W // 4, 0] > 180
            )  # BGR: red left, blue right
        finally:
            page.close()


def test_a_sink_without_a_page_server_says_what_to_use():
    from xrtk.errors import DeviceError

    sink = WebXRVideoSink(from_dict(WebXRVideoSettings, {}))
    with pytest.raises(DeviceError, match=r"xr: \{type: webxr\}"):
        sink.connect()


def test_a_page_whose_decoder_lags_gets_fewer_frames_not_older_ones():
    with running_sink(max_decoding=3) as (srv, sink), Feeder(sink, noise):
        page = Page(srv)
        try:
            first, _ = page.frame()
            page.send({"type": "decoded", "seq": first["seq"]})  # then the decoder "hangs"
            st = sink.streams[0]
            wait_for(lambda: st.dropped_behind > 10, what=lambda: st.health())
            assert st.frames_sent <= first["seq"] + 1 + 3 + 1  # at most max_decoding ahead (+ one encoding)
            last = first
            while True:  # what was sent before the limit, then nothing until the page catches up
                try:
                    last = page.frame(timeout=0.5)[0]
                except TimeoutError:
                    break
            assert last["seq"] <= first["seq"] + 4
            page.send({"type": "decoded", "seq": last["seq"]})  # caught up: frames flow again
            assert page.frame()[0]["seq"] == last["seq"] + 1  # the next frame: the stream is unbroken
        finally:
            page.close()
