"""XR source ``xrobotoolkit-sdk``: for users who keep the official PC service, wraps its Python SDK.

The official ``xrobotoolkit_sdk`` module (XRoboToolkit-PC-Service-Pybind) talks gRPC to the
running "RoboticsServiceProcess", which talks to the headset. It keeps only the latest values
(polled here once per ``latest()`` call) and exposes no device id, no hand joint flags or radii
and no frame counter: a frame is new when ``get_time_stamp_ns()`` changes. Hand joint flags are
reported as 15 (all valid) when the hand is active, else 0; radii as 0. The module is imported
in ``connect()`` only, so ``xrtk list-plugins`` works without it and names what is missing.
The same validation as for the direct ``pico`` source applies (no NaN, unit quaternions).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.devices.xrobotoolkit.decode import sanitize_frame
from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.types import (
    BODY_JOINT_COUNT,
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
    "the official SDK is not on PyPI: build it from XR-Robotics/XRoboToolkit-PC-Service-Pybind and run "
    "the XRoboToolkit PC service; or use `type: pico` / `type: quest`, which need neither"
)


@dataclass
class XRSdkSettings:
    """Reading the official SDK. No connection settings: the SDK reads PXREASetting.ini from the working directory."""

    hands: bool = field(default=True, metadata={"doc": "read both hands (26 joints each)"})
    body: bool = field(default=True, metadata={"doc": "read the 24-joint body when the SDK has body data"})
    trackers: bool = field(default=True, metadata={"doc": "read PICO motion trackers"})
    quat_tolerance: float = field(
        default=0.02, metadata={"doc": "allowed deviation of |q| from 1", "min": 0.0}
    )


def _pose(a: Any) -> Pose:
    return Pose.from_array(np.asarray(a, dtype=float))


class XRSdkSource(XRSource):
    """Polls ``xrobotoolkit_sdk`` (the official pybind module) and builds XRFrames from its getters."""

    def __init__(self, settings: XRSdkSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.sdk: Any = None
        self.bad = BadInput(prefix="xrobotoolkit-sdk")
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
            except Exception:  # noqa: BLE001, S110 - closing a broken SDK must not raise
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
            frame = self._read(stamp)
        except Exception as exc:  # noqa: BLE001 - never let an SDK hiccup reach the loop
            self.errors += 1
            self.bad.add("json", f"SDK getter failed: {exc}")
            return self._frame
        self._stamp = stamp
        self.frames += 1
        frame.seq = self.frames
        self._frame = sanitize_frame(frame, self.bad, self.settings.quat_tolerance)
        return self._frame

    def _read(self, stamp: int) -> XRFrame:
        sdk, s = self.sdk, self.settings
        f = XRFrame(source="xrobotoolkit-sdk", recv_ns=time.monotonic_ns(), device_stamp_ns=stamp)
        f.head = HeadState(_pose(sdk.get_headset_pose()), 0)
        buttons = {
            "left": (sdk.get_X_button(), sdk.get_Y_button()),
            "right": (sdk.get_A_button(), sdk.get_B_button()),
        }
        for side in ("left", "right"):
            g = lambda name, side=side: getattr(sdk, name.format(side))()
            c = ControllerState(
                _pose(g("get_{}_controller_pose")),
                np.asarray(g("get_{}_axis"), dtype=float),
                bool(g("get_{}_axis_click")),
                float(g("get_{}_grip")),
                float(g("get_{}_trigger")),
                bool(buttons[side][0]),
                bool(buttons[side][1]),
                bool(g("get_{}_menu_button")),
            )
            setattr(f, side, c)
            if s.hands:
                poses = np.asarray(g("get_{}_hand_tracking_state"), dtype=float).reshape(-1, 7)
                active = bool(g("get_{}_hand_is_active"))
                if poses.shape[0] == HAND_JOINT_COUNT:
                    setattr(
                        f,
                        f"{side}_hand",
                        HandState(
                            poses,
                            np.full(HAND_JOINT_COUNT, 15 if active else 0),
                            np.zeros(HAND_JOINT_COUNT),
                            active,
                            1.0,
                            True,
                            f.recv_ns,
                        ),
                    )
                else:
                    self.bad.add("joint_count", f"{side} hand: {poses.shape[0]} joints")
        if s.body and sdk.is_body_data_available():
            poses = np.asarray(sdk.get_body_joints_pose(), dtype=float).reshape(-1, 7)
            va = np.asarray(sdk.get_body_joints_velocity(), dtype=float).reshape(-1, 6)
            wva = np.asarray(sdk.get_body_joints_acceleration(), dtype=float).reshape(-1, 6)
            ts = np.asarray(sdk.get_body_joints_timestamp(), dtype=np.int64)
            if (
                poses.shape[0] == BODY_JOINT_COUNT
                and va.shape[0] == wva.shape[0] == ts.shape[0] == BODY_JOINT_COUNT
            ):
                # the SDK passes the headset's va/wva strings through: va = linear vel + acc, wva = angular
                f.body = BodyState(poses, va[:, :3], va[:, 3:], wva[:, :3], wva[:, 3:], ts)
            else:
                self.bad.add("joint_count", f"body: {poses.shape[0]} joints")
        if s.trackers:
            n = int(sdk.num_motion_data_available())
            if n:
                poses = np.asarray(sdk.get_motion_tracker_pose(), dtype=float).reshape(-1, 7)
                vel = np.asarray(sdk.get_motion_tracker_velocity(), dtype=float).reshape(-1, 6)
                acc = np.asarray(sdk.get_motion_tracker_acceleration(), dtype=float).reshape(-1, 6)
                sns = list(sdk.get_motion_tracker_serial_numbers())
                for i in range(min(n, len(poses), len(vel), len(acc), len(sns))):
                    f.trackers[str(sns[i])] = TrackerState(
                        str(sns[i]), Pose.from_array(poses[i]), vel[i], acc[i]
                    )
        return f

    def health(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "errors": self.errors,
            "bad_input": self.bad.snapshot(),
            "sdk": None if self.sdk is None else getattr(self.sdk, "__file__", MODULE),
        }


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "xrobotoolkit-sdk",
            XRSdkSource,
            XRSdkSettings,
            "headset through the official XRoboToolkit PC service and its xrobotoolkit_sdk Python module "
            "(not on PyPI: built from XRoboToolkit-PC-Service-Pybind)",
            requires=(MODULE,),
        )
    ]
