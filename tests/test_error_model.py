"""The 22-state error model: F against finite differences of the mechanization's equations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay import earth
from replay.error_model import (
    ACC_BIAS,
    ACC_DRIFT,
    ATT,
    BARO,
    GYRO_BIAS,
    GYRO_DRIFT,
    N_STATES,
    NAMES,
    POS,
    VEL,
    discrete_noise,
    transition_matrix,
)
from replay.rotation import mat_from_euler, skew
from replay.specs import load_spec

SPEC = load_spec("vn100")


def _dynamics(x, f_b, w_b, errs):
    """Continuous mechanization equations with the sensor errors the INS does not know."""
    lat, _lon, h, v, c = x
    b_a, d_a, b_g, d_g, _ = errs
    r_m, r_n = earth.radii(lat)
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h, v)
    f_n = c @ (f_b + b_a + d_a)
    v_dot = f_n - np.cross(2 * w_ie + w_en, v) + earth.gravity_n(lat, h)
    c_dot = c @ skew(w_b + b_g + d_g) - skew(w_ie + w_en) @ c
    return (v[0] / (r_m + h), v[1] / ((r_n + h) * math.cos(lat)), -v[2], v_dot, c_dot)


def _step(x, xdot, dt):
    return tuple(a + dt * b for a, b in zip(x, xdot, strict=True))


def _error(x_ins, x_true, errs_ins, errs_true):
    lat, lon, h, v, c = x_true
    r_m, r_n = earth.radii(lat)
    dp = np.array(
        [
            (x_ins[0] - lat) * (r_m + h),
            (x_ins[1] - lon) * (r_n + h) * math.cos(lat),
            -(x_ins[2] - h),
        ]
    )
    big_phi = np.eye(3) - x_ins[4] @ c.T
    phi = 0.5 * np.array(
        [
            big_phi[2, 1] - big_phi[1, 2],
            big_phi[0, 2] - big_phi[2, 0],
            big_phi[1, 0] - big_phi[0, 1],
        ]
    )
    sensors = np.concatenate([a - b for a, b in zip(errs_ins, errs_true, strict=True)])
    return np.concatenate([dp, x_ins[3] - v, phi, sensors])


def _taus():
    imu = SPEC.imu
    return (
        np.inf,
        imu.accel.drift.tau_s,
        np.inf,
        imu.gyro.drift.tau_s,
        SPEC.baro.dynamic_error.tau_s,
    )


def _error_rate(x_true, f_b, w_b, delta):
    """d/dt of the error when the INS starts ``delta`` away from the truth (central in time)."""
    lat, lon, h, v, c = x_true
    r_m, r_n = earth.radii(lat)
    phi = delta[ATT]
    x_ins = (
        lat + delta[0] / (r_m + h),
        lon + delta[1] / ((r_n + h) * math.cos(lat)),
        h - delta[2],
        v + delta[VEL],
        (np.eye(3) - skew(phi)) @ c,
    )
    zero = (np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(1))
    errs = (delta[ACC_BIAS], delta[ACC_DRIFT], delta[GYRO_BIAS], delta[GYRO_DRIFT], delta[BARO])
    dt = 0.05
    out = []
    for sign in (1.0, -1.0):
        xi = _step(x_ins, _dynamics(x_ins, f_b, w_b, errs), sign * dt)
        xt = _step(x_true, _dynamics(x_true, f_b, w_b, zero), sign * dt)
        e_ins = tuple(e * math.exp(-sign * dt / tau) for e, tau in zip(errs, _taus(), strict=True))
        out.append(_error(xi, xt, e_ins, zero))
    return (out[0] - out[1]) / (2 * dt)


SCALES = np.array([10.0] * 3 + [0.01] * 3 + [1e-4] * 3 + [1e-3] * 12 + [1.0])


@pytest.mark.parametrize("case", range(3))
def test_transition_matrix_against_finite_differences(case):
    rng = np.random.default_rng(41 + case)
    lat = math.radians(rng.uniform(-70, 70))
    h = rng.uniform(0, 3000)
    v = rng.uniform(-40, 40, 3)
    c = mat_from_euler(*rng.uniform(-0.6, 0.6, 2), rng.uniform(-3, 3))
    f_b = rng.uniform(-3, 3, 3) + c.T @ np.array([0, 0, -9.8])
    w_b = rng.uniform(-0.5, 0.5, 3)
    x_true = (lat, 0.5, h, v, c)
    f = transition_matrix(lat, h, v, c, f_b, SPEC.imu, SPEC.baro.dynamic_error.tau_s)
    for j in range(N_STATES):
        delta = np.zeros(N_STATES)
        delta[j] = SCALES[j]
        numeric = (_error_rate(x_true, f_b, w_b, delta) - _error_rate(x_true, f_b, w_b, -delta)) / (
            2 * SCALES[j]
        )
        np.testing.assert_allclose(
            f[:, j], numeric, rtol=2e-4, atol=2e-9, err_msg=f"column {NAMES[j]}"
        )


def test_paper_eq8_is_a_subset():
    """Spot checks of the blocks of the paper's eq. 8 (docs/paper.md), in their simplest setting."""
    c = np.eye(3)
    f = transition_matrix(0.8, 0.0, np.zeros(3), c, np.array([0, 0, -9.8]), SPEC.imu, 3.0)
    np.testing.assert_array_equal(f[POS, VEL], np.eye(3))
    np.testing.assert_array_equal(f[VEL, ACC_BIAS], c)
    np.testing.assert_array_equal(f[ATT, GYRO_BIAS], -c)
    np.testing.assert_allclose(f[VEL, ATT], skew(np.array([0, 0, -9.8])))
    # the gravity gradient: a position error downwards raises gravity, dv_D' = +2 g / R dp_D,
    # which makes the free-inertial vertical channel unstable
    assert f[5, 2] == pytest.approx(2 * 9.8 / 6.37e6, rel=0.01)
    assert f[12, 12] == -1 / 50.0 and f[21, 21] == -1 / 3.0


def test_discrete_noise_follows_the_spec():
    dt = 0.1
    q = discrete_noise(SPEC, np.eye(3), dt)
    np.testing.assert_allclose(np.diag(q)[VEL], (1.13e-3) ** 2 * dt)
    np.testing.assert_allclose(np.diag(q)[ATT], (5e-5) ** 2 * dt)
    np.testing.assert_allclose(np.diag(q)[ACC_DRIFT], 1e-8 * (1 - math.exp(-2 * dt / 50)))
    assert np.all(np.diag(q)[ACC_BIAS] == 0) and q[21, 21] == pytest.approx(
        0.09 * (1 - math.exp(-2 * dt / 3))
    )
    assert np.allclose(q, q.T)
