"""Sensor error processes have the statistics they were given (seeded, tolerances from n_eff)."""

import math

import numpy as np
import pytest

from replay.specs import GaussMarkovSpec, load_spec
from synth.noise import gauss_markov
from synth.sensors import (
    baro_measurements,
    gnss_measurements,
    imu_measurements,
    outage_mask,
    random_streams,
)

VN100 = load_spec("vn100")


def _acf(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def _check_gm(x: np.ndarray, dt: float, spec: GaussMarkovSpec) -> None:
    """Sample std and lag-tau autocorrelation against sigma and exp(-1), tolerances 5 sigma.

    For an AR(1) with coefficient phi the sample variance has relative std
    sqrt(2 (1 + phi^2) / (n (1 - phi^2))) and the lag-k autocorrelation std follows Bartlett.
    """
    n = x.shape[0]
    phi = math.exp(-dt / spec.tau_s)
    lag = round(spec.tau_s / dt)
    rel_var_std = math.sqrt(2 * (1 + phi**2) / (n * (1 - phi**2)))
    r = phi**lag
    acf_std = math.sqrt(((1 + phi**2) * (1 - r**2) / (1 - phi**2) - 2 * lag * r**2) / n)
    for axis in range(x.shape[1]):
        var = np.mean(x[:, axis] ** 2)
        assert abs(var / spec.sigma**2 - 1) < 5 * rel_var_std
        assert abs(_acf(x[:, axis], lag) - math.exp(-1)) < 5 * acf_std + 1e-3


@pytest.mark.parametrize(
    ("label", "spec"),
    [
        ("accel drift", VN100.imu.accel.drift),
        ("gyro drift", VN100.imu.gyro.drift),
        ("baro dynamic", VN100.baro.dynamic_error),
        ("gnss position", VN100.gnss.position_gm),
        ("gnss velocity", VN100.gnss.velocity_gm),
    ],
)
def test_gauss_markov_sigma_and_correlation_time(label, spec):
    # one long series at a coarse step: the discretisation is exact at any step
    dt = spec.tau_s / 10
    t = np.arange(400_000) * dt
    x = gauss_markov(np.random.default_rng(5), t, spec, axes=3)
    _check_gm(x, dt, spec)


def test_gauss_markov_starts_stationary_and_irregular_steps_are_exact():
    spec = GaussMarkovSpec(sigma=2.0, tau_s=1.0)
    rng = np.random.default_rng(6)
    # many short paths: the first sample already has the stationary sigma
    starts = np.array([gauss_markov(rng, np.arange(3) * 0.1, spec)[0, 0] for _ in range(20000)])
    assert abs(starts.std() / 2.0 - 1) < 5 / math.sqrt(2 * 20000)
    # irregular steps: the lag-1 correlation of each step is exp(-dt/tau)
    t = np.cumsum(rng.choice([0.05, 0.3], size=200_000))
    x = gauss_markov(rng, t, spec)[:, 0]
    dt = np.diff(t)
    for step in (0.05, 0.3):
        sel = np.isclose(dt, step)
        corr = np.corrcoef(x[:-1][sel], x[1:][sel])[0, 1]
        assert abs(corr - math.exp(-step)) < 0.02


def test_imu_white_noise_and_biases():
    n = 200_000
    t = np.arange(1, n + 1) / 400.0
    zero = np.zeros((n, 3))
    imu, err = imu_measurements(random_streams(7), t, zero, zero, VN100.imu)
    for meas, bias, drift, sigma in (
        (imu.accel_b, err.accel_bias_b, err.accel_drift_b, 2.26e-2),
        (imu.gyro_b, err.gyro_bias_b, err.gyro_drift_b, 1e-3),
    ):
        white = meas - bias - drift
        assert np.all(np.abs(white.std(axis=0) / sigma - 1) < 5 / math.sqrt(2 * n))
        for axis in range(3):
            assert abs(_acf(white[:, axis], 1)) < 5 / math.sqrt(n)
    # the constant biases: drawn per run from N(0, sigma^2)
    draws = np.array(
        [
            imu_measurements(random_streams(seed), t[:2], zero[:2], zero[:2], VN100.imu)[
                1
            ].accel_bias_b
            for seed in range(3000)
        ]
    )
    assert abs(draws.std() / 4e-4 - 1) < 5 / math.sqrt(2 * draws.size)
    assert abs(draws.mean()) < 5 * 4e-4 / math.sqrt(draws.size)


def test_baro_pressure_round_trips_to_the_paper_altitude():
    from replay import atmosphere

    t = np.arange(20_000) / 100.0
    h_true = 30.0 + 20.0 * np.sin(t / 10)
    baro, dynamic = baro_measurements(random_streams(8), t, h_true, VN100.baro)
    h_baro = atmosphere.altitude_from_pressure(baro.pressure_pa)
    white = h_baro - h_true - dynamic
    assert abs(white.std() / 10.0 - 1) < 5 / math.sqrt(2 * t.size)
    # without the white noise the round trip is exact to well under a millimetre
    ideal, _ = baro_measurements(random_streams(8), t, h_true, load_spec("ideal").baro)
    assert np.max(np.abs(atmosphere.altitude_from_pressure(ideal.pressure_pa) - h_true)) < 1e-3


def test_gnss_errors_match_the_spec_and_outages_are_honoured():
    from replay import earth

    n = 400_000
    t = np.arange(n) / 10.0
    lat = np.full(n, math.radians(59.9))
    lon = np.full(n, math.radians(29.9))
    h = np.full(n, 40.0)
    v = np.tile([15.0, 5.0, -1.0], (n, 1))
    outages = ((100.0, 200.5), (1000.0, 1010.0))
    g, pos_err, vel_err = gnss_measurements(
        random_streams(9), t, lat, lon, h, v, VN100.gnss, outages
    )
    # the reported position is truth plus the stated error, per NED axis
    ok = g.fix == 3
    r_m, r_n = earth.radii(lat[0])
    dn = (g.lat[ok] - lat[0]) * (r_m + h[0])
    de = (g.lon[ok] - lon[0]) * (r_n + h[0]) * math.cos(lat[0])
    np.testing.assert_allclose(dn, pos_err[ok, 0], atol=1e-3)
    np.testing.assert_allclose(de, pos_err[ok, 1], atol=1e-3)
    np.testing.assert_allclose(h[0] - g.height_m[ok], pos_err[ok, 2], atol=1e-9)
    # white satellite-segment part + GM: variance 2^2 + 10^2, lag-1 s correlation 100 e^-1 / 104
    total = 2.0**2 + 10.0**2
    assert np.all(np.abs(pos_err.var(axis=0) / total - 1) < 5 * math.sqrt(2 * 1.8 / (n * 0.19)))
    for axis in range(3):
        assert abs(_acf(pos_err[:, axis], 10) - 100 * math.exp(-1) / total) < 0.02
    gm = vel_err - vel_err.mean(axis=0)
    _check_gm(gm, 0.1, VN100.gnss.velocity_gm)
    # outages: the receiver keeps reporting, without a fix and without numbers
    lost = outage_mask(t, outages)
    assert lost.sum() == 1005 + 100
    assert np.all(g.fix[lost] == 1) and np.all(g.fix[~lost] == 3)
    assert np.all(np.isnan(g.lat[lost])) and np.all(np.isnan(g.velocity_n[lost]))
    assert not np.any(np.isnan(g.lat[~lost]))


def test_gnss_velocity_systematic_error_is_a_per_run_constant():
    t = np.arange(5) / 10.0
    one = np.ones(5)
    draws = []
    spec = load_spec("vn100").gnss
    for seed in range(3000):
        _, _, vel_err = gnss_measurements(
            random_streams(seed), t, one, one, one, np.zeros((5, 3)), spec
        )
        draws.append(vel_err.mean(axis=0))
    draws = np.array(draws)
    # per-run mean = systematic + GM over 0.4 s (nearly constant): variance 0.01^2 + ~0.1^2
    expected = 0.01**2 + 0.1**2 * np.mean(
        [math.exp(-abs(i - j) / 10) for i in range(5) for j in range(5)]
    )
    assert abs(draws.var() / expected - 1) < 5 / math.sqrt(draws.size / 2)
