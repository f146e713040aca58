"""``xrtk bench loop``: the default pipeline's whole tick, side by side with the same work by hand.

One run, one scripted operator (the synthetic operator with the grip held, its frames recorded
before each round so that making them is never timed), rounds alternating so that drift of a
shared machine hits every case alike:

- **xrtk**: the pipeline (``default``: synthetic operator -> arm-ik (placo) -> MuJoCo dual UR5e,
  safety on) built as ``xrtk run`` builds it, its XR source replaced by the recorded frames, each
  tick one :meth:`xrtk.loop.ControlLoop.tick` (operator gate, robot read, control modes, safety,
  robot write, the loop's own timing); the stage figures are the loop's.
- **minimal loop** (the baseline): a hand-written loop doing the same work: the clutch maths in
  numpy, placo's solver called directly with the same tasks, weights and limits, a joint-limit
  clamp, the grippers from the triggers, the same MuJoCo scene with the same servo command and
  the same substeps, the joints read back.
- **the sample** (``--sample PATH``, a checkout of XRoboToolkit-Teleop-Sample-Python): its MuJoCo
  dual-UR5e controller imported unmodified and run headless, fed by a scripted
  ``xrobotoolkit_sdk`` stand-in (:mod:`xrtk.plugins.ik.sample_loop`) and timed per loop iteration, against xrtk
  at the same structure (500 Hz: one IK solve and one 2 ms physics step per tick). Tracking error
  while engaged: the target vs the simulated end effector, for both.

Targets (printed met/missed): xrtk's tick <= 1.3x the minimal loop; ``mode:arms`` <= 3x the raw
solve (the minimal loop's placo call); ``safety`` <= 30 us; with the sample, xrtk's 500 Hz tick <=
0.7x the sample's free-running loop.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from xrtk.argtypes import at_least
from xrtk.errors import ConfigError
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.interfaces import XRSource
from xrtk.stats import machine_description
from xrtk.types import XRFrame, quat_to_matrix

SIDES = ("left", "right")
TICK_TARGET = 1.3  # xrtk tick / minimal loop tick
MODE_TARGET = 3.0  # mode:arms / raw solve
SAFETY_TARGET_US = 30.0
SAMPLE_TARGET = 0.7  # xrtk tick at 500 Hz / the sample's loop iteration
SAMPLE_RATE_HZ = 500.0  # the sample's structure: one IK solve and one 2 ms physics step per iteration


def _stats(ns: list[int]) -> tuple[float, float]:
    a = np.asarray(ns, float) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


class ScriptedOperator:
    """The synthetic operator with the grip held from the start, as frames at ``rate_hz``."""

    def __init__(self, rate_hz: float):
        from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings

        self.rate_hz = rate_hz
        self.op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, engaged_s=1e6, cycle_s=2e6))
        self.k = 0

    def next_frames(self, n: int) -> list[XRFrame]:
        """The next ``n`` frames (the operator's time runs on from one call to the next)."""
        out = [self.op.frame_at((self.k + i) / self.rate_hz) for i in range(n)]
        for i, f in enumerate(out):
            f.seq = self.k + i
        self.k += n
        return out


class _Recorded(XRSource):
    """An XR source handing out recorded frames, one per tick, each received just now (never stale)."""

    live = False

    def __init__(self) -> None:
        self.frames: list[XRFrame] = []
        self.k = 0

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def latest(self) -> XRFrame | None:
        f = self.frames[min(self.k, len(self.frames) - 1)] if self.frames else None
        if f is not None:
            f.recv_ns = time.monotonic_ns()
        return f


# -- xrtk ------------------------------------------------------------------------------------------
class XrtkTicks:
    """A shipped pipeline as ``xrtk run`` builds it, its XR source replaced by recorded frames."""

    def __init__(self, pipeline: str, rate_hz: float):
        from xrtk.loop import ControlLoop
        from xrtk.pipeline import build_pipeline, load_pipeline

        self.pipe = build_pipeline(load_pipeline(pipeline, overrides=[f"rate_hz={rate_hz:g}"]))
        self.xr = _Recorded()
        self.pipe.xr = self.xr  # the synthetic source's thread never starts
        self.loop = ControlLoop(self.pipe)
        self.loop.connect()

    def run(self, frames: list[XRFrame]) -> list[int]:
        """One tick per frame; ns per tick."""
        pc, loop, xr = time.perf_counter_ns, self.loop, self.xr
        xr.frames = frames
        out = []
        for k in range(len(frames)):
            xr.k = k
            t0 = pc()
            loop.tick()
            out.append(pc() - t0)
        return out

    def clear(self) -> None:
        """Forget the stage figures so far (after the warm-up)."""
        self.loop.stages.clear()

    def stages(self) -> dict[str, dict]:
        return {k: v.summary_us() for k, v in self.loop.stages.items()}

    def arms_report(self) -> dict:
        return next(iter(m.report() for m in self.pipe.modes if m.name == "arms"), {})

    def close(self) -> None:
        self.loop.close()


# -- the minimal loop ------------------------------------------------------------------------------
class MinimalLoop:
    """The same work as xrtk's tick, written as a user would: the clutch maths in numpy, placo called
    directly (same tasks, weights, limits), a joint-limit clamp, grippers from the triggers, the
    servo command with velocity feed-forward, the same MuJoCo substeps, the joints read back.
    ``stage_ns`` keeps the time of each stage per tick."""

    STAGES = ("targets", "solve", "clamp", "physics")

    def __init__(self, scene_name: str, rate_hz: float):
        import mujoco

        from xrtk.frames import FrameMapping
        from xrtk.kinematics import JointMap, KinematicModel
        from xrtk.plugins.ik.backends import SolverOptions
        from xrtk.plugins.ik.bench import _DirectPlaco
        from xrtk.robots.models import get_scene
        from xrtk.robots.mujoco.build import compile_scene

        self.mj = mujoco
        scene = get_scene(scene_name)
        desc = self.desc = scene.description
        self.model, self.data = compile_scene(scene)
        m = self.model
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in desc.joint_names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self.act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in desc.joint_names])
        gains = [scene.gains.get(j, (100.0, 5.0)) for j in desc.joint_names]
        self.ff = np.array([kv / kp for kp, kv in gains])
        self.rate_hz = rate_hz
        self.q = self.data.qpos[self.qadr].copy()
        self.placo = _DirectPlaco(desc, self.q, SolverOptions(), 1.0 / rate_hz)
        self.placo_index = JointMap.build(self.placo.robot.model, desc.joint_names).q_index
        self.arm_idx = {s: desc.indices(a.joints) for s, a in desc.arms.items()}
        self.grippers = {
            s: (desc.index(a.gripper.joint), a.gripper) for s, a in desc.arms.items() if a.gripper
        }
        self.R = FrameMapping().rotation
        fk = KinematicModel.of(desc)
        fk.set_configuration(self.q)
        self.ee0 = {s: fk.frame(fk.frame_id(a.ee_frame)).copy() for s, a in desc.arms.items()}
        self.dev0: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.command = self.q.copy()
        self.prev = self.q.copy()
        self.sim_deadline = float(self.data.time)
        self.stage_ns: dict[str, list[int]] = {s: [] for s in self.STAGES}

    def _device(self, frame: XRFrame, side: str) -> tuple[np.ndarray, np.ndarray]:
        c = frame.controller(side)
        assert c is not None
        return self.R @ c.pose.position, self.R @ quat_to_matrix(c.pose.quaternion) @ self.R.T

    def _targets(self, frame: XRFrame) -> dict[str, np.ndarray]:
        """Clutch: the target follows the controller's motion since the grip engaged (robot world)."""
        out = {}
        for side in SIDES:
            c = frame.controller(side)
            if c is None or c.grip <= 0.5:
                self.dev0.pop(side, None)
                continue
            p, r = self._device(frame, side)
            p0, r0 = self.dev0.setdefault(side, (p, r))
            t = self.ee0[side].copy()
            t[:3, 3] += p - p0
            t[:3, :3] = r @ r0.T @ t[:3, :3]
            out[side] = t
        return out

    def tick(self, frame: XRFrame) -> int:
        """One tick; its ns."""
        pc, st = time.perf_counter_ns, self.stage_ns
        t0 = pc()
        targets = self._targets(frame)
        t1 = pc()
        if len(targets) == len(SIDES):
            q = self.placo.tick(targets)
            for idx in self.arm_idx.values():
                self.command[idx] = q[self.placo_index[idx]]
        t2 = pc()
        cmd = np.clip(self.command, self.desc.lower, self.desc.upper)
        for side, (i, g) in self.grippers.items():
            c = frame.controller(side)
            if c is not None:
                cmd[i] = g.open + c.trigger * (g.closed - g.open)
        t3 = pc()
        self._physics(cmd)
        t4 = pc()
        st["targets"].append(t1 - t0)
        st["solve"].append(t2 - t1)
        st["clamp"].append(t3 - t2)
        st["physics"].append(t4 - t3)
        return t4 - t0

    def _physics(self, cmd: np.ndarray) -> None:
        m, d = self.model, self.data
        d.ctrl[self.act] = cmd + self.ff * (cmd - self.prev) * self.rate_hz
        self.prev = cmd
        self.sim_deadline += 1.0 / self.rate_hz
        for _ in range(math.floor((self.sim_deadline - d.time) / m.opt.timestep + 1e-9)):
            self.mj.mj_step(m, d)
        self.q = d.qpos[self.qadr]

    def run(self, frames: list[XRFrame]) -> list[int]:
        return [self.tick(f) for f in frames]

    def clear(self) -> None:
        """Forget the stage times so far (after the warm-up)."""
        self.stage_ns = {s: [] for s in self.STAGES}


