"""The headset (OpenXR) to robot-world mapping on known poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrtk.frames import XROBOTOOLKIT_ROTATION, FrameMapping, headset_to_robot
from xrtk.types import Pose, axis_angle_matrix, matrix_to_quat, quat_to_matrix


def test_default_rotation_is_xrobotoolkits():
    assert np.array_equal(XROBOTOOLKIT_ROTATION, [[0, 0, -1], [-1, 0, 0], [0, 1, 0]])


@pytest.mark.parametrize(
    "xr, robot",
    [
        ((0, 0, -1), (1, 0, 0)),  # forward in OpenXR (-Z) -> robot +X
        ((0, 1, 0), (0, 0, 1)),  # up -> up
        ((1, 0, 0), (0, -1, 0)),  # right -> robot -Y (robot +Y is left)
        ((0.2, -0.3, -0.4), (0.4, -0.2, -0.3)),
    ],
)
def test_positions(xr, robot):
    out = headset_to_robot(Pose(np.array(xr, float)))
    assert np.allclose(out.position, robot)


def test_identity_orientation_stays_identity():
    out = headset_to_robot(Pose(np.zeros(3), np.array([0, 0, 0, 1.0])))
    assert np.allclose(quat_to_matrix(out.quaternion), np.eye(3))


def test_yaw_left_about_headset_up_is_yaw_left_about_robot_z():
    q = matrix_to_quat(axis_angle_matrix((0, 1, 0), math.radians(30)))
    out = headset_to_robot(Pose(np.zeros(3), q))
    assert np.allclose(
        quat_to_matrix(out.quaternion), axis_angle_matrix((0, 0, 1), math.radians(30)), atol=1e-12
    )


def test_pitch_up_is_negative_rotation_about_robot_y():
    # OpenXR pitch up = +rotation about +X (right); robot right is -Y, so it is a rotation about -Y.
    q = matrix_to_quat(axis_angle_matrix((1, 0, 0), 0.4))
    out = headset_to_robot(Pose(np.zeros(3), q))
    assert np.allclose(quat_to_matrix(out.quaternion), axis_angle_matrix((0, -1, 0), 0.4), atol=1e-12)


def test_translation_and_custom_rotation():
    m = FrameMapping(np.eye(3), np.array([0.1, 0.2, 0.3]))
    out = headset_to_robot(Pose(np.array([1.0, 2.0, 3.0])), m)
    assert np.allclose(out.position, [1.1, 2.2, 3.3])


def test_rejects_improper_rotation():
    with pytest.raises(ValueError, match="proper rotation"):
        FrameMapping(np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize("rotation", [np.eye(2), [[1, 0, 0], [0, 1]], [1, 0, 0], "eye"])
def test_a_wrong_shape_is_named_not_reshaped(rotation):
    with pytest.raises(ValueError, match=r"^rotation: expected a 3x3 matrix \(3 rows of 3 numbers\), got "):
        FrameMapping(rotation)
    with pytest.raises(ValueError, match=r"^translation: expected 3 numbers"):
        FrameMapping(np.eye(3), [0.0, 1.0])
    assert np.array_equal(FrameMapping(np.eye(3).ravel()).rotation, np.eye(3))  # 9 numbers in a row are fine


def test_pose_roundtrip_and_inverse():
    p = Pose(np.array([0.1, -0.2, 0.3]), matrix_to_quat(axis_angle_matrix((1, 2, 3), 0.7)))
    assert np.allclose((p @ p.inverse()).to_matrix(), np.eye(4), atol=1e-12)
    assert np.allclose(Pose.from_matrix(p.to_matrix()).to_array(), p.to_array())


def test_pose7_is_the_matrix_mapping_in_floats():
    """The per-tick float path maps like R p + t and R r R^T, for any proper rotation, with w >= 0."""
    rng = np.random.default_rng(5)
    for m in (FrameMapping(), FrameMapping(axis_angle_matrix((1, 2, 3), 0.7), np.array([0.1, -0.2, 0.3]))):
        for _ in range(20):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)  # both signs of w
            p = rng.normal(size=3)
            out = m.pose7(p.tolist() + q.tolist())
            assert np.allclose(out[:3], m.point(p), atol=1e-12)
            assert out[6] >= 0.0
            assert np.allclose(
                quat_to_matrix(np.array(out[3:])), m.orientation(quat_to_matrix(q)), atol=1e-12
            )


def test_a_mapping_is_a_value():
    m = FrameMapping()
    with pytest.raises(AttributeError):
        m.rotation = np.eye(3)  # type: ignore[misc]
    with pytest.raises(ValueError):
        m.translation[0] = 1.0  # read-only: pose7 keeps them as floats
