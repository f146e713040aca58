"""The page's binary tracking message -> :class:`~xrtk.types.XRFrame`, in the ``pico`` source's conventions.

One WebSocket binary message per XR frame (written by ``page/xr.js``), little-endian:

========  ======  =====================================================================
offset    type    field
========  ======  =====================================================================
0         2 B     magic ``WX``
2         u8      version (1)
3         u8      kind (1 = tracking)
4         u32     seq (the page's counter; must increase on one socket)
8         f64     page time: ms since the Unix epoch (``performance.timeOrigin + performance.now()``)
16        f64     XR frame time: the frame callback's ``time`` (ms, the page's ``performance`` clock)
24        u16     flags (:data:`HEAD` ... :data:`AR`)
26        u16     reserved (0)
========  ======  =====================================================================

then, in this order, the sections the flags announce:

* head (:data:`HEAD`): 7 f32, the viewer pose ``x, y, z, qx, qy, qz, qw``;
* each controller (:data:`LEFT`, :data:`RIGHT`): 7 f32 grip pose (the target-ray pose when the
  source has no grip space), f32 ``buttons[0].value`` (trigger), f32 ``buttons[1].value``
  (squeeze), 4 f32 ``axes[0..3]`` (0 where absent), u16 ``pressed`` bits of ``buttons[0..15]``,
  u8 button count, u8 axis count (56 bytes);
* each hand (:data:`LEFT_HAND`, :data:`RIGHT_HAND`): u32 mask of the joints whose pose the page
  got, then 25 joints in WebXR order (``wrist`` ... ``pinky-finger-tip``) of 7 f32 pose + f32
  radius (804 bytes).

Conventions (what makes ``type: webxr`` a drop-in for ``type: pico``): poses are in the session's
``local`` reference space, which is the frame the XRoboToolkit app sends (right-handed, +X right,
+Y up, -Z forward, origin at the head where the session started), so positions and quaternions
pass unchanged; WebXR's hand-joint axes are OpenXR's (-Z along the bone toward the tip, +Y out of
the back of the hand). The xr-standard gamepad becomes the app's controller fields: ``trigger`` =
button 0, ``grip`` = button 1 (squeeze), ``axis_click`` = button 3, ``primary`` (X/A) = button 4,
``secondary`` (Y/B) = button 5, ``axis`` = the thumbstick (axes 2, 3; axes 0, 1 on a gamepad
without a stick) with y negated (WebXR's +y is the stick pulled back, the app's +y pushed
forward), ``menu`` = the profile's menu button when the browser exposes one (none does today:
:mod:`.profiles`). Hands: xrtk's 26 OpenXR joints are ``palm`` + WebXR's 25 in the same order; the
palm is derived as the midpoint of the middle finger's metacarpal and proximal joints with the
metacarpal's orientation and radius (OpenXR's palm: the centre of the middle metacarpal bone).
A joint the page did not get has flags 0 and the identity pose; one it got, 15 (valid and tracked).

Validation (each a counted kind, :data:`KINDS`): a message of the wrong size, magic, version or
kind is ``malformed`` (longer than ``max_bytes``: ``oversize``), a seq not above the last one on
the socket ``out_of_order``; a section with NaN/Inf is dropped (``nonfinite``), so is one with a
quaternion off unit length (``bad_quaternion``; all zeros: ``untracked``); then the plausibility
limits of the app path (:mod:`xrtk.plausibility`).
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass

import numpy as np

from xrtk import xrframe
from xrtk.plausibility import KindCounter, PlausibilityChecker, PlausibilityLimits
from xrtk.types import (
    HAND_JOINT_COUNT,
    HAND_ORIENTATION_TRACKED,
    HAND_ORIENTATION_VALID,
    HAND_POSITION_TRACKED,
    HAND_POSITION_VALID,
    INPUT_CONTROLLERS,
    INPUT_HANDS,
    INPUT_HEAD,
    HandState,
    Pose,
    XRFrame,
)

MAGIC = b"WX"
VERSION = 1
KIND_TRACKING = 1

HEAD, LEFT, RIGHT, LEFT_HAND, RIGHT_HAND, VISIBLE, AR, EMULATED = (1 << i for i in range(8))
#: flag bits: the viewer pose, each controller, each hand; the page visible (not blurred by a system
#: overlay: ``app_focus``); an ``immersive-ar`` session; the viewer position emulated (3-DoF)

HEADER = struct.Struct("<2sBBIddHH")
POSE = 7 * 4
CONTROLLER = struct.Struct("<7f6fHBB")
WEBXR_JOINTS = 25
HAND_BYTES = 4 + WEBXR_JOINTS * 8 * 4
#: the longest message: header, head, two controllers, two hands
MAX_MESSAGE = HEADER.size + POSE + 2 * CONTROLLER.size + 2 * HAND_BYTES

#: the WebXR joint names in the order the page sends them (XRHand's iteration order)
WEBXR_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    "index-finger-metacarpal", "index-finger-phalanx-proximal", "index-finger-phalanx-intermediate",
    "index-finger-phalanx-distal", "index-finger-tip",
    "middle-finger-metacarpal", "middle-finger-phalanx-proximal", "middle-finger-phalanx-intermediate",
    "middle-finger-phalanx-distal", "middle-finger-tip",
    "ring-finger-metacarpal", "ring-finger-phalanx-proximal", "ring-finger-phalanx-intermediate",
    "ring-finger-phalanx-distal", "ring-finger-tip",
    "pinky-finger-metacarpal", "pinky-finger-phalanx-proximal", "pinky-finger-phalanx-intermediate",
    "pinky-finger-phalanx-distal", "pinky-finger-tip",
)  # fmt: skip
#: WebXR joint indices of the middle metacarpal and proximal joints (the palm is derived from them)
MIDDLE_METACARPAL, MIDDLE_PROXIMAL = 10, 11
_JOINT_BITS = np.arange(WEBXR_JOINTS)
_IDENTITY7 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
TRACKED = HAND_ORIENTATION_VALID | HAND_POSITION_VALID | HAND_ORIENTATION_TRACKED | HAND_POSITION_TRACKED

#: xr-standard gamepad button indices
B_TRIGGER, B_SQUEEZE, B_TOUCHPAD, B_THUMBSTICK, B_PRIMARY, B_SECONDARY = range(6)

#: every kind of bad input on the page's sockets (the keys of ``health()["bad_input"]``)
KINDS: dict[str, str] = {
    "malformed": "binary messages of the wrong size, magic, version or kind (dropped)",
    "oversize": "messages longer than max_message_bytes (dropped)",
    "out_of_order": "tracking messages whose seq is not above the last one on that socket (dropped)",
    "nonfinite": "NaN or Inf in a section (section dropped)",
    "bad_quaternion": "non-unit quaternions (section dropped)",
    "untracked": "sections whose quaternion is all zeros (section dropped)",
    "json": "text messages that are not the page's JSON (dropped)",
    "bad_request": "connections that sent no valid HTTP/1.1 GET request, or failed the TLS handshake (closed)",
    "bad_token": "requests without the session token (refused with 403)",
    "bad_origin": "requests whose Origin is not the page's own or in allowed_origins (refused with 403)",
    "bad_page_id": "page ids that are not 1-64 characters of [A-Za-z0-9_-] (refused)",
    "connection_cap": "sockets refused because max_connections were open",
    "internal_error": "exceptions inside xrtk while handling one message (dropped; a bug: please report)",
}
#: kinds that are normal operation (logged at INFO)
QUIET = frozenset({"untracked"})


def bad_input(prefix: str = "webxr") -> KindCounter:
    """The counters of bad input on the page's sockets (:data:`KINDS`), each kind logged once."""
    return KindCounter(KINDS, logging.getLogger("xrtk.webxr"), prefix, QUIET)


