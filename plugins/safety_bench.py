"""``xrtk bench safety``: the safety layer's limiters side by side, one run.

The command path of :class:`xrtk.safety.SafetyLayer` on the default robot (``dual_ur5e``: two arms,
two grippers, a head) with each limiter: ``off`` (``max_acceleration: 0``, the velocity limit alone:
the baseline), ``braking`` (the braking curve) and ``ruckig`` (the default), on three joint-space
goal streams at 90 Hz, the same for every limiter:

- **stream**: what the default run's arm IK sends: every arm joint on a smooth motion (peak
  0.6 rad/s, 5 rad/s^2), 2 % of the ticks (at random, seeded) repeating the previous goal (a
  repeated XR frame: a 90 Hz source read by a 90 Hz loop) and the next catching up; grippers
  opening and closing; the head without a target (NaN). Per limiter: the time of ``apply``
  (median, p99; interleaved rounds), the RMS deviation of the command from the goal stream and
  from the operator's motion (the stream without its repeated frames), and the largest
  acceleration and jerk of the command (finite differences: the limits must hold);
- **constant**: every arm joint at 0.8 rad/s: the lag after settling (the braking curve trails
  by about v^2/2a);
- **stop**: the same, stopping dead: how far the command passes the goal (no lag costs this).

A last row times the Ruckig call alone (``Ruckig.update`` inside the ``ruckig`` limiter, 16 joints):
the floor of the layer's cost. Targets (printed met/missed): ``apply`` with ruckig <= 30 us (the
issue's target for the ``safety`` stage; the stage in ``xrtk run`` also pays for cold caches);
ruckig's lag <= 5 % of the braking curve's; no limit exceeded.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.progress import Progress

RATE = 90.0
DT = 1.0 / RATE
#: the share of ticks that see a repeated XR frame (measured in ``xrtk run``: 1.3-1.6 % under load)
REPEATED = 0.02
LIMITERS = {"off": {"max_acceleration": 0.0}, "braking": {"limiter": "braking"}, "ruckig": {}}
TARGET_APPLY_US = 30.0
TARGET_LAG_RATIO = 0.05


def _robot() -> Any:
    from xrtk.robots.models import get_scene

    scene = get_scene("dual_ur5e")
    return scene.description, scene.home_vector()


def stream(desc: Any, home: np.ndarray, ticks: int, repeated: float = REPEATED) -> np.ndarray:
    """The default run's kind of goals (see the module text), deterministic; ``repeated``: the
    share of ticks that repeat the previous goal (0: the operator's motion itself)."""
    t = np.arange(ticks) * DT
    goals = np.tile(home, (ticks, 1))
    arms = np.concatenate([desc.indices(a.joints) for a in desc.arms.values()])
    for i, j in enumerate(arms):
        f = 0.25 + 0.03 * i  # Hz: peak speed 2 pi f A <= 0.6 rad/s, acceleration (2 pi f)^2 A <= 5
        goals[:, j] += (0.6 / (2 * np.pi * f)) * np.sin(2 * np.pi * f * t + i)
    grippers = [k for k, n in enumerate(desc.joint_names) if "gripper" in n]
    goals[:, grippers] = (0.02 * (1 - np.cos(2 * np.pi * 0.2 * t)))[:, None]  # 0 .. 0.04 m
    repeat = np.random.default_rng(0).random(ticks) < repeated
    repeat[0] = False
    goals[repeat] = goals[np.flatnonzero(repeat) - 1]  # a repeated frame; the next tick catches up
    if desc.head:
        goals[:, desc.indices(list(desc.head))] = np.nan
    return goals


def constant(desc: Any, home: np.ndarray, ticks: int, v: float, stop_at: int | None = None) -> np.ndarray:
    """Every arm joint moving at ``v`` rad/s from ``home`` toward the middle of its range (standing
    still from ``stop_at`` on)."""
    arms = np.concatenate([desc.indices(a.joints) for a in desc.arms.values()])
    k = np.arange(1, ticks + 1, dtype=float)
    if stop_at is not None:
        k = np.minimum(k, stop_at)
    way = np.where(home[arms] > 0.5 * (desc.lower + desc.upper)[arms], -1.0, 1.0)
    goals = np.tile(home, (ticks, 1))
    goals[:, arms] += v * DT * k[:, None] * way
    return goals


def _layer(desc: Any, home: np.ndarray, settings: dict) -> Any:
    from xrtk.safety import SafetyLayer, SafetySettings
    from xrtk.types import RobotState

    layer = SafetyLayer(SafetySettings(ramp_s=0.0, **settings), desc, RATE)
    layer.start(RobotState(desc.joint_names, home.copy(), np.zeros(len(home))))
    return layer


def run_layer(layer: Any, goals: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """The layer's commands for ``goals`` and the time (ns) of each ``apply``."""
    from xrtk.types import RobotCommand

    names = layer.desc.joint_names
    state = None
    out, ns = np.empty_like(goals), []
    pc = time.perf_counter_ns
    for k, g in enumerate(goals):
        cmd = RobotCommand(names, g.copy())
        t0 = pc()
        layer.apply(cmd, state)
        ns.append(pc() - t0)
        out[k] = cmd.position
    return out, ns


class TimedRuckig:
    """Wraps a limiter's Ruckig object: the time (ns) of each ``update`` call."""

    def __init__(self, otg: Any):
        self.otg, self.ns = otg, []

    def update(self, inp: Any, out: Any) -> Any:
        t0 = time.perf_counter_ns()
        try:
            return self.otg.update(inp, out)
        finally:
            self.ns.append(time.perf_counter_ns() - t0)


def limits_seen(out: np.ndarray, start: np.ndarray) -> tuple[float, float]:
    """Largest |acceleration| and |jerk| of a command sequence that starts at rest at ``start``."""
    x = np.vstack([start, start, start, out])
    a = np.diff(x, n=2, axis=0) / DT**2
    j = np.diff(x, n=3, axis=0) / DT**3
    return float(np.abs(a).max()), float(np.abs(j).max())


def bench(rounds: int, seconds: float) -> dict:
    from xrtk.safety import SafetySettings

    desc, home = _robot()
    ticks = int(seconds * RATE)
    goals = stream(desc, home, ticks)
    first = np.where(np.isnan(goals[0]), home, goals[0])  # the stream starts where the robot is
    arms = np.concatenate([desc.indices(a.joints) for a in desc.arms.values()])
    v = 0.8
    moving, stopping = constant(desc, home, 180, v), constant(desc, home, 240, v, stop_at=90)
    times: dict[str, list[int]] = {name: [] for name in LIMITERS}
    rows_by: dict[str, dict] = {}
    ruckig_ns: list[int] = []
    s = SafetySettings()
    title = f"xrtk bench safety: {len(LIMITERS)} limiters x {rounds} rounds of {ticks} ticks (dual_ur5e)"
    with Progress(title, total=rounds + 1, unit="round") as bar:
        for _ in range(rounds):  # interleaved, so a loaded machine slows every case alike
            for name, settings in LIMITERS.items():
                layer = _layer(desc, first, settings)
                timed = None
                if name == "ruckig":
                    timed = layer.limiter.otg = TimedRuckig(layer.limiter.otg)
                out, ns = run_layer(layer, goals)
                times[name] += ns[RATE_WARM:]
                if timed is not None:
                    ruckig_ns += timed.ns[RATE_WARM:]
                rows_by[name] = {"out": out, "report": layer.report()}
            bar.advance()
        for name, settings in LIMITERS.items():
            lag_out, _ = run_layer(_layer(desc, home, settings), moving)
            stop_out, _ = run_layer(_layer(desc, home, settings), stopping)
            rows_by[name]["lag"] = float(np.abs(lag_out - moving)[60:, arms].mean())
            way = np.sign(stopping[-1, arms] - home[arms])
            rows_by[name]["overshoot"] = float(np.max((stop_out[:, arms] - stopping[-1, arms]) * way))
        bar.advance(note="tracking cases")
    base = float(np.median(times["off"]))
    ref = np.where(np.isnan(goals), home, goals)
    truth = stream(desc, home, ticks, repeated=0.0)  # what the operator did: no repeated frames
    truth = np.where(np.isnan(truth), home, truth)
    rows = []
    for name in LIMITERS:
        r = rows_by[name]
        med, p99 = float(np.median(times[name])) / 1e3, float(np.percentile(times[name], 99)) / 1e3
        acc, jerk = limits_seen(r["out"], first)
        dev = float(np.sqrt(np.mean((r["out"] - ref)[RATE_WARM:, arms] ** 2)))
        true_dev = float(np.sqrt(np.mean((r["out"] - truth)[RATE_WARM:, arms] ** 2)))
        rows.append(
            {
                "case": f"apply, limiter {name}",
                "median_us": round(med, 1),
                "p99_us": round(p99, 1),
                "vs_baseline": "baseline" if name == "off" else f"{med * 1e3 / base:.2f}x",
                "stream_dev_mrad": round(dev * 1e3, 2),
                "motion_dev_mrad": round(true_dev * 1e3, 2),
                "lag_mrad": round(r["lag"] * 1e3, 2),
                "overshoot_mrad": round(r["overshoot"] * 1e3, 2),
                "max_acc": round(acc, 1),
                "max_jerk": round(jerk),
            }
        )
    rows.append(
        {
            "case": "Ruckig.update alone (16 joints)",
            "median_us": round(float(np.median(ruckig_ns)) / 1e3, 1),
            "p99_us": round(float(np.percentile(ruckig_ns, 99)) / 1e3, 1),
            "vs_baseline": f"{float(np.median(ruckig_ns)) / base:.2f}x",
        }
    )
    return {"rows": rows, "notes": _targets(rows, rows_by, s, v)}


RATE_WARM = 90  # ticks left out of every figure: the first second (caches, the first catch-up)


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _targets(rows: list[dict], by: dict, s: Any, v: float) -> list[str]:
    ruckig = next(r for r in rows if r["case"] == "apply, limiter ruckig")
    floor = rows[-1]["median_us"]
    lag_r, lag_b = by["ruckig"]["lag"], by["braking"]["lag"]
    ok_limits = ruckig["max_acc"] <= s.max_acceleration * (1 + 1e-6) and ruckig["max_jerk"] <= s.max_jerk * (
        1 + 1e-6
    )
    v2a = v * v / (2 * s.max_acceleration) * 1e3
    return [
        (
            f"target: apply with ruckig <= {TARGET_APPLY_US:.0f} us: {ruckig['median_us']} us "
            f"(of which Ruckig.update {floor} us): {_verdict(ruckig['median_us'] <= TARGET_APPLY_US)}"
        ),
        (
            f"target: ruckig's lag at {v} rad/s <= {TARGET_LAG_RATIO:.0%} of the braking curve's: "
            f"{lag_r * 1e3:.3f} vs {lag_b * 1e3:.1f} mrad (v^2/2a = {v2a:.0f} mrad): "
            f"{_verdict(lag_r <= TARGET_LAG_RATIO * lag_b)}"
        ),
        (
            f"target: ruckig within max_acceleration {s.max_acceleration:g} and max_jerk {s.max_jerk:g} "
            f"on the stream: {ruckig['max_acc']} rad/s^2, {ruckig['max_jerk']} rad/s^3: {_verdict(ok_limits)}"
        ),
    ]


def run(args: Any) -> dict:
    from xrtk.errors import ConfigError

    issues = []
    if not 1 <= args.rounds <= 50:
        issues.append(f"--rounds {args.rounds}: out of range; valid: 1..50")
    if not 2.0 <= args.seconds <= 600.0:
        issues.append(f"--seconds {args.seconds}: out of range; valid: 2..600")
    if issues:
        raise ConfigError(issues)
    return bench(args.rounds, args.seconds)


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--rounds", type=int, default=5, help="interleaved rounds per limiter, 1..50 (default 5)"
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="stream length (s), 2..600 (default 20)")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "safety",
            "safety layer limiters (off, braking, ruckig): apply time, lag, overshoot, limits held",
            run,
            add_arguments,
        )
    ]
