"""XR source ``xrobotoolkit-sdk``: lazy import, a clear message when missing, frames from a stand-in module."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from xrtk.devices.xr_sdk import XRSdkSettings, XRSdkSource
from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.hookspecs import Kind

POSE = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]


def fake_sdk(**over) -> types.ModuleType:
    """A stand-in with the official module's getters (spec 4.4), returning fixed values."""
    m = types.ModuleType("xrobotoolkit_sdk")
    state = {"ts": 1733287634681000000, "inited": False, "closed": False}
    m.state = state
    m.init = lambda: state.__setitem__("inited", True)
    m.close = lambda: state.__setitem__("closed", True)
    m.get_time_stamp_ns = lambda: state["ts"]
    m.get_headset_pose = lambda: list(POSE)
    m.get_left_controller_pose = lambda: [-0.2, -0.3, -0.3, 0, 0, 0, 1]
    m.get_right_controller_pose = lambda: [0.2, -0.3, -0.3, 0, 0, 0, 1]
    m.get_left_trigger, m.get_right_trigger = (lambda: 0.25), (lambda: 0.75)
    m.get_left_grip, m.get_right_grip = (lambda: 1.0), (lambda: 0.0)
    m.get_left_axis, m.get_right_axis = (lambda: [0.1, -0.2]), (lambda: [0.0, 0.5])
    m.get_left_axis_click, m.get_right_axis_click = (lambda: True), (lambda: False)
    m.get_left_menu_button, m.get_right_menu_button = (lambda: False), (lambda: True)
    m.get_X_button, m.get_Y_button = (lambda: True), (lambda: False)
    m.get_A_button, m.get_B_button = (lambda: False), (lambda: True)
    m.get_left_hand_tracking_state = lambda: [list(POSE)] * 26
    m.get_right_hand_tracking_state = lambda: [list(POSE)] * 26
    m.get_left_hand_is_active, m.get_right_hand_is_active = (lambda: 1), (lambda: 0)
    m.is_body_data_available = lambda: True
    m.get_body_joints_pose = lambda: [list(POSE)] * 24
    m.get_body_joints_velocity = lambda: [[1, 2, 3, 4, 5, 6]] * 24
    m.get_body_joints_acceleration = lambda: [[7, 8, 9, 10, 11, 12]] * 24
    m.get_body_joints_timestamp = lambda: list(range(24))
    m.num_motion_data_available = lambda: 1
    m.get_motion_tracker_pose = lambda: [list(POSE)]
    m.get_motion_tracker_velocity = lambda: [[0.1] * 6]
    m.get_motion_tracker_acceleration = lambda: [[0.2] * 6]
    m.get_motion_tracker_serial_numbers = lambda: ["PC2310MLJ5050001"]
    for k, v in over.items():
        setattr(m, k, v)
    return m


@pytest.fixture
def sdk(monkeypatch):
    m = fake_sdk()
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", m)
    return m


def test_missing_module_gives_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", None)  # absent, even where the wheel is installed
    src = XRSdkSource(XRSdkSettings(), None)  # constructing never imports it
    with pytest.raises(MissingDependencyError, match=r"xrobotoolkit_sdk.*not installed.*xrtk\[sdk\].*Pybind"):
        src.connect()
    assert src.latest() is None
    src.close()


def test_registry_lists_it_as_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", None)  # absent, even where the wheel is installed
    from xrtk.registry import Registry

    info = Registry.discover().info(Kind.XR_SOURCE, "xrobotoolkit-sdk")
    assert info is not None and info.status == "active" and info.missing == ("xrobotoolkit_sdk",)


