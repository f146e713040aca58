"""The ``mujoco`` backend on the dual_ur5e scene, driven directly (no pipeline)."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from xrtk.errors import DeviceError
from xrtk.interfaces import BuildContext
from xrtk.kinematics import import_pinocchio
from xrtk.robots.models import get_scene
from xrtk.robots.mujoco import MujocoBackend, MujocoSettings
from xrtk.types import MimicJoint, RobotCommand


@pytest.fixture(scope="module")
def robot():
    r = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext(rate_hz=100.0))
    r.connect()
    yield r
    r.close()


def test_description_before_connect_matches_urdf():
    r = MujocoBackend(MujocoSettings(), BuildContext())
    d = r.description
    assert r.model is None
    assert d.arms["left"].ee_frame == "left_ee" and d.arms["right"].gripper.joint == "right_gripper"
    assert d.head == ("head_yaw", "head_pitch")
    pin = import_pinocchio()

    model = pin.buildModelFromUrdf(d.urdf)
    urdf_joints = {model.names[i] for i in range(1, model.njoints)}
    assert set(d.joint_names) <= urdf_joints
    assert urdf_joints - set(d.joint_names) == {"left_gripper_mirror", "right_gripper_mirror"}
    assert d.mimic["left_gripper_mirror"] == MimicJoint("left_gripper", 1.0, 0.0)
    assert np.all(d.lower < d.upper) and np.all(d.velocity_limit > 0)


def test_unknown_scene_names_choices():
    with pytest.raises(ValueError, match=r"choose one of: .*dual_ur5e"):
        MujocoSettings(scene="nope")


def test_starts_at_home_and_holds_it(robot):
    home = get_scene("dual_ur5e").home_vector()
    s = robot.read()
    np.testing.assert_allclose(s.position, home, atol=1e-6)
    for _ in range(50):
        robot.write(RobotCommand(s.joint_names, home.copy()))
    np.testing.assert_allclose(robot.read().position, home, atol=2e-3)  # gravity compensated servos


def test_substeps_per_write_and_joint_tracking(robot):
    desc = robot.description
    s0 = robot.read()
    steps0, t0 = robot.steps, robot.sim_time
    target = s0.position.copy()
    i = desc.index("left_elbow_joint")
    target[i] += 0.2
    g = desc.index("right_gripper")
    target[g] = desc.arms["right"].gripper.closed
    h = desc.index("head_yaw")
    target[h] = 0.4
    for _ in range(100):  # 1 s at 100 Hz
        robot.write(RobotCommand(s0.joint_names, target.copy()))
    assert robot.steps - steps0 == 500  # 2 ms timestep, 5 substeps per 10 ms write
    assert robot.sim_time - t0 == pytest.approx(1.0, abs=1e-9)
    s = robot.read()
    assert s.position[i] == pytest.approx(target[i], abs=5e-3)
    assert s.position[h] == pytest.approx(0.4, abs=5e-3)
    assert s.position[g] == pytest.approx(target[g], abs=2e-3)
    mirror = robot.data.qpos[robot.model.jnt_qposadr[robot.model.joint("right_gripper_mirror").id]]
    assert mirror == pytest.approx(s.position[g], abs=2e-3)  # the mimic finger follows
    # the end effector ends where the URDF's forward kinematics puts it: one kinematic model
    pin = import_pinocchio()

    model = pin.buildModelFromUrdf(desc.urdf)
    data = model.createData()
    q = pin.neutral(model)
    for name, v in zip(s.joint_names, s.position):
        q[model.idx_qs[model.getJointId(name)]] = v
    pin.framesForwardKinematics(model, data, q)
    for side in ("left", "right"):
        p, _ = robot.body_pose(f"{side}_ee")
        np.testing.assert_allclose(p, data.oMf[model.getFrameId(f"{side}_ee")].translation, atol=2e-3)


def test_hold_flag_keeps_measured_position(robot):
    s0 = robot.read()
    far = s0.position + 0.3
    robot.write(RobotCommand(s0.joint_names, far, hold=True))
    for _ in range(20):
        robot.write(RobotCommand.empty(s0.joint_names))  # NaN: keep the previous target
    np.testing.assert_allclose(robot.read().position, s0.position, atol=5e-3)


def test_render_stereo_pair_thread_safe(robot):
    left = robot.render("head_left", 160, 120)
    assert left.shape == (120, 160, 3) and left.dtype == np.uint8
    assert left.std() > 5  # a real picture, not a blank buffer
    out: dict[str, np.ndarray] = {}
    errors: list[BaseException] = []

    def worker(cam):
        try:
            for _ in range(3):
                out[cam] = robot.render(cam, 160, 120)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(c,)) for c in ("head_left", "head_right")]
    for t in threads:
        t.start()
    for _ in range(30):  # physics keeps running while the other threads render
        robot.write(RobotCommand.empty(robot.description.joint_names))
    for t in threads:
        t.join()
    assert not errors
    assert not np.array_equal(out["head_left"], out["head_right"])  # 64 mm apart: different views
    with pytest.raises(DeviceError, match="choose one of: head_left, head_right"):
        robot.render("nope", 10, 10)


def test_set_camera_ipd_moves_the_pair_symmetrically(robot):
    m, d = robot.model, robot.data
    ids = [m.camera(c).id for c in ("head_left", "head_right")]
    before = d.cam_xpos[ids].copy()
    assert np.linalg.norm(before[0] - before[1]) == pytest.approx(0.064, abs=1e-6)
    robot.set_camera_ipd(("head_left", "head_right"), 0.08)
    after = d.cam_xpos[ids].copy()
    assert np.linalg.norm(after[0] - after[1]) == pytest.approx(0.08, abs=1e-6)
    np.testing.assert_allclose(after.mean(axis=0), before.mean(axis=0), atol=1e-6)
    robot.set_camera_ipd(("head_left", "head_right"), 0.064)


def test_omnidirectional_base_integrates_velocity_in_the_base_frame():
    r = MujocoBackend(MujocoSettings(scene="mobile_dual_arm"), BuildContext(rate_hz=100.0))
    assert r.description.base
    r.connect()
    try:
        names = r.description.joint_names
        home = r.read().position

        def drive(v, seconds):
            for _ in range(int(seconds * 100)):
                r.write(RobotCommand(names, home.copy(), base_velocity=np.array(v, float)))

        drive((0.2, 0.0, 0.0), 1.0)
        s = r.read()
        assert s.base_pose[0] == pytest.approx(0.2, abs=0.01) and abs(s.base_pose[1]) < 0.005
        assert s.base_velocity[0] == pytest.approx(0.2, abs=0.01)
        drive((0.0, 0.0, np.pi / 2), 1.0)  # turn left 90 degrees on the spot
        s = r.read()
        assert s.base_pose[2] == pytest.approx(np.pi / 2, abs=0.03)
        x, y = s.base_pose[:2]
        drive((0.2, 0.0, 0.0), 1.0)  # "forward" is now world +y
        s = r.read()
        assert s.base_pose[1] - y == pytest.approx(0.2, abs=0.015) and abs(s.base_pose[0] - x) < 0.015
        drive((0.0, 0.0, 0.0), 0.3)
        assert np.abs(r.read().base_velocity).max() < 0.01
        np.testing.assert_allclose(r.read().position, home, atol=5e-3)  # arms untouched by driving
        p, _ = r.body_pose("base_link")
        assert p[1] == pytest.approx(r.read().base_pose[1], abs=1e-6)
    finally:
        r.close()


def test_sim_benchmark_produces_rows():
    from types import SimpleNamespace

    from xrtk.robots.mujoco import bench

    out = bench.run(SimpleNamespace(scene="allegro_hand", ticks=5, frames=2, no_render=False))
    cases = [r["case"] for r in out["rows"]]
    assert any(c.startswith("physics allegro_hand") for c in cases)
    substeps = cases[0].split("= ")[1].split(" substeps")[0]
    assert cases[1] == f"  baseline: the same {substeps} x mj_step"  # not a rounded count: a fair baseline
    assert any(c.startswith("render 424x240") for c in cases) or out["notes"]
    assert all(r["median_us"] > 0 for r in out["rows"])


def test_initial_pose_setting_is_validated_with_its_location():
    from xrtk.errors import ConfigError
    from xrtk.pipeline import load_pipeline

    with pytest.raises(ConfigError, match=r"p.yaml:2:\d+ robot(: |\.)initial: unknown joint\(s\) elbow"):
        load_pipeline("p.yaml", text="xr: {type: synthetic}\nrobot: {type: mujoco, initial: {elbow: 1.0}}\n")
    r = MujocoBackend(MujocoSettings(initial={"head_yaw": 0.3}), BuildContext())
    r.connect()
    assert r.read().position[r.description.index("head_yaw")] == pytest.approx(0.3)
    r.close()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--scene", "nope"], ["--scene 'nope'", "choose one of: dual_ur5e, mobile_dual_arm"]),
        (["--ticks", "0"], ["--ticks 0", "1..100000"]),
        (["--ticks", "-3"], ["--ticks -3", "1..100000"]),
        (["--ticks", "10000000000"], ["--ticks 10000000000", "1..100000"]),
        (["--frames", "0"], ["--frames 0", "1..10000"]),
    ],
)
def test_sim_benchmark_bad_options_are_one_line_errors(capsys, argv, words):
    from xrtk.cli import main

    assert main(["bench", "sim", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xrtk: error: "), captured.err
    for w in words:
        assert w in lines[0]
    assert captured.out == ""


def test_sim_benchmark_shows_progress(capsys):
    from types import SimpleNamespace

    from xrtk.robots.mujoco import bench

    bench.run(SimpleNamespace(scene="allegro_hand", ticks=5, frames=2, no_render=True))
    err = capsys.readouterr().err
    assert err.startswith("xrtk bench sim: 1 scene")
    assert "1/1 steps" in err and "physics allegro_hand" in err


def test_hostile_commands_never_reach_the_simulator():
    """±inf targets keep the joint's previous target, a non-finite twist stops the base, a huge target
    is clamped to the joint's limit: MuJoCo never sees a non-finite control and never resets itself."""
    r = MujocoBackend(MujocoSettings(scene="mobile_dual_arm"), BuildContext(rate_hz=100.0))
    r.connect()
    try:
        d = r.description
        home = r.read().position
        r.write(RobotCommand(d.joint_names, home.copy(), base_velocity=np.array([0.1, 0.0, 0.0])))
        sim_time = r.sim_time
        for bad in (np.inf, -np.inf, np.nan):
            target = home.copy()
            target[::3] = bad
            for twist in (np.array([bad, 0.0, 0.0]), np.array([0.0, 0.0, bad])):
                for _ in range(10):
                    r.write(RobotCommand(d.joint_names, target.copy(), base_velocity=twist))
                    assert np.isfinite(r.data.ctrl).all()
        s = r.read()
        assert r.sim_time > sim_time and r.health()["instabilities"] == 0  # no reset by MuJoCo
        np.testing.assert_allclose(s.position, home, atol=5e-3)  # every joint held its target
        assert np.abs(s.base_velocity).max() < 1e-3  # the base stopped
        assert r.health()["non_finite_commands"] == 60  # inf rounds (40) + the NaN twists (20)
        huge = home.copy()
        huge[d.index("head_yaw")] = 1e300
        for _ in range(100):
            r.write(RobotCommand(d.joint_names, huge.copy()))
            assert np.isfinite(r.data.ctrl).all()
        assert r.read().position[d.index("head_yaw")] == pytest.approx(d.upper[d.index("head_yaw")], abs=0.02)
    finally:
        r.close()


