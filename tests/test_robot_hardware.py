"""The hardware-adapter base (xrtk.robots.hardware.HardwareBackend): what every adapter gets from it."""

from __future__ import annotations

import sys
import types

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.hardware import GripperScale, HardwareBackend
from xrtk.types import RobotCommand, RobotDescription, RobotState


class Toy(HardwareBackend):
    """Two joints on a fake SDK ``toy_sdk``: records what the base asks of it."""

    plugin, sdk, extra = "toy", ("toy_sdk",), "toy"

    def __init__(self, fail_open: Exception | None = None):
        desc = RobotDescription("toy", ("a", "b"), np.full(2, -1.0), np.full(2, 1.0), np.ones(2))
        super().__init__(None, BuildContext(rate_hz=100.0), desc, np.array([1.0, np.inf]))
        self.fail_open = fail_open
        self.calls: list[str] = []
        self.q = np.array([0.1, 0.2])
        self.sent: list[np.ndarray] = []

    def _open(self, sdk):
        self.calls.append(f"open {sdk.__name__}")
        if self.fail_open is not None:
            raise self.fail_open

    def read(self):
        self._require()
        return RobotState(self._desc.joint_names, self.q.copy(), np.zeros(2))

    def _send(self, target, command):
        self.sent.append(target)
        return False

    def _hold(self):
        self.calls.append("hold")

    def _release(self):
        self.calls.append("release")


@pytest.fixture
def toy_sdk(monkeypatch):
    fake_sdks.install(monkeypatch, {"toy_sdk": types.ModuleType("toy_sdk")})


def test_the_sdk_is_imported_only_in_connect_and_its_absence_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "toy_sdk", None)
    r = Toy()
    assert r.description.joint_names == ("a", "b")
    with pytest.raises(MissingDependencyError, match=r'pip install "xrtk\[toy\]"'):
        r.connect()
    assert r.calls == []


def test_a_failing_open_is_released_and_named(toy_sdk):
    r = Toy(fail_open=OSError("bus off"))
    with pytest.raises(DeviceError, match=r"^toy: cannot connect: bus off$"):
        r.connect()
    assert r.calls == ["open toy_sdk", "release"] and not r.connected
    named = Toy(fail_open=DeviceError("toy: servo 3 is silent"))
    with pytest.raises(DeviceError, match=r"^toy: servo 3 is silent$"):
        named.connect()
    assert named.calls[-1] == "release"


def test_before_connect_write_is_an_error_and_hold_does_nothing(toy_sdk):
    r = Toy()
    with pytest.raises(DeviceError, match="toy: call connect\\(\\) first"):
        r.write(RobotCommand(("a", "b"), np.zeros(2)))
    r.hold()
    assert r.calls == []


def test_step_limit_and_resume_from_measured_after_a_hold(toy_sdk):
    r = Toy()
    r.connect()
    r.write(RobotCommand(("a", "b"), np.array([0.9, 0.9])))
    np.testing.assert_allclose(r.sent[-1], [0.1 + 0.01, 0.9])  # 1 rad/s at 100 Hz; b is not limited here
    r.write(RobotCommand(("a", "b"), np.zeros(2), hold=True))
    assert r.calls[-1] == "hold"
    r.q = np.array([-0.5, 0.0])  # moved by hand while holding
    r.write(RobotCommand(("a", "b"), np.array([-0.5, 0.0])))
    np.testing.assert_allclose(r.sent[-1], [-0.5, 0.0])  # no jump back towards the old target
    r.write(RobotCommand(("a", "b"), np.array([np.inf, np.nan])))
    np.testing.assert_allclose(r.sent[-1], [-0.5, 0.0])
    assert r.health() == {"step_clamps": 1, "non_finite_commands": 1}
    r.close()
    assert r.calls[-1] == "release" and not r.connected


def test_gripper_scale_maps_both_ways_and_clips():
    g = GripperScale(100.0, 0.0)  # 100 = open, 0 = closed (the R1-Lite's units)
    assert g.to_vendor(0.0) == 100.0 and g.to_vendor(0.0425) == 0.0 and g.to_vendor(1.0) == 0.0
    assert g.to_joint(50.0) == pytest.approx(0.02125) and g.to_joint(-5.0) == pytest.approx(0.0425)
    assert GripperScale(3.0, 3.0).to_joint(3.0) == 0.0  # no span: open
