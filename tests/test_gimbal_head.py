"""head-gimbal: follows yaw and pitch, ignores roll, neutral pose, limits, velocity limit, prediction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrtk.errors import ConfigError
from xrtk.interfaces import BuildContext
from xrtk.plugins.head_gimbal import HeadGimbalMode, HeadGimbalSettings, gaze_angles
from xrtk.settings import from_dict
from xrtk.types import (
    ControllerState,
    HeadState,
    Pose,
    RobotCommand,
    RobotDescription,
    RobotState,
    XRFrame,
    axis_angle_matrix,
    matrix_to_quat,
    quat_to_matrix,
)

DESC = RobotDescription(
    "head",
    ("yaw", "pitch", "other"),
    np.array([-1.5, -0.8, -1]),
    np.array([1.5, 0.8, 1]),
    np.array([3.0, 3.0, 1.0]),
    head=("yaw", "pitch"),
)


def head(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t_ns=0, button=False) -> XRFrame:
    """OpenXR head: yaw about +Y (up), pitch about +X (positive = looking up), roll about +Z (backward)."""
    r = (
        axis_angle_matrix((0, 1, 0), math.radians(yaw_deg))
        @ axis_angle_matrix((1, 0, 0), math.radians(pitch_deg))
        @ axis_angle_matrix((0, 0, 1), math.radians(roll_deg))
    )
    return XRFrame(
        head=HeadState(Pose(np.zeros(3), matrix_to_quat(r)), 3),
        recv_ns=t_ns,
        right=ControllerState(secondary=button),
    )


def run(mode, frames, dt=1 / 90):
    state = RobotState(DESC.joint_names, np.zeros(3), np.zeros(3))
    out = []
    for f in frames:
        cmd = RobotCommand.empty(DESC.joint_names)
        mode.update(f, state, cmd, dt)
        out.append(cmd.position[:2].copy())
        assert np.isnan(cmd.position[2])
    return np.array(out)


def make(**kw):
    return HeadGimbalMode(
        from_dict(HeadGimbalSettings, {"smoothing_s": 0.0, **kw}), BuildContext(description=DESC)
    )


def test_follows_yaw_and_pitch_relative_to_neutral():
    m = make()
    q = run(m, [head(10, 0)] + [head(40, -20)] * 60)  # neutral at yaw 10; then yaw +30, look down 20
    assert q[-1][0] == pytest.approx(math.radians(30), abs=1e-9)  # turning left (+Y yaw) = +yaw
    assert q[-1][1] == pytest.approx(math.radians(20), abs=1e-9)  # looking down = +pitch


@pytest.mark.parametrize("roll", [-40.0, 25.0, 60.0])
def test_roll_is_ignored(roll):
    m1, m2 = make(), make()
    a = run(m1, [head(0, 0)] + [head(20, -10, 0)] * 60)
    b = run(m2, [head(0, 0)] + [head(20, -10, roll)] * 60)
    np.testing.assert_allclose(a, b, atol=1e-12)
    y, p = gaze_angles(axis_angle_matrix((1, 0, 0), math.radians(roll)))  # pure roll about robot forward
    assert abs(y) < 1e-12 and abs(p) < 1e-12


def test_limits_and_velocity_limit():
    m = make(yaw_limit_deg=45.0, max_velocity=1.0)
    q = run(m, [head(0, 0)] + [head(80, -70)] * 120)
    assert np.all(np.abs(np.diff(q, axis=0)) <= 1.0 / 90 + 1e-12)  # rad per tick
    assert q[-1][0] == pytest.approx(math.radians(45))
    assert q[-1][1] == pytest.approx(0.8)  # the joint's own limit
    assert np.all(q[:, 0] <= math.radians(45) + 1e-12)


def test_smoothing_and_recenter_button():
    m = HeadGimbalMode(
        from_dict(HeadGimbalSettings, {"smoothing_s": 0.1, "recenter": "right.secondary"}),
        BuildContext(description=DESC),
    )
    q = run(m, [head(0, 0)] + [head(20, 0)] * 5)
    assert 0 < q[-1][0] < math.radians(20) * 0.5  # smoothed: not there after 5 ticks
    q = run(m, [head(20, 0)] * 200 + [head(20, 0, button=True)] + [head(20, 0)] * 200)
    assert m.recenters == 1 and abs(q[-1][0]) < 1e-3  # the current pose became the neutral one


def test_recenter_button_is_one_spelling_claimed_and_off_by_default():
    assert make().claimed_buttons() == [] and HeadGimbalSettings().recenter is None
    (claim,) = make(recenter="left.secondary").claimed_buttons()
    assert (str(claim.button), claim.owner) == ("left.secondary", "recenter")
    for old, hint in (("left_primary", "write left.primary"), ("none", "write null for no button")):
        with pytest.raises(ConfigError, match=rf"recenter: '{old}' is not a button; choose one of: .*{hint}"):
            make(recenter=old)


def test_describe_shows_the_recenter_button_as_one_field():
    from xrtk.settings import field_docs

    rows = {name: (tp, default) for name, tp, default, _ in field_docs(HeadGimbalSettings)}
    assert rows["recenter"] == ("a button (SIDE.BUTTON) or null", None)
    assert not [name for name in rows if name.startswith("recenter.")]


def test_prediction_leads_a_moving_head():
    m0, m1 = make(), make(prediction_s=0.05)
    frames = [head(0.3 * k, 0, t_ns=int(k * 1e9 / 90)) for k in range(60)]  # 27 deg/s
    a, b = run(m0, frames), run(m1, frames)
    lead = b[-1][0] - a[-1][0]
    assert lead == pytest.approx(math.radians(27) * 0.05, rel=1e-6)


def test_needs_head_joints():
    with pytest.raises(ValueError, match="no head joints"):
        HeadGimbalMode(
            HeadGimbalSettings(),
            BuildContext(description=RobotDescription("x", ("a",), np.zeros(1), np.ones(1), np.ones(1))),
        )
    assert make().owned_joints == ("yaw", "pitch")


CORRUPT_QUATERNIONS = [
    (np.nan, 0.0, 0.0, 1.0),
    (0.0, 0.0, 0.0, 0.0),
    (1e300, 0.0, 0.0, 1e300),
    (0.0, 0.0, 0.0, 5.0),
    (np.inf, 0.0, 0.0, 0.0),
]


def corrupt_head(quaternion, t_ns=0) -> XRFrame:
    f = head(20, -10, t_ns=t_ns)
    f.head.pose.quaternion = np.array(quaternion, float)
    return f


@pytest.mark.parametrize("quaternion", CORRUPT_QUATERNIONS)
def test_corrupt_head_orientation_holds_and_recovers(quaternion):
    m = make()
    run(m, [head(0, 0)] + [head(20, -10)] * 10)
    assert np.isnan(run(m, [corrupt_head(quaternion)])).all()  # no target: the head holds
    q = run(m, [head(30, -10)] * 60)
    assert q[-1][0] == pytest.approx(math.radians(30), abs=1e-9)
    assert m.rejected == 1


@pytest.mark.parametrize("quaternion", CORRUPT_QUATERNIONS[:2])
def test_corrupt_first_sample_is_not_the_neutral_pose(quaternion):
    m = make()
    q = run(m, [corrupt_head(quaternion), head(10, 0)] + [head(40, -20)] * 60)
    assert q[-1][0] == pytest.approx(math.radians(30), abs=1e-9)  # neutral at yaw 10, the first good one


def test_absurd_timestamps_do_not_wind_up_the_filter():
    """Two head samples 1 ns apart make a prediction rate of 1e7 rad/s: the target is clamped into the
    limits before smoothing, so the head comes back at once instead of sitting at its limit."""
    m = make(smoothing_s=0.1, prediction_s=0.05)
    t = [int(k * 1e9 / 90) for k in range(60)]
    run(m, [head(0, 0)] + [head(20, 0, t_ns=tk) for tk in t])  # neutral at yaw 0
    run(m, [head(25, 0, t_ns=t[-1] + 1)])  # 5 deg in 1 ns
    q = run(m, [head(20, 0, t_ns=t[-1] + int(k * 1e9 / 90)) for k in range(1, 61)])
    assert q[-1][0] == pytest.approx(math.radians(20), abs=math.radians(0.5))


def test_non_finite_measured_head_joints_at_start_recover():
    m = make()
    bad = RobotState(DESC.joint_names, np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    cmd = RobotCommand.empty(DESC.joint_names)
    m.update(head(0, 0), bad, cmd, 1 / 90)
    assert np.isnan(cmd.position).all()  # nothing to step from: hold
    q = run(m, [head(0, 0)] + [head(20, -10)] * 60)
    assert np.isfinite(q).all() and q[-1][0] == pytest.approx(math.radians(20), abs=1e-9)


def test_quaternion_gaze_angles_are_the_matrix_ones():
    from xrtk.plugins.head_gimbal import quaternion_gaze_angles

    rng = np.random.default_rng(7)
    for _ in range(30):
        q = matrix_to_quat(axis_angle_matrix(rng.normal(size=3), rng.normal()))
        assert quaternion_gaze_angles(tuple(q.tolist())) == pytest.approx(
            gaze_angles(quat_to_matrix(q)), abs=1e-12
        )
