"""xrtk.kinematics: one forward kinematics for safety, the arm IK (both backends), the hand
retargeter and the kinematic backend; mimic joints follow their leaders everywhere; the URDF is
stripped of geometry and cached per file version; the hand plugin does not import the IK plugin."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from xrtk.interfaces import BuildContext
from xrtk.kinematics import (
    JointMap,
    KinematicModel,
    build_model,
    frame_id,
    joint_ancestors,
    kinematic_urdf,
    mimic_joints,
)
from xrtk.plugins.ik.backends import BACKENDS, ArmTaskSpec, SolverOptions
from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings
from xrtk.robots.models import get_scene
from xrtk.safety import ForwardKinematics
from xrtk.types import MimicJoint

#: a base, a revolute leader, a prismatic follower (mimic, 0.5 x + 0.1), a continuous joint, a tip
TOY = """<?xml version="1.0"?>
<robot name="toy">
  <link name="base"><visual><geometry><mesh filename="package://toy/base.stl"/></geometry></visual></link>
  <link name="arm"><collision><geometry><box size="1 1 1"/></geometry></collision></link>
  <link name="slider"/>
  <link name="wheel"/>
  <link name="tip"/>
  <joint name="lead" type="revolute"><parent link="base"/><child link="arm"/>
    <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="follow" type="prismatic"><parent link="arm"/><child link="slider"/>
    <origin xyz="1 0 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
    <mimic joint="lead" multiplier="0.5" offset="0.1"/></joint>
  <joint name="spin" type="continuous"><parent link="base"/><child link="wheel"/><axis xyz="0 0 1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="slider"/><child link="tip"/><origin xyz="0 0 1"/></joint>
