"""``xrtk bench control``: arm IK and hand retargeting, side by side with their baselines, one run.

Arms: the dual 6-DoF arms with grippers of the ``dual_ur5e`` scene, one IK solve per 90 Hz tick on
a recorded sequence of clutched targets from the synthetic operator. Baseline: placo's KinematicsSolver
called directly with the same tasks, weights and limits. Rows for the ``placo`` backend, the ``qp``
backend (OSQP kept alive and warm-started, and daqp through qpsolvers), with and without the
manipulability term, and the whole ``arm-ik`` mode update on the operator's frames (clutch, frame
mapping, input checks, IK, error sampling; vs_baseline against the bare placo backend). Timed in
alternating rounds so drift of a shared machine hits every case alike.

Hands: the Allegro hand (example-robot-data) on the same OpenXR-shaped keypoint sequence (the
synthetic operator's hand opening and closing) for each target set: the ``fast`` backend and
dex-retargeting (when installed); median and p99 per solve, fingertip error (robot wrist->tip vs
alpha * human wrist->tip).
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from xrtk.argtypes import at_least
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.stats import machine_description


def _stats(ns: list[int]) -> tuple[float, float]:
    a = np.array(ns) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def dual_arm_description():
    """The dual UR5e scene's description (two 6-DoF arms with grippers and a head)."""
    from xrtk.robots.models import get_scene

    return get_scene("dual_ur5e").description, "dual_ur5e scene"


def operator_frames(ticks: int) -> list:
    """The synthetic operator's frames at 90 Hz, grip held throughout."""
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings

    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, engaged_s=1e6, cycle_s=2e6))
    return [op.frame_at(k / 90) for k in range(ticks)]


class _ModeTicks:
    """The whole ``arm-ik`` update per tick on recorded frames; the robot follows each command exactly."""

    def __init__(self, desc, q0: np.ndarray, frames: list):
        from xrtk.interfaces import BuildContext
        from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings
        from xrtk.types import RobotCommand, RobotState

        self.mode = ArmIKMode(ArmIKSettings(), BuildContext(description=desc))
        self.q = q0.copy()
        self.state = RobotState(desc.joint_names, self.q, np.zeros_like(self.q))
        self.mode.start(self.state)
        self.command = RobotCommand.empty(desc.joint_names)
        self.frames = frames

    def tick(self, k: int) -> int:
        """Run tick ``k``; the mode update's time (ns)."""
        cmd = self.command
        cmd.clear()
        t0 = time.perf_counter_ns()
        self.mode.update(self.frames[k], self.state, cmd, 1 / 90)
        dt = time.perf_counter_ns() - t0
        ok = ~np.isnan(cmd.position)
        self.q[ok] = cmd.position[ok]
        return dt


def record_targets(desc, frames: list) -> tuple[list[dict], np.ndarray]:
    """Clutched targets per tick of ``frames`` (once both arms are engaged), and the start q."""
    mode = _ModeTicks(desc, desc.home_position(), frames)
    be = mode.mode.backend
    targets = []
    for k in range(len(frames)):
        mode.tick(k)
        if all(be.targets[s] is not None for s in desc.arms):
            targets.append({s: be.targets[s].copy() for s in desc.arms})
    return targets, desc.home_position()


class _DirectPlaco:
    """placo's solver used directly, with the same tasks, weights and limits as the placo backend."""

    def __init__(self, desc, q0: np.ndarray, options, dt: float = 1 / 90):
        from xrtk.kinematics import kinematic_urdf
        from xrtk.plugins.ik.backends import import_placo

        placo = import_placo()
        self.robot = placo.RobotWrapper(desc.urdf, placo.Flags.ignore_collisions, kinematic_urdf(desc.urdf))
        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.mask_fbase(True)
        self.solver.enable_joint_limits(True)
        self.solver.enable_velocity_limits(True)
        self.solver.dt = dt
        owned = [j for a in desc.arms.values() for j in a.joints]
        for j in self.robot.joint_names():
            if j not in owned:
                self.solver.mask_dof(j)
        for i, n in enumerate(desc.joint_names):
            if n in owned:
                self.robot.set_joint_limits(n, float(desc.lower[i]), float(desc.upper[i]))
                self.robot.set_velocity_limit(n, float(desc.velocity_limit[i] * options.velocity_scale))
            if n in self.robot.joint_names():
                self.robot.set_joint(n, float(q0[i]))
        self.tasks = {}
        for side, a in desc.arms.items():
            t = self.solver.add_frame_task(a.ee_frame, np.eye(4))
            t.configure(f"{side}_ee", "soft", 1.0, 0.5)
            self.tasks[side] = t
            if options.manipulability_weight > 0:
                self.solver.add_manipulability_task(a.ee_frame, "both", 1.0).configure(
                    f"{side}_m", "soft", options.manipulability_weight
                )
        post = self.solver.add_joints_task()
        post.set_joints({j: float(q0[desc.index(j)]) for j in owned})
        post.configure("posture", "soft", options.posture_weight)
        self.solver.add_regularization_task(options.damping)
        self.robot.update_kinematics()

    def tick(self, targets: dict) -> np.ndarray:
        for side, t in self.tasks.items():
            t.T_world_frame = targets[side]
        self.robot.update_kinematics()
        self.solver.solve(True)
        return self.robot.state.q  # a teleop loop reads the solution to command the robot


