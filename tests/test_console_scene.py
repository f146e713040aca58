"""What the console's 3-D scene makes of one published tick (no browser: the scene's handles)."""

from __future__ import annotations

import numpy as np
import pytest
import viser

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.operator import TickInput
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.console.feed import Tick
from xrtk.plugins.console.robot3d import wxyz
from xrtk.plugins.console.server import HAND_BONES, _Scene
from xrtk.types import RobotState

PIPELINE = """\
name: scene-test
xr: {type: synthetic}
robot: {type: kinematic, scene: mobile_dual_arm}
control: []
safety: {workspace_min: [0.0, -0.5, 0.5], workspace_max: [1.0, 0.5, 1.5]}
"""


@pytest.fixture(scope="module")
def scene():
    pipe = build_pipeline(load_pipeline("scene-test.yaml", text=PIPELINE))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield _Scene(server, pipe)
    finally:
        server.stop()


def _tick(scene, targets=None, base=None, estopped=False):
    d = scene.description
    q = d.home_position()
    frame = SyntheticOperator(SyntheticSettings()).frame_at(1.0)
    ti = TickInput(frame, frame, 0.005, "ok")
    state = RobotState(d.joint_names, q, np.zeros_like(q))
    cmd = q.copy()
    cmd[0] = np.nan  # a joint without a new target: the commanded copy shows it measured
    return Tick(1, 0, 1000, state, ti, cmd, base, estopped, targets or {})


def test_goals_operator_and_base_arrow_follow_the_tick(scene):
    goal = np.eye(4)
    goal[:3, 3] = (0.5, 0.2, 1.1)
    tick = _tick(scene, {"left": goal}, np.array([0.3, 0.4, 0.1]))
    scene.show(tick)
    h = scene.goals["left"]
    assert h.visible and np.allclose(h.position, (0.5, 0.2, 1.1)) and np.allclose(h.wxyz, wxyz(np.eye(3)))
    assert scene.base.visible and scene.base.scale == pytest.approx(0.5)  # |(0.3, 0.4)|
    frame, m = tick.tick_input.newest, scene.mapping
    assert np.allclose(scene.operator["head"].position, m.point(frame.head.pose.position))
    assert np.allclose(scene.operator["left"].position, m.point(frame.left.pose.position))
    hands = sum(h is not None and h.active for h in (frame.left_hand, frame.right_hand))
    assert scene.hands.visible == (hands > 0)
    if hands:
        assert scene.hands.points.shape == (hands * len(HAND_BONES), 2, 3)
    error = scene.tracking_errors_mm(tick)["left"]  # measured end effector to the goal
    ee = scene.robot.model.frame(scene.ee["left"])[:3, 3]
    assert error == pytest.approx(1e3 * np.linalg.norm(ee - goal[:3, 3]))


def test_a_goal_that_is_gone_hides_and_an_estop_hides_the_commanded_copy(scene):
    scene.show(_tick(scene, {"left": np.eye(4)}))
    scene.show(_tick(scene, {}, None, estopped=True))
    assert not scene.goals["left"].visible
    assert not scene.base.visible
    assert not scene.ghost.visible
    scene.show(_tick(scene))
    assert scene.ghost.visible


def test_gripper_openings_are_fractions_of_the_description(scene):
    d = scene.description
    openings = scene.gripper_openings(_tick(scene))
    assert openings and set(openings) == {s for s, a in d.arms.items() if a.gripper is not None}
    for side, (cmd, measured) in openings.items():
        g = d.arms[side].gripper
        expect = (d.home_position()[d.index(g.joint)] - g.closed) / (g.open - g.closed)
        assert cmd == pytest.approx(expect) and measured == pytest.approx(expect)