@dataclass(frozen=True)
class Header:
    seq: int
    page_ms: float
    xr_ms: float
    flags: int


def encode(
    seq: int,
    page_ms: float,
    xr_ms: float = 0.0,
    head: tuple[float, ...] | None = None,
    controllers: dict[str, dict] | None = None,
    hands: dict[str, tuple[np.ndarray, np.ndarray, int]] | None = None,
    extra_flags: int = VISIBLE,
) -> bytes:
    """A tracking message as the page writes it (tests and the benchmark): ``head`` 7 numbers;
    ``controllers[side]`` with ``pose`` (7), ``trigger``, ``squeeze``, ``axes`` (4), ``pressed``
    (a bit mask over buttons), ``buttons``, ``axis_count``; ``hands[side]`` = (poses (25, 7),
    radii (25,), joint mask)."""
    controllers = controllers or {}
    hands = hands or {}
    flags = extra_flags | (HEAD if head is not None else 0)
    body = b""
    if head is not None:
        body += struct.pack("<7f", *head)
    for side, bit in (("left", LEFT), ("right", RIGHT)):
        c = controllers.get(side)
        if c is not None:
            flags |= bit
            body += CONTROLLER.pack(
                *c["pose"],
                c.get("trigger", 0.0),
                c.get("squeeze", 0.0),
                *(list(c.get("axes", ())) + [0.0] * 4)[:4],
                c.get("pressed", 0),
                c.get("buttons", 7),
                c.get("axis_count", 4),
            )
    for side, bit in (("left", LEFT_HAND), ("right", RIGHT_HAND)):
        h = hands.get(side)
        if h is not None:
            flags |= bit
            poses, radii, mask = h
            rows = np.concatenate([np.asarray(poses, "<f4"), np.asarray(radii, "<f4")[:, None]], axis=1)
            body += struct.pack("<I", mask) + rows.astype("<f4").tobytes()
    return HEADER.pack(MAGIC, VERSION, KIND_TRACKING, seq, page_ms, xr_ms, flags, 0) + body


