"""The clutch: relative motion of a tracked device mapped onto an end-effector target.

While engaged, the target follows the device's displacement since the engage instant, scaled:
``p_target = p_ee0 + scale * (p_dev - p_dev0)`` and ``R_target = (R_dev R_dev0^T) R_ee0`` (both in
the robot world). Releasing freezes the target where it was; engaging again captures new reference
poses, so the target never jumps. Positions in metres.

The arithmetic is bounded: a clutch value that is not a number counts as a lost device, an anchor that
is not finite does not engage, and a target that would land beyond :data:`PLAUSIBLE_RANGE_M` is refused
(counted in ``rejected``) and disengages, so the next good sample engages afresh from where the arm is.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from xrtk.plugins.inputs import PLAUSIBLE_RANGE_M, unit_quaternion, within
from xrtk.types import Pose, matrix_to_quat


class ClutchedPoseTracker:
    """Clutched relative pose tracking with a hysteresis threshold on an analog input (grip).

    ``update(pressed_value, device_pose, ee_pose)`` returns the target pose (or None when the clutch
    has never been engaged). ``ee_pose`` is only read on the tick the clutch engages. After
    :meth:`reset` (a watchdog stop) the clutch engages again only after the input has been released.
    ``workspace`` is an optional (min xyz, max xyz) box the target position is clamped into.
    Device poses are expected plausible (see :mod:`xrtk.plugins.inputs`); targets are checked here.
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
        self.engaged = False
        self.engagements = 0
        self._need_release = False
        self._dev0_p = np.zeros(3)
        self._dev0_r = np.eye(3)
        self._ee0_p = np.zeros(3)
        self._ee0_r = np.eye(3)
        self.target: Pose | None = None
        self.just_engaged = False
        self.rejected = 0  # targets refused as implausible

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
        self.target = Pose(target.position.copy(), target.quaternion.copy())

    def update(
        self, value: float, device: Pose | None, ee_pose: Pose | Callable[[], Pose | None]
    ) -> Pose | None:
        """One tick. ``value`` in 0..1 (grip); ``device`` the device pose in the robot world (None: lost).

        ``ee_pose`` (a Pose or a callable returning one) is the end-effector pose to anchor on when
        the clutch engages on this tick; None (or a pose that is not finite) postpones the engage.
        """
        self.just_engaged = False
        if device is None or math.isnan(value):  # no usable sample
            # tracking lost: release (a fresh press is not required; the device came back by itself)
            self.engaged = False
            return self.target
        if self.engaged:
            if value < self.threshold - self.hysteresis:
                self.engaged = False
                return self.target
        else:
            if value < self.threshold - self.hysteresis:
                self._need_release = False
            if value < self.threshold or self._need_release or not self._engage(device, ee_pose):
                return self.target
        p = self._ee0_p + self.scale * (device.position - self._dev0_p)
        if self.workspace is not None:
            p = np.clip(p, self.workspace[0], self.workspace[1])
        if not within(p, PLAUSIBLE_RANGE_M):  # an absurd scale or anchor: refuse, start afresh next time
            self.rejected += 1
            self.engaged = False
            return self.target
        r = device.rotation @ self._dev0_r.T @ self._ee0_r
        self.target = Pose(p, matrix_to_quat(r))
        return self.target

    def _engage(self, device: Pose, ee_pose: Pose | Callable[[], Pose | None]) -> bool:
        """Capture the reference poses; False (not engaged) when the anchor is missing or not finite."""
        ee = ee_pose() if callable(ee_pose) else ee_pose
        if ee is None or not within(ee.position, PLAUSIBLE_RANGE_M) or unit_quaternion(ee.quaternion) is None:
            return False
        self.engaged = True
        self.just_engaged = True
        self.engagements += 1
        self._dev0_p = device.position.copy()
        self._dev0_r = device.rotation
        self._ee0_p = ee.position.copy()
        self._ee0_r = ee.rotation
        return True
