"""Video over the link: a camera on the robot PC reaches the headset on the operator PC, encoded once.

Robot side (the ``xrtk serve`` pipeline): video sink ``remote`` (``video: sinks: [{type: remote,
key: NAME}]``) encodes each of its sources' frames once, near the camera (the H.264 encoder the
headset sink uses: Annex-B, SPS/PPS in every IDR, no B-frames, zerolatency), and puts every access
unit on ``PREFIX/NAME/video/CAMERA`` (CAMERA = the video source's name). Operator side: video source
``remote`` (``video: sources: [{type: remote, key: NAME, camera: CAMERA}]``) yields those access
units as :class:`xrtk.video.EncodedFrame`; the headset sink forwards them byte for byte
(``devices/video/headset.py``), never decoding or re-encoding them.

**Drop, never queue.** Every hop keeps the newest item only: the sink's encoder thread takes the
newest image (older ones are skipped before encoding: ``skipped_busy``; the stream stays valid);
Zenoh puts with congestion control DROP and low priority (commands on the same link go first); the
source keeps one access unit (a newer one replaces it: ``superseded``); the headset stream keeps
one. An access unit lost anywhere leaves a gap in ``seq`` (the envelope's, +1 per unit of a
stream): the headset stream then waits for the next keyframe and asks for one
(on ``PREFIX/NAME/video/CAMERA/request``; the encoder honours at most one per ``min_idr_gap_s``).
The fps the headsets ask for travels the same way: the operator side's source is
:class:`~xrtk.capabilities.AdjustableRate`, and the robot side passes the highest rate its viewers
ask on to its own hub (``VideoHub.request_fps``: a MuJoCo render runs at it).

**Capture time** travels on the sender's clock and is put on the receiver's by the link clock
(:mod:`xrtk.plugins.remote.clock`, probes on ``.../CAMERA/clock``): the headset stream's ``capture``
stage is capture -> forward, link included. Nobody watching costs nothing: the sink encodes only
while a subscriber matches its key.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from xrtk.devices.video import protocol as P
from xrtk.devices.video.codec import EncoderConfig, H264Encoder, nal_types, rgb_to_i420
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSink, VideoSource
from xrtk.plausibility import KindCounter
from xrtk.plugins.remote import session as zs
from xrtk.plugins.remote.clock import ClockServer, LinkReceiver, SenderFollower
from xrtk.plugins.remote.schema import Codec, Message, Stamper
from xrtk.settings import setting
from xrtk.stats import LatencyHistogram
from xrtk.video import EncodedFrame, VideoHub

log = logging.getLogger("xrtk.remote.video")

Clock = Callable[[], int]
IDR_NAL = 5
MAX_SIZE = 8192


class VideoUnit(Message, tag="video-au"):
    """One H.264 Annex-B access unit of one camera (robot -> operator). The envelope's ``seq`` counts
    the stream's units (+1 each); ``capture_mono_ns`` / ``sent_mono_ns`` are the sender's clock."""

    camera: str
    capture_mono_ns: int
    sent_mono_ns: int
    width: int
    height: int
    keyframe: bool
    data: bytes
    layout: str = "mono"

    def check(self) -> None:
        if not (16 <= self.width <= MAX_SIZE and 16 <= self.height <= MAX_SIZE):
            raise ValueError(f"size {self.width}x{self.height} outside 16..{MAX_SIZE}")
        if self.layout not in ("mono", "sbs"):
            raise ValueError(f"layout {self.layout!r} (mono or sbs)")
        if not 0 < len(self.data) <= P.MAX_CHUNK_BYTES:
            raise ValueError(f"access unit of {len(self.data)} bytes outside 1..{P.MAX_CHUNK_BYTES}")
        if not self.data.startswith((b"\0\0\1", b"\0\0\0\1")):
            raise ValueError("access unit is not H.264 Annex-B (no start code)")
        if self.keyframe != (IDR_NAL in nal_types(self.data[:4096])):
            raise ValueError(f"keyframe flag {self.keyframe} does not match the NAL units")


class KeyframeRequest(Message, tag="video-idr"):
    """Operator -> robot: send an IDR soon (a new viewer, or access units were lost)."""


class RateRequest(Message, tag="video-rate"):
    """Operator -> robot: the frame rate this viewer's headsets ask for (0: none asks any more)."""

    fps: float

    def check(self) -> None:
        if not 0.0 <= self.fps <= 1000.0:
            raise ValueError(f"fps {self.fps} outside 0..1000")


