"""ClutchedPoseTracker: engage, follow, release, re-engage without a jump; scale, workspace, reset."""

from __future__ import annotations

import numpy as np

from xrtk.plugins.ik.clutch import ClutchedPoseTracker
from xrtk.types import Pose, axis_angle_matrix, matrix_to_quat


def pose(p, axis=(0, 0, 1), angle=0.0):
    return Pose(np.array(p, float), matrix_to_quat(axis_angle_matrix(axis, angle)))


EE = pose([0.5, 0.2, 0.3], (1, 0, 0), 0.3)


def test_engage_follow_release_reengage_without_jump():
    c = ClutchedPoseTracker(threshold=0.5)
    assert c.update(0.0, pose([1, 1, 1]), EE) is None  # never engaged: no target
    t = c.update(1.0, pose([1, 1, 1]), EE)  # engage: target = ee pose
    assert c.engaged and c.just_engaged and c.engagements == 1
    np.testing.assert_allclose(t.to_matrix(), EE.to_matrix(), atol=1e-12)
    # follow the device's displacement and rotation (world frame)
    t = c.update(1.0, pose([1.1, 1.0, 0.95], (0, 0, 1), 0.2), EE)
    np.testing.assert_allclose(t.position, EE.position + [0.1, 0.0, -0.05], atol=1e-12)
    np.testing.assert_allclose(t.rotation, axis_angle_matrix((0, 0, 1), 0.2) @ EE.rotation, atol=1e-12)
    # release: the target freezes although the device keeps moving
    frozen = t
    t = c.update(0.0, pose([2, 2, 2]), EE)
    assert not c.engaged
    np.testing.assert_allclose(t.position, frozen.position)
    # re-engage far away: the target starts where the arm is (anchor), no jump
    moved_ee = Pose(frozen.position + 0.001, frozen.quaternion)
    t = c.update(1.0, pose([-3, 5, 0], (0, 1, 0), 1.0), moved_ee)
    assert c.engagements == 2
    np.testing.assert_allclose(t.position, moved_ee.position, atol=1e-12)
    t = c.update(1.0, pose([-3, 5, 0.02], (0, 1, 0), 1.0), moved_ee)
    np.testing.assert_allclose(t.position, moved_ee.position + [0, 0, 0.02], atol=1e-12)


def test_hysteresis_scale_and_workspace():
    c = ClutchedPoseTracker(
        threshold=0.5, hysteresis=0.1, scale=0.5, workspace=(np.array([-1, -1, 0.0]), np.array([1, 1, 0.35]))
    )
    c.update(0.6, pose([0, 0, 0]), EE)
    assert c.engaged
    c.update(0.45, pose([0, 0, 0]), EE)  # inside the hysteresis band: stays engaged
    assert c.engaged
    t = c.update(0.45, pose([0.2, 0, 0]), EE)
    np.testing.assert_allclose(t.position, EE.position + [0.1, 0, 0])  # scaled by 0.5
    t = c.update(0.45, pose([0.2, 0, 0.4]), EE)  # z would be 0.5: clamped to the box
    assert t.position[2] == 0.35
    c.update(0.39, pose([0, 0, 0]), EE)
    assert not c.engaged


def test_reset_requires_a_fresh_press():
    c = ClutchedPoseTracker()
    c.update(1.0, pose([0, 0, 0]), EE)
    c.reset()  # watchdog stop with the grip still held
    c.update(1.0, pose([0.1, 0, 0]), EE)
    assert not c.engaged, "must not resume while the grip stays pressed"
    c.update(0.0, pose([0.1, 0, 0]), EE)
    c.update(1.0, pose([0.1, 0, 0]), EE)
    assert c.engaged and c.engagements == 2


def test_lost_device_releases():
    c = ClutchedPoseTracker()
    c.update(1.0, pose([0, 0, 0]), EE)
    t = c.update(1.0, None, EE)
    assert not c.engaged and t is not None


def test_absurd_target_is_refused_and_the_next_engage_starts_fresh():
    c = ClutchedPoseTracker(scale=1e300)  # any device motion lands the target absurdly far away
    c.update(1.0, pose([0, 0, 0]), EE)
    t = c.update(1.0, pose([0.1, 0, 0]), EE)
    assert c.rejected == 1 and not c.engaged
    np.testing.assert_array_equal(t.position, EE.position)  # the previous target stands
    moved_ee = pose([0.4, 0.1, 0.2])
    t = c.update(1.0, pose([0.1, 0, 0]), moved_ee)  # grip still held: engages afresh where the arm is
    assert c.engaged and c.engagements == 2
    np.testing.assert_array_equal(t.position, moved_ee.position)


def test_missing_or_non_finite_anchor_postpones_the_engage():
    c = ClutchedPoseTracker()
    assert c.update(1.0, pose([0, 0, 0]), lambda: None) is None and not c.engaged
    assert c.update(1.0, pose([0, 0, 0]), Pose(np.array([np.nan, 0, 0]))) is None and not c.engaged
    assert c.update(1.0, pose([0, 0, 0]), EE) is not None and c.engaged and c.engagements == 1
    c.update(float("nan"), pose([0, 0, 0]), EE)  # a value that is not a number: no sample, released
    assert not c.engaged


def test_step_on_floats_is_update_on_poses():
    """The per-tick path (7 floats in, ``matrix`` out) and the Pose path give the same targets, and
    ``matrix`` is the target as a 4x4 (what the IK backend receives)."""
    from xrtk.plugins.ik.clutch import pose7

    a, b = ClutchedPoseTracker(scale=1.3), ClutchedPoseTracker(scale=1.3)
    rng = np.random.default_rng(3)
    for k in range(40):
        dev = pose(rng.normal(size=3) * 0.1, rng.normal(size=3), rng.normal() * 0.5)
        grip = 0.0 if 15 <= k < 18 else 1.0  # a release and a re-engage on the way
        t = a.update(grip, dev, EE)
        engaged = b.step(grip, pose7(dev), EE)
        assert engaged == a.engaged == b.engaged
        np.testing.assert_allclose(b.target.to_matrix(), t.to_matrix(), atol=1e-12)
        np.testing.assert_allclose(b.matrix, t.to_matrix(), atol=1e-12)
    assert a.engagements == b.engagements == 2


def test_quaternion_helpers_agree_with_the_matrix_ones():
    from xrtk.plugins.ik.clutch import pose_matrix, quat_multiply
    from xrtk.types import quat_to_matrix

    rng = np.random.default_rng(4)
    for _ in range(20):
        qa, qb = (matrix_to_quat(axis_angle_matrix(rng.normal(size=3), rng.normal())) for _ in range(2))
        ab = np.array(quat_multiply(qa.tolist(), qb.tolist()))
        np.testing.assert_allclose(quat_to_matrix(ab), quat_to_matrix(qa) @ quat_to_matrix(qb), atol=1e-12)
        p = rng.normal(size=3)
        np.testing.assert_allclose(pose_matrix(p.tolist(), ab.tolist()), Pose(p, ab).to_matrix(), atol=1e-12)
