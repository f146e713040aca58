"""Robot models from the example-robot-data registry package (installed with xrtk; nothing downloads).

Its URDFs name meshes ``package://example-robot-data/robots/...``: :func:`load_urdf` rewrites them to
absolute paths (MuJoCo and every IK loader resolve those), can freeze joints (turn them ``fixed`` at
a given angle, e.g. a humanoid's legs), drop a floating base, add fixed frames (cameras, a wrist),
and adds MuJoCo's ``<mujoco><compiler/>`` block (keep fixed links as bodies, keep visuals).
"""

from __future__ import annotations

import copy
import functools
import importlib.metadata
import xml.etree.ElementTree as ET
from pathlib import Path

from xrtk.robots.models.urdf import _vec

PACKAGE_PREFIX = "package://example-robot-data/robots/"


@functools.lru_cache(maxsize=1)
def robots_dir() -> Path:
    """``<site-packages>/cmeel.prefix/share/example-robot-data/robots``."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise FileNotFoundError(
            "the example-robot-data package is not installed: pip install example-robot-data"
        ) from exc
    path = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not path.is_dir():
        raise FileNotFoundError(f"example-robot-data is installed but {path} does not exist")
    return path


def robot_data_urdf(relpath: str) -> str:
    """Absolute path of the URDF ``robots/<relpath>`` as shipped, e.g. ``ur_description/urdf/ur5_robot.urdf``
    (its meshes still named by ``package://``: kinematics ignores them, :func:`load_urdf` resolves them)."""
    path = robots_dir() / relpath
    if not path.is_file():
        raise FileNotFoundError(f"example-robot-data has no {relpath} (in {robots_dir()})")
    return str(path)


def load_urdf(
    relpath: str,
    freeze: dict[str, float] | None = None,
    frames: list[tuple[str, str, tuple, tuple]] | None = None,
    drop: tuple[str, ...] = (),
) -> str:
    """The URDF ``robots/<relpath>`` as text, made self-contained.

    ``freeze`` joint -> angle: the joint becomes ``fixed`` with its origin turned by that angle about
    its axis (0 keeps the origin). ``frames`` adds fixed links (name, parent, xyz, rpy). ``drop``
    removes joints with their child link (e.g. a floating base and its world link).
    """
    root = ET.fromstring(Path(robot_data_urdf(relpath)).read_text(encoding="utf-8"))
    for m in root.iter("mesh"):
        fn = m.get("filename", "")
        if fn.startswith(PACKAGE_PREFIX):
            m.set("filename", str(robots_dir() / fn[len(PACKAGE_PREFIX) :]))
    for j in list(root.findall("joint")):
        name = j.get("name")
        if name in drop:
            child = j.find("child").get("link")
            root.remove(j)
            for lk in root.findall("link"):
                if lk.get("name") == child:
                    root.remove(lk)
    for j in root.findall("joint"):
        name = j.get("name")
        if freeze and name in freeze:
            if abs(freeze[name]) > 1e-12:
                raise NotImplementedError("freezing at a non-zero angle is not needed by any scene yet")
            j.set("type", "fixed")
            for tag in ("limit", "axis", "dynamics", "mimic"):
                el = j.find(tag)
                if el is not None:
                    j.remove(el)
    for name, parent, xyz, rpy in frames or []:
        ET.SubElement(root, "link", name=name)
        jt = ET.SubElement(root, "joint", name=f"{parent}__{name}", type="fixed")
        ET.SubElement(jt, "origin", xyz=_vec(xyz), rpy=_vec(rpy))
        ET.SubElement(jt, "parent", link=parent)
        ET.SubElement(jt, "child", link=name)
    for old in root.findall("mujoco"):
        root.remove(old)
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", fusestatic="false", discardvisual="false", balanceinertia="true")
    root.insert(0, mj)
    return '<?xml version="1.0"?>\n' + ET.tostring(copy.deepcopy(root), encoding="unicode") + "\n"
