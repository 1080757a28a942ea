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
velocity, the gravity gradient; attitude with ``-w_in x phi + dw_in - mat_nb dw_b``. The
paper's eq. 8 (docs/paper.md) is a subset of it. The tests check every column against finite
differences of the equations.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.jit import njit
from replay.specs import ImuSpec, SensorSpec

FloatArray = NDArray[np.float64]

# state offsets: integers (compile-time constants inside numba) and the named slices
POS0, VEL0, ATT0 = 0, 3, 6
ACC_BIAS0, ACC_DRIFT0, GYRO_BIAS0, GYRO_DRIFT0, BARO0 = 9, 12, 15, 18, 21
N_STATES = 22
POS = slice(POS0, POS0 + 3)
VEL = slice(VEL0, VEL0 + 3)
ATT = slice(ATT0, ATT0 + 3)
ACC_BIAS = slice(ACC_BIAS0, ACC_BIAS0 + 3)
ACC_DRIFT = slice(ACC_DRIFT0, ACC_DRIFT0 + 3)
GYRO_BIAS = slice(GYRO_BIAS0, GYRO_BIAS0 + 3)
GYRO_DRIFT = slice(GYRO_DRIFT0, GYRO_DRIFT0 + 3)
BARO = slice(BARO0, BARO0 + 1)
#: the navigation error states (dense rows of Phi) and the sensor-error states after them
N_NAV = ATT0 + 3
SENSORS = slice(N_NAV, N_STATES)
N_SENSORS = N_STATES - N_NAV
#: the sensor-error columns (13: the filter's IMU and baro compensation, the smoother's and the
#: export's sensor estimates), as slices into ``x[SENSORS]``, in the states' order
SE_ACC_BIAS = slice(ACC_BIAS0 - N_NAV, ACC_BIAS0 - N_NAV + 3)
SE_ACC_DRIFT = slice(ACC_DRIFT0 - N_NAV, ACC_DRIFT0 - N_NAV + 3)
SE_GYRO_BIAS = slice(GYRO_BIAS0 - N_NAV, GYRO_BIAS0 - N_NAV + 3)
SE_GYRO_DRIFT = slice(GYRO_DRIFT0 - N_NAV, GYRO_DRIFT0 - N_NAV + 3)
SE_BARO = BARO0 - N_NAV
#: with a magnetometer, three more states after them: the body field's hard iron (true minus
#: estimated, tesla, body FRD), a random constant; F and Qd leave them alone (zero rows)
MAG0 = N_STATES
MAG = slice(MAG0, MAG0 + 3)
N_STATES_MAG = N_STATES + 3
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
    *(f"mag_hard_iron_{a}_t" for a in "xyz"),
)


_A, _E2, _W = earth.A, earth.E2, earth.RATE
N = N_STATES


@njit(cache=True, no_cpython_wrapper=True)
def _skew_into(out, x, y, z, sign):  # pragma: no cover - compiled
    """The off-diagonal entries of the (3, 3) block ``out`` = sign * [v x], v = (x, y, z).

    ``out`` is a block view (one layout at every call: numba compiles this once, where literal
    offsets compiled it once per block)."""
    out[0, 1] = -z * sign
    out[0, 2] = y * sign
    out[1, 0] = z * sign
    out[1, 2] = -x * sign
    out[2, 0] = -y * sign
    out[2, 1] = x * sign


#: rows of ``transition_into``'s workspace, (TRANSITION_WORK, 3) float64
TRANSITION_WORK = 18


