"""Moves video frames from sources to sinks on their own threads, off the control loop.

One thread per source reads frames and hands each to the sinks subscribed to it (sinks must not
block). The latest frame of every source stays available to the recorder via :meth:`latest`.

A source may deliver video already encoded instead of images (:class:`EncodedFrame`: one H.264
access unit, e.g. a camera on another machine whose stream arrives over the network). Those go only
to the sinks that forward encoded video (:class:`EncodedVideoSink`: the headset sink), untouched,
and never to :meth:`latest` (they are no images: the recorder and the browser do not see them).
Sinks ask a source for a frame rate through :meth:`VideoHub.request_fps` (a source that is
:class:`xrtk.capabilities.AdjustableRate` follows the highest rate asked); ``health()`` reports
each source's achieved rate beside the rate it runs at.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from collections.abc import Callable as _Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from xrtk.capabilities import AdjustableRate
from xrtk.interfaces import VideoFrame, VideoSink, VideoSource

log = logging.getLogger("xrtk.video")


@dataclass(slots=True)
class EncodedFrame:
    """One H.264 Annex-B access unit as its encoder made it, to be forwarded byte for byte.

    ``seq`` counts the stream's access units without gaps (a gap means one was lost: a decoder must
    wait for the next ``keyframe``, an IDR with SPS/PPS); ``capture_ns`` is the picture's capture
    time on this process's monotonic clock; ``width`` x ``height`` the coded size; ``layout`` as
    :class:`~xrtk.interfaces.VideoFrame`'s. ``request_keyframe`` (when the source can) asks the
    encoder for an IDR soon (after a loss, for a new viewer); it never blocks.
    """

    access_unit: bytes
    capture_ns: int
    seq: int
    keyframe: bool
    width: int
    height: int
    camera: str = ""
    layout: str = "mono"
    request_keyframe: _Callable[[], None] | None = None


@runtime_checkable
class EncodedVideoSink(Protocol):
    """A video sink that forwards encoded access units as they are (the ``headset`` sink)."""

    def put_encoded(self, frame: EncodedFrame) -> None:
        """Hand over one access unit; never blocks (drop rather than queue)."""
        ...


def _deliver(sink: VideoSink, frame: VideoFrame | EncodedFrame) -> None:
    if isinstance(frame, EncodedFrame):
        if isinstance(sink, EncodedVideoSink):
            sink.put_encoded(frame)
    else:
        sink.put(frame)


class VideoHub:
    """Fan-out of video sources to sinks; keeps the newest frame per source name."""

    def __init__(self, clock: Callable[[], int] = time.monotonic_ns) -> None:
        """``clock`` (ns) stamps each frame's arrival for the achieved rate; tests pass a fake one."""
        self._clock = clock
        self.sources: dict[str, VideoSource] = {}
        self.sinks: list[VideoSink] = []
        self._latest: dict[str, VideoFrame] = {}
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.frames: dict[str, int] = {}
        self.errors: dict[str, str] = {}
        self._first_ns: dict[str, int] = {}  # when each source's first and newest frame arrived
        self._last_ns: dict[str, int] = {}
        self._asks: dict[str, dict[object, float]] = {}  # source -> requester -> fps asked
        self._asks_lock = threading.Lock()
        self._peak_fps: dict[str, float] = {}  # the highest rate a request set each source to

    def add_source(self, name: str, source: VideoSource) -> None:
        self.sources[name] = source
        self.frames[name] = 0

    def add_sink(self, sink: VideoSink) -> None:
        self.sinks.append(sink)

    def start(self) -> None:
        self._stop.clear()
        for name, src in self.sources.items():
            t = threading.Thread(target=self._pump, args=(name, src), name=f"xrtk-video-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def _pump(self, name: str, src: VideoSource) -> None:
        subscribed = [s for s in self.sinks if not s.sources or name in s.sources]
        while not self._stop.is_set():
            try:
                frame: VideoFrame | EncodedFrame | None = src.read(timeout=0.2)
            except Exception as exc:  # noqa: BLE001 - a camera failing must not stop the robot
                self.errors[name] = f"{type(exc).__name__}: {exc}"
                log.error("video source %s failed: %s", name, exc)
                time.sleep(0.5)
                continue
            if frame is None:
                continue
            if not frame.camera:
                frame.camera = name
            now = self._clock()
            if isinstance(frame, VideoFrame):  # an encoded frame is no image for latest()
                with self._lock:
                    self._latest[name] = frame
            self.frames[name] += 1
            self._first_ns.setdefault(name, now)
            self._last_ns[name] = now
            for sink in subscribed:
                try:
                    _deliver(sink, frame)
                except Exception as exc:  # noqa: BLE001
                    self.errors[f"sink:{sink.name}"] = f"{type(exc).__name__}: {exc}"

    def request_fps(self, source: str, requester: object, fps: float | None) -> float | None:
        """``requester`` (e.g. one headset's stream) asks ``source`` for ``fps`` frames per second; None
        withdraws its request. An :class:`~xrtk.capabilities.AdjustableRate` source runs at the highest
        rate still asked of it (its own setting when nobody asks); returns the rate it runs at now, or
        None for a source that cannot change its rate (or is not in this hub)."""
        with self._asks_lock:
            asks = self._asks.setdefault(source, {})
            if fps is None:
                asks.pop(requester, None)
            else:
                asks[requester] = float(fps)
            src = self.sources.get(source)
            if not isinstance(src, AdjustableRate):
                return None
            rate = src.request_fps(max(asks.values()) if asks else None)
            self._peak_fps[source] = max(self._peak_fps.get(source, 0.0), rate)
        log.info(
            "video source %s: %.4g fps (asked: %s)",
            source,
            rate,
            ", ".join(f"{v:g}" for v in asks.values()) or "none",
        )
        return rate

    def achieved_fps(self, name: str) -> float | None:
        """Frames per second ``name`` delivered between its first and its newest frame (None before two)."""
        n, first, last = self.frames.get(name, 0), self._first_ns.get(name), self._last_ns.get(name)
        if n < 2 or first is None or last is None or last <= first:
            return None
        return (n - 1) * 1e9 / (last - first)

    def latest(self) -> dict[str, VideoFrame]:
        """The newest frame of every source that has produced one (a shallow copy of the map)."""
        with self._lock:
            return dict(self._latest)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def health(self) -> dict[str, Any]:
        """Frames per source, ``fps`` achieved, ``target_fps`` (the highest rate each source was set to run
        at: its own, or a viewer's request), errors."""
        achieved = {name: self.achieved_fps(name) for name in self.sources}
        return {
            "frames": dict(self.frames),
            "fps": {k: None if v is None else round(v, 2) for k, v in achieved.items()},
            "target_fps": {
                name: _target(src, self._peak_fps.get(name)) for name, src in self.sources.items()
            },
            "errors": dict(self.errors),
        }


def _target(src: VideoSource, peak: float | None) -> float | None:
    """The higher of the rate a source says it runs at and ``peak`` (None when neither is known)."""
    try:
        rate: float | None = float(src.fps)
    except (NotImplementedError, TypeError, ValueError):
        rate = None
    if rate is None or peak is None:
        best = rate if peak is None else peak
    else:
        best = max(rate, peak)
    return None if best is None else round(best, 2)
