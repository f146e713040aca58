"""The official ``xrobotoolkit_sdk`` module's 38 functions, in pure Python, on xrtk's headset server.

For machines where the official wheel (``xrobotoolkit-sdk``, a compiled ``libPXREARobotSDK``
client of the C++/Qt PC service) does not exist or will not load: ``init()`` starts xrtk's
:class:`~xrtk.devices.xrobotoolkit.server.HeadsetServer` in a background thread and the headset app
connects to it exactly as it connects to the official PC service (TCP 63901, discovery on UDP
29888); no PC service runs. ``xrtk sdk-run SCRIPT`` runs an unchanged script that does
``import xrobotoolkit_sdk`` with this module in its place; it can also be imported directly
(``import xrtk.compat.xrobotoolkit_sdk as xrt``).

Same API as the official module (../shared/spec/xrobotoolkit-sdk-api.md): every getter returns
the latest value as plain Python lists, floats, bools and ints (poses ``[x, y, z, qx, qy, qz,
qw]``, 26 hand joints, 24 body joints, one row per motion tracker), the headset's raw values (no
frame conversion); all zeros (quaternions included) and False before data arrives; a section the
newest message lacks keeps its previous values (``is_body_data_available()`` stays True once a
body was seen). Body ``velocity``/``acceleration`` rows are the headset's ``va``/``wva`` strings
as sent (linear velocity + linear acceleration / angular velocity + angular acceleration, spec
3.7; the official docstrings misname them), motion trackers' likewise (linear + angular velocity /
linear + angular acceleration). ``device_control_json(dev_id, json)`` sends the JSON text unchanged
as a 0x5F frame, ``send_bytes_to_device(dev_id, data)`` the bytes as a 0x71 frame; both return 0
(``dev_id`` "" addresses the headset whose values the getters return).

Beyond the official module:

* ``is_connected()``: whether the headset whose values the getters return is connected;
  ``get_device_serial()``: its serial ("" before any headset identified);
  ``get_link_rtt_ms()``: its last ``timeTest`` round trip in ms (None until measured).
* One headset drives the values, sticky (the first to send tracking, or ``XRTK_SDK_SERIAL``);
  the official module mixes every connected headset's messages into one set of values.
* xrtk's checks apply: a section with NaN, a non-unit quaternion, implausible values or a wrong
  joint count is dropped (the previous values stay), where the official module takes anything;
  a hand joint whose flags say its orientation is not valid reads the identity quaternion, not
  zeros; at most 3 motion trackers, counted by the message's ``len`` (the official module counts
  the ``joints`` array, whose entries past ``len`` are stale).
* Errors are one line: ``init()`` raises RuntimeError("PXREAInit failed: <why>") when the port
  is taken or a setting is bad (the official init never fails); ``device_control_json`` raises
  RuntimeError for text that is not JSON (as the official one does) and, like a failed send of the
  official one, when no headset with that serial is connected (the official service drops such a
  message silently) or the frame exceeds what the headset app can receive (64497 bytes).
  ``send_bytes_to_device`` is binary-safe (the official service re-encodes the bytes as UTF-8).
* ``init()`` starts from zeros (a second ``init()`` without ``close()`` does nothing); values
  stay readable after ``close()``.

Settings (environment variables, read by ``init()``; the defaults are the official service's):

====================== ================ =====================================================
``XRTK_SDK_BIND``      ``0.0.0.0``      address the headset server listens on
``XRTK_SDK_PORT``      ``63901``        its TCP port (the app's fixed port; 0 = any free one)
``XRTK_SDK_ALLOW``     (any)            comma-separated IPs / CIDR networks headsets may come from
``XRTK_SDK_SERIALS``   (any)            comma-separated headset serials that are accepted
``XRTK_SDK_SERIAL``    (first to send)  the only serial whose values the getters return
``XRTK_SDK_DISCOVERY`` ``1``            ``0``: do not announce this PC on UDP 29888
``XRTK_SDK_PORT_FILE`` (none)           write the bound TCP port to this file after ``init()``
====================== ================ =====================================================
"""