# -- the benchmark ---------------------------------------------------------------------------------
class _Case:
    """Per-tick times of one case over all rounds, and each round's median."""

    def __init__(self) -> None:
        self.ns: list[int] = []
        self.round_medians: list[float] = []

    def add(self, ns: list[int]) -> None:
        self.ns += ns
        self.round_medians.append(float(np.median(ns)))

    def ratio(self, other: _Case) -> float:
        """Median over rounds of this case's round median / the other's (they ran back to back)."""
        return float(np.median(np.array(self.round_medians) / np.array(other.round_medians)))


def _side_by_side(ours: Any, theirs: Any, rate_hz: float, ticks: int, rounds: int, warm: int):
    """Both cases warm up on the same frames and forget what that measured; then rounds alternate,
    both on the same next frames of the scripted operator. Returns (ours, theirs) as _Case."""
    op = ScriptedOperator(rate_hz)
    frames = op.next_frames(warm)
    for case in (ours, theirs):
        case.run(frames)
        case.clear()
    a, b = _Case(), _Case()
    for _ in range(rounds):
        frames = op.next_frames(ticks)
        a.add(ours.run(frames))
        b.add(theirs.run(frames))
    return a, b


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _row(case: str, med: float, p99: float, vs: str = "", target: str = "", error: str = "") -> dict:
    return {
        "case": case,
        "median_us": round(med, 1),
        "p99_us": round(p99, 1),
        "vs_baseline": vs,
        "target": target,
        "error": error,
    }


