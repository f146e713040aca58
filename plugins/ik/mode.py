"""Control mode ``arm-ik``: clutched end-effector tracking for every arm of the robot.

Per arm: a device pose (controller, tracked hand wrist, or body joint) drives a
:class:`ClutchedPoseTracker`; the targets go to one IK problem (backend ``placo`` or ``qp``) over all
arm joints, with optional elbow position tasks from motion trackers or body joints; the trigger
drives the gripper. Everything defaults from the robot description (sides = ``description.arms``).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from xrtk.capabilities import ShowsTargets
from xrtk.interfaces import BuildContext, ControlMode
from xrtk.kinematics import KinematicModel, index_or_slice, pose_error
from xrtk.plugins.ik.backends import BACKENDS, ArmTaskSpec, SolverOptions
from xrtk.plugins.ik.clutch import ClutchedPoseTracker
from xrtk.plugins.inputs import analog, plausible_pose
from xrtk.settings import setting
from xrtk.types import HAND_JOINT_NAMES, HAND_POSITION_VALID, Pose, RobotCommand, RobotState, XRFrame

WRIST = HAND_JOINT_NAMES.index("wrist")

Vec3 = tuple[float, float, float]


@dataclass
class LinkTaskSettings:
    """An extra position task pulling a robot link (the elbow) after a motion tracker or body joint.

    The link follows the tracked point's displacement since the clutch engaged (scaled like the end
    effector), with its own weight (keep it well below the end effector's so the hand stays put).
    As ``elbow:`` the link and body joint default to the description's elbow frame and ``<side>_elbow``;
    in ``links:`` name them.
    """

    source: Literal["tracker", "body"] = setting("body", "motion tracker or body joint")
    serial: str = setting("", "motion tracker serial (source: tracker)")
    body_joint: str = setting("", "body joint name (elbow: default <side>_elbow)")
    frame: str = setting("", "robot link to pull (elbow: default the description's elbow_frame)")
    weight: float = setting(0.02, "task weight (end effector position weight is 1)", min=0.0)


@dataclass
class ArmSettings:
    """Per-arm overrides; empty values take the robot description's and the mode's defaults."""

    source: Literal["controller", "hand", "body"] = setting(
        "controller", "what drives the end effector: controller pose, hand wrist, body joint"
    )
    body_joint: str = setting("", "body joint for source: body (default <side>_wrist)")
    engage: Literal["auto", "grip", "tracked", "always"] = setting(
        "auto", "clutch: grip button, while tracked, always (auto: grip for controllers)"
    )
    joints: list[str] | None = setting(None, "arm joints (default: the description's)")
    ee_frame: str = setting("", "end-effector frame (default: the description's)")
    tracking: Literal["default", "pose", "position", "orientation"] = setting(
        "default", "tracked components (default: the mode's tracking)"
    )
    scale: float | None = setting(None, "motion scale (default: the mode's motion_scale)")
    workspace_min: Vec3 | None = setting(None, "workspace box lower corner (m, robot world)")
    workspace_max: Vec3 | None = setting(None, "workspace box upper corner (m, robot world)")
    gripper: bool = setting(True, "drive the arm's gripper from the trigger")
    elbow: LinkTaskSettings | None = setting(None, "extra elbow position task")
    links: list[LinkTaskSettings] = setting(
        doc="more position tasks on chosen links (trackers, body joints)", factory=list
    )
    position_weight: float = setting(1.0, "end-effector position task weight (error in m)", min=0.0)
    orientation_weight: float = setting(0.5, "end-effector orientation task weight (error in rad)", min=0.0)


@dataclass
class ArmIKSettings:
    """Arm IK. Weights are relative to the end-effector position task (weight 1, error in m)."""

    backend: Literal["placo", "qp"] = setting("placo", "IK solver backend")
    solver: str = setting(
        "osqp",
        "QP solver of the qp backend: osqp (kept alive, warm-started) or any qpsolvers name (daqp, ...; qpsolvers:osqp = a new OSQP each tick)",
    )
    sides: list[str] | None = setting(None, "arms to drive (default: every arm of the robot)")
    arms: dict[str, ArmSettings] = setting(doc="per-arm overrides by side", factory=dict)
    motion_scale: float = setting(1.0, "end-effector displacement per device displacement", min=0.0)
    tracking: Literal["pose", "position", "orientation"] = setting("pose", "tracked components")
    grip_threshold: float = setting(0.5, "grip value that engages the clutch", min=0.0, max=1.0)
    grip_hysteresis: float = setting(0.1, "released below threshold - hysteresis", min=0.0)
    workspace_min: Vec3 | None = setting(None, "workspace box lower corner (m, robot world)")
    workspace_max: Vec3 | None = setting(None, "workspace box upper corner (m, robot world)")
    damping: float = setting(1e-4, "constant damping on ||dq||^2", min=0.0)
    error_damping: float = setting(
        2.0, "damping added per unit of task error energy (stops out-of-reach oscillation)", min=0.0
    )
    posture_weight: float = setting(1e-4, "pull toward the start posture", min=0.0)
    manipulability_weight: float = setting(
        0.0, "reward on m = sqrt(det(J J^T)), away from singularities (e.g. 1e-3)", min=0.0
    )
    velocity_scale: float = setting(
        0.95, "fraction of the velocity limits the IK may use per tick", min=0.0, max=1.0
    )
    resync_rad: float = setting(
        0.3, "re-seed the IK from the measured joints when they differ by more (rad)", min=0.0
    )
    error_sample_hz: float = setting(
        30.0,
        "rate of the tracking-error samples of the run report (forward kinematics of the measured joints); 0 = every tick",
        min=0.0,
    )

    def __post_init__(self) -> None:
        if self.backend == "qp" and self.solver != "osqp":
            import qpsolvers

            if self.solver.split(":", 1)[-1] not in qpsolvers.available_solvers:
                raise ValueError(
                    f"solver {self.solver!r} is not available; choose one of: osqp, "
                    + ", ".join(qpsolvers.available_solvers)
                )


@dataclass
class _Arm:
    side: str
    cfg: ArmSettings
    spec: ArmTaskSpec
    clutch: ClutchedPoseTracker
    engage: str
    idx: np.ndarray | slice  # the arm's joints in the robot's joint vector (a slice when contiguous)
    pick: Callable[[list], tuple] = tuple  # the arm's joints out of a list over the robot's joints
    gripper_idx: int = -1
    gripper_open: float = 0.0
    gripper_closed: float = 0.0
    links: list = field(default_factory=list)  # (LinkTaskSettings, clutch, default body joint) per link task
    ee_fid: int = 0
    rejected: int = 0  # refused device poses, grips, triggers (not finite or implausible)
    engaged_s: float = 0.0
    n_err: int = 0
    sum_p: float = 0.0
    max_p: float = 0.0
    sum_o: float = 0.0
    max_o: float = 0.0
    sum_ik_p: float = 0.0


class ArmIKMode(ControlMode, ShowsTargets):
    """Clutched end-effector (and elbow) tracking with an IK backend; grippers from the trigger."""

    def __init__(self, settings: ArmIKSettings, ctx: BuildContext):
        self.settings = s = settings
        self.ctx = ctx
        desc = ctx.description
        if desc is None or not desc.arms:
            raise ValueError("arm-ik needs a robot whose description lists arms")
        if not desc.urdf:
            raise ValueError(f"arm-ik needs a kinematic model: robot {desc.name!r} has no urdf")
        self.desc = desc
        self.mapping = ctx.mapping
        sides = list(s.sides) if s.sides else list(desc.arms)
        for side in list(sides) + list(s.arms):
            if side not in desc.arms:
                raise ValueError(
                    f"robot {desc.name!r} has no arm {side!r}; choose one of: {', '.join(desc.arms)}"
                )
        self.arms: dict[str, _Arm] = {side: self._arm(side) for side in sides}
        specs = [arm.spec for arm in self.arms.values()]
        backend_cls = BACKENDS[s.backend]
        options = SolverOptions(
            s.damping, s.error_damping, s.posture_weight, s.manipulability_weight, s.velocity_scale, s.solver
        )
        self.backend = backend_cls(
            desc.urdf,
            desc.joint_names,
            desc.lower,
            desc.upper,
            desc.velocity_limit,
            specs,
            options,
            1.0 / ctx.rate_hz,
            desc.mimic,
        )
        self.fk = KinematicModel.of(desc)
        for arm in self.arms.values():
            arm.ee_fid = self.fk.frame_id(arm.spec.ee_frame)
        owned = [j for a in self.arms.values() for j in a.spec.joints]
        owned += [desc.joint_names[a.gripper_idx] for a in self.arms.values() if a.gripper_idx >= 0]
        self._owned = tuple(owned)
        self.started = False
        self.resyncs = 0
        self.ticks = 0
        self._fk_of: np.ndarray | None = None
        self._drift: list[float] | None = None  # IK - measured joints, this tick
        hz = s.error_sample_hz
        self._sample_every = max(1, round(ctx.rate_hz / hz)) if hz > 0 else 1  # ticks per error sample

    def _link_tasks(self, side: str, cfg: ArmSettings) -> list[tuple[LinkTaskSettings, str, str]]:
        """(settings, robot link, default body joint) of each extra position task of one arm."""
        out = []
        if cfg.elbow is not None:
            link = cfg.elbow.frame or self.desc.arms[side].elbow_frame
            if not link:
                raise ValueError(f"arms.{side}.elbow: the robot names no elbow frame; set elbow.frame")
            out.append((cfg.elbow, link, f"{side}_elbow"))
        for k, lt in enumerate(cfg.links):
            if not lt.frame:
                raise ValueError(f"arms.{side}.links.{k}: name the robot link (frame)")
            if lt.source == "body" and not lt.body_joint:
                raise ValueError(f"arms.{side}.links.{k}: name the body joint (body_joint)")
            if lt.source == "tracker" and not lt.serial:
                raise ValueError(f"arms.{side}.links.{k}: name the motion tracker (serial)")
            out.append((lt, lt.frame, lt.body_joint))
        return out

    def _arm(self, side: str) -> _Arm:
        """One arm: its IK tasks, clutches (end effector and link tasks), gripper; the per-arm
        settings over the mode's over the description's."""
        s, desc = self.settings, self.desc
        ad = desc.arms[side]
        cfg = s.arms.get(side, ArmSettings())
        joints = tuple(cfg.joints) if cfg.joints else tuple(ad.joints)
        link_tasks = self._link_tasks(side, cfg)
        spec = ArmTaskSpec(
            side,
            joints,
            cfg.ee_frame or ad.ee_frame,
            s.tracking if cfg.tracking == "default" else cfg.tracking,
            cfg.position_weight,
            cfg.orientation_weight,
            tuple((link, lt.weight) for lt, link, _ in link_tasks),
        )
        lo = cfg.workspace_min or s.workspace_min
        hi = cfg.workspace_max or s.workspace_max
        box = (np.array(lo or [-np.inf] * 3), np.array(hi or [np.inf] * 3)) if (lo or hi) else None
        scale = s.motion_scale if cfg.scale is None else cfg.scale
        engage = cfg.engage if cfg.engage != "auto" else ("grip" if cfg.source == "controller" else "tracked")
        arm = _Arm(
            side,
            cfg,
            spec,
            ClutchedPoseTracker(s.grip_threshold, s.grip_hysteresis, scale, box),
            engage,
            index_or_slice(desc.indices(joints)),
            links=[
                (lt, ClutchedPoseTracker(s.grip_threshold, s.grip_hysteresis, scale), bj)
                for lt, _link, bj in link_tasks
            ],
        )
        arm.pick = _picker(desc.indices(joints).tolist())
        if cfg.gripper and ad.gripper is not None:
            arm.gripper_idx = desc.index(ad.gripper.joint)
            arm.gripper_open, arm.gripper_closed = ad.gripper.open, ad.gripper.closed
        return arm

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return self._owned

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, state: RobotState) -> None:
        if tuple(state.joint_names) != tuple(self.desc.joint_names):
            raise ValueError("arm-ik: the robot state's joints differ from its description's")
        self.backend.sync(state.position)
        self.backend.set_posture(state.position)
        self.fk.set_configuration(state.position)
        for arm in self.arms.values():
            arm.clutch.hold(Pose.from_matrix(self.fk.frame(arm.ee_fid)))
        self.started = True

    def reset(self) -> None:
        for arm in self.arms.values():
            arm.clutch.reset()
            for k, (_lt, lclutch, _bj) in enumerate(arm.links):
                lclutch.reset()
                self.backend.set_link_target(arm.side, k, None)
            self.backend.set_target(arm.side, None)

    # -- inputs ------------------------------------------------------------------------------------
    def _device(self, arm: _Arm, frame: XRFrame) -> tuple[tuple[float, ...] | None, float]:
        """(device pose in the robot world as 7 floats or None, clutch value 0..1); a corrupt pose or
        grip is refused (counted) and reads as a lost device."""
        cfg = arm.cfg
        ctrl = frame.controller(arm.side)
        raw: Pose | None = None
        if cfg.source == "controller":
            raw = None if ctrl is None else ctrl.pose
        elif cfg.source == "hand":
            hand = frame.hand(arm.side)
            if hand is not None and hand.active and hand.flags[WRIST] & HAND_POSITION_VALID:
                raw = hand.joint_pose(WRIST)
        elif frame.body is not None:
            raw = frame.body.joint_pose(cfg.body_joint or f"{arm.side}_wrist")
        if raw is None:
            return None, 0.0
        value: float | None = 1.0
        if arm.engage == "grip":
            value = analog(ctrl.grip) if ctrl is not None else 0.0
        pose = plausible_pose(raw)
        if pose is None or value is None:
            arm.rejected += 1
            return None, 0.0
        return self.mapping.pose7(pose), value

    def _link_point(self, arm: _Arm, lt: LinkTaskSettings, body_joint: str, frame: XRFrame) -> Pose | None:
        """The tracked point driving a link task (robot world), or None when it is not tracked."""
        if lt.source == "tracker":
            t = frame.trackers.get(lt.serial)
            raw = None if t is None else t.pose
        else:
            raw = None if frame.body is None else frame.body.joint_pose(body_joint)
        if raw is None:
            return None
        pose = plausible_pose(raw)
        if pose is None:
            arm.rejected += 1
            return None
        p = self.mapping.pose7(pose)
        return Pose(np.array(p[:3]), np.array(p[3:]))

    def _gripper(self, arm: _Arm, frame: XRFrame, command: RobotCommand) -> None:
        """Gripper target from the trigger (nothing written without a controller or for a corrupt trigger)."""
        ctrl = frame.controller(arm.side)
        if ctrl is None:
            return
        t = analog(ctrl.trigger)
        if t is None:
            arm.rejected += 1
            return
        command.position[arm.gripper_idx] = arm.gripper_open + t * (arm.gripper_closed - arm.gripper_open)

    # -- the tick ----------------------------------------------------------------------------------
    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        if not self.started:
            self.start(state)
        if frame is None:
            return
        self.ticks += 1
        measured = state.position
        if not self.backend.ensure_finite(measured):
            return  # the IK's state and the measured joints are both unusable: hold
        self._fk_of = None  # self.fk is computed at the measured joints at most once per tick
        self._drift = None
        engaged = False
        for arm in self.arms.values():
            engaged |= self._clutch_arm(arm, frame, measured, dt)
            if arm.gripper_idx >= 0:
                self._gripper(arm, frame, command)
        if engaged:
            self.backend.solve()
            self._command(command)
            if self.ticks % self._sample_every == 0:
                self._sample(measured)

    def _measured_fk(self, measured: np.ndarray) -> KinematicModel:
        if self._fk_of is not measured:
            self.fk.set_configuration(measured)
            self._fk_of = measured
        return self.fk

    def _anchor(self, arm: _Arm, measured: np.ndarray) -> Pose | None:
        """Engage: the IK restarts from the measured joints and anchors on their FK (no jump)."""
        if not np.isfinite(measured[arm.idx]).all():
            return None  # no anchor: engage on a later tick
        self.backend.sync(measured, [arm.side])
        return Pose.from_matrix(self._measured_fk(measured).frame(arm.ee_fid))

    def _clutch_arm(self, arm: _Arm, frame: XRFrame, measured: np.ndarray, dt: float) -> bool:
        """Clutch one arm and hand its targets to the IK; True while it is engaged."""
        be = self.backend
        device, value = self._device(arm, frame)
        was = arm.clutch.engaged
        if not arm.clutch.step(value, device, lambda: self._anchor(arm, measured)):
            if was:
                be.set_target(arm.side, None)
            return False
        if not arm.clutch.just_engaged and self._drifted(arm, measured):
            be.sync(measured, [arm.side])
            self.resyncs += 1
        be.set_target(arm.side, arm.clutch.matrix)
        arm.engaged_s += dt
        for k, (lt, lclutch, body_joint) in enumerate(arm.links):
            # each link follows its tracked point relative to where both were when the arm engaged
            if arm.clutch.just_engaged:
                lclutch.disengage()
            p = self._link_point(arm, lt, body_joint, frame)
            lp = lclutch.update(
                1.0 if p is not None else 0.0, p, lambda k=k: Pose(be.link_position(arm.side, k))
            )
            be.set_link_target(arm.side, k, lp.position if (lp is not None and lclutch.engaged) else None)
        return True

    def _drifted(self, arm: _Arm, measured: np.ndarray) -> bool:
        """The measured joints of ``arm`` are finite and one is more than ``resync_rad`` from the IK's."""
        if self._drift is None:  # once per tick for every joint (a resync only moves its own arm's)
            self._drift = (self.backend.q - measured).tolist()
        d = arm.pick(self._drift)
        return max(map(abs, d)) > self.settings.resync_rad and not math.isnan(sum(d))

    def _command(self, command: RobotCommand) -> None:
        """Write the engaged arms' IK solution."""
        q = self.backend.q
        for arm in self.arms.values():
            if arm.clutch.engaged:
                command.position[arm.idx] = q[arm.idx]

    def _sample(self, measured: np.ndarray) -> None:
        """Sample each engaged arm's tracking error: its target vs the forward kinematics of the
        MEASURED joints (and vs the IK solution)."""
        be = self.backend
        fk = self._measured_fk(measured)
        for arm in self.arms.values():
            if not arm.clutch.engaged:
                continue
            dp, do = pose_error(be.targets[arm.side], fk.frame(arm.ee_fid))
            if not (math.isfinite(dp) and math.isfinite(do)):
                continue  # the measured joints are not finite: no sample
            arm.n_err += 1
            arm.sum_ik_p += be.position_error(arm.side)
            arm.sum_p += dp
            arm.max_p = max(arm.max_p, dp)
            arm.sum_o += do
            arm.max_o = max(arm.max_o, do)

    def targets(self) -> dict[str, np.ndarray]:
        """:class:`~xrtk.capabilities.ShowsTargets`: each engaged arm's end-effector goal (a copy)."""
        goals = self.backend.targets
        return {
            side: goal.copy()
            for side, arm in self.arms.items()
            if arm.clutch.engaged and (goal := goals.get(side)) is not None
        }

    def report(self) -> dict:
        """Per side; the error fields are None when the arm never had an engaged tick (no samples)."""
        out: dict = {}
        deg = math.degrees(1.0)
        for arm in self.arms.values():
            n = arm.n_err
            per = 1.0 / max(n, 1)
            out[arm.side] = {
                "engaged_s": round(arm.engaged_s, 3),
                "engagements": arm.clutch.engagements,
                "position_error_mm_mean": _sampled(1e3 * arm.sum_p * per, n),
                "position_error_mm_max": _sampled(1e3 * arm.max_p, n),
                "orientation_error_deg_mean": _sampled(deg * arm.sum_o * per, n),
                "orientation_error_deg_max": _sampled(deg * arm.max_o, n),
                "ik_position_error_mm_mean": _sampled(1e3 * arm.sum_ik_p * per, n),
                "rejected_targets": arm.rejected
                + arm.clutch.rejected
                + sum(lc.rejected for _lt, lc, _bj in arm.links)
                + self.backend.rejected[arm.side],
                "ik_failures": self.backend.failures,
                "ik_resets": self.backend.resets,
                "resyncs": self.resyncs,
            }
        return out


def _picker(indices: list[int]) -> Callable[[list], tuple]:
    """A function taking the items at ``indices`` out of a list, as a tuple."""
    if len(indices) == 1:
        i = indices[0]
        return lambda values: (values[i],)
    return operator.itemgetter(*indices)


def _sampled(value: float, samples: int) -> float | None:
    """``value`` rounded for a report, or None when it had no samples (JSON null, not a false 0.0)."""
    return round(value, 3) if samples else None
