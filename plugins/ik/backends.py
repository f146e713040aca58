"""IK backends for ``arm-ik``: ``placo`` (the paper's solver) and ``qp`` (Pinocchio + qpsolvers).

Both solve, once per tick, for a joint step dq over the owned arm joints

    min  sum_i w_i ||J_i dq - e_i||^2 + (lambda0 + c E) ||dq||^2 + w_p ||dq - (q_posture - q)||^2 - w_m grad(m) dq
    s.t. q_lower <= q + dq <= q_upper,  |dq| <= v_max dt

with one frame task per engaged arm (position and/or orientation rows), optional position tasks
on chosen links (the elbow), a posture task, a manipulability term m = sqrt(det(J J^T)) and a damping that grows with the
task error (E = 1/2 sum_i w_i ||e_i||^2, Levenberg-Marquardt style): a target that stays out of reach
makes the step small instead of letting the arm flip at the velocity limit every tick.

Both keep an internal configuration (the last solution) over the robot description's joints;
``sync`` copies measured joints into it. Whatever they are given, they stay usable: a target that
is not finite or lies beyond :data:`~xrtk.plugins.inputs.PLAUSIBLE_RANGE_M` is refused (the previous
one stands; counted in ``rejected``), a solution that is not finite is a failure (the previous
configuration stands), and :meth:`IKBackend.ensure_finite` resets a state that became non-finite from
the measured joints (``resets``). Units: metres, radians, seconds.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk.kinematics import (
    JointMap,
    KinematicModel,
    import_pinocchio,
    index_or_slice,
    kinematic_urdf,
    mimic_joints,
)
from xrtk.plugins.inputs import PLAUSIBLE_RANGE_M, finite, within
from xrtk.types import MimicJoint


def import_placo() -> Any:
    """``import placo`` (which imports pinocchio) without pinocchio's import-time DeprecationWarning."""
    import_pinocchio()
    import placo

    return placo


@dataclass
class ArmTaskSpec:
    """What one arm's tasks are: its joints, end-effector frame, tracked components and weights."""

    side: str
    joints: tuple[str, ...]
    ee_frame: str
    tracking: str = "pose"  # pose | position | orientation
    position_weight: float = 1.0
    orientation_weight: float = 0.5
    links: tuple[tuple[str, float], ...] = ()  # extra position tasks: (link, weight), e.g. the elbow


@dataclass
class SolverOptions:
    """Weights shared by both backends (see the module docstring)."""

    damping: float = 1e-4
    error_damping: float = 2.0
    posture_weight: float = 1e-4
    manipulability_weight: float = 0.0
    velocity_scale: float = 0.95
    solver: str = "osqp"