def _error(report: dict) -> str:
    """The arm-ik report's tracking error (mean / max over the arms) as shown in the table."""
    sides = [
        r for r in report.values() if isinstance(r, dict) and r.get("position_error_mm_mean") is not None
    ]
    if not sides:
        return ""
    mean = np.mean([r["position_error_mm_mean"] for r in sides])
    worst = max(r["position_error_mm_max"] for r in sides)
    deg = np.mean([r["orientation_error_deg_mean"] for r in sides])
    return f"{mean:.2f} mm mean, {worst:.1f} max, {deg:.2f} deg"


def bench_minimal(pipeline: str, ticks: int, rounds: int, warm: int) -> tuple[list[dict], list[str]]:
    """xrtk's tick vs the minimal loop at the pipeline's rate (rows and notes)."""
    from xrtk.pipeline import load_pipeline

    spec = load_pipeline(pipeline)
    rate = spec.rate_hz
    ours = XrtkTicks(pipeline, rate)
    scene = getattr(ours.pipe.robot, "scene", None)
    if scene is None or not any(m.name == "arms" for m in ours.pipe.modes):
        ours.close()
        raise ConfigError(
            f"--pipeline {pipeline}: the minimal loop does what a mujoco robot with an arm-ik mode "
            "named arms does; this pipeline has no such pair"
        )
    base = MinimalLoop(scene.name, rate)
    try:
        a, b = _side_by_side(ours, base, rate, ticks, rounds, warm)
        stages, report = ours.stages(), ours.arms_report()
    finally:
        ours.close()
    note = (
        f"{spec.name} at {rate:g} Hz, {ticks} ticks x {rounds} rounds after {warm} warm-up ticks; "
        "xrtk stage figures from the loop's histograms (~2 % buckets); vs_baseline = median over rounds "
        "of (round median / the minimal loop's round median)"
    )
    return _minimal_rows(spec.name, rate, a, b, stages, base.stage_ns, report), [note]


