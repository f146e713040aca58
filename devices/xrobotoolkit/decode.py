"""Tracking JSON (spec section 3) -> :class:`~xrtk.types.XRFrame`, with every bad-input case caught.

Before any decoding, the payload's bracket nesting is bounded (``max_depth``, a byte scan:
``nesting``); the decoders' own recursion guards catch what the scan cannot see. The headset sends ``{"functionName":"Tracking","value":"<tracking object as a string>"}``: the
envelope is decoded (orjson, checked to be two strings), then its string ``value`` (double
encoding) with a typed msgspec decoder, so a section of the wrong shape is refused by the decoder
itself; unknown keys (e.g. the legacy ``Head.timeStampNs``/``handMode``) are ignored and missing
ones take defaults (the older controller schema has no ``axisClick``).

Numbers: every pose string (``x,y,z,qx,qy,qz,qw``) and velocity string (6 numbers) of the packet
is parsed in one JSON decode of a single array, with a sentinel number after each string, so a
string with too many or too few numbers moves the sentinels and the batch is refused rather than
shifting its neighbours. The number forms the app writes (``15.0``, ``-7.012766E-05``, ``-0``) are
plain JSON numbers; ``true``/``null``/strings/whitespace are refused. If the batch fails, each string
is parsed on its own to find the bad section, which alone is dropped; only the ASCII JSON number
grammar is taken there too (Python's ``float()`` would take non-ASCII digits: ``number``).

Validation before anything leaves this module: no NaN/Inf (section dropped, ``nonfinite``), unit
quaternions within ``quat_tolerance`` (all-zero = ``untracked``, otherwise ``bad_quaternion``;
section dropped), 26 hand joints (and ``count`` agreeing), 24 body joints, motion ``len`` within
its joints (``joint_count``). A hand joint whose flags say its orientation is not valid may carry
a zero quaternion: it gets the identity and keeps its flags (marked invalid, not dropped). A hand
whose text is identical to the previous message is stale (``fresh=False``, ``updated_ns`` kept); its
numbers are not parsed again (the previous hand's read-only poses are shared; only accepted hands are kept).
Integers must fit int64. Frames are built by :mod:`xrtk.xrframe` from views of the number
buffers, which are made read-only first: a published frame cannot be changed in place. Finally
every frame passes the plausibility limits (:mod:`xrtk.plausibility`: ranges, speed, timestamps),
counted in ``implausible``.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np

try:  # orjson parses the envelope and the number batches ~20 % faster than msgspec; optional
    import orjson as _orjson
except ImportError:  # pragma: no cover - msgspec alone is enough
    _orjson = None

from xrtk import xrframe
from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.plausibility import (
    AXIS_RANGE,
    GRIP_RANGE,
    INT64_MAX,
    INT64_MIN,
    PREDICT_US_MAX,
    KindCounter,
    PlausibilityChecker,
    PlausibilityLimits,
)
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.types import BODY_JOINT_COUNT, HAND_JOINT_COUNT, HAND_ORIENTATION_VALID, HandState, Pose, XRFrame

# ---- typed schema of the tracking object (field names = the app's keys) -------------------------

#: an integer that fits int64 (datasets store these as int64; msgspec alone takes any size)
Int64 = Annotated[int, msgspec.Meta(ge=INT64_MIN, le=INT64_MAX)]


class _HandJoint(msgspec.Struct, gc=False):
    p: str = ""
    s: float = 0.0
    r: float = 0.0


class _HandSide(msgspec.Struct, gc=False):
    isActive: Int64 = 0
    count: Int64 = -1
    scale: float = 1.0
    HandJointLocations: list[_HandJoint] = []


class _Hand(msgspec.Struct, gc=False):
    leftHand: _HandSide | None = None
    rightHand: _HandSide | None = None


class _ControllerSide(msgspec.Struct, gc=False):
    axisX: float = 0.0
    axisY: float = 0.0
    axisClick: bool = False
    grip: float = 0.0
    trigger: float = 0.0
    primaryButton: bool = False
    secondaryButton: bool = False
    menuButton: bool = False
    pose: str = ""


class _Controller(msgspec.Struct, gc=False):
    left: _ControllerSide | None = None
    right: _ControllerSide | None = None


class _Head(msgspec.Struct, gc=False):
    pose: str = ""
    status: Int64 = 0


class _BodyJoint(msgspec.Struct, gc=False):
    p: str = ""
    t: int = 0
    va: str = ""
    wva: str = ""


class _Body(msgspec.Struct, gc=False):
    joints: list[_BodyJoint] = []


class _MotionJoint(msgspec.Struct, gc=False):
    p: str = ""
    va: str = ""
    wva: str = ""
    sn: str = ""


class _Motion(msgspec.Struct, gc=False):
    joints: list[_MotionJoint] = []
    len: Int64 = -1


class _AppState(msgspec.Struct, gc=False):
    focus: bool = True


_HeadT, _ControllerT, _HandT, _BodyT, _MotionT = _Head, _Controller, _Hand, _Body, _Motion


class TrackingObject(msgspec.Struct, gc=False):
    """The top-level tracking object (spec 3.2)."""

    predictTime: float = 0.0
    appState: _AppState | None = None
    Head: _HeadT | None = None
    Controller: _ControllerT | None = None
    Hand: _HandT | None = None
    Body: _BodyT | None = None
    Motion: _MotionT | None = None
    timeStampNs: int = 0  # range checked by the plausibility checker ("timestamp")
    Input: Int64 = 1


class _Envelope(msgspec.Struct, gc=False):
    functionName: str
    value: str


_ENVELOPE = msgspec.json.Decoder(_Envelope)
_TRACKING = msgspec.json.Decoder(TrackingObject)
_ANY = msgspec.json.Decoder()
_FLAT = msgspec.json.Decoder(list[float])

TIME_TEST = b"timeTest"
_HEAD, _LEFT, _RIGHT, _HAND, _BODY, _TRACKER = range(6)


@dataclass(slots=True)
class Message:
    """One decoded 0x6D payload: ``kind`` is "tracking" (``frame`` set), "timeTest", "function"
    (``function``/``value`` set: another function message, e.g. GetCameraParam) or "bad"."""

    kind: str
    frame: XRFrame | None = None
    function: str = ""
    value: str = ""


if _orjson is not None:

    def _loads_floats(text: str) -> list:
        if "u" in text or "a" in text:  # true / false / null would pass orjson (and true packs as 1.0)
            raise ValueError("not a number")
        if " " in text or "\t" in text or "\n" in text or "\r" in text:  # JSON takes, the grammar does not
            raise ValueError("whitespace")
        return _orjson.loads(text)
else:  # pragma: no cover
    _loads_floats = _FLAT.decode

_SENTINEL = 8191.0  # written after every string: a row of the wrong width misaligns the sentinels
_SEP = ",8191,"


def _numbers(poses: list[str], vecs: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Every pose string as 7 numbers and every velocity string as 6, in one JSON decode.

    The strings are joined into one JSON array with a sentinel number after each, so every pose
    row has 8 columns and every velocity row 7, each ending in the sentinel; a string with too many
    or too few numbers moves the sentinels off their column and the batch is refused (None).
    Returns (P (n, 7), V (m, 6), the whole buffer): P and V are views of the buffer.
    """
    n, m = len(poses), len(vecs)
    if not n and not m:
        return np.zeros((0, 7)), np.zeros((0, 6)), np.zeros(0)
    text = "".join(("[", _SEP.join(poses + vecs), ",8191]"))
    try:
        flat = _loads_floats(text)
        if (
            len(flat) != 8 * n + 7 * m
            or flat[7 : 8 * n : 8].count(_SENTINEL) != n
            or flat[8 * n + 6 :: 7].count(_SENTINEL) != m
        ):
            return None
        a = np.frombuffer(bytearray(struct.pack(f"{len(flat)}d", *flat)), dtype=np.float64)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError, OverflowError, struct.error):
        return None
    return a[: 8 * n].reshape(n, 8)[:, :7], a[8 * n :].reshape(m, 7)[:, :6], a


