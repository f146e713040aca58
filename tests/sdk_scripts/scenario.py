"""What a loopback headset sends for the official-API check, and what every SDK function must return.

Shared by the tests of ``xrtk sdk-run`` (the compat module) and of ``xrtk pc-service`` (the real
``xrobotoolkit-sdk`` wheel): :func:`messages` builds the tracking payloads the headset app would
send, :func:`expected` the value each of the official module's getters must return for them (read
from the same text independently of any decoder: split at commas, ``float()``), plus the control
JSON and raw bytes the script sends back. :class:`StreamingHeadset` connects to a PC-side server,
streams the payloads until closed and records what it receives.

The payloads are two messages, because the official C SDK copies each state JSON into a 16352-byte
buffer (spec section 3.10: longer ones arrive truncated and are dropped as bad JSON): A carries
head, controllers and both hands, B the 24-joint body and three motion trackers; both carry the
same top-level ``timeStampNs``. The official module keeps each section's latest values, so after
one A and one B every getter has its value; an SDK that forgot a section absent from the newest
message fails the check.

With ``fixtures`` (the official demo's payloads in ../shared/fixtures/xrobotoolkit/) the head pose,
the controller poses and both hands are the recorded ones; without, generated ones.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Any

from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
from xrtk.devices.xrobotoolkit.encode import format_r
from xrtk.devices.xrobotoolkit.framing import Frame

SERIAL = "PA94100SDKCHECK01"
TIME_STAMP_NS = 1733287634681123456
BODY_TIME_STAMP_NS = 1733287634680000000
MOTION_TIME_STAMP_NS = 1733287634679000000
C_SDK_STATE_LIMIT = 16352  # bytes, NUL included (PXREADevStateJson.stateJson)
CONTROL = {"functionName": "CameraRecord", "value": json.dumps({"on": 1, "videoFps": 30})}
BLOB = bytes([0xAA, 0x55, 0x10, 0x00, 0xFF, 0xC3, 0x28, 0x7F])  # not UTF-8: binary safety shows

#: (axisX, axisY, axisClick, grip, trigger, primary, secondary, menu) per side: every button and
#: axis differs from its mirror and its neighbour, so a swapped mapping cannot pass
CONTROLS = {
    "left": (0.25, -0.5, False, 0.75, 0.125, True, False, True),
    "right": (-0.375, 0.625, True, 0.0625, 0.875, False, True, False),
}


def _quat(i: int, salt: float) -> tuple[float, float, float, float]:
    ax = (math.sin(i + salt), math.cos(2 * i + salt), 0.5)
    n = math.sqrt(sum(a * a for a in ax))
    half = 0.1 + 0.05 * i
    s = math.sin(half) / n
    return (ax[0] * s, ax[1] * s, ax[2] * s, math.cos(half))


def _pose_text(i: int, salt: float, base: tuple[float, float, float]) -> str:
    pos = (base[0] + 0.01 * i, base[1] - 0.02 * i, base[2] + 0.005 * i)
    return ",".join(format_r(v) for v in (*pos, *_quat(i, salt)))


def _vec_text(i: int, salt: float, single: bool) -> str:
    return ",".join(format_r(0.001 * (i + 1) * (k + 1) * salt, single) for k in range(6))


def _hand(i_side: int, active: int) -> dict[str, Any]:
    base = (-0.2 + 0.4 * i_side, -0.08, -0.3)
    joints = [{"p": _pose_text(j, 0.3 + i_side, base), "s": 15.0, "r": 0.01} for j in range(26)]
    return {"isActive": active, "count": 26, "scale": 1.0, "HandJointLocations": joints}


def _controller(side: str, pose: str) -> dict[str, Any]:
    ax, ay, click, grip, trig, prim, sec, menu = CONTROLS[side]
    return {
        "axisX": ax,
        "axisY": ay,
        "axisClick": click,
        "grip": grip,
        "trigger": trig,
        "primaryButton": prim,
        "secondaryButton": sec,
        "menuButton": menu,
        "pose": pose,
    }


def tracking_objects(fixtures: Path | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The two tracking objects (A: head, controllers, hands; B: body, motion), in the app's key order."""
    head = {"pose": _pose_text(0, 0.1, (0.0, 1.6, 0.0)), "status": 3}
    poses = {"left": _pose_text(1, 0.7, (-0.2, 1.2, -0.3)), "right": _pose_text(2, 0.9, (0.2, 1.2, -0.3))}
    hands = {"leftHand": _hand(0, 1), "rightHand": _hand(1, 0)}
    if fixtures is not None:
        head = json.loads((fixtures / "sample_unitydemo_head.json").read_text())
        ctrl = json.loads((fixtures / "sample_unitydemo_controller.json").read_text())
        poses = {side: ctrl[side]["pose"] for side in ("left", "right")}
        hands = json.loads((fixtures / "sample_unitydemo_hand.json").read_text())
        hands["rightHand"]["isActive"] = 0  # the two sides differ (the demo has both at 1)
    a = {
        "predictTime": 123456789.0,
        "appState": {"focus": True},
        "Head": head,
        "Controller": {side: _controller(side, poses[side]) for side in ("left", "right")},
        "Hand": hands,
        "timeStampNs": TIME_STAMP_NS,
        "Input": 1,
    }
    body = {
        "timeStampNs": BODY_TIME_STAMP_NS,  # the README's schema (the app 1.1.1 omits it)
        "joints": [
            {
                "p": _pose_text(j, 1.3, (0.0, 1.0, 0.0)),
                "t": 1733287634681000 + 1000 * j,
                "va": _vec_text(j, 1.0, False),
                "wva": _vec_text(j, -2.0, False),
            }
            for j in range(24)
        ],
    }
    motion = {
        "timeStampNs": MOTION_TIME_STAMP_NS,
        "joints": [
            {
                "p": _pose_text(k, 2.1, (0.1, 0.9, 0.1)),
                "va": _vec_text(k, 3.0, True),
                "wva": _vec_text(k, -4.0, True),
                "sn": f"PC2310MLJ51700{k:02d}",
            }
            for k in range(3)
        ],
        "len": 3,
    }
    b = {
        "predictTime": 123456789.0,
        "appState": {"focus": True},
        "Body": body,
        "Motion": motion,
        "timeStampNs": TIME_STAMP_NS,
        "Input": 1,
    }
    return a, b


