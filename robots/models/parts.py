"""Robot parts authored from published parameters, with primitive geometry (no meshes).

- :func:`add_ur5e`: the UR5e from Universal Robots' published DH parameters
  (d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m;
  alpha = pi/2, 0, 0, pi/2, -pi/2, 0) and link masses; joint limits +-2 pi (elbow +-pi), 180 deg/s.
- :func:`add_parallel_gripper`: a two-finger parallel gripper (85 mm stroke like a Robotiq 2F-85):
  one prismatic joint per finger, the second finger mimics the first.
- :func:`add_head`: a 2-DoF pan/tilt head (yaw about +Z, then pitch about +Y; positive pitch looks
  down) carrying a stereo camera pair 64 mm apart.
"""

from __future__ import annotations

import math

import numpy as np

from xrtk.robots.models.urdf import Geom, UrdfRobot, Vec3, cylinder_inertia, rpy_from_matrix, segment
from xrtk.types import ArmDescription, GripperDescription

UR5E_DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
UR5E_DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
UR5E_DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
UR5E_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
UR5E_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
UR5E_LINKS = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
UR5E_EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
#: a comfortable "elbow up, tool pointing down" pose: the tool ~0.5 m in front of the base, 0.2 m above it,
#: fingers opening sideways (lift + elbow + wrist 1 = -pi/2 keeps the tool vertical)
UR5E_HOME = (-0.3, -1.5, 2.0, -math.pi / 2 + 1.5 - 2.0, -math.pi / 2, -0.3 - math.pi / 2)

ARM_COLOR = (0.55, 0.62, 0.70, 1.0)
JOINT_COLOR = (0.25, 0.32, 0.42, 1.0)
DARK = (0.15, 0.15, 0.17, 1.0)


def _dh_origin(d: float, a: float, alpha: float) -> tuple[Vec3, Vec3]:
    """Origin of the next joint in this link's frame: Tz(d) Tx(a) Rx(alpha)."""
    return (a, 0.0, d), (alpha, 0.0, 0.0)


def add_ur5e(robot: UrdfRobot, parent: str, prefix: str, xyz: Vec3 = (0, 0, 0), rpy: Vec3 = (0, 0, 0)) -> str:
    """Add a UR5e mounted on ``parent`` at (xyz, rpy); return the name of its flange link (``{prefix}tool0``).

    Joint and link names are the UR driver's with ``prefix`` (e.g. ``left_shoulder_pan_joint``).
    Joint 1 turns about the mount's +Z; at zero the arm stretches along the mount's -X.
    """
    base = f"{prefix}base_link"
    robot.link(base, mass=4.0, geoms=[Geom("cylinder", (0.075, 0.06), (0, 0, 0.03), rgba=JOINT_COLOR)])
    robot.joint(f"{parent}__{base}", "fixed", parent, base, xyz=xyz, rpy=rpy)
    prev = base
    origin: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.06), (0.0, 0.0, 0.0))
    for i, (jname, lname) in enumerate(zip(UR5E_JOINTS, UR5E_LINKS)):
        d, a, alpha = UR5E_DH_D[i], UR5E_DH_A[i], UR5E_DH_ALPHA[i]
        m = UR5E_MASSES[i]
        radius = 0.06 if i < 3 else 0.045
        geoms = [Geom("cylinder", (radius, 2 * radius + 0.01), rgba=JOINT_COLOR)]  # the joint's motor housing
        elbow = (0.0, 0.0, d)
        if d > 0:
            geoms.append(segment((0, 0, 0), elbow, radius * 0.85, rgba=ARM_COLOR))
        if abs(a) > 0:
            geoms.append(segment(elbow, (a, 0, d), radius * 0.75, rgba=ARM_COLOR))
        length = max(abs(a), abs(d), 0.05)
        com = (a / 2, 0.0, d / 2)
        ixx, _, izz = cylinder_inertia(m, radius, length)
        robot.link(f"{prefix}{lname}", mass=m, com=com, inertia=(ixx, ixx, max(izz, ixx)), geoms=geoms)
        lim = math.pi if jname == "elbow_joint" else 2 * math.pi
        robot.joint(
            f"{prefix}{jname}",
            "revolute",
            prev,
            f"{prefix}{lname}",
            xyz=origin[0],
            rpy=origin[1],
            axis=(0, 0, 1),
            lower=-lim,
            upper=lim,
            velocity=math.pi,
            effort=UR5E_EFFORT[i],
        )
        prev = f"{prefix}{lname}"
        origin = _dh_origin(d, a, alpha)
    tool = f"{prefix}tool0"
    robot.fixed(prev, tool, xyz=origin[0], rpy=origin[1])
    return tool


GRIPPER_STROKE = 0.0425  # per finger (m): 85 mm opening


