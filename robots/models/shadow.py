"""Scene ``shadow_hand``: a Shadow-Dexterous-Hand-like right hand authored from its published joint layout.

24 joints, 20 of them actuated, as on the Shadow Hand E: wrist ``rh_WRJ2`` (deviation) and
``rh_WRJ1`` (flexion); first, middle and ring fingers ``J4`` (abduction), ``J3`` (knuckle flexion),
``J2`` (middle phalanx), ``J1`` (distal phalanx); the little finger adds ``rh_LFJ5`` (palm cupping);
the thumb has ``rh_THJ5``..``rh_THJ1``. Each finger's distal joint ``J1`` is **coupled** to ``J2``
(one tendon drives both, as Shadow's underactuated J0): J1 is a URDF ``<mimic>`` of J2 and an
equality constraint in MuJoCo, not a commanded joint. Commanded joints: ``description.joint_names``;
the couplings: ``description.mimic``. Lengths (m) and limits (rad) follow Shadow's
published kinematics; geometry is primitive. Tips: ``rh_fftip`` ... ``rh_thtip``; the wrist frame is
``rh_palm``'s origin. Mounted palm down, fingers forward (+X), 1 m above the floor.
"""

from __future__ import annotations

import math

import numpy as np

from xrtk.robots.models.scene import CameraSpec, Scene, WorldBox
from xrtk.robots.models.urdf import Geom, UrdfRobot, rpy_from_matrix, segment
from xrtk.types import HandDescription

SKIN = (0.78, 0.72, 0.65, 1.0)
DARK = (0.2, 0.2, 0.22, 1.0)
# finger: (knuckle position in the palm frame, J4 axis); lengths: proximal, middle, distal (m)
FINGERS = {
    "FF": ((0.033, 0.0, 0.095), (0.0, -1.0, 0.0)),
    "MF": ((0.011, 0.0, 0.099), (0.0, -1.0, 0.0)),
    "RF": ((-0.011, 0.0, 0.095), (0.0, 1.0, 0.0)),
    "LF": ((0.0, 0.0, 0.06579), (0.0, 1.0, 0.0)),  # on the LF metacarpal
}
PHALANX = (0.045, 0.025, 0.026)
LF_METACARPAL = (-0.033, 0.0, 0.02071)
LF_J5_AXIS = (0.573576, 0.0, 0.819152)
FLEX = (1.0, 0.0, 0.0)  # positive flexion curls toward the palm (-Y)
J4_LIM, J3_LIM, J2_LIM = (-0.349, 0.349), (-0.262, 1.571), (0.0, 1.571)
THUMB_BASE = ((0.034, -0.0085, 0.029), (0.0, math.pi / 4, 0.0))
#: fingers forward (+X world), palm facing down: palm +Z -> world +X, palm +Y -> world +Z
MOUNT_RPY = rpy_from_matrix(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))


def _revolute(
    robot: UrdfRobot, name: str, parent: str, child: str, lim: tuple[float, float], effort: float = 2.0, **kw
) -> None:
    """A hand joint: revolute, limits ``lim`` (rad), 2 rad/s."""
    robot.joint(
        name, "revolute", parent, child, lower=lim[0], upper=lim[1], velocity=2.0, effort=effort, **kw
    )


def _finger(robot: UrdfRobot, f: str, parent: str, knuckle: tuple, j4_axis: tuple) -> list[str]:
    p = "rh_"
    names = []
    robot.link(f"{p}{f.lower()}knuckle", mass=0.008, geoms=[Geom("sphere", (0.0095,), rgba=DARK)])
    _revolute(robot, f"{p}{f}J4", parent, f"{p}{f.lower()}knuckle", J4_LIM, xyz=knuckle, axis=j4_axis)
    names.append(f"{p}{f}J4")
    prev = f"{p}{f.lower()}knuckle"
    for k, (jn, ln, length, lim) in enumerate(
        (
            ("J3", "proximal", PHALANX[0], J3_LIM),
            ("J2", "middle", PHALANX[1], J2_LIM),
            ("J1", "distal", PHALANX[2], J2_LIM),
        )
    ):
        link = f"{p}{f.lower()}{ln}"
        robot.link(
            link,
            mass=0.03 - 0.008 * k,
            com=(0, 0, length / 2),
            inertia=(2e-6, 2e-6, 1e-6),
            geoms=[segment((0, 0, 0), (0, 0, length), 0.0095 - 0.001 * k, rgba=SKIN)],
        )
        mimic = (f"{p}{f}J2", 1.0, 0.0) if jn == "J1" else None
        origin = (0.0, 0.0, 0.0) if jn == "J3" else (0.0, 0.0, PHALANX[k - 1])
        _revolute(robot, f"{p}{f}{jn}", prev, link, lim, xyz=origin, axis=FLEX, mimic=mimic)
        if jn != "J1":
            names.append(f"{p}{f}{jn}")
        prev = link
    robot.fixed(prev, f"{p}{f.lower()}tip", xyz=(0, 0, PHALANX[2]))
    return names


