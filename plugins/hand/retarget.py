"""Hand retargeting: human keypoints -> robot hand joints, with the paper's objective

    min_q  1/N sum_i h( ||alpha v_i - f_i(q)|| ) + beta ||q - q_prev||^2    s.t.  q_lower <= q <= q_upper

(h: the smooth-L1 / Huber loss with ``huber_delta``). ``v_i`` are human vectors between keypoints
(``vector``), keypoint positions relative to the wrist (``position``), or DexPilot-style vectors
(wrist to each fingertip plus every fingertip pair; a pair the operator pinches closer than
``project_dist`` is pulled to ``eta`` apart with a high weight until it opens beyond ``escape_dist``).
``f_i(q)`` are the same vectors between robot links, in the robot hand's wrist frame.

:class:`RetargetSpec` is the one description both backends read: ``fast`` (Pinocchio Jacobians,
a few Gauss-Newton / IRLS steps each solving a box-constrained QP by a small active-set method)
and ``dex-retargeting`` (the paper's library: nlopt SLSQP with torch gradients; optional extra).
Mimic (coupled) joints are resolved from the URDF: only independent joints are variables and the
coupled ones are computed as ``multiplier * q_source + offset``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from xrtk.kinematics import (
    JointMap,
    frame_id,
    import_pinocchio,
    joint_ancestors,
    kinematic_urdf,
    mimic_joints,
)
from xrtk.plugins.hand.keypoints import FINGERS, TIP
from xrtk.plugins.inputs import finite

WRIST_LINK = "xrtk_wrist"


@dataclass
class RetargetSpec:
    """A retargeting problem. Links are robot URDF links; human indices are MANO keypoints (0..20)."""

    urdf: str
    joints: tuple[str, ...]  # the robot hand joints to solve (mimic joints among them are derived)
    wrist_frame: str  # robot link the human wrist corresponds to
    fingertips: tuple[str, ...]  # robot fingertip links, in finger order
    fingers: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
    wrist_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # human wrist in wrist_frame coordinates (m)
    target: str = "vector"  # vector | position | dexpilot
    origin_links: tuple[str, ...] = ()  # vector: explicit pairs (default: wrist -> each fingertip)
    task_links: tuple[str, ...] = ()
    human_origin: tuple[int, ...] = ()
    human_task: tuple[int, ...] = ()
    alpha: float = 1.0
    beta: float = 4e-3
    huber_delta: float = 0.02
    project_dist: float = 0.03
    escape_dist: float = 0.05
    eta: float = 1e-4
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.target not in ("vector", "position", "dexpilot"):
            raise ValueError(f"target {self.target!r}: choose one of: vector, position, dexpilot")
        if len(self.fingers) < len(self.fingertips):
            raise ValueError("fewer human fingers than robot fingertips")
        for f in self.fingers:
            if f not in FINGERS:
                raise ValueError(f"unknown finger {f!r}; choose one of: {', '.join(FINGERS)}")

    def pairs(self) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
        """(robot origin links, robot task links, human origin indices, human task indices)."""
        tips = list(self.fingertips)
        htips = [TIP[f] for f in self.fingers[: len(tips)]]
        if self.target == "position":
            return [WRIST_LINK] * len(tips), tips, np.zeros(len(tips), int), np.array(htips)
        if self.target == "vector" and self.origin_links:
            return (
                list(self.origin_links),
                list(self.task_links),
                np.array(self.human_origin, int),
                np.array(self.human_task, int),
            )
        if self.target == "vector":
            return [WRIST_LINK] * len(tips), tips, np.zeros(len(tips), int), np.array(htips)
        # dexpilot: fingertip pairs first, then wrist -> fingertips
        o, t, ho, ht = [], [], [], []
        n = len(tips)
        for i in range(n):
            for j in range(i + 1, n):
                o.append(tips[j])
                t.append(tips[i])
                ho.append(htips[j])
                ht.append(htips[i])
        for i in range(n):
            o.append(WRIST_LINK)
            t.append(tips[i])
            ho.append(0)
            ht.append(htips[i])
        return o, t, np.array(ho), np.array(ht)

    def human_vectors(self, keypoints: np.ndarray) -> np.ndarray:
        """(N, 3) human target vectors (before alpha) from (21, 3) keypoints in the hand frame."""
        _, _, ho, ht = self.pairs()
        return keypoints[ht] - keypoints[ho]


def urdf_with_wrist(spec: RetargetSpec) -> str:
    """The hand URDF (geometry stripped) with a fixed ``xrtk_wrist`` link at the human wrist."""
    root = ET.fromstring(kinematic_urdf(spec.urdf))
    ET.SubElement(root, "link", name=WRIST_LINK)
    j = ET.SubElement(root, "joint", name=WRIST_LINK + "_joint", type="fixed")
    ET.SubElement(j, "parent", link=spec.wrist_frame)
    ET.SubElement(j, "child", link=WRIST_LINK)
    ET.SubElement(j, "origin", xyz=" ".join(str(v) for v in spec.wrist_offset), rpy="0 0 0")
    return ET.tostring(root, encoding="unicode")


class HandModel:
    """Pinocchio model of the hand with the independent-joint parametrisation ``q = E z + c``.

    ``independent`` are the solved joints (the spec's joints minus mimic followers and joints above
    the wrist frame, plus the leaders of followers); ``joints`` maps them onto the model
    (:class:`xrtk.kinematics.JointMap`), ``E`` is its tangent map, ``lower`` / ``upper`` the
    limits of ``z`` (a follower's own limits restrict its leader)."""

    def __init__(self, spec: RetargetSpec):
        pin = self.pin = import_pinocchio()
        self.spec = spec
        text = urdf_with_wrist(spec)
        self.model = pin.buildModelFromXML(text)
        self.data = self.model.createData()
        self.mimic = {k: v for k, v in mimic_joints(text).items() if self.model.existJointName(k)}
        for name in spec.joints:
            if not self.model.existJointName(name):
                raise KeyError(f"{Path(spec.urdf).name} has no joint {name!r}")
        self.wrist_id = frame_id(self.model, WRIST_LINK)
        # joints above the wrist frame (a robot wrist inside the hand model) cannot change
        # wrist-relative vectors: they are not retargeted
        above = set(joint_ancestors(self.model, self.wrist_id))
        self.above_wrist = [j for j in spec.joints if j in above]
        self.independent = [j for j in spec.joints if j not in self.mimic and j not in above]
        leaders = dict.fromkeys(m.leader for m in self.mimic.values())
        self.independent += [j for j in leaders if j not in self.independent]
        self.joints = JointMap.build(self.model, self.independent, self.mimic)
        if not self.joints.mapped.all():
            bad = [j for j, ok in zip(self.independent, self.joints.mapped) if not ok]
            raise KeyError(
                f"{Path(spec.urdf).name}: {', '.join(bad)} are not 1-DoF joints (revolute, prismatic)"
            )
        self.E = self.joints.tangent(self.model.nv)
        self.lower, self.upper = self._limits()
        self.q = pin.neutral(self.model)
        self._vector_rows(spec)
        self._q_of: dict[tuple[str, ...], np.ndarray] = {}

    def _limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Limits of ``z``: the model's (+-pi where it has none), narrowed so that every follower
        stays within its own: l_f <= multiplier z + offset <= u_f."""
        lo_q, hi_q = self.model.lowerPositionLimit, self.model.upperPositionLimit
        jm = self.joints
        lo, hi = lo_q[jm.q_index].copy(), hi_q[jm.q_index].copy()
        lower = np.where(np.isfinite(lo), lo, -np.pi)
        upper = np.where(np.isfinite(hi), hi, np.pi)
        for fq, k, mul, off in zip(jm.follower_q, jm.leader, jm.multiplier, jm.offset):
            a, b = sorted(((lo_q[fq] - off) / mul, (hi_q[fq] - off) / mul))
            lower[k], upper[k] = max(lower[k], a), min(upper[k], b)
        return lower, upper

    def _vector_rows(self, spec: RetargetSpec) -> None:
        """The links of the target vectors, their frame ids, and the rows :meth:`vectors` fills."""
        o, t, _, _ = spec.pairs()
        where = Path(spec.urdf).name
        self.links = sorted(set(o) | set(t))
        self.link_ids = [frame_id(self.model, n, where) for n in self.links]
        moving = [n for n in self.links if n != WRIST_LINK]
        self.move_ids = [frame_id(self.model, n, where) for n in moving]
        row = {n: i for i, n in enumerate(moving)}
        row[WRIST_LINK] = len(moving)
        self._rf = self.pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self.cols = np.flatnonzero(np.abs(self.E).sum(axis=1) > 0)  # velocity columns of hand joints
        self.Ec = self.E[self.cols]
        self._identity_e = self.Ec.shape[0] == self.model.nv and np.array_equal(
            self.Ec, np.eye(self.model.nv)
        )
        self._jz = np.zeros((len(self.move_ids) + 1, 3, self.E.shape[1]))
        self.origin = np.array([row[n] for n in o])
        self.task = np.array([row[n] for n in t])
        self._wrist_origin_only = all(n == WRIST_LINK for n in o)
        self._pos = np.zeros((len(moving) + 1, 3))

    def full_q(self, z: np.ndarray) -> np.ndarray:
        """The model configuration for independent values ``z`` (followers included; in place)."""
        return self.joints.write(z, self.q)

    def joint_values(self, z: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        """Positions of ``names`` (independent or mimic joints) for independent values ``z``."""
        idx = self._q_of.get(names)
        if idx is None:
            idx = self._q_of[names] = JointMap.build(self.model, names).q_index
        return self.full_q(z)[idx]

    def vectors(self, z: np.ndarray, jacobians: bool = False):
        """Robot vectors f_i(q) (N, 3) in the wrist frame, and their Jacobians (N, 3, nz) if asked."""
        pin, m, d = self.pin, self.model, self.data
        q = self.full_q(z)
        if jacobians:
            pin.computeJointJacobians(m, d, q)  # also the joint placements
        else:
            pin.forwardKinematics(m, d, q)
        upd = pin.updateFramePlacement  # only the frames used (a hand model has dozens)
        w = upd(m, d, self.wrist_id)
        rw, pw = w.rotation, w.translation
        pos = self._pos
        # moving links; the last row stays the wrist itself: 0 in its own frame, Jacobian 0 (the wrist
        # frame is above every hand joint)
        pos[:-1] = (np.array([upd(m, d, i).translation for i in self.move_ids]) - pw) @ rw
        vec = pos[self.task] - pos[self.origin]
        if not jacobians:
            return vec, None
        rf = self._rf
        jl = np.array([pin.getFrameJacobian(m, d, fid, rf)[:3] for fid in self.move_ids])
        jz = self._jz
        jz[:-1] = rw.T @ (jl if self._identity_e else jl[:, :, self.cols] @ self.Ec)
        if self._wrist_origin_only:
            return vec, jz[self.task]
        return vec, jz[self.task] - jz[self.origin]


def _spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve H x = b for a symmetric positive definite H (LAPACK dposv: ~3x less overhead than
    numpy.linalg.solve on the 10-30 variable systems of a hand)."""
    _, x, info = _dposv(H, b)
    return x if info == 0 else np.linalg.solve(H, b)


def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    fixed: np.ndarray | None = None,
    iters: int = 30,
) -> tuple[np.ndarray, np.ndarray]:
    """min 1/2 x^T H x + g^T x s.t. lb <= x <= ub (H positive definite), by a primal active-set method.

    ``fixed`` is a guess of the variables at a bound (warm start: last tick's active set). Returns
    (x, the active set)."""
    n = len(g)
    if fixed is None or not fixed.any():
        x = _spd_solve(H, -g)
        low, high = x < lb, x > ub
        if not (low.any() or high.any()):
            return x, np.zeros(n, bool)
        fixed = low | high
        x = np.where(low, lb, np.where(high, ub, x))
    else:
        fixed = fixed.copy()
        x = np.where(fixed, np.where(-lb < ub, lb, ub), 0.0)  # a guessed variable sits on its nearer bound
    for _ in range(iters):
        free = ~fixed
        fi = np.flatnonzero(free)
        xf = x.copy()
        if len(fi):
            Hf = H[fi]
            xf[fi] = _spd_solve(Hf[:, fi], -(g[fi] + Hf[:, fixed] @ x[fixed]))
        viol = free & ((xf < lb - 1e-12) | (xf > ub + 1e-12))
        if viol.any():
            x = np.minimum(np.maximum(xf, lb), ub)
            fixed |= viol
            continue
        x = xf
        grad = H @ x + g  # multipliers of the bound constraints
        release = fixed & (((x <= lb) & (grad < 0)) | ((x >= ub) & (grad > 0)))
        if not release.any():
            return x, fixed
        fixed &= ~release
    return np.minimum(np.maximum(x, lb), ub), fixed


