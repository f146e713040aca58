"""``xrtk bench record``: the control loop with and without the lerobot recorder, side by side.

Default load (the paper's VLA data collection): a 14-joint arm pair at the control rate, the
synthetic operator, three 424x240 cameras at 50 fps, recorded at 50 fps for ``--duration`` seconds
(5 minutes) in 20 s episodes. The same pipeline runs first without and then with the recorder;
the table gives tick times, overruns, frames recorded and dropped. ``--pipeline P`` benchmarks a
real pipeline (its robot, control modes and cameras) instead of the built-in kinematic arm.
"""

from __future__ import annotations

import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from xrtk.hookspecs import Benchmark, Plugin, hookimpl
from xrtk.interfaces import ControlMode, RobotBackend, VideoFrame, VideoSource
from xrtk.types import RobotCommand, RobotDescription, RobotState


@dataclass
class _ArmSettings:
    joints: int = 14


class _BenchArm(RobotBackend):
    """A kinematic dual arm (7 joints a side): first-order tracking of its targets."""

    def __init__(self, settings: _ArmSettings, ctx: Any = None):
        n = settings.joints
        names = tuple(f"{'left' if i < n // 2 else 'right'}_joint_{i % (n // 2 or 1)}" for i in range(n))
        self._desc = RobotDescription("bench_dual_arm", names, np.full(n, -3.0), np.full(n, 3.0), np.full(n, 3.0))
        self.q = np.zeros(n)
        self.v = np.zeros(n)

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def read(self) -> RobotState:
        return RobotState(self._desc.joint_names, self.q.copy(), self.v.copy(), time.monotonic_ns())

    def write(self, command: RobotCommand) -> None:
        step = 0.5 * (command.position - self.q)
        self.v = step * 90.0
        self.q = self.q + step


@dataclass
class _ModeSettings:
    pass


class _BenchMode(ControlMode):
    """Each arm's joints follow its controller's position, grip and trigger (a cheap stand-in for IK)."""

    def __init__(self, settings: _ModeSettings, ctx: Any):
        self.names = ctx.description.joint_names
        self.n = len(self.names)

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return self.names

    def update(self, frame: Any, state: RobotState, command: RobotCommand, dt: float) -> None:
        if frame is None or frame.left is None or frame.right is None:
            return
        half = self.n // 2
        for side, c in ((0, frame.left), (1, frame.right)):
            v = np.concatenate([c.pose.position, c.pose.quaternion[:3], [c.trigger]])
            command.position[side * half:(side + 1) * half] = v[:half]


@dataclass
class _CameraSettings:
    width: int = 424
    height: int = 240
    fps: float = 50.0