def _in_process_render(robot, camera: str, width: int, height: int) -> np.ndarray:
    """What an in-process renderer draws of the backend's state right now (the reference)."""
    mj = robot._mj
    data = mj.MjData(robot.model)
    data.qpos[:] = robot.data.qpos
    mj.mj_fwdPosition(robot.model, data)
    with mj.Renderer(robot.model, height, width) as r:
        r.update_scene(data, camera=camera)
        r.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        return r.render().copy()


def test_render_process_draws_the_current_state_side_by_side(robot):
    """The render process shows the state at the request: pixel for pixel what an in-process renderer draws."""
    names = robot.description.joint_names
    target = robot.read().position.copy()
    target[robot.description.index("head_yaw")] += 0.3  # the head cameras turn
    for _ in range(60):
        robot.write(RobotCommand(names, target.copy()))
    pair = robot.render_side_by_side(("head_left", "head_right"), 96, 64)
    assert pair.shape == (64, 192, 3) and pair.dtype == np.uint8 and pair.flags.writeable
    np.testing.assert_array_equal(pair[:, :96], _in_process_render(robot, "head_left", 96, 64))
    np.testing.assert_array_equal(pair[:, 96:], _in_process_render(robot, "head_right", 96, 64))
    np.testing.assert_array_equal(robot.render("head_right", 96, 64), pair[:, 96:])
    assert robot._renderer.proc.pid != os.getpid()  # drawn in another process