def _arm_cases(desc, q0: np.ndarray, frames: list) -> dict[str, Any]:
    """Case name -> a factory of a fresh solver (placo direct, a backend, or the whole mode)."""
    from xrtk.plugins.ik.backends import BACKENDS, ArmTaskSpec, SolverOptions

    specs = [ArmTaskSpec(s, a.joints, a.ee_frame) for s, a in desc.arms.items()]
    limits = (desc.lower, desc.upper, desc.velocity_limit)

    def backend(name: str, **opt):
        be = BACKENDS[name](
            desc.urdf, desc.joint_names, *limits, specs, SolverOptions(**opt), 1 / 90, desc.mimic
        )
        be.sync(q0)
        be.set_posture(q0)
        return be

    return {
        "placo called directly (baseline)": lambda: _DirectPlaco(desc, q0, SolverOptions()),
        "arm-ik backend placo": lambda: backend("placo"),
        "arm-ik backend qp (osqp warm)": lambda: backend("qp", solver="osqp"),
        "arm-ik backend qp (daqp)": lambda: backend("qp", solver="daqp"),
        "arm-ik backend qp (osqp via qpsolvers, new solver each tick)": lambda: backend(
            "qp", solver="qpsolvers:osqp"
        ),
        "placo direct + manipulability 1e-3": lambda: _DirectPlaco(
            desc, q0, SolverOptions(manipulability_weight=1e-3)
        ),
        "arm-ik placo + manipulability 1e-3": lambda: backend("placo", manipulability_weight=1e-3),
        "arm-ik qp (daqp) + manipulability 1e-3": lambda: backend(
            "qp", solver="daqp", manipulability_weight=1e-3
        ),
        "arm-ik mode update (placo), whole tick": lambda: _ModeTicks(desc, q0, frames),
    }


def _baseline(case: str) -> str:
    """The case ``case`` is compared with: placo direct (same manipulability setting); the mode
    update against the bare placo backend."""
    if "manipulability" in case:
        return "placo direct + manipulability 1e-3"
    if case.startswith("arm-ik mode update"):
        return "arm-ik backend placo"
    return "placo called directly (baseline)"


def _time_round(solver: Any, targets: list[dict], warm: int) -> list[int]:
    """One warm loop of ``solver`` over the recorded targets, as in the control loop: the time (ns)
    of each tick after the first ``warm``."""
    pc = time.perf_counter_ns
    out = []
    for k, tg in enumerate(targets):
        if isinstance(solver, _ModeTicks):
            dt = solver.tick(k)
        elif isinstance(solver, _DirectPlaco):
            t0 = pc()
            solver.tick(tg)
            dt = pc() - t0
        else:
            t0 = pc()
            for s, target in tg.items():
                solver.set_target(s, target)
            solver.solve()
            solver.q  # noqa: B018 - read the solution, as the direct loop does
            dt = pc() - t0
        if k >= warm:
            out.append(dt)
    return out


def _tracking_error_mm(solver: Any, desc, fk, last: dict) -> float:
    """Mean distance (mm) of the arms' end effectors in the solver's solution from the last targets."""
    if isinstance(solver, _DirectPlaco):
        solver.robot.update_kinematics()
        ee = {s: solver.robot.get_T_world_frame(a.ee_frame)[:3, 3] for s, a in desc.arms.items()}
    else:
        be = solver.mode.backend if isinstance(solver, _ModeTicks) else solver
        fk.set_configuration(be.q)
        ee = {s: fk.frame(fk.frame_id(a.ee_frame))[:3, 3] for s, a in desc.arms.items()}
    return 1e3 * float(np.mean([np.linalg.norm(ee[s] - last[s][:3, 3]) for s in desc.arms]))


