"""Recorder ``lerobot``: demonstrations straight into a LeRobotDataset v3.0, off the control thread.

Three stages, so the control loop never waits for the disk:

1. ``add()`` (control thread, once per tick): reads two buttons, decides whether a dataset frame
   is due on the episode's 1/fps grid, and if so puts a reference to the sample (plus a copy of
   the 14-odd command values) on an in-memory queue. A few microseconds; never blocks; if the queue
   is full (the packer is starved) the frame is counted as dropped.
2. the packer thread packs state, action and the XR stream into a row and copies the camera images
   into a shared-memory ring slot (numpy copies release the GIL), then sends the slot number.
3. the writer process (``python -m xrtk.plugins.lerobot.writer``, niced) encodes one MP4 per camera,
   writes the parquet and commits the episode's metadata. A full ring means the images of that
   frame are dropped (the previous image is repeated, so video and parquet keep the same length).

Episode control: controller buttons (default B = start/stop, right stick click = discard), the
terminal (Enter or ``s`` start/stop, ``d`` discard, ``t TEXT`` sets the task) and the API.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import subprocess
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
from xrtk.types import INPUT_HANDS

log = logging.getLogger("xrtk.recorder")

BUTTONS = ("primary", "secondary", "axis_click", "menu", "trigger", "grip")
DEFAULT_PRESET = {"h264": "ultrafast", "hevc": "ultrafast", "av1": "12"}
DEFAULT_CRF = {"h264": 23, "hevc": 28, "av1": 30}


def _button_spec(spec: str) -> tuple[str, str] | None:
    if not spec:
        return None
    side, _, name = spec.partition(".")
    if side not in ("left", "right") or name not in BUTTONS:
        raise ValueError(f"button {spec!r}: expected SIDE.BUTTON with SIDE left or right and BUTTON one of "
                         f"{', '.join(BUTTONS)} (e.g. right.secondary is B)")
    return side, name


@dataclass
class LeRobotRecorderSettings:
    """Where and how to record. Paths relative to the current directory; times in seconds."""

    root: str = field(default="datasets/xrtk", metadata={"doc": "dataset folder (created; appended to if it exists)"})
    fps: int = field(default=50, metadata={"doc": "dataset frame rate (frames on an exact 1/fps grid)", "min": 1, "max": 1000})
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
    auto_start: bool = field(default=False, metadata={"doc": "start an episode on the first tick (unattended runs)"})
    episode_s: float = field(default=0.0, metadata={"doc": "end each episode after this long, and with auto_start begin the next (0: no limit)", "min": 0.0})
    min_frames: int = field(default=5, metadata={"doc": "shorter episodes are discarded", "min": 1})
    save_on_exit: bool = field(default=True, metadata={"doc": "save the episode in progress when the run stops (else discard)"})
    start_stop_button: str = field(default="right.secondary", metadata={"doc": "toggles recording (B); empty: none"})
    discard_button: str = field(default="right.axis_click", metadata={"doc": "discards the episode in progress; empty: none"})
    keyboard: bool = field(default=True, metadata={"doc": "episode control from the terminal when stdin is a TTY"})
    progress: bool = field(default=True, metadata={"doc": "live progress line on stderr (TTY) / log lines"})
    queue_frames: int = field(
        default=100, metadata={"doc": "frames buffered between the loop and the writer", "min": 4}
    )
    tracking_timeout_s: float = field(
        default=0.1, metadata={"doc": "XR data older than this counts as tracking lost", "min": 0.0}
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
                raise ValueError(f"cameras: no video source named {', '.join(missing)}; "
                                 f"the pipeline has: {', '.join(names) or '(no video sources)'}")
            names = tuple(settings.cameras)
        self.cameras = names
        self.video_keys = [f"observation.images.{c}" for c in names]
        self.codec = settings.codec
        self.video_opts = {"codec": settings.codec, "crf": settings.crf or DEFAULT_CRF[settings.codec],
                           "gop": settings.gop, "preset": settings.preset or DEFAULT_PRESET[settings.codec]}
        self.row_features = {**feat.robot_features(desc.joint_names, self.base), **feat.xr_features(settings.record_body)}
        self._start_btn = _button_spec(settings.start_stop_button)
        self._discard_btn = _button_spec(settings.discard_button)
        self._prev_btn = [False, False]
        self._last_toggle = 0
        self._lock = threading.Lock()
        self._q = PolledQueue(int(1e9 / max(ctx.rate_hz, 1.0)))
        self._recording = False
        self._episode_frames = 0
        self._t0: int | None = None
        self._k = 0
        self._task = self.default_task
        self._max_frames = round(settings.episode_s * self.fps) if settings.episode_s > 0 else 0
        self._shapes: list[tuple[int, int]] | None = None
        self._counters = self._new_counters()
        self.failed = ""
        self.totals = {"episodes_saved": 0, "frames_saved": 0, "episodes_discarded": 0, "dropped_frames": 0,
                       "repeated_frames": 0, "tracking_lost_frames": 0}
        self.saved: list[dict[str, Any]] = []
        self._proc: subprocess.Popen | None = None
        self._conn_out: Any = None
        self._conn_in: Any = None
        self._packer: threading.Thread | None = None
        self._ring: Any = None
        self._produced = 0
        self._configured = False
        self._closed = False
        self._connected = False
        self._lock_fh: Any = None
        self._episode_index = 0
        self._current_task = ""
        self._last_progress = 0.0
        self._tty = False
        self.loop: Any = None

    @staticmethod
    def _new_counters() -> dict[str, int]:
        return {"dropped_frames": 0, "repeated_frames": 0, "tracking_lost_frames": 0,
                "hand_tracking_lost_frames": 0, "missing_camera_frames": 0}

    # -- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        import fcntl

        root = self.root
        try:
            root.mkdir(parents=True, exist_ok=True)
            probe = root / f".xrtk-probe-{os.getpid()}"
            probe.write_bytes(b"x")
            probe.unlink()
        except OSError as exc:
            raise DeviceError(f"recorder: cannot write the dataset folder {root}: {exc.strerror or exc}") from None
        self._lock_fh = open(root / ".xrtk.lock", "a+")  # noqa: SIM115
        try:
            fcntl.flock(self._lock_fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_fh.close()
            raise DeviceError(f"recorder: another recorder is writing to {root}") from None
        try:
            self._connect_locked()
        except BaseException:
            self._kill_writer()
            if self._lock_fh is not None:
                self._lock_fh.close()
                self._lock_fh = None
            raise

    def _connect_locked(self) -> None:
        root = self.root
        _remove_stale_rings()
        try:
            report = layout.recover(root)
        except Exception as exc:  # noqa: BLE001
            raise DeviceError(f"recorder: {root} holds a dataset that cannot be read: {exc}") from None
        if report["removed"]:
            log.warning("recorder: dropped an unfinished episode from a previous run (%d files removed)",
                        len(report["removed"]))
        info = layout.read_info(root)
        self._episode_index = len(layout.read_episodes(root))
        if info is not None:
            self._check_compatible(info)
            self._shapes = [tuple(info["features"][k]["shape"][:2]) for k in self.video_keys]  # type: ignore[misc]
        elif self.ctx.video is not None:
            shapes = []
            for c in self.cameras:
                try:
                    h, w = self.ctx.video.sources[c].shape
                    shapes.append((int(h), int(w)))
                except (NotImplementedError, AttributeError, TypeError, ValueError):
                    break
            if len(shapes) == len(self.cameras):
                self._shapes = shapes
        self._start_writer()
        self._connected = True
        if self._shapes is not None:
            self._configure()
        self._packer = threading.Thread(target=self._pack_loop, name="xrtk-recorder-packer", daemon=True)
        self._packer.start()
        self._tty = bool(self.s.progress and sys.stderr.isatty())
        if self.s.keyboard and sys.stdin is not None and sys.stdin.isatty():
            threading.Thread(target=self._keyboard_loop, name="xrtk-recorder-keys", daemon=True).start()
            log.info("recorder: Enter/s = start/stop, d = discard, t TEXT = task; on the controller %s = start/stop, "
                     "%s = discard", self.s.start_stop_button or "-", self.s.discard_button or "-")
        if self.s.auto_start:
            self.start_episode()

    def bind(self, loop: Any) -> None:
        self.loop = loop

    def _check_compatible(self, info: dict[str, Any]) -> None:
        problems = []
        if int(info.get("fps", 0)) != self.fps:
            problems.append(f"fps {info.get('fps')} (this recorder: {self.fps})")
        have = info.get("features", {})
        for key, f in self.row_features.items():
            if key not in have or list(have[key]["shape"]) != list(f["shape"]) or have[key].get("names") != f["names"]:
                problems.append(f"feature {key} differs or is missing")
                break
        vids = layout.video_keys(have)
        if sorted(vids) != sorted(self.video_keys):
            problems.append(f"cameras {', '.join(vids) or '-'} (this pipeline: {', '.join(self.video_keys) or '-'})")
        if problems:
            raise DeviceError(f"recorder: {self.root} is a dataset with " + "; ".join(problems)
                              + ": record into another root")

    def _start_writer(self) -> None:
        from multiprocessing.connection import Connection

        r1, w1 = os.pipe()  # recorder -> writer
        r2, w2 = os.pipe()  # writer -> recorder
        env = dict(os.environ)
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "xrtk.plugins.lerobot.writer", str(r1), str(w2)],
                                          pass_fds=(r1, w2), env=env, stdin=subprocess.DEVNULL)
        finally:
            os.close(r1)
            os.close(w2)
        self._conn_out = Connection(w1, readable=False)
        self._conn_in = Connection(r2, writable=False)
        cfg = {
            "root": str(self.root),
            "fps": self.fps,
            "robot_type": self.s.robot_type or self.desc.name,
            "video": self.video_opts,
            "nice": self.s.nice,
            "sched": self.s.writer_priority,
            "min_frames": self.s.min_frames,
            "lock": str(self.root / ".xrtk.lock"),
        }
        self._conn_out.send(cfg)
        # hand the dataset lock to the writer (it keeps it even if this process dies)
        import fcntl

        fcntl.flock(self._lock_fh.fileno(), fcntl.LOCK_UN)
        self._lock_fh.close()
        self._lock_fh = None
        if not self._conn_in.poll(60):
            self._kill_writer()
            raise DeviceError("recorder: the writer process did not start within 60 s")
        msg = self._conn_in.recv()
        if msg[0] != "ready":
            self._kill_writer()
            raise DeviceError(f"recorder: the writer process failed to start: {msg[1]}")

    def _kill_writer(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)

    def _features(self) -> dict[str, dict[str, Any]]:
        assert self._shapes is not None
        f = dict(self.row_features)
        for key, (h, w) in zip(self.video_keys, self._shapes):
            f[key] = feat.video_feature(h, w, self.fps, self.codec,
                                        {"crf": self.video_opts["crf"], "g": self.video_opts["gop"],
                                         "preset": self.video_opts["preset"]})
        f.update({k: dict(v) for k, v in feat.DEFAULT_FEATURES.items()})
        return f

    def _configure(self) -> None:
        """Create the ring and tell the writer the full feature set (needs the camera shapes)."""
        from xrtk.plugins.lerobot.writer import Ring, RowLayout

        features = self._features()
        self._layout = RowLayout(features)
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        import tempfile

        fd, path = tempfile.mkstemp(prefix=f"xrtk-rec-{os.getpid()}-", dir=shm)
        os.close(fd)
        os.unlink(path)
        assert self._shapes is not None
        self._ring = Ring(path, self.s.queue_frames, self._layout.nf, self._layout.ni, self._shapes, create=True)
        meta = {"xrtk_version": _version(), "robot": self.desc.name, "joint_names": list(self.desc.joint_names),
                "pipeline_file": getattr(self.ctx, "pipeline_file", ""), "control_rate_hz": self.ctx.rate_hz,
                "frame_mapping": {"rotation": self.ctx.mapping.rotation.tolist(),
                                  "translation": self.ctx.mapping.translation.tolist()},
                "cameras": list(self.cameras), "xr_pose_convention": "x, y, z, qx, qy, qz, qw; OpenXR headset frame",
                "action": "joint position targets sent to the robot (after the safety layer)"}
        self._send(("configure", {"features": features, "cameras": self.video_keys, "xrtk_meta": meta},
                    self._ring.spec()))
        self._configured = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self._connected:
            self._kill_writer()
            return
        with self._lock:
            if self._recording:
                self._recording = False
                if self._t0 is not None:
                    self._q.put(("end", self._end_counters()) if self.s.save_on_exit else ("discard", None))
        self._q.put(("close",))
        if self._packer is not None:
            self._packer.join(timeout=300)
        if self._proc is not None:
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                log.error("recorder: the writer process did not finish; killing it")
                self._kill_writer()
        for c in (self._conn_out, self._conn_in):
            try:
                c.close()
            except (OSError, AttributeError):
                pass
        if self._ring is not None:
            self._ring.close()
        if self._tty:
            sys.stderr.write("\n")
        if self.s.progress:
            log.info("recorder: %d episodes (%d frames) saved to %s, %d discarded, %d frames dropped",
                     self.totals["episodes_saved"], self.totals["frames_saved"], self.root,
                     self.totals["episodes_discarded"], self.totals["dropped_frames"])

    # -- episode control (any thread) -------------------------------------------------------------
    def start_episode(self, task: str | None = None) -> None:
        with self._lock:
            if self.failed:
                log.error("recorder: not starting an episode: %s", self.failed)
                return
            if self._recording:
                self._recording = False
                if self._t0 is not None:
                    self._q.put(("end", self._end_counters()))
            self._task = task or self._task or self.default_task
            self._recording = True
            self._t0 = None
            self._k = 0
            self._counters = self._new_counters()

    def end_episode(self) -> None:
        with self._lock:
            if self._recording:
                self._recording = False
                if self._t0 is not None:
                    self._q.put(("end", self._end_counters()))

    def _end_counters(self) -> dict[str, int]:
        """What the loop side knows at the end of an episode (``frames``: grid points emitted)."""
        return {**self._counters, "frames": self._k}

    def discard_episode(self) -> None:
        with self._lock:
            if self._recording:
                self._recording = False
                if self._t0 is not None:
                    self._q.put(("discard", None))

    def set_task(self, task: str) -> None:
        """The task text of the next episodes."""
        self._task = task

    @property
    def recording(self) -> bool:
        return self._recording

    # -- the control thread --------------------------------------------------------------------
    def add(self, sample: RecordSample) -> None:
        self._q.last_put_ns = sample.stamp_ns
        f = sample.frame
        if f is not None:
            self._buttons(f, sample.stamp_ns)
        if not self._recording:
            return
        with self._lock:
            if not self._recording:
                return
            if self._t0 is None:
                if self._shapes is None and not all(c in sample.images for c in self.cameras):
                    return  # wait for every camera's first frame (their sizes fix the dataset's)
                self._t0 = sample.stamp_ns
                self._q.put(("start", self._task, sample))
            n = (sample.stamp_ns - self._t0) * self.fps // 1_000_000_000 + 1 - self._k
            if n <= 0:
                return
            if self._max_frames:
                n = min(n, self._max_frames - self._k)
            k = self._k
            self._k += n
            if n > 1:
                self._counters["repeated_frames"] += n - 1
            if self._q.qsize() > self.s.queue_frames:
                self._counters["dropped_frames"] += n
            else:
                cmd = sample.command
                self._q.put(("frame", k, n, sample, cmd.position.copy(),
                             None if cmd.base_velocity is None else np.array(cmd.base_velocity, dtype=float)))
            if self._max_frames and self._k >= self._max_frames:
                self._recording = False
                self._q.put(("end", self._end_counters()))
                if self.s.auto_start:
                    self._recording = True
                    self._t0 = None
                    self._k = 0
                    self._counters = self._new_counters()

    def _buttons(self, f: Any, stamp_ns: int) -> None:
        for i, spec in enumerate((self._start_btn, self._discard_btn)):
            if spec is None:
                continue
            c = f.left if spec[0] == "left" else f.right
            v = getattr(c, spec[1], False) if c is not None else False
            pressed = bool(v > 0.5) if isinstance(v, float) else bool(v)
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
    def _send(self, msg: tuple) -> None:
        try:
            self._conn_out.send(msg)
        except OSError as exc:
            self._fail(f"the writer process is gone ({exc.strerror or exc})")

    def _fail(self, why: str) -> None:
        if not self.failed:
            self.failed = why
            log.error("recorder: %s; recording stopped (the robot keeps running)", why)
        with self._lock:
            self._recording = False

    def _pack_loop(self) -> None:
        ep_counters: dict[str, int] = {}
        ep_start = 0.0
        frames = 0
        while True:
            try:
                item = self._q.get(timeout=0.25)
            except queue.Empty:
                item = None
            self._poll_writer()
            if item is None:
                continue
            kind = item[0]
            if self.failed and kind not in ("close",):
                continue
            if kind == "frame":
                _, k, n, sample, cmd_pos, cmd_base = item
                self._pack_frame(k, n, sample, cmd_pos, cmd_base, ep_counters)
                frames = k + n
                self._progress(frames, ep_start, ep_counters)
            elif kind == "start":
                _, task, sample = item
                if not self._configured:
                    self._shapes = [tuple(sample.images[c].image.shape[:2]) for c in self.cameras]  # type: ignore[misc]
                    self._configure()
                ep_counters = self._new_counters()
                ep_start = time.monotonic()
                frames = 0
                self._send(("start", task))
                self._current_task = task
            elif kind in ("end", "discard"):
                if kind == "end":
                    c = dict(item[1])
                    for key, v in ep_counters.items():
                        c[key] = c.get(key, 0) + v
                    self._send(("end", c, self.s.min_frames))
                else:
                    self._send(("discard",))
            elif kind == "close":
                self._send(("close",))
                deadline = time.monotonic() + 300
                while self._proc is not None and self._proc.poll() is None and time.monotonic() < deadline:
                    if self._poll_writer(timeout=0.2) == "closed":
                        break
                self._poll_writer()
                return

    def _pack_frame(self, k: int, n: int, sample: RecordSample, cmd_pos: np.ndarray, cmd_base: np.ndarray | None,
                    counters: dict[str, int]) -> None:
        st = sample.state
        if self.base:
            bv = st.base_velocity if st.base_velocity is not None else np.zeros(3)
            state = np.concatenate([st.position, bv])
            vel = np.concatenate([st.velocity, np.zeros(3)])
            action = np.concatenate([cmd_pos, cmd_base if cmd_base is not None else np.zeros(3)])
        else:
            state, vel, action = st.position, st.velocity, cmd_pos
        values = {"observation.state": state, "observation.velocity": vel, "action": action}
        f = sample.frame
        values.update(feat.pack_xr(f, sample.stamp_ns, self.s.record_body))
        if f is None or (sample.stamp_ns - f.recv_ns) > self.s.tracking_timeout_s * 1e9:
            counters["tracking_lost_frames"] += n
        elif f.input_mode == INPUT_HANDS:
            for h in (f.left_hand, f.right_hand):
                if h is None or not h.active:
                    counters["hand_tracking_lost_frames"] += n
                    break
        ring = self._ring
        missing = 0
        if ring is not None and self._produced - int(ring.consumed[0]) < ring.nslots:
            slot = self._produced
            self._produced += 1
            ring.rowf(slot)[:] = 0
            ring.rowi(slot)[:] = 0
            self._layout.fill(ring.rowf(slot), ring.rowi(slot), values)
            for c, cam in enumerate(self.cameras):
                vf = sample.images.get(cam)
                if vf is None:
                    missing |= 1 << c
                    counters["missing_camera_frames"] += 1
                    continue
                img = vf.image
                dst = ring.image(slot, c)
                if img.shape != dst.shape:
                    import cv2

                    img = cv2.resize(np.ascontiguousarray(img[..., :3]), (dst.shape[1], dst.shape[0]))
                np.copyto(dst, img)
            self._send(("frame", k, n, slot, missing))
        else:
            rowf = np.zeros(self._layout.nf)
            rowi = np.zeros(self._layout.ni, dtype=np.int64)
            self._layout.fill(rowf, rowi, values)
            self._send(("frame", k, n, None, rowf, rowi))
            counters["dropped_frames"] += 1

    def _poll_writer(self, timeout: float = 0.0) -> str | None:
        last = None
        try:
            while self._conn_in.poll(timeout):
                timeout = 0.0
                msg = self._conn_in.recv()
                last = msg[0]
                if msg[0] == "started":
                    self._episode_index = msg[1]
                    if self.s.progress and not self._tty:
                        log.info("recorder: episode %d started (task %r)", msg[1], self._current_task)
                elif msg[0] == "saved":
                    r = msg[1]
                    self.saved.append(r)
                    self.totals["episodes_saved"] += 1
                    self.totals["frames_saved"] += r["length"]
                    self.totals["dropped_frames"] += r.get("dropped_frames", 0)
                    self._episode_index = r["episode_index"] + 1
                    if self.s.progress:
                        self._line_end()
                        log.info("recorder: saved episode %d (%d frames, %.1f s, %d dropped)", r["episode_index"],
                                 r["length"], r["length"] / self.fps, r.get("dropped_frames", 0))
                elif msg[0] == "discarded":
                    self.totals["episodes_discarded"] += 1
                    if self.s.progress:
                        self._line_end()
                        log.info("recorder: episode %s discarded (%s)", msg[1].get("episode_index"),
                                 msg[1].get("reason"))
                elif msg[0] == "error":
                    self._line_end()
                    self._fail(f"cannot write the dataset at {self.root}: {msg[1]}")
                elif msg[0] == "closed":
                    return "closed"
        except (EOFError, OSError):
            if not self._closed or (self._proc is not None and self._proc.poll() not in (0, None)):
                self._fail("the writer process died")
            return "closed"
        return last

    def _line_end(self) -> None:
        if self._tty and self._last_progress:
            sys.stderr.write("\n")
            self._last_progress = 0.0

    def _progress(self, frames: int, ep_start: float, counters: dict[str, int]) -> None:
        if not self._tty:
            return
        now = time.monotonic()
        if now - self._last_progress < 0.5:
            return
        self._last_progress = now
        dropped = counters["dropped_frames"] + self._counters["dropped_frames"]
        sys.stderr.write(f"\r[rec] episode {self._episode_index}  {frames} frames  {frames / self.fps:6.1f} s  "
                         f"dropped {dropped}  tracking lost {counters['tracking_lost_frames']}  "
                         f"saved {self.totals['episodes_saved']}  task: {self._task[:40]}   ")
        sys.stderr.flush()

    def _keyboard_loop(self) -> None:
        for line in sys.stdin:
            cmd = line.strip()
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
            if self._closed:
                return

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {"root": str(self.root), "recording": self._recording, **self.totals}
        h["dropped_frames"] = self.totals["dropped_frames"]
        if self.failed:
            h["error"] = self.failed
        return h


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
    return [Plugin("lerobot", LeRobotRecorder, LeRobotRecorderSettings,
                   "LeRobotDataset v3.0 (parquet + one MP4 per camera) with the raw XR stream; encodes in a separate process")]