def test_frames_from_the_sdk(sdk):
    src = XRSdkSource(XRSdkSettings(), None)
    src.connect()
    assert sdk.state["inited"]
    f = src.latest()
    assert f.source == "xrobotoolkit-sdk" and f.device_stamp_ns == sdk.state["ts"] and f.seq == 1
    assert np.allclose(f.head.pose.to_array(), POSE)
    assert f.left.primary and not f.left.secondary and f.left.axis_click and f.left.grip == 1.0
    assert (
        f.right.secondary and f.right.menu and f.right.trigger == 0.75 and f.right.axis.tolist() == [0.0, 0.5]
    )
    assert f.left_hand.active and (f.left_hand.flags == 15).all() and not f.right_hand.active
    assert (f.right_hand.flags == 0).all()
    assert np.array_equal(f.body.linear_velocity[0], [1, 2, 3]) and np.array_equal(
        f.body.angular_acceleration[0], [10, 11, 12]
    )
    assert list(f.trackers) == ["PC2310MLJ5050001"]
    assert src.latest() is f  # same SDK timestamp: same frame, nothing re-read
    sdk.state["ts"] += 11_000_000
    assert src.latest().seq == 2
    src.close()
    assert sdk.state["closed"]


def test_no_data_yet_means_no_frame(monkeypatch):
    m = fake_sdk(get_time_stamp_ns=lambda: 0)
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", m)
    src = XRSdkSource(XRSdkSettings(), None)
    src.connect()
    assert src.latest() is None


def test_bad_values_from_the_sdk_are_dropped(monkeypatch):
    m = fake_sdk(
        get_headset_pose=lambda: [float("nan")] + POSE[1:],
        get_left_controller_pose=lambda: [0, 0, 0, 0, 0, 0, 0],  # before the first message: zeros
        get_body_joints_pose=lambda: [list(POSE)] * 23,
    )
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", m)
    src = XRSdkSource(XRSdkSettings(), None)
    src.connect()
    f = src.latest()
    assert f.head is None and f.left is None and f.right is not None and f.body is None
    assert src.health()["bad_input"] == {"nonfinite": 1, "untracked": 1, "joint_count": 1}


def test_a_getter_that_raises_keeps_the_previous_frame(sdk):
    src = XRSdkSource(XRSdkSettings(), None)
    src.connect()
    first = src.latest()

    def boom():
        raise RuntimeError("JSON parsing error")

    sdk.get_headset_pose = boom
    sdk.state["ts"] += 1
    assert src.latest() is first and src.health()["errors"] == 1


def test_init_failure_is_a_device_error(monkeypatch):
    def fail():
        raise RuntimeError("cannot reach 127.0.0.1:60061")

    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", fake_sdk(init=fail))
    with pytest.raises(DeviceError, match="PC service running"):
        XRSdkSource(XRSdkSettings(), None).connect()


def test_sdk_frames_pass_the_plausibility_limits(monkeypatch):
    """The same limits as the direct pico source: an absurd grip drops that controller, a teleport
    the head (speed check, on the frames' receive clock), each counted in health()["implausible"]."""
    head = {"pose": list(POSE)}
    m = fake_sdk(get_left_grip=lambda: 5.0, get_headset_pose=lambda: list(head["pose"]))
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", m)
    src = XRSdkSource(XRSdkSettings(), None)
    now = {"ns": 10**12}
    src._clock = lambda: now["ns"]
    src.connect()
    f = src.latest()
    assert f.left is None and f.right is not None and f.head is not None
    head["pose"] = [5.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]  # 5 m in 11 ms
    m.state["ts"] += 11_000_000
    now["ns"] += 11_000_000
    f = src.latest()
    assert f.seq == 2 and f.head is None and f.right is not None
    assert src.health()["implausible"] == {"grip": 2, "speed": 1}
    src.close()


def test_a_section_of_the_wrong_shape_is_dropped_alone(monkeypatch):
    m = fake_sdk(
        get_motion_tracker_pose=lambda: [POSE[:6]],  # 6 numbers: not a pose
        get_right_hand_tracking_state=lambda: [list(POSE)] * 25,
        get_left_axis=lambda: [0.1, -0.2, 0.3],
    )
    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", m)
    src = XRSdkSource(XRSdkSettings(), None)
    src.connect()
    f = src.latest()
    assert f.trackers == {} and f.right_hand is None and f.left is None
    assert f.head is not None and f.right is not None and f.left_hand is not None and f.body is not None
    assert src.health()["bad_input"] == {"joint_count": 3} and src.health()["errors"] == 0
