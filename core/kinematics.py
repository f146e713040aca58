"""Kinematics of robot models (Pinocchio): the one module the safety layer, the arm IK, the hand
retargeter and the kinematic backend share.

* :func:`import_pinocchio`: ``import pinocchio`` without its import-time DeprecationWarning.
* :func:`kinematic_urdf` / :func:`build_model`: a URDF without its ``<visual>`` and ``<collision>``
  elements (they name meshes by ``package://`` paths that do not resolve outside ROS, and
  kinematics never needs geometry), cached per file version, and the fixed-base model of it.
* :func:`mimic_joints`: the URDF's ``<mimic>`` tags as :class:`~xrtk.types.MimicJoint` records.
* :class:`JointMap`: an external joint vector (a robot description's ``joint_names`` order, or any
  list of joints) <-> the model's configuration ``q``. Only 1-DoF joints map (revolute,
  prismatic; a continuous joint has two coordinates and does not). Model joints outside the vector
  stay where they are (neutral), except mimic followers, which always follow their leader:
  ``q_follower = multiplier * q_leader + offset``.
* :class:`KinematicModel`: a model, its data and a joint map: frame placements for a joint vector.
* :func:`frame_id`, :func:`joint_ancestors` (the joints above a frame), :func:`pose_error`,
  :func:`index_or_slice`.

Units: metres, radians.
"""

from __future__ import annotations

import functools
import math
import os
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.types import MimicJoint, RobotDescription


