"""Moves video frames from sources to sinks on their own threads, off the control loop.

One thread per source reads frames and hands each to the sinks subscribed to it (sinks must not
block). The latest frame of every source stays available to the recorder via :meth:`latest`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from xrtk.interfaces import VideoFrame, VideoSink, VideoSource

log = logging.getLogger("xrtk.video")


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
                frame = src.read(timeout=0.2)
            except Exception as exc:  # noqa: BLE001 - a camera failing must not stop the robot
                self.errors[name] = f"{type(exc).__name__}: {exc}"
                log.error("video source %s failed: %s", name, exc)
                time.sleep(0.5)
                continue
            if frame is None:
                continue
            if not frame.camera:
                frame.camera = name
            with self._lock:
                self._latest[name] = frame
            self.frames[name] += 1
            for sink in subscribed:
                try:
                    sink.put(frame)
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
