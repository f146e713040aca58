"""Tracking JSON (spec section 3) -> :class:`~xrtk.types.XRFrame`, with every bad-input case caught.

The headset sends ``{"functionName":"Tracking","value":"<tracking object as a string>"}``: the
envelope is decoded, then its string ``value`` (double encoding). Both decodes are typed
(msgspec Structs), so a section of the wrong shape is refused by the decoder itself; unknown keys
(e.g. the legacy ``Head.timeStampNs``/``handMode``) are ignored and missing ones take defaults
(the older controller schema has no ``axisClick``).

Numbers: every pose string of the packet (``x,y,z,qx,qy,qz,qw``) is parsed in one call, as a list
of 7-tuples, so a string with 6 or 8 numbers is refused rather than shifting its neighbours; the
velocity strings likewise as 6-tuples. The number forms the app writes (``15.0``, ``-7.012766E-05``,
``-0``) are plain JSON numbers. If the batch fails, each string is parsed on its own to find the
bad section, which alone is dropped.

Validation before anything leaves this module: no NaN/Inf (section dropped, ``nonfinite``), unit
quaternions within ``quat_tolerance`` (all-zero = ``untracked``, otherwise ``bad_quaternion``;
section dropped), 26 hand joints (and ``count`` agreeing), 24 body joints, motion ``len`` within
its joints (``joint_count``). A hand joint whose flags say its orientation is not valid may carry
a zero quaternion: it gets the identity and keeps its flags (marked invalid, not dropped). A hand
whose text is identical to the previous message is stale (``fresh=False``, ``updated_ns`` kept).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import msgspec
import numpy as np

from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.types import (
    BODY_JOINT_COUNT,
    HAND_JOINT_COUNT,
    HAND_ORIENTATION_VALID,
    BodyState,
    ControllerState,
    HandState,
    HeadState,
    Pose,
    TrackerState,
    XRFrame,
)

# ---- typed schema of the tracking object (field names = the app's keys) -------------------------


class _HandJoint(msgspec.Struct):
    p: str = ""
    s: float = 0.0
    r: float = 0.0


class _HandSide(msgspec.Struct):
    isActive: int = 0  # noqa: N815 - the app's key
    count: int = -1
    scale: float = 1.0
    HandJointLocations: list[_HandJoint] = []  # noqa: N815


class _Hand(msgspec.Struct):
    leftHand: _HandSide | None = None  # noqa: N815
    rightHand: _HandSide | None = None  # noqa: N815


class _ControllerSide(msgspec.Struct):
    axisX: float = 0.0  # noqa: N815
    axisY: float = 0.0  # noqa: N815
    axisClick: bool = False  # noqa: N815
    grip: float = 0.0
    trigger: float = 0.0
    primaryButton: bool = False  # noqa: N815
    secondaryButton: bool = False  # noqa: N815
    menuButton: bool = False  # noqa: N815
    pose: str = ""


class _Controller(msgspec.Struct):
    left: _ControllerSide | None = None
    right: _ControllerSide | None = None


class _Head(msgspec.Struct):
    pose: str = ""
    status: int = 0


class _BodyJoint(msgspec.Struct):
    p: str = ""
    t: int = 0
    va: str = ""
    wva: str = ""


class _Body(msgspec.Struct):
    joints: list[_BodyJoint] = []


class _MotionJoint(msgspec.Struct):
    p: str = ""
    va: str = ""
    wva: str = ""
    sn: str = ""


class _Motion(msgspec.Struct):
    joints: list[_MotionJoint] = []
    len: int = -1


class _AppState(msgspec.Struct):
    focus: bool = True


_HeadT, _ControllerT, _HandT, _BodyT, _MotionT = _Head, _Controller, _Hand, _Body, _Motion


class TrackingObject(msgspec.Struct):
    """The top-level tracking object (spec 3.2)."""

    predictTime: float = 0.0  # noqa: N815
    appState: _AppState | None = None  # noqa: N815
    Head: _HeadT | None = None  # noqa: N815
    Controller: _ControllerT | None = None  # noqa: N815
    Hand: _HandT | None = None  # noqa: N815
    Body: _BodyT | None = None  # noqa: N815
    Motion: _MotionT | None = None  # noqa: N815
    timeStampNs: int = 0  # noqa: N815
    Input: int = 1  # noqa: N815


class _Envelope(msgspec.Struct):
    functionName: str  # noqa: N815
    value: str


_ENVELOPE = msgspec.json.Decoder(_Envelope)
_TRACKING = msgspec.json.Decoder(TrackingObject)
_ANY = msgspec.json.Decoder()
_FLAT = msgspec.json.Decoder(list[float])

TIME_TEST = b"timeTest"


@dataclass(slots=True)
class Message:
    """One decoded 0x6D payload: ``kind`` is "tracking" (``frame`` set), "timeTest", "function"
    (``function``/``value`` set: another function message, e.g. GetCameraParam) or "bad"."""

    kind: str
    frame: XRFrame | None = None
    function: str = ""
    value: str = ""


_SENTINEL = 8191.0  # written after every string: a row of the wrong width misaligns the sentinels
_SEP = ",8191,"


def _floats(strings: list[str], width: int) -> np.ndarray | None:
    """Each string parsed as ``width`` numbers, as an (n, width) array view (None if any string is not).

    One JSON decode for the whole batch: the strings are joined with a sentinel number after each;
    a string with too many or too few numbers moves the sentinels off their column.
    """
    n = len(strings)
    if not n:
        return np.zeros((0, width))
    try:
        flat = _FLAT.decode("[" + _SEP.join(strings) + "," + _SEP[1:-1] + "]")
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    if len(flat) != n * (width + 1):
        return None
    a = np.frombuffer(bytearray(struct.pack(f"{len(flat)}d", *flat)), dtype=np.float64).reshape(n, width + 1)
    if not (a[:, width] == _SENTINEL).all():
        return None
    return a[:, :width]


def _parse_one(text: str, width: int) -> tuple[list[float] | None, str]:
    """Slow path: one string; returns (values, "") or (None, kind)."""
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        return None, "bad_number"
    if len(vals) != width:
        return None, "bad_number"
    if not all(math.isfinite(v) for v in vals):
        return None, "nonfinite"
    return vals, ""


class TrackingDecoder:
    """Decodes one headset's tracking messages (it keeps the previous hands to spot stale data).

    ``quat_tolerance`` is the allowed | |q| - 1 |; ``source`` is written into each frame.
    Bad input is counted in ``bad`` (a :class:`BadInput`, shared with the connection's parser).
    """

    def __init__(self, bad: BadInput | None = None, source: str = "pico", quat_tolerance: float = 0.02):
        self.bad = bad if bad is not None else BadInput()
        self.source = source
        self.quat_tolerance = float(quat_tolerance)
        self.seq = 0
        self._prev_hand_text: dict[str, str] = {}
        self._prev_hand_ns: dict[str, int] = {}
        self.functions: dict[str, int] = {}

    # -- payload level -------------------------------------------------------------------------
    def decode_payload(self, payload: bytes, recv_ns: int = 0) -> Message:
        """A 0x6D payload: the Tracking envelope, another function message or the bare ``timeTest``."""
        if payload == TIME_TEST:
            return Message("timeTest")
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            self.bad.add("utf8", str(exc))
            return Message("bad")
        try:
            env = _ENVELOPE.decode(text)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            return self._bad_envelope(text, exc)
        if env.functionName != "Tracking":
            self.functions[env.functionName] = self.functions.get(env.functionName, 0) + 1
            return Message("function", function=env.functionName, value=env.value)
        frame = self.decode_tracking(env.value, recv_ns)
        return Message("tracking", frame) if frame is not None else Message("bad")

    def _bad_envelope(self, text: str, exc: Exception) -> Message:
        try:
            obj = _ANY.decode(text)
        except msgspec.DecodeError:
            self.bad.add("json", f"payload is not JSON ({exc}): {text[:60]!r}")
            return Message("bad")
        if isinstance(obj, dict) and isinstance(obj.get("functionName"), str) and "value" in obj:
            self.bad.add("envelope", f"{obj['functionName']}: value is a {type(obj['value']).__name__}, not a string")
        else:
            self.bad.add("envelope", f"not a functionName/value envelope: {text[:60]!r}")
        return Message("bad")

    # -- tracking object -----------------------------------------------------------------------
    def decode_tracking(self, text: str | bytes, recv_ns: int = 0) -> XRFrame | None:
        """The inner tracking object (also one line of a headset Data Collection file)."""
        try:
            t = _TRACKING.decode(text)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            self.bad.add("json", f"tracking object: {exc}")
            return None
        return self.build(t, recv_ns)

    def build(self, t: TrackingObject, recv_ns: int = 0) -> XRFrame:
        bad = self.bad
        poses: list[str] = []  # pose strings, in section order
        vecs: list[str] = []  # velocity strings
        sections: list[tuple[str, int, int, int, int]] = []  # (name, pose start, pose rows, vec start, vec rows)

        head = t.Head
        if head is not None:
            sections.append(("head", len(poses), 1, 0, 0))
            poses.append(head.pose)
        ctrl = t.Controller
        cl = cr = None
        if ctrl is not None:
            cl, cr = ctrl.left, ctrl.right
            if cl is not None:
                sections.append(("left", len(poses), 1, 0, 0))
                poses.append(cl.pose)
            if cr is not None:
                sections.append(("right", len(poses), 1, 0, 0))
                poses.append(cr.pose)
        hands: dict[str, _HandSide] = {}
        hand_text: dict[str, str] = {}
        if t.Hand is not None:
            for side, hs in (("left", t.Hand.leftHand), ("right", t.Hand.rightHand)):
                if hs is None:
                    continue
                joints = hs.HandJointLocations
                if len(joints) != HAND_JOINT_COUNT or (hs.count >= 0 and hs.count != len(joints)):
                    bad.add("joint_count", f"{side} hand: {len(joints)} joints, count {hs.count}")
                    continue
                strs = [j.p for j in joints]
                hands[side] = hs
                hand_text[side] = "|".join(strs)
                sections.append((f"{side}_hand", len(poses), HAND_JOINT_COUNT, 0, 0))
                poses.extend(strs)
        body = t.Body
        if body is not None:
            joints_b = body.joints
            if len(joints_b) != BODY_JOINT_COUNT:
                bad.add("joint_count", f"body: {len(joints_b)} joints")
                body = None
            else:
                sections.append(("body", len(poses), BODY_JOINT_COUNT, len(vecs), 2 * BODY_JOINT_COUNT))
                for j in joints_b:
                    poses.append(j.p)
                    vecs.append(j.va)
                    vecs.append(j.wva)
        motion_joints: list[_MotionJoint] = []
        if t.Motion is not None:
            mj = t.Motion.joints
            n = t.Motion.len if t.Motion.len >= 0 else len(mj)
            if n > len(mj):
                bad.add("joint_count", f"motion: len {n} but {len(mj)} joints")
                n = len(mj)
            motion_joints = mj[:n]  # entries past len are stale (the array never shrinks)
            for i, j in enumerate(motion_joints):
                sections.append((f"tracker{i}", len(poses), 1, len(vecs), 2))
                poses.append(j.p)
                vecs.append(j.va)
                vecs.append(j.wva)

        # ---- numbers: one batch for poses, one for velocities; per-string fallback on failure
        P = _floats(poses, 7)
        V = _floats(vecs, 6)
        dropped: set[str] = set()
        for name, c in (("left", cl), ("right", cr)):
            if c is not None and not math.isfinite(c.axisX + c.axisY + c.grip + c.trigger):
                dropped.add(name)
                bad.add("nonfinite", f"{name} controller axis/grip/trigger")
        hand_sr: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for side, hs in hands.items():
            jl = hs.HandJointLocations
            sv = [j.s for j in jl]
            rv = [j.r for j in jl]
            if not (math.isfinite(sum(rv) + hs.scale) and 0.0 <= min(sv) and max(sv) < 65536.0):
                dropped.add(f"{side}_hand")
                bad.add("nonfinite", f"{side} hand flags/radius/scale out of range")
                sv = [0.0] * HAND_JOINT_COUNT
            hand_sr[side] = (np.array(sv).astype(np.int64), np.array(rv))
        if not math.isfinite(t.predictTime):
            bad.add("nonfinite", "predictTime")
            t.predictTime = 0.0
        if P is None or V is None:
            P, V = self._slow_numbers(poses, vecs, sections, dropped)
        # ---- validation: finite, unit quaternions
        if P.size and not np.isfinite(P).all() or V.size and not np.isfinite(V).all():
            for name, ps, pn, vs, vn in sections:
                if not (np.isfinite(P[ps:ps + pn]).all() and np.isfinite(V[vs:vs + vn]).all()):
                    dropped.add(name)
                    bad.add("nonfinite", name)
        if P.size:
            norms = np.sqrt(np.einsum("ij,ij->i", P[:, 3:], P[:, 3:]))
            off = np.abs(norms - 1.0) > self.quat_tolerance
            if off.any():
                self._check_quaternions(P, norms, off, sections, hand_sr, dropped)

        # ---- the frame
        frame = XRFrame(source=self.source, recv_ns=recv_ns, device_stamp_ns=t.timeStampNs,
                        predict_time_us=t.predictTime, input_mode=t.Input,
                        app_focus=t.appState.focus if t.appState is not None else True)
        self.seq += 1
        frame.seq = self.seq
        for name, ps, _pn, vs, _vn in sections:
            if name in dropped:
                continue
            if name == "head":
                assert head is not None
                frame.head = HeadState(Pose(P[ps, :3], P[ps, 3:]), head.status)
            elif name == "left" or name == "right":
                c = cl if name == "left" else cr
                assert c is not None
                state = ControllerState(Pose(P[ps, :3], P[ps, 3:]), np.array([c.axisX, c.axisY]), c.axisClick,
                                        c.grip, c.trigger, c.primaryButton, c.secondaryButton, c.menuButton)
                if name == "left":
                    frame.left = state
                else:
                    frame.right = state
            elif name.endswith("_hand"):
                side = name[:-5]
                hs = hands[side]
                text = hand_text[side]
                fresh = text != self._prev_hand_text.get(side)
                if fresh:
                    self._prev_hand_text[side] = text
                    self._prev_hand_ns[side] = recv_ns
                flags_i, radii = hand_sr[side]
                state_h = HandState(P[ps:ps + HAND_JOINT_COUNT], flags_i, radii, bool(hs.isActive), hs.scale, fresh,
                                    self._prev_hand_ns.get(side, recv_ns))
                if side == "left":
                    frame.left_hand = state_h
                else:
                    frame.right_hand = state_h
            elif name == "body":
                assert body is not None
                vb = V[vs:vs + 2 * BODY_JOINT_COUNT]
                lin, ang = vb[0::2], vb[1::2]  # va = linear velocity + acceleration, wva = angular
                frame.body = BodyState(P[ps:ps + BODY_JOINT_COUNT], lin[:, :3], lin[:, 3:], ang[:, :3], ang[:, 3:],
                                       np.array([j.t for j in body.joints], dtype=np.int64))
            else:  # trackerN: va = linear + angular velocity, wva = linear + angular acceleration
                j = motion_joints[int(name[7:])]
                frame.trackers[j.sn] = TrackerState(j.sn, Pose(P[ps, :3], P[ps, 3:]), V[vs], V[vs + 1])
        return frame

    def _slow_numbers(self, poses: list[str], vecs: list[str], sections: list, dropped: set[str]):
        """Parse string by string; sections with a bad string are dropped (their rows zero-filled)."""
        p_rows: list = []
        v_rows: list = []
        for name, ps, pn, vs, vn in sections:
            ok = True
            rows_p = []
            for s in poses[ps:ps + pn]:
                vals, kind = _parse_one(s, 7)
                if vals is None:
                    ok = False
                    self.bad.add(kind, f"{name}: {s[:80]!r}")
                    break
                rows_p.append(vals)
            rows_v = []
            if ok:
                for s in vecs[vs:vs + vn]:
                    vals, kind = _parse_one(s, 6)
                    if vals is None:
                        ok = False
                        self.bad.add(kind, f"{name}: {s[:80]!r}")
                        break
                    rows_v.append(vals)
            if not ok:
                dropped.add(name)
                rows_p = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)] * pn
                rows_v = [(0.0,) * 6] * vn
            p_rows.extend(rows_p)
            v_rows.extend(rows_v)
        return np.array(p_rows, dtype=float).reshape(-1, 7), np.array(v_rows, dtype=float).reshape(-1, 6)

    def _check_quaternions(self, P: np.ndarray, norms: np.ndarray, off: np.ndarray, sections: list,
                           hands: dict, dropped: set[str]) -> None:
        for name, ps, pn, _vs, _vn in sections:
            if name in dropped or not off[ps:ps + pn].any():
                continue
            if name.endswith("_hand"):
                flags = hands[name[:-5]][0]
                bad_rows = []
                for k in np.flatnonzero(off[ps:ps + pn]):
                    if norms[ps + k] < 1e-6 and not (int(flags[k]) & HAND_ORIENTATION_VALID):
                        P[ps + k, 3:] = (0.0, 0.0, 0.0, 1.0)  # untracked joint: identity, flags say invalid
                    else:
                        bad_rows.append(int(k))
                if not bad_rows:
                    continue
                zero = all(norms[ps + k] < 1e-6 for k in bad_rows)
            else:
                zero = bool((norms[ps:ps + pn][off[ps:ps + pn]] < 1e-6).all())
            dropped.add(name)
            if zero:
                self.bad.add("untracked", name)
            else:
                self.bad.add("bad_quaternion", f"{name}: |q| = {float(norms[ps:ps + pn][off[ps:ps + pn]][0]):.4f}")