def envelope_bytes(obj: dict[str, Any]) -> bytes:
    """The 0x6D payload: ``{"functionName":"Tracking","value":"<the object as a string>"}`` (compact)."""
    inner = json.dumps(obj, separators=(",", ":"))
    return json.dumps({"functionName": "Tracking", "value": inner}, separators=(",", ":")).encode()


def messages(fixtures: Path | None = None) -> list[bytes]:
    """The 0x6D payloads the headset streams (each below the C SDK's 16352-byte state buffer)."""
    out = [envelope_bytes(o) for o in tracking_objects(fixtures)]
    for m in out:
        assert len(m) < C_SDK_STATE_LIMIT, f"a {len(m)}-byte message would be truncated by the C SDK"
    return out


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split(",")]


def expected(fixtures: Path | None = None, serial: str = SERIAL) -> dict[str, Any]:
    """What the check script compares: ``functions`` (getter name -> value), ``device_id``,
    ``control_json`` and ``bytes_hex`` (sent back with device_control_json / send_bytes_to_device)."""
    a, b = tracking_objects(fixtures)
    c = a["Controller"]
    f: dict[str, Any] = {"get_headset_pose": _floats(a["Head"]["pose"])}
    for side in ("left", "right"):
        s = c[side]
        f[f"get_{side}_controller_pose"] = _floats(s["pose"])
        f[f"get_{side}_trigger"] = s["trigger"]
        f[f"get_{side}_grip"] = s["grip"]
        f[f"get_{side}_menu_button"] = s["menuButton"]
        f[f"get_{side}_axis"] = [s["axisX"], s["axisY"]]
        f[f"get_{side}_axis_click"] = s["axisClick"]
        hand = a["Hand"][f"{side}Hand"]
        f[f"get_{side}_hand_tracking_state"] = [_floats(j["p"]) for j in hand["HandJointLocations"]]
        f[f"get_{side}_hand_is_active"] = hand["isActive"]
    f["get_X_button"] = c["left"]["primaryButton"]
    f["get_Y_button"] = c["left"]["secondaryButton"]
    f["get_A_button"] = c["right"]["primaryButton"]
    f["get_B_button"] = c["right"]["secondaryButton"]
    f["get_time_stamp_ns"] = a["timeStampNs"]
    joints = b["Body"]["joints"]
    f["is_body_data_available"] = True
    f["get_body_joints_pose"] = [_floats(j["p"]) for j in joints]
    f["get_body_joints_velocity"] = [_floats(j["va"]) for j in joints]
    f["get_body_joints_acceleration"] = [_floats(j["wva"]) for j in joints]
    f["get_body_joints_timestamp"] = [j["t"] for j in joints]
    f["get_body_timestamp_ns"] = b["Body"]["timeStampNs"]
    trackers = b["Motion"]["joints"]
    f["num_motion_data_available"] = len(trackers)
    f["get_motion_tracker_pose"] = [_floats(t["p"]) for t in trackers]
    f["get_motion_tracker_velocity"] = [_floats(t["va"]) for t in trackers]
    f["get_motion_tracker_acceleration"] = [_floats(t["wva"]) for t in trackers]
    f["get_motion_tracker_serial_numbers"] = [t["sn"] for t in trackers]
    f["get_motion_timestamp_ns"] = b["Motion"]["timeStampNs"]
    return {
        "functions": f,
        "device_id": serial,
        "control_json": json.dumps(CONTROL, separators=(",", ":")),
        "bytes_hex": BLOB.hex(),
    }


