"""A robot as its URDF visuals in a viser scene, posed at a joint vector.

:func:`link_visuals` reads a URDF's ``<visual>`` elements (boxes, cylinders, spheres, mesh files
trimesh can load, each with its ``<origin>``, ``scale`` and colour, named materials included) into
one :class:`LinkVisual` per visual, the origin baked into the vertices; parsed once per file version.
:class:`Robot3D` adds them under one scene node (one child node per link, meshes below it) and
moves the link nodes to the placements :class:`xrtk.kinematics.KinematicModel` computes for a joint
vector, so the picture agrees with the IK and the safety layer (mimic followers included).
``Robot3D.ghost`` is a second, translucent copy (an action beside the measured state).

Built here rather than on ``viser.extras.ViserUrdf``: that needs yourdfpy (an extra dependency
with its own kinematics over its own joint order, unaware of :class:`~xrtk.types.RobotDescription`'s
mimic joints); xrtk already has one kinematic model and trimesh comes with viser.
"""

from __future__ import annotations

import functools
import logging
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from xrtk.kinematics import KinematicModel
from xrtk.types import RobotDescription, matrix_to_quat

log = logging.getLogger(__name__)

#: a visual without a colour
DEFAULT_RGBA = (0.62, 0.64, 0.68, 1.0)
#: the ghost copy's colour and opacity
GHOST_RGB = (90, 170, 255)
GHOST_OPACITY = 0.35


@dataclass(frozen=True)
class LinkVisual:
    """One ``<visual>`` of link ``link``: its mesh in the link frame (origin and scale applied), RGBA 0..1."""

    link: str
    mesh: trimesh.Trimesh
    rgba: tuple[float, float, float, float]


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split()) if text and text.split() else default


def _origin(el: ET.Element) -> np.ndarray:
    o = el.find("origin")
    if o is None:
        return np.eye(4)
    t = trimesh.transformations.euler_matrix(*_floats(o.get("rpy"), (0.0, 0.0, 0.0)), axes="sxyz")
    t[:3, 3] = _floats(o.get("xyz"), (0.0, 0.0, 0.0))
    return t


def _rgba(
    material: ET.Element | None, named: dict[str, tuple[float, ...]]
) -> tuple[float, float, float, float]:
    if material is None:
        return DEFAULT_RGBA
    color = material.find("color")
    rgba = _floats(color.get("rgba"), ()) if color is not None else named.get(material.get("name", ""), ())
    return (rgba[0], rgba[1], rgba[2], rgba[3]) if len(rgba) == 4 else DEFAULT_RGBA


def _geometry(geometry: ET.Element, base: Path) -> trimesh.Trimesh | None:
    """The mesh of one ``<geometry>`` (None, with a warning, when it cannot be drawn)."""
    shape = geometry[0] if len(geometry) else None
    if shape is None:
        return None
    if shape.tag == "box":
        return trimesh.creation.box(extents=_floats(shape.get("size"), (0.0, 0.0, 0.0)))
    if shape.tag == "cylinder":
        radius, length = float(shape.get("radius", 0)), float(shape.get("length", 0))
        return trimesh.creation.cylinder(radius=radius, height=length, sections=24)
    if shape.tag == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=float(shape.get("radius", 0)))
    if shape.tag == "mesh":
        return _mesh_file(shape, base)
    log.warning("robot3d: a <%s> visual is not drawn (box, cylinder, sphere and mesh are)", shape.tag)
    return None


def _mesh_file(shape: ET.Element, base: Path) -> trimesh.Trimesh | None:
    name = shape.get("filename", "")
    path = Path(name.removeprefix("file://"))
    if name.startswith("package://") or not (path if path.is_absolute() else base / path).is_file():
        log.warning("robot3d: mesh %s not found; that visual is not drawn", name)
        return None
    try:
        mesh = trimesh.load(path if path.is_absolute() else base / path, force="mesh")
    except Exception as exc:  # noqa: BLE001 - one unreadable mesh costs its visual, not the console
        log.warning("robot3d: cannot read mesh %s (%s); that visual is not drawn", name, exc)
        return None
    mesh.apply_scale(_floats(shape.get("scale"), (1.0, 1.0, 1.0)))
    return mesh


