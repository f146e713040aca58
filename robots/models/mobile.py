"""Scene ``mobile_dual_arm``: two UR5e arms with grippers and a pan/tilt stereo head on an omnidirectional base.

The role of the Galaxea R1-Lite in the paper: the upper body of ``dual_ur5e`` on a 0.6 x 0.5 m
holonomic base. The base is not a URDF joint: the URDF (for the IK) is the robot in its base frame,
and MuJoCo adds a planar x / y / yaw joint chain under the root, driven by ``command.base_velocity``
(vx, vy m/s, wz rad/s in the base frame). A table with two cubes stands 1 m ahead.
"""

from __future__ import annotations

import math

from xrtk.robots.models.dual_ur5e import MOUNT_Z, build_upper_body, table_world, upper_body_scene
from xrtk.robots.models.parts import DARK
from xrtk.robots.models.scene import Scene
from xrtk.robots.models.urdf import Geom, UrdfRobot

WHEEL = (0.12, 0.12, 0.14)


def build() -> Scene:
    robot = UrdfRobot("mobile_dual_arm")
    base_geoms = [Geom("box", (0.6, 0.5, 0.22), (0, 0, 0.15), rgba=(0.85, 0.85, 0.88, 1.0))]
    for sx in (1, -1):
        for sy in (1, -1):  # four omni wheels (drawn only: the simulated base slides)
            base_geoms.append(
                Geom(
                    "cylinder",
                    (0.06, 0.05),
                    (sx * 0.22, sy * 0.27, 0.06),
                    (math.pi / 2, 0, 0),
                    rgba=DARK,
                    collision=False,
                )
            )
    arms, head, cams = build_upper_body(robot, "base_link", MOUNT_Z, base_geoms, 60.0)
    return upper_body_scene(
        "mobile_dual_arm",
        "dual UR5e with grippers and a stereo pan/tilt head on an omnidirectional base (R1-Lite role)",
        robot,
        arms,
        head,
        cams,
        base=True,
        world=table_world(x0=1.0),
        root_xyz=(0.0, 0.0, 0.01),
    )