class _BenchCamera(VideoSource):
    """A moving colour pattern at ``fps`` (precomputed, so the camera costs almost nothing)."""

    def __init__(self, settings: _CameraSettings, ctx: Any = None):
        self.s = settings
        h, w = settings.height, settings.width
        y, x = np.mgrid[0:h, 0:w]
        self._frames = []
        for i in range(25):
            img = np.stack([(x + 7 * i) % 256, (y + 3 * i) % 256, ((x + y) // 2 + 11 * i) % 256], -1).astype(np.uint8)
            self._frames.append(img)
        self._t0 = 0
        self._seq = 0

    @property
    def shape(self) -> tuple[int, int]:
        return (self.s.height, self.s.width)

    @property
    def fps(self) -> float:
        return self.s.fps

    def connect(self) -> None:
        self._t0 = time.monotonic_ns()

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        due = self._t0 + int(self._seq * 1e9 / self.s.fps)
        now = time.monotonic_ns()
        if due > now:
            if (due - now) / 1e9 > timeout:
                time.sleep(timeout)
                return None
            time.sleep((due - now) / 1e9)
        self._seq += 1
        return VideoFrame(self._frames[self._seq % len(self._frames)], time.monotonic_ns(), self._seq)


class _BenchPlugins:
    @hookimpl
    def xrtk_robot_backends(self) -> list[Plugin]:
        return [Plugin("bench-arm", _BenchArm, _ArmSettings, "kinematic 14-joint arm pair (bench only)")]

    @hookimpl
    def xrtk_control_modes(self) -> list[Plugin]:
        return [Plugin("bench-follow", _BenchMode, _ModeSettings, "joints follow the controllers (bench only)")]

    @hookimpl
    def xrtk_video_sources(self) -> list[Plugin]:
        return [Plugin("bench-camera", _BenchCamera, _CameraSettings, "precomputed pattern (bench only)")]


def _builtin_registry() -> Any:
    from xrtk.devices import synthetic
    from xrtk.plugins.lerobot import recorder
    from xrtk.registry import Registry

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="bench")
    reg.register(recorder, name="xrtk:lerobot", distribution="xrtk", version="bench")
    reg.register(_BenchPlugins(), name="xrtk:bench-record", distribution="xrtk", version="bench")
    return reg


def _builtin_text(args: Any) -> str:
    cams = "".join(f"    - {{type: bench-camera, name: cam{i}, width: {args.width}, height: {args.height}, "
                   f"fps: {args.fps}}}\n" for i in range(args.cameras))
    return (f"name: bench-record\nrate_hz: {args.rate}\ntask: bench\nxr: {{type: synthetic}}\n"
            f"robot: {{type: bench-arm, joints: {args.joints}}}\ncontrol: [{{type: bench-follow}}]\n"
            f"video:\n  sources:\n{cams}")


def _run(args: Any, root: Path | None, duration: float) -> tuple[dict[str, Any], Any]:
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import Section, build_pipeline, load_pipeline
    from xrtk.plugins.lerobot.recorder import LeRobotRecorderSettings

    if args.pipeline:
        from xrtk.registry import default_registry

        reg = default_registry()
        spec = load_pipeline(args.pipeline, [], reg)
    else:
        reg = _builtin_registry()
        spec = load_pipeline("bench-record.yaml", [], reg, text=_builtin_text(args))
    if root is None:
        spec.recorder = None
    else:
        rs = LeRobotRecorderSettings(
            root=str(root),
            fps=args.fps,
            auto_start=True,
            episode_s=args.episode_s,
            keyboard=False,
            progress=False,
            codec=args.codec,
            start_stop_button="",
            discard_button="",
            writer_priority=args.writer_priority,
        )
        spec.recorder = Section(
            "recorder",
            "lerobot",
            "recorder",
            reg.get("recorder", "lerobot"),
            rs,
            ("recorder",),
            spec.xr.location,
        )
    pipe = build_pipeline(spec)
    loop = ControlLoop(pipe)
    return loop.run(duration, install_signals=False), loop


def _merge(hists: list[Any]) -> Any:
    from xrtk.stats import LatencyHistogram

    out = LatencyHistogram()
    for h in hists:
        out.counts += h.counts
        out.count += h.count
        out.total_ns += h.total_ns
        out.max_ns = max(out.max_ns, h.max_ns)
    return out


def _combine(runs: list[tuple[dict[str, Any], Any]]) -> dict[str, Any]:
    """One summary from several segments: ticks and overruns add up, histograms merge."""
    ticks = sum(s["ticks"] for s, _ in runs)
    elapsed = sum(s["duration_s"] for s, _ in runs)
    stages = {}
    for name in runs[0][1].stages:
        stages[name] = _merge([lp.stages[name] for _, lp in runs if name in lp.stages]).summary_us()
    rec: dict[str, Any] = {}
    for s, _ in runs:
        for k, v in (s.get("recorder") or {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                rec[k] = rec.get(k, 0) + v
            elif k == "error":
                rec[k] = v
    return {
        "ticks": ticks,
        "achieved_hz": round(ticks / max(elapsed, 1e-9), 2),
        "overruns": sum(s["overruns"] for s, _ in runs),
        "tick": _merge([lp.tick_hist for _, lp in runs]).summary_us(),
        "stages": stages,
        "recorder": rec,
    }


def run(args: Any) -> dict[str, Any]:
    from xrtk.plugins.lerobot import layout
    from xrtk.plugins.lerobot.check import validate

    tmp = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="xrtk-bench-record-"))
    root = tmp / "dataset"
    if root.exists():
        shutil.rmtree(root)
    # alternate segments without and with the recorder, so drift in the machine's load hits both alike
    segments = args.segments or max(1, round(args.duration / 10))
    seg = args.duration / segments
    base_runs, rec_runs = [], []
    for _ in range(segments):
        base_runs.append(_run(args, None, seg))
        rec_runs.append(_run(args, root, seg))
    base, rec = _combine(base_runs), _combine(rec_runs)
    eps = layout.read_episodes(root)
    dropped = int(sum(e.get("xrtk/dropped_frames", 0) for e in eps))
    frames = int(sum(e["length"] for e in eps))
    rep = validate(root)
    size_mb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6

    def row(name: str, s: dict[str, Any]) -> dict[str, Any]:
        r = {"run": name, "ticks": s["ticks"], "hz": s["achieved_hz"], "tick_p50_us": round(s["tick"]["p50_us"]),
             "tick_p99_us": round(s["tick"]["p99_us"]), "tick_max_us": round(s["tick"]["max_us"]),
             "overruns": s["overruns"]}
        st = s["stages"].get("recorder")
        r["add_p99_us"] = round(st["p99_us"], 1) if st else "-"
        return r

    rows = [row("no recorder", base), row("recording", rec)]
    rows[0].update({"episodes": "-", "frames": "-", "dropped": "-"})
    rows[1].update({"episodes": len(eps), "frames": frames, "dropped": dropped})
    ratio = rec["tick"]["p99_us"] / max(base["tick"]["p99_us"], 1e-9)
    info = layout.read_info(root) or {"features": {}}
    shapes = [info["features"][k]["shape"] for k in layout.video_keys(info["features"])]
    cams = (f"{len(shapes)} camera(s) " + ", ".join(f"{w}x{h}" for h, w, _ in shapes)) if shapes else "no cameras"
    expected = int(args.duration * args.fps)
    notes = [
        (f"load: {cams}, recorded at {args.fps} fps, "
         f"{'pipeline ' + args.pipeline if args.pipeline else f'{args.joints}-D state and action (kinematic arm)'}, "
         f"control {args.rate:g} Hz, codec {args.codec}, writer {args.writer_priority}, "
         f"{args.duration:g} s recording and {args.duration:g} s not, "
         f"alternating in {segments} segment(s) of {seg:g} s; {args.episode_s:g} s episodes"),
        f"p99 tick ratio recording / not recording: {ratio:.2f} (target <= 1.2) -> {'PASS' if ratio <= 1.2 else 'MISS'}",
        (f"dropped frames: {dropped} (target 0) -> {'PASS' if dropped == 0 else 'MISS'}; "
         f"{frames} frames recorded of ~{expected} ({rec.get('recorder', {}).get('repeated_frames', 0)} repeated)"),
        f"dataset: {size_mb:.1f} MB, validate {'ok' if rep.ok else 'FAILED: ' + '; '.join(rep.errors[:3])}"
        + (f" (kept at {root})" if args.root else ""),
    ]
    if rec.get("recorder", {}).get("error"):
        notes.append(f"recorder error: {rec['recorder']['error']}")
    if not args.root:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "rows": rows,
        "columns": ["run", "ticks", "hz", "tick_p50_us", "tick_p99_us", "tick_max_us", "overruns", "add_p99_us",
                    "episodes", "frames", "dropped"],
        "notes": notes,
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
                   f"Python {platform.python_version()}",
        "p99_ratio": round(ratio, 3),
        "dropped_frames": dropped,
        "exit_code": 0 if (ratio <= 1.2 and dropped == 0 and rep.ok) else 1,
    }


def add_arguments(p: Any) -> None:
    p.add_argument(
        "--duration",
        type=float,
        default=300.0,
        help="seconds recorded, and as many not recording (default 300: 5 minutes)",
    )
    p.add_argument("--fps", type=int, default=50, help="dataset frame rate and camera rate")
    p.add_argument("--cameras", type=int, default=3)
    p.add_argument("--width", type=int, default=424)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--joints", type=int, default=14, help="state/action size of the built-in arm")
    p.add_argument("--rate", type=float, default=90.0, help="control rate (Hz) of the built-in pipeline")
    p.add_argument("--episode-s", type=float, default=20.0, dest="episode_s", help="episode length")
    p.add_argument("--codec", default="h264", choices=["h264", "hevc", "av1"])
    p.add_argument(
        "--writer-priority",
        default="nice",
        choices=["nice", "idle"],
        dest="writer_priority",
        help="scheduling of the writer process (recorder setting writer_priority)",
    )
    p.add_argument(
        "--pipeline", help="benchmark this pipeline (its robot, modes, cameras) instead of the built-in one"
    )
    p.add_argument(
        "--segments",
        type=int,
        default=0,
        help="alternate no-recorder / recorder runs this many times (default: one pair per 10 s)",
    )
    p.add_argument("--root", help="keep the recorded dataset under this folder")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [Benchmark("record", "control loop p99 tick time and dropped frames, recording vs not (50 fps, 3 cameras)",
                      run, add_arguments)]
