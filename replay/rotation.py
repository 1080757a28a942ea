"""Rotations: quaternions (scalar first ``[w, x, y, z]``), rotation matrices, Euler angles, rotation
vectors. Vectorised over leading dimensions.

``quat_ab`` / ``mat_ab`` map frame-b coordinates to frame a. Euler angles are ZYX
(yaw, then pitch, then roll), so that ``mat_nb = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay.jit import njit

FloatArray = NDArray[np.float64]


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``[v x]``, shape ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


@njit(cache=True, no_cpython_wrapper=True)
def quat_multiply_into(p, q, out):  # pragma: no cover - compiled
    """Hamilton product ``p * q`` of two (4,) quaternions into ``out`` (4,)."""
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]


@njit(cache=True)
def _rows_multiply(p, q, out):  # pragma: no cover - compiled
    for i in range(out.shape[0]):
        quat_multiply_into(p[i], q[i], out[i])


def _rows(a: ArrayLike, width: int) -> tuple[FloatArray, tuple[int, ...]]:
    """``a`` (..., width) as a contiguous (n, width) array, and the leading shape."""
    a = np.asarray(a, dtype=float)
    return np.ascontiguousarray(a.reshape(-1, width)), a.shape[:-1]


def quat_multiply(q: ArrayLike, r: ArrayLike) -> FloatArray:
    """Hamilton product ``q * r``, shape ``(..., 4)`` (broadcasting)."""
    q, r = np.broadcast_arrays(np.asarray(q, dtype=float), np.asarray(r, dtype=float))
    q2, shape = _rows(q, 4)
    r2, _ = _rows(r, 4)
    out = np.empty_like(q2)
    _rows_multiply(q2, r2, out)
    return out.reshape(*shape, 4)


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate (inverse of a unit quaternion), shape ``(..., 4)``."""
    out = np.array(q, dtype=float, copy=True)
    out[..., 1:] *= -1.0
    return out


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion with non-negative scalar part, shape ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


@njit(cache=True, no_cpython_wrapper=True)
def quat_from_rotvec_into(x, y, z, out):  # pragma: no cover - compiled
    """Quaternion of the rotation vector ``(x, y, z)`` (rad) into ``out`` (4,)."""
    a = np.sqrt(x * x + y * y + z * z)
    k = 0.5 - a * a / 48.0 if a < 1e-6 else np.sin(0.5 * a) / a  # sin(a/2)/a, Taylor near 0
    out[0] = np.cos(0.5 * a)
    out[1] = k * x
    out[2] = k * y
    out[3] = k * z


@njit(cache=True)
def _rows_from_rotvec(rv, out):  # pragma: no cover - compiled
    for i in range(out.shape[0]):
        quat_from_rotvec_into(rv[i, 0], rv[i, 1], rv[i, 2], out[i])


def quat_from_rotvec(rv: ArrayLike) -> FloatArray:
    """Quaternion of a rotation vector (rad, shape ``(..., 3)``), shape ``(..., 4)``."""
    rv2, shape = _rows(rv, 3)
    out = np.empty((rv2.shape[0], 4))
    _rows_from_rotvec(rv2, out)
    return out.reshape(*shape, 4)


def rotvec_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation vector (rad, shape ``(..., 3)``) of a quaternion, angle in ``[0, pi]``."""
    q = quat_normalize(q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-9
    k = np.where(small, 2.0 / np.where(small, q[..., :1], 1.0), angle / np.where(small, 1.0, s))
    return k * q[..., 1:]


@njit(cache=True, no_cpython_wrapper=True)
def mat_from_quat_into(q, out):  # pragma: no cover - compiled
    """Rotation matrix of a unit (4,) quaternion into ``out`` (3, 3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - w * z)
    out[0, 2] = 2 * (x * z + w * y)
    out[1, 0] = 2 * (x * y + w * z)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - w * x)
    out[2, 0] = 2 * (x * z - w * y)
    out[2, 1] = 2 * (y * z + w * x)
    out[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def _rows_mat(q, out):  # pragma: no cover - compiled
    for i in range(out.shape[0]):
        mat_from_quat_into(q[i], out[i])


def mat_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a unit quaternion, shape ``(..., 3, 3)``."""
    q2, shape = _rows(q, 4)
    out = np.empty((q2.shape[0], 3, 3))
    _rows_mat(q2, out)
    return out.reshape(*shape, 3, 3)


def quat_from_euler(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """Quaternion ``quat_nb`` of ZYX Euler angles (rad), shape ``(..., 4)``."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def euler_from_quat(q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ZYX Euler angles ``(roll, pitch, yaw)`` (rad) of ``quat_nb``; yaw in ``(-pi, pi]``."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def mat_from_euler(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """``mat_nb = Rz(yaw) Ry(pitch) Rx(roll)``, shape ``(..., 3, 3)``."""
    return mat_from_quat(quat_from_euler(roll, pitch, yaw))


# Fixed axis changes used at the edges (ROS REP-103): both are their own inverse.
MAT_FLU_FRD = np.diag([1.0, -1.0, -1.0])  #: body FRD -> FLU (and back)
MAT_ENU_NED = np.array(
    [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
)  #: NED -> ENU (and back)


def quat_enu_flu_from_quat_nb(quat_nb: ArrayLike) -> FloatArray:
    """Attitude of the FLU body in ENU (ROS convention) from ``quat_nb`` (FRD in NED).

    ``mat_enu_flu = MAT_ENU_NED @ mat_nb @ MAT_FLU_FRD``; as quaternions this is
    ``q_enu_ned * quat_nb * q_frd_flu`` with the two fixed 180-degree rotations.
    """
    return quat_normalize(quat_multiply(quat_multiply(_Q_ENU_NED, quat_nb), _Q_FRD_FLU))


def quat_nb_from_quat_enu_flu(quat_enu_flu: ArrayLike) -> FloatArray:
    """Inverse of :func:`quat_enu_flu_from_quat_nb`."""
    return quat_normalize(quat_multiply(quat_multiply(_Q_ENU_NED, quat_enu_flu), _Q_FRD_FLU))


_S = np.sqrt(0.5)
_Q_ENU_NED = np.array([0.0, _S, _S, 0.0])  # 180 deg about (N + E)/sqrt(2): NED -> ENU axes
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: FLU -> FRD axes