class FastRetargeter:
    """The ``fast`` backend: IRLS Gauss-Newton on the Huber objective, box QP per step, warm-started."""

    name = "fast"

    def __init__(self, spec: RetargetSpec, iterations: int = 1):
        self.spec = spec
        self.hand = HandModel(spec)
        self.iterations = iterations
        self.z = np.clip(np.zeros(len(self.hand.independent)), self.hand.lower, self.hand.upper)
        self.projected = None
        self._active: np.ndarray | None = None
        self._ones: np.ndarray | None = None

    def reset(self, z0: np.ndarray | None = None) -> None:
        """Forget the warm start; restart from independent joint values ``z0`` (default: zero)."""
        self._active = None
        z = np.zeros(len(self.hand.independent)) if z0 is None else z0
        self.z = np.clip(z, self.hand.lower, self.hand.upper)
        self.projected = None

    def state_finite(self) -> bool:
        return finite(self.z)

    def _targets(self, human: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.spec
        t = s.alpha * human
        if s.target != "dexpilot":
            if self._ones is None or len(self._ones) != len(t):
                self._ones = np.ones(len(t))
            return t, self._ones
        w = np.ones(len(t))
        if s.target == "dexpilot":
            n = len(s.fingertips)
            npair = n * (n - 1) // 2
            d = np.linalg.norm(human[:npair], axis=1)
            if self.projected is None:
                self.projected = np.zeros(npair, bool)
                # pinch candidates: the pairs with the thumb; finger-finger pairs stay plain vectors
                pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
                self._thumb_pair = np.array(
                    [s.fingers[i] == "thumb" or s.fingers[j] == "thumb" for i, j in pairs]
                )
            hit = np.where(d < s.project_dist, True, np.where(d > s.escape_dist, False, self.projected))
            self.projected = hit & self._thumb_pair
            unit = human[:npair] / np.maximum(d, 1e-9)[:, None]
            t[:npair] = np.where(self.projected[:, None], s.eta * unit, t[:npair])
            w[:npair] = np.where(self.projected, 200.0, 1.0)
            # the wrist -> fingertip vectors carry the mapping; the pair vectors shape it (pinches)
            w[npair:] = float(len(t))
        return t, w

    def retarget(self, human: np.ndarray) -> np.ndarray:
        """Independent joint values for human vectors ``human`` (N, 3) (see :meth:`RetargetSpec.human_vectors`)."""
        s, hand = self.spec, self.hand
        target, w = self._targets(human)
        z_prev = self.z
        z = z_prev
        n = len(target)
        for _ in range(self.iterations):
            f, J = hand.vectors(z, jacobians=True)
            r = f - target
            d = np.sqrt(np.einsum("ij,ij->i", r, r))
            # smooth-L1 IRLS weights (mean over the N vectors, as dex-retargeting's loss)
            iw = w * np.where(d < s.huber_delta, 1.0 / s.huber_delta, 1.0 / np.maximum(d, 1e-12)) / n
            Jr = J.reshape(-1, J.shape[2])
            Jw = Jr * np.repeat(iw, 3)[:, None]
            H = Jw.T @ Jr
            H.flat[:: len(z) + 1] += 2 * s.beta
            g = Jw.T @ r.reshape(-1) + 2 * s.beta * (z - z_prev)
            dz, self._active = box_qp(H, g, hand.lower - z, hand.upper - z, self._active)
            z = z + dz
        self.z = z
        return z

    def fingertip_error(self, keypoints: np.ndarray) -> np.ndarray:
        """Per-fingertip distance (m) between robot wrist->tip vectors and alpha * the human's."""
        return fingertip_error(self.hand, self.z, self.spec, keypoints)


def fingertip_error(hand: HandModel, z: np.ndarray, spec: RetargetSpec, keypoints: np.ndarray) -> np.ndarray:
    """||f_tip(q) - alpha * (human tip - human wrist)|| per fingertip, in metres (keypoints (21, 3))."""
    pin, m, d = hand.pin, hand.model, hand.data
    pin.framesForwardKinematics(m, d, hand.full_q(z))
    w = d.oMf[hand.wrist_id]
    out = []
    for link, finger in zip(spec.fingertips, spec.fingers):
        p = w.rotation.T @ (d.oMf[m.getFrameId(link)].translation - w.translation)
        out.append(np.linalg.norm(p - spec.alpha * (keypoints[TIP[finger]] - keypoints[0])))
    return np.array(out)


def _dex_config(spec: RetargetSpec, urdf_path: str, joints: list[str], low_pass_alpha: float) -> dict:
    """dex-retargeting's ``RetargetingConfig`` arguments for ``spec`` (the hand with its wrist link at
    ``urdf_path``, solving ``joints``)."""
    o, t, ho, ht = spec.pairs()
    tips = list(spec.fingertips)
    cfg = {
        "type": spec.target,
        "urdf_path": urdf_path,
        "target_joint_names": joints,
        "scaling_factor": spec.alpha,
        "normal_delta": spec.beta,
        "huber_delta": spec.huber_delta,
        "low_pass_alpha": low_pass_alpha,
    }
    if spec.target == "vector":
        cfg.update(
            target_origin_link_names=o,
            target_task_link_names=t,
            target_link_human_indices=np.array([ho, ht]),
        )
    elif spec.target == "position":
        cfg.update(target_link_names=tips, target_link_human_indices=np.array(ht))
    else:
        cfg.update(
            wrist_link_name=WRIST_LINK,
            finger_tip_link_names=tips,
            project_dist=spec.project_dist,
            escape_dist=spec.escape_dist,
        )
    return cfg


class DexRetargeter:
    """The ``dex-retargeting`` backend on the same spec (needs ``pip install xrtk[dex]``)."""

    name = "dex-retargeting"

    def __init__(self, spec: RetargetSpec, low_pass_alpha: float = -1.0):
        import tempfile
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from dex_retargeting.retargeting_config import RetargetingConfig
        except ImportError as exc:  # pragma: no cover - depends on the optional extra
            raise ImportError(
                "backend dex-retargeting needs the optional extra: pip install 'xrtk[dex]'"
            ) from exc
        self.spec = spec
        self.hand = HandModel(spec)
        self._tmp = tempfile.TemporaryDirectory(prefix="xrtk-dex-")
        path = Path(self._tmp.name) / "hand.urdf"
        path.write_text(urdf_with_wrist(spec))
        joints = list(self.hand.independent)
        cfg = _dex_config(spec, str(path), joints, low_pass_alpha)
        saved = tempfile.tempdir
        try:
            # build() leaves a dex_retargeting-* folder in the temp dir: let it land in ours (removed on close)
            tempfile.tempdir = self._tmp.name
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.retargeting = RetargetingConfig(**cfg).build()
        finally:
            tempfile.tempdir = saved
        self._built_dir = None
        names = list(self.retargeting.joint_names)
        self.order = np.array([names.index(j) for j in joints])
        self.z = np.zeros(len(joints))
        # dex-retargeting's position targets live in the URDF root frame: wrist -> root, fixed
        pin = self.hand.pin
        pin.framesForwardKinematics(self.hand.model, self.hand.data, pin.neutral(self.hand.model))
        self.T_root_wrist = self.hand.data.oMf[self.hand.wrist_id].homogeneous.copy()
        self._dexpilot_pairs = None
        if spec.target == "dexpilot":
            self._dexpilot_pairs = self.retargeting.optimizer.target_link_human_indices

    def reset(self, z0: np.ndarray | None = None) -> None:
        """Restart dex-retargeting's warm start from independent joint values ``z0`` (default: its own)."""
        self.retargeting.reset()
        if z0 is not None:
            full = np.zeros(len(self.retargeting.joint_names))
            full[self.order] = np.clip(z0, self.hand.lower, self.hand.upper)
            self.retargeting.set_qpos(full)
        self.z = np.asarray(self.retargeting.last_qpos, dtype=float).copy()

    def state_finite(self) -> bool:
        return finite(self.z) and finite(np.asarray(self.retargeting.last_qpos))

    def retarget(self, human: np.ndarray, keypoints: np.ndarray | None = None) -> np.ndarray:
        s = self.spec
        if s.target == "position":
            r = self.T_root_wrist
            ref = (s.alpha * human) @ r[:3, :3].T + r[:3, 3]
        elif s.target == "dexpilot":
            # dex-retargeting builds its own DexPilot vectors from MANO keypoints
            assert keypoints is not None, "dexpilot needs the 21 keypoints"
            o, t = self._dexpilot_pairs
            ref = keypoints[t] - keypoints[o]
        else:
            ref = human
        q = self.retargeting.retarget(np.asarray(ref, dtype=float))
        names = list(self.retargeting.optimizer.robot.dof_joint_names)
        self.z = np.array([q[names.index(j)] for j in self.hand.independent])
        return self.z

    def fingertip_error(self, keypoints: np.ndarray) -> np.ndarray:
        return fingertip_error(self.hand, self.z, self.spec, keypoints)

    def close(self) -> None:
        self._tmp.cleanup()


def infer_hand_layout(
    urdf: str,
    wrist_frame: str,
    fingertips: tuple[str, ...],
    side: str = "right",
    wrist_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[tuple[str, ...], np.ndarray]:
    """Guess (human finger of each fingertip, OpenXR-hand-local -> wrist-frame rotation) from the robot
    hand's geometry at its zero configuration: the thumb is the tip farthest from the other tips'
    centroid, the other fingers are ordered by distance from the thumb (index nearest); the fingers
    point from the wrist to the non-thumb tips, the thumb side is from the last finger to the index."""
    spec = RetargetSpec(
        urdf,
        (),
        wrist_frame,
        fingertips,
        ("thumb", "index", "middle", "ring", "little"),
        wrist_offset,
        "position",
    )
    hand = HandModel(spec)
    pin, m, d = hand.pin, hand.model, hand.data
    pin.framesForwardKinematics(m, d, pin.neutral(m))
    w = d.oMf[hand.wrist_id]
    tips = np.array([w.rotation.T @ (d.oMf[m.getFrameId(t)].translation - w.translation) for t in fingertips])
    n = len(tips)
    spread = [np.linalg.norm(tips[i] - np.delete(tips, i, axis=0).mean(axis=0)) for i in range(n)]
    thumb = int(np.argmax(spread))
    others = sorted((i for i in range(n) if i != thumb), key=lambda i: np.linalg.norm(tips[i] - tips[thumb]))
    fingers = [""] * n
    fingers[thumb] = "thumb"
    for name, i in zip(("index", "middle", "ring", "little"), others):
        fingers[i] = name
    f = tips[others].mean(axis=0)
    f /= np.linalg.norm(f)
    s = tips[others[0]] - tips[others[-1]] if len(others) > 1 else tips[thumb] - tips[others[0]]
    s = s - (s @ f) * f
    s /= np.linalg.norm(s)
    if side == "left":
        back = np.cross(s, f)
        r = np.column_stack([s, back, -f])
    else:
        back = np.cross(f, s)
        r = np.column_stack([-s, back, -f])
    return tuple(fingers), r
