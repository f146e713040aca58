"""Recorder ``lerobot``: demonstrations straight into a LeRobotDataset v3.0, off the control thread.

The recorder is a composition of rooms, so the control loop never waits for the disk:

1. the **episode clock** (:mod:`.clock`, control thread, once per tick): decides which tick becomes
   which frame on the episode's 1/fps grid and runs the episodes' state machine (an episode begins
   at the first tick at which every recorded camera has delivered a picture). It puts a reference
   to the sample on an in-memory queue: a few microseconds, never blocks; a full queue (the packer
   starved) drops the frame, counted.
2. the **packer** (:mod:`.packer`, its own thread) packs state, action and the XR stream into a row,
   copies the camera images into a shared-memory ring slot (numpy copies release the GIL), sends
   the slot's number to the writer, and keeps the writer process running.
3. the **writer client** (:mod:`.client`, typed messages of :mod:`.messages`) and the **writer
   process** (``python -m xrtk.plugins.lerobot.writer``, niced): one MP4 per camera, the parquet, the
   episode's metadata. A full ring means the images of that frame are dropped (the previous image is
   repeated, so video and parquet keep the same length).
4. the **controls** (:mod:`.controls`): the operator gate's button presses (default B = start/stop,
   right stick click = discard), the terminal (Enter or ``s`` start/stop, ``d`` discard, ``t TEXT``
   sets the task) and the progress line. The API (``start_episode`` ...) does the same.

:mod:`.target` holds what is recorded where (folder, features, cameras, the writer's configuration).

Failures end at most the episode in progress, never an earlier one, and never stop the loop: an
exception in ``add()``, the packer or the writer process ends the episode, saved with the frames the
writer has (``xrtk/interrupted``); a writer process that dies loses its episode and a new one is
started. A failed write (full disk) stops recording. ``close()`` waits only while the writer makes
progress.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Literal

from xrtk.buttons import Button, ButtonClaim, coerce_button_fields
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, Recorder, RecordSample
from xrtk.plugins.lerobot.client import lock_folder, release_lock, remove_stale_rings
from xrtk.plugins.lerobot.clock import EpisodeClock
from xrtk.plugins.lerobot.controls import EpisodeButtons, Keyboard, ProgressLine, apply
from xrtk.plugins.lerobot.packer import Packer, PolledQueue
from xrtk.plugins.lerobot.target import DatasetTarget
from xrtk.settings import setting

BUTTON_FIELDS = (
    ("start_stop_button", "starts and ends (saves) episodes"),
    ("discard_button", "discards episodes"),
)


@dataclass
class LeRobotRecorderSettings:
    """Where and how to record. Paths relative to the current directory; times in seconds."""

    root: str = setting("datasets/xrtk", "dataset folder (created; appended to if it exists)")
    fps: int = setting(50, "dataset frame rate (frames on an exact 1/fps grid)", min=1, max=1000)
    task: str = setting("", "task text (default: the pipeline's task:)")
    robot_type: str = setting("", "info.json robot_type (default: the robot's name)")
    cameras: list[str] = setting([], "video sources to record (empty: all)")
    codec: Literal["h264", "hevc", "av1"] = setting("h264", "video codec (av1 = libsvtav1)")
    crf: int = setting(0, "constant rate factor (0: 23 for h264, 28 hevc, 30 av1)", min=0, max=63)
    gop: int = setting(2, "keyframe interval in frames (2 = fast random access, as LeRobot)", min=1)
    preset: str = setting("", "encoder preset (default: ultrafast for h264/hevc, 12 for av1)")
    record_body: bool = setting(True, "store the 24-joint body stream")
    auto_start: bool = setting(False, "start an episode on the first tick (unattended runs)")
    episode_s: float = setting(
        0.0, "end each episode after this long, and with auto_start begin the next (0: no limit)", min=0.0
    )
    min_frames: int = setting(5, "shorter episodes are discarded", min=1)
    save_on_exit: bool = setting(True, "save the episode in progress when the run stops (else discard)")
    start_stop_button: Button | None = setting(
        Button("right", "secondary"), "starts / ends (saves) an episode (B); null: none"
    )
    discard_button: Button | None = setting(
        Button("right", "axis_click"), "discards the episode in progress (right stick click); null: none"
    )
    keyboard: bool = setting(True, "episode control from the terminal when stdin is a TTY")
    progress: bool = setting(True, "live progress line on stderr (TTY) / log lines")
    queue_frames: int = setting(100, "frames buffered between the loop and the writer", min=4)
    tracking_timeout_s: float = setting(0.1, "XR data older than this counts as tracking lost", min=0.0)
    camera_timeout_s: float = setting(
        10.0,
        "an episode begins once every camera has delivered a picture; a start request "
        "waiting longer is cancelled with an error naming the camera",
        min=0.0,
    )
    writer_priority: Literal["nice", "idle"] = setting(
        "nice",
        "nice: the writer process is niced by 'nice'; idle: SCHED_IDLE (only CPU time nothing else "
        "wants: may starve, and drop frames, on a loaded machine)",
    )
    nice: int = setting(10, "niceness of the writer process (writer_priority: nice)", min=0, max=19)
    data_files_size_in_mb: float = setting(
        100.0, "episodes are packed into data files of at most this size (MiB; lerobot's default)", min=0.0
    )
    video_files_size_in_mb: float = setting(
        200.0, "episodes are packed into video files of at most this size (MiB; lerobot's default)", min=0.0
    )
    chunks_size: int = setting(1000, "files per chunk folder (lerobot's default)", min=1)

    def __post_init__(self) -> None:
        coerce_button_fields(self, [name for name, _ in BUTTON_FIELDS])  # from Python code: the spelling


class LeRobotRecorder(Recorder):
    """Records episodes into a LeRobotDataset v3.0 at ``root`` (see the module docstring)."""

    def __init__(self, settings: LeRobotRecorderSettings, ctx: BuildContext):
        self.s = settings
        self.target = target = DatasetTarget(settings, ctx)
        self.root, self.fps, self.cameras = target.root, target.fps, target.cameras
        self.inbox = PolledQueue(int(1e9 / max(ctx.rate_hz, 1.0)))
        self.clock = EpisodeClock(
            self.fps,
            self.cameras,
            self.inbox,
            task=settings.task or ctx.task or "demonstration",
            queue_frames=settings.queue_frames,
            camera_timeout_s=settings.camera_timeout_s,
            episode_s=settings.episode_s,
            auto_start=settings.auto_start,
        )
        self.ui = ProgressLine(settings.progress, self.fps)
        self.packer = Packer(target, self.clock, self.inbox, self.ui)
        self.buttons = EpisodeButtons(settings.start_stop_button, settings.discard_button)
        self.keyboard = Keyboard(self)
        self._connected = False
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        self.target.check_writable()
        lock_fh = lock_folder(self.root)
        try:
            remove_stale_rings()
            self.packer.spawn_writer(lock_fh, self.target.open())
        except BaseException:
            self.packer.kill_writer()
            release_lock(lock_fh)
            raise
        self._connected = True
        self.packer.start()
        if self.s.keyboard and sys.stdin is not None and sys.stdin.isatty():
            start, discard = self.s.start_stop_button, self.s.discard_button
            self.keyboard.start(f"{start or '-'} = start/stop, {discard or '-'} = discard")
        if self.s.auto_start:
            self.start_episode()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.keyboard.stop()
        if not self._connected:
            return
        self.clock.stop(save=self.s.save_on_exit)
        self.packer.shutdown()
        self.ui.close(self.totals, self.root)

    # -- the control thread ----------------------------------------------------------------------
    def add(self, sample: RecordSample) -> None:
        self.inbox.last_put_ns = sample.stamp_ns
        try:
            if sample.pressed:
                action = self.buttons.action(sample)
                if action is not None:
                    apply(self, action)
            self.clock.tick(sample)
        except Exception as exc:  # noqa: BLE001 - the control loop must never stop for the recorder
            self.clock.episode_failed(
                f"add() failed: {type(exc).__name__}: {exc}: the episode ends here (saved as interrupted)",
                None,
                queue_end=True,
                exc=exc,
            )

    # -- episode control (any thread) ------------------------------------------------------------
    def start_episode(self, task: str | None = None) -> None:
        self.clock.start(task)

    def end_episode(self) -> None:
        self.clock.stop(save=True)

    def discard_episode(self) -> None:
        self.clock.stop(save=False)

    def set_task(self, task: str) -> None:
        """The task text of the next episodes."""
        self.clock.task = task

    def claimed_buttons(self) -> list[ButtonClaim]:
        """The episode controls' buttons (digital ones only: trigger and grip are the control modes')."""
        return [
            ButtonClaim(b, name, purpose)
            for name, purpose in BUTTON_FIELDS
            if (b := getattr(self.s, name)) is not None
        ]

    # -- state -----------------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self.clock.recording

    @property
    def episodes_begun(self) -> int:
        return self.clock.begun

    @property
    def episode_frames(self) -> int:
        """Grid frames of the episode in progress emitted by ``add()`` so far (0 before it begins)."""
        return self.clock.episode_frames

    @property
    def pending_frames(self) -> int:
        """Frames ``add()`` queued that the packer has not yet handed to the writer process."""
        return self.clock.frames_queued - self.packer.frames_sent

    @property
    def writer_backlog(self) -> int:
        """Ring slots handed to the writer process that it has not finished with (``queue_frames`` = full)."""
        return self.packer.writer_backlog

    @property
    def writer_episode(self) -> int | None:
        """The episode the writer process holds (None: none)."""
        return self.packer.writer_episode

    @property
    def failed(self) -> str:
        """Why recording stopped for good ("": it did not)."""
        return self.clock.failed

    @property
    def totals(self) -> dict[str, int]:
        return self.packer.totals

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {"root": str(self.root), "recording": self.recording, **self.totals}
        error = self.clock.failed or self.clock.start_error
        if error:
            h["error"] = error
        return h


@hookimpl
def xrtk_recorders() -> list[Plugin]:
    return [
        Plugin(
            "lerobot",
            LeRobotRecorder,
            LeRobotRecorderSettings,
            "LeRobotDataset v3.0 (episodes packed into size-bounded parquet and MP4 files, as lerobot packs "
            "them) with the raw XR stream; encodes in a separate process",
        )
    ]