class IKBackend:
    """Common state: the internal configuration ``q`` over ``joint_names``, targets, posture.

    ``mimic`` names the URDF's followers (None: its own ``<mimic>`` tags); both backends move them
    with their leaders in every pose they compute (the solvers do not see the coupling).
    """

    name = ""

    def __init__(
        self,
        urdf: str,
        joint_names: tuple[str, ...],
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        arms: list[ArmTaskSpec],
        options: SolverOptions,
        dt: float,
        mimic: Mapping[str, MimicJoint] | None = None,
    ):
        self.urdf = str(urdf)
        self.joint_names = tuple(joint_names)
        self.mimic = dict(mimic_joints(kinematic_urdf(self.urdf)) if mimic is None else mimic)
        self.arms = {a.side: a for a in arms}
        self.options = options
        self.dt = dt
        self.lower = np.asarray(lower, float)
        self.upper = np.asarray(upper, float)
        self.vmax = np.asarray(velocity_limit, float) * options.velocity_scale
        self.index = {n: i for i, n in enumerate(self.joint_names)}
        self.arm_idx = {a.side: np.array([self.index[j] for j in a.joints], dtype=np.intp) for a in arms}
        self.owned_idx = np.array([self.index[j] for a in arms for j in a.joints], dtype=np.intp)
        self._q = np.zeros(len(self.joint_names))
        self.posture = np.zeros(len(self.joint_names))
        self.targets: dict[str, np.ndarray | None] = {a.side: None for a in arms}
        self.link_targets: dict[tuple[str, int], np.ndarray | None] = {
            (a.side, k): None for a in arms for k in range(len(a.links))
        }
        self.active: dict[str, bool] = {a.side: False for a in arms}
        self.failures = 0
        self.rejected: dict[str, int] = {a.side: 0 for a in arms}  # targets refused, per arm
        self.resets = 0  # non-finite states reset from the measured joints
        self.last_damping = 0.0
        self._dirty = True

    # -- state -----------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The internal configuration (the last solution) over ``joint_names``."""
        return self._q

    def sync(self, position: np.ndarray, sides: list[str] | None = None) -> None:
        """Copy measured joints into the internal configuration (all joints, or the arms ``sides``);
        a measured value that is not finite leaves that joint where it was."""
        q = self.q
        # a measured joint a hair outside its limits (simulator penetration, encoder noise) would make
        # the limit constraints infeasible: start from the nearest feasible configuration
        inside = np.where(np.isfinite(position), np.clip(position, self.lower, self.upper), q)
        if sides is None:
            q[:] = inside
        else:
            for s in sides:
                idx = self.arm_idx[s]
                q[idx] = inside[idx]
        self._dirty = True

    def set_posture(self, position: np.ndarray) -> None:
        self.posture[:] = np.where(np.isfinite(position), position, self.posture)

    def ensure_finite(self, position: np.ndarray) -> bool:
        """Reset the solver from ``position`` (the measured joints) when its own state is not finite.

        False when that is impossible because the measured arm joints are not finite either: the
        solver must not be used this tick. Costs a finiteness check of the owned joints."""
        if self._state_finite():
            return True
        if not np.isfinite(position[self.owned_idx]).all():
            return False
        self.resets += 1
        self._reset(position)
        return True

    def _state_finite(self) -> bool:
        return finite(self.q) and math.isfinite(self.last_damping)

    def _reset(self, position: np.ndarray) -> None:
        self.sync(position)
        self.last_damping = self.options.damping

    def _refused(self, side: str, target: np.ndarray | None) -> bool:
        """True (and counted) for a target that is not finite or implausibly far: it must not be used."""
        if target is None or within(target, PLAUSIBLE_RANGE_M):
            return False
        self.rejected[side] += 1
        return True

    def set_target(self, side: str, target: np.ndarray | None) -> None:
        """4x4 world target of ``side``'s end effector, or None to freeze that arm. A target that is not
        finite or lies beyond PLAUSIBLE_RANGE_M is refused: the previous one stands."""
        if self._refused(side, target):
            return
        self.targets[side] = target
        self.active[side] = target is not None

    def set_link_target(self, side: str, k: int, p: np.ndarray | None) -> None:
        """World position target of ``side``'s k-th extra link task, or None to switch it off (refused
        like :meth:`set_target`)."""
        if self._refused(side, p):
            return
        self.link_targets[side, k] = p

    def solve(self) -> None:
        raise NotImplementedError

    def ee_pose(self, side: str) -> np.ndarray:
        raise NotImplementedError

    def position_error(self, side: str) -> float:
        """Distance (m) of ``side``'s end effector in the internal configuration from its target
        (NaN without a target): how well the last solve reached it."""
        target = self.targets[side]
        if target is None:
            return math.nan
        t = target[:3, 3].tolist()
        p = self.ee_pose(side)[:3, 3].tolist()
        return math.hypot(t[0] - p[0], t[1] - p[1], t[2] - p[2])

    def link_position(self, side: str, k: int) -> np.ndarray:
        raise NotImplementedError


