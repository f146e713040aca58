"""A tiny URDF writer: the one source of truth for the kinematics of the authored scenes.

Each authored robot is built in Python as a :class:`UrdfRobot` (links with primitive geometry and
inertia, joints with origins, axes and limits) and written out as URDF text. The IK loads that URDF;
the MuJoCo backend loads the same text into ``mujoco.MjSpec`` and only adds actuators, cameras and
the world around it, so the two models cannot drift apart. Units: metres, radians, kilograms.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

Vec3 = tuple[float, float, float]


def _fmt(v: float) -> str:
    r = round(float(v), 9)
    return "0" if r == 0 else repr(r)


def _vec(v: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(_fmt(x) for x in v)


def rpy_from_matrix(r: np.ndarray) -> Vec3:
    """Roll, pitch, yaw (URDF fixed-axis XYZ: R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    sy = -r[2, 0]
    if abs(sy) < 1 - 1e-9:
        pitch = math.asin(sy)
        roll = math.atan2(r[2, 1], r[2, 2])
        yaw = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: put everything into roll
        pitch = math.copysign(math.pi / 2, sy)
        yaw = 0.0
        roll = math.atan2(-r[1, 2], r[1, 1])
    return (roll, pitch, yaw)


def matrix_from_rpy(rpy: Vec3) -> np.ndarray:
    """Rotation matrix of URDF roll, pitch, yaw."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_z_along(direction: np.ndarray) -> Vec3:
    """rpy of a frame whose +Z points along ``direction`` (for a cylinder between two points)."""
    d = np.asarray(direction, float)
    n = np.linalg.norm(d)
    if n < 1e-12:
        return (0.0, 0.0, 0.0)
    z = d / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return rpy_from_matrix(np.column_stack([x, y, z]))


@dataclass
class Geom:
    """A primitive (``box`` size = full extents, ``cylinder`` (radius, length), ``sphere`` (radius,)) or ``mesh``."""

    kind: str
    size: tuple[float, ...] = ()
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    mesh: str = ""
    collision: bool = True

    def xml(self) -> str:
        if self.kind == "box":
            g = f'<box size="{_vec(self.size)}"/>'
        elif self.kind == "cylinder":
            g = f'<cylinder radius="{_fmt(self.size[0])}" length="{_fmt(self.size[1])}"/>'
        elif self.kind == "sphere":
            g = f'<sphere radius="{_fmt(self.size[0])}"/>'
        elif self.kind == "mesh":
            g = f"<mesh filename={quoteattr(self.mesh)}/>"
        else:
            raise ValueError(
                f"unknown geometry kind {self.kind!r}; choose one of: box, cylinder, sphere, mesh"
            )
        return f'<origin xyz="{_vec(self.xyz)}" rpy="{_vec(self.rpy)}"/><geometry>{g}</geometry>'


def segment(p0: Vec3 | np.ndarray, p1: Vec3 | np.ndarray, radius: float, **kw) -> Geom:
    """A cylinder from point ``p0`` to ``p1`` (link frame)."""
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    return Geom(
        "cylinder", (radius, float(np.linalg.norm(b - a))), tuple((a + b) / 2), rpy_z_along(b - a), **kw
    )


@dataclass
class Link:
    """A link: ``mass`` (kg) at ``com`` with a diagonal inertia (kg m^2) and its geometry."""

    name: str
    mass: float = 0.0
    com: Vec3 = (0.0, 0.0, 0.0)
    inertia: Vec3 = (0.0, 0.0, 0.0)
    geoms: list[Geom] = field(default_factory=list)

    def xml(self) -> str:
        out = [f"  <link name={quoteattr(self.name)}>"]
        if self.mass > 0:
            ixx, iyy, izz = self.inertia
            out.append(
                f'    <inertial><origin xyz="{_vec(self.com)}" rpy="0 0 0"/><mass value="{_fmt(self.mass)}"/>'
                f'<inertia ixx="{_fmt(ixx)}" ixy="0" ixz="0" iyy="{_fmt(iyy)}" iyz="0" izz="{_fmt(izz)}"/></inertial>'
            )
        for g in self.geoms:
            color = f'<material name="c{_vec(g.rgba).replace(" ", "_")}"><color rgba="{_vec(g.rgba)}"/></material>'
            out.append(f"    <visual>{g.xml()}{color}</visual>")
            if g.collision:
                out.append(f"    <collision>{g.xml()}</collision>")
        out.append("  </link>")
        return "\n".join(out)


@dataclass
class Joint:
    """A joint: ``kind`` revolute / continuous / prismatic / fixed; limits in rad (m), rad/s (m/s), N m (N).

    ``mimic`` = (leader joint, multiplier, offset): this joint follows ``multiplier * leader + offset``.
    """

    name: str
    kind: str
    parent: str
    child: str
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 1.0
    effort: float = 100.0
    mimic: tuple[str, float, float] | None = None

    def xml(self) -> str:
        out = [
            f"  <joint name={quoteattr(self.name)} type={quoteattr(self.kind)}>",
            f"    <parent link={quoteattr(self.parent)}/><child link={quoteattr(self.child)}/>",
            f'    <origin xyz="{_vec(self.xyz)}" rpy="{_vec(self.rpy)}"/>',
        ]
        if self.kind != "fixed":
            out.append(f'    <axis xyz="{_vec(self.axis)}"/>')
            out.append(
                f'    <limit lower="{_fmt(self.lower)}" upper="{_fmt(self.upper)}" '
                f'velocity="{_fmt(self.velocity)}" effort="{_fmt(self.effort)}"/>'
            )
        if self.mimic:
            leader, mult, off = self.mimic
            out.append(
                f'    <mimic joint={quoteattr(leader)} multiplier="{_fmt(mult)}" offset="{_fmt(off)}"/>'
            )
        out.append("  </joint>")
        return "\n".join(out)


def box_inertia(mass: float, size: Vec3) -> Vec3:
    x, y, z = size
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def cylinder_inertia(mass: float, radius: float, length: float) -> Vec3:
    """About the centre, axis along z."""
    ixx = mass * (3 * radius * radius + length * length) / 12
    return (ixx, ixx, mass * radius * radius / 2)


@dataclass
class UrdfRobot:
    """A robot under construction: links and joints in tree order (the first link is the root)."""

    name: str
    links: list[Link] = field(default_factory=list)
    joints: list[Joint] = field(default_factory=list)

    def link(
        self,
        name: str,
        mass: float = 0.0,
        com: Vec3 = (0, 0, 0),
        inertia: Vec3 | None = None,
        geoms: list[Geom] | None = None,
    ) -> Link:
        if any(lk.name == name for lk in self.links):
            raise ValueError(f"duplicate link {name!r}")
        if inertia is None:  # a small solid sphere of 5 cm radius: enough for a stable simulation
            inertia = (0.4 * mass * 0.05**2,) * 3
        lk = Link(name, mass, com, inertia, geoms or [])
        self.links.append(lk)
        return lk

    def joint(self, name: str, kind: str, parent: str, child: str, **kw) -> Joint:
        if any(j.name == name for j in self.joints):
            raise ValueError(f"duplicate joint {name!r}")
        j = Joint(name, kind, parent, child, **kw)
        self.joints.append(j)
        return j

    def fixed(
        self,
        parent: str,
        child: str,
        xyz: Vec3 = (0, 0, 0),
        rpy: Vec3 = (0, 0, 0),
        mass: float = 0.0,
        geoms: list[Geom] | None = None,
    ) -> Link:
        """A child link rigidly attached to ``parent`` (a frame such as a tool or camera)."""
        lk = self.link(child, mass=mass, geoms=geoms)
        self.joint(f"{parent}__{child}", "fixed", parent, child, xyz=xyz, rpy=rpy)
        return lk

    def moving_joints(self) -> list[Joint]:
        return [j for j in self.joints if j.kind != "fixed"]

    def set_limits(self, name: str, lower: float, upper: float, velocity: float) -> None:
        """Replace joint ``name``'s position (rad / m) and velocity (rad/s, m/s) limits."""
        (j,) = [j for j in self.joints if j.name == name]
        j.lower, j.upper, j.velocity = lower, upper, velocity

    def to_xml(self, mujoco_extension: bool = True) -> str:
        """URDF text. ``mujoco_extension`` adds MuJoCo's ``<mujoco><compiler .../></mujoco>`` block
        (keep fixed links as bodies, keep visuals); other URDF readers ignore it."""
        out = ['<?xml version="1.0"?>', f"<robot name={quoteattr(self.name)}>"]
        if mujoco_extension:
            out.append(
                '  <mujoco><compiler fusestatic="false" discardvisual="false" balanceinertia="true"/></mujoco>'
            )
        out.extend(lk.xml() for lk in self.links)
        out.extend(j.xml() for j in self.joints)
        out.append("</robot>")
        return "\n".join(out) + "\n"


def model_cache_dir() -> Path:
    """Where generated model files go: ``$XRTK_MODEL_CACHE``, else ``$XDG_CACHE_HOME/xrtk/models``."""
    env = os.environ.get("XRTK_MODEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "xrtk" / "models"


def materialize(name: str, text: str, suffix: str = ".urdf") -> Path:
    """Write ``text`` to a content-addressed file in the model cache (or the temp dir) and return its path.

    Files are written atomically, so concurrent processes never read a half-written model.
    """
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    for base in (model_cache_dir(), Path(tempfile.gettempdir()) / "xrtk-models"):
        path = base / f"{name}-{digest}{suffix}"
        try:
            if path.is_file() and path.read_text(encoding="utf-8") == text:
                return path
            base.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=base, suffix=".tmp")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, path)
            return path
        except OSError:
            continue
    raise OSError(f"cannot write the generated model {name}{suffix} to {model_cache_dir()} or the temp dir")


