"""Recorder ``lerobot``: demonstrations straight into a LeRobotDataset v3.0, off the control thread.

Three stages, so the control loop never waits for the disk:

1. ``add()`` (control thread, once per tick): reads two buttons, decides whether a dataset frame
   is due on the episode's 1/fps grid, and if so puts a reference to the sample (plus a copy of
   the 14-odd command values) on an in-memory queue. A few microseconds; never blocks; if the queue
   is full (the packer is starved) the frame is counted as dropped. An episode begins at the first
   tick at which every recorded camera has delivered a picture.
2. the packer thread packs state, action and the XR stream into a row and copies the camera images
   into a shared-memory ring slot (numpy copies release the GIL), then sends the slot number.
3. the writer process (``python -m xrtk.plugins.lerobot.writer``, niced) encodes one MP4 per camera,
   writes the parquet and commits the episode's metadata. A full ring means the images of that
   frame are dropped (the previous image is repeated, so video and parquet keep the same length).

Failures end at most the episode in progress, never an earlier one, and never stop the loop: an
exception in ``add()``, the packer or the writer process ends the episode, saved with the frames the
writer has (``xrtk/interrupted``); a writer process that dies loses its episode and a new one is
started. A failed write (full disk) stops recording. ``close()`` waits only while the writer makes
progress.

Episode control: controller buttons (default B = start/stop, right stick click = discard), the
terminal (Enter or ``s`` start/stop, ``d`` discard, ``t TEXT`` sets the task) and the API.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, Recorder, RecordSample
from xrtk.plugins.lerobot import features as feat
from xrtk.plugins.lerobot import layout
from xrtk.plugins.lerobot.client import WriterClient, WriterGone, lock_folder, release_lock
from xrtk.types import INPUT_HANDS

log = logging.getLogger("xrtk.recorder")

BUTTONS = ("primary", "secondary", "axis_click", "menu", "trigger", "grip")
DEFAULT_PRESET = {"h264": "ultrafast", "hevc": "ultrafast", "av1": "12"}
DEFAULT_CRF = {"h264": 23, "hevc": 28, "av1": 30}
STALL_S = 30.0  # close(): the writer is stopped after this long without progress
MAX_FAILURES = 3  # episodes in a row ended by failures before the recorder stops recording


def _button_spec(spec: str) -> tuple[str, str] | None:
    if not spec:
        return None
    side, _, name = spec.partition(".")
    if side not in ("left", "right") or name not in BUTTONS:
        raise ValueError(
            f"button {spec!r}: expected SIDE.BUTTON with SIDE left or right and BUTTON one of "
            f"{', '.join(BUTTONS)} (e.g. right.secondary is B)"
        )
    return side, name


@dataclass
class LeRobotRecorderSettings:
    """Where and how to record. Paths relative to the current directory; times in seconds."""

    root: str = field(
        default="datasets/xrtk", metadata={"doc": "dataset folder (created; appended to if it exists)"}
    )
    fps: int = field(
        default=50,
        metadata={"doc": "dataset frame rate (frames on an exact 1/fps grid)", "min": 1, "max": 1000},
    )
    task: str = field(default="", metadata={"doc": "task text (default: the pipeline's task:)"})
    robot_type: str = field(default="", metadata={"doc": "info.json robot_type (default: the robot's name)"})
    cameras: list[str] = field(default_factory=list, metadata={"doc": "video sources to record (empty: all)"})
    codec: Literal["h264", "hevc", "av1"] = field(
        default="h264", metadata={"doc": "video codec (av1 = libsvtav1)"}
    )
    crf: int = field(
        default=0,
        metadata={"doc": "constant rate factor (0: 23 for h264, 28 hevc, 30 av1)", "min": 0, "max": 63},
    )
    gop: int = field(
        default=2,
        metadata={"doc": "keyframe interval in frames (2 = fast random access, as LeRobot)", "min": 1},
    )
    preset: str = field(
        default="", metadata={"doc": "encoder preset (default: ultrafast for h264/hevc, 12 for av1)"}
    )
    record_body: bool = field(default=True, metadata={"doc": "store the 24-joint body stream"})
    auto_start: bool = field(
        default=False, metadata={"doc": "start an episode on the first tick (unattended runs)"}
    )
    episode_s: float = field(
        default=0.0,
        metadata={
            "doc": "end each episode after this long, and with auto_start begin the next (0: no limit)",
            "min": 0.0,
        },
    )
    min_frames: int = field(default=5, metadata={"doc": "shorter episodes are discarded", "min": 1})
    save_on_exit: bool = field(
        default=True, metadata={"doc": "save the episode in progress when the run stops (else discard)"}
    )
    start_stop_button: str = field(
        default="right.secondary", metadata={"doc": "toggles recording (B); empty: none"}
    )
    discard_button: str = field(
        default="right.axis_click", metadata={"doc": "discards the episode in progress; empty: none"}
    )
    keyboard: bool = field(
        default=True, metadata={"doc": "episode control from the terminal when stdin is a TTY"}
    )
    progress: bool = field(default=True, metadata={"doc": "live progress line on stderr (TTY) / log lines"})
    queue_frames: int = field(
        default=100, metadata={"doc": "frames buffered between the loop and the writer", "min": 4}
    )
    tracking_timeout_s: float = field(
        default=0.1, metadata={"doc": "XR data older than this counts as tracking lost", "min": 0.0}
    )
    camera_timeout_s: float = field(
        default=10.0,
        metadata={
            "doc": "an episode begins once every camera has delivered a picture; a start request "
            "waiting longer is cancelled with an error naming the camera",
            "min": 0.0,
        },
    )
    writer_priority: Literal["nice", "idle"] = field(
        default="nice",
        metadata={
            "doc": "nice: the writer process is niced by 'nice'; idle: SCHED_IDLE (only CPU time nothing else "
            "wants: may starve, and drop frames, on a loaded machine)"
        },
    )
    nice: int = field(
        default=10,
        metadata={"doc": "niceness of the writer process (writer_priority: nice)", "min": 0, "max": 19},
    )

    def __post_init__(self) -> None:
        _button_spec(self.start_stop_button)
        _button_spec(self.discard_button)


class PolledQueue:
    """A FIFO whose ``put`` never wakes a thread; the consumer polls, right after the control ticks.

    Waking the packer from the control thread (``queue.SimpleQueue``) let it preempt the tick and
    made ``add()`` p99 several times longer on a 2-core machine. Instead the consumer sleeps until
    just after the next expected ``add()`` (the last stage of a tick: the tick is over by then),
    so packing, and the encoding it triggers, run in the gap between ticks.
    """

    def __init__(self, period_ns: int, after_ns: int = 300_000):
        self._d: collections.deque = collections.deque()
        self.period_ns = max(1, int(period_ns))
        self.after_ns = after_ns
        self.last_put_ns = 0  # monotonic ns of the last add() (written by the control thread)

    def put(self, item: Any) -> None:
        self._d.append(item)

    def qsize(self) -> int:
        return len(self._d)

    def get(self, timeout: float) -> Any:
        deadline = time.monotonic_ns() + int(timeout * 1e9)
        while True:
            try:
                return self._d.popleft()
            except IndexError:
                pass
            now = time.monotonic_ns()
            if now >= deadline:
                raise queue.Empty
            last = self.last_put_ns
            if last and now - last < 10 * self.period_ns:
                wake = last + ((now - last) // self.period_ns + 1) * self.period_ns + self.after_ns
            else:
                wake = now + 5_000_000
            time.sleep(max(0.0, min(wake, deadline) - now) / 1e9)


def _new_counters() -> dict[str, int]:
    return dict.fromkeys(layout.COUNTERS, 0)


@dataclass
class _PackerEpisode:
    """The packer's view of the episode it is handing to the writer."""

    gen: int = 0  # the loop's number for the episode (queue items and writer replies carry it)
    skip: bool = True  # no episode to feed (none yet, or it ended early): its remaining items are dropped
    counters: dict[str, int] = field(default_factory=_new_counters)
    started: float = 0.0
    frames: int = 0