# ------------------------------------------------------------------------------------------------
class PlacoBackend(IKBackend):
    """PlaCo's KinematicsSolver: frame (or position/orientation) tasks, joints task, manipulability,
    a regularization task whose weight is the error-dependent damping; joint and velocity limits on."""

    name = "placo"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._load_robot()
        self.masked: dict[str, bool] = {}
        self.frame_tasks: dict[str, Any] = {}
        self.link_tasks: dict[tuple[str, int], Any] = {}
        self._assign: dict[str, Any] = {}
        for a in self.arms.values():
            self._add_arm_tasks(a)
        o = self.options
        self.posture_task = self.solver.add_joints_task()
        self.posture_task.configure("posture", "soft", o.posture_weight)
        self.damping_task = self.solver.add_regularization_task(o.damping)
        self.last_damping = o.damping
        self._lam0, self._lam_c = o.damping, 0.5 * o.error_damping
        self._n_active = 0
        self._pose_tasks = {s: self.frame_tasks[s] for s, a in self.arms.items() if a.tracking == "pose"}
        # (task whose error feeds the damping, its weight) per arm; the engaged arms' in _error_active
        self._error_list = {
            s: (self.frame_tasks[s].position(), a.position_weight)
            if a.tracking == "pose"
            else (
                self.frame_tasks[s],
                a.position_weight if a.tracking == "position" else a.orientation_weight,
            )
            for s, a in self.arms.items()
        }
        self._error_active: list = []

    def _load_robot(self) -> None:
        """placo's robot (its own model of the URDF, with a floating base) and solver, joint and
        velocity limits of the owned joints, every other joint masked; the joint map onto its q."""
        placo = self.placo = import_placo()
        self.robot = placo.RobotWrapper(self.urdf, placo.Flags.ignore_collisions, kinematic_urdf(self.urdf))
        self.joints = JointMap.build(self.robot.model, self.joint_names, self.mimic)
        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.mask_fbase(True)
        self.solver.enable_joint_limits(True)
        self.solver.enable_velocity_limits(True)
        self.solver.dt = self.dt
        self.owned = [j for a in self.arms.values() for j in a.joints]
        self._own_dst = np.array([self.index[j] for j in self.owned], dtype=np.intp)
        self._own_src = self.joints.q_index[self._own_dst]  # only the owned joints change in a solve
        missing = [j for j, qi in zip(self.owned, self._own_src) if qi < 0]
        if missing:
            raise KeyError(f"{self.urdf}: no joint(s) {', '.join(missing)}")
        self._solution = (index_or_slice(self._own_src), index_or_slice(self._own_dst))  # per-tick copy
        for j in set(self.robot.joint_names()) - set(self.owned):
            self.solver.mask_dof(j)
        for j in self.owned:
            i = self.index[j]
            self.robot.set_joint_limits(j, float(self.lower[i]), float(self.upper[i]))
            self.robot.set_velocity_limit(j, float(self.vmax[i]))
        self._qfull = self.robot.state.q.copy()
        self._dirty = True
        self._kinematics = False  # placo's kinematics are those of its current q

    def _add_arm_tasks(self, a: ArmTaskSpec) -> None:
        """The end-effector task of arm ``a`` (pose, position or orientation), its link tasks (off
        until they get a target), its manipulability task; the arm starts masked (not engaged)."""
        solver = self.solver
        if a.tracking == "pose":
            t = solver.add_frame_task(a.ee_frame, np.eye(4))
            t.configure(f"{a.side}_ee", "soft", a.position_weight, a.orientation_weight)
            self._assign[a.side] = lambda target, t=t: setattr(t, "T_world_frame", target)
        elif a.tracking == "position":
            t = solver.add_position_task(a.ee_frame, np.zeros(3))
            t.configure(f"{a.side}_ee", "soft", a.position_weight)
            self._assign[a.side] = lambda target, t=t: setattr(t, "target_world", target[:3, 3])
        else:
            t = solver.add_orientation_task(a.ee_frame, np.eye(3))
            t.configure(f"{a.side}_ee", "soft", a.orientation_weight)
            self._assign[a.side] = lambda target, t=t: setattr(t, "R_world_frame", target[:3, :3])
        self.frame_tasks[a.side] = t
        for k, (link, _w) in enumerate(a.links):
            lt = solver.add_position_task(link, np.zeros(3))
            lt.configure(f"{a.side}_link{k}", "soft", 0.0)
            self.link_tasks[a.side, k] = lt
        if self.options.manipulability_weight > 0:
            solver.add_manipulability_task(a.ee_frame, "both", 1.0).configure(
                f"{a.side}_manipulability", "soft", self.options.manipulability_weight
            )
        self._mask_arm(a.side, True)

    def _mask_arm(self, side: str, masked: bool) -> None:
        if self.masked.get(side) == masked:
            return
        for j in self.arms[side].joints:
            (self.solver.mask_dof if masked else self.solver.unmask_dof)(j)
        self.masked[side] = masked
        if hasattr(self, "_error_list"):
            self._error_active = [self._error_list[s] for s, m in self.masked.items() if not m]

    def sync(self, position: np.ndarray, sides: list[str] | None = None) -> None:
        super().sync(position, sides)
        # an arm that is not engaged holds a task satisfied where it stands, so its (stale) error
        # never feeds the damping of the engaged arms
        self._push_q()
        for side in self.arms:
            if not self.active[side]:
                self._assign[side](self.robot.get_T_world_frame(self.arms[side].ee_frame))

    def set_posture(self, position: np.ndarray) -> None:
        super().set_posture(position)
        self.posture_task.set_joints({j: float(self.posture[self.index[j]]) for j in self.owned})

    def set_target(self, side: str, target: np.ndarray | None) -> None:
        if target is None:
            self._freeze(side)
            return
        if not within(target, PLAUSIBLE_RANGE_M):  # refused: the previous target stands
            self.rejected[side] += 1
            return
        self.targets[side] = target
        if not self.active[side]:
            self.active[side] = True
            self._n_active += 1
            self._mask_arm(side, False)
        t = self._pose_tasks.get(side)  # the per-tick path: one assignment
        if t is not None:
            t.T_world_frame = target
        else:
            self._assign[side](target)

    def _freeze(self, side: str) -> None:
        self.targets[side] = None
        if not self.active[side]:
            return
        self.active[side] = False
        self._n_active -= 1
        self._mask_arm(side, True)
        # the frozen arm's task is satisfied where the arm stopped (no error feeds the damping)
        self._push_q()
        self._assign[side](self.robot.get_T_world_frame(self.arms[side].ee_frame))

    def set_link_target(self, side: str, k: int, p: np.ndarray | None) -> None:
        if self._refused(side, p):
            return
        super().set_link_target(side, k, p)
        lt = self.link_tasks[side, k]
        if p is None:
            lt.configure(f"{side}_link{k}", "soft", 0.0)
        else:
            lt.configure(f"{side}_link{k}", "soft", self.arms[side].links[k][1])
            lt.target_world = p

    def _reset(self, position: np.ndarray) -> None:
        super()._reset(position)
        self.damping_task.set_weight(self._lam0)
        self.last_damping = self._lam0

    def _push_q(self) -> None:
        """placo's robot at the internal configuration, its kinematics computed (once per change)."""
        if self._dirty:
            self.robot.state.q = self.joints.write(self.q, self._qfull)
            self._dirty = False
            self._kinematics = False
        if not self._kinematics:
            self.robot.update_kinematics()
            self._kinematics = True

    def ee_pose(self, side: str) -> np.ndarray:
        self._push_q()
        return self.robot.get_T_world_frame(self.arms[side].ee_frame)

    def link_position(self, side: str, k: int) -> np.ndarray:
        self._push_q()
        return self.robot.get_T_world_frame(self.arms[side].links[k][0])[:3, 3]

    def solve(self) -> None:
        if not self._n_active:
            return
        self._push_q()
        # error-dependent damping from the task errors placo computed on the previous solve (one tick
        # behind: cheap, and the error changes little from one tick to the next)
        energy = 0.0
        for task, w in self._error_active:  # the engaged arms' tasks
            e = task.error_norm()
            energy += w * e * e
        lam = self._lam0 + self._lam_c * energy
        if not math.isfinite(lam):  # task errors placo could not compute: plain damping
            lam = self._lam0
        if abs(lam - self.last_damping) > 0.05 * self.last_damping:
            self.damping_task.set_weight(lam)
            self.last_damping = lam
        try:
            self.solver.solve(True)
        except RuntimeError:
            self.failures += 1
            self._dirty = True  # put the previous solution back into placo on the next solve
            self._kinematics = False
            return
        self._kinematics = False  # placo's robot moved to the solution
        src, dst = self._solution
        solution = self.robot.state.q[src]  # only the owned arm joints change in a solve
        if not finite(solution):
            self.failures += 1
            self._dirty = True
            return
        self._q[dst] = solution
        # the kinematics at the solution: the error report reads them now, the next solve starts from them
        self.robot.update_kinematics()
        self._kinematics = True