@njit(cache=True)
def transition_into(lat, h, v, c, f_b, tau_a, tau_g, tau_b, f, work):  # pragma: no cover
    """F at one navigation state into ``f`` (n, n), n >= 22 (the states after the 22nd, the
    magnetometer's hard iron, are random constants: zero rows); see :func:`transition_matrix`.

    ``work`` (TRANSITION_WORK, 3) holds its rates and their derivatives: the filter rebuilds F
    at every epoch, and allocates nothing there.
    """
    f[:, :] = 0.0
    work[:, :] = 0.0
    w_ie, w_en, dwie_dlat = work[0], work[1], work[2]
    dwen_dlat, dwen_dh, f_n = work[3], work[4], work[5]
    # 3x3 blocks, as views of one layout (_skew_into's)
    dwen_dv, dwie_dp = work[6:9, 0:3], work[9:12, 0:3]
    dwen_dp, sv = work[12:15, 0:3], work[15:18, 0:3]
    vn, ve, vd = v[0], v[1], v[2]
    s, co = np.sin(lat), np.cos(lat)
    w2 = 1.0 - _E2 * s * s
    r_m, r_n = earth.radii_jit(lat)
    dr_m = 3.0 * _A * (1.0 - _E2) * _E2 * s * co / w2**2.5
    dr_n = _A * _E2 * s * co / w2**1.5
    rmh, rnh = r_m + h, r_n + h
    t = s / co
    lat_dot = vn / rmh
    h_dot = -vd
    pn, pe, pd = POS0, POS0 + 1, POS0 + 2
    f[pn, VEL0] = 1.0
    f[pn, pn] = h_dot / rmh
    f[pn, pd] = vn / rmh
    f[pe, VEL0 + 1] = 1.0
    f[pe, pn] = ve * (t - dr_n / rnh) / rmh
    f[pe, pe] = (dr_n * lat_dot + h_dot) / rnh - t * lat_dot
    f[pe, pd] = ve / rnh
    f[pd, VEL0 + 2] = 1.0
    w_ie[0], w_ie[1], w_ie[2] = _W * co, 0.0, -_W * s
    w_en[0], w_en[1], w_en[2] = ve / rnh, -vn / rmh, -ve * t / rnh
    dwie_dlat[0], dwie_dlat[1], dwie_dlat[2] = -_W * s, 0.0, -_W * co
    dwen_dlat[0] = -ve * dr_n / rnh**2
    dwen_dlat[1] = vn * dr_m / rmh**2
    dwen_dlat[2] = -ve * (1.0 / (co * co) / rnh - t * dr_n / rnh**2)
    dwen_dh[0], dwen_dh[1], dwen_dh[2] = -ve / rnh**2, vn / rmh**2, ve * t / rnh**2
    dwen_dv[0, 1] = 1.0 / rnh
    dwen_dv[1, 0] = -1.0 / rmh
    dwen_dv[2, 1] = -t / rnh
    # d(w)/d(position error): columns N (via dlat = dp_N / rmh) and D (dh = -dp_D)
    for i in range(3):
        dwie_dp[i, 0] = dwie_dlat[i] / rmh
        dwen_dp[i, 0] = dwen_dlat[i] / rmh
        dwen_dp[i, 2] = -dwen_dh[i]
    _skew_into(sv, vn, ve, vd, 1.0)
    for i in range(3):
        f_n[i] = c[i, 0] * f_b[0] + c[i, 1] * f_b[1] + c[i, 2] * f_b[2]
    _skew_into(f[VEL0 : VEL0 + 3, ATT0 : ATT0 + 3], f_n[0], f_n[1], f_n[2], 1.0)
    wc0, wc1, wc2 = 2.0 * w_ie[0] + w_en[0], 2.0 * w_ie[1] + w_en[1], 2.0 * w_ie[2] + w_en[2]
    _skew_into(f[VEL0 : VEL0 + 3, VEL0 : VEL0 + 3], wc0, wc1, wc2, -1.0)
    for i in range(3):  # [v x] dw_en/dv and [v x] (2 dw_ie/dp + dw_en/dp)
        for j in range(3):
            acc_v, acc_p = 0.0, 0.0
            for k in range(3):
                acc_v += sv[i, k] * dwen_dv[k, j]
                acc_p += sv[i, k] * (2.0 * dwie_dp[k, j] + dwen_dp[k, j])
            f[VEL0 + i, VEL0 + j] += acc_v
            f[VEL0 + i, POS0 + j] = acc_p
    eps_lat, eps_h = 1e-7, 1e-2
    gravity = earth.gravity_jit
    dg_dlat = (gravity(lat + eps_lat, h) - gravity(lat - eps_lat, h)) / (2 * eps_lat)
    dg_dh = (gravity(lat, h + eps_h) - gravity(lat, h - eps_h)) / (2 * eps_h)
    f[VEL0 + 2, pn] += dg_dlat / rmh
    f[VEL0 + 2, pd] += -dg_dh
    wi0, wi1, wi2 = w_ie[0] + w_en[0], w_ie[1] + w_en[1], w_ie[2] + w_en[2]
    _skew_into(f[ATT0 : ATT0 + 3, ATT0 : ATT0 + 3], wi0, wi1, wi2, -1.0)
    # element by element: a block assignment would make numba compile its shape-mismatch
    # message (seconds on a first run)
    for i in range(3):
        for j in range(3):
            f[VEL0 + i, ACC_BIAS0 + j] = c[i, j]
            f[VEL0 + i, ACC_DRIFT0 + j] = c[i, j]
            f[ATT0 + i, POS0 + j] = dwie_dp[i, j] + dwen_dp[i, j]
            f[ATT0 + i, VEL0 + j] = dwen_dv[i, j]
            f[ATT0 + i, GYRO_BIAS0 + j] = -c[i, j]
            f[ATT0 + i, GYRO_DRIFT0 + j] = -c[i, j]
    for i in range(3):
        f[ACC_DRIFT0 + i, ACC_DRIFT0 + i] = -1.0 / tau_a
        f[GYRO_DRIFT0 + i, GYRO_DRIFT0 + i] = -1.0 / tau_g
    f[BARO0, BARO0] = -1.0 / tau_b