from __future__ import annotations

import json
import os
import threading
from typing import Any

import msgspec

from xrtk.devices.xrobotoolkit.framing import (
    CMD_BYTES_TO_DEVICE,
    CMD_CONTROL_JSON,
    CMD_STATE_JSON,
    HEADSET_MAX_PAYLOAD,
    Frame,
)
from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings
from xrtk.errors import DeviceError
from xrtk.types import BodyState, ControllerState, HandState, HeadState, TrackerState, XRFrame
from xrtk.xrframe import body_to_wire

__all__ = [
    "close",
    "device_control_json",
    "get_A_button",
    "get_B_button",
    "get_X_button",
    "get_Y_button",
    "get_body_joints_acceleration",
    "get_body_joints_pose",
    "get_body_joints_timestamp",
    "get_body_joints_velocity",
    "get_body_timestamp_ns",
    "get_device_serial",
    "get_headset_pose",
    "get_left_axis",
    "get_left_axis_click",
    "get_left_controller_pose",
    "get_left_grip",
    "get_left_hand_is_active",
    "get_left_hand_tracking_state",
    "get_left_menu_button",
    "get_left_trigger",
    "get_link_rtt_ms",
    "get_motion_timestamp_ns",
    "get_motion_tracker_acceleration",
    "get_motion_tracker_pose",
    "get_motion_tracker_serial_numbers",
    "get_motion_tracker_velocity",
    "get_right_axis",
    "get_right_axis_click",
    "get_right_controller_pose",
    "get_right_grip",
    "get_right_hand_is_active",
    "get_right_hand_tracking_state",
    "get_right_menu_button",
    "get_right_trigger",
    "get_time_stamp_ns",
    "init",
    "is_body_data_available",
    "is_connected",
    "num_motion_data_available",
    "send_bytes_to_device",
]

ENV_PREFIX = "XRTK_SDK_"
MAX_TRACKERS = 3  # the official module's fixed arrays
HAND_JOINTS = 26
BODY_JOINTS = 24


# ---- the stamps the xrtk decoder does not keep: Body.timeStampNs and Motion.timeStampNs -----------
class _Stamped(msgspec.Struct):
    timeStampNs: int | None = None


class _Sections(msgspec.Struct):
    Body: _Stamped | None = None
    Motion: _Stamped | None = None


class _Envelope(msgspec.Struct):
    value: str = ""


_ENVELOPE = msgspec.json.Decoder(_Envelope)
_SECTIONS = msgspec.json.Decoder(_Sections)
_STAMP_KEY = b'timeStampNs\\"'  # as it appears inside the double-encoded value


def section_stamps(payload: bytes) -> tuple[int | None, int | None]:
    """``Body.timeStampNs`` and ``Motion.timeStampNs`` of a tracking payload (None: absent).

    The headset app 1.1.1 writes neither (only the README's schema has them); a payload with no
    ``timeStampNs`` beyond the top-level one is not decoded at all."""
    if payload.count(_STAMP_KEY) < 2:
        return None, None
    try:
        s = _SECTIONS.decode(_ENVELOPE.decode(payload).value)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None, None  # the decoder counts the bad payload; nothing to take from it here
    return (
        s.Body.timeStampNs if s.Body is not None else None,
        s.Motion.timeStampNs if s.Motion is not None else None,
    )


# ---- the latest values ---------------------------------------------------------------------------
class _Latest:
    """The newest value of each section, written by the server thread, read by the getters.

    Each section is replaced whole (one reference to a read-only xrtk section object), so a getter
    reading one section never sees two messages mixed."""

    def __init__(self) -> None:
        self.head: HeadState | None = None
        self.controllers: dict[str, ControllerState | None] = {"left": None, "right": None}
        self.hands: dict[str, HandState | None] = {"left": None, "right": None}
        self.body: BodyState | None = None
        self.trackers: tuple[TrackerState, ...] = ()
        self.stamp_ns = 0
        self.body_stamp_ns = 0
        self.motion_stamp_ns = 0

    def take(self, f: XRFrame) -> None:
        if f.head is not None:
            self.head = f.head
        for side in ("left", "right"):
            c, h = f.controller(side), f.hand(side)
            if c is not None:
                self.controllers[side] = c
            if h is not None:
                self.hands[side] = h
        if f.body is not None:
            self.body = f.body
        if f.trackers:
            self.trackers = tuple(f.trackers.values())[:MAX_TRACKERS]
        if f.device_stamp_ns:
            self.stamp_ns = int(f.device_stamp_ns)


