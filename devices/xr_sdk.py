"""XR source ``xrobotoolkit-sdk``: for users who keep the official PC service, wraps its Python SDK.

The official ``xrobotoolkit_sdk`` module (XRoboToolkit-PC-Service-Pybind) talks gRPC to the
running "RoboticsServiceProcess", which talks to the headset. It keeps only the latest values
(polled here once per ``latest()`` call) and exposes no device id, no hand joint flags or radii
and no frame counter: a frame is new when ``get_time_stamp_ns()`` changes. Hand joint flags are
reported as 15 (all valid) when the hand is active, else 0; radii as 0. The module is imported
in ``connect()`` only, so ``xrtk list-plugins`` works without it and names what is missing.
The same validation as for the direct ``pico`` source applies (no NaN, unit quaternions, the
plausibility limits and the speed check of :mod:`xrtk.plausibility`, counted in ``implausible``).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk import xrframe
from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.devices.xrobotoolkit.decode import sanitize_frame
from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.plausibility import KindCounter, PlausibilityChecker, PlausibilityLimits
from xrtk.settings import setting
from xrtk.types import (
    HAND_JOINT_COUNT,
    BodyState,
    ControllerState,
    HandState,
    HeadState,
    Pose,
    TrackerState,
    XRFrame,
)

MODULE = "xrobotoolkit_sdk"
INSTALL_HINT = (
    "pip install 'xrtk[sdk]' (the official xrobotoolkit-sdk wheel of XR-Robotics/XRoboToolkit-PC-Service-Pybind) "
    "and run the XRoboToolkit PC service or `xrtk pc-service`; or use `type: pico` / `type: quest`, which need neither"
)


@dataclass
class XRSdkSettings:
    """Reading the official SDK. No connection settings: the SDK reads PXREASetting.ini from the working directory."""

    hands: bool = setting(True, "read both hands (26 joints each)")
    body: bool = setting(True, "read the 24-joint body when the SDK has body data")
    trackers: bool = setting(True, "read PICO motion trackers")
    quat_tolerance: float = setting(0.02, "allowed deviation of |q| from 1", min=0.0)
    limits: PlausibilityLimits = setting(
        factory=PlausibilityLimits, doc="plausibility limits on the SDK's values (docs/xr-protocol.md)"
    )


def _pose(a: Any, what: str) -> Pose:
    return xrframe.pose7(np.asarray(a, dtype=float), what)


class XRSdkSource(XRSource):
    """Polls ``xrobotoolkit_sdk`` (the official pybind module) and builds XRFrames from its getters.

    Each new message (a new ``get_time_stamp_ns()``) is read into a frame by :mod:`xrtk.xrframe`;
    a section of the wrong shape is dropped (``joint_count``), then the frame passes the same checks
    as a direct ``pico`` source's: finite values, unit quaternions (``bad_input``) and the
    plausibility limits with the speed check (``implausible``)."""

    def __init__(self, settings: XRSdkSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.sdk: Any = None
        self.bad = BadInput(prefix="xrobotoolkit-sdk")
        self.implausible = KindCounter(IMPLAUSIBLE_KINDS, self.bad.log, "xrobotoolkit-sdk: implausible")
        self.checker = PlausibilityChecker(settings.limits, self.implausible)
        self._clock = time.monotonic_ns  # the frames' recv_ns (replaceable in tests)
        self._frame: XRFrame | None = None
        self._stamp = None
        self.frames = 0
        self.errors = 0

    def connect(self) -> None:
        try:
            self.sdk = importlib.import_module(MODULE)
        except ImportError:
            err = MissingDependencyError(MODULE, None, "the xrobotoolkit-sdk XR source")
            err.args = (
                (
                    f"the xrobotoolkit-sdk XR source needs the Python module '{MODULE}', which is not installed: "
                    f"{INSTALL_HINT}"
                ),
            )
            raise err from None
        try:
            self.sdk.init()
        except Exception as exc:  # noqa: BLE001 - a pybind error of any type
            raise DeviceError(
                f"xrobotoolkit-sdk: init() failed ({exc}); is the XRoboToolkit PC service running?"
            ) from None

    def close(self) -> None:
        if self.sdk is not None:
            try:
                self.sdk.close()
            except Exception:  # noqa: BLE001 - closing a broken SDK must not raise
                pass
            self.sdk = None

    def latest(self) -> XRFrame | None:
        sdk = self.sdk
        if sdk is None:
            return None
        try:
            stamp = int(sdk.get_time_stamp_ns())
        except Exception:  # noqa: BLE001
            self.errors += 1
            return self._frame
        if stamp == 0 or stamp == self._stamp:
            return self._frame
        try:
            frame = self._read(stamp, self.frames + 1)
        except Exception as exc:  # noqa: BLE001 - never let an SDK hiccup reach the loop
            self.errors += 1
            self.bad.add("json", f"SDK getter failed: {exc}")
            return self._frame
        self._stamp = stamp
        self.frames += 1
        checked = self.checker.check(sanitize_frame(frame, self.bad, self.settings.quat_tolerance))
        if checked is not None:
            self._frame = checked
        return self._frame

    def _read(self, stamp: int, seq: int) -> XRFrame:
        s = self.settings
        recv_ns = self._clock()
        parts: dict[str, Any] = {"head": self._section("head", self._head)}
        for side in ("left", "right"):
            parts[side] = self._section(side, self._controller, side)
            if s.hands:
                parts[f"{side}_hand"] = self._section(f"{side} hand", self._hand, side, recv_ns)
        if s.body and self.sdk.is_body_data_available():
            parts["body"] = self._section("body", self._body)
        trackers = self._trackers() if s.trackers else []
        return xrframe.frame(
            **parts,
            trackers=trackers,
            source="xrobotoolkit-sdk",
            recv_ns=recv_ns,
            device_stamp_ns=stamp,
            seq=seq,
        )

    def _section(self, what: str, read, *args):
        """A section read by ``read(*args)``, or None (counted as ``joint_count``) if its shape is wrong."""
        try:
            return read(*args)
        except xrframe.FrameLayoutError as exc:
            self.bad.add("joint_count", f"{what}: {exc}")
            return None

    def _get(self, name: str, side: str) -> Any:
        return getattr(self.sdk, name.format(side))()

    def _head(self) -> HeadState:
        return xrframe.head(_pose(self.sdk.get_headset_pose(), "head"), 0)  # the SDK has no status

    def _controller(self, side: str) -> ControllerState:
        sdk, g = self.sdk, self._get
        primary, secondary = (
            (sdk.get_X_button(), sdk.get_Y_button())
            if side == "left"
            else (sdk.get_A_button(), sdk.get_B_button())
        )
        return xrframe.controller(
            _pose(g("get_{}_controller_pose", side), side),
            np.asarray(g("get_{}_axis", side), dtype=float),
            bool(g("get_{}_axis_click", side)),
            float(g("get_{}_grip", side)),
            float(g("get_{}_trigger", side)),
            bool(primary),
            bool(secondary),
            bool(g("get_{}_menu_button", side)),
            what=side,
        )

    def _hand(self, side: str, recv_ns: int) -> HandState:
        """The SDK has no joint flags or radii: flags 15 (all valid) for an active hand, else 0."""
        active = bool(self._get("get_{}_hand_is_active", side))
        return xrframe.hand(
            np.asarray(self._get("get_{}_hand_tracking_state", side), dtype=float),
            np.full(HAND_JOINT_COUNT, 15 if active else 0, dtype=np.int64),
            active=active,
            updated_ns=recv_ns,
            what=f"{side}_hand",
        )

    def _body(self) -> BodyState:
        # the SDK passes the headset's va/wva rows through (its docstrings misname them; spec 3.7)
        sdk = self.sdk
        return xrframe.body_from_wire(
            np.asarray(sdk.get_body_joints_pose(), dtype=float),
            np.asarray(sdk.get_body_joints_velocity(), dtype=float),
            np.asarray(sdk.get_body_joints_acceleration(), dtype=float),
            np.asarray(sdk.get_body_joints_timestamp(), dtype=np.int64),
        )

    def _trackers(self) -> list[TrackerState]:
        sdk = self.sdk
        n = int(sdk.num_motion_data_available())
        if not n:
            return []
        poses = np.asarray(sdk.get_motion_tracker_pose(), dtype=float)
        vel = np.asarray(sdk.get_motion_tracker_velocity(), dtype=float)
        acc = np.asarray(sdk.get_motion_tracker_acceleration(), dtype=float)
        sns = [str(sn) for sn in sdk.get_motion_tracker_serial_numbers()]
        out = []
        for i in range(min(n, len(poses), len(vel), len(acc), len(sns))):
            t = self._section(f"tracker {sns[i]}", self._tracker, sns[i], poses[i], vel[i], acc[i])
            if t is not None:
                out.append(t)
        return out

    @staticmethod
    def _tracker(serial: str, pose: Any, velocity: Any, acceleration: Any) -> TrackerState:
        return xrframe.tracker(serial, _pose(pose, f"tracker {serial}"), velocity, acceleration)

    def health(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "errors": self.errors,
            "bad_input": self.bad.snapshot(),
            "implausible": self.implausible.snapshot(),
            "sdk": None if self.sdk is None else getattr(self.sdk, "__file__", MODULE),
        }


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "xrobotoolkit-sdk",
            XRSdkSource,
            XRSdkSettings,
            "headset through the official xrobotoolkit_sdk Python module (the xrobotoolkit-sdk wheel) and "
            "a PC service (the official one or `xrtk pc-service`)",
            requires=(MODULE,),
            extra="sdk",
        )
    ]
