"""Scene ``allegro_hand``: the Wonik Allegro right hand (example-robot-data URDF, 16 joints), palm down.

Fingers: index ``joint_0.0``-``3.0``, middle ``4.0``-``7.0``, ring ``8.0``-``11.0``, thumb
``12.0``-``15.0``; tips ``link_3.0_tip`` ... ``link_15.0_tip``. A fixed ``wrist`` frame sits 0.095 m
behind ``palm_link`` (where hand-retargeting configs expect the wrist). The hand is mounted in the
air above a small table, fingers pointing forward (+X).
"""

from __future__ import annotations

import math

from xrtk.robots.models.erd import load_urdf
from xrtk.robots.models.scene import CameraSpec, Scene, WorldBox
from xrtk.types import HandDescription

JOINTS = tuple(f"joint_{i}.0" for i in range(16))
#: palm_link +Z (the fingers) along world +X
MOUNT_RPY = (0.0, math.pi / 2, 0.0)
TIPS = ("link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip")


def build() -> Scene:
    frames = [("wrist", "palm_link", (0.0, 0.0, -0.095), (0.0, 0.0, 0.0))]
    urdf = load_urdf("allegro_hand_description/urdf/allegro_right_hand.urdf", frames=frames)
    home = dict.fromkeys(JOINTS, 0.0)
    home["joint_12.0"] = 0.3  # thumb slightly opposed
    return Scene(
        name="allegro_hand",
        summary="Allegro right hand (16 joints, example-robot-data URDF) mounted palm down, with a wrist frame",
        urdf_text=urdf,
        joints=JOINTS,
        home=home,
        gains=dict.fromkeys(JOINTS, (3.0, 0.08)),
        hands={"right": HandDescription(JOINTS, TIPS, "wrist", ("index", "middle", "ring", "thumb"))},
        cameras=(CameraSpec("overview", "", 50.0, pos=(0.55, -0.35, 1.25), lookat=(0.08, 0.0, 1.0)),),
        world=(WorldBox("table", (0.1, 0.0, 0.85), (0.5, 0.5, 0.04), (0.55, 0.42, 0.3, 1.0)),),
        root_xyz=(0.0, 0.0, 1.0),
        root_rpy=MOUNT_RPY,
        armature=0.002,
    )
