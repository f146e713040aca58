"""Moves video frames from sources to sinks on their own threads, off the control loop.

One thread per source reads frames and hands each to the sinks subscribed to it (sinks must not
block). The latest frame of every source stays available to the recorder via :meth:`latest`.

A source may deliver video already encoded instead of images (:class:`EncodedFrame`: one H.264
access unit, e.g. a camera on another machine whose stream arrives over the network). Those go only
to the sinks that forward encoded video (:class:`EncodedVideoSink`: the headset sink), untouched,
and never to :meth:`latest` (they are no images: the recorder and the browser do not see them).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable as _Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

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

    def __init__(self) -> None:
        self.sources: dict[str, VideoSource] = {}
        self.sinks: list[VideoSink] = []
        self._latest: dict[str, VideoFrame] = {}
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.frames: dict[str, int] = {}
        self.errors: dict[str, str] = {}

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
            if isinstance(frame, VideoFrame):  # an encoded frame is no image for latest()
                with self._lock:
                    self._latest[name] = frame
            self.frames[name] += 1
            for sink in subscribed:
                try:
                    _deliver(sink, frame)
                except Exception as exc:  # noqa: BLE001
                    self.errors[f"sink:{sink.name}"] = f"{type(exc).__name__}: {exc}"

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
        return {"frames": dict(self.frames), "errors": dict(self.errors)}
