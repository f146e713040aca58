"""The one place where headset (OpenXR) coordinates become robot-world coordinates.

OpenXR: right-handed, +X right, +Y up, +Z backward (toward the user), origin at the head when
the app started. Robot world (ROS REP 103): +X forward, +Y left, +Z up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrtk.types import Pose

#: The rotation XRoboToolkit's teleop samples use: OpenXR forward (-Z) -> robot +X, up (+Y) -> +Z.
XROBOTOOLKIT_ROTATION = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class FrameMapping:
    """A rigid map from the headset frame to the robot world: p_robot = R p_xr + t.

    ``rotation`` must be a proper rotation (orthonormal, det +1); ``translation`` is in metres. A
    mapping is a value: frozen, its arrays read-only (:meth:`pose7` keeps them as floats).
    """

    rotation: np.ndarray = field(default_factory=lambda: XROBOTOOLKIT_ROTATION.copy())
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _r: tuple[float, ...] = field(init=False, repr=False)  # rotation, row-major, then translation

    def __post_init__(self) -> None:
        r = _numbers(self.rotation, (3, 3), "rotation", "a 3x3 matrix (3 rows of 3 numbers)")
        t = _numbers(self.translation, (3,), "translation", "3 numbers (x, y, z in m)")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.isclose(np.linalg.det(r), 1.0, atol=1e-6):
            raise ValueError(f"rotation: not a proper rotation matrix (orthonormal, det +1): {r.tolist()}")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "_r", tuple(r.ravel().tolist() + t.tolist()))

    def point(self, p: np.ndarray) -> np.ndarray:
        """Map a point (3,) or points (N, 3) from the headset frame to the robot world."""
        return np.asarray(p) @ self.rotation.T + self.translation

    def vector(self, v: np.ndarray) -> np.ndarray:
        """Map a free vector (a displacement, a velocity): rotation only."""
        return np.asarray(v) @ self.rotation.T

    def orientation(self, r_xr: np.ndarray) -> np.ndarray:
        """Map an orientation (3x3) so that the tracked body's own axes follow the robot convention.

        R_robot = R r_xr R^T: a device held level and facing forward in the headset frame has the
        identity orientation in the robot world; a yaw about headset +Y becomes a yaw about robot +Z.
        """
        return self.rotation @ r_xr @ self.rotation.T

    def pose7(self, pose: Sequence[float]) -> tuple[float, ...]:
        """Map a pose given as 7 floats (x, y, z, qx, qy, qz, qw; unit quaternion) into the robot world,
        as 7 floats: the per-tick path, in plain float arithmetic.

        Conjugating a quaternion by the rotation (q_R q q_R^*, the orientation map R r R^T) rotates
        its vector part and keeps w; the result has w >= 0, like :func:`~xrtk.types.matrix_to_quat`.
        """
        x, y, z, qx, qy, qz, qw = pose
        r00, r01, r02, r10, r11, r12, r20, r21, r22, tx, ty, tz = self._r
        s = -1.0 if qw < 0.0 else 1.0
        return (
            r00 * x + r01 * y + r02 * z + tx,
            r10 * x + r11 * y + r12 * z + ty,
            r20 * x + r21 * y + r22 * z + tz,
            s * (r00 * qx + r01 * qy + r02 * qz),
            s * (r10 * qx + r11 * qy + r12 * qz),
            s * (r20 * qx + r21 * qy + r22 * qz),
            s * qw,
        )


def _numbers(value: object, shape: tuple[int, ...], name: str, expected: str) -> np.ndarray:
    """``value`` as a float array of ``shape`` (a flat list of as many numbers is fine), else a ValueError
    naming ``name`` (so a settings validator can point at that field)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.size != int(np.prod(shape)) or a.ndim not in (1, len(shape)):
        raise ValueError(f"{name}: expected {expected}, got {np.asarray(value, dtype=object).tolist()!r}")
    return a.reshape(shape)


DEFAULT_MAPPING = FrameMapping()


def headset_to_robot(pose: Pose, mapping: FrameMapping = DEFAULT_MAPPING) -> Pose:
    """Map a headset-frame pose into the robot world (position by R p + t, orientation by R r R^T)."""
    out = mapping.pose7(pose.position.tolist() + pose.quaternion.tolist())
    return Pose(np.array(out[:3]), np.array(out[3:]))