@njit(cache=True)
def noise_into(c, dt, n_a, n_g, s_a, tau_a, s_g, tau_g, s_b, tau_b, q):  # pragma: no cover
    """``G Q G'`` over ``dt`` into ``q`` (n, n), n >= 22 (nothing drives the states after the
    22nd); see :func:`discrete_noise`.

    G maps the accelerometer white noise (body) into the velocity rows through ``mat_nb``, the
    gyro noise into the attitude rows through ``-mat_nb``, and the drives of the drifts and the
    baro error onto their own states.
    """
    q[:, :] = 0.0
    qa, qg = n_a * n_a * dt, n_g * n_g * dt
    for i in range(3):
        for j in range(3):
            cc = c[i, 0] * c[j, 0] + c[i, 1] * c[j, 1] + c[i, 2] * c[j, 2]  # (C C')_ij
            q[VEL0 + i, VEL0 + j] = qa * cc
            q[ATT0 + i, ATT0 + j] = qg * cc
    for i in range(3):
        q[ACC_DRIFT0 + i, ACC_DRIFT0 + i] = s_a * s_a * (1.0 - np.exp(-2.0 * dt / tau_a))
        q[GYRO_DRIFT0 + i, GYRO_DRIFT0 + i] = s_g * s_g * (1.0 - np.exp(-2.0 * dt / tau_g))
    q[BARO0, BARO0] = s_b * s_b * (1.0 - np.exp(-2.0 * dt / tau_b))


#: how many entries of Qd ``noise_into`` can make non-zero, the length ``noise_pack_into`` keeps
N_QD = 25


@njit(cache=True, no_cpython_wrapper=True)
def noise_pack_into(q, out):  # pragma: no cover - compiled
    """The entries of ``q`` (n, n) that ``noise_into`` writes, into ``out`` (N_QD,): the
    velocity and the attitude 3 x 3 blocks row by row, then the diagonal of the accelerometer
    drift, the gyro drift and the baro error (all of Qd in 25 numbers instead of 253)."""
    for i in range(3):
        for j in range(3):
            out[3 * i + j] = q[VEL0 + i, VEL0 + j]
            out[9 + 3 * i + j] = q[ATT0 + i, ATT0 + j]
    for i in range(3):
        out[18 + i] = q[ACC_DRIFT0 + i, ACC_DRIFT0 + i]
        out[21 + i] = q[GYRO_DRIFT0 + i, GYRO_DRIFT0 + i]
    out[24] = q[BARO0, BARO0]


