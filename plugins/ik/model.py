"""Kinematic models for the IK and hand modes: URDF loading and forward kinematics (Pinocchio).

URDFs often reference meshes by ``package://`` paths that cannot be resolved outside ROS;
kinematics never needs geometry, so :func:`kinematic_urdf` strips every ``<visual>`` and
``<collision>`` element and the models are built from that text.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import numpy as np


def import_pinocchio():
    """``import pinocchio`` without its hppfcl-to-coal DeprecationWarning (warnings are errors in tests)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        import pinocchio

    return pinocchio


def import_placo():
    """``import placo`` (which imports pinocchio) without pinocchio's import-time DeprecationWarning."""
    import_pinocchio()
    import placo

    return placo


_GEOMETRY = re.compile(r"<(visual|collision)\b.*?</\1>|<(visual|collision)\b[^>]*/>", re.DOTALL)


@functools.lru_cache(maxsize=32)
def kinematic_urdf(path: str) -> str:
    """The URDF text at ``path`` without visual/collision geometry (kinematics and inertias only)."""
    return _GEOMETRY.sub("", Path(path).read_text())


def build_pinocchio_model(urdf: str):
    """A fixed-base Pinocchio model of the URDF at ``urdf`` (geometry ignored)."""
    pin = import_pinocchio()
    return pin.buildModelFromXML(kinematic_urdf(str(urdf)))


class KinematicModel:
    """Forward kinematics of a robot over an external joint vector (``joint_names`` order).

    ``q_index[i]`` is the Pinocchio configuration index of ``joint_names[i]`` (-1 when the URDF has
    no such joint). Only 1-DoF joints (revolute, prismatic) are mapped; continuous joints are not.
    """

    def __init__(self, urdf: str, joint_names: tuple[str, ...]):
        pin = import_pinocchio()
        self.pin = pin
        self.urdf = str(urdf)
        self.model = build_pinocchio_model(self.urdf)
        self.data = self.model.createData()
        self.joint_names = tuple(joint_names)
        self.q_index = np.full(len(joint_names), -1, dtype=np.intp)
        self.v_index = np.full(len(joint_names), -1, dtype=np.intp)
        for i, name in enumerate(joint_names):
            if self.model.existJointName(name):
                j = self.model.joints[self.model.getJointId(name)]
                if j.nq == 1:
                    self.q_index[i] = j.idx_q
                    self.v_index[i] = j.idx_v
        self.mapped = self.q_index >= 0
        self.q = pin.neutral(self.model)

    def frame_id(self, frame: str) -> int:
        if not self.model.existFrame(frame):
            names = [f.name for f in self.model.frames]
            raise KeyError(f"{Path(self.urdf).name} has no frame {frame!r}; it has: {', '.join(names)}")
        return self.model.getFrameId(frame)

    def set_configuration(self, position: np.ndarray) -> None:
        """Take joint positions over ``joint_names`` and compute frame placements."""
        self.q[self.q_index[self.mapped]] = position[self.mapped]
        self.pin.forwardKinematics(self.model, self.data, self.q)

    def frame(self, frame_id: int) -> np.ndarray:
        """4x4 world transform of a frame (after :meth:`set_configuration`)."""
        return self.pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous

    def ancestors(self, frame: str) -> set[str]:
        """Names of the joints between the root and ``frame``."""
        out = set()
        j = self.model.frames[self.frame_id(frame)].parentJoint
        while j > 0:
            out.add(self.model.names[j])
            j = self.model.parents[j]
        return out


def pose_error(target: np.ndarray, current: np.ndarray) -> tuple[float, float]:
    """(position error m, orientation error rad) between two 4x4 transforms (NaN when one is not
    finite). Plain float arithmetic where it can: it runs every tick for every arm."""
    dp = math.hypot(*(target[:3, 3] - current[:3, 3]).tolist())
    r = target[:3, :3] @ current[:3, :3].T
    c = (float(r[0, 0] + r[1, 1] + r[2, 2]) - 1.0) / 2.0
    return dp, math.acos(min(max(c, -1.0), 1.0))  # NaN stays NaN


def merge_urdfs(
    parts: list[tuple[str, str, tuple[float, float, float], tuple[float, float, float]]], name: str = "merged"
) -> str:
    """One URDF text from several: ``parts`` = (urdf path, name prefix, xyz, rpy) each, mounted by a
    fixed joint on a common ``world`` link. Geometry is dropped (kinematics only). Used by the
    benchmark and tests to build, for example, a dual-arm robot from two example-robot-data arms."""
    import xml.etree.ElementTree as ET

    root = ET.Element("robot", name=name)
    ET.SubElement(root, "link", name="world")
    for path, prefix, xyz, rpy in parts:
        tree = ET.fromstring(kinematic_urdf(path))
        links = [e for e in tree if e.tag == "link"]
        joints = [e for e in tree if e.tag == "joint"]
        children = {j.find("child").get("link") for j in joints}
        for e in links:
            e.set("name", prefix + e.get("name"))
            root.append(e)
        for j in joints:
            j.set("name", prefix + j.get("name"))
            for tag in ("parent", "child"):
                j.find(tag).set("link", prefix + j.find(tag).get("link"))
            m = j.find("mimic")
            if m is not None:
                m.set("joint", prefix + m.get("joint"))
            root.append(j)
        base = [e.get("name") for e in links if e.get("name")[len(prefix) :] not in children]
        mount = ET.SubElement(root, "joint", name=f"{prefix}mount", type="fixed")
        ET.SubElement(mount, "parent", link="world")
        ET.SubElement(mount, "child", link=base[0])
        ET.SubElement(mount, "origin", xyz=" ".join(map(str, xyz)), rpy=" ".join(map(str, rpy)))
    return ET.tostring(root, encoding="unicode")


def robot_data_urdf(relative: str) -> str:
    """Absolute path of an example-robot-data URDF, e.g. ``ur_description/urdf/ur5_robot.urdf``."""
    import sysconfig

    for base in (sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]):
        p = Path(base) / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / relative
        if p.is_file():
            return str(p)
    raise FileNotFoundError(f"example-robot-data has no {relative} (pip install example-robot-data)")
