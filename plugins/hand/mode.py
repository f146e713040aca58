"""Control mode ``hand``: OpenXR hand tracking -> dexterous robot hand joints, per side.

Each tick with fresh, confident hand data: 26 OpenXR joints -> 21 keypoints in the robot hand's
wrist frame -> retargeting (backend ``fast`` or ``dex-retargeting``, one settings format) -> joint
targets (coupled/mimic joints derived from their source). A stale, inactive or low-confidence hand
writes nothing, so the hand holds its last pose; so does a corrupt one (a position or the wrist
orientation not finite, or a keypoint farther from the wrist than a hand reaches), and a solve that
fails or comes out non-finite resets the retargeter from the measured joints. Solves only when the
hand data changed (the hand-tracking rate), not every control tick.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from xrtk.interfaces import BuildContext, ControlMode
from xrtk.plugins.hand.keypoints import MAX_KEYPOINT_DISTANCE_M, confidence, hand_keypoints, plausible_hand
from xrtk.plugins.hand.retarget import DexRetargeter, FastRetargeter, RetargetSpec, infer_hand_layout
from xrtk.plugins.inputs import finite
from xrtk.settings import setting
from xrtk.types import HandDescription, RobotCommand, RobotDescription, RobotState, XRFrame

Vec3 = tuple[float, float, float]


@dataclass
class HandModelSettings:
    """One robot hand; empty fields default from the robot description's hand on that side
    (:class:`xrtk.types.HandDescription`, same names)."""

    urdf: str = setting("", "hand URDF (default: the description's hand urdf, else the robot's)")
    joints: list[str] | None = setting(None, "hand joints (default: the description's)")
    wrist_frame: str = setting("", "robot link that corresponds to the human wrist")
    wrist_offset: Vec3 | None = setting(None, "human wrist in wrist_frame coordinates (m)")
    fingertips: list[str] | None = setting(None, "robot fingertip links, in finger order")
    fingers: list[str] | None = setting(
        None, "human finger of each fingertip (thumb, index, ...); default: guessed from the hand's geometry"
    )
    rotation: list[list[float]] | None = setting(
        None,
        "3x3: OpenXR hand-local axes -> robot wrist-frame axes (default: guessed from the hand's geometry)",
    )
    origin_links: list[str] | None = setting(None, "vector target: robot origin links")
    task_links: list[str] | None = setting(None, "vector target: robot task links")
    human_origin: list[int] | None = setting(None, "vector target: MANO keypoints (0..20)")
    human_task: list[int] | None = setting(None, "vector target: MANO keypoints (0..20)")


@dataclass
class HandSettings:
    """Hand retargeting (the paper's objective: alpha scales the human, beta smooths)."""

    backend: Literal["fast", "dex-retargeting"] = setting(
        "fast", "fast (Pinocchio + box QP) or dex-retargeting (needs pip install 'xrtk[dex]')"
    )
    target: Literal["vector", "position", "dexpilot"] = setting("vector", "target set")
    alpha: float = setting(1.0, "human-to-robot scale (calibrate per operator)", min=0.0)
    beta: float = setting(4e-3, "weight of ||q - q_prev||^2 (smoothness)", min=0.0)
    huber_delta: float = setting(0.02, "Huber loss threshold (m)", min=1e-6)
    project_dist: float = setting(0.03, "dexpilot: pinch below this distance (m)", min=0.0)
    escape_dist: float = setting(0.05, "dexpilot: release above this distance (m)", min=0.0)
    iterations: int = setting(1, "fast: Gauss-Newton steps per solve", min=1)
    min_confidence: float = setting(
        0.9, "hold the last pose when fewer keypoints are valid than this fraction", min=0.0, max=1.0
    )
    sides: list[str] | None = setting(None, "hands to drive (default: every hand of the robot)")
    hands: dict[str, HandModelSettings] = setting(doc="per-side hand models", factory=dict)


class _Side:
    def __init__(
        self, side: str, spec: RetargetSpec, retargeter, rotation: np.ndarray, desc: RobotDescription
    ):
        self.side, self.spec, self.r, self.rotation = side, spec, retargeter, rotation
        above = set(retargeter.hand.above_wrist)
        self.names = tuple(j for j in spec.joints if j in desc.joint_names and j not in above)
        self.idx = desc.indices(self.names)
        # robot joint index of each independent hand joint (-1: not a robot joint)
        self.z_idx = np.array(
            [desc.joint_names.index(j) if j in desc.joint_names else -1 for j in retargeter.hand.independent]
        )
        self.last_seq = None
        self.solves = 0
        self.held = 0
        self.solve_ns = 0
        self.rejected = 0  # corrupt hand samples
        self.failures = 0  # solves that failed or came out non-finite
        self.resets = 0  # retargeter restarted from the measured joints


def _rotation(value, side: str) -> np.ndarray:
    rotation = np.array(value, dtype=float)
    if (
        rotation.shape != (3, 3)
        or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
        or np.linalg.det(rotation) < 0
    ):
        raise ValueError(f"hands.{side}.rotation is not a 3x3 rotation")
    return rotation


class HandMode(ControlMode):
    """Dexterous hand retargeting for each robot hand; holds on stale or low-confidence tracking."""

    def __init__(self, settings: HandSettings, ctx: BuildContext):
        self.s = s = settings
        desc = ctx.description
        if desc is None:
            raise ValueError("hand needs a robot description")
        sides = list(s.sides) if s.sides else list(desc.hands or s.hands)
        if not sides:
            raise ValueError(f"robot {desc.name!r} has no hands; name them in hands: <side>: {{...}}")
        self.sides: dict[str, _Side] = {side: self._side(side, desc, ctx) for side in sides}
        self._owned = tuple(j for sd in self.sides.values() for j in sd.names)

    def _spec(self, side: str, desc: RobotDescription, ctx: BuildContext) -> tuple[RetargetSpec, np.ndarray]:
        """The retargeting problem of one side and its hand rotation: the settings' values, else the
        description's hand, else guessed from the hand's geometry (fingers, rotation)."""
        s = self.s
        cfg = s.hands.get(side, HandModelSettings())
        hand = desc.hands.get(side, HandDescription(()))

        def pick(key: str):
            v = getattr(cfg, key)
            return v if v not in (None, "", []) else getattr(hand, key, None)

        urdf, joints = pick("urdf") or desc.urdf, tuple(pick("joints") or ())
        wrist, tips = pick("wrist_frame"), tuple(pick("fingertips") or ())
        if not (urdf and joints and wrist and tips):
            raise ValueError(
                f"hands.{side}: need urdf, joints, wrist_frame and fingertips (from the settings or the robot description)"
            )
        missing = [j for j in joints if j not in desc.joint_names]
        if missing:
            raise ValueError(f"hands.{side}: robot {desc.name!r} has no joint(s) {', '.join(missing)}")
        offset = tuple(pick("wrist_offset") or (0.0, 0.0, 0.0))
        urdf = str(ctx.resolve(urdf))
        fingers, rotation = pick("fingers"), pick("rotation")
        if not fingers or rotation is None:  # guess what is missing from the hand's geometry
            g_fingers, g_rotation = infer_hand_layout(urdf, wrist, tips, side, offset)
            fingers = fingers or g_fingers
            rotation = g_rotation if rotation is None else rotation
        spec = RetargetSpec(
            urdf,
            joints,
            wrist,
            tips,
            tuple(fingers),
            offset,
            s.target,
            tuple(pick("origin_links") or ()),
            tuple(pick("task_links") or ()),
            tuple(pick("human_origin") or ()),
            tuple(pick("human_task") or ()),
            s.alpha,
            s.beta,
            s.huber_delta,
            s.project_dist,
            s.escape_dist,
        )
        return spec, _rotation(rotation, side)

    def _side(self, side: str, desc: RobotDescription, ctx: BuildContext) -> _Side:
        spec, rotation = self._spec(side, desc, ctx)
        if self.s.backend == "fast":
            r = FastRetargeter(spec, self.s.iterations)
        else:
            try:
                r = DexRetargeter(spec)
            except ImportError as exc:  # the optional extra is missing: a settings-level error
                raise ValueError(str(exc)) from None
        return _Side(side, spec, r, rotation, desc)

    @property
    def owned_joints(self) -> tuple[str, ...]:
        return self._owned

    def reset(self) -> None:
        for sd in self.sides.values():
            sd.last_seq = None

    def update(self, frame: XRFrame | None, state: RobotState, command: RobotCommand, dt: float) -> None:
        if frame is None:
            return
        for sd in self.sides.values():
            hand = frame.hand(sd.side)
            if (
                hand is None
                or not hand.active
                or not hand.fresh
                or confidence(hand.flags) < self.s.min_confidence
            ):
                sd.held += 1
                continue  # hold the last pose
            key = (frame.seq, hand.updated_ns)
            if key == sd.last_seq:
                continue  # no new hand sample: the last targets stand
            sd.last_seq = key
            t0 = time.perf_counter_ns()
            q = self._retarget(sd, hand.poses, state)
            if q is not None:
                sd.solve_ns += time.perf_counter_ns() - t0
                sd.solves += 1
                command.position[sd.idx] = q

    def _retarget(self, sd: _Side, poses: np.ndarray, state: RobotState | None) -> np.ndarray | None:
        """Joint targets for one hand sample, or None (hold) when the sample or the solve is unusable."""
        poses = plausible_hand(poses)
        kp = None if poses is None else hand_keypoints(poses, sd.rotation)
        if kp is None or not np.abs(kp).max() <= MAX_KEYPOINT_DISTANCE_M:
            sd.rejected += 1
            return None
        if not sd.r.state_finite():
            self._reset(sd, state)
        human = sd.spec.human_vectors(kp)
        try:
            z = sd.r.retarget(human) if isinstance(sd.r, FastRetargeter) else sd.r.retarget(human, kp)
            q = sd.r.hand.joint_values(z, sd.names)
        except np.linalg.LinAlgError:  # a singular step (beta 0): hold, start afresh
            q = None
        if q is None or not finite(q):
            sd.failures += 1
            self._reset(sd, state)
            return None
        return q

    @staticmethod
    def _reset(sd: _Side, state: RobotState | None) -> None:
        """Restart the retargeter from the measured hand joints (those that are finite; else zero)."""
        z0 = None
        if state is not None:
            z0 = np.zeros(len(sd.z_idx))
            known = sd.z_idx >= 0
            z0[known] = state.position[sd.z_idx[known]]
            z0 = np.where(np.isfinite(z0), z0, 0.0)
        sd.r.reset(z0)
        sd.resets += 1

    def report(self) -> dict:
        return {
            side: {
                "retargets": sd.solves,
                "held_ticks": sd.held,
                "rejected": sd.rejected,
                "failures": sd.failures,
                "resets": sd.resets,
                "solve_us_mean": round(sd.solve_ns / sd.solves / 1e3, 1) if sd.solves else None,
            }
            for side, sd in self.sides.items()
        }

    def close(self) -> None:
        for sd in self.sides.values():
            if hasattr(sd.r, "close"):
                sd.r.close()
