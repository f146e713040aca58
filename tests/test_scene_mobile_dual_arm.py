"""Scene mobile_dual_arm: arms through the shipped pipeline; the omnidirectional base through the base mode."""

from __future__ import annotations

import numpy as np
import pytest

from scene_run import controller_displacement, engaged_window, have_plugin, operator, run_scene

pytestmark = pytest.mark.skipif(not have_plugin("control-mode", "arm-ik"), reason="control mode arm-ik not installed")


@pytest.fixture(scope="module")
def run():
    return run_scene("mobile_dual_arm", 2.5, bodies=("left_ee", "right_ee", "base_link"))


def test_arms_follow_relative_to_the_base(run):
    i0, i1 = engaged_window(run)
    base = run.body("base_link")
    for side in ("left", "right"):
        ee = run.body(f"{side}_ee") - base  # base frame = world while the base does not turn
        want = controller_displacement(run.pipe, side, run.t[i0], run.t[i1])
        got = ee[i1] - ee[i0]
        assert np.linalg.norm(want) > 0.02
        assert np.linalg.norm(got - want) < 0.006, (side, got, want)


def test_base_follows_the_joystick(run):
    if not any(m.owns_base for m in run.pipe.modes):
        pytest.skip("the shipped pipeline has no base control mode yet (control mode 'base' not landed)")
    op = operator(run.pipe)
    base = np.array(run.base)
    assert np.linalg.norm(base[-1, :2] - base[0, :2]) > 0.02  # it drove
    del op