class _Session:
    """One ``init()`` .. ``close()``: the server and the values it feeds."""

    def __init__(self, settings: ServerSettings, port_file: str) -> None:
        self.latest = _Latest()
        self.server = HeadsetServer(settings, on_frame=self._on_frame, on_raw=self._on_raw)
        self.port_file = port_file

    def start(self) -> None:
        self.server.start()
        if self.port_file:
            try:
                tmp = f"{self.port_file}.tmp{os.getpid()}"
                with open(tmp, "w", encoding="ascii") as f:
                    f.write(f"{self.server.port}\n")
                os.replace(tmp, self.port_file)  # readers never see a half-written file
            except OSError as exc:
                self.server.stop()
                raise OSError(f"{ENV_PREFIX}PORT_FILE={self.port_file!r}: {exc.strerror or exc}") from None

    def _drives(self, serial: str) -> bool:
        driver = self.server.selected_serial()
        return driver is None or driver == serial

    def _on_raw(self, serial: str, fr: Frame, recv_ns: int) -> None:
        if fr.cmd != CMD_STATE_JSON or not self._drives(serial):
            return
        body_ns, motion_ns = section_stamps(fr.payload)
        if body_ns is not None:
            self.latest.body_stamp_ns = body_ns
        if motion_ns is not None:
            self.latest.motion_stamp_ns = motion_ns

    def _on_frame(self, serial: str, frame: XRFrame) -> None:
        if self.server.selected_serial() == serial:
            self.latest.take(frame)

    def headset(self) -> dict[str, Any] | None:
        """The connected headset whose values the getters return (the driving one, else the first
        identified one while none drives), or None."""
        identified = [h for h in self.server.headsets() if h["serial"]]
        driver = self.server.selected_serial()
        if driver is not None:
            return next((h for h in identified if h["serial"] == driver), None)
        return identified[0] if identified else None


_lock = threading.Lock()
_session: _Session | None = None
_latest = _Latest()  # what the getters read (the session's, or zeros before the first init)


def _env_list(name: str) -> list[str]:
    return [v.strip() for v in os.environ.get(ENV_PREFIX + name, "").split(",") if v.strip()]


def settings_from_env() -> tuple[ServerSettings, str]:
    """The server settings and the port file from ``XRTK_SDK_*``; ValueError (one line) for a bad value."""
    env = os.environ
    port_text = env.get(ENV_PREFIX + "PORT", "63901").strip()
    if not (port_text.isascii() and port_text.isdigit()) or int(port_text) > 65535:
        raise ValueError(f"{ENV_PREFIX}PORT={port_text!r}: not a TCP port (0-65535)")
    discovery = env.get(ENV_PREFIX + "DISCOVERY", "1").strip().lower()
    if discovery not in ("0", "1", "true", "false", "yes", "no", "on", "off"):
        raise ValueError(f"{ENV_PREFIX}DISCOVERY={discovery!r}: use 1 or 0")
    settings = ServerSettings(
        bind=env.get(ENV_PREFIX + "BIND", "0.0.0.0").strip() or "0.0.0.0",
        port=int(port_text),
        serial=env.get(ENV_PREFIX + "SERIAL", "").strip(),
        allow_serials=_env_list("SERIALS"),
        allow_addresses=_env_list("ALLOW"),  # ServerSettings refuses what is not an IP or network
        discovery=discovery in ("1", "true", "yes", "on"),
    )
    return settings, env.get(ENV_PREFIX + "PORT_FILE", "")


