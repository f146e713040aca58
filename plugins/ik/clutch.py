"""The clutch: relative motion of a tracked device mapped onto an end-effector target.

While engaged, the target follows the device's displacement since the engage instant, scaled:
``p_target = p_ee0 + scale * (p_dev - p_dev0)`` and ``R_target = (R_dev R_dev0^T) R_ee0`` (both in
the robot world). Releasing freezes the target where it was; engaging again captures new reference
poses, so the target never jumps. Positions in metres.

The arithmetic is bounded: a clutch value that is not a number counts as a lost device, an anchor that
is not finite does not engage, and a target that would land beyond :data:`PLAUSIBLE_RANGE_M` is refused
(counted in ``rejected``) and disengages, so the next good sample engages afresh from where the arm is.

It runs every tick for every arm, so it works on poses as 7 floats (x, y, z, qx, qy, qz, qw) in
plain float arithmetic: the rotation is one quaternion product per tick, ``q_dev (q_dev0^* q_ee0)``,
the second factor fixed at the engage instant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from xrtk.plugins.inputs import PLAUSIBLE_RANGE_M, unit_quaternion, within
from xrtk.types import Pose

Pose7 = tuple[float, float, float, float, float, float, float]


def pose7(pose: Pose) -> Pose7:
    """A :class:`Pose` as 7 floats (x, y, z, qx, qy, qz, qw)."""
    return tuple(pose.position.tolist() + pose.quaternion.tolist())  # type: ignore[return-value]


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product a b of quaternions (x, y, z, w) given as floats."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def pose_matrix(p: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """The 4x4 transform of position ``p`` and unit quaternion ``q`` (x, y, z, w), floats in."""
    x, y, z, w = q
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    return np.array(
        (
            (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy), p[0]),
            (2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx), p[1]),
            (2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy), p[2]),
            (0.0, 0.0, 0.0, 1.0),
        )
    )


class ClutchedPoseTracker:
    """Clutched relative pose tracking with a hysteresis threshold on an analog input (grip).

    :meth:`step` (the per-tick path, the device pose as 7 floats) or :meth:`update` (a :class:`Pose`)
    runs one tick; ``target`` is the target pose (None when the clutch has never been engaged) and
    ``matrix`` the same as a 4x4 transform, fresh on every engaged tick. ``ee_pose`` is only read on
    the tick the clutch engages. After :meth:`reset` (a watchdog stop) the clutch engages again only
    after the input has been released. ``workspace`` is an optional (min xyz, max xyz) box the target
    position is clamped into. Device poses are expected plausible (see :mod:`xrtk.plugins.inputs`);
    targets are checked here.
    """

    def __init__(
        self,
        threshold: float = 0.5,
        hysteresis: float = 0.1,
        scale: float = 1.0,
        workspace: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        self.threshold = threshold
        self.hysteresis = hysteresis
        self.scale = scale
        self.workspace = workspace
        self._box = (
            None
            if workspace is None
            else tuple(
                zip(np.asarray(workspace[0], float).tolist(), np.asarray(workspace[1], float).tolist())
            )
        )
        self.engaged = False
        self.engagements = 0
        self._need_release = False
        self._dev0 = (0.0, 0.0, 0.0)
        self._ee0 = (0.0, 0.0, 0.0)
        self._rot = (0.0, 0.0, 0.0, 1.0)  # q_dev0^* q_ee0
        self._target: Pose7 | None = None
        self._target_pose: Pose | None = None
        self.matrix: np.ndarray | None = None
        self.just_engaged = False
        self.rejected = 0  # targets refused as implausible

    @property
    def target(self) -> Pose | None:
        """The target pose (robot world); None before the first engage or :meth:`hold`."""
        if self._target_pose is None and self._target is not None:
            t = self._target
            self._target_pose = Pose(np.array(t[:3]), np.array(t[3:]))
        return self._target_pose

    def reset(self) -> None:
        """Disengage and require the input to be released before the next engage."""
        self.engaged = False
        self._need_release = True

    def disengage(self) -> None:
        """Disengage without requiring a release: the next press (or tracked sample) engages afresh."""
        self.engaged = False
        self._need_release = False

    def hold(self, target: Pose) -> None:
        """Set the frozen target (for example the current end-effector pose before the first engage)."""
        self._set_target(pose7(target))

    def _set_target(self, t: Pose7) -> None:
        self._target = t
        self._target_pose = None
        self.matrix = pose_matrix(t[:3], t[3:])

    def update(
        self, value: float, device: Pose | None, ee_pose: Pose | Callable[[], Pose | None]
    ) -> Pose | None:
        """One tick. ``value`` in 0..1 (grip); ``device`` the device pose in the robot world (None: lost).

        ``ee_pose`` (a Pose or a callable returning one) is the end-effector pose to anchor on when
        the clutch engages on this tick; None (or a pose that is not finite) postpones the engage.
        Returns the target pose.
        """
        self.step(value, None if device is None else pose7(device), ee_pose)
        return self.target

    def step(
        self, value: float, device: Sequence[float] | None, ee_pose: Pose | Callable[[], Pose | None]
    ) -> bool:
        """One tick, the device pose as 7 floats (see :meth:`update`); True when the clutch is engaged
        and ``matrix`` holds this tick's target."""
        self.just_engaged = False
        if device is None or math.isnan(value):  # no usable sample
            # tracking lost: release (a fresh press is not required; the device came back by itself)
            self.engaged = False
            return False
        if self.engaged:
            if value < self.threshold - self.hysteresis:
                self.engaged = False
                return False
        else:
            if value < self.threshold - self.hysteresis:
                self._need_release = False
            if value < self.threshold or self._need_release or not self._engage(device, ee_pose):
                return False
        s = self.scale
        e, d = self._ee0, self._dev0
        p = (e[0] + s * (device[0] - d[0]), e[1] + s * (device[1] - d[1]), e[2] + s * (device[2] - d[2]))
        if self._box is not None:
            p = tuple(min(max(v, lo), hi) for v, (lo, hi) in zip(p, self._box))  # type: ignore[assignment]
        if (
            not math.hypot(*p) <= PLAUSIBLE_RANGE_M
        ):  # an absurd scale or anchor: refuse, start afresh next time
            self.rejected += 1
            self.engaged = False
            return False
        self._set_target(p + quat_multiply(device[3:], self._rot))  # type: ignore[arg-type]
        return True

    def _engage(self, device: Sequence[float], ee_pose: Pose | Callable[[], Pose | None]) -> bool:
        """Capture the reference poses; False (not engaged) when the anchor is missing or not finite."""
        ee = ee_pose() if callable(ee_pose) else ee_pose
        if ee is None or not within(ee.position, PLAUSIBLE_RANGE_M):
            return False
        q_ee = unit_quaternion(ee.quaternion)
        if q_ee is None:
            return False
        self.engaged = True
        self.just_engaged = True
        self.engagements += 1
        dx, dy, dz, qx, qy, qz, qw = device
        self._dev0 = (dx, dy, dz)
        self._ee0 = tuple(ee.position.tolist())  # type: ignore[assignment]
        self._rot = quat_multiply((-qx, -qy, -qz, qw), q_ee.tolist())
        return True