def import_pinocchio() -> Any:
    """``import pinocchio`` without its import-time hppfcl DeprecationWarning ("use coal"); warnings
    are errors in the tests."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import pinocchio

    return pinocchio


# -- URDF text ---------------------------------------------------------------------------------
_GEOMETRY = re.compile(r"<(visual|collision)\b.*?</\1>|<(visual|collision)\b[^>]*/>", re.DOTALL)


def strip_geometry(urdf_text: str) -> str:
    """URDF text without ``<visual>`` and ``<collision>`` elements (kinematics and inertias only)."""
    return _GEOMETRY.sub("", urdf_text)


def kinematic_urdf(path: str | Path) -> str:
    """The URDF at ``path`` without geometry; cached until the file changes (its mtime or size)."""
    st = os.stat(path)
    return _stripped(str(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=32)
def _stripped(path: str, _mtime_ns: int, _size: int) -> str:
    return strip_geometry(Path(path).read_text(encoding="utf-8"))


def build_model(urdf: str | Path) -> Any:
    """A fixed-base Pinocchio model of the URDF at ``urdf`` (geometry ignored)."""
    return import_pinocchio().buildModelFromXML(kinematic_urdf(urdf))


def mimic_joints(urdf_text: str) -> dict[str, MimicJoint]:
    """``{follower: MimicJoint}`` from a URDF's ``<mimic>`` tags.

    A leader name the URDF does not have is retried with the follower's own prefix (some URDFs
    drop it: ``index_q1`` for ``Right_index_q1``)."""
    root = ET.fromstring(urdf_text)
    names = {j.get("name", "") for j in root.iter("joint")}
    out = {}
    for j in root.iter("joint"):
        m = j.find("mimic")
        if m is None:
            continue
        name, leader = j.get("name", ""), m.get("joint", "").strip()
        if leader not in names:
            found = [n for n in names if n.endswith(leader) and name.startswith(n[: len(n) - len(leader)])]
            leader = found[0] if len(found) == 1 else leader
        out[name] = MimicJoint(leader, float(m.get("multiplier", "1")), float(m.get("offset", "0")))
    return out


# -- model queries -----------------------------------------------------------------------------
def frame_id(model: Any, frame: str, where: str = "the model") -> int:
    """Pinocchio frame id of ``frame``; KeyError naming the frames ``where`` (a URDF name) has."""
    if not model.existFrame(frame):
        names = ", ".join(f.name for f in model.frames)
        raise KeyError(f"{where} has no frame {frame!r}; it has: {names}")
    return int(model.getFrameId(frame))


def joint_ancestors(model: Any, frame: int) -> list[str]:
    """Names of the joints between the root and frame id ``frame``, the nearest first."""
    out = []
    j = model.frames[frame].parentJoint
    while j > 0:
        out.append(str(model.names[j]))
        j = model.parents[j]
    return out


def _dof(model: Any, joint: str) -> tuple[int, int]:
    """(q index, v index) of a 1-DoF joint of ``model``; (-1, -1) for any other or a missing one."""
    if not model.existJointName(joint):
        return -1, -1
    j = model.joints[model.getJointId(joint)]
    return (int(j.idx_q), int(j.idx_v)) if j.nq == 1 else (-1, -1)


def pose_error(target: np.ndarray, current: np.ndarray) -> tuple[float, float]:
    """(position error m, orientation error rad) between two 4x4 transforms (NaN when one is not
    finite). Plain float arithmetic: it runs every tick for every arm. The angle of R_t R_c^T comes
    from its trace, the sum of the element-wise products of the two rotations."""
    t = target.ravel().tolist()
    c = current.ravel().tolist()
    dp = math.hypot(t[3] - c[3], t[7] - c[7], t[11] - c[11])
    trace = (
        t[0] * c[0] + t[1] * c[1] + t[2] * c[2] + t[4] * c[4] + t[5] * c[5] + t[6] * c[6]
        + t[8] * c[8] + t[9] * c[9] + t[10] * c[10]
    )  # fmt: skip
    cos = (trace - 1.0) / 2.0
    return dp, math.acos(min(max(cos, -1.0), 1.0))  # NaN stays NaN


def index_or_slice(idx: np.ndarray) -> np.ndarray | slice:
    """The joint indices ``idx`` as a slice when they are contiguous and ascending (indexing with it
    is a view, no copy: for the per-tick paths), else as they are."""
    idx = np.asarray(idx, dtype=np.intp)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


# -- joint vectors -----------------------------------------------------------------------------
def _ints(values: Sequence[int]) -> np.ndarray:
    return np.array(values, dtype=np.intp)


@dataclass(frozen=True, eq=False)
class JointMap:
    """Joint vector over ``names`` <-> configuration ``q`` of one Pinocchio model.

    ``q_index[i]`` / ``v_index[i]`` are the configuration / velocity index of ``names[i]`` (-1: the
    model has no such 1-DoF joint; ``mapped`` marks the others). The ``followers`` (mimic joints of
    the model) are written after the vector from their leader's configuration value: index arrays
    ``follower_q`` / ``follower_v`` and ``leader_q`` into the model, ``leader`` into ``names`` (-1:
    the vector does not hold the leader), with their ``multiplier`` and ``offset``.
    """

    names: tuple[str, ...]
    q_index: np.ndarray
    v_index: np.ndarray
    followers: tuple[str, ...] = ()
    follower_q: np.ndarray = field(default_factory=lambda: _ints([]))
    follower_v: np.ndarray = field(default_factory=lambda: _ints([]))
    leader_q: np.ndarray = field(default_factory=lambda: _ints([]))
    leader: np.ndarray = field(default_factory=lambda: _ints([]))
    multiplier: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mapped: np.ndarray = field(init=False)
    _src: np.ndarray | None = field(init=False, repr=False)  # None: every joint is mapped
    _dst: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mapped = self.q_index >= 0
        object.__setattr__(self, "mapped", mapped)
        object.__setattr__(self, "_src", None if mapped.all() else np.flatnonzero(mapped))
        object.__setattr__(self, "_dst", self.q_index[mapped])

    @classmethod
    def build(
        cls, model: Any, names: Sequence[str], mimic: Mapping[str, MimicJoint] | None = None
    ) -> JointMap:
        """The map of ``names`` on ``model``. ``mimic`` followers the model lacks are left out; a
        follower whose leader the model lacks is a ValueError."""
        names = tuple(names)
        dofs = [_dof(model, n) for n in names]
        followers, fq, fv, lq, at, mult, off = [], [], [], [], [], [], []
        for follower, m in (mimic or {}).items():
            q, v = _dof(model, follower)
            if q < 0:
                continue
            leader_q, _ = _dof(model, m.leader)
            if leader_q < 0:
                raise ValueError(f"mimic joint {follower!r} follows {m.leader!r}, a joint the model has not")
            followers.append(follower)
            fq.append(q)
            fv.append(v)
            lq.append(leader_q)
            at.append(names.index(m.leader) if m.leader in names else -1)
            mult.append(m.multiplier)
            off.append(m.offset)
        return cls(
            names,
            _ints([q for q, _ in dofs]),
            _ints([v for _, v in dofs]),
            tuple(followers),
            _ints(fq),
            _ints(fv),
            _ints(lq),
            _ints(at),
            np.array(mult, float),
            np.array(off, float),
        )

    def write(self, position: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Put joint vector ``position`` (over ``names``) and the followers into ``q``; returns ``q``."""
        # integer indices, and none at all when every joint maps: this runs every tick
        q[self._dst] = position if self._src is None else position[self._src]
        if len(self.follower_q):
            q[self.follower_q] = self.multiplier * q[self.leader_q] + self.offset
        return q

    def tangent(self, nv: int) -> np.ndarray:
        """(nv, len(names)): the model velocity per unit velocity of each joint of the vector, the
        followers' share included (``v_model = E @ v_vector``)."""
        e = np.zeros((nv, len(self.names)))
        for i, v in enumerate(self.v_index):
            if v >= 0:
                e[v, i] = 1.0
        for v, at, mult in zip(self.follower_v, self.leader, self.multiplier):
            if at >= 0:
                e[v, at] += mult
        return e