#: the JSON number grammar, ASCII digits only: what the batch decode accepts, and all the app writes
_NUMBER = re.compile(r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?")
_NONFINITE_WORDS = frozenset({"nan", "inf", "infinity"})  # C# writes NaN, Infinity, -Infinity


def _token_kind(token: str) -> str:
    """Why a token that is not a JSON number is refused: "nonfinite", "number" (Python's float()
    would take it: non-ASCII digits, spaces, underscores, "+1", ".5") or "bad_number"."""
    if token.lstrip("+-").lower() in _NONFINITE_WORDS:
        return "nonfinite"
    try:
        float(token)
    except ValueError:
        return "bad_number"
    return "number"


def _parse_one(text: str, width: int) -> tuple[list[float] | None, str]:
    """Slow path: one string; returns (values, "") or (None, kind). Only the ASCII JSON number
    grammar is taken: never float()'s Unicode digits."""
    tokens = text.split(",")
    if len(tokens) != width:
        return None, "bad_number"
    for tok in tokens:
        if _NUMBER.fullmatch(tok) is None:
            return None, _token_kind(tok)
    vals = [float(x) for x in tokens]
    if not all(math.isfinite(v) for v in vals):
        return None, "nonfinite"  # 1e400
    return vals, ""


_DROP_NON_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_BRACKETS_TO_PARENS = bytes.maketrans(b"[]{}", b"()()")


def nesting_within(data: bytes | str, limit: int) -> bool:
    """Whether the brackets of JSON text ``data`` nest at most ``limit`` deep (about; see below).

    A byte scan, not a parse (~7 us for a 16 kB packet): brackets inside strings count as well.
    Matched pairs are removed innermost first, ``limit`` rounds at most; a pair left after that
    nests deeper than ``limit``; unmatched opening brackets (a text never closed) count once each,
    so an accepted text nests at most 2 * ``limit`` deep. Brackets hidden in strings (``"]"``) can
    make a deeper text look shallower: the decoders' own recursion guard is the backstop for that.
    """
    b = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    s = b.translate(_BRACKETS_TO_PARENS, _DROP_NON_BRACKETS)
    if len(s) <= limit:
        return True
    for _ in range(limit):
        t = s.replace(b"()", b"")
        if len(t) == len(s):
            break
        s = t
    else:
        if b"()" in s:
            return False
    return s.count(b"(") <= limit


#: at most this many distinct function names are counted by name (the rest under OTHER_FUNCTIONS)
MAX_FUNCTIONS = 32
OTHER_FUNCTIONS = "(other)"
MAX_NAME = 64  # characters of a function name or tracker serial
DEFAULT_MAX_DEPTH = 32


def bounded_name(text: str) -> bool:
    """A function name, serial or version string we keep: 1-64 printable ASCII characters."""
    return 0 < len(text) <= MAX_NAME and text.isascii() and text.isprintable()


def _label(kind: int, name: str) -> str:
    """A section's name in ``dropped`` and in messages: hands are ``left_hand`` / ``right_hand``."""
    return name + "_hand" if kind == _HAND else name


class _Packet:
    """The pose strings (``poses``) and velocity strings (``vecs``) of one tracking object in batch
    order, and where each section's rows are: ``sections`` holds (kind, name, first pose row, pose
    rows, first vec row, vec rows); for a hand the first pose row is -1 when it is stale and the
    vec row is its index in ``hands``."""

    __slots__ = ("body_t", "cl", "cr", "flags", "hands", "head", "poses", "radii", "sections", "vecs")

    def __init__(self) -> None:
        self.poses: list[str] = []
        self.vecs: list[str] = []
        self.sections: list[tuple[int, str, int, int, int, int]] = []
        self.head: _Head | None = None
        self.cl: _ControllerSide | None = None
        self.cr: _ControllerSide | None = None
        self.hands: list[tuple[str, _HandSide, list[str]]] = []  # (side, hand, pose strings: stale check)
        self.flags: list[float] = []  # 26 per hand
        self.radii: list[float] = []
        self.body_t: np.ndarray | None = None

    def add(self, kind: int, name: str, pose: str, vecs: tuple[str, ...] = ()) -> None:
        """A section of one pose string (head, a controller, a tracker) and its velocity strings."""
        poses, v = self.poses, self.vecs
        self.sections.append((kind, name, len(poses), 1, len(v), len(vecs)))
        poses.append(pose)
        if vecs:
            v.extend(vecs)


def _hand_scalars(pk: _Packet) -> tuple[np.ndarray | None, bool]:
    """The hands' flags and radii as one (hands, 2, 26) array, and whether all are finite with
    flags in [0, 65536) (if not, the array is a writable copy the validation may zero)."""
    flags, radii = pk.flags, pk.radii
    if not flags:
        return None, True
    if math.isfinite(sum(flags) + sum(radii)) and min(flags) >= 0.0 and max(flags) < 65536.0:
        sr = np.frombuffer(bytearray(struct.pack(f"{2 * len(flags)}d", *flags, *radii)), dtype=np.float64)
        return sr.reshape(2, -1, HAND_JOINT_COUNT).transpose(1, 0, 2), True
    return np.array([flags, radii]).reshape(2, -1, HAND_JOINT_COUNT).transpose(1, 0, 2).copy(), False


class TrackingDecoder:
    """Decodes one headset's tracking messages (it keeps the previous hands to spot stale data).

    ``quat_tolerance`` is the allowed | |q| - 1 |; ``source`` is written into each frame.
    Bad input is counted in ``bad`` (a :class:`BadInput`, shared with the connection's parser);
    values outside ``limits`` in ``implausible`` (a :class:`~xrtk.plausibility.KindCounter`, shared
    by the server's connections); JSON nested deeper than ``max_depth`` is refused before decoding.
    """

    def __init__(
        self,
        bad: BadInput | None = None,
        source: str = "pico",
        quat_tolerance: float = 0.02,
        limits: PlausibilityLimits | None = None,
        implausible: KindCounter | None = None,
        max_depth: int = DEFAULT_MAX_DEPTH,
    ):
        self.bad = bad if bad is not None else BadInput()
        if implausible is None:
            implausible = KindCounter(IMPLAUSIBLE_KINDS, self.bad.log, f"{self.bad.prefix}: implausible")
        self.implausible = implausible
        self.checker = PlausibilityChecker(limits, implausible)
        self.source = source
        self.quat_tolerance = float(quat_tolerance)
        self.max_depth = int(max_depth)
        self.seq = 0
        self._lo2 = max(0.0, 1.0 - self.quat_tolerance) ** 2
        self._hi2 = (1.0 + self.quat_tolerance) ** 2
        self._prev_hand_text: dict[str, list[str]] = {}
        self._prev_hand_ns: dict[str, int] = {}
        self._prev_hand_poses: dict[str, np.ndarray] = {}
        self.functions: dict[str, int] = {}

    def _count_function(self, name: str) -> None:
        if name not in self.functions and (len(self.functions) >= MAX_FUNCTIONS or not bounded_name(name)):
            if not bounded_name(name):
                self.bad.add("bad_string", f"function name {name[:40]!r}")
            name = OTHER_FUNCTIONS
        self.functions[name] = self.functions.get(name, 0) + 1

    def _too_deep(self, text: bytes | str, what: str) -> bool:
        if nesting_within(text, self.max_depth):
            return False
        self.bad.add("nesting", f"{what} nests deeper than {self.max_depth}")
        return True

    # -- payload level -------------------------------------------------------------------------
    def decode_payload(self, payload: bytes, recv_ns: int = 0) -> Message:
        """A 0x6D payload: the Tracking envelope, another function message or the bare ``timeTest``."""
        if payload == TIME_TEST:
            return Message("timeTest")
        if self._too_deep(payload, "payload"):  # the envelope and the inner text's literal brackets
            return Message("bad")
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            self.bad.add("utf8", str(exc))
            return Message("bad")
        if _orjson is not None:  # orjson refuses nesting beyond 1024 by itself (no recursion error)
            try:
                env = _orjson.loads(text)
            except _orjson.JSONDecodeError as exc:
                return self._bad_envelope(text, exc)
            if (
                type(env) is not dict
                or type(env.get("functionName")) is not str
                or type(env.get("value")) is not str
            ):
                return self._bad_envelope(text, ValueError("not a functionName/value envelope"))
            name, value = env["functionName"], env["value"]
        else:  # pragma: no cover
            try:
                e = _ENVELOPE.decode(text)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                return self._bad_envelope(text, exc)
            name, value = e.functionName, e.value
        if name != "Tracking":
            self._count_function(name)
            return Message("function", function=name, value=value)
        frame = self._decode_tracking(value, recv_ns)
        return Message("tracking", frame) if frame is not None else Message("bad")

    def _bad_envelope(self, text: str, exc: Exception) -> Message:
        try:
            obj = _ANY.decode(text)
        except (msgspec.DecodeError, RecursionError):
            self.bad.add("json", f"payload is not JSON ({exc}): {text[:60]!r}")
            return Message("bad")
        if isinstance(obj, dict) and isinstance(obj.get("functionName"), str) and "value" in obj:
            self.bad.add(
                "envelope", f"{obj['functionName']}: value is a {type(obj['value']).__name__}, not a string"
            )
        else:
            self.bad.add("envelope", f"not a functionName/value envelope: {text[:60]!r}")
        return Message("bad")

    # -- tracking object -----------------------------------------------------------------------
    def decode_tracking(self, text: str | bytes, recv_ns: int = 0) -> XRFrame | None:
        """The inner tracking object (also one line of a headset Data Collection file)."""
        if self._too_deep(text, "tracking object"):
            return None
        return self._decode_tracking(text, recv_ns)

    def _decode_tracking(self, text: str | bytes, recv_ns: int) -> XRFrame | None:
        try:
            t = _TRACKING.decode(text)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            self.bad.add("json", f"tracking object: {exc}")
            return None
        except RecursionError:  # deep nesting hidden from the scan by brackets inside strings
            self.bad.add("nesting", "tracking object nests too deep for the decoder")
            return None
        return self.build(t, recv_ns)

    def build(self, t: TrackingObject, recv_ns: int = 0) -> XRFrame | None:
        """Validate and convert a decoded tracking object (see the module docstring for the rules);
        None when the frame as a whole is implausible (timestamps beyond int64)."""
        pk = self._collect(t)
        dropped: set[str] = set()  # section labels ("head", "left", "left_hand", "body", a serial)
        P, V, everything = self._parse_numbers(pk, dropped)
        SR, sr_ok = _hand_scalars(pk)
        self._validate(t, pk, P, V, SR, sr_ok, everything, dropped)
        for a in (P, V, SR):  # what the frame holds are views of these: read-only from here on
            if a is not None:
                a.setflags(write=False)
        self.seq += 1
        frame = self._assemble(t, pk, P, V, SR, dropped, recv_ns)
        out = self.checker.check(frame, self._in_range(t, P, V, (pk.cl, pk.cr), pk.hands, pk.radii))
        for side, _hs, _strs in pk.hands:  # the stale-hand cache holds accepted hands only
            if out is None or out.hand(side) is None:
                self._prev_hand_text.pop(side, None)
        return out

    # -- build, step 1: every pose/velocity string in batch order, and where each section's rows are
    def _collect(self, t: TrackingObject) -> _Packet:
        pk = _Packet()
        if t.Head is not None:
            pk.head = t.Head
            pk.add(_HEAD, "head", t.Head.pose)
        if t.Controller is not None:
            pk.cl, pk.cr = t.Controller.left, t.Controller.right
            for kind, name, c in ((_LEFT, "left", pk.cl), (_RIGHT, "right", pk.cr)):
                if c is not None:
                    pk.add(kind, name, c.pose)
        if t.Hand is not None:
            self._collect_hands(t.Hand, pk)
        if t.Body is not None:
            self._collect_body(t.Body, pk)
        if t.Motion is not None:
            self._collect_motion(t.Motion, pk)
        return pk

    def _collect_hands(self, hand: _Hand, pk: _Packet) -> None:
        for side, hs in (("left", hand.leftHand), ("right", hand.rightHand)):
            if hs is None:
                continue
            jl = hs.HandJointLocations
            if len(jl) != HAND_JOINT_COUNT or (hs.count >= 0 and hs.count != HAND_JOINT_COUNT):
                self.bad.add("joint_count", f"{side} hand: {len(jl)} joints, count {hs.count}")
                continue
            strs = [j.p for j in jl]
            if strs == self._prev_hand_text.get(side):  # stale: the app repeated the last sample
                pk.sections.append((_HAND, side, -1, 0, len(pk.hands), 0))  # numbers reused, not parsed
            else:
                pk.sections.append((_HAND, side, len(pk.poses), HAND_JOINT_COUNT, len(pk.hands), 0))
                pk.poses += strs
            pk.hands.append((side, hs, strs))
            pk.flags += [j.s for j in jl]
            pk.radii += [j.r for j in jl]

    def _collect_body(self, body: _Body, pk: _Packet) -> None:
        jb = body.joints
        if len(jb) != BODY_JOINT_COUNT:
            self.bad.add("joint_count", f"body: {len(jb)} joints")
            return
        pk.body_t = self._body_stamps(jb)
        if pk.body_t is None:
            return
        pk.sections.append(
            (_BODY, "body", len(pk.poses), BODY_JOINT_COUNT, len(pk.vecs), 2 * BODY_JOINT_COUNT)
        )
        pk.poses += [j.p for j in jb]
        pk.vecs += [j.va for j in jb]  # 24 va rows (linear velocity + acceleration), then 24 wva rows
        pk.vecs += [j.wva for j in jb]

    def _collect_motion(self, motion: _Motion, pk: _Packet) -> None:
        mj = motion.joints
        n = motion.len if motion.len >= 0 else len(mj)
        if n > len(mj):
            self.bad.add("joint_count", f"motion: len {n} but {len(mj)} joints")
            n = len(mj)
        for j in mj[:n]:  # entries past len are stale (the app's array never shrinks)
            if j.sn and not bounded_name(j.sn):
                self.bad.add("bad_string", f"tracker serial {j.sn[:40]!r}")
                continue
            pk.add(_TRACKER, j.sn, j.p, (j.va, j.wva))

    # -- build, step 2: the numbers (one batch; string by string only when the batch fails)
    def _parse_numbers(self, pk: _Packet, dropped: set[str]) -> tuple[np.ndarray, np.ndarray, float]:
        """(P (n, 7), V (m, 6), the sum of every number: finite when all of them are)."""
        PV = _numbers(pk.poses, pk.vecs)
        if PV is None:
            P, V = self._slow_numbers(pk.poses, pk.vecs, pk.sections, dropped)
            return P, V, float(P.sum()) + float(V.sum())
        P, V, buf = PV
        return P, V, float(buf.sum())

    # -- build, step 3: finite everywhere, unit quaternions, sane scalars
    def _validate(self, t, pk: _Packet, P, V, SR, sr_ok: bool, everything: float, dropped: set[str]) -> None:
        bad = self.bad
        if not math.isfinite(everything):
            for kind, name, ps, pn, vs, vn in pk.sections:
                if not (np.isfinite(P[ps : ps + pn]).all() and np.isfinite(V[vs : vs + vn]).all()):
                    dropped.add(_label(kind, name))
                    bad.add("nonfinite", name)
        for name, c in (("left", pk.cl), ("right", pk.cr)):
            if c is not None and not math.isfinite(c.axisX + c.axisY + c.grip + c.trigger):
                dropped.add(name)
                bad.add("nonfinite", f"{name} controller axis/grip/trigger")
        if not sr_ok:
            for k, (side, _hs, _text) in enumerate(pk.hands):
                if not (np.isfinite(SR[k]).all() and 0.0 <= SR[k, 0].min() and SR[k, 0].max() < 65536.0):
                    dropped.add(side + "_hand")
                    bad.add("nonfinite", f"{side} hand flags/radius out of range")
                    SR[k] = 0.0
        for side, hs, _text in pk.hands:
            if not math.isfinite(hs.scale):
                dropped.add(side + "_hand")
                bad.add("nonfinite", f"{side} hand scale")
        if not math.isfinite(t.predictTime):
            bad.add("nonfinite", "predictTime")
            t.predictTime = 0.0
        if len(P):
            q = P[:, 3:]
            n2 = np.einsum("ij,ij->i", q, q)
            if n2.min() < self._lo2 or n2.max() > self._hi2:
                self._check_quaternions(P, n2, pk.sections, SR, dropped)

    # -- build, step 4: the frame, from the sections that were not dropped
    def _assemble(self, t, pk: _Packet, P, V, SR, dropped: set[str], recv_ns: int) -> XRFrame:
        pos, quat = P[:, :3], P[:, 3:]
        # the small arrays of all sections at once: both controllers' axes, every hand's int flags
        axes = np.array([(0.0, 0.0) if c is None else (c.axisX, c.axisY) for c in (pk.cl, pk.cr)])
        flags = None if SR is None else SR[:, 0].astype(np.int64)
        for a in (axes, flags):
            if a is not None:
                a.setflags(write=False)
        parts: dict[str, object] = {}
        trackers = []
        for kind, name, ps, _pn, vs, _vn in pk.sections:
            if dropped and _label(kind, name) in dropped:
                continue
            if kind == _HEAD:
                parts["head"] = xrframe.head(Pose(pos[ps], quat[ps]), pk.head.status)
            elif kind == _LEFT or kind == _RIGHT:
                c = pk.cl if kind == _LEFT else pk.cr
                parts[name] = xrframe.controller(
                    Pose(pos[ps], quat[ps]),
                    axes[kind - _LEFT],
                    c.axisClick,
                    c.grip,
                    c.trigger,
                    c.primaryButton,
                    c.secondaryButton,
                    c.menuButton,
                    what=name,
                )
            elif kind == _HAND:
                parts[name + "_hand"] = self._hand(pk.hands[vs], P, ps, flags[vs], SR[vs, 1], recv_ns)
            elif kind == _BODY:
                n = BODY_JOINT_COUNT
                parts["body"] = xrframe.body_from_wire(
                    P[ps : ps + n], V[vs : vs + n], V[vs + n : vs + 2 * n], pk.body_t
                )
            else:  # a motion tracker: va = linear + angular velocity, wva = linear + angular acceleration
                trackers.append(xrframe.tracker(name, Pose(pos[ps], quat[ps]), V[vs], V[vs + 1]))
        return xrframe.frame(
            **parts,  # type: ignore[arg-type]
            trackers=trackers,
            input_mode=t.Input,
            app_focus=t.appState.focus if t.appState is not None else True,
            device_stamp_ns=t.timeStampNs,
            predict_time_us=t.predictTime,
            recv_ns=recv_ns,
            seq=self.seq,
            source=self.source,
        )

    def _hand(
        self, entry: tuple[str, _HandSide, list[str]], P, ps: int, flags, radii, recv_ns: int
    ) -> HandState:
        """One hand; a stale one (``ps`` < 0) reuses the previous accepted hand's (read-only) poses."""
        side, hs, strs = entry
        if ps >= 0:
            poses = P[ps : ps + HAND_JOINT_COUNT]
            self._prev_hand_text[side] = strs
            self._prev_hand_ns[side] = recv_ns
            self._prev_hand_poses[side] = poses
        else:
            poses = self._prev_hand_poses[side]
        return xrframe.hand(
            poses,
            flags,
            radii,
            active=bool(hs.isActive),
            scale=hs.scale,
            fresh=ps >= 0,
            updated_ns=self._prev_hand_ns.get(side, recv_ns),
            what=f"{side}_hand",
        )

    def _body_stamps(self, joints: list[_BodyJoint]) -> np.ndarray | None:
        try:
            return np.array([j.t for j in joints], dtype=np.int64)
        except OverflowError:
            self.implausible.add("timestamp", "body joint stamp beyond int64 (body dropped)")
            return None

    def _in_range(self, t: TrackingObject, P, V, controllers, hands, radii: list[float]) -> bool:
        """Every number of the packet strictly within the plausibility limits, tested on the batch
        arrays at once (a sufficient test: when False, the checker's per-section test decides)."""
        lim = self.checker.limits
        if not (INT64_MIN <= t.timeStampNs <= INT64_MAX and abs(t.predictTime) <= PREDICT_US_MAX):
            return False
        if len(P):
            pos = P[:, :3]
            if not np.einsum("ij,ij->i", pos, pos).max() <= lim.max_radius_m**2:
                return False
        if len(V) and not max(V.max(), -V.min()) <= lim.max_rate:
            return False
        (g0, g1), (a0, a1) = GRIP_RANGE, AXIS_RANGE
        for c in controllers:
            if c is not None and not (
                g0 <= c.grip <= g1 and g0 <= c.trigger <= g1 and a0 <= c.axisX <= a1 and a0 <= c.axisY <= a1
            ):
                return False
        if radii and not (min(radii) >= 0.0 and max(radii) <= lim.max_joint_radius_m):
            return False
        return all(lim.min_hand_scale <= hs.scale <= lim.max_hand_scale for _side, hs, _strs in hands)

    def _slow_numbers(self, poses: list[str], vecs: list[str], sections: list, dropped: set[str]):
        """Parse string by string; sections with a bad string are dropped (their rows filled with identity)."""
        p_rows: list = []
        v_rows: list = []
        for kind, name, ps, pn, vs, vn in sections:
            label = _label(kind, name)
            ok = True
            rows_p = []
            for s in poses[ps : ps + pn]:
                vals, why = _parse_one(s, 7)
                if vals is None:
                    ok = False
                    self._bad_number(why, label, s)
                    break
                rows_p.append(vals)
            rows_v = []
            if ok:
                for s in vecs[vs : vs + vn] if kind != _HAND else ():
                    vals, why = _parse_one(s, 6)
                    if vals is None:
                        ok = False
                        self._bad_number(why, label, s)
                        break
                    rows_v.append(vals)
            if not ok:
                dropped.add(label)
                rows_p = [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)] * pn
                rows_v = [(0.0,) * 6] * (vn if kind != _HAND else 0)
            p_rows.extend(rows_p)
            v_rows.extend(rows_v)
        return np.array(p_rows, dtype=float).reshape(-1, 7), np.array(v_rows, dtype=float).reshape(-1, 6)

    def _bad_number(self, why: str, label: str, text: str) -> None:
        (self.implausible if why == "number" else self.bad).add(why, f"{label}: {text[:80]!r}")

    def _check_quaternions(
        self, P: np.ndarray, n2: np.ndarray, sections: list, SR: np.ndarray | None, dropped: set[str]
    ) -> None:
        norms = np.sqrt(n2)
        off = np.abs(norms - 1.0) > self.quat_tolerance
        for kind, name, ps, pn, vs, _vn in sections:
            label = _label(kind, name)
            if label in dropped or not off[ps : ps + pn].any():
                continue
            rows = ps + np.flatnonzero(off[ps : ps + pn])
            if kind == _HAND and SR is not None:
                flags = SR[vs, 0]
                keep = []
                for r in rows:  # untracked joint: zero quaternion and flags without OrientationValid
                    if norms[r] < 1e-6 and not (int(flags[r - ps]) & HAND_ORIENTATION_VALID):
                        P[r, 3:] = (0.0, 0.0, 0.0, 1.0)
                    else:
                        keep.append(r)
                if not keep:
                    continue
                rows = np.array(keep)
            dropped.add(label)
            if (norms[rows] < 1e-6).all():
                self.bad.add("untracked", label)
            else:
                self.bad.add("bad_quaternion", f"{label}: |q| = {float(norms[rows[0]]):.4f}")