def merge_urdf(name: str, parts: list[tuple[str, str]]) -> str:
    """One URDF of several robots built in one robot frame: ``parts`` is (label, URDF text) each.

    The first part's root link is the root; another part's root is fixed to it at the identity (a
    root of the same name is that very frame and is not repeated). Raises ValueError naming the
    parts (by label) that share a link or joint name.
    """
    merged = ET.Element("robot", name=name)
    owner: dict[tuple[str, str], str] = {}  # (tag, name) -> label of the part that has it
    problems: list[str] = []
    root = ""
    for label, text in parts:
        robot = ET.fromstring(text)
        part_root = _root_link(robot)
        root = root or part_root
        for el in robot:
            key = (el.tag, el.get("name", ""))
            if el.tag == "link" and key[1] == root and part_root == root and key in owner:
                continue  # the shared robot frame
            if key in owner:
                if el.tag in ("link", "joint"):
                    problems.append(f"{el.tag} {key[1]!r} is in {owner[key]} and in {label}")
                continue  # a second <mujoco> compiler block, a repeated material
            owner[key] = label
            merged.append(el)
        if part_root != root:
            joint = ET.SubElement(merged, "joint", name=f"{root}__{part_root}", type="fixed")
            ET.SubElement(joint, "parent", link=root)
            ET.SubElement(joint, "child", link=part_root)
            ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
    if problems:
        raise ValueError("; ".join(problems))
    return '<?xml version="1.0"?>\n' + ET.tostring(merged, encoding="unicode") + "\n"