class LeRobotRecorder(Recorder):
    """Records episodes into a LeRobotDataset v3.0 at ``root`` (see the module docstring)."""

    def __init__(self, settings: LeRobotRecorderSettings, ctx: BuildContext):
        self.s = settings
        self.ctx = ctx
        desc = ctx.description
        if desc is None:
            raise ValueError("the lerobot recorder needs a robot (its joint names)")
        self.desc = desc
        self.root = Path(settings.root).expanduser().resolve()
        self.fps = int(settings.fps)
        self.default_task = settings.task or ctx.task or "demonstration"
        self.base = bool(desc.base)
        names = tuple(ctx.video.sources) if ctx.video is not None else ()
        if settings.cameras:
            missing = [c for c in settings.cameras if c not in names]
            if missing:
                raise ValueError(
                    f"cameras: no video source named {', '.join(missing)}; "
                    f"the pipeline has: {', '.join(names) or '(no video sources)'}"
                )
            names = tuple(settings.cameras)
        self.cameras = names
        self.video_keys = [f"observation.images.{c}" for c in names]
        self.codec = settings.codec
        self.video_opts = {
            "codec": settings.codec,
            "crf": settings.crf or DEFAULT_CRF[settings.codec],
            "gop": settings.gop,
            "preset": settings.preset or DEFAULT_PRESET[settings.codec],
        }
        self.row_features = {
            **feat.robot_features(desc.joint_names, self.base),
            **feat.xr_features(settings.record_body),
        }
        self._start_btn = _button_spec(settings.start_stop_button)
        self._discard_btn = _button_spec(settings.discard_button)
        self._prev_btn = [False, False]
        self._last_toggle = 0
        self._lock = threading.RLock()
        self._q = PolledQueue(int(1e9 / max(ctx.rate_hz, 1.0)))
        # the loop's side of the episode (under _lock)
        self._recording = False
        self._t0: int | None = None  # stamp of the episode's first tick (None: not begun yet)
        self._wait_ns: int | None = None  # since when the start waits for the cameras
        self._k = 0
        self._gen = 0
        self._queue_drops = 0
        self._task = self.default_task
        self._max_frames = round(settings.episode_s * self.fps) if settings.episode_s > 0 else 0
        self._frames_queued = 0
        self._frames_sent = 0
        self.episodes_begun = 0
        # the packer's side
        self._pk = _PackerEpisode()
        self._client: WriterClient | None = None
        self._shapes: list[tuple[int, int]] | None = None
        self._layout: Any = None
        self._configured = False
        self._packer: threading.Thread | None = None
        self._failures = 0
        self._logged: set[str] = set()
        self.failed = ""
        self.start_error = ""
        self.writer_episode: int | None = None
        self.totals = {
            "episodes_saved": 0,
            "frames_saved": 0,
            "episodes_discarded": 0,
            "episodes_interrupted": 0,
            **_new_counters(),
        }
        self.saved: list[dict[str, Any]] = []
        self._closed = False
        self._connected = False
        self._lock_fh: Any = None
        self._episode_index = 0
        self._current_task = ""
        self._last_progress = 0.0
        self._tty = False
        self.loop: Any = None

    # -- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        root = self.root
        try:
            root.mkdir(parents=True, exist_ok=True)
            probe = root / f".xrtk-probe-{os.getpid()}"
            probe.write_bytes(b"x")
            probe.unlink()
        except OSError as exc:
            raise DeviceError(
                f"recorder: cannot write the dataset folder {root}: {exc.strerror or exc}"
            ) from None
        self._lock_fh = lock_folder(root)
        try:
            self._connect_locked()
        except BaseException:
            if self._client is not None:
                self._client.kill()
                self._client.close()
                self._client = None
            release_lock(self._lock_fh)
            raise

    def _connect_locked(self) -> None:
        _remove_stale_rings()
        info = self._open_dataset()
        if info is not None:
            self._check_compatible(info)
            self._shapes = [tuple(info["features"][k]["shape"][:2]) for k in self.video_keys]  # type: ignore[misc]
        self._client = WriterClient.spawn(self._writer_cfg(), self._lock_fh)
        self._connected = True
        if self._shapes is not None:
            self._configure()
        self._packer = threading.Thread(target=self._pack_loop, name="xrtk-recorder-packer", daemon=True)
        self._packer.start()
        self._tty = bool(self.s.progress and sys.stderr.isatty())
        if self.s.keyboard and sys.stdin is not None and sys.stdin.isatty():
            threading.Thread(target=self._keyboard_loop, name="xrtk-recorder-keys", daemon=True).start()
            log.info(
                "recorder: Enter/s = start/stop, d = discard, t TEXT = task; on the controller %s = start/stop, "
                "%s = discard",
                self.s.start_stop_button or "-",
                self.s.discard_button or "-",
            )
        if self.s.auto_start:
            self.start_episode()

    def _open_dataset(self) -> dict[str, Any] | None:
        """Drop what an earlier crash left (the lock is held); the dataset's info.json, if any."""
        try:
            report = layout.recover(self.root)
        except Exception as exc:  # noqa: BLE001
            raise DeviceError(f"recorder: {self.root} holds a dataset that cannot be read: {exc}") from None
        if report["removed"]:
            log.warning(
                "recorder: dropped an unfinished episode from a previous run (%d files removed)",
                len(report["removed"]),
            )
        self._episode_index = len(layout.read_episodes(self.root))
        return layout.read_info(self.root)

    def bind(self, loop: Any) -> None:
        self.loop = loop

    def _check_compatible(self, info: dict[str, Any]) -> None:
        problems = []
        if int(info.get("fps", 0)) != self.fps:
            problems.append(f"fps {info.get('fps')} (this recorder: {self.fps})")
        have = info.get("features", {})
        for key, f in self.row_features.items():
            if (
                key not in have
                or list(have[key]["shape"]) != list(f["shape"])
                or have[key].get("names") != f["names"]
            ):
                problems.append(f"feature {key} differs or is missing")
                break
        vids = layout.video_keys(have)
        if sorted(vids) != sorted(self.video_keys):
            problems.append(
                f"cameras {', '.join(vids) or '-'} (this pipeline: {', '.join(self.video_keys) or '-'})"
            )
        if problems:
            raise DeviceError(
                f"recorder: {self.root} is a dataset with "
                + "; ".join(problems)
                + ": record into another root"
            )

    def _writer_cfg(self) -> dict[str, Any]:
        return {
            "root": str(self.root),
            "fps": self.fps,
            "robot_type": self.s.robot_type or self.desc.name,
            "video": self.video_opts,
            "nice": self.s.nice,
            "sched": self.s.writer_priority,
            "min_frames": self.s.min_frames,
            "lock": str(self.root / ".xrtk.lock"),
        }

    def _features(self) -> dict[str, dict[str, Any]]:
        assert self._shapes is not None
        f = dict(self.row_features)
        for key, (h, w) in zip(self.video_keys, self._shapes):
            f[key] = feat.video_feature(
                h,
                w,
                self.fps,
                self.codec,
                {
                    "crf": self.video_opts["crf"],
                    "g": self.video_opts["gop"],
                    "preset": self.video_opts["preset"],
                },
            )
        f.update({k: dict(v) for k, v in feat.DEFAULT_FEATURES.items()})
        return f

    def _configure(self) -> None:
        """Create the ring and tell the writer the full feature set (needs the camera shapes)."""
        from xrtk.plugins.lerobot.writer import RowLayout

        assert self._client is not None and self._shapes is not None
        features = self._features()
        self._layout = RowLayout(features)
        spec = self._client.create_ring(self.s.queue_frames, self._layout.nf, self._layout.ni, self._shapes)
        meta = {
            "xrtk_version": _version(),
            "robot": self.desc.name,
            "joint_names": list(self.desc.joint_names),
            "pipeline_file": getattr(self.ctx, "pipeline_file", ""),
            "control_rate_hz": self.ctx.rate_hz,
            "frame_mapping": {
                "rotation": self.ctx.mapping.rotation.tolist(),
                "translation": self.ctx.mapping.translation.tolist(),
            },
            "cameras": list(self.cameras),
            "xr_pose_convention": "x, y, z, qx, qy, qz, qw; OpenXR headset frame",
            "action": "joint position targets sent to the robot (after the safety layer)",
        }
        self._client.send(
            ("configure", {"features": features, "cameras": self.video_keys, "xrtk_meta": meta}, spec)
        )
        self._configured = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self._connected:
            return
        with self._lock:
            self._stop_locked("end" if self.s.save_on_exit else "discard")
        self._q.put(("close",))
        self._wait_packer()
        self._finish_writer()
        if self._tty:
            sys.stderr.write("\n")
        if self.s.progress:
            log.info(
                "recorder: %d episodes (%d frames) saved to %s, %d discarded, %d frames dropped",
                self.totals["episodes_saved"],
                self.totals["frames_saved"],
                self.root,
                self.totals["episodes_discarded"],
                self.totals["dropped_frames"],
            )

    def _wait_packer(self) -> None:
        """Join the packer while it (or the writer it waits for) makes progress; at most STALL_S without."""
        t = self._packer
        last: Any = None
        since = time.monotonic()
        while t is not None and t.is_alive():
            t.join(0.1)
            client = self._client
            mark = (self._q.qsize(), self._frames_sent, client.progress() if client is not None else None)
            if mark != last:
                last, since = mark, time.monotonic()
            elif time.monotonic() - since > STALL_S:
                log.error(
                    "recorder: the writer made no progress for %.0f s at shutdown; stopping it", STALL_S
                )
                return

    def _finish_writer(self) -> None:
        """After the packer: make sure the writer process ends, committing what it has if the packer failed."""
        client = self._client
        if client is None:
            return
        packer_done = self._packer is None or not self._packer.is_alive()
        if packer_done:
            client.end_input()  # EOF: a writer still holding an episode (the packer died) commits it
        if not packer_done or not client.wait(STALL_S):
            log.error("recorder: the writer process did not finish; killing it")
            client.kill()
            if self._packer is not None:
                self._packer.join(5.0)
        if packer_done:
            self._drain_replies(client)
        client.close()

    def _drain_replies(self, client: WriterClient) -> None:
        try:
            for msg in client.poll():
                self._on_reply(msg)
        except WriterGone:
            pass

    # -- episode control (any thread) -------------------------------------------------------------
    def start_episode(self, task: str | None = None) -> None:
        with self._lock:
            refused = self.failed
            if not refused:
                self._stop_locked("end")
                self._begin_locked(task or self._task or self.default_task)
        if refused:
            log.error("recorder: not starting an episode: %s", refused)

    def end_episode(self) -> None:
        with self._lock:
            self._stop_locked("end")

    def discard_episode(self) -> None:
        with self._lock:
            self._stop_locked("discard")

    def set_task(self, task: str) -> None:
        """The task text of the next episodes."""
        self._task = task

    def claimed_buttons(self) -> list[Any]:
        """The episode controls' buttons (``trigger`` / ``grip`` are analog, outside the button grammar: unclaimed)."""
        from xrtk.buttons import SPELLINGS, Button, ButtonClaim

        fields = (
            ("start_stop_button", "starts and ends (saves) episodes"),
            ("discard_button", "discards episodes"),
        )
        return [
            ButtonClaim(Button.parse(spec), name, purpose)
            for name, purpose in fields
            if (spec := getattr(self.s, name)) in SPELLINGS
        ]

    @property
    def recording(self) -> bool:
        return self._recording

    @property
    def episode_frames(self) -> int:
        """Grid frames of the episode in progress emitted by ``add()`` so far (0 before it begins)."""
        return self._k if self._t0 is not None else 0

    @property
    def pending_frames(self) -> int:
        """Frames ``add()`` queued that the packer has not yet handed to the writer process."""
        return self._frames_queued - self._frames_sent

    @property
    def writer_backlog(self) -> int:
        """Ring slots handed to the writer process that it has not finished with (``queue_frames`` = full)."""
        client = self._client
        if client is None:
            return 0
        consumed = client.progress()[0]
        return max(0, client.produced - consumed) if consumed >= 0 else 0

    def _begin_locked(self, task: str) -> None:
        """Request an episode: it begins at the first tick every camera has delivered by (caller holds the lock)."""
        self._task = task
        self._recording = True
        self._t0 = None
        self._wait_ns = None
        self._k = 0
        self._queue_drops = 0

    def _stop_locked(self, kind: str, interrupted: bool = False) -> None:
        """End the loop's side of the episode in progress: queue its end (or discard) for the packer."""
        if self._recording and self._t0 is not None:
            self._q.put(("end", self._gen, self._k, interrupted) if kind == "end" else ("discard", self._gen))
        self._recording = False
        self._t0 = None

    def _episode_failed(
        self, why: str, gen: int | None, queue_end: bool = False, exc: BaseException | None = None
    ) -> None:
        """A failure ended episode ``gen`` (None: whichever is in progress): log it, end the loop's side, and
        with ``auto_start`` request the next one; MAX_FAILURES in a row stop recording."""
        kind = why.split(":")[0]
        first = kind not in self._logged
        self._logged.add(kind)
        log.error(
            "recorder: %s", why, exc_info=exc if first else None
        )  # outside the lock: add() never waits on it
        with self._lock:
            self._failures += 1
            current = self._recording and self._t0 is not None and gen in (None, self._gen)
            if current and queue_end:
                self._stop_locked("end", interrupted=True)
            elif current:
                self._recording = False
                self._t0 = None
            give_up = self._failures >= MAX_FAILURES
            if current and self.s.auto_start and not give_up:
                self._begin_locked(self._task)
        if give_up:
            self._fail(f"{MAX_FAILURES} episodes in a row ended by failures (last: {why})")

    def _fail(self, why: str) -> None:
        """Stop recording for good (a failed write, a writer that cannot be started)."""
        with self._lock:
            first = not self.failed
            if first:
                self.failed = why
            self._recording = False
            self._t0 = None
        if first:
            log.error("recorder: %s; recording stopped (the robot keeps running)", why)

    # -- the control thread --------------------------------------------------------------------
    def add(self, sample: RecordSample) -> None:
        self._q.last_put_ns = sample.stamp_ns
        try:
            if sample.frame is not None and (self._start_btn or self._discard_btn):
                self._buttons(sample.frame, sample.stamp_ns)
            if not self._recording:
                return
            with self._lock:
                if self._recording:
                    self._add_locked(sample)
        except Exception as exc:  # noqa: BLE001 - the control loop must never stop for the recorder
            self._episode_failed(
                f"add() failed: {type(exc).__name__}: {exc}: the episode ends here (saved as interrupted)",
                None,
                queue_end=True,
                exc=exc,
            )

    def _add_locked(self, sample: RecordSample) -> None:
        if self._t0 is None and not self._begin(sample):
            return
        assert self._t0 is not None
        n = (sample.stamp_ns - self._t0) * self.fps // 1_000_000_000 + 1 - self._k
        if n <= 0:
            return
        if self._max_frames:
            n = min(n, self._max_frames - self._k)
        k = self._k
        self._k += n
        if self._q.qsize() > self.s.queue_frames:
            self._queue_drops += n
        else:
            cmd = sample.command
            self._q.put(
                (
                    "frame",
                    self._gen,
                    k,
                    n,
                    sample,
                    cmd.position.copy(),
                    None if cmd.base_velocity is None else np.array(cmd.base_velocity, dtype=float),
                )
            )
            self._frames_queued += 1
        if self._max_frames and self._k >= self._max_frames:
            self._stop_locked("end")
            if self.s.auto_start:
                self._begin_locked(self._task)

    def _begin(self, sample: RecordSample) -> bool:
        """Begin the requested episode at this tick if every camera has delivered a picture."""
        waiting = [c for c in self.cameras if c not in sample.images]
        if waiting:
            if self._wait_ns is None:
                self._wait_ns = sample.stamp_ns
            elif sample.stamp_ns - self._wait_ns > self.s.camera_timeout_s * 1e9:
                self._recording = False
                self.start_error = (
                    f"no episode started: camera {', '.join(waiting)} delivered no picture within "
                    f"{self.s.camera_timeout_s:g} s"
                )
                log.error("recorder: %s", self.start_error)
            return False
        self._gen += 1
        self._t0 = sample.stamp_ns
        self._wait_ns = None
        self.start_error = ""
        self.episodes_begun += 1
        self._q.put(("start", self._gen, self._task, sample))
        return True

    def _buttons(self, f: Any, stamp_ns: int) -> None:
        for i, spec in enumerate((self._start_btn, self._discard_btn)):
            if spec is None:
                continue
            pressed = _pressed(f, *spec)
            if pressed and not self._prev_btn[i] and stamp_ns - self._last_toggle > 300_000_000:
                self._last_toggle = stamp_ns
                if i == 0:
                    if self._recording:
                        self.end_episode()
                    else:
                        self.start_episode()
                else:
                    self.discard_episode()
            self._prev_btn[i] = pressed

    # -- the packer thread -----------------------------------------------------------------------
    def _pack_loop(self) -> None:
        try:
            while self._serve_one():
                pass
        except BaseException as exc:
            log.debug("recorder: packer thread stopped", exc_info=True)
            self._fail(f"the packer thread stopped ({type(exc).__name__}: {exc})")

    def _serve_one(self) -> bool:
        """Handle one queue item (or poll the writer); False once closed."""
        try:
            item = self._q.get(timeout=0.25)
        except queue.Empty:
            item = None
        if item is not None and item[0] == "close":
            self._close_writer()
            return False
        try:
            self._poll_writer()
            if item is not None:
                self._handle(item)
        except WriterGone as exc:
            self._writer_gone(str(exc))
        except Exception as exc:  # noqa: BLE001 - ends the episode in progress only
            self._packer_failed(exc)
        return True

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "frame":
            self._on_frame(*item[1:])
        elif kind == "start":
            self._on_start(*item[1:])
        elif kind in ("end", "discard"):
            self._on_stop(item)

    def _on_start(self, gen: int, task: str, sample: RecordSample) -> None:
        self._pk = pk = _PackerEpisode(gen=gen, skip=bool(self.failed), started=time.monotonic())
        if pk.skip:
            return
        if self._client is None:
            self._restart_writer()
        if self._client is None:  # it could not be started: recording has stopped
            pk.skip = True
            return
        if not self._configured:
            self._shapes = [tuple(sample.images[c].image.shape[:2]) for c in self.cameras]  # type: ignore[misc]
            self._configure()
        assert self._client is not None
        self._client.send(("start", task, gen))
        self._current_task = task

    def _on_stop(self, item: tuple) -> None:
        pk = self._pk
        if pk.skip or item[1] != pk.gen or self.failed:
            return
        pk.skip = True
        assert self._client is not None
        if item[0] == "end":
            _, _, frames, interrupted = item
            self._client.send(
                ("end", {**pk.counters, "frames": frames, "interrupted": interrupted}, self.s.min_frames)
            )
        else:
            self._client.send(("discard",))

    def _on_frame(
        self, gen: int, k: int, n: int, sample: RecordSample, cmd_pos: np.ndarray, cmd_base: np.ndarray | None
    ) -> None:
        try:
            pk = self._pk
            if pk.skip or gen != pk.gen or self.failed:
                return
            values = self._values(sample, cmd_pos, cmd_base, n)
            self._ship(k, n, values, sample.images)
            pk.frames = k + n
            self._progress(pk)
        finally:
            self._frames_sent += 1

    def _values(
        self, sample: RecordSample, cmd_pos: np.ndarray, cmd_base: np.ndarray | None, n: int
    ) -> dict[str, np.ndarray]:
        """The row of one sample (robot and XR features); counts tracking loss and XR data that cannot be stored."""
        st = sample.state
        if self.base:
            bv = st.base_velocity if st.base_velocity is not None else np.zeros(3)
            state = np.concatenate([st.position, bv])
            vel = np.concatenate([st.velocity, np.zeros(3)])
            action = np.concatenate([cmd_pos, cmd_base if cmd_base is not None else np.zeros(3)])
        else:
            state, vel, action = st.position, st.velocity, cmd_pos
        values = {"observation.state": state, "observation.velocity": vel, "action": action}
        problems: list[str] = []
        values.update(feat.pack_xr(sample.frame, sample.stamp_ns, self.s.record_body, problems))
        c = self._pk.counters
        c["repeated_frames"] += n - 1
        status, age_us = values["xr.status"], values["xr.time"][1]
        if age_us < 0 or age_us > self.s.tracking_timeout_s * 1e6:
            c["tracking_lost_frames"] += n
        elif status[6] == INPUT_HANDS and not (
            status[3]
            and status[4]
            and values["xr.left_hand.state"][0] > 0.5
            and values["xr.right_hand.state"][0] > 0.5
        ):
            c["hand_tracking_lost_frames"] += n
        if problems:
            c["invalid_xr_frames"] += n
            if "invalid_xr" not in self._logged:
                self._logged.add("invalid_xr")
                log.warning(
                    "recorder: XR data that cannot be stored (%s): stored as absent, counted in "
                    "xrtk/invalid_xr_frames (logged once)",
                    "; ".join(problems[:3]),
                )
        return values

    def _ship(self, k: int, n: int, values: dict[str, np.ndarray], images: dict[str, Any]) -> None:
        """Row and images into a ring slot and the slot to the writer (a full ring: the row alone, images dropped)."""
        client, c = self._client, self._pk.counters
        assert client is not None
        slot = client.take_slot()
        if slot is None:
            rowf = np.zeros(self._layout.nf)
            rowi = np.zeros(self._layout.ni, dtype=np.int64)
            self._layout.fill(rowf, rowi, values)
            c["dropped_frames"] += 1
            client.send(("frame", k, n, None, rowf, rowi))
            return
        ring = client.ring
        assert ring is not None
        ring.rowf(slot)[:] = 0
        ring.rowi(slot)[:] = 0
        self._layout.fill(ring.rowf(slot), ring.rowi(slot), values)
        missing = 0
        for i, cam in enumerate(self.cameras):
            vf = images.get(cam)
            if vf is None:
                missing |= 1 << i
                continue
            img, dst = vf.image, ring.image(slot, i)
            if img.shape != dst.shape:
                import cv2

                img = cv2.resize(np.ascontiguousarray(img[..., :3]), (dst.shape[1], dst.shape[0]))
            np.copyto(dst, img)
        if missing:
            c["missing_camera_frames"] += n
        client.send(("frame", k, n, slot, missing))

    def _packer_failed(self, exc: Exception) -> None:
        """An exception in the packer: the writer commits what it has of the episode, the loop ends it."""
        pk = self._pk
        if not pk.skip and self._client is not None:
            pk.skip = True
            try:
                self._client.send(
                    ("end", {**pk.counters, "frames": 0, "interrupted": True}, self.s.min_frames)
                )
            except WriterGone as gone:
                self._writer_gone(str(gone))
                return
        self._episode_failed(
            f"packing failed: {type(exc).__name__}: {exc}: the episode ends here (saved as "
            "interrupted; earlier episodes are not touched)",
            pk.gen,
            exc=exc,
        )

    def _writer_gone(self, how: str) -> None:
        """The writer process died: its episode is lost (earlier ones are committed); start a new writer."""
        client, self._client = self._client, None
        self._configured = False
        if client is not None:
            client.kill()
            client.close()
        self.writer_episode = None
        if self._closed:
            log.error("recorder: the writer process died at shutdown (%s)", how)
            return
        self._pk.skip = True
        self._episode_failed(
            f"the writer process died: {how}: the episode it was writing is lost (earlier "
            "episodes are not touched); starting a new writer process",
            self._pk.gen,
        )
        if not self.failed:
            self._restart_writer()

    def _restart_writer(self) -> None:
        if self._closed:
            return
        try:
            self._lock_fh = lock_folder(self.root)
            try:
                self._open_dataset()  # drops the lost episode's files
                self._client = WriterClient.spawn(self._writer_cfg(), self._lock_fh)
            finally:
                release_lock(self._lock_fh)
            if self._shapes is not None:
                self._configure()
        except (DeviceError, WriterGone, OSError) as exc:
            self._fail(f"cannot start a new writer process: {exc}")

    def _close_writer(self) -> None:
        """Tell the writer to finish, and wait for it (close() bounds the wait)."""
        try:
            client = self._client
            if client is None:
                return
            client.send(("close",))
            while True:
                for msg in client.poll(0.2):
                    self._on_reply(msg)
                    if msg[0] == "closed":
                        return
        except WriterGone as exc:
            self._writer_gone(str(exc))
        except Exception:
            log.exception("recorder: error while closing the writer")

    def _poll_writer(self) -> None:
        if self._client is not None:
            for msg in self._client.poll():
                self._on_reply(msg)

    def _on_reply(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "started":
            self.writer_episode = self._episode_index = msg[1]
            if self.s.progress and not self._tty:
                log.info("recorder: episode %d started (task %r)", msg[1], self._current_task)
        elif kind == "saved":
            self._saved(msg[1])
        elif kind == "discarded":
            self.writer_episode = None
            self.totals["episodes_discarded"] += 1
            if self.s.progress:
                self._line_end()
                log.info(
                    "recorder: episode %s discarded (%s)", msg[1].get("episode_index"), msg[1].get("reason")
                )
        elif kind == "interrupted":
            self._writer_interrupted(msg[1], msg[2])
        elif kind == "error":
            self._line_end()
            self._fail(f"cannot write the dataset at {self.root}: {msg[1]}")

    def _saved(self, r: dict[str, Any]) -> None:
        self.writer_episode = None
        self.saved.append(r)
        self.totals["episodes_saved"] += 1
        self.totals["frames_saved"] += r["length"]
        self.totals["episodes_interrupted"] += int(bool(r.get("interrupted")))
        for name, v in r.get("counters", {}).items():
            self.totals[name] = self.totals.get(name, 0) + int(v)
        self._episode_index = r["episode_index"] + 1
        if not r.get("interrupted"):
            self._failures = 0
        if self.s.progress:
            self._line_end()
            log.info(
                "recorder: saved episode %d (%d frames, %.1f s, %d dropped)%s",
                r["episode_index"],
                r["length"],
                r["length"] / self.fps,
                r.get("counters", {}).get("dropped_frames", 0),
                " (interrupted)" if r.get("interrupted") else "",
            )

    def _writer_interrupted(self, r: dict[str, Any], why: str) -> None:
        """The writer process hit an exception in an episode: it saved what it had (or could not)."""
        if r.get("saved"):
            self._saved(r)
            what = f"saved as interrupted with {r['length']} frames"
        else:
            self.writer_episode = None
            what = f"lost ({r.get('reason', '?')})"
        gen = r.get("gen", self._pk.gen)
        if gen == self._pk.gen:
            self._pk.skip = True
        self._episode_failed(
            f"the writer process failed: {why}: episode {r.get('episode_index', '?')} {what}; "
            "earlier episodes are not touched",
            gen,
        )

    def _line_end(self) -> None:
        if self._tty and self._last_progress:
            sys.stderr.write("\n")
            self._last_progress = 0.0

    def _progress(self, pk: _PackerEpisode) -> None:
        if not self._tty:
            return
        now = time.monotonic()
        if now - self._last_progress < 0.5:
            return
        self._last_progress = now
        frames, c = pk.frames, pk.counters
        sys.stderr.write(
            f"\r[rec] episode {self._episode_index}  {frames} frames  {frames / self.fps:6.1f} s  "
            f"dropped {c['dropped_frames'] + self._queue_drops}  tracking lost "
            f"{c['tracking_lost_frames']}  saved {self.totals['episodes_saved']}  task: {self._task[:40]}   "
        )
        sys.stderr.flush()

    def _keyboard_loop(self) -> None:
        try:
            for line in sys.stdin:
                self._keyboard_command(line.strip())
                if self._closed:
                    return
        except Exception:
            log.exception("recorder: terminal control stopped")

    def _keyboard_command(self, cmd: str) -> None:
        if cmd in ("", "s"):
            if self._recording:
                self.end_episode()
            else:
                self.start_episode()
        elif cmd == "d":
            self.discard_episode()
        elif cmd.startswith("t "):
            self.set_task(cmd[2:].strip())
            log.info("recorder: task for the next episodes: %r", self._task)

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {"root": str(self.root), "recording": self._recording, **self.totals}
        if self.failed or self.start_error:
            h["error"] = self.failed or self.start_error
        return h


def _pressed(f: Any, side: str, name: str) -> bool:
    """Whether button ``name`` of controller ``side`` is down (analog ones above 0.5); False for odd values."""
    try:
        c = f.left if side == "left" else f.right
        return c is not None and float(getattr(c, name, False)) > 0.5
    except (TypeError, ValueError, AttributeError, OverflowError):
        return False


def _remove_stale_rings() -> None:
    """Shared-memory rings of recorders that died before their writer attached (file name holds the pid)."""
    base = Path("/dev/shm")
    if not base.is_dir():
        return
    for p in base.glob("xrtk-rec-*"):
        try:
            pid = int(p.name.split("-")[2])
        except (IndexError, ValueError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            try:
                p.unlink()
            except OSError:
                pass
        except PermissionError:
            pass


def _version() -> str:
    try:
        from xrtk import __version__

        return str(__version__)
    except ImportError:  # pragma: no cover
        return ""


@hookimpl
def xrtk_recorders() -> list[Plugin]:
    return [
        Plugin(
            "lerobot",
            LeRobotRecorder,
            LeRobotRecorderSettings,
            "LeRobotDataset v3.0 (parquet + one MP4 per camera) with the raw XR stream; encodes in a separate process",
        )
    ]