def encode_xrframe(frame: XRFrame, seq: int, page_ms: float, xr_ms: float = 0.0) -> bytes:
    """An XRFrame as the page would send it (the inverse of the decoding: thumbstick y negated,
    the palm left out): a page played from Python, for tests and benchmarks."""
    controllers = {}
    for side in ("left", "right"):
        c = frame.controller(side)
        if c is not None:
            pressed = c.axis_click << B_THUMBSTICK | c.primary << B_PRIMARY | c.secondary << B_SECONDARY
            controllers[side] = {
                "pose": c.pose.to_array(),
                "trigger": c.trigger,
                "squeeze": c.grip,
                "axes": (0.0, 0.0, float(c.axis[0]), -float(c.axis[1])),
                "pressed": pressed,
            }
    hands = {}
    for side in ("left", "right"):
        h = frame.hand(side)
        if h is not None:
            mask = sum(1 << j for j in range(WEBXR_JOINTS) if h.flags[1 + j] & HAND_POSITION_VALID)
            hands[side] = (h.poses[1:], h.radii[1:], mask)
    return encode(
        seq,
        page_ms,
        xr_ms,
        head=None if frame.head is None else tuple(frame.head.pose.to_array()),
        controllers=controllers,
        hands=hands,
        extra_flags=VISIBLE if frame.app_focus else 0,
    )


def expected_size(flags: int) -> int:
    n = HEADER.size
    n += POSE if flags & HEAD else 0
    n += CONTROLLER.size * (bool(flags & LEFT) + bool(flags & RIGHT))
    n += HAND_BYTES * (bool(flags & LEFT_HAND) + bool(flags & RIGHT_HAND))
    return n