# ---- lifecycle -----------------------------------------------------------------------------------
def init() -> None:
    """Start the headset server (settings: ``XRTK_SDK_*``); RuntimeError("PXREAInit failed: ...") if it cannot."""
    global _session, _latest
    with _lock:
        if _session is not None:
            return
        try:
            settings, port_file = settings_from_env()
            session = _Session(settings, port_file)
            session.start()
        except (ValueError, DeviceError, OSError) as exc:
            raise RuntimeError(f"PXREAInit failed: {exc}") from None
        _session, _latest = session, session.latest


def close() -> None:
    """Stop the headset server (the values stay readable)."""
    global _session
    with _lock:
        session, _session = _session, None
    if session is not None:
        session.server.stop()


# ---- beyond the official API ---------------------------------------------------------------------
def is_connected() -> bool:
    """Whether the headset whose values the getters return is connected now."""
    s = _session
    return s is not None and s.headset() is not None


def get_device_serial() -> str:
    """The serial of the headset whose values the getters return ("" before one identified)."""
    s = _session
    if s is None:
        return ""
    h = s.headset()
    return h["serial"] if h is not None else (s.server.selected_serial() or "")


def get_link_rtt_ms() -> float | None:
    """That headset's last link round trip (the ``timeTest`` probe, every second), None until measured."""
    s = _session
    h = s.headset() if s is not None else None
    return None if h is None or h["rtt_ms"] is None else float(h["rtt_ms"])


# ---- head and controllers ------------------------------------------------------------------------
def _zeros(n: int) -> list[float]:
    return [0.0] * n


def _controller(side: str) -> ControllerState | None:
    return _latest.controllers[side]


def get_headset_pose() -> list[float]:
    h = _latest.head
    return _zeros(7) if h is None else h.pose.to_array().tolist()


def _pose_of(side: str) -> list[float]:
    c = _controller(side)
    return _zeros(7) if c is None else c.pose.to_array().tolist()


def get_left_controller_pose() -> list[float]:
    return _pose_of("left")


def get_right_controller_pose() -> list[float]:
    return _pose_of("right")


def _value(side: str, field: str) -> Any:
    c = _controller(side)
    return None if c is None else getattr(c, field)


def _float(side: str, field: str) -> float:
    v = _value(side, field)
    return 0.0 if v is None else float(v)


def _bool(side: str, field: str) -> bool:
    return bool(_value(side, field))


def get_left_trigger() -> float:
    return _float("left", "trigger")


def get_right_trigger() -> float:
    return _float("right", "trigger")


def get_left_grip() -> float:
    return _float("left", "grip")


def get_right_grip() -> float:
    return _float("right", "grip")


def get_left_menu_button() -> bool:
    return _bool("left", "menu")


def get_right_menu_button() -> bool:
    return _bool("right", "menu")


def _axis(side: str) -> list[float]:
    c = _controller(side)
    return _zeros(2) if c is None else [float(v) for v in c.axis]


def get_left_axis() -> list[float]:
    return _axis("left")


def get_right_axis() -> list[float]:
    return _axis("right")


def get_left_axis_click() -> bool:
    return _bool("left", "axis_click")


def get_right_axis_click() -> bool:
    return _bool("right", "axis_click")


def get_X_button() -> bool:
    return _bool("left", "primary")


def get_Y_button() -> bool:
    return _bool("left", "secondary")


def get_A_button() -> bool:
    return _bool("right", "primary")


def get_B_button() -> bool:
    return _bool("right", "secondary")


def get_time_stamp_ns() -> int:
    return _latest.stamp_ns


# ---- hands ---------------------------------------------------------------------------------------
def _rows(n: int, width: int) -> list[list[float]]:
    return [_zeros(width) for _ in range(n)]


def _hand_state(side: str) -> list[list[float]]:
    h = _latest.hands[side]
    return _rows(HAND_JOINTS, 7) if h is None else h.poses.tolist()


def get_left_hand_tracking_state() -> list[list[float]]:
    return _hand_state("left")


def get_right_hand_tracking_state() -> list[list[float]]:
    return _hand_state("right")


def _hand_active(side: str) -> int:
    h = _latest.hands[side]
    return 0 if h is None else int(bool(h.active))


