"""The ``kinematic`` backend: commands become state, the base integrates its twist, the viewer is optional."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrtk.errors import MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.kinematic import KinematicBackend, KinematicSettings
from xrtk.robots.mujoco import MujocoBackend, MujocoSettings
from xrtk.types import RobotCommand


def test_same_description_as_mujoco_and_commands_become_state():
    k = KinematicBackend(KinematicSettings(scene="dual_ur5e"), BuildContext(rate_hz=100.0))
    m = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext())
    assert k.description.joint_names == m.description.joint_names and k.description.urdf == m.description.urdf
    k.connect()
    s = k.read()
    target = s.position + 0.01
    k.write(RobotCommand(s.joint_names, target.copy()))
    s2 = k.read()
    np.testing.assert_allclose(s2.position, target)
    np.testing.assert_allclose(s2.velocity, 1.0)  # 0.01 rad in 10 ms
    k.write(RobotCommand(s.joint_names, target + 0.5, hold=True))
    np.testing.assert_allclose(k.read().position, target)
    k.close()


def test_base_twist_integrates_to_an_arc():
    k = KinematicBackend(KinematicSettings(scene="mobile_dual_arm"), BuildContext(rate_hz=100.0))
    k.connect()
    names = k.description.joint_names
    q = k.read().position
    v, w = 0.2, math.pi / 4
    for _ in range(200):  # 2 s of a constant twist: a quarter circle of radius v / w
        k.write(RobotCommand(names, q.copy(), base_velocity=np.array([v, 0.0, w])))
    x, y, yaw = k.read().base_pose
    r = v / w
    assert yaw == pytest.approx(math.pi / 2)
    assert x == pytest.approx(r * math.sin(yaw), abs=1e-4) and y == pytest.approx(
        r * (1 - math.cos(yaw)), abs=1e-4
    )
    k.close()


def test_viewer_without_meshcat_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "meshcat", None)
    k = KinematicBackend(KinematicSettings(viewer="meshcat"), BuildContext())
    with pytest.raises(MissingDependencyError, match=r"xrtk\[viz\]"):
        k.connect()


def test_default_pipeline_on_the_kinematic_robot_tracks_exactly():
    from scene_run import run_scene_lockstep  # one tick per operator period: no skipped ticks on a busy core

    s = run_scene_lockstep("default", 1.2, overrides=["robot.type=kinematic", "xr.engage_at_s=0.2"]).summary
    arms = s["control_modes"]["arms"]
    assert arms["left"]["engagements"] == 1
    # no servo lag: what is left is the one tick between command and the next reading
    assert arms["left"]["position_error_mm_mean"] < 2.0 and arms["right"]["position_error_mm_mean"] < 2.0


def test_meshcat_view_serves_and_stops():
    pytest.importorskip("meshcat", reason="the meshcat view needs pip install 'xrtk[viz]'")
    import time
    import urllib.request

    k = KinematicBackend(
        KinematicSettings(scene="allegro_hand", viewer="meshcat", viewer_fps=60), BuildContext()
    )
    k.connect()
    try:
        assert k.viewer_url.startswith("http://127.0.0.1:")
        assert urllib.request.urlopen(k.viewer_url, timeout=10).status == 200
        names = k.description.joint_names
        for _ in range(500):  # wait (bounded) until the viewer thread has drawn the robot
            k.write(RobotCommand(names, k.read().position + 0.001))
            if k.frames_shown >= 2:
                break
            time.sleep(0.01)
        assert k.frames_shown >= 2
        proc = k.viz.viewer.window.server_proc
    finally:
        k.close()
    assert proc.poll() is not None  # the meshcat server it started is gone
    assert all(f is None or f.closed for f in (proc.stdin, proc.stdout, proc.stderr))  # and its pipes


def test_meshcat_view_moves_mimic_followers_with_their_leaders():
    """The shadow hand's distal J1 are mimic followers of J2 (not commanded): the view shows them
    following, through the same joint map as the IK and the safety layer."""
    pytest.importorskip("meshcat", reason="the meshcat view needs pip install 'xrtk[viz]'")
    import threading

    k = KinematicBackend(KinematicSettings(scene="shadow_hand", viewer="meshcat"), BuildContext())
    k.connect()
    shown, drawn = [], threading.Event()
    try:
        names = k.description.joint_names
        target = k.read().position.copy()
        target[names.index("rh_FFJ2")] = 0.9
        k.write(RobotCommand(names, target))
        display = k.viz.display

        def record(q):
            shown.append(q.copy())
            drawn.set()
            display(q)

        k.viz.display = record
        assert drawn.wait(timeout=30.0)
        jm = k._view_joints  # the view's joint map
    finally:
        k.close()
    follower = jm.followers.index("rh_FFJ1")
    q = shown[-1]
    assert q[jm.follower_q[follower]] == pytest.approx(0.9)
    assert q[jm.q_index[names.index("rh_FFJ2")]] == pytest.approx(0.9)


def test_hostile_commands_keep_the_state_finite():
    """+-inf targets hold the joint (as NaN does, not the limit), a non-finite twist stops the base."""
    k = KinematicBackend(KinematicSettings(scene="mobile_dual_arm"), BuildContext(rate_hz=100.0))
    k.connect()
    names = k.description.joint_names
    q = k.read().position
    k.write(RobotCommand(names, q.copy(), base_velocity=np.array([0.2, 0.0, 0.0])))
    pose = k.read().base_pose
    bad = q.copy()
    bad[:3] = (np.inf, -np.inf, np.nan)
    k.write(RobotCommand(names, bad, base_velocity=np.array([np.nan, 0.0, np.inf])))
    s = k.read()
    np.testing.assert_allclose(s.position, q)
    np.testing.assert_allclose(s.base_pose, pose)
    assert not s.base_velocity.any() and np.isfinite(s.velocity).all()
    assert k.health()["non_finite_commands"] == 1
    k.close()
