"""Scene dual_ur5e through its shipped pipeline: the arms follow the operator's hands, grippers the triggers."""

from __future__ import annotations

import numpy as np
import pytest
from scene_run import controller_displacement, engaged_window, have_plugin, operator, run_scene_lockstep

from xrtk.hookspecs import Kind

pytestmark = pytest.mark.skipif(
    not have_plugin(Kind.CONTROL_MODE, "arm-ik"), reason="control mode arm-ik not installed"
)


@pytest.fixture(scope="module")
def run():
    return run_scene_lockstep("dual_ur5e", 2.5, bodies=("left_ee", "right_ee"))


def test_end_effectors_follow_the_controllers(run):
    i0, i1 = engaged_window(run)
    for side in ("left", "right"):
        ee = run.body(f"{side}_ee")
        want = controller_displacement(run.pipe, side, run.t[i0], run.t[i1])
        got = ee[i1] - ee[i0]
        assert np.linalg.norm(want) > 0.02  # the operator really moved
        assert np.linalg.norm(got - want) < 0.006, (side, got, want)  # 6 mm: servo lag at ~0.1 m/s
    arms = run.summary["control_modes"]["arms"]
    for side in ("left", "right"):
        assert arms[side]["position_error_mm_mean"] < 3.0


def test_grippers_follow_the_triggers(run):
    op = operator(run.pipe)
    desc = run.pipe.robot.description
    for side in ("left", "right"):
        g = desc.arms[side].gripper
        q = run.joint(g.joint)
        trigger = np.array([op.frame_at(t).controller(side).trigger for t in run.t])
        want = g.open + trigger * (g.closed - g.open)
        late = slice(len(q) // 3, None)  # after the smooth-start ramp
        assert np.corrcoef(q[late], want[late])[0, 1] > 0.95
        assert np.max(np.abs(q[late] - want[late])) < 0.008  # 8 mm of finger travel (of 42.5)


def test_safety_and_backend_report(run):
    s = run.summary
    assert s["stop_reason"] == "duration reached"
    assert s["safety"]["workspace_clamps"] == 0 and s["safety"]["estops"] == 0
    assert s["robot"]["scene"] == "dual_ur5e" and s["robot"]["instabilities"] == 0
    assert s["robot"]["physics_steps"] == pytest.approx(s["robot"]["writes"] * (1 / 90) / 0.002, rel=0.01)


def test_head_follows_the_headset_yaw_and_pitch(run):
    op = operator(run.pipe)
    late = slice(len(run.t) // 2, None)  # after the smooth start from the home pose
    t = np.array(run.t)
    yaw = np.radians(op.s.head_yaw_deg) * np.sin(2 * np.pi * 0.1 * t)
    pitch = -np.radians(op.s.head_pitch_deg) * np.sin(
        2 * np.pi * 0.13 * t
    )  # headset pitch up = robot look up
    assert np.max(np.abs(run.joint("head_yaw")[late] - yaw[late])) < 0.05
    err = run.joint("head_pitch")[late] - pitch[late]
    assert np.max(np.abs(err)) < 0.05, err
