"""arm-ik survives any input: non-finite or absurd poses, grips and triggers are refused before the IK,
a poisoned solver state is reset from the measured joints, and the next good frame tracks again.

Issue 10, fault 2: one controller position of 1e300 m while clutched froze teleoperation until a
restart (every later tick an IK failure, re-clutching did not help). Warnings are errors in the tests,
so a refused value must never even reach arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_ik_support import BACKENDS, dual_ur5, make, step

from xrtk.types import ControllerState, Pose, TrackerState, XRFrame

ABSURD = [1e300, -1e300, math.nan, math.inf, -math.inf, 1e20, 1e6]
BASE = np.array([-0.2, -0.35, -0.35])  # the left controller, headset frame


def backend_id(kw: dict) -> str:
    return "-".join(kw.values())


@pytest.fixture(scope="module")
def desc(tmp_path_factory):
    return dual_ur5(tmp_path_factory.mktemp("dual_ur5"))


def left(p=BASE, quaternion=(0.0, 0.0, 0.0, 1.0), grip=1.0, trigger=0.0) -> XRFrame:
    c = ControllerState(Pose(np.asarray(p, float), np.asarray(quaternion, float)), grip=grip, trigger=trigger)
    return XRFrame(left=c, right=ControllerState(Pose(np.zeros(3)), grip=0.0))


def check_command(desc, cmd) -> None:
    """Every target is either NaN (keep the previous one) or finite and inside the joint limits."""
    q = cmd.position
    given = ~np.isnan(q)
    assert np.isfinite(q[given]).all(), q
    assert np.all(q[given] >= desc.lower[given] - 1e-9) and np.all(q[given] <= desc.upper[given] + 1e-9)


def track(desc, mode, robot, ticks=60, z0=0.0) -> float:
    """Move the left controller up 1 mm per tick (grip held); return how far the left arm moved (rad)."""
    idx = desc.indices(desc.arms["left"].joints)
    q0 = robot.q[idx].copy()
    for k in range(ticks):
        check_command(desc, step(mode, robot, left(BASE + [0, z0 + 0.001 * k, 0])))
    return float(np.abs(robot.q[idx] - q0).max())


@pytest.mark.parametrize("kw", BACKENDS, ids=backend_id)
@pytest.mark.parametrize("bad", ABSURD)
def test_absurd_controller_position_while_clutched(desc, kw, bad):
    mode, robot = make(desc, **kw)
    assert track(desc, mode, robot, 20) > 0.01
    cmd = step(mode, robot, left([bad, 0.0, 0.0]))
    check_command(desc, cmd)
    # the very next good frames track again, grip still held (no re-clutch needed) ...
    assert track(desc, mode, robot, 60, z0=0.02) > 0.02
    # ... and so does a fresh clutch
    step(mode, robot, left(grip=0.0))
    assert track(desc, mode, robot, 60) > 0.02
    r = mode.report()["left"]
    assert r["rejected_targets"] >= 1 and r["ik_failures"] == 0 and r["ik_resets"] == 0, r
    assert r["position_error_mm_max"] < 5.0, r  # inf before: the absurd target was a sample


@pytest.mark.parametrize("kw", BACKENDS, ids=backend_id)
def test_absurd_pose_on_the_engage_tick_is_not_an_anchor(desc, kw):
    """An absurd pose must never become the clutch's reference: the next good frame engages afresh."""
    mode, robot = make(desc, **kw)
    check_command(desc, step(mode, robot, left([1e300, 0.0, 0.0])))
    assert not mode.arms["left"].clutch.engaged
    assert track(desc, mode, robot, 60) > 0.02
    assert mode.report()["left"]["position_error_mm_max"] < 5.0


@pytest.mark.parametrize("kw", BACKENDS[:2], ids=backend_id)
@pytest.mark.parametrize(
    "quaternion",
    [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (1e300, 0.0, 0.0, 1e300), (0.0, 0.0, 0.0, 3.0)],
)
def test_corrupt_orientation_is_refused(desc, kw, quaternion):
    mode, robot = make(desc, **kw)
    track(desc, mode, robot, 10)
    check_command(desc, step(mode, robot, left(quaternion=quaternion)))
    assert track(desc, mode, robot, 60, z0=0.01) > 0.02
    assert mode.report()["left"]["rejected_targets"] == 1


@pytest.mark.parametrize("grip", [math.nan, math.inf, -math.inf, 1e300, -1e300])
def test_corrupt_grip_never_engages_nor_sticks(desc, grip):
    mode, robot = make(desc)
    for _ in range(5):
        check_command(desc, step(mode, robot, left(grip=grip)))
    assert not mode.arms["left"].clutch.engaged and mode.arms["left"].clutch.engagements == 0
    assert track(desc, mode, robot, 60) > 0.02  # a good grip engages at once
    track(desc, mode, robot, 5)
    check_command(desc, step(mode, robot, left(grip=grip)))  # while engaged: that tick holds
    assert track(desc, mode, robot, 60, z0=0.01) > 0.02


