"""What a shipped scene is: one robot model (URDF text = the kinematics) plus what the simulator adds.

A :class:`Scene` is pure data and cheap to build (no MuJoCo import): the backend turns it into an
``MjSpec`` (:mod:`xrtk.robots.mujoco.build`), the IK loads ``description.urdf``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from xrtk.kinematics import mimic_joints
from xrtk.robots.models.urdf import materialize
from xrtk.types import ArmDescription, HandDescription, MimicJoint, RobotDescription


@dataclass(frozen=True)
class CameraSpec:
    """A camera fixed to URDF link ``link``; it looks along the link's +X with +Z up (REP 103 body frame).

    ``fovy_deg`` is the vertical field of view; ``eye`` is "left"/"right" for a stereo pair.
    """

    name: str
    link: str
    fovy_deg: float = 60.0
    eye: str = ""
    #: a world camera (``link`` empty): where it is and what it looks at (m, world frame)
    pos: tuple[float, float, float] | None = None
    lookat: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class WorldBox:
    """A box in the world (metres): ``size`` full extents; ``free`` = a movable object of ``mass`` kg."""

    name: str
    pos: tuple[float, float, float]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float] = (0.6, 0.5, 0.4, 1.0)
    free: bool = False
    mass: float = 0.1


@dataclass
class Scene:
    """A robot and its world.

    ``urdf_text`` is the whole robot (fixed base); ``joints`` the position-controlled joints in
    command order, with ``home`` positions (rad / m) and ``gains`` (kp, kv) per joint; ``mimic``
    joints follow a leader (a ``<mimic>`` tag in the URDF, an equality constraint in MuJoCo);
    ``hands`` describe the dexterous hands (their ``urdf`` is the scene's); ``base`` adds an
    omnidirectional planar base (x, y, yaw) under the robot root, driven by velocity commands;
    ``root_xyz`` / ``root_rpy`` place the robot root in the world.
    """

    name: str
    summary: str
    urdf_text: str
    joints: tuple[str, ...]
    home: dict[str, float] = field(default_factory=dict)
    gains: dict[str, tuple[float, float]] = field(default_factory=dict)
    arms: dict[str, ArmDescription] = field(default_factory=dict)
    head: tuple[str, str] | None = None
    hands: dict[str, HandDescription] = field(default_factory=dict)
    base: bool = False
    cameras: tuple[CameraSpec, ...] = ()
    world: tuple[WorldBox, ...] = ()
    root_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    root_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    timestep: float = 0.002
    armature: float = 0.05
    #: joint -> velocity limit (rad/s) replacing the URDF's (some vendor URDFs state motor speeds)
    velocity_limits: dict[str, float] = field(default_factory=dict)
    #: an optional hook ``f(spec)`` run after the generic MjSpec build (scene-specific tweaks)
    mj_hook: Callable | None = None
    _description: RobotDescription | None = field(default=None, repr=False)

    @property
    def mimic(self) -> dict[str, MimicJoint]:
        """Follower joint -> what it follows, read from the URDF's ``<mimic>`` tags."""
        return mimic_joints(self.urdf_text)

    def joint_limits(self) -> dict[str, tuple[float, float, float, float]]:
        """Joint -> (lower, upper, velocity, effort) from the URDF."""
        out = {}
        for j in ET.fromstring(self.urdf_text).iter("joint"):
            lim = j.find("limit")
            if j.get("type") == "fixed" or lim is None:
                continue
            kind = j.get("type")
            lo, hi = float(lim.get("lower", -np.pi)), float(lim.get("upper", np.pi))
            if kind == "continuous":
                lo, hi = -2 * np.pi, 2 * np.pi
            out[j.get("name")] = (lo, hi, float(lim.get("velocity", 1.0)), float(lim.get("effort", 100.0)))
        return out

    @property
    def description(self) -> RobotDescription:
        """The :class:`RobotDescription` (limits from the URDF; ``urdf`` is a file written once per content)."""
        if self._description is None:
            lim = self.joint_limits()
            missing = [j for j in self.joints if j not in lim]
            if missing:
                raise ValueError(f"scene {self.name}: joints without limits in the URDF: {missing}")
            path = materialize(self.name, self.urdf_text)
            self._description = RobotDescription(
                name=self.name,
                joint_names=tuple(self.joints),
                lower=np.array([lim[j][0] for j in self.joints]),
                upper=np.array([lim[j][1] for j in self.joints]),
                velocity_limit=np.array([self.velocity_limits.get(j, lim[j][2]) for j in self.joints]),
                urdf=str(path),
                arms=dict(self.arms),
                head=self.head,
                base=self.base,
                hands=dict(self.hands),
                mimic=self.mimic,
                home=dict(self.home),
                cameras=tuple(c.name for c in self.cameras),
            )
        return self._description

    def home_vector(self) -> np.ndarray:
        return np.array([self.home.get(j, 0.0) for j in self.joints])
