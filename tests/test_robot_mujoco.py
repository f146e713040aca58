"""The ``mujoco`` backend on the dual_ur5e scene, driven directly (no pipeline)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from xrtk.errors import DeviceError
from xrtk.interfaces import BuildContext
from xrtk.robots.models import get_scene
from xrtk.robots.mujoco import MujocoBackend, MujocoSettings
from xrtk.safety import import_pinocchio
from xrtk.types import RobotCommand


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
    assert d.extras["mimic"]["left_gripper_mirror"] == ("left_gripper", 1.0, 0.0)
    assert np.all(d.lower < d.upper) and np.all(d.velocity_limit > 0)


def test_unknown_scene_names_choices():
    with pytest.raises(ValueError, match="choose one of: .*dual_ur5e"):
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