def sanitize_frame(frame: XRFrame, bad: BadInput, quat_tolerance: float = 0.02) -> XRFrame:
    """The decoder's guarantees for a frame built elsewhere by :mod:`xrtk.xrframe` (which checked
    the shapes; e.g. from the official SDK's getters): sections with NaN/Inf or non-unit
    quaternions are dropped and counted (``nonfinite``, ``bad_quaternion``, ``untracked``)."""

    def poses_ok(name: str, a: np.ndarray) -> bool:
        if not np.isfinite(a).all():
            bad.add("nonfinite", name)
            return False
        n = np.sqrt(np.einsum("ij,ij->i", a[:, 3:], a[:, 3:]))
        off = np.abs(n - 1.0) > quat_tolerance
        if off.any():
            bad.add("untracked" if (n[off] < 1e-6).all() else "bad_quaternion", name)
            return False
        return True

    def pose_ok(name: str, p: Pose) -> bool:
        return poses_ok(name, p.to_array()[None])

    if frame.head is not None and not pose_ok("head", frame.head.pose):
        xrframe.without(frame, "head")
    for side in ("left", "right"):
        c = frame.controller(side)
        if c is not None and not (
            pose_ok(side, c.pose) and math.isfinite(float(c.grip) + float(c.trigger) + float(np.sum(c.axis)))
        ):
            xrframe.without(frame, side)
        h = frame.hand(side)
        if h is not None and not poses_ok(f"{side}_hand", h.poses):
            xrframe.without(frame, f"{side}_hand")
    b = frame.body
    if b is not None:
        rates = (b.linear_velocity, b.linear_acceleration, b.angular_velocity, b.angular_acceleration)
        if not poses_ok("body", b.poses):
            xrframe.without(frame, "body")
        elif not all(np.isfinite(r).all() for r in rates):
            bad.add("nonfinite", "body velocities")
            xrframe.without(frame, "body")
    for sn, t in list(frame.trackers.items()):
        if not pose_ok(f"tracker {sn}", t.pose) or not (
            np.isfinite(t.velocity).all() and np.isfinite(t.acceleration).all()
        ):
            xrframe.without(frame, f"tracker {sn}")
    return frame