@njit(cache=True, no_cpython_wrapper=True)
def noise_unpack_into(packed, q):  # pragma: no cover - compiled
    """``noise_pack_into``'s inverse into ``q`` (n, n): writes those 25 entries and leaves the
    others as they are (zero them once)."""
    for i in range(3):
        for j in range(3):
            q[VEL0 + i, VEL0 + j] = packed[3 * i + j]
            q[ATT0 + i, ATT0 + j] = packed[9 + 3 * i + j]
    for i in range(3):
        q[ACC_DRIFT0 + i, ACC_DRIFT0 + i] = packed[18 + i]
        q[GYRO_DRIFT0 + i, GYRO_DRIFT0 + i] = packed[21 + i]
    q[BARO0, BARO0] = packed[24]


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
    f = np.zeros((N_STATES, N_STATES))
    transition_into(
        float(lat),
        float(h),
        np.ascontiguousarray(velocity_n, dtype=float),
        np.ascontiguousarray(mat_nb, dtype=float),
        np.ascontiguousarray(f_b, dtype=float),
        imu.accel.drift.tau_s,
        imu.gyro.drift.tau_s,
        float(baro_tau_s),
        f,
        np.empty((TRANSITION_WORK, 3)),
    )
    return f


def discrete_noise(sensors: SensorSpec, mat_nb: FloatArray, dt: float) -> FloatArray:
    """``G Q G'`` over a step ``dt`` (s), discretised as docs/paper.md says, (22, 22).

    White sensor noise of density N adds ``N^2 dt`` to the velocity / attitude error variance; a
    Gauss-Markov state adds ``sigma^2 (1 - exp(-2 dt / tau))`` (exact for the step).
    """
    imu, b = sensors.imu, sensors.baro.dynamic_error
    q = np.zeros((N_STATES, N_STATES))
    noise_into(
        np.ascontiguousarray(mat_nb, dtype=float),
        float(dt),
        imu.accel.noise_density,
        imu.gyro.noise_density,
        imu.accel.drift.sigma,
        imu.accel.drift.tau_s,
        imu.gyro.drift.sigma,
        imu.gyro.drift.tau_s,
        b.sigma,
        b.tau_s,
        q,
    )
    return q


def position_error_n(
    lat: FloatArray,
    lon: FloatArray,
    h: FloatArray,
    lat_ref: FloatArray,
    lon_ref: FloatArray,
    h_ref: FloatArray,
) -> FloatArray:
    """The position error state (``POS``) of a position against a reference, (n, 3) m NED:
    ``((lat - lat_r)(R_M + h_r), (lon - lon_r)(R_N + h_r) cos lat_r, -(h - h_r))`` with the
    radii at the reference (rad, rad, m in; the filter's own definition, first order in the
    error)."""
    r_m, r_n = earth.radii(lat_ref)
    # a reference without a height (NaN: ArduPilot's SIMSTATE) still gives the horizontal
    # error, with the radii at the solution's height (100 m of height is 1.6e-5 of them)
    h_radii = np.where(np.isfinite(h_ref), h_ref, h)
    return np.column_stack(
        [
            (lat - lat_ref) * (r_m + h_radii),
            (lon - lon_ref) * (r_n + h_radii) * np.cos(lat_ref),
            -(h - h_ref),
        ]
    )


def remove_position_error(
    lat: FloatArray, lon: FloatArray, h: FloatArray, error_n: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The position that has ``error_n`` (n, 3) m NED less than (lat, lon, h): the inverse of
    :func:`position_error_n` about the erroneous position (the filter's feedback)."""
    r_m, r_n = earth.radii(lat)
    return (
        lat - error_n[:, 0] / (r_m + h),
        lon - error_n[:, 1] / ((r_n + h) * np.cos(lat)),
        h + error_n[:, 2],
    )
