"""Truth and ideal IMU: a noise-free flight integrates back to its own truth, independently."""

import numpy as np
import pytest
from strapdown_reference import integrate

from replay import earth
from replay.rotation import mat_from_quat
from replay.specs import load_spec
from synth.scenario import load_scenario, resolve
from synth.simulate import SimulationConfig, simulate
from synth.trajectory import motion, truth_on_grid


@pytest.fixture(scope="module")
def paper_truth():
    kin = resolve(load_scenario("paper"))
    return kin, truth_on_grid(kin, np.arange(60001) / 400.0)


def _errors(truth, k, lat, lon, h, v):
    """Horizontal, vertical (m) and speed (m/s) errors against truth sample k."""
    height = getattr(truth, "height_ell_m", None)
    height = truth.height_m if height is None else height
    r_m, r_n = earth.radii(truth.lat[k])
    dn = (lat - truth.lat[k]) * (r_m + h)
    de = (lon - truth.lon[k]) * (r_n + h) * np.cos(lat)
    return np.hypot(dn, de), abs(h - height[k]), np.linalg.norm(v - truth.velocity_n[k])


def test_noise_free_paper_flight_integrates_back_to_truth(paper_truth):
    _, tr = paper_truth
    lat, lon, h, v, q = integrate(
        tr.t,
        tr.gyro_b,
        tr.accel_b,
        tr.lat[0],
        tr.lon[0],
        tr.height_ell_m[0],
        tr.velocity_n[0],
        tr.quat_nb[0],
    )
    horizontal, vertical, speed = _errors(tr, -1, lat, lon, h, np.array(v))
    assert np.hypot(horizontal, vertical) < 0.05  # m, after 150 s
    assert speed < 5e-3  # m/s
    attitude = mat_from_quat(np.array(q)).T @ mat_from_quat(tr.quat_nb[-1])
    assert np.degrees(np.arccos(np.clip((np.trace(attitude) - 1) / 2, -1, 1))) < 1e-4


def test_the_same_through_simulate_with_the_ideal_spec():
    log = simulate(load_scenario("paper"), load_spec("ideal"), SimulationConfig(duration_s=40.0))
    tr, imu = log.truth, log.imu
    t = np.concatenate([[tr.t[0]], imu.t])
    lat, lon, h, v, _ = integrate(
        t,
        imu.gyro_b,
        imu.accel_b,
        tr.lat[0],
        tr.lon[0],
        tr.height_m[0],
        tr.velocity_n[0],
        tr.quat_nb[0],
    )
    assert tr.t[-1] == imu.t[-1] == 40.0
    horizontal, vertical, speed = _errors(tr, -1, lat, lon, h, np.array(v))
    assert np.hypot(horizontal, vertical) < 0.01 and speed < 2e-3


def test_imu_samples_are_interval_averages_not_point_samples(paper_truth):
    kin, tr = paper_truth
    # in the first turn the body rate changes: the sample is the mean over its interval,
    # which differs from the rate at the stamp by about half a step of its slope
    k = int(7.0 * 400)
    from synth.trajectory import _specific_force_and_rate

    fine_t = np.linspace(tr.t[k - 1], tr.t[k], 2001)
    m = motion(kin, fine_t)
    lat = np.interp(fine_t, tr.t, tr.lat)
    _, w_b = _specific_force_and_rate(m, lat, m.height_msl + kin.start.geoid_undulation_m)
    mean = np.trapezoid(w_b, fine_t, axis=0) / (fine_t[-1] - fine_t[0])
    np.testing.assert_allclose(tr.gyro_b[k - 1], mean, atol=1e-9)
    assert np.max(np.abs(tr.gyro_b[k - 1] - w_b[-1])) > 1e-5


def test_truth_is_self_consistent(paper_truth):
    _, tr = paper_truth
    # position derivative matches velocity (central differences at 400 Hz)
    rates = earth.geodetic_rates(tr.lat, tr.height_ell_m, tr.velocity_n)
    dt = 1 / 400
    np.testing.assert_allclose((tr.lat[2:] - tr.lat[:-2]) / (2 * dt), rates[1:-1, 0], atol=1e-11)
    np.testing.assert_allclose((tr.lon[2:] - tr.lon[:-2]) / (2 * dt), rates[1:-1, 1], atol=1e-11)
    # level, straight, steady: specific force balances gravity (plus Coriolis), rates are Earth's
    k = int(3.0 * 400)
    g = earth.gravity(tr.lat[k], tr.height_ell_m[k])
    assert np.linalg.norm(tr.accel_b[k]) == pytest.approx(g, rel=1e-4)
    w_in = earth.earth_rate_n(tr.lat[k]) + earth.transport_rate_n(
        tr.lat[k], tr.height_ell_m[k], tr.velocity_n[k]
    )
    assert np.linalg.norm(tr.gyro_b[k]) == pytest.approx(np.linalg.norm(w_in), rel=1e-6)