class TrackingDecoder:
    """Decodes one page socket's tracking messages (it keeps the last seq and the last hands).

    ``bad`` counts bad input (:data:`KINDS`), ``implausible`` the plausibility limits' kinds;
    ``menu_button`` is the gamepad index of the menu button (None: the browser exposes none);
    ``clock`` stamps ``recv_ns`` (``time.monotonic_ns``, the loop's clock).
    """

    def __init__(
        self,
        bad: KindCounter,
        implausible: KindCounter,
        limits: PlausibilityLimits | None = None,
        quat_tolerance: float = 0.02,
        max_bytes: int = 8192,
        source: str = "webxr",
        clock=time.monotonic_ns,
    ):
        self.bad = bad
        self.checker = PlausibilityChecker(limits, implausible)
        self.quat_tolerance = float(quat_tolerance)
        self.max_bytes = int(max_bytes)
        self.source = source
        self.clock = clock
        self.menu_button: int | None = None
        self.last_seq = -1
        self.last_header: Header | None = None
        self._prev_hand: dict[str, tuple[bytes, np.ndarray, int]] = {}

    def decode(self, data: bytes) -> XRFrame | None:
        """One binary message -> a validated frame, or None (dropped and counted)."""
        recv_ns = self.clock()
        if len(data) > self.max_bytes:
            self.bad.add("oversize", f"{len(data)} bytes")
            return None
        if len(data) < HEADER.size:
            self.bad.add("malformed", f"{len(data)} bytes, shorter than the header")
            return None
        magic, version, kind, seq, page_ms, xr_ms, flags, _ = HEADER.unpack_from(data)
        if magic != MAGIC or version != VERSION or kind != KIND_TRACKING:
            self.bad.add("malformed", f"magic {magic!r}, version {version}, kind {kind}")
            return None
        if len(data) != expected_size(flags):
            self.bad.add("malformed", f"{len(data)} bytes, flags 0x{flags:02x} need {expected_size(flags)}")
            return None
        if seq <= self.last_seq:
            self.bad.add("out_of_order", f"seq {seq} after {self.last_seq}")
            return None
        if not (math.isfinite(page_ms) and math.isfinite(xr_ms)):
            self.bad.add("nonfinite", "timestamps (message dropped)")
            return None
        self.last_seq = seq
        self.last_header = Header(seq, page_ms, xr_ms, flags)
        return self._frame(memoryview(data), seq, page_ms, xr_ms, flags, recv_ns)

    def _frame(self, data: memoryview, seq: int, page_ms: float, xr_ms: float, flags: int, recv_ns: int):
        off = HEADER.size
        parts: dict[str, object] = {}
        if flags & HEAD:
            p = self._pose(np.frombuffer(data, "<f4", 7, off), "head")
            off += POSE
            if p is not None:
                parts["head"] = xrframe.head(p, 1 if flags & EMULATED else 3)
        for side, bit in (("left", LEFT), ("right", RIGHT)):
            if flags & bit:
                c = self._controller(data, off, side)
                off += CONTROLLER.size
                if c is not None:
                    parts[side] = c
        for side, bit in (("left", LEFT_HAND), ("right", RIGHT_HAND)):
            if flags & bit:
                h = self._hand(data, off, side, recv_ns)
                off += HAND_BYTES
                if h is not None:
                    parts[f"{side}_hand"] = h
        has_hands = "left_hand" in parts or "right_hand" in parts
        has_controllers = "left" in parts or "right" in parts
        mode = INPUT_CONTROLLERS if has_controllers else INPUT_HANDS if has_hands else INPUT_HEAD
        frame = xrframe.frame(
            **parts,  # type: ignore[arg-type]
            input_mode=mode,
            app_focus=bool(flags & VISIBLE),
            device_stamp_ns=round(page_ms * 1e6),
            predict_time_us=xr_ms * 1e3,
            recv_ns=recv_ns,
            seq=seq,
            source=self.source,
        )
        return self.checker.check(frame)

    def _unit(self, q: np.ndarray, what: str) -> bool:
        n = math.sqrt(float(q @ q))
        if abs(n - 1.0) <= self.quat_tolerance:
            return True
        self.bad.add("untracked" if n < 1e-6 else "bad_quaternion", f"{what}: |q| = {n:.4f}")
        return False

    def _pose(self, a32: np.ndarray, what: str) -> Pose | None:
        a = a32.astype(np.float64)
        if not np.isfinite(a).all():
            self.bad.add("nonfinite", what)
            return None
        if not self._unit(a[3:], what):
            return None
        return xrframe.pose7(a, what)

    def _controller(self, data: memoryview, off: int, side: str):
        v = CONTROLLER.unpack_from(data, off)
        pose = self._pose(np.array(v[:7], dtype=np.float32), side)
        trigger, squeeze, a0, a1, a2, a3 = v[7:13]
        pressed, _nbuttons, naxes = v[13:16]
        if pose is None:
            return None
        if not math.isfinite(trigger + squeeze + a0 + a1 + a2 + a3):
            self.bad.add("nonfinite", f"{side} controller trigger/squeeze/axes")
            return None
        ax, ay = (a2, a3) if naxes >= 4 else (a0, a1)
        menu = self.menu_button is not None and bool(pressed >> self.menu_button & 1)
        return xrframe.controller(
            pose,
            (ax, -ay),
            bool(pressed >> B_THUMBSTICK & 1),
            squeeze,
            trigger,
            bool(pressed >> B_PRIMARY & 1),
            bool(pressed >> B_SECONDARY & 1),
            menu,
            what=side,
        )

    def _hand(self, data: memoryview, off: int, side: str, recv_ns: int) -> HandState | None:
        block = bytes(data[off : off + HAND_BYTES])
        prev = self._prev_hand.get(side)
        mask = int.from_bytes(block[:4], "little")
        rows = np.frombuffer(block, "<f4", WEBXR_JOINTS * 8, 4).reshape(WEBXR_JOINTS, 8).astype(np.float64)
        got = (mask >> _JOINT_BITS) & 1 == 1
        what = f"{side}_hand"
        if prev is not None and prev[0] == block:  # the browser repeated its last sample
            poses, updated = prev[1], prev[2]
            fresh = False
        else:
            poses = self._hand_poses(rows, got, what)
            if poses is None:
                self._prev_hand.pop(side, None)
                return None
            updated, fresh = recv_ns, True
            self._prev_hand[side] = (block, poses, updated)
        flags = np.zeros(HAND_JOINT_COUNT, dtype=np.int64)
        flags[1:][got] = TRACKED
        if got[MIDDLE_METACARPAL] and got[MIDDLE_PROXIMAL]:
            flags[0] = TRACKED
        radii = np.zeros(HAND_JOINT_COUNT)
        radii[1:] = np.where(got, rows[:, 7], 0.0)
        radii[0] = radii[1 + MIDDLE_METACARPAL]
        if not np.isfinite(radii).all():
            self.bad.add("nonfinite", f"{what} radii")
            return None
        return xrframe.hand(
            poses, flags, radii, active=bool(got.any()), fresh=fresh, updated_ns=updated, what=what
        )

    def _hand_poses(self, rows: np.ndarray, got: np.ndarray, what: str) -> np.ndarray | None:
        """(26, 7) OpenXR rows from WebXR's 25 (the joints the page did not get: identity), or None."""
        poses = np.tile(_IDENTITY7, (HAND_JOINT_COUNT, 1))
        src = rows[got, :7]
        if not np.isfinite(src).all():
            self.bad.add("nonfinite", what)
            return None
        if len(src):
            n = np.sqrt(np.einsum("ij,ij->i", src[:, 3:], src[:, 3:]))
            if (np.abs(n - 1.0) > self.quat_tolerance).any():
                self.bad.add("untracked" if (n < 1e-6).all() else "bad_quaternion", f"{what}: |q| off 1")
                return None
        poses[1:][got] = src
        if got[MIDDLE_METACARPAL] and got[MIDDLE_PROXIMAL]:
            mc, px = poses[1 + MIDDLE_METACARPAL], poses[1 + MIDDLE_PROXIMAL]
            poses[0, :3] = (mc[:3] + px[:3]) / 2.0
            poses[0, 3:] = mc[3:]
        poses.setflags(write=False)
        return poses


def webxr_hand_to_openxr(poses25: np.ndarray) -> np.ndarray:
    """WebXR's 25 joint poses (25, 7) -> xrtk's 26 (palm derived as in :class:`TrackingDecoder`)."""
    out = np.empty((HAND_JOINT_COUNT, 7))
    out[1:] = poses25
    out[0, :3] = (poses25[MIDDLE_METACARPAL, :3] + poses25[MIDDLE_PROXIMAL, :3]) / 2.0
    out[0, 3:] = poses25[MIDDLE_METACARPAL, 3:]
    return out
