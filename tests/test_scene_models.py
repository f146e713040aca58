"""Every shipped scene: one kinematic source of truth (URDF for the IK == MuJoCo model), a stable model, cameras."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from xrtk.kinematics import KinematicModel
from xrtk.robots.models import get_scene, scene_names
from xrtk.robots.models.urdf import matrix_from_rpy
from xrtk.robots.mujoco.build import compile_scene


@pytest.fixture(scope="module", params=scene_names())
def scene(request):
    s = get_scene(request.param)
    model, data = compile_scene(s)
    return s, model, data


def test_urdf_and_mujoco_agree_on_every_link(scene):
    """Random joint angles: each URDF link's pose (xrtk.kinematics, mimic joints following their
    leaders) equals the MuJoCo body's (placed at the root; MuJoCo's followers set by hand)."""
    s, m, d = scene
    desc = s.description
    km = KinematicModel.of(desc)
    pm, pd = km.model, km.data
    rng = np.random.default_rng(7)
    q = np.clip(desc.lower + rng.random(len(desc.lower)) * (desc.upper - desc.lower), -1.5, 1.5)
    values = dict(zip(desc.joint_names, q))
    values.update({f: mj.multiplier * values[mj.leader] + mj.offset for f, mj in desc.mimic.items()})
    for j, v in values.items():
        d.qpos[m.jnt_qposadr[m.joint(j).id]] = v
    mujoco.mj_kinematics(m, d)
    km.pin.framesForwardKinematics(pm, pd, km.configuration(q))
    root = np.eye(4)
    root[:3, :3] = matrix_from_rpy(s.root_rpy)
    root[:3, 3] = s.root_xyz
    checked = 0
    for b in range(1, m.nbody):
        name = m.body(b).name
        if not pm.existFrame(name):
            continue
        t = root @ pd.oMf[pm.getFrameId(name)].homogeneous
        np.testing.assert_allclose(t[:3, 3], d.xpos[b], atol=1e-9, err_msg=name)
        np.testing.assert_allclose(t[:3, :3], d.xmat[b].reshape(3, 3), atol=1e-9, err_msg=name)
        checked += 1
    assert checked >= len(desc.joint_names)
    assert set(desc.joint_names) <= {pm.names[i] for i in range(1, pm.njoints)}  # same joint names


def test_home_pose_holds_still(scene):
    s = scene[0]
    m, d = compile_scene(s)
    for _ in range(250):  # 0.5 s with the servos at home
        mujoco.mj_step(m, d)
    q = np.array([d.qpos[m.jnt_qposadr[m.joint(j).id]] for j in s.joints])
    np.testing.assert_allclose(q, s.home_vector(), atol=5e-3)
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0


def test_description_frames_exist(scene):
    s, m, _ = scene
    desc = s.description
    for arm in desc.arms.values():
        for frame in (arm.ee_frame, arm.elbow_frame):
            assert frame is None or mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, frame) >= 0
    for cam in s.cameras:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam.name) >= 0
    if desc.head:
        assert {c.name for c in s.cameras} >= {"head_left", "head_right"}
    for hand in desc.hands.values():
        assert set(hand.joints) <= set(desc.joint_names)
        assert hand.fingertips and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, hand.wrist_frame) >= 0
        assert all(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, t) >= 0 for t in hand.fingertips)


def test_no_package_urls_left_for_the_ik():
    for name in scene_names():
        text = Path(get_scene(name).description.urdf).read_text(encoding="utf-8")
        assert "package://" not in text, name


def test_rendering_without_a_gl_backend_is_a_clear_error():
    """With an offscreen GL that is not installed, render() raises DeviceError naming what to install."""
    code = (
        "import os; os.environ['MUJOCO_GL'] = 'osmesa'\n"
        "from xrtk.robots.mujoco import MujocoBackend, MujocoSettings\n"
        "from xrtk.errors import DeviceError\n"
        "r = MujocoBackend(MujocoSettings()); r.connect()\n"
        "try:\n    r.render('head_left', 64, 48); print('RENDERED')\n"
        "except DeviceError as e:\n    print('DEVICE_ERROR', e)\n"
        "r.close()\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0, out.stderr
    if "RENDERED" in out.stdout:
        pytest.skip("OSMesa is installed here, so this machine can render with it")
    assert "DEVICE_ERROR" in out.stdout and "libosmesa6" in out.stdout and "MUJOCO_GL=egl" in out.stdout