def test_render_process_follows_camera_moves_and_restarts_after_dying(robot):
    robot.render("head_left", 64, 48)  # the process is running
    robot.set_camera_ipd(("head_left", "head_right"), 0.2)  # after it started: the move is sent to it
    try:
        np.testing.assert_array_equal(
            robot.render("head_left", 64, 48), _in_process_render(robot, "head_left", 64, 48)
        )
    finally:
        robot.set_camera_ipd(("head_left", "head_right"), 0.064)
    starts = robot.health()["render_process_starts"]
    proc = robot._renderer.proc
    proc.kill()
    proc.wait(10)
    image = robot.render("head_left", 64, 48)  # a dead process is replaced on the next render
    np.testing.assert_array_equal(image, _in_process_render(robot, "head_left", 64, 48))
    assert robot.health()["render_process_starts"] == starts + 1
    with pytest.raises(DeviceError, match=r"render size 4000x10 is outside 1x1\.\.1920x1080"):
        robot.render("head_left", 4000, 10)


def test_close_ends_the_render_process():
    r = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext(rate_hz=100.0))
    r.connect()
    r.render("head_left", 32, 24)
    proc = r._renderer.proc
    r.close()
    assert proc.poll() is not None and r._renderer is None


def test_one_physics_substep_per_tick_at_500_hz():
    """rate_hz 500 with the scene's 2 ms timestep: exactly one mj_step per write, over many writes."""
    r = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext(rate_hz=500.0))
    r.connect()
    try:
        names = r.description.joint_names
        home = r.read().position
        for k in range(1, 2001):
            r.write(RobotCommand(names, home.copy()))
            assert r.steps == k
        assert r.sim_time == pytest.approx(4.0, abs=1e-9)
        assert r.health()["substeps_per_write"] == 1
    finally:
        r.close()


