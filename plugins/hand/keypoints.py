"""OpenXR hand joints -> the 21 MANO-ordered keypoints retargeting works on, in the robot hand's frame.

MANO order: 0 wrist; thumb 1-4; index 5-8; middle 9-12; ring 13-16; little 17-20 (each finger from
its first knuckle to the tip). Positions are taken relative to the OpenXR wrist joint and expressed
in the wrist joint's own axes (OpenXR hand-local: fingers along -Z, back of the hand +Y), then rotated
by ``rotation`` into the robot hand's wrist frame. Metres.
"""

from __future__ import annotations

import numpy as np

from xrtk.plugins.inputs import PLAUSIBLE_RANGE_M, unit_quaternion
from xrtk.types import HAND_JOINT_NAMES, HAND_POSITION_VALID, quat_to_matrix

_O = HAND_JOINT_NAMES.index
#: OpenXR joint index of each MANO keypoint
MANO_FROM_OPENXR = np.array([
    _O("wrist"),
    _O("thumb_metacarpal"), _O("thumb_proximal"), _O("thumb_distal"), _O("thumb_tip"),
    _O("index_proximal"), _O("index_intermediate"), _O("index_distal"), _O("index_tip"),
    _O("middle_proximal"), _O("middle_intermediate"), _O("middle_distal"), _O("middle_tip"),
    _O("ring_proximal"), _O("ring_intermediate"), _O("ring_distal"), _O("ring_tip"),
    _O("little_proximal"), _O("little_intermediate"), _O("little_distal"), _O("little_tip"),
])  # fmt: skip
FINGERS = ("thumb", "index", "middle", "ring", "little")
#: MANO index of each fingertip
TIP = {f: 4 * (i + 1) for i, f in enumerate(FINGERS)}

#: OpenXR hand-local axes -> a hand frame with fingers along +Z, palm normal +X, thumb side +Y
#: (the Allegro hand's palm_link convention).
DEFAULT_HAND_ROTATION = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


#: No keypoint of a human hand lies farther than this from its wrist (a hand is about 0.2 m long). Metres.
MAX_KEYPOINT_DISTANCE_M = 0.5


def plausible_hand(poses: np.ndarray) -> np.ndarray | None:
    """``poses`` (26, 7) with the wrist quaternion normalised, or None when a value is not finite, a
    position lies beyond PLAUSIBLE_RANGE_M, or the wrist orientation is not a unit quaternion."""
    if not np.abs(poses).max() <= PLAUSIBLE_RANGE_M:  # one reduction over all (~1 us); NaN compares False
        return None
    w = MANO_FROM_OPENXR[0]
    row = poses[w, 3:7]
    q = unit_quaternion(row)
    if q is None:
        return None
    if q is row:  # (nearly) unit already
        return poses
    out = poses.copy()
    out[w, 3:7] = q
    return out


def hand_keypoints(poses: np.ndarray, rotation: np.ndarray = DEFAULT_HAND_ROTATION) -> np.ndarray:
    """(21, 3) keypoints in the robot hand's wrist frame from 26 OpenXR joint poses (26, 7)."""
    wrist = poses[MANO_FROM_OPENXR[0]]
    r_wrist = quat_to_matrix(wrist[3:7])
    rel = poses[MANO_FROM_OPENXR, :3] - wrist[:3]
    return rel @ (rotation @ r_wrist.T).T


def confidence(flags: np.ndarray) -> float:
    """Fraction of the 21 keypoints whose position is valid."""
    return float(np.mean((flags[MANO_FROM_OPENXR] & HAND_POSITION_VALID) != 0))