def bench_arms(ticks: int, rounds: int) -> tuple[list[dict], list[str]]:
    from xrtk.kinematics import KinematicModel

    desc, label = dual_arm_description()
    frames = operator_frames(ticks + 30)
    targets, q0 = record_targets(desc, frames)
    cases = _arm_cases(desc, q0, frames[-len(targets) :])
    times: dict[str, list[int]] = {k: [] for k in cases}
    errors: dict[str, list[float]] = {k: [] for k in cases}
    round_medians: dict[str, list[float]] = {k: [] for k in cases}
    fk = KinematicModel.of(desc)
    warm = 30
    for _ in range(rounds):
        solvers = {name: make() for name, make in cases.items()}
        # each case runs a whole round on its own (a warm loop, as in the control loop); the cases
        # alternate round after round so a shared machine's drift hits all of them alike
        for name, solver in solvers.items():
            ts = _time_round(solver, targets, warm)
            times[name] += ts
            round_medians[name].append(float(np.median(ts)))
        for name, solver in solvers.items():  # final tracking error (IK solution vs last target)
            errors[name].append(_tracking_error_mm(solver, desc, fk, targets[-1]))
    rows = []
    for name in cases:
        med, p99 = _stats(times[name])
        # the ratio of each round's medians (a case and its baseline ran back to back), median over rounds
        ratio = float(np.median(np.array(round_medians[name]) / np.array(round_medians[_baseline(name)])))
        rows.append(
            {
                "case": f"arms: {name}",
                "median_us": round(med, 1),
                "p99_us": round(p99, 1),
                "vs_baseline": round(ratio, 2),
                "error": f"{np.mean(errors[name]):.2f} mm",
            }
        )
    notes = [
        (
            f"arms: {label}, {len(desc.arms)} x 6 joints, {ticks} ticks x {rounds} rounds (first {warm} of each "
            "dropped); error = IK end effector vs the last target (mm); vs_baseline = median over rounds of "
            "(this case's median / placo direct's median in that round, same manipulability setting; "
            "the mode update against the placo backend alone)"
        )
    ]
    return rows, notes


def _coupled_allegro(urdf: str) -> str:
    """The Allegro URDF with each finger's distal joint coupled to the one before it
    (q3 = 0.8 q2 + 0.05, <mimic>), like the INSPIRE hand's linkages; written to a temp file."""
    import re
    import tempfile
    from pathlib import Path

    text = Path(urdf).read_text()
    for finger in (0, 4, 8):
        src, dst = f"joint_{finger + 2}.0", f"joint_{finger + 3}.0"
        text = re.sub(
            rf'(<joint name="{re.escape(dst)}"[^>]*>)',
            rf'\1<mimic joint="{src}" multiplier="0.8" offset="0.05"/>',
            text,
        )
    path = Path(tempfile.mkdtemp(prefix="xrtk-bench-")) / "allegro_coupled.urdf"
    path.write_text(text)
    return str(path)


def _hand_keypoints(frames: int) -> list[np.ndarray]:
    """The synthetic operator's right hand opening and closing (0.25 Hz), as 21 keypoints per frame."""
    from xrtk.devices.synthetic import synthetic_hand
    from xrtk.plugins.hand.keypoints import hand_keypoints
    from xrtk.types import axis_angle_matrix

    wrist = np.eye(4)
    wrist[:3, :3] = axis_angle_matrix((0, 1, 0), 0.4)
    wrist[:3, 3] = (0.2, -0.3, -0.4)
    return [
        hand_keypoints(synthetic_hand(wrist, 0.5 - 0.5 * np.cos(2 * np.pi * 0.25 * k / 90), "right"))
        for k in range(frames)
    ]


def _have_dex() -> bool:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import dex_retargeting  # noqa: F401
    except ImportError:
        return False
    return True


def _time_hand(built: dict[str, Any], spec: Any, kps: list[np.ndarray], warm: int) -> dict:
    """name -> (median us, p99 us, fingertip error mm) of each retargeter over the keypoints, the
    backends alternating chunk by chunk (each keeps its own state)."""
    ts: dict[str, list[int]] = {n: [] for n in built}
    errs: dict[str, list[float]] = {n: [] for n in built}
    chunk = 40
    for c0 in range(0, len(kps), chunk):
        for name, r in built.items():
            for k in range(c0, min(c0 + chunk, len(kps))):
                kp = kps[k]
                human = spec.human_vectors(kp)
                t0 = time.perf_counter_ns()
                if name == "fast":
                    r.retarget(human)
                else:
                    r.retarget(human, kp)
                dt = time.perf_counter_ns() - t0
                if k >= warm:
                    ts[name].append(dt)
                    errs[name].append(float(np.mean(r.fingertip_error(kp))))
    return {name: (*_stats(ts[name]), 1e3 * float(np.mean(errs[name]))) for name in built}


