"""Rotation conventions: round trips and the REP-103 axis changes."""

import numpy as np
import pytest

from replay import rotation as rot


@pytest.fixture
def angles():
    rng = np.random.default_rng(3)
    return (rng.uniform(-3, 3, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(-3.1, 3.1, 500))


def test_euler_quat_matrix_round_trip(angles):
    roll, pitch, yaw = angles
    q = rot.quat_from_euler(roll, pitch, yaw)
    r2, p2, y2 = rot.euler_from_quat(q)
    np.testing.assert_allclose(np.column_stack([r2, p2, y2]), np.column_stack(angles), atol=1e-9)
    # mat_nb = Rz(yaw) Ry(pitch) Rx(roll), written out for one sample
    r, p, y = roll[0], pitch[0], yaw[0]
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    np.testing.assert_allclose(rot.mat_from_quat(q[0]), rz @ ry @ rx, atol=1e-12)


def test_rotvec_and_product(angles):
    rng = np.random.default_rng(4)
    axis = rng.normal(0, 1, (200, 3))
    rv = axis / np.linalg.norm(axis, axis=1, keepdims=True) * rng.uniform(0, 3.1, (200, 1))
    q = rot.quat_from_rotvec(rv)  # angles below pi: the rotation vector is unique
    np.testing.assert_allclose(rot.rotvec_from_quat(q), rv, atol=1e-9)
    # composition of quaternions is composition of matrices
    q2 = rot.quat_from_rotvec(rng.normal(0, 1, (200, 3)))
    np.testing.assert_allclose(
        rot.mat_from_quat(rot.quat_multiply(q, q2)),
        rot.mat_from_quat(q) @ rot.mat_from_quat(q2),
        atol=1e-12,
    )
    tiny = rot.quat_from_rotvec(np.array([1e-9, -2e-9, 3e-9]))
    np.testing.assert_allclose(rot.rotvec_from_quat(tiny), [1e-9, -2e-9, 3e-9], rtol=1e-6)


def test_ros_axes_conversion_matches_matrices(angles):
    q_nb = rot.quat_from_euler(*angles)
    q_enu_flu = rot.quat_enu_flu_from_quat_nb(q_nb)
    expected = rot.MAT_ENU_NED @ rot.mat_from_quat(q_nb) @ rot.MAT_FLU_FRD
    np.testing.assert_allclose(rot.mat_from_quat(q_enu_flu), expected, atol=1e-12)
    back = rot.quat_nb_from_quat_enu_flu(q_enu_flu)
    np.testing.assert_allclose(rot.mat_from_quat(back), rot.mat_from_quat(q_nb), atol=1e-12)


def test_heading_east_level_is_ros_yaw_zero():
    # a level vehicle facing east: yaw 90 deg in NED, identity in ENU/FLU (x forward = east)
    q = rot.quat_enu_flu_from_quat_nb(rot.quat_from_euler(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(np.abs(q), [1, 0, 0, 0], atol=1e-12)