# ------------------------------------------------------------------------------------------------
class QPBackend(IKBackend):
    """Pinocchio Jacobians and a QP through qpsolvers (``solver``: daqp, proxqp, ...), or OSQP kept
    alive across ticks and warm-started (``solver: osqp``). A failed solve keeps the previous q."""

    name = "qp"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.km = KinematicModel(self.urdf, self.joint_names, self.mimic)
        pin = self.km.pin
        self.pin = pin
        owned = [j for a in self.arms.values() for j in a.joints]
        mapped = self.km.joints.mapped[self.owned_idx]
        if not mapped.all():
            missing = [j for j, m in zip(owned, mapped) if not m]
            raise KeyError(f"{self.urdf}: no joint(s) {', '.join(missing)}")
        self.cols = self.km.joints.v_index[self.owned_idx]  # velocity columns of the owned joints
        self.n = len(owned)
        self.arm_slice = {}
        k = 0
        for a in self.arms.values():
            self.arm_slice[a.side] = slice(k, k + len(a.joints))
            k += len(a.joints)
        self.ee_id = {a.side: self.km.frame_id(a.ee_frame) for a in self.arms.values()}
        self.link_id = {
            (a.side, k): self.km.frame_id(link)
            for a in self.arms.values()
            for k, (link, _) in enumerate(a.links)
        }
        self.rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self.solver_name = self.options.solver
        self._osqp = None
        self.iterations = 0

    def _reset(self, position: np.ndarray) -> None:
        super()._reset(position)
        self._osqp = None

    def _fk(self) -> None:
        self.km.set_configuration(self.q)

    def ee_pose(self, side: str) -> np.ndarray:
        self._fk()
        return self.km.frame(self.ee_id[side])

    def link_position(self, side: str, k: int) -> np.ndarray:
        self._fk()
        return self.km.frame(self.link_id[side, k])[:3, 3]

    @staticmethod
    def _manipulability_gradient(j: np.ndarray) -> np.ndarray:
        """d m / d q for an all-revolute serial chain (J: 6 x n, rows v then w, world-aligned).

        dJ/dq_i column k: angular w_i x w_k (i < k, else 0); linear w_min(i,k) x v_max(i,k)
        (Haviland & Corke's manipulator Hessian); dm/dq_i = m tr((J J^T)^-1 J (dJ/dq_i)^T)."""
        from scipy.linalg.lapack import dposv

        n = j.shape[1]
        jv, jw = j[:3], j[3:]  # (3, n)
        c, ij, info = dposv(j @ j.T, j)  # Cholesky of J J^T and (J J^T)^-1 J in one LAPACK call
        if info != 0:
            return np.zeros(n)
        m = float(np.prod(np.diag(c)))  # sqrt(det(J J^T)) = prod(diag(L))
        if m <= 1e-6:
            return np.zeros(n)
        s = np.zeros((n, 3, 3))  # skew(w_a)
        s[:, 0, 1], s[:, 0, 2], s[:, 1, 2] = -jw[2], jw[1], -jw[0]
        s[:, 1, 0], s[:, 2, 0], s[:, 2, 1] = jw[2], -jw[1], jw[0]
        cwv = (s @ jv).transpose(0, 2, 1)  # [a, b] = w_a x v_b
        cww = (s @ jw).transpose(0, 2, 1)  # [a, b] = w_a x w_b
        lo, hi, upper = _pair_indices(n)
        h = np.concatenate([cwv[lo, hi], cww * upper], axis=2)  # (i, k, 6): column k of dJ/dq_i
        # tr(inv J H_i^T) = sum_k (inv J)[:, k] . H_i[:, k]
        return m * np.einsum("rk,ikr->i", ij, h)

    def solve(self) -> None:
        if not any(self.active.values()):
            return
        pin, km, o = self.pin, self.km, self.options
        pin.computeJointJacobians(km.model, km.data, km.configuration(self.q))
        pin.updateFramePlacements(km.model, km.data)
        n = self.n
        H = np.zeros((n, n))
        g = np.zeros(n)
        energy = 0.0
        free = np.zeros(n, dtype=bool)
        q_own = self.q[self.owned_idx]
        for side, a in self.arms.items():
            if self.targets[side] is not None:
                free[self.arm_slice[side]] = True
                energy += self._arm_terms(a, H, g)
        lam = o.damping + o.error_damping * energy
        self.last_damping = lam
        H[np.diag_indices(n)] += lam + o.posture_weight
        g -= o.posture_weight * (self.posture[self.owned_idx] - q_own)
        vstep = self.vmax[self.owned_idx] * self.dt
        lb = np.maximum(self.lower[self.owned_idx] - q_own, -vstep)
        ub = np.minimum(self.upper[self.owned_idx] - q_own, vstep)
        lb[~free] = 0.0  # frozen arms do not move
        ub[~free] = 0.0
        lb = np.minimum(lb, 0.0)  # a joint outside its limits may always move back
        ub = np.maximum(ub, 0.0)
        # a non-finite Jacobian or error reaches every entry of g (0 * NaN is NaN): never hand it to a solver
        dq = self._qp(H, g, lb, ub) if finite(g) and math.isfinite(lam) else None
        if dq is None or not finite(dq):
            self.failures += 1
            self._osqp = None  # a solver that failed may keep a poisoned factorisation: set up afresh
            return
        dq = np.clip(dq, lb, ub)
        self.q[self.owned_idx] = q_own + dq

    def _arm_terms(self, a: ArmTaskSpec, H: np.ndarray, g: np.ndarray) -> float:
        """Add engaged arm ``a``'s tasks (end effector, link tasks, manipulability) to the QP's H and
        g (in place, after the joint Jacobians were computed); returns its task error energy."""
        pin, km, o = self.pin, self.km, self.options
        target = self.targets[a.side]
        assert target is not None
        fid = self.ee_id[a.side]
        cur = km.data.oMf[fid]
        J = pin.getFrameJacobian(km.model, km.data, fid, self.rf)[:, self.cols]
        e = np.concatenate([target[:3, 3] - cur.translation, pin.log3(target[:3, :3] @ cur.rotation.T)])
        w = np.array([a.position_weight] * 3 + [a.orientation_weight] * 3)
        if a.tracking == "position":
            w[3:] = 0.0
        elif a.tracking == "orientation":
            w[:3] = 0.0
        H += J.T @ (w[:, None] * J)
        g -= J.T @ (w * e)
        for k, (_link, lw) in enumerate(a.links):
            p = self.link_targets[a.side, k]
            if p is None:
                continue
            lid = self.link_id[a.side, k]
            Jl = pin.getFrameJacobian(km.model, km.data, lid, self.rf)[:3, self.cols]
            el = p - km.data.oMf[lid].translation
            H += lw * Jl.T @ Jl
            g -= lw * Jl.T @ el
        if o.manipulability_weight > 0:
            sl = self.arm_slice[a.side]
            g[sl] -= o.manipulability_weight * self._manipulability_gradient(J[:, sl])
        return 0.5 * float(w @ (e * e))

    def _qp(self, H: np.ndarray, g: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
        if self.solver_name == "osqp":
            return self._osqp_solve(H, g, lb, ub)
        import qpsolvers

        # "qpsolvers:osqp" goes through qpsolvers (a new OSQP solver each call: the slow way, for comparison)
        name = self.solver_name.split(":", 1)[-1]
        if name == "osqp":  # osqp through qpsolvers warns (raise_error default, sparse conversion)
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return qpsolvers.solve_qp(H, g, lb=lb, ub=ub, solver=name)
        return qpsolvers.solve_qp(H, g, lb=lb, ub=ub, solver=name)

    def _osqp_solve(self, H, g, lb, ub):
        import osqp
        import scipy.sparse as sp

        n = self.n
        if self._osqp is None:
            # dense upper triangle in CSC order: column c holds rows 0..c
            self._rows = np.concatenate([np.arange(c + 1) for c in range(n)])
            self._cols = np.concatenate([np.full(c + 1, c) for c in range(n)])
            indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
            P = sp.csc_matrix((H[self._rows, self._cols], self._rows, indptr), shape=(n, n))
            A = sp.identity(n, format="csc")
            self._osqp = osqp.OSQP()
            self._osqp.setup(
                P=P,
                q=g,
                A=A,
                l=lb,
                u=ub,
                verbose=False,
                warm_starting=True,
                polishing=False,
                eps_abs=1e-6,
                eps_rel=1e-6,
                max_iter=4000,
            )
        else:
            self._osqp.update(Px=H[self._rows, self._cols], q=g, l=lb, u=ub)
        res = self._osqp.solve(raise_error=False)
        self.iterations += int(res.info.iter)
        if res.x is None or res.info.status_val not in (1, 2) or not np.all(np.isfinite(res.x)):
            return None
        return np.asarray(res.x)


@functools.lru_cache(maxsize=16)
def _pair_indices(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return np.minimum(i, k), np.maximum(i, k), (i < k)[..., None].astype(float)


BACKENDS = {"placo": PlacoBackend, "qp": QPBackend}