@pytest.mark.parametrize("trigger", [math.nan, math.inf, -1e300, 1e300])
def test_corrupt_trigger_leaves_the_gripper_where_it_was(desc, trigger):
    mode, robot = make(desc)
    gi = desc.index("left_finger")
    assert step(mode, robot, left(trigger=0.5)).position[gi] == pytest.approx(0.02)
    cmd = step(mode, robot, left(trigger=trigger))
    check_command(desc, cmd)
    assert np.isnan(cmd.position[gi])
    assert step(mode, robot, left(trigger=1.2)).position[gi] == 0.0  # slightly over range: clipped


@pytest.mark.parametrize("kw", BACKENDS, ids=backend_id)
def test_backend_refuses_non_finite_and_absurd_targets(desc, kw):
    mode, robot = make(desc, **kw)
    track(desc, mode, robot, 10)
    be = mode.backend
    good = be.targets["left"].copy()
    for value in (math.nan, math.inf, 1e300):
        bad = good.copy()
        bad[0, 3] = value
        be.set_target("left", bad)
        np.testing.assert_array_equal(be.targets["left"], good)  # the previous target stands
    be.solve()
    assert np.isfinite(be.q).all() and be.rejected == {"left": 3, "right": 0}


@pytest.mark.parametrize("kw", BACKENDS, ids=backend_id)
def test_poisoned_solver_state_is_reset_from_the_measured_joints(desc, kw):
    """Whatever made the IK's own state non-finite, the next tick starts again from the robot."""
    mode, robot = make(desc, **kw)
    track(desc, mode, robot, 10)
    be = mode.backend
    idx = desc.indices(desc.arms["left"].joints)
    q = be.q.copy()
    q[idx[2]] = math.nan
    be.sync(q)  # even sync cannot put NaN in ...
    assert np.isfinite(be.q).all()
    be.q[idx[2]] = math.nan  # ... so poison it directly
    if kw["backend"] == "placo":  # placo keeps its own robot state and the damping weight
        be.damping_task.set_weight(math.inf)
        be.last_damping = math.inf
    assert track(desc, mode, robot, 60, z0=0.01) > 0.02
    r = mode.report()["left"]
    assert r["ik_resets"] == 1 and r["ik_failures"] == 0, r


@pytest.mark.parametrize("kw", BACKENDS[:2], ids=backend_id)
def test_non_finite_measured_joints_neither_anchor_nor_poison(desc, kw):
    mode, robot = make(desc, **kw)
    idx = desc.indices(desc.arms["left"].joints)
    good = robot.q.copy()
    robot.q[idx[1]] = math.nan  # an encoder glitch, just as the operator presses the grip
    check_command(desc, step(mode, robot, left()))
    assert not mode.arms["left"].clutch.engaged
    robot.q = good
    assert track(desc, mode, robot, 60) > 0.02
    robot.q[idx[1]] = math.nan  # and while engaged: the IK integrates its own solution
    check_command(desc, step(mode, robot, left(BASE + [0, 0.07, 0])))
    robot.q = np.where(np.isnan(robot.q), good, robot.q)
    assert track(desc, mode, robot, 30, z0=0.07) > 0.01
    r = mode.report()["left"]
    assert math.isfinite(r["position_error_mm_max"]) and r["ik_failures"] == 0, r


@pytest.mark.parametrize("kw", BACKENDS[:2], ids=backend_id)
@pytest.mark.parametrize("bad", [math.nan, 1e300])
def test_corrupt_elbow_tracker_is_refused(desc, kw, bad):
    """A link task's tracked point gets the same checks: the arm keeps tracking, the elbow task pauses."""
    mode, robot = make(desc, arms={"left": {"elbow": {"source": "tracker", "serial": "T1"}}}, **kw)
    elbow = np.array([-0.25, -0.2, -0.2])

    def with_tracker(f: XRFrame, p) -> XRFrame:
        f.trackers["T1"] = TrackerState("T1", Pose(np.asarray(p, float)))
        return f

    for k in range(10):
        check_command(desc, step(mode, robot, with_tracker(left(BASE + [0, 0.001 * k, 0]), elbow)))
    check_command(desc, step(mode, robot, with_tracker(left(BASE + [0, 0.01, 0]), [bad, 0.0, 0.0])))
    assert mode.backend.link_targets["left", 0] is None  # paused, not poisoned
    for k in range(30):
        check_command(desc, step(mode, robot, with_tracker(left(BASE + [0, 0.01 + 0.001 * k, 0]), elbow)))
    assert mode.backend.link_targets["left", 0] is not None
    r = mode.report()["left"]
    assert r["rejected_targets"] == 1 and r["ik_failures"] == 0, r