def video_key(settings: zs.ZenohSettings, name: str, camera: str) -> str:
    """``PREFIX/NAME/video/CAMERA`` (clock probes on ``.../clock``, keyframe and rate requests on ``.../request``)."""
    if not camera or any(c in camera for c in "*$?#/"):
        raise ValueError(f"camera: {camera!r} is not a plain name (no '/', no wildcards)")
    return zs.key(settings, name, "video", camera)


# --- the robot side ------------------------------------------------------------------------------
@dataclass
class RemoteVideoSinkSettings:
    """Publishes this pipeline's cameras over the ``zenoh:`` link, encoded once, for ``remote`` video sources."""

    key: str = setting(doc="the NAME the cameras are published under (PREFIX/NAME/video/SOURCE)")
    width: int = setting(0, "encoded width (0: the source's; even)", min=0, max=MAX_SIZE)
    height: int = setting(0, "encoded height (0: the source's; even)", min=0, max=MAX_SIZE)
    fps: float = setting(
        0.0, "encode at most this many frames per second (0: every frame)", min=0.0, max=240.0
    )
    bitrate: int = setting(8_000_000, "bit/s", min=10_000, max=500_000_000)
    idr_interval: int = setting(60, "frames between IDR frames (SPS/PPS repeat there)", min=1, max=3600)
    min_idr_gap_s: float = setting(
        0.2, "keyframe requests from viewers are honoured at most this often", min=0.0, max=10.0
    )
    encoder_threads: int = setting(1, "x264 sliced threads per camera", min=1, max=8)
    qp_max: int = setting(45, "highest quantiser (see the headset sink)", min=10, max=51)

    def __post_init__(self) -> None:
        if not self.key or any(c in self.key for c in "*$?#/"):
            raise ValueError(f"key: {self.key!r} is not a plain name (no '/', no wildcards)")
        if self.width % 2 or self.height % 2 or bool(self.width) != bool(self.height):
            raise ValueError(f"width/height {self.width}x{self.height}: both 0, or both even")