def prefixed_urdf(text: str, prefix: str, xyz: Vec3 = (0.0, 0.0, 0.0), rpy: Vec3 = (0.0, 0.0, 0.0)) -> str:
    """URDF ``text`` with ``prefix`` before every link and joint name (mimic leaders too), its root
    fixed at ``xyz`` / ``rpy`` under a new root link ``{prefix}mount``: two copies of one robot
    become parts :func:`merge_urdf` can join (e.g. two arms on one world link)."""
    robot = ET.fromstring(text)
    root = _root_link(robot)
    for el in robot:
        if el.tag not in ("link", "joint"):
            continue
        el.set("name", prefix + el.get("name", ""))
        refs = [el.find("parent"), el.find("child")] if el.tag == "joint" else []
        for ref in refs:
            ref.set("link", prefix + ref.get("link", ""))
        m = el.find("mimic")
        if m is not None:
            m.set("joint", prefix + m.get("joint", ""))
    ET.SubElement(robot, "link", name=f"{prefix}mount")
    mount = ET.SubElement(robot, "joint", name=f"{prefix}mount__{root}", type="fixed")
    ET.SubElement(mount, "parent", link=f"{prefix}mount")
    ET.SubElement(mount, "child", link=prefix + root)
    ET.SubElement(mount, "origin", xyz=_vec(xyz), rpy=_vec(rpy))
    return ET.tostring(robot, encoding="unicode")


def _root_link(robot: ET.Element) -> str:
    children = {c.get("link") for j in robot.iter("joint") for c in j.iter("child")}
    roots = [lk.get("name", "") for lk in robot.findall("link") if lk.get("name") not in children]
    if len(roots) != 1:
        raise ValueError(
            f"URDF {robot.get('name')!r} has {len(roots)} root links ({', '.join(roots)}), not one"
        )
    return roots[0]