def link_visuals(urdf: str | Path) -> tuple[LinkVisual, ...]:
    """Every drawable ``<visual>`` of the URDF at ``urdf``; cached until the file changes."""
    st = os.stat(urdf)
    return _visuals(str(urdf), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _visuals(path: str, _mtime_ns: int, _size: int) -> tuple[LinkVisual, ...]:
    root = ET.fromstring(Path(path).read_text(encoding="utf-8"))
    named = {
        m.get("name", ""): _floats(c.get("rgba"), ())
        for m in root.findall("material")
        if (c := m.find("color")) is not None
    }
    out = []
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            geometry = visual.find("geometry")
            mesh = _geometry(geometry, Path(path).parent) if geometry is not None else None
            if mesh is None:
                continue
            mesh.apply_transform(_origin(visual))
            out.append(LinkVisual(link.get("name", ""), mesh, _rgba(visual.find("material"), named)))
    return tuple(out)


def _rgb255(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return (int(rgba[0] * 255), int(rgba[1] * 255), int(rgba[2] * 255))


class Robot3D:
    """The robot of ``description`` in the scene of ``target`` (a ``viser.ViserServer`` or a
    ``viser.ClientHandle``: its ``scene`` and ``atomic()``), under the node ``name``.

    ``color`` / ``opacity`` replace every visual's own (a ghost). :meth:`show` poses it at a joint
    vector over ``description.joint_names``; call it from one thread at a time. ``visible`` hides it.
    """

    def __init__(
        self,
        target: Any,
        description: RobotDescription,
        name: str = "/robot",
        color: tuple[int, int, int] | None = None,
        opacity: float | None = None,
    ):
        self.target = target
        self.name = name
        self.model = KinematicModel.of(description)
        visuals = link_visuals(self.model.urdf)
        links = sorted({v.link for v in visuals})
        self.frame_ids = self.model.frame_ids(links)
        self.root = target.scene.add_frame(name, show_axes=False)
        self.links = [target.scene.add_frame(f"{name}/{link}", show_axes=False) for link in links]
        for i, v in enumerate(visuals):
            target.scene.add_mesh_simple(
                f"{name}/{v.link}/visual{i}",
                np.asarray(v.mesh.vertices, np.float32),
                np.asarray(v.mesh.faces, np.uint32),
                color=color or _rgb255(v.rgba),
                opacity=opacity if opacity is not None else (v.rgba[3] if v.rgba[3] < 1 else None),
                cast_shadow=False,  # shadows double the page's rendering work (software WebGL)
                receive_shadow=False,
            )
        self._last: np.ndarray | None = None

    @classmethod
    def ghost(cls, target: Any, description: RobotDescription, name: str = "/ghost") -> Robot3D:
        """A translucent copy (a commanded action beside the measured robot)."""
        return cls(target, description, name, color=GHOST_RGB, opacity=GHOST_OPACITY)

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = value

    def show(self, position: np.ndarray) -> bool:
        """Pose the robot at joint vector ``position``; False (nothing sent) when it is the last one
        shown or not finite (a NaN "no target" joint)."""
        position = np.asarray(position, float)
        if not np.all(np.isfinite(position)) or (
            self._last is not None and np.array_equal(position, self._last)
        ):
            return False
        self._last = position.copy()
        self.model.set_configuration(position)
        with self.target.atomic():
            for handle, fid in zip(self.links, self.frame_ids):
                t = self.model.frame(fid)
                handle.position = t[:3, 3]
                handle.wxyz = wxyz(t[:3, :3])
        return True

    def remove(self) -> None:
        self.root.remove()


def wxyz(rotation: np.ndarray) -> np.ndarray:
    """viser's (w, x, y, z) quaternion of a 3x3 rotation."""
    q = matrix_to_quat(rotation)
    return np.array([q[3], q[0], q[1], q[2]])
