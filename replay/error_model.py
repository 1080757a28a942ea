"""The INS error model of the loosely coupled filter: 22 states, their dynamics F, G and Q.

State layout (declared once; errors are INS minus true):

=========== ======= ==========================================================================
slice       unit    meaning
=========== ======= ==========================================================================
POS 0:3     m       position error, NED: ``((lat_i - lat)(R_M + h), (lon_i - lon)(R_N + h)
                    cos lat, -(h_i - h))``
VEL 3:6     m/s     velocity error, NED components ``v_i - v``
ATT 6:9     rad     misalignment ``phi`` about the NED axes: ``mat_nb_ins = (I - [phi x]) mat_nb``
ACC_BIAS    m/s^2   accelerometer constant bias, body
ACC_DRIFT   m/s^2   accelerometer Gauss-Markov drift, body
GYRO_BIAS   rad/s   gyro constant bias, body
GYRO_DRIFT  rad/s   gyro Gauss-Markov drift, body
BARO 21     m       barometer dynamic error (Gauss-Markov)
=========== ======= ==========================================================================

The paper's attitude errors (roll, yaw, pitch about X north, Y up, Z east) map to ``phi`` as
``(phi_N, -phi_D, phi_E)``.

F is the full first-order linearisation of the mechanization's continuous equations
(``replay.strapdown``): position from the geodetic rates including the curvature terms,
velocity with ``[f_n x] phi``, Coriolis and transport-rate variations with latitude, height and
velocity, the gravity gradient; attitude with ``-w_in x phi + dw_in - mat_nb dw_b``. SPEC.md's eq.
8 is a subset of it. The tests check every column against finite differences of the equations.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.rotation import skew
from replay.specs import ImuSpec, SensorSpec

FloatArray = NDArray[np.float64]

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
ACC_BIAS = slice(9, 12)
ACC_DRIFT = slice(12, 15)
GYRO_BIAS = slice(15, 18)
GYRO_DRIFT = slice(18, 21)
BARO = slice(21, 22)
N_STATES = 22
#: state names, in order, for reports and exports
NAMES = (
    *(f"pos_{a}_m" for a in "ned"),
    *(f"vel_{a}_mps" for a in "ned"),
    *(f"att_{a}_rad" for a in "ned"),
    *(f"accel_bias_{a}_mps2" for a in "xyz"),
    *(f"accel_drift_{a}_mps2" for a in "xyz"),
    *(f"gyro_bias_{a}_radps" for a in "xyz"),
    *(f"gyro_drift_{a}_radps" for a in "xyz"),
    "baro_error_m",
)


def _radii_derivatives(lat: float) -> tuple[float, float, float, float]:
    """``R_M, R_N`` and their derivatives with latitude (m, m/rad)."""
    s, c = math.sin(lat), math.cos(lat)
    w2 = 1.0 - earth.E2 * s * s
    r_m = earth.A * (1.0 - earth.E2) / w2**1.5
    r_n = earth.A / math.sqrt(w2)
    dr_m = 3.0 * earth.A * (1.0 - earth.E2) * earth.E2 * s * c / w2**2.5
    dr_n = earth.A * earth.E2 * s * c / w2**1.5
    return r_m, r_n, dr_m, dr_n


def _gravity_derivatives(lat: float, h: float) -> tuple[float, float]:
    """``dg/dlat`` (m/s^2/rad) and ``dg/dh`` (1/s^2) of the normal gravity model."""
    eps_lat, eps_h = 1e-7, 1e-2
    d_lat = (earth.gravity(lat + eps_lat, h) - earth.gravity(lat - eps_lat, h)) / (2 * eps_lat)
    d_h = (earth.gravity(lat, h + eps_h) - earth.gravity(lat, h - eps_h)) / (2 * eps_h)
    return float(d_lat), float(d_h)


def transition_matrix(
    lat: float,
    h: float,
    velocity_n: FloatArray,
    mat_nb: FloatArray,
    f_b: FloatArray,
    imu: ImuSpec,
    baro_tau_s: float,
) -> FloatArray:
    """Continuous-time error dynamics ``d(dx)/dt = F dx`` at one navigation state, (22, 22).

    Parameters
    ----------
    lat, h : float
        Latitude (rad) and ellipsoidal height (m).
    velocity_n : (3,) float64
        NED velocity, m/s.
    mat_nb : (3, 3) float64
        Body-to-NED rotation.
    f_b : (3,) float64
        Specific force, body, m/s^2.
    imu : ImuSpec
        Correlation times of the drifts.
    baro_tau_s : float
        Correlation time of the baro dynamic error, s.
    """
    vn, ve, vd = velocity_n
    r_m, r_n, dr_m, dr_n = _radii_derivatives(lat)
    rmh, rnh = r_m + h, r_n + h
    s, c = math.sin(lat), math.cos(lat)
    t = s / c
    w = earth.RATE
    lat_dot = vn / rmh
    h_dot = -vd
    # position-error map: dlat = dp_N / rmh, dlon = dp_E / (rnh c), dh = -dp_D
    d_lat = np.array([1.0 / rmh, 0.0, 0.0])
    d_h = np.array([0.0, 0.0, -1.0])
    f = np.zeros((N_STATES, N_STATES))
    # position rows (derived from the geodetic rates; the R_M' terms cancel in the north row)
    f[0, 3] = 1.0
    f[0, 0] = h_dot / rmh
    f[0, 2] = vn / rmh
    f[1, 4] = 1.0
    f[1, 0] = ve * (t - dr_n / rnh) / rmh
    f[1, 1] = (dr_n * lat_dot + h_dot) / rnh - t * lat_dot
    f[1, 2] = ve / rnh
    f[2, 5] = 1.0
    # rates and their variations
    w_ie = np.array([w * c, 0.0, -w * s])
    w_en = np.array([ve / rnh, -vn / rmh, -ve * t / rnh])
    dwie_dlat = np.array([-w * s, 0.0, -w * c])
    dwen_dlat = np.array(
        [-ve * dr_n / rnh**2, vn * dr_m / rmh**2, -ve * (1.0 / (c * c) / rnh - t * dr_n / rnh**2)]
    )
    dwen_dh = np.array([-ve / rnh**2, vn / rmh**2, ve * t / rnh**2])
    dwen_dv = np.array([[0.0, 1.0 / rnh, 0.0], [-1.0 / rmh, 0.0, 0.0], [0.0, -t / rnh, 0.0]])
    # d(w) / d(pos error) as 3x3 blocks
    dwie_dp = np.outer(dwie_dlat, d_lat)
    dwen_dp = np.outer(dwen_dlat, d_lat) + np.outer(dwen_dh, d_h)
    v = np.asarray(velocity_n, dtype=float)
    f_n = mat_nb @ f_b
    # velocity rows: dv' = [f_n x] phi + C db_a - (2 w_ie + w_en) x dv - (2 dw_ie + dw_en) x v + dg
    f[VEL, ATT] = skew(f_n)
    f[VEL, VEL] = -skew(2.0 * w_ie + w_en) + skew(v) @ dwen_dv
    f[VEL, POS] = skew(v) @ (2.0 * dwie_dp + dwen_dp)
    dg_dlat, dg_dh = _gravity_derivatives(lat, h)
    f[5, POS] += dg_dlat * d_lat + dg_dh * d_h
    f[VEL, ACC_BIAS] = mat_nb
    f[VEL, ACC_DRIFT] = mat_nb
    # attitude rows: phi' = -w_in x phi + dw_in - C dw_b
    f[ATT, ATT] = -skew(w_ie + w_en)
    f[ATT, POS] = dwie_dp + dwen_dp
    f[ATT, VEL] = dwen_dv
    f[ATT, GYRO_BIAS] = -mat_nb
    f[ATT, GYRO_DRIFT] = -mat_nb
    # sensor error states: constants and Gauss-Markov decays
    f[ACC_DRIFT, ACC_DRIFT] = -np.eye(3) / imu.accel.drift.tau_s
    f[GYRO_DRIFT, GYRO_DRIFT] = -np.eye(3) / imu.gyro.drift.tau_s
    f[BARO, BARO] = -1.0 / baro_tau_s
    return f


def noise_input(mat_nb: FloatArray) -> FloatArray:
    """G, (22, 13): white accelerometer and gyro noise (body), the drifts' and baro's drives."""
    g = np.zeros((N_STATES, 13))
    g[VEL, 0:3] = mat_nb
    g[ATT, 3:6] = -mat_nb
    g[ACC_DRIFT, 6:9] = np.eye(3)
    g[GYRO_DRIFT, 9:12] = np.eye(3)
    g[21, 12] = 1.0
    return g


def discrete_noise(sensors: SensorSpec, mat_nb: FloatArray, dt: float) -> FloatArray:
    """``G Q G'`` over a step ``dt`` (s), discretised as SPEC.md says, (22, 22).

    White sensor noise of density N adds ``N^2 dt`` to the velocity / attitude error variance; a
    Gauss-Markov state adds ``sigma^2 (1 - exp(-2 dt / tau))`` (exact for the step).
    """
    imu = sensors.imu
    g = noise_input(mat_nb)
    q = np.zeros(13)
    q[0:3] = imu.accel.noise_density**2 * dt
    q[3:6] = imu.gyro.noise_density**2 * dt
    q[6:9] = imu.accel.drift.sigma**2 * (1.0 - math.exp(-2.0 * dt / imu.accel.drift.tau_s))
    q[9:12] = imu.gyro.drift.sigma**2 * (1.0 - math.exp(-2.0 * dt / imu.gyro.drift.tau_s))
    b = sensors.baro.dynamic_error
    q[12] = b.sigma**2 * (1.0 - math.exp(-2.0 * dt / b.tau_s))
    return (g * q) @ g.T