def add_parallel_gripper(robot: UrdfRobot, flange: str, prefix: str) -> tuple[GripperDescription, str]:
    """A parallel gripper on ``flange`` (along its +Z); returns its description and the TCP frame name.

    Joint ``{prefix}gripper`` (m) closes the first finger toward the centre: 0 = open (85 mm gap),
    0.0425 = closed. ``{prefix}gripper_mirror`` mimics it on the other finger. The TCP
    ``{prefix}ee`` sits between the fingertips, 0.155 m from the flange, +Z pointing out.
    """
    body = f"{prefix}gripper_base"
    robot.link(
        body,
        mass=0.6,
        geoms=[
            Geom("cylinder", (0.038, 0.02), (0, 0, 0.01), rgba=DARK),
            Geom("box", (0.05, 0.13, 0.07), (0, 0, 0.055), rgba=DARK),
        ],
    )
    robot.joint(f"{flange}__{body}", "fixed", flange, body)
    finger_geoms = [
        Geom("box", (0.022, 0.012, 0.065), (0, 0, 0.0325), rgba=(0.3, 0.3, 0.32, 1.0)),
        Geom("box", (0.022, 0.008, 0.03), (0, 0, 0.05), rgba=(0.1, 0.1, 0.1, 1.0)),
    ]
    joint = f"{prefix}gripper"
    for name, sign, mimic in ((joint, 1.0, None), (f"{joint}_mirror", -1.0, (joint, 1.0, 0.0))):
        lk = f"{prefix}finger_{'a' if sign > 0 else 'b'}"
        geoms = [
            Geom(g.kind, g.size, (g.xyz[0], g.xyz[1] - sign * 0.006 * (i == 1), g.xyz[2]), g.rpy, g.rgba)
            for i, g in enumerate(finger_geoms)
        ]
        robot.link(lk, mass=0.08, com=(0, 0, 0.03), inertia=(2e-5, 2e-5, 1e-5), geoms=geoms)
        robot.joint(
            name,
            "prismatic",
            body,
            lk,
            xyz=(0, sign * (GRIPPER_STROKE + 0.006), 0.09),
            axis=(0, -sign, 0),
            lower=0.0,
            upper=GRIPPER_STROKE,
            velocity=0.15,
            effort=60.0,
            mimic=mimic,
        )
    tcp = f"{prefix}ee"
    robot.fixed(body, tcp, xyz=(0, 0, 0.155))
    return GripperDescription(joint, open=0.0, closed=GRIPPER_STROKE), tcp


def add_ur5e_with_gripper(robot: UrdfRobot, parent: str, side: str, xyz: Vec3, rpy: Vec3) -> ArmDescription:
    """A UR5e plus gripper named ``{side}_...``; returns its :class:`ArmDescription`."""
    prefix = f"{side}_"
    flange = add_ur5e(robot, parent, prefix, xyz, rpy)
    gripper, tcp = add_parallel_gripper(robot, flange, prefix)
    return ArmDescription(
        joints=tuple(prefix + j for j in UR5E_JOINTS),
        ee_frame=tcp,
        gripper=gripper,
        elbow_frame=f"{prefix}forearm_link",
    )


HEAD_IPD = 0.064


def add_head(
    robot: UrdfRobot, parent: str, xyz: Vec3, camera_prefix: str = "head"
) -> tuple[tuple[str, str], tuple[str, str]]:
    """A pan/tilt head on ``parent`` at ``xyz``; returns ((yaw, pitch) joints, (left, right) camera links).

    The camera links ``{camera_prefix}_left_camera`` / ``_right_camera`` look along +X, +Z up.
    """
    robot.link("head_pan_link", mass=0.4, geoms=[Geom("cylinder", (0.03, 0.06), (0, 0, 0.03), rgba=DARK)])
    robot.joint(
        "head_yaw",
        "revolute",
        parent,
        "head_pan_link",
        xyz=xyz,
        axis=(0, 0, 1),
        lower=-1.4,
        upper=1.4,
        velocity=3.0,
        effort=10.0,
    )
    robot.link(
        "head_link",
        mass=0.5,
        com=(0.03, 0, 0),
        geoms=[
            Geom("box", (0.07, 0.16, 0.06), (0.03, 0, 0), rgba=(0.2, 0.2, 0.22, 1.0)),
            *(  # the two lenses, left then right
                Geom(
                    "cylinder",
                    (0.012, 0.01),
                    (0.068, y, 0),
                    (0, math.pi / 2, 0),
                    rgba=(0.05, 0.05, 0.05, 1.0),
                )
                for y in (HEAD_IPD / 2, -HEAD_IPD / 2)
            ),
        ],
    )
    robot.joint(
        "head_pitch",
        "revolute",
        "head_pan_link",
        "head_link",
        xyz=(0, 0, 0.08),
        axis=(0, 1, 0),
        lower=-0.6,
        upper=1.2,
        velocity=3.0,
        effort=10.0,
    )
    left, right = f"{camera_prefix}_left_camera", f"{camera_prefix}_right_camera"
    robot.fixed("head_link", left, xyz=(0.075, HEAD_IPD / 2, 0))
    robot.fixed("head_link", right, xyz=(0.075, -HEAD_IPD / 2, 0))
    return ("head_yaw", "head_pitch"), (left, right)


def yaw_rpy(yaw: float) -> Vec3:
    return rpy_from_matrix(
        np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    )
