"""Scene ``dual_ur5e``: two UR5e arms with parallel grippers and a 2-DoF head with a stereo camera pair.

The paper's precision-manipulation setup: a stand behind a table, the arms mounted upright 0.6 m
apart at 0.8 m height facing the table (+X), the pan/tilt head between and above them. Two cubes
lie on the table. Cameras: ``head_left`` and ``head_right`` (64 mm apart, 60 deg vertical FoV).
"""

from __future__ import annotations

import math

from xrtk.robots.models.parts import (
    DARK,
    UR5E_HOME,
    UR5E_JOINTS,
    add_head,
    add_ur5e_with_gripper,
    yaw_rpy,
)
from xrtk.robots.models.scene import CameraSpec, Scene, WorldBox
from xrtk.robots.models.urdf import Geom, UrdfRobot, box_inertia

ARM_Y = 0.3
MOUNT_Z = 0.8
TABLE_TOP = 0.75


def ur5e_gains(prefix: str) -> dict[str, tuple[float, float]]:
    """Position-servo gains (kp N m/rad, kv N m s/rad) per UR5e joint: stiff shoulder, lighter wrist."""
    kp = (4000.0, 4000.0, 3000.0, 800.0, 800.0, 500.0)
    kv = (200.0, 200.0, 120.0, 30.0, 30.0, 20.0)
    return {prefix + j: (p, v) for j, p, v in zip(UR5E_JOINTS, kp, kv)}


def table_world(x0: float = 0.25, depth: float = 0.8, width: float = 1.4) -> tuple[WorldBox, ...]:
    """A table in front of the robot (top at 0.75 m) with a red and a blue 4 cm cube."""
    cx = x0 + depth / 2
    return (
        WorldBox("table", (cx, 0.0, TABLE_TOP - 0.02), (depth, width, 0.04), (0.55, 0.42, 0.3, 1.0)),
        WorldBox(
            "table_leg",
            (cx, 0.0, (TABLE_TOP - 0.04) / 2),
            (0.1, 0.1, TABLE_TOP - 0.04),
            (0.3, 0.25, 0.2, 1.0),
        ),
        WorldBox(
            "cube_red",
            (x0 + 0.3, ARM_Y - 0.05, TABLE_TOP + 0.02),
            (0.04, 0.04, 0.04),
            (0.85, 0.15, 0.1, 1.0),
            free=True,
        ),
        WorldBox(
            "cube_blue",
            (x0 + 0.3, -ARM_Y + 0.05, TABLE_TOP + 0.02),
            (0.04, 0.04, 0.04),
            (0.1, 0.3, 0.85, 1.0),
            free=True,
        ),
    )


def build_upper_body(
    robot: UrdfRobot, root: str, stand_height: float, root_geoms: list[Geom], root_mass: float
) -> tuple[dict, tuple[str, str], tuple[str, str]]:
    """Root link + stand + two arms + head; returns (arms, head joints, camera links)."""
    robot.link(
        root,
        mass=root_mass,
        com=(0, 0, stand_height / 2),
        inertia=box_inertia(root_mass, (0.3, 0.8, stand_height)),
        geoms=root_geoms
        + [
            Geom("box", (0.12, 0.12, stand_height), (-0.05, 0, stand_height / 2), rgba=DARK),
            Geom("box", (0.16, 2 * ARM_Y + 0.2, 0.04), (-0.0, 0, stand_height - 0.02), rgba=DARK),
            Geom("cylinder", (0.02, 0.42), (-0.08, 0, stand_height + 0.21), rgba=DARK),
        ],
    )
    arms = {}
    for side, y in (("left", ARM_Y), ("right", -ARM_Y)):
        # at zero the UR5e stretches along its mount's -X: turn the mount by pi to face the table (+X)
        arms[side] = add_ur5e_with_gripper(robot, root, side, (0.0, y, stand_height), yaw_rpy(math.pi))
    head, cams = add_head(robot, root, (-0.08, 0, stand_height + 0.42))
    return arms, head, cams


def upper_body_scene(
    name: str,
    summary: str,
    robot: UrdfRobot,
    arms: dict,
    head: tuple[str, str],
    cams: tuple[str, str],
    **scene: object,
) -> Scene:
    """The Scene of a dual-UR5e upper body (joints, home pose, servo gains, head cameras)."""
    joints: list[str] = []
    home: dict[str, float] = {}
    gains: dict[str, tuple[float, float]] = {}
    for side, arm in arms.items():
        joints.extend(arm.joints)
        joints.append(arm.gripper.joint)
        home.update({f"{side}_{j}": q for j, q in zip(UR5E_JOINTS, UR5E_HOME)})
        gains.update(ur5e_gains(f"{side}_"))
        gains[arm.gripper.joint] = (800.0, 20.0)
    joints.extend(head)
    home["head_pitch"] = 0.75
    gains.update(dict.fromkeys(head, (40.0, 2.0)))
    return Scene(
        name=name,
        summary=summary,
        urdf_text=robot.to_xml(),
        joints=tuple(joints),
        home=home,
        gains=gains,
        arms=arms,
        head=head,
        cameras=(
            CameraSpec("head_left", cams[0], 60.0, "left"),
            CameraSpec("head_right", cams[1], 60.0, "right"),
        ),
        **scene,  # type: ignore[arg-type]
    )


def build() -> Scene:
    robot = UrdfRobot("dual_ur5e")
    arms, head, cams = build_upper_body(robot, "base_link", MOUNT_Z, [], 40.0)
    return upper_body_scene(
        "dual_ur5e",
        "dual UR5e with parallel grippers and a 2-DoF head with a stereo camera pair, table and two cubes",
        robot,
        arms,
        head,
        cams,
        world=table_world(),
    )
