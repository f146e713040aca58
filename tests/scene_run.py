"""Run a shipped scene pipeline with the synthetic operator and record what the robot and operator did."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from xrtk.devices.synthetic import SyntheticOperator
from xrtk.hookspecs import Kind
from xrtk.interfaces import XRSource
from xrtk.loop import ControlLoop
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.registry import default_registry


def have_plugin(kind: Kind, name: str) -> bool:
    try:
        default_registry().get(kind, name)
        return True
    except Exception:  # noqa: BLE001
        return False


@dataclass
class SceneRun:
    summary: dict
    pipe: object
    t: list[float] = field(default_factory=list)  # synthetic operator time of each tick's frame (s)
    q: list[np.ndarray] = field(default_factory=list)  # measured joints per tick
    bodies: dict[str, list[np.ndarray]] = field(default_factory=dict)  # world positions of bodies per tick
    base: list[np.ndarray] = field(default_factory=list)
    base_cmd: list[np.ndarray] = field(default_factory=list)  # the twist sent to the robot each tick

    def joint(self, name: str) -> np.ndarray:
        return np.array([q[self.pipe.robot.description.index(name)] for q in self.q])

    def body(self, name: str) -> np.ndarray:
        return np.array(self.bodies[name])


def _recorder(run: SceneRun, bodies: tuple[str, ...]):
    """The per-tick callback that appends what the operator and the robot did to ``run``."""

    def on_tick(lp):
        if lp.frame is None:
            return
        run.t.append(lp.frame.predict_time_us / 1e6)
        run.q.append(lp.state.position.copy())
        for b in bodies:
            run.bodies[b].append(lp.p.robot.body_pose(b)[0])
        if lp.state.base_pose is not None:
            run.base.append(lp.state.base_pose.copy())
            bv = lp.command.base_velocity
            run.base_cmd.append(np.zeros(3) if bv is None else np.asarray(bv, float).copy())

    return on_tick


def _build(pipeline: str, bodies: tuple[str, ...], overrides: list[str] | None) -> SceneRun:
    ov = ["xr.engage_at_s=0.3", *(overrides or [])]  # the operator engages early
    pipe = build_pipeline(load_pipeline(pipeline, overrides=ov))
    return SceneRun({}, pipe, bodies={b: [] for b in bodies})


def run_scene(
    pipeline: str, duration: float, bodies: tuple[str, ...] = (), overrides: list[str] | None = None
) -> SceneRun:
    """Run ``pipeline`` in real time for ``duration`` s (the operator engages early: ``xr.engage_at_s=0.3``)."""
    run = _build(pipeline, bodies, overrides)
    run.summary = ControlLoop(run.pipe, _recorder(run, bodies)).run(
        duration_s=duration, install_signals=False
    )
    return run


class LockstepOperator(XRSource):
    """The synthetic operator's frame for tick ``k`` (set by the runner), received just now: never stale."""

    def __init__(self, operator: SyntheticOperator, rate_hz: float):
        self.operator, self.rate_hz, self.k = operator, rate_hz, 0

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def latest(self):
        f = self.operator.frame_at(self.k / self.rate_hz)
        f.seq, f.recv_ns = self.k, time.monotonic_ns()
        return f


def run_scene_lockstep(
    pipeline: str, duration: float, bodies: tuple[str, ...] = (), overrides: list[str] | None = None
) -> SceneRun:
    """Like :func:`run_scene`, but tick k sees the operator at k / rate_hz and the simulation advances
    one period per tick: the result does not depend on how loaded the machine is (the real-time loop
    skips ticks on a busy core while the operator's clock runs on, and the robot falls behind)."""
    run = _build(pipeline, bodies, overrides)
    pipe = run.pipe
    xr = LockstepOperator(pipe.xr.operator, pipe.spec.rate_hz)
    pipe.xr = xr  # the synthetic source's thread never starts
    loop = ControlLoop(pipe)
    record = _recorder(run, bodies)
    loop.connect()
    try:
        for k in range(round(duration * pipe.spec.rate_hz)):
            xr.k = k
            loop.tick()
            record(loop)
    finally:
        loop.close()
    loop.stop_reason = "duration reached"
    run.summary = loop.summary()
    return run


def operator(pipe) -> SyntheticOperator:
    return pipe.xr.operator


def controller_displacement(pipe, side: str, t0: float, t1: float) -> np.ndarray:
    """The operator's controller displacement between two times, mapped into the robot world."""
    op = operator(pipe)
    d = op.controller_pose(t1, side)[:3, 3] - op.controller_pose(t0, side)[:3, 3]
    return pipe.ctx.mapping.vector(d)


def engaged_window(run: SceneRun, settle_s: float = 0.4) -> tuple[int, int]:
    """Tick indices (first, last) of the engaged stretch, ``settle_s`` after the grip was pressed."""
    op = operator(run.pipe)
    grip = np.array([op.grip(t) for t in run.t])
    on = np.flatnonzero(grip >= 1.0)
    assert len(on), "the operator never engaged"
    t_start = run.t[on[0]] + settle_s
    i0 = int(np.searchsorted(run.t, t_start))
    i1 = int(on[-1])
    assert i1 - i0 > 30, "engaged stretch too short to judge"
    return i0, i1
