"""Scene ``g1_upper_body``: the Unitree G1 humanoid (example-robot-data's 29-DoF URDF) as an upper body.

Arm velocity limits are 5 rad/s (the URDF's 22-37 rad/s are motor speeds, not safe arm speeds).

Legs and waist are frozen (fixed joints at zero) and the pelvis is mounted in the world at standing
height, leaving two 7-DoF arms (shoulder pitch / roll / yaw, elbow, wrist roll / pitch / yaw) for
elbow-tracker control, as in the paper's G1 demo. End effectors are the ``*_rubber_hand`` links,
elbows the ``*_elbow_link`` frames. A stereo pair ``head_left`` / ``head_right`` sits at the head,
looking down 0.5 rad. Meshes are example-robot-data's STL files (absolute paths).
"""

from __future__ import annotations

from xrtk.robots.models.erd import load_urdf
from xrtk.robots.models.scene import CameraSpec, Scene, WorldBox
from xrtk.types import ArmDescription

ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
PELVIS_HEIGHT = 0.793
#: upper arms down, forearms forward and slightly up: hands 0.28 m from the shoulders (reach ~0.41 m),
#: so the operator's +-8 cm motions stay reachable
HOME = {
    "shoulder_pitch": 0.1,
    "shoulder_roll": 0.2,
    "shoulder_yaw": 0.0,
    "elbow": -0.3,
    "wrist_roll": 0.0,
    "wrist_pitch": 0.0,
    "wrist_yaw": 0.0,
}


def build() -> Scene:
    freeze = {f"{s}_{j}_joint": 0.0 for s in ("left", "right") for j in LEG}
    freeze.update({f"waist_{a}_joint": 0.0 for a in ("yaw", "roll", "pitch")})
    cams = [
        ("head_left_camera", "torso_link", (0.07, 0.032, 0.42), (0.0, 0.5, 0.0)),
        ("head_right_camera", "torso_link", (0.07, -0.032, 0.42), (0.0, 0.5, 0.0)),
    ]
    urdf = load_urdf("g1_description/urdf/g1_29dof_rev_1_0.urdf", freeze=freeze, frames=cams)
    arms: dict[str, ArmDescription] = {}
    joints: list[str] = []
    home: dict[str, float] = {}
    gains: dict[str, tuple[float, float]] = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        names = tuple(f"{side}_{j}_joint" for j in ARM)
        arms[side] = ArmDescription(
            joints=names, ee_frame=f"{side}_rubber_hand", elbow_frame=f"{side}_elbow_link"
        )
        joints.extend(names)
        for j, name in zip(ARM, names):
            v = HOME[j]
            home[name] = sign * v if j in ("shoulder_roll", "shoulder_yaw", "wrist_roll", "wrist_yaw") else v
            gains[name] = (150.0, 6.0) if j.startswith("shoulder") or j == "elbow" else (40.0, 1.5)
    return Scene(
        name="g1_upper_body",
        summary="Unitree G1 upper body (example-robot-data URDF): two 7-DoF arms with elbow frames, head stereo pair",
        urdf_text=urdf,
        joints=tuple(joints),
        home=home,
        gains=gains,
        arms=arms,
        cameras=(
            CameraSpec("head_left", "head_left_camera", 70.0, "left"),
            CameraSpec("head_right", "head_right_camera", 70.0, "right"),
        ),
        world=(
            WorldBox("table", (0.6, 0.0, 0.68), (0.5, 0.9, 0.04), (0.55, 0.42, 0.3, 1.0)),
            WorldBox("table_leg", (0.6, 0.0, 0.33), (0.08, 0.08, 0.66), (0.3, 0.25, 0.2, 1.0)),
            WorldBox("cube_red", (0.45, 0.15, 0.72), (0.04, 0.04, 0.04), (0.85, 0.15, 0.1, 1.0), free=True),
        ),
        root_xyz=(0.0, 0.0, PELVIS_HEIGHT),
        armature=0.02,
        velocity_limits=dict.fromkeys(joints, 5.0),  # the URDF states 22-37 rad/s (motor speed)
        timestep=0.002,
    )
