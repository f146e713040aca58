"""The recorder's controls and its face: controller buttons, the terminal, the progress line.

* :class:`EpisodeButtons` turns the operator gate's press events (``RecordSample.pressed``: a
  button that went down this tick, from a fresh frame) into episode actions. The recorder never
  looks at the frame's buttons itself. Presses less than 0.3 s apart are ignored.
* :class:`Keyboard` reads the terminal (when stdin is a TTY): Enter or ``s`` starts / ends an
  episode, ``d`` discards it, ``t TEXT`` sets the task of the next episodes.
* :class:`ProgressLine` shows ``[rec] episode 3  512 frames ...`` in place on a TTY (stderr) and
  logs a line per episode event otherwise; nothing with ``progress: false``.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import IO, Any, Literal, Protocol

from xrtk.buttons import Button
from xrtk.interfaces import RecordSample
from xrtk.plugins.lerobot.messages import Discarded, Saved

log = logging.getLogger("xrtk.recorder")

DEBOUNCE_NS = 300_000_000  # presses closer than this to the last accepted one are ignored
Action = Literal["toggle", "discard"]


class EpisodeButtons:
    """The start/stop and discard buttons (either may be None: no button)."""

    def __init__(self, start_stop: Button | None, discard: Button | None):
        self.buttons: tuple[tuple[Button, Action], ...] = tuple(
            (b, action) for b, action in ((start_stop, "toggle"), (discard, "discard")) if b is not None
        )
        self._last_ns: int | None = None

    def action(self, sample: RecordSample) -> Action | None:
        """What this tick's presses ask for: ``toggle`` (start or end), ``discard``, or nothing."""
        pressed = sample.pressed
        if not pressed:
            return None
        for button, action in self.buttons:
            if button in pressed and (self._last_ns is None or sample.stamp_ns - self._last_ns > DEBOUNCE_NS):
                self._last_ns = sample.stamp_ns
                return action
        return None


class Episodes(Protocol):
    """What the controls drive (the recorder's episode API)."""

    @property
    def recording(self) -> bool: ...

    def start_episode(self, task: str | None = None) -> None: ...

    def end_episode(self) -> None: ...

    def discard_episode(self) -> None: ...

    def set_task(self, task: str) -> None: ...


def apply(episodes: Episodes, action: Action) -> None:
    """Carry out a button's or the terminal's action."""
    if action == "discard":
        episodes.discard_episode()
    elif episodes.recording:
        episodes.end_episode()
    else:
        episodes.start_episode()


class Keyboard:
    """Episode control from the terminal, on its own daemon thread (lines from ``stream``)."""

    def __init__(self, episodes: Episodes, stream: IO[str] | None = None):
        self.episodes = episodes
        self.stream = stream if stream is not None else sys.stdin
        self.stopped = False

    def start(self, buttons_text: str) -> None:
        threading.Thread(target=self._loop, name="xrtk-recorder-keys", daemon=True).start()
        log.info(
            "recorder: Enter/s = start/stop, d = discard, t TEXT = task; on the controller %s", buttons_text
        )

    def stop(self) -> None:
        self.stopped = True

    def _loop(self) -> None:
        try:
            for line in self.stream:
                self.command(line.strip())
                if self.stopped:
                    return
        except Exception:
            log.exception("recorder: terminal control stopped")

    def command(self, cmd: str) -> None:
        if cmd in ("", "s"):
            apply(self.episodes, "toggle")
        elif cmd == "d":
            apply(self.episodes, "discard")
        elif cmd.startswith("t "):
            self.episodes.set_task(cmd[2:].strip())
            log.info("recorder: task for the next episodes: %r", cmd[2:].strip())


class ProgressLine:
    """The live line (TTY) and the per-episode log lines (``enabled``: the ``progress`` setting)."""

    INTERVAL_S = 0.5

    def __init__(self, enabled: bool, fps: int, stream: IO[str] | None = None):
        self.enabled = enabled
        self.fps = fps
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(enabled and self.stream.isatty())
        self._last = 0.0

    def frame(
        self, episode: int, frames: int, counters: dict[str, int], dropped: int, saved: int, task: str
    ) -> None:
        """After each frame handed to the writer (redrawn at most every INTERVAL_S; TTY only)."""
        if not self.tty:
            return
        now = time.monotonic()
        if now - self._last < self.INTERVAL_S:
            return
        self._last = now
        self.stream.write(
            f"\r[rec] episode {episode}  {frames} frames  {frames / self.fps:6.1f} s  dropped {dropped}  "
            f"tracking lost {counters['tracking_lost_frames']}  saved {saved}  task: {task[:40]}   "
        )
        self.stream.flush()

    def end_line(self) -> None:
        """Finish the live line before a log line."""
        if self.tty and self._last:
            self.stream.write("\n")
            self._last = 0.0

    def started(self, episode: int, task: str) -> None:
        if self.enabled and not self.tty:
            log.info("recorder: episode %d started (task %r)", episode, task)

    def saved(self, r: Saved) -> None:
        if not self.enabled:
            return
        self.end_line()
        log.info(
            "recorder: saved episode %d (%d frames, %.1f s, %d dropped)%s",
            r.episode_index,
            r.length,
            r.length / self.fps,
            r.counters.get("dropped_frames", 0),
            " (interrupted)" if r.interrupted else "",
        )

    def discarded(self, r: Discarded) -> None:
        if self.enabled:
            self.end_line()
            log.info("recorder: episode %s discarded (%s)", r.episode_index, r.reason)

    def close(self, totals: dict[str, Any], root: Any) -> None:
        if self.tty:
            self.stream.write("\n")
        if self.enabled:
            log.info(
                "recorder: %d episodes (%d frames) saved to %s, %d discarded, %d frames dropped",
                totals["episodes_saved"],
                totals["frames_saved"],
                root,
                totals["episodes_discarded"],
                totals["dropped_frames"],
            )