def get_left_hand_is_active() -> int:
    return _hand_active("left")


def get_right_hand_is_active() -> int:
    return _hand_active("right")


# ---- body ----------------------------------------------------------------------------------------
def is_body_data_available() -> bool:
    return _latest.body is not None


def get_body_joints_pose() -> list[list[float]]:
    b = _latest.body
    return _rows(BODY_JOINTS, 7) if b is None else b.poses.tolist()


def get_body_joints_velocity() -> list[list[float]]:
    """The headset's ``va`` rows: linear velocity (3) + linear acceleration (3) per joint."""
    b = _latest.body
    return _rows(BODY_JOINTS, 6) if b is None else body_to_wire(b)[0].tolist()


def get_body_joints_acceleration() -> list[list[float]]:
    """The headset's ``wva`` rows: angular velocity (3) + angular acceleration (3) per joint."""
    b = _latest.body
    return _rows(BODY_JOINTS, 6) if b is None else body_to_wire(b)[1].tolist()


def get_body_joints_timestamp() -> list[int]:
    b = _latest.body
    return [0] * BODY_JOINTS if b is None else [int(t) for t in b.timestamps]


def get_body_timestamp_ns() -> int:
    return _latest.body_stamp_ns


# ---- motion trackers -----------------------------------------------------------------------------
def num_motion_data_available() -> int:
    return len(_latest.trackers)


def get_motion_tracker_pose() -> list[list[float]]:
    return [t.pose.to_array().tolist() for t in _latest.trackers]


def get_motion_tracker_velocity() -> list[list[float]]:
    """Per tracker its ``va``: linear velocity (3) + angular velocity (3)."""
    return [t.velocity.tolist() for t in _latest.trackers]


def get_motion_tracker_acceleration() -> list[list[float]]:
    """Per tracker its ``wva``: linear acceleration (3) + angular acceleration (3)."""
    return [t.acceleration.tolist() for t in _latest.trackers]


def get_motion_tracker_serial_numbers() -> list[str]:
    return [t.serial for t in _latest.trackers]


def get_motion_timestamp_ns() -> int:
    return _latest.motion_stamp_ns


# ---- to the headset ------------------------------------------------------------------------------
def _send(what: str, dev_id: str, cmd: int, payload: bytes) -> int:
    s = _session
    if s is None:
        raise RuntimeError(f"{what} failed: init() was not called (or close() was)")
    if len(payload) > HEADSET_MAX_PAYLOAD:
        raise RuntimeError(
            f"{what} failed: {len(payload)} bytes exceed the headset app's {HEADSET_MAX_PAYLOAD}-byte limit"
        )
    if not s.server.send_frame(cmd, payload, dev_id or None):  # "": the headset the getters follow
        connected = ", ".join(s.server.serials()) or "none"
        raise RuntimeError(f"{what} failed: no headset {dev_id!r} is connected (connected: {connected})")
    return 0


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def device_control_json(dev_id: str, json_str: str, /) -> int:
    """Send ``json_str`` (valid JSON, sent unchanged) to the headset ``dev_id`` as a 0x5F frame; 0 when queued."""
    if not isinstance(dev_id, str) or not isinstance(json_str, str):
        raise TypeError("device_control_json(dev_id: str, json_str: str)")
    try:
        json.loads(json_str, parse_constant=_no_constant)
    except ValueError as exc:
        raise RuntimeError(f"device_control_json: not JSON: {exc}") from None
    return _send("device_control_json", dev_id, CMD_CONTROL_JSON, json_str.encode("utf-8"))


def send_bytes_to_device(dev_id: str, data: bytes, /) -> int:
    """Send ``data`` unchanged (binary-safe) to the headset ``dev_id`` as a 0x71 frame; 0 when queued."""
    if not isinstance(dev_id, str) or not isinstance(data, (bytes, bytearray)):
        raise TypeError("send_bytes_to_device(dev_id: str, data: bytes)")
    return _send("send_bytes_to_device", dev_id, CMD_BYTES_TO_DEVICE, bytes(data))