def test_camera_benchmark_baseline_draws_what_the_render_process_draws(robot):
    """xrtk bench camera's baseline (a render thread in this process) is a like-for-like baseline."""
    from xrtk.robots.mujoco.camera_bench import ThreadRenderer

    baseline = ThreadRenderer(robot)
    try:
        cams = ("head_left", "head_right")
        np.testing.assert_array_equal(
            baseline.render_side_by_side(cams, 64, 48), robot.render_side_by_side(cams, 64, 48)
        )
    finally:
        baseline.close()


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--duration", "1"], "--duration 1: out of range; valid: 2..600 s"),
        (["--rounds", "0"], "--rounds 0: out of range; valid: 1..20"),
        (["--fps", "500"], "--fps 500: out of range; valid: 1..240 (what a headset may request)"),
    ],
)
def test_camera_benchmark_bad_options_are_one_line_errors(argv, words):
    import argparse

    from xrtk.errors import ConfigError
    from xrtk.robots.mujoco import camera_bench

    parser = argparse.ArgumentParser()
    camera_bench.add_arguments(parser)
    with pytest.raises(ConfigError) as err:
        camera_bench.run(parser.parse_args(argv))
    assert [words] == err.value.issues


def test_a_render_process_that_cannot_start_is_one_device_error(monkeypatch):
    """The child reads MUJOCO_GL; a value it cannot use is a DeviceError naming it (physics unaffected)."""
    from xrtk.robots.mujoco.backend import _import_mujoco

    _import_mujoco()  # this process reads MUJOCO_GL once, at its import: from now on only a child sees it
    monkeypatch.setenv("MUJOCO_GL", "nonsense")
    r = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext(rate_hz=100.0))
    r.connect()
    try:
        with pytest.raises(
            DeviceError, match=r"render process failed to start: .*MUJOCO_GL: nonsense"
        ) as err:
            r.render("head_left", 32, 24)
        assert "\n" not in str(err.value)
        assert r.health()["render_errors"] == 1
        r.write(RobotCommand.empty(r.description.joint_names))  # the simulation goes on
        assert r.steps > 0
    finally:
        r.close()