</robot>
"""


@pytest.fixture
def toy(tmp_path):
    path = tmp_path / "toy.urdf"
    path.write_text(TOY)
    return str(path)


def test_fk_with_mimic_joints_agrees_between_safety_and_the_ik():
    """The dual_ur5e gripper's second finger is a mimic joint (not a commanded joint): the workspace
    box, the IK mode and both IK backends place it alike (the IK used to leave it at zero: 30 mm)."""
    desc = get_scene("dual_ur5e").description
    q = desc.home_position()
    q[desc.index("left_gripper")] = 0.03
    frame = "left_finger_b"
    safety = ForwardKinematics(desc, [frame])(q)[0]
    mode = ArmIKMode(ArmIKSettings(), BuildContext(description=desc))
    mode.fk.set_configuration(q)
    np.testing.assert_allclose(mode.fk.frame(mode.fk.frame_id(frame))[:3, 3], safety, atol=1e-9)
    arm = desc.arms["left"]
    spec = ArmTaskSpec("left", arm.joints, arm.ee_frame, links=((frame, 0.1),))
    args = (desc.lower, desc.upper, desc.velocity_limit, [spec], SolverOptions(), 1 / 90)
    for name, backend in BACKENDS.items():
        be = backend(desc.urdf, desc.joint_names, *args, desc.mimic)
        be.sync(q)
        np.testing.assert_allclose(be.link_position("left", 0), safety, atol=1e-9, err_msg=name)
    open_q = q.copy()
    open_q[desc.index("left_gripper")] = 0.0
    moved = safety - ForwardKinematics(desc, [frame])(open_q)[0]
    assert np.linalg.norm(moved) == pytest.approx(0.03, abs=1e-9)  # the follower did move


def test_joint_map_followers_and_unmapped_joints(toy):
    model = build_model(toy)
    jm = JointMap.build(model, ("spin", "lead", "nowhere"), mimic_joints(TOY))
    assert jm.mapped.tolist() == [False, True, False]  # continuous: two coordinates; unknown: none
    assert jm.followers == ("follow",) and jm.leader.tolist() == [1]
    q = np.zeros(model.nq)
    jm.write(np.array([9.0, 0.8, 9.0]), q)
    follow = model.joints[model.getJointId("follow")].idx_q
    assert q[follow] == pytest.approx(0.5 * 0.8 + 0.1)
    e = jm.tangent(model.nv)
    assert e[model.joints[model.getJointId("follow")].idx_v, 1] == pytest.approx(0.5)
    assert e[:, 0].tolist() == [0.0] * model.nv  # spin is not in the map


def test_a_leader_outside_the_vector_leaves_its_follower_at_the_offset(toy):
    km = KinematicModel(toy, ())  # the URDF's own mimic tags
    km.set_configuration(np.zeros(0))
    np.testing.assert_allclose(km.frame(km.frame_id("tip"))[:3, 3], [1.1, 0.0, 1.0], atol=1e-12)


def test_description_mimic_is_the_one_used(toy):
    """KinematicModel.of follows the description's mimic map (here none), not the URDF's tags."""
    from xrtk.types import RobotDescription

    desc = RobotDescription("toy", ("lead",), np.array([-2.0]), np.array([2.0]), np.ones(1), urdf=toy)
    km = KinematicModel.of(desc)
    assert km.joints.followers == ()
    km = KinematicModel.of(
        RobotDescription(
            "toy", ("lead",), desc.lower, desc.upper, np.ones(1), urdf=toy, mimic=mimic_joints(TOY)
        )
    )
    assert km.positions(np.array([0.0]), km.frame_ids(["tip"]))[0] == pytest.approx([1.1, 0.0, 1.0])


def test_a_follower_whose_leader_is_missing_is_named(toy):
    with pytest.raises(ValueError, match="'follow' follows 'ghost'"):
        JointMap.build(build_model(toy), ("lead",), {"follow": MimicJoint("ghost")})


def test_mimic_tags_with_a_dropped_prefix():
    text = TOY.replace('name="lead"', 'name="right_lead"').replace('name="follow"', 'name="right_follow"')
    assert mimic_joints(text) == {"right_follow": MimicJoint("right_lead", 0.5, 0.1)}


def test_frames_and_ancestors(toy):
    model = build_model(toy)
    with pytest.raises(KeyError, match=r"toy.urdf has no frame 'hand'; it has: .*tip"):
        KinematicModel(toy, ()).frame_id("hand")
    assert joint_ancestors(model, frame_id(model, "tip")) == ["follow", "lead"]


def test_urdf_geometry_stripped_and_reread_when_the_file_changes(toy, tmp_path):
    text = kinematic_urdf(toy)
    assert "<visual" not in text and "<collision" not in text and "package://" not in text
    changed = TOY.replace('offset="0.1"', 'offset="0.25"')
    with open(toy, "w") as fh:
        fh.write(changed)
    os.utime(toy, ns=(1, 1))  # a different mtime, whatever the file system's clock resolution
    assert 'offset="0.25"' in kinematic_urdf(toy)


def test_the_hand_plugin_does_not_import_the_ik_plugin():
    code = (
        "import sys\n"
        "import xrtk.plugins.hand.mode, xrtk.plugins.hand.retarget\n"
        "print(sorted(m for m in sys.modules if m.startswith('xrtk.plugins.ik')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout


def test_pose_error_in_floats_matches_the_matrix_formula():
    from xrtk.kinematics import pose_error
    from xrtk.types import Pose, axis_angle_matrix, matrix_to_quat

    rng = np.random.default_rng(6)
    for _ in range(20):
        a, b = (
            Pose(
                rng.normal(size=3), matrix_to_quat(axis_angle_matrix(rng.normal(size=3), rng.normal()))
            ).to_matrix()
            for _ in range(2)
        )
        dp, do = pose_error(a, b)
        r = a[:3, :3] @ b[:3, :3].T
        assert dp == pytest.approx(np.linalg.norm(a[:3, 3] - b[:3, 3]), abs=1e-12)
        assert do == pytest.approx(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)), abs=1e-7)
    bad = np.eye(4)
    bad[0, 0] = np.nan
    assert all(np.isnan(pose_error(bad, np.eye(4))[1:]))
    bad[0, 3] = np.inf
    assert pose_error(bad, np.eye(4))[0] == np.inf


def test_index_or_slice():
    from xrtk.kinematics import index_or_slice

    assert index_or_slice(np.array([3, 4, 5])) == slice(3, 6)
    assert np.array_equal(index_or_slice(np.array([0, 2])), [0, 2])
    assert np.array_equal(index_or_slice(np.array([5, 4])), [5, 4])
    v = np.arange(10.0)
    assert np.array_equal(v[index_or_slice(np.array([2, 3, 4]))], v[[2, 3, 4]])