def _thumb(robot: UrdfRobot, p: str) -> list[str]:
    """The thumb on the palm: base rotation J5 about its long axis, J4 abduction, J3, J2, J1 flexion."""
    robot.link(f"{p}thbase", mass=0.01, geoms=[Geom("sphere", (0.011,), rgba=DARK)])
    _revolute(
        robot,
        f"{p}THJ5",
        f"{p}palm",
        f"{p}thbase",
        (-1.047, 1.047),
        xyz=THUMB_BASE[0],
        rpy=THUMB_BASE[1],
        axis=(0, 0, -1),
    )
    joints = [f"{p}THJ5"]
    lengths = (0.038, 0.032, 0.0275)
    specs = (
        ("THJ4", "thproximal", (1, 0, 0), (0.0, 1.222), (0, 0, 0), lengths[0]),
        ("THJ3", "thhub", (1, 0, 0), (-0.209, 0.209), (0, 0, lengths[0]), 0.0),
        ("THJ2", "thmiddle", (0, -1, 0), (-0.698, 0.698), (0, 0, 0), lengths[1]),
        ("THJ1", "thdistal", (1, 0, 0), (-0.262, 1.571), (0, 0, lengths[1]), lengths[2]),
    )
    prev = f"{p}thbase"
    for jn, ln, axis, lim, origin, length in specs:
        geoms = [segment((0, 0, 0), (0, 0, length), 0.01, rgba=SKIN)] if length else []
        robot.link(f"{p}{ln}", mass=0.02, com=(0, 0, length / 2), inertia=(2e-6, 2e-6, 1e-6), geoms=geoms)
        _revolute(robot, f"{p}{jn}", prev, f"{p}{ln}", lim, xyz=origin, axis=axis)
        joints.append(f"{p}{jn}")
        prev = f"{p}{ln}"
    robot.fixed(prev, f"{p}thtip", xyz=(0, 0, lengths[2]))
    return joints


def _forearm_wrist_palm(robot: UrdfRobot, p: str) -> list[str]:
    """The forearm (the root), the wrist (WRJ2 flexion, WRJ1 deviation) and the palm."""
    robot.link(
        f"{p}forearm",
        mass=1.5,
        com=(0, 0, -0.1),
        inertia=(5e-3, 5e-3, 1e-3),
        geoms=[segment((0, 0, -0.25), (0, 0, -0.01), 0.04, rgba=DARK)],
    )
    robot.link(
        f"{p}wrist",
        mass=0.1,
        geoms=[Geom("cylinder", (0.013, 0.06), (0, 0, 0.0), (0, math.pi / 2, 0), rgba=DARK)],
    )
    _revolute(
        robot,
        f"{p}WRJ2",
        f"{p}forearm",
        f"{p}wrist",
        (-0.524, 0.175),
        xyz=(0, -0.01, 0.0),
        axis=(0, 1, 0),
        effort=10.0,
    )
    robot.link(
        f"{p}palm",
        mass=0.3,
        com=(0, 0, 0.05),
        inertia=(3e-4, 3e-4, 1e-4),
        geoms=[Geom("box", (0.084, 0.022, 0.1), (0, 0, 0.055), rgba=SKIN)],
    )
    _revolute(
        robot,
        f"{p}WRJ1",
        f"{p}wrist",
        f"{p}palm",
        (-0.698, 0.489),
        xyz=(0, 0, 0.034),
        axis=(1, 0, 0),
        effort=10.0,
    )
    return [f"{p}WRJ2", f"{p}WRJ1"]


def build() -> Scene:
    robot = UrdfRobot("shadow_hand")
    p = "rh_"
    joints = _forearm_wrist_palm(robot, p)
    for f in ("FF", "MF", "RF"):
        knuckle, axis = FINGERS[f]
        joints += _finger(robot, f, f"{p}palm", knuckle, axis)
    robot.link(f"{p}lfmetacarpal", mass=0.03, geoms=[segment((0, 0, 0), (0, 0, 0.06), 0.01, rgba=SKIN)])
    _revolute(
        robot, f"{p}LFJ5", f"{p}palm", f"{p}lfmetacarpal", (0.0, 0.785), xyz=LF_METACARPAL, axis=LF_J5_AXIS
    )
    joints.append(f"{p}LFJ5")
    joints += _finger(robot, "LF", f"{p}lfmetacarpal", *FINGERS["LF"])
    joints += _thumb(robot, p)
    assert len(joints) == 20
    gains = {j: ((20.0, 1.0) if "WR" in j else (2.0, 0.05)) for j in joints}
    home = dict.fromkeys(joints, 0.0)
    home[f"{p}THJ4"] = 0.4
    return Scene(
        name="shadow_hand",
        summary="Shadow-Hand-like right hand: 24 joints, 20 actuated, distal J1 coupled to J2 on four fingers",
        urdf_text=robot.to_xml(),
        joints=tuple(joints),
        home=home,
        gains=gains,
        hands={
            "right": HandDescription(
                tuple(joints),
                fingertips=("rh_thtip", "rh_fftip", "rh_mftip", "rh_rftip", "rh_lftip"),
                wrist_frame="rh_palm",
                fingers=("thumb", "index", "middle", "ring", "little"),
            )
        },
        cameras=(CameraSpec("overview", "", 50.0, pos=(0.5, -0.35, 1.25), lookat=(0.1, 0.0, 1.0)),),
        world=(WorldBox("table", (0.15, 0.0, 0.85), (0.5, 0.5, 0.04), (0.55, 0.42, 0.3, 1.0)),),
        root_xyz=(0.0, 0.0, 1.0),
        root_rpy=MOUNT_RPY,
        armature=0.002,
    )
