"""The episode clock: which control tick becomes which dataset frame, and the episodes' state machine.

States: *idle* -> *requested* (a start was asked for; it waits until every recorded camera has
delivered a picture, at most ``camera_timeout_s``) -> *running* (frames on the grid) -> *idle*
(ended, discarded, ``episode_s`` reached, or a failure; with ``auto_start`` the next is requested at
once). A failed write or a writer that cannot be restarted stops recording for good (``failed``);
``MAX_FAILURES`` episodes in a row ended by failures do too.

**The grid.** Episode frame *k* is due at ``t0 + k / fps``, ``t0`` being the episode's first tick.
A tick emits every grid point due since the last one it emitted, all holding its sample (``n > 1``:
the loop is slower than ``fps`` or lagged; the packer counts the repeats), so the dataset never has
holes and data is never from the future.

:meth:`EpisodeClock.tick` runs on the control thread once per tick and never waits: it tells the
packer thread what to do by putting small items (:class:`Begin`, :class:`GridFrames`,
:class:`EndEpisode`, :class:`DiscardEpisode`) on its queue; when the queue is over
``queue_frames`` a frame is dropped (counted) instead. Start, stop, discard and failures may come
from any thread (terminal, packer, API); one lock orders them with the ticks.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

from xrtk.interfaces import RecordSample

if TYPE_CHECKING:
    from xrtk.plugins.lerobot.packer import PolledQueue

log = logging.getLogger("xrtk.recorder")

MAX_FAILURES = 3  # episodes in a row ended by failures before the recorder stops recording


# -- what the clock hands the packer (in-process queue items) --------------------------------------------------
@dataclass(frozen=True, slots=True)
class Begin:
    """Episode ``gen`` begins with ``task``; ``sample`` is its first tick (the cameras' sizes)."""

    gen: int
    task: str
    sample: RecordSample


@dataclass(frozen=True, slots=True)
class GridFrames:
    """Grid frames ``k .. k+n-1`` of episode ``gen`` hold ``sample``."""

    gen: int
    k: int
    n: int
    sample: RecordSample


@dataclass(frozen=True, slots=True)
class EndEpisode:
    """Episode ``gen`` ends (saved) with ``frames`` grid frames; ``interrupted``: a failure ended it."""

    gen: int
    frames: int
    interrupted: bool = False


@dataclass(frozen=True, slots=True)
class DiscardEpisode:
    """Episode ``gen`` is discarded."""

    gen: int


@dataclass(frozen=True, slots=True)
class Shutdown:
    """The recorder closes: the packer tells the writer to finish and stops."""


class EpisodeClock:
    """The loop's side of the episodes (see the module docstring)."""

    def __init__(
        self,
        fps: int,
        cameras: tuple[str, ...],
        out: PolledQueue,
        *,
        task: str,
        queue_frames: int = 100,
        camera_timeout_s: float = 10.0,
        episode_s: float = 0.0,
        auto_start: bool = False,
    ):
        self.fps, self.cameras, self.out = fps, cameras, out
        self.default_task = self.task = task
        self.queue_frames = queue_frames
        self.camera_timeout_s = camera_timeout_s
        self.max_frames = round(episode_s * fps) if episode_s > 0 else 0
        self.auto_start = auto_start
        self.lock = threading.RLock()
        self.recording = False  # requested or running
        self.t0: int | None = None  # stamp of the episode's first tick (None: not begun yet)
        self.wait_ns: int | None = None  # since when the start waits for the cameras
        self.k = 0  # grid frames emitted in this episode
        self.gen = 0  # the number of the latest episode begun (queue items and writer replies carry it)
        self.begun = 0  # episodes begun
        self.queue_drops = 0  # frames of this episode dropped because the packer's queue was full
        self.frames_queued = 0  # GridFrames items put on the queue (ever)
        self.failures = 0  # episodes in a row ended by failures
        self.failed = ""  # why recording stopped for good ("": it did not)
        self.start_error = ""  # why the last start request was cancelled
        self._logged: set[str] = set()

    @property
    def running(self) -> bool:
        return self.recording and self.t0 is not None

    @property
    def episode_frames(self) -> int:
        """Grid frames of the episode in progress emitted so far (0 before it begins)."""
        return self.k if self.t0 is not None else 0

    # -- requests (any thread) ------------------------------------------------------------------
    def start(self, task: str | None = None) -> None:
        """End the episode in progress (saved) and request a new one."""
        with self.lock:
            refused = self.failed
            if not refused:
                self._stop_locked(save=True)
                self._request_locked(task or self.task or self.default_task)
        if refused:
            log.error("recorder: not starting an episode: %s", refused)

    def stop(self, save: bool) -> None:
        """End the episode in progress: saved, or discarded; a start still waiting is cancelled."""
        with self.lock:
            self._stop_locked(save)

    def _request_locked(self, task: str) -> None:
        self.task = task
        self.recording = True
        self.t0 = None
        self.wait_ns = None
        self.k = 0
        self.queue_drops = 0

    def _stop_locked(self, save: bool, interrupted: bool = False) -> None:
        if self.running:
            self.out.put(EndEpisode(self.gen, self.k, interrupted) if save else DiscardEpisode(self.gen))
        self.recording = False
        self.t0 = None

    # -- the control thread ---------------------------------------------------------------------
    def tick(self, sample: RecordSample) -> None:
        """Once per tick: begin a requested episode, emit the grid frames now due."""
        if not self.recording:
            return
        with self.lock:
            if self.recording:
                self._tick_locked(sample)

    def _tick_locked(self, sample: RecordSample) -> None:
        if self.t0 is None and not self._begin(sample):
            return
        assert self.t0 is not None
        n = (sample.stamp_ns - self.t0) * self.fps // 1_000_000_000 + 1 - self.k
        if n <= 0:
            return
        if self.max_frames:
            n = min(n, self.max_frames - self.k)
        k = self.k
        self.k += n
        if self.out.qsize() > self.queue_frames:
            self.queue_drops += n
        else:
            self.out.put(GridFrames(self.gen, k, n, sample))
            self.frames_queued += 1
        if self.max_frames and self.k >= self.max_frames:
            self._stop_locked(save=True)
            if self.auto_start:
                self._request_locked(self.task)

    def _begin(self, sample: RecordSample) -> bool:
        """Begin the requested episode at this tick if every camera has delivered a picture."""
        waiting = [c for c in self.cameras if c not in sample.images]
        if waiting:
            if self.wait_ns is None:
                self.wait_ns = sample.stamp_ns
            elif sample.stamp_ns - self.wait_ns > self.camera_timeout_s * 1e9:
                self.recording = False
                self.start_error = (
                    f"no episode started: camera {', '.join(waiting)} delivered no picture within "
                    f"{self.camera_timeout_s:g} s"
                )
                log.error("recorder: %s", self.start_error)
            return False
        self.gen += 1
        self.t0 = sample.stamp_ns
        self.wait_ns = None
        self.start_error = ""
        self.begun += 1
        self.out.put(Begin(self.gen, self.task, sample))
        return True

    # -- failures (any thread) ------------------------------------------------------------------
    def episode_failed(
        self, why: str, gen: int | None, queue_end: bool = False, exc: BaseException | None = None
    ) -> None:
        """A failure ended episode ``gen`` (None: whichever is in progress): log it (its traceback the first
        time), end the loop's side (``queue_end``: tell the packer to commit it as interrupted), and with
        ``auto_start`` request the next one; MAX_FAILURES in a row stop recording."""
        kind = why.split(":")[0]
        first = kind not in self._logged
        self._logged.add(kind)
        # logged outside the lock: add() never waits on it
        log.error("recorder: %s", why, exc_info=exc if first else None)
        with self.lock:
            self.failures += 1
            current = self.running and gen in (None, self.gen)
            if current and queue_end:
                self._stop_locked(save=True, interrupted=True)
            elif current:
                self.recording = False
                self.t0 = None
            give_up = self.failures >= MAX_FAILURES
            if current and self.auto_start and not give_up:
                self._request_locked(self.task)
        if give_up:
            self.fail(f"{MAX_FAILURES} episodes in a row ended by failures (last: {why})")

    def succeeded(self) -> None:
        """An episode was saved whole: the count of failures in a row starts again."""
        self.failures = 0

    def fail(self, why: str) -> None:
        """Stop recording for good (a failed write, a writer that cannot be started)."""
        with self.lock:
            first = not self.failed
            if first:
                self.failed = why
            self.recording = False
            self.t0 = None
        if first:
            log.error("recorder: %s; recording stopped (the robot keeps running)", why)