class CameraPublisher:
    """One camera: the encoder thread (newest image only), the Zenoh publisher, the clock answers and
    the viewers' keyframe and rate requests. ``offer`` never blocks."""

    def __init__(
        self,
        session: Any,
        key: str,
        settings: RemoteVideoSinkSettings,
        clock: Clock = time.monotonic_ns,
        camera: str = "",
        hub: VideoHub | None = None,
    ):
        """``camera`` is the video source's name in ``hub`` (this pipeline's), to which the viewers'
        rate requests are passed on."""
        import zenoh

        self.key = key
        self.camera = camera
        self.settings = settings
        self._clock = clock
        self._stamper = Stamper()
        self._codec = Codec(VideoUnit, KeyframeRequest, RateRequest, name=key)
        self._pub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_LOW,
            express=True,
        )
        self._clock_server = ClockServer(session, f"{key}/clock", self._stamper, clock)
        self._requests = session.declare_subscriber(f"{key}/request", self._on_request)
        self._hub = hub
        self._rates: dict[str, float] = {}  # viewer -> fps asked
        self._encoder: H264Encoder | None = None
        self._cv = threading.Condition()
        self._pending: VideoFrame | None = None
        self._stop = False
        self._idr_asked = False
        self._last_idr_ns = 0
        self._last_accept_ns = 0
        self._was_matching = False
        self.offered = 0
        self.skipped_busy = 0
        self.skipped_rate = 0
        self.unwatched = 0
        self.units = 0
        self.keyframes = 0
        self.bytes = 0
        self.failed = 0
        self.idr_requests = 0
        self.rate_requests = 0
        self.encode = LatencyHistogram()
        self.put_cost = LatencyHistogram()
        self._thread = threading.Thread(target=self._run, name=f"xrtk-video-pub-{key}", daemon=True)
        self._thread.start()

    @property
    def sender(self) -> str:
        return self._stamper.sender

    def offer(self, frame: VideoFrame) -> None:
        fps = self.settings.fps
        if fps and self._last_accept_ns and frame.capture_ns - self._last_accept_ns < 0.9e9 / fps:
            self.skipped_rate += 1  # less than 1/fps (10 % jitter tolerated) after the last one taken
            return
        self._last_accept_ns = frame.capture_ns
        with self._cv:
            if self._pending is not None:
                self.skipped_busy += 1
            self._pending = frame
            self.offered += 1
            self._cv.notify()

    def _on_request(self, sample: Any) -> None:
        msg = self._codec.decode(sample.payload.to_bytes())
        if isinstance(msg, KeyframeRequest):
            self.idr_requests += 1
            self._idr_asked = True
        elif isinstance(msg, RateRequest):
            self.rate_requests += 1
            if msg.fps:
                self._rates[msg.sender] = msg.fps
            else:
                self._rates.pop(msg.sender, None)
            if self._hub is not None:  # a render on this side follows the highest rate asked (AdjustableRate)
                self._hub.request_fps(self.camera, self, max(self._rates.values()) if self._rates else None)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                frame, self._pending = self._pending, None
            try:
                self.publish(frame)
            except Exception as exc:  # noqa: BLE001 - a camera's stream failing must not stop the robot
                self.failed += 1
                if self.failed == 1:
                    log.error("video %s: %s (further failures only counted)", self.key, exc)

    def publish(self, frame: VideoFrame) -> None:
        """Encode one image and put its access unit(s) now (on the caller's thread)."""
        matching = bool(self._pub.matching_status.matching)
        if not matching:
            self.unwatched += 1
            self._was_matching = False
            return
        if not self._was_matching:  # a new viewer: it needs an IDR to start decoding
            self._was_matching = self._idr_asked = True
        enc = self._encoder_for(frame)
        now = self._clock()
        if self._idr_asked and now - self._last_idr_ns >= self.settings.min_idr_gap_s * 1e9:
            enc.request_idr()
            self._idr_asked = False
            self._last_idr_ns = now
        t0 = self._clock()
        units = enc.encode(rgb_to_i420(frame.image, enc.config.width, enc.config.height), frame.capture_ns)
        t1 = self._clock()
        self.encode.add(t1 - t0)
        for au in units:
            self.put_unit(
                au, frame.capture_ns, enc.config.width, enc.config.height, frame.layout, frame.camera
            )
        self.put_cost.add(self._clock() - t1)

    def put_unit(self, au: bytes, capture_ns: int, width: int, height: int, layout: str, camera: str) -> None:
        """Put one access unit as it is (the next ``seq`` of this stream)."""
        key = IDR_NAL in nal_types(au[:4096])
        msg = VideoUnit(
            camera=camera,
            capture_mono_ns=capture_ns,
            sent_mono_ns=self._clock(),
            width=width,
            height=height,
            keyframe=key,
            data=au,
            layout=layout,
        )
        self._pub.put(self._codec.encode(self._stamper.stamp(msg)))
        self.units += 1
        self.keyframes += key
        self.bytes += len(au)

    def _encoder_for(self, frame: VideoFrame) -> H264Encoder:
        s = self.settings
        h, w = frame.image.shape[:2]
        width, height = (s.width, s.height) if s.width else (w - w % 2, h - h % 2)
        enc = self._encoder
        if enc is None or (enc.config.width, enc.config.height) != (width, height):
            fps = round(s.fps) if s.fps else 30
            enc = self._encoder = H264Encoder(
                EncoderConfig(
                    width,
                    height,
                    max(1, fps),
                    s.bitrate,
                    s.idr_interval,
                    threads=s.encoder_threads,
                    qp_max=s.qp_max,
                )
            )
            self._last_idr_ns = self._clock()  # its first frame is an IDR
        return enc

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=3.0)
        zs.undeclare_all([self._requests, self._pub, self._clock_server])
        if self._hub is not None and self._rates:
            self._hub.request_fps(self.camera, self, None)

    def summary(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "offered": self.offered,
            "units": self.units,
            "keyframes": self.keyframes,
            "bytes": self.bytes,
            "skipped_busy": self.skipped_busy,
            "skipped_rate": self.skipped_rate,
            "unwatched": self.unwatched,
            "idr_requests": self.idr_requests,
            "rate_requests": self.rate_requests,
            "rates_asked": dict(self._rates),
            "failed": self.failed,
            "encode_us": self.encode.summary_us(),
            "put_us": self.put_cost.summary_us(),
        }