def write_expected(path: Path, fixtures: Path | None = None, serial: str = SERIAL) -> Path:
    path.write_text(json.dumps(expected(fixtures, serial)))
    return path


class StreamingHeadset:
    """A loopback headset that streams :func:`messages` to ``host:port`` every ``period_s`` until closed.

    It identifies as ``serial``, sends a heartbeat first and every ``heartbeat_s``, and records
    every frame the PC sends (``frames(cmd)``; ``wait_for(cmd, payload)`` waits for one). The
    stream repeats because an SDK client may subscribe after the first messages went out; the
    values never change, so any later message is as good as the first.
    """

    def __init__(
        self,
        port: int,
        payloads: list[bytes],
        serial: str = SERIAL,
        host: str = "127.0.0.1",
        period_s: float = 0.02,
        heartbeat_s: float = 5.0,
    ):
        self.emulator = HeadsetEmulator(host, port, serial=serial)
        self.payloads = payloads
        self.period_s = period_s
        self.heartbeat_every = max(1, round(heartbeat_s / period_s))
        self.sent = 0
        self.error: Exception | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> StreamingHeadset:
        self.emulator.connect()
        self.emulator.heartbeat()
        self._thread = threading.Thread(target=self._stream, name="sdk-check-headset", daemon=True)
        self._thread.start()
        return self

    def _stream(self) -> None:
        rounds = 0
        while not self._stop.is_set():
            try:
                for p in self.payloads:
                    self.emulator.send_tracking(p)
                    self.sent += 1
                rounds += 1
                if rounds % self.heartbeat_every == 0:
                    self.emulator.heartbeat()
            except OSError as exc:  # the server closed the link: stop streaming, keep the reason
                self.error = exc
                return
            self._stop.wait(self.period_s)  # the stream's cadence (nothing waits on it)

    def frames(self, cmd: int) -> list[Frame]:
        return [fr for fr in list(self.emulator.received) if fr.cmd == cmd]

    def wait_for(self, cmd: int, payload: bytes, timeout: float = 30.0) -> Frame | None:
        return self.emulator.wait_received(lambda fr: fr.cmd == cmd and fr.payload == payload, timeout)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self.emulator.close()

    def __enter__(self) -> StreamingHeadset:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