def _hand_rows(label: str, res: dict) -> list[dict]:
    rows = []
    for name, (med, p99, err) in res.items():
        row = {
            "case": f"hand {label}: {name}",
            "median_us": round(med, 1),
            "p99_us": round(p99, 1),
            "vs_baseline": "",
            "error": f"{err:.2f} mm",
        }
        if name == "fast" and "dex-retargeting" in res:
            d = res["dex-retargeting"]
            row["vs_baseline"] = f"{d[0] / med:.1f}x faster, err {err / d[2]:.2f}x"
        rows.append(row)
    return rows


def bench_hands(frames: int, dex: bool = True) -> tuple[list[dict], list[str]]:
    import shutil
    from pathlib import Path

    from xrtk.plugins.hand.retarget import DexRetargeter, FastRetargeter, RetargetSpec
    from xrtk.robots.models.erd import robot_data_urdf

    urdf = robot_data_urdf("allegro_hand_description/urdf/allegro_right_hand.urdf")
    joints = tuple(f"joint_{i}.0" for i in range(16))
    tips = ("link_15.0_tip", "link_3.0_tip", "link_7.0_tip", "link_11.0_tip")  # thumb, index, middle, ring
    kps = _hand_keypoints(frames)
    have_dex = dex and _have_dex()
    rows = []
    warm = 20
    coupled = _coupled_allegro(urdf)
    for label, target, model in (
        ("vector", "vector", urdf),
        ("position", "position", urdf),
        ("dexpilot", "dexpilot", urdf),
        ("vector, coupled", "vector", coupled),
    ):
        spec = RetargetSpec(model, joints, "palm_link", tips, wrist_offset=(0.0, 0.0, -0.095), target=target)
        built: dict[str, Any] = {"fast": FastRetargeter(spec)}
        if have_dex:
            built["dex-retargeting"] = DexRetargeter(spec)
        res = _time_hand(built, spec, kps, warm)
        for r in built.values():
            if hasattr(r, "close"):
                r.close()
        rows += _hand_rows(label, res)
    shutil.rmtree(Path(coupled).parent, ignore_errors=True)
    notes = [
        "hand 'vector, coupled': the same hand with 3 distal joints coupled by <mimic> (13 free joints)",
        (
            f"hands: Allegro (example-robot-data, wrist 0.095 m behind palm_link), {frames} frames of the "
            f"synthetic hand opening and closing (first {warm} dropped); error = mean fingertip distance "
            "robot wrist->tip vs the human's (mm); vs_baseline = dex median / fast median, fast error / dex error"
        ),
    ]
    if not have_dex:
        notes.append("dex-retargeting is not installed (pip install 'xrtk[dex]'): no hand baseline rows")
    return rows, notes


def run(args: Any) -> dict:
    warnings.filterwarnings("ignore", module="qpsolvers")  # osqp deprecation, sparse conversion notices
    rows, notes = [], []
    if not args.hands_only:
        r, n = bench_arms(args.ticks, args.rounds)
        rows += r
        notes += n
    if not args.arms_only:
        r, n = bench_hands(args.hand_frames, dex=not args.no_dex)
        rows += r
        notes += n
    return {
        "rows": rows,
        "columns": ["case", "median_us", "p99_us", "vs_baseline", "error"],
        "notes": notes,
        "machine": machine_description(),
    }


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--ticks", type=at_least(1), default=900, help="IK ticks per round (default 900 = 10 s)"
    )
    parser.add_argument(
        "--rounds", type=at_least(1), default=5, help="alternating rounds per case (default 5)"
    )
    parser.add_argument(
        "--hand-frames", type=at_least(1), default=300, help="hand frames per backend (default 300)"
    )
    parser.add_argument("--arms-only", action="store_true")
    parser.add_argument("--hands-only", action="store_true")
    parser.add_argument("--no-dex", action="store_true", help="skip the dex-retargeting rows")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "control",
            "arm IK (placo / qp vs placo direct) and hand retargeting (fast vs dex-retargeting)",
            run,
            add_arguments,
        )
    ]
