"""Scene mobile_dual_arm: arms through the shipped pipeline; the omnidirectional base through the base mode."""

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
    return run_scene_lockstep("mobile_dual_arm", 2.5, bodies=("left_ee", "right_ee", "base_link"))


def test_arms_follow_relative_to_the_base(run):
    i0, i1 = engaged_window(run)
    base = run.body("base_link")
    yaw = np.array(run.base)[:, 2]
    for side in ("left", "right"):
        rel = run.body(f"{side}_ee") - base
        c, s = np.cos(yaw), np.sin(yaw)  # world -> base frame: the base drives and turns meanwhile
        ee = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
        want = controller_displacement(run.pipe, side, run.t[i0], run.t[i1])
        got = ee[i1] - ee[i0]
        assert np.linalg.norm(want) > 0.02
        assert np.linalg.norm(got - want) < 0.006, (side, got, want)


def test_base_follows_the_joystick(run):
    assert any(m.owns_base for m in run.pipe.modes), "the shipped pipeline drives the base"
    op = operator(run.pipe)
    base = np.array(run.base)
    cmd = np.array(run.base_cmd)
    stick = np.array([op.frame_at(t).left.axis[1] for t in run.t])
    assert np.all(stick[: len(stick) // 2] > 0.5)  # the operator pushes the left stick forward
    assert base[-1, 0] - base[0, 0] > 0.1  # ... and the base drove forward
    # the robot went where its commands said: integrate the commanded twist in the base frame
    pose = base[0].copy()
    dt = 1 / 90
    for v in cmd[:-1]:
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pose += np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]) * dt
    np.testing.assert_allclose(base[-1], pose, atol=0.02)


def test_head_follows_the_headset(run):
    op = operator(run.pipe)
    yaw = run.joint("head_yaw")
    want = np.array([np.radians(op.s.head_yaw_deg) * np.sin(2 * np.pi * 0.1 * t) for t in run.t])
    late = slice(len(yaw) // 2, None)  # after the smooth start
    assert np.max(np.abs(yaw[late] - want[late])) < 0.05