def _minimal_rows(
    name: str, rate: float, a: _Case, b: _Case, stages: dict, base_stages: dict, report: dict
) -> list[dict]:
    med, p99 = _stats(a.ns)
    bmed, bp99 = _stats(b.ns)
    tick_ratio = a.ratio(b)
    solve, _ = _stats(base_stages["solve"])
    rows = [
        _row(
            f"xrtk tick ({name}, {rate:g} Hz)",
            med,
            p99,
            f"{tick_ratio:.2f}x",
            f"<= {TICK_TARGET}x: {_verdict(tick_ratio <= TICK_TARGET)}",
            _error(report),
        ),
        _row("minimal loop tick (baseline)", bmed, bp99, "1.00x"),
    ]
    for stage, h in stages.items():
        vs, target = "", ""
        if stage == "mode:arms":
            ratio = h["p50_us"] / solve
            vs, target = f"{ratio:.2f}x raw solve", f"<= {MODE_TARGET}x: {_verdict(ratio <= MODE_TARGET)}"
        elif stage == "safety":
            target = f"<= {SAFETY_TARGET_US:g} us: {_verdict(h['p50_us'] <= SAFETY_TARGET_US)}"
        rows.append(_row(f"  xrtk {stage}", h["p50_us"], h["p99_us"], vs, target))
    for stage in MinimalLoop.STAGES:
        smed, sp99 = _stats(base_stages[stage])
        label = "placo solve (raw solve)" if stage == "solve" else stage
        rows.append(_row(f"  minimal {label}", smed, sp99))
    return rows


def bench_sample(path: str, ticks: int, rounds: int, warm: int) -> tuple[list[dict], list[str]]:
    """xrtk's default pipeline at 500 Hz vs the sample's loop (rows and notes)."""
    from xrtk.plugins.ik.sample_loop import SampleLoop, SampleUnavailable

    try:
        sample = SampleLoop(path)
    except SampleUnavailable as exc:
        return [], [f"sample: not measured: {exc}"]
    ours = XrtkTicks("default", SAMPLE_RATE_HZ)
    try:
        a, b = _side_by_side(ours, sample, SAMPLE_RATE_HZ, ticks, rounds, warm)
        report = ours.arms_report()
    finally:
        ours.close()
        sample.close()
    med, p99 = _stats(a.ns)
    bmed, bp99 = _stats(b.ns)
    ratio = a.ratio(b)
    err = ""
    if sample.errors_p:
        err = (
            f"{1e3 * np.mean(sample.errors_p):.2f} mm mean, {1e3 * np.max(sample.errors_p):.1f} max, "
            f"{math.degrees(float(np.mean(sample.errors_o))):.2f} deg"
        )
    rows = [
        _row(
            "xrtk tick, default at 500 Hz (1 solve + 1 x 2 ms step)",
            med,
            p99,
            f"{ratio:.2f}x",
            f"<= {SAMPLE_TARGET}x: {_verdict(ratio <= SAMPLE_TARGET)}",
            _error(report),
        ),
        _row("the sample's loop iteration (baseline)", bmed, bp99, "1.00x", "", err),
    ]
    notes = [
        *sample.notes,
        (
            f"sample: {sample.path}, its MuJoCo dual-UR5e script run headless (scripted xrobotoolkit_sdk, no "
            "viewer, motion scale 1.0 as xrtk's instead of its script's 1.5), the same operator at 500 Hz; its "
            "scene is its own (no grippers, no table); error = target vs the simulated end effector while engaged"
        ),
    ]
    return rows, notes


def run(args: Any) -> dict:
    rows, notes = bench_minimal(args.pipeline, args.ticks, args.rounds, args.warm)
    if args.sample:
        r, n = bench_sample(args.sample, args.ticks, args.rounds, args.warm)
        rows += r
        notes += n
    for r in rows:
        if r["target"]:
            notes.append(f"target {r['case'].strip()}: {r['target']}")
    return {
        "rows": rows,
        "columns": ["case", "median_us", "p99_us", "vs_baseline", "target", "error"],
        "notes": notes,
        "machine": f"{machine_description()}, load {os.getloadavg()[0]:.1f}",
    }


def add_arguments(parser: Any) -> None:
    parser.add_argument("--pipeline", default="default", help="shipped pipeline or file (default: default)")
    parser.add_argument("--ticks", type=at_least(1), default=900, help="ticks per round (default 900)")
    parser.add_argument("--rounds", type=at_least(1), default=5, help="alternating rounds (default 5)")
    parser.add_argument(
        "--warm", type=at_least(1), default=100, help="warm-up ticks per case, not timed (default 100)"
    )
    parser.add_argument(
        "--sample",
        metavar="PATH",
        default="",
        help="a checkout of XRoboToolkit-Teleop-Sample-Python: also run its MuJoCo loop side by side",
    )


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "loop",
            "the default pipeline's tick vs a minimal hand-written loop (and the XRoboToolkit sample's loop)",
            run,
            add_arguments,
        )
    ]