class RemoteVideoSink(VideoSink):
    """Video sink ``remote``: each source it receives becomes one :class:`CameraPublisher`."""

    def __init__(
        self,
        settings: RemoteVideoSinkSettings,
        ctx: BuildContext | None = None,
        clock: Clock = time.monotonic_ns,
    ):
        self.settings = settings
        self._ctx = ctx
        self._clock = clock
        self._zenoh = zs.zenoh_settings(ctx)
        self._session: Any = None  # the session published on
        self._owned: Any = None  # the shared session this sink holds (released on close)
        self._cameras: dict[str, CameraPublisher] = {}
        self._lock = threading.Lock()

    def connect(self) -> None:
        self._session = self._owned = zs.shared_session(self._zenoh, zs.base_dir(self._ctx))
        log.info(
            "remote video sink: cameras under %s (%s)",
            zs.key(self._zenoh, self.settings.key, "video"),
            self._zenoh.endpoints(),
        )

    def attach(self, session: Any) -> None:
        """Publish on ``session`` (which the caller keeps open) instead of one of its own."""
        self._session = session

    def camera(self, name: str) -> CameraPublisher:
        """The publisher of camera ``name`` (made at its first frame)."""
        with self._lock:
            cam = self._cameras.get(name)
            if cam is None:
                key = video_key(self._zenoh, self.settings.key, name)
                hub = self._ctx.video if self._ctx is not None else None
                cam = CameraPublisher(self._session, key, self.settings, self._clock, name, hub)
                self._cameras[name] = cam
                log.info("remote video sink: publishing camera %s on %s", name, key)
            return cam

    def put(self, frame: VideoFrame) -> None:
        if self._session is not None:
            self.camera(frame.camera).offer(frame)

    def close(self) -> None:
        with self._lock:
            cams, self._cameras = list(self._cameras.values()), {}
        for cam in cams:
            cam.close()
        self._session = None
        owned, self._owned = self._owned, None
        zs.release_session(owned)

    def health(self) -> dict[str, Any]:
        with self._lock:
            return {"cameras": {name: cam.summary() for name, cam in self._cameras.items()}}


# --- the operator side ---------------------------------------------------------------------------
VIDEO_DROPS = {
    "stale": "access units not newer than the last one of their stream (reordered or repeated)",
    "unsynced": "access units that arrived before the sender answered a clock probe",
    "other_publisher": "access units of a second sender on the key while the first one still sends",
    "superseded": "access units replaced by a newer one before the pipeline took them (drop, not queue)",
    "internal_error": "exceptions inside xrtk while taking one access unit (dropped; a bug: please report)",
}


@dataclass
class RemoteVideoSourceSettings:
    """A camera published by another pipeline's ``remote`` video sink: H.264 access units, forwarded as they are."""

    key: str = setting(doc="the NAME the cameras are published under (the other side's sink key)")
    camera: str = setting(doc="the camera: the video source's name in the other pipeline")
    switch_after_s: float = setting(
        0.5, "units of a second sender are refused until the current one was silent this long", min=0.0
    )
    clock_period_s: float = setting(0.5, "how often the sender's clock is probed", min=0.05, max=10.0)
    keyframe_request_gap_s: float = setting(
        0.1, "ask the sender for a keyframe at most this often", min=0.0, max=10.0
    )

    def __post_init__(self) -> None:
        for name in ("key", "camera"):
            value = getattr(self, name)
            if not value or any(c in value for c in "*$?#/"):
                raise ValueError(f"{name}: {value!r} is not a plain name (no '/', no wildcards)")