# -- a robot's model over its joint vector -----------------------------------------------------
class KinematicModel:
    """Forward kinematics of the URDF at ``urdf`` over a joint vector over ``joint_names``.

    ``mimic`` gives the followers (None: the URDF's own ``<mimic>`` tags); :meth:`of` builds the
    model of a robot description (its ``mimic``). ``joints`` is the :class:`JointMap`, ``q`` the
    model configuration last written.
    """

    def __init__(
        self, urdf: str | Path, joint_names: Sequence[str], mimic: Mapping[str, MimicJoint] | None = None
    ):
        self.pin = import_pinocchio()
        self.urdf = str(urdf)
        self.model = build_model(self.urdf)
        self.data = self.model.createData()
        if mimic is None:
            mimic = mimic_joints(kinematic_urdf(self.urdf))
        self.joints = JointMap.build(self.model, joint_names, mimic)
        self.q = self.pin.neutral(self.model)

    @classmethod
    def of(cls, description: RobotDescription) -> KinematicModel:
        """The model of a robot over its ``joint_names``, its mimic joints following their leaders."""
        if not description.urdf:
            raise ValueError(f"robot {description.name!r} has no URDF: forward kinematics needs one")
        return cls(description.urdf, description.joint_names, description.mimic)

    def frame_id(self, frame: str) -> int:
        return frame_id(self.model, frame, Path(self.urdf).name)

    def frame_ids(self, frames: Sequence[str]) -> list[int]:
        return [self.frame_id(f) for f in frames]

    def configuration(self, position: np.ndarray) -> np.ndarray:
        """The model configuration ``q`` for joint vector ``position`` (written in place)."""
        return self.joints.write(position, self.q)

    def set_configuration(self, position: np.ndarray) -> None:
        """Take joint vector ``position`` and compute the joint placements."""
        self.pin.forwardKinematics(self.model, self.data, self.configuration(position))

    def frame(self, fid: int) -> np.ndarray:
        """4x4 world transform of frame id ``fid`` (after :meth:`set_configuration`)."""
        return self.pin.updateFramePlacement(self.model, self.data, fid).homogeneous

    def positions(self, position: np.ndarray, frames: Sequence[int]) -> np.ndarray:
        """(len(frames), 3) world positions of frame ids ``frames`` at joint vector ``position``."""
        self.set_configuration(position)
        out = np.empty((len(frames), 3))
        for k, fid in enumerate(frames):
            out[k] = self.pin.updateFramePlacement(self.model, self.data, fid).translation
        return out
