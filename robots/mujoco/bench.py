"""``xrtk bench sim``: the MuJoCo backend's costs per call, side by side with their baselines.

- physics: one ``write()`` (one 90 Hz control period of 2 ms substeps, servo targets moving) per
  scene; baseline: the same number of bare ``mj_step`` calls on the same model.
- rendering: ``render(camera, w, h)`` (shadows, reflections and MSAA off, in the render process,
  including the state copy and the hand-over between processes) at 424x240 and 640x480; baseline: a
  plain ``mujoco.Renderer`` on the same model with MuJoCo's defaults (shadows on, 4x MSAA).

Medians and p99 in microseconds after a warm-up; compare rows of one run (the machine is shared).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from xrtk.errors import ConfigError
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.progress import Progress


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, float) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_physics(scene: str, ticks: int) -> list[dict]:
    from xrtk.interfaces import BuildContext
    from xrtk.robots.mujoco import MujocoBackend, MujocoSettings
    from xrtk.types import RobotCommand

    robot = MujocoBackend(MujocoSettings(scene=scene), BuildContext(rate_hz=90.0))
    robot.connect()
    mj = robot._mj
    try:
        names = robot.description.joint_names
        home = robot.read().position
        times, substeps = [], []
        for k in range(ticks + 50):
            target = home + 0.05 * np.sin(2 * np.pi * 0.3 * k / 90.0)
            before = robot.steps
            t0 = time.perf_counter_ns()
            robot.write(RobotCommand(names, target))
            if k >= 50:
                times.append(time.perf_counter_ns() - t0)
                substeps.append(robot.steps - before)
        base = []
        for n in substeps:  # the very same number of mj_step calls, period by period
            t0 = time.perf_counter_ns()
            for _ in range(n):
                mj.mj_step(robot.model, robot.data)
            base.append(time.perf_counter_ns() - t0)
    finally:
        robot.close()
    med, p99 = _stats(times)
    bmed, bp99 = _stats(base)
    mean = f"{np.mean(substeps):.2f}"
    return [
        {
            "case": f"physics {scene}: write() = {mean} substeps",
            "median_us": round(med, 1),
            "p99_us": round(p99, 1),
            "vs_baseline": f"{med / bmed:.2f}x",
        },
        {
            "case": f"  baseline: the same {mean} x mj_step",
            "median_us": round(bmed, 1),
            "p99_us": round(bp99, 1),
            "vs_baseline": "1.00x",
        },
    ]


def _render_times(robot: Any, w: int, h: int, frames: int) -> list[int]:
    """ns per ``render()`` of ``frames`` frames (after 5 unmeasured), through the backend's render process."""
    times = []
    for k in range(frames + 5):
        t0 = time.perf_counter_ns()
        robot.render("head_left", w, h)
        if k >= 5:
            times.append(time.perf_counter_ns() - t0)
    return times


def _baseline_render_times(robot: Any, w: int, h: int, frames: int) -> list[int]:
    """ns per frame of a plain ``mujoco.Renderer`` with MuJoCo's defaults (MSAA, shadows), in this thread."""
    model = robot.model
    samples = model.vis.quality.offsamples
    model.vis.quality.offsamples = 4  # MuJoCo's default MSAA for the baseline renderer
    r = robot._mj.Renderer(model, h, w)
    model.vis.quality.offsamples = samples
    times = []
    try:
        for k in range(max(3, frames // 4) + 2):
            t0 = time.perf_counter_ns()
            r.update_scene(robot.data, camera="head_left")  # default flags: shadows on
            r.render()
            if k >= 2:
                times.append(time.perf_counter_ns() - t0)
    finally:
        r.close()
    return times


def bench_render(frames: int) -> tuple[list[dict], list[str]]:
    from xrtk.errors import DeviceError
    from xrtk.interfaces import BuildContext
    from xrtk.robots.mujoco import MujocoBackend, MujocoSettings

    robot = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext())
    robot.connect()
    rows: list[dict] = []
    try:
        for w, h in RENDER_SIZES:
            try:
                times = _render_times(robot, w, h, frames)
            except DeviceError as exc:
                return rows, [f"no rendering here: {exc}"]
            med, p99 = _stats(times)
            bmed, bp99 = _stats(_baseline_render_times(robot, w, h, frames))
            rows.append(
                {
                    "case": f"render {w}x{h} (no shadows, no MSAA, render process)",
                    "median_us": round(med, 1),
                    "p99_us": round(p99, 1),
                    "vs_baseline": f"{med / bmed:.3f}x",
                }
            )
            rows.append(
                {
                    "case": "  baseline: mujoco.Renderer, MuJoCo defaults",
                    "median_us": round(bmed, 1),
                    "p99_us": round(bp99, 1),
                    "vs_baseline": "1.00x",
                }
            )
    finally:
        robot.close()
    return rows, []


MAX_TICKS = 100_000  # ~18 min of control periods at 90 Hz per scene
MAX_FRAMES = 10_000
RENDER_SIZES = ((424, 240), (640, 480))


def check_args(args: Any) -> list[str]:
    """The scenes to run; ConfigError with one line per bad option (before anything starts)."""
    from xrtk.robots.models import scene_names

    issues = []
    if args.scene and args.scene not in scene_names():
        issues.append(f"--scene {args.scene!r}: unknown scene; choose one of: {', '.join(scene_names())}")
    for flag, value, hi in (("--ticks", args.ticks, MAX_TICKS), ("--frames", args.frames, MAX_FRAMES)):
        if not 1 <= value <= hi:
            issues.append(f"{flag} {value}: out of range; valid: 1..{hi}")
    if issues:
        raise ConfigError(issues)
    return [args.scene] if args.scene else scene_names()


def run(args: Any) -> dict:
    scenes = check_args(args)
    rows: list[dict] = []
    notes: list[str] = []
    steps = len(scenes) + (0 if args.no_render else 1)
    title = f"xrtk bench sim: {len(scenes)} scene{'s' * (len(scenes) != 1)} x {args.ticks} ticks" + (
        "" if args.no_render else f", renders {args.frames} x {len(RENDER_SIZES)} sizes"
    )
    with Progress(title, total=steps, unit="step") as bar:
        for s in scenes:
            rows += bench_physics(s, args.ticks)
            bar.advance(note=f"physics {s}")
        if not args.no_render:
            r, n = bench_render(args.frames)
            rows += r
            notes += n
            bar.advance(note="renders")
    return {"rows": rows, "columns": ["case", "median_us", "p99_us", "vs_baseline"], "notes": notes}


def add_arguments(parser: Any) -> None:
    parser.add_argument("--scene", default="", help="one scene (default: every shipped scene)")
    parser.add_argument(
        "--ticks",
        type=int,
        default=450,
        help=f"control periods per scene, 1..{MAX_TICKS} (default 450 = 5 s)",
    )
    parser.add_argument(
        "--frames", type=int, default=60, help=f"renders per size, 1..{MAX_FRAMES} (default 60)"
    )
    parser.add_argument("--no-render", action="store_true", help="physics only")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "sim",
            "MuJoCo backend: physics per control period and offscreen render vs baselines",
            run,
            add_arguments,
        )
    ]