class RemoteVideoSource(LinkReceiver, VideoSource):
    """Video source ``remote``: yields :class:`~xrtk.video.EncodedFrame` (not images); only sinks that
    forward encoded video (the headset sink) take them."""

    def __init__(
        self,
        settings: RemoteVideoSourceSettings,
        ctx: BuildContext | None = None,
        clock: Clock = time.monotonic_ns,
    ):
        self.settings = settings
        self._ctx = ctx
        self._clock = clock
        self._zenoh = zs.zenoh_settings(ctx)
        self.key = video_key(self._zenoh, settings.key, settings.camera)
        self.codec = Codec(VideoUnit, name=f"remote video source {self.key}")
        self.drops = KindCounter(
            VIDEO_DROPS, log, f"remote video source {self.key}", quiet=frozenset({"unsynced", "superseded"})
        )
        self.follower = SenderFollower(settings.switch_after_s)
        self._cv = threading.Condition()
        self._pending: EncodedFrame | None = None
        self._size: tuple[int, int] | None = None
        self.accepted = 0
        self.keyframe_requests = 0
        self._last_request_ns = 0
        self.transit = LatencyHistogram()
        self._request_pub: Any = None
        self._request_stamper = Stamper()
        self.rate_asked: float | None = None
        self._request_codec = Codec(KeyframeRequest, RateRequest, name=f"{self.key}/request")

    def attach(self, session: Any) -> None:
        super().attach(session)
        self._request_pub = session.declare_publisher(f"{self.key}/request")

    def receive(self, payload: bytes, now_ns: int) -> EncodedFrame | None:
        """Check one received message (arrived at ``now_ns``) and make it the pending access unit;
        returns it, or None when it was dropped (counted)."""
        msg = self.codec.decode(payload)
        if not isinstance(msg, VideoUnit):
            return None
        with self._cv:
            why = self.follower.check(msg.sender, msg.seq, now_ns)
            if why:
                self.drops.add(why, f"{msg.sender}: seq {msg.seq}")
                return None
            lc = self.probe.clock(msg.sender) if self.probe is not None else None
            if lc is None:
                self.drops.add("unsynced", f"sender {msg.sender}")
                return None
            self.follower.accepted(msg.seq, now_ns)
            frame = EncodedFrame(
                msg.data,
                lc.to_local(msg.capture_mono_ns),
                msg.seq,
                msg.keyframe,
                msg.width,
                msg.height,
                "",
                msg.layout,
                self.request_keyframe,
            )
            if self._pending is not None:
                self.drops.add("superseded")
            self._pending = frame
            self._size = (msg.height, msg.width)
            self.accepted += 1
            self.transit.add(now_ns - lc.to_local(msg.sent_mono_ns))
            self._cv.notify_all()
            return frame

    def read(self, timeout: float = 1.0) -> EncodedFrame | None:
        """The newest access unit not taken yet, waiting at most ``timeout`` s (None on timeout)."""
        with self._cv:
            if self._pending is None:
                self._cv.wait_for(lambda: self._pending is not None, timeout)
            frame, self._pending = self._pending, None
            return frame

    def request_keyframe(self) -> None:
        """Ask the sender for an IDR (at most once per ``keyframe_request_gap_s``); never blocks."""
        now = self._clock()
        if now - self._last_request_ns < self.settings.keyframe_request_gap_s * 1e9:
            return
        self._last_request_ns = now
        self.keyframe_requests += 1
        self._request(KeyframeRequest())

    def request_fps(self, fps: float | None) -> float:
        """The headsets' highest fps (None: none asks), passed on to the sender, whose source follows it
        when it can (:class:`~xrtk.capabilities.AdjustableRate` there: a render); returns ``fps`` (the
        rate asked of the other side: what it runs at is its own business)."""
        self.rate_asked = fps
        self._request(RateRequest(fps=float(fps or 0.0)))
        return float(fps or 0.0)

    def _request(self, msg: Message) -> None:
        pub = self._request_pub
        if pub is None:
            return
        try:
            pub.put(self._request_codec.encode(self._request_stamper.stamp(msg)))
        except Exception as exc:  # noqa: BLE001 - the next request may get through
            log.debug("request on %s failed: %s", self.key, exc)

    @property
    def shape(self) -> tuple[int, int]:
        if self._size is None:
            raise NotImplementedError("the size is known at the first access unit")
        return self._size

    def close(self) -> None:
        pub, self._request_pub = self._request_pub, None
        zs.undeclare_all([pub])
        super().close()

    def health(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "sender": self.follower.sender,
            "accepted": self.accepted,
            "schema": self.codec.report(),
            "dropped": self.drops.snapshot(),
            "keyframe_requests": self.keyframe_requests,
            "clock": self.probe.summary() if self.probe is not None else {},
            "transit_us": self.transit.summary_us(),
        }


@hookimpl
def xrtk_video_sources() -> list[Plugin]:
    return [
        Plugin(
            "remote",
            RemoteVideoSource,
            RemoteVideoSourceSettings,
            "a camera of another pipeline (its remote video sink) over Zenoh: H.264 forwarded as it is",
            requires=("zenoh",),
        )
    ]


@hookimpl
def xrtk_video_sinks() -> list[Plugin]:
    return [
        Plugin(
            "remote",
            RemoteVideoSink,
            RemoteVideoSinkSettings,
            "this pipeline's cameras over Zenoh, H.264-encoded once, for remote video sources",
            requires=("zenoh",),
        )
    ]
