"""Scene g1_upper_body through its shipped pipeline: 7-DoF arms follow the hands, elbows pulled by body tracking."""

from __future__ import annotations

import numpy as np
import pytest
from scene_run import controller_displacement, engaged_window, have_plugin, run_scene_lockstep

from xrtk.hookspecs import Kind

pytestmark = pytest.mark.skipif(
    not have_plugin(Kind.CONTROL_MODE, "arm-ik"), reason="control mode arm-ik not installed"
)


@pytest.fixture(scope="module")
def run():
    return run_scene_lockstep("g1_upper_body", 2.5, bodies=("left_rubber_hand", "right_rubber_hand"))


def test_hands_follow_the_controllers(run):
    i0, i1 = engaged_window(run)
    for side in ("left", "right"):
        hand = run.body(f"{side}_rubber_hand")
        want = 0.7 * controller_displacement(run.pipe, side, run.t[i0], run.t[i1])  # motion_scale 0.7
        got = hand[i1] - hand[i0]
        assert np.linalg.norm(want) > 0.05
        # the elbow task and the posture regulariser trade some hand accuracy on these short arms
        assert np.linalg.norm(got - want) < min(0.02, 0.2 * np.linalg.norm(want)), (side, got, want)
        assert np.dot(got, want) / (np.linalg.norm(got) * np.linalg.norm(want)) > 0.98  # same direction
    arms = run.summary["control_modes"]["arms"]
    assert all(arms[s]["position_error_mm_mean"] < 10.0 for s in ("left", "right"))
    assert all(arms[s]["ik_failures"] == 0 for s in ("left", "right"))


def test_seven_joints_per_arm_moved_within_limits(run):
    desc = run.pipe.robot.description
    q = np.array(run.q)
    assert q.shape[1] == 14
    assert np.all(q >= desc.lower - 1e-3) and np.all(q <= desc.upper + 1e-3)
    moved = np.ptp(q, axis=0)
    assert np.count_nonzero(moved > 0.01) >= 8  # redundant arms use many joints, not one
    assert run.summary["robot"]["instabilities"] == 0
