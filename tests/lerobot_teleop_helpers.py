"""What the LeRobot teleoperator's tests know of an SO-101 follower, independently of the teleoperator:
LeRobot 0.4.4's action features and its reading of them (degrees -> ``np.deg2rad``, the
example-robot-data URDF, pinocchio's forward kinematics of ``gripper_frame_link``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from xrtk.kinematics import import_pinocchio
from xrtk.robots.models.erd import robot_data_urdf

SO101_URDF = "so_arm_description/urdf/so101.urdf"
#: LeRobot 0.4.4's so101_follower action features, in its order (the motors of SOFollower, ".pos")
SO101_FEATURES = [
    "shoulder_pan.pos",
    "shoulder_lift.pos",
    "elbow_flex.pos",
    "wrist_flex.pos",
    "wrist_roll.pos",
    "gripper.pos",
]


def so101_ee() -> Callable[[dict[str, float]], np.ndarray]:
    """A function: an SO-101 action -> its end-effector position (m), read as LeRobot reads it."""
    pin = import_pinocchio()
    model = pin.buildModelFromUrdf(robot_data_urdf(SO101_URDF))
    data = model.createData()
    fid = model.getFrameId("gripper_frame_link")

    def ee(action: dict[str, float]) -> np.ndarray:
        q = np.deg2rad([action[f] for f in SO101_FEATURES[:5]] + [0.0])
        pin.framesForwardKinematics(model, data, q)
        return data.oMf[fid].translation.copy()

    return ee
