"""base: stick mapping, deadzone, maximum speed and acceleration, stale stop and deadman."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.interfaces import BuildContext
from xrtk.plugins.base_teleop import BaseSettings, BaseTeleopMode, apply_deadzone
from xrtk.settings import from_dict
from xrtk.types import ControllerState, RobotCommand, RobotDescription, RobotState, XRFrame

DESC = RobotDescription("mobile", ("a",), np.zeros(1), np.ones(1), np.ones(1), base=True)
STATE = RobotState(("a",), np.zeros(1), np.zeros(1))


def sticks(left=(0.0, 0.0), right=(0.0, 0.0), grip=0.0) -> XRFrame:
    return XRFrame(
        left=ControllerState(axis=np.array(left, float), grip=grip),
        right=ControllerState(axis=np.array(right, float)),
    )


def make(**kw) -> BaseTeleopMode:
    return BaseTeleopMode(from_dict(BaseSettings, kw), BuildContext(description=DESC))


def tick(mode, frame, n=1):
    for _ in range(n):
        cmd = RobotCommand.empty(("a",))
        mode.update(frame, STATE, cmd, 1 / 90)
    return cmd.base_velocity


def test_mapping_and_max_speeds():
    m = make(max_linear_accel=0.0, max_angular_accel=0.0)
    np.testing.assert_allclose(tick(m, sticks(left=(0, 1))), [0.5, 0, 0])  # push forward: +vx
    np.testing.assert_allclose(tick(m, sticks(left=(1, 0))), [0, -0.5, 0])  # push right: move right (-vy)
    np.testing.assert_allclose(tick(m, sticks(right=(1, 0))), [0, 0, -1.0])  # right stick right: turn right
    v = tick(m, sticks(left=(1, 1)))
    assert np.hypot(v[0], v[1]) == pytest.approx(0.5)  # diagonal capped at the maximum speed


def test_deadzone():
    m = make(max_linear_accel=0.0, max_angular_accel=0.0, deadzone=0.2)
    np.testing.assert_array_equal(tick(m, sticks(left=(0.19, -0.15), right=(0.2, 0))), [0, 0, 0])
    assert tick(m, sticks(left=(0, 0.6)))[0] == pytest.approx(0.5 * 0.5)  # (0.6-0.2)/0.8
    np.testing.assert_allclose(apply_deadzone(np.array([1.0, -1.0, 0.2]), 0.2), [1, -1, 0])


def test_acceleration_limit():
    m = make(max_linear_accel=1.0)
    vs = [tick(m, sticks(left=(0, 1)))[0] for _ in range(60)]
    assert np.all(np.diff([0.0] + vs) <= 1.0 / 90 + 1e-12)
    assert vs[-1] == pytest.approx(0.5)


def test_stale_input_and_deadman_stop_at_once():
    m = make(deadman="left.grip")
    np.testing.assert_array_equal(tick(m, sticks(left=(0, 1), grip=0.0), 30), [0, 0, 0])  # deadman released
    v = tick(m, sticks(left=(0, 1), grip=1.0), 90)
    assert v[0] > 0.4
    np.testing.assert_array_equal(tick(m, None), [0, 0, 0])  # stale: zero now, not ramped down
    assert m.stops == 1
    tick(m, sticks(left=(0, 1), grip=1.0), 10)
    np.testing.assert_array_equal(tick(m, sticks(left=(0, 1), grip=0.0)), [0, 0, 0])
    assert m.owns_base and m.owned_joints == ()


def test_refuses_a_fixed_robot():
    with pytest.raises(ValueError, match="no mobile base"):
        BaseTeleopMode(
            BaseSettings(),
            BuildContext(description=RobotDescription("arm", ("a",), np.zeros(1), np.ones(1), np.ones(1))),
        )


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("axis", [(np.nan, 0.0), (0.0, np.inf), (1e300, 0.0), (-5.0, 0.0)])
def test_corrupt_stick_stops_and_the_next_frame_drives(side, axis):
    m = make(max_linear_accel=0.0, max_angular_accel=0.0)
    np.testing.assert_allclose(tick(m, sticks(left=(0, 1), right=(0.5, 0))), [0.5, 0, -(0.5 - 0.1) / 0.9])
    bad = sticks(left=axis) if side == "left" else sticks(left=(0, 1), right=axis)
    np.testing.assert_array_equal(tick(m, bad), [0, 0, 0])
    assert m.rejected == 1
    np.testing.assert_allclose(tick(m, sticks(left=(0, 1))), [0.5, 0, 0])
    assert np.isfinite(m.v).all()


@pytest.mark.parametrize("grip", [np.nan, np.inf, 1e300, -np.inf])
def test_corrupt_deadman_counts_as_released(grip):
    m = make(deadman="left.grip")
    np.testing.assert_array_equal(tick(m, sticks(left=(0, 1), grip=grip), 30), [0, 0, 0])
    assert tick(m, sticks(left=(0, 1), grip=1.0), 90)[0] > 0.4


def test_the_deadman_is_spelled_like_the_buttons():
    from xrtk.errors import ConfigError
    from xrtk.plugins.base_teleop import BaseSettings
    from xrtk.settings import from_dict

    assert from_dict(BaseSettings, {"deadman": "right.trigger"}).deadman == "right.trigger"
    assert from_dict(BaseSettings, {"deadman": None}).deadman is None
    for old in ("left_grip", "none"):
        with pytest.raises(ConfigError, match=r"deadman: .* choose one of: left\.grip"):
            from_dict(BaseSettings, {"deadman": old})
