"""Strapdown mechanization: noise-free flights integrate back to truth; analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from replay import earth
from replay.flightlog import ImuStream
from replay.formats.mcap_log import write_mcap
from replay.logs import read_log
from replay.rotation import euler_from_quat, mat_from_quat, quat_from_euler
from replay.specs import load_spec
from replay.strapdown import RESET_HORIZONTAL, RESET_VELOCITY, NavState, Resets, mechanize
from synth.scenario import load_scenario, resolve
from synth.simulate import SimulationConfig, simulate
from synth.trajectory import truth_on_grid


def _errors(out, lat, lon, h, v):
    r_m, r_n = earth.radii(lat)
    dn = (out.lat[-1] - lat) * (r_m + h)
    de = (out.lon[-1] - lon) * (r_n + h) * math.cos(lat)
    return (
        math.hypot(dn, de),
        abs(out.height_m[-1] - h),
        float(np.linalg.norm(out.velocity_n[-1] - v)),
    )


def test_noise_free_paper_flight_from_the_mcap(tmp_path):
    flight = simulate(load_scenario("paper"), load_spec("ideal"), SimulationConfig())
    write_mcap(tmp_path / "ideal.mcap", flight)
    log = read_log(tmp_path / "ideal.mcap")  # the float64 path
    tr = log.truth
    start = NavState(tr.t[0], tr.lat[0], tr.lon[0], tr.height_m[0], tr.velocity_n[0], tr.quat_nb[0])
    out = mechanize(log.imu, start)
    horizontal, vertical, speed = _errors(
        out, tr.lat[-1], tr.lon[-1], tr.height_m[-1], tr.velocity_n[-1]
    )
    assert out.t[-1] == tr.t[-1] == 150.0
    # achieved: 0.37 mm and 4.5 um/s after 150 s, 8 um in latitude along the way
    assert math.hypot(horizontal, vertical) < 1.2e-3 and speed < 1.5e-5
    # all along the flight, not only at the end
    k = np.searchsorted(out.t, tr.t[1:])
    r_m = earth.radii(tr.lat[1:])[0]
    assert np.max(np.abs(out.lat[k] - tr.lat[1:]) * r_m) < 3e-5


def _stationary(lat: float, h: float, yaw: float, seconds: float, rate: float = 400.0):
    """Ideal interval-average samples of a level vehicle at rest (constant, so exact)."""
    mat_nb = mat_from_quat(quat_from_euler(0.0, 0.0, yaw))
    f_b = mat_nb.T @ -earth.gravity_n(lat, h)
    w_b = mat_nb.T @ earth.earth_rate_n(lat)
    n = int(seconds * rate)
    t = np.arange(1, n + 1) / rate
    imu = ImuStream(
        t=t,
        gyro_b=np.tile(w_b, (n, 1)),
        accel_b=np.tile(f_b, (n, 1)),
        sample_kind="interval_average",
    )
    start = NavState(0.0, lat, 0.3, h, np.zeros(3), quat_from_euler(0.0, 0.0, yaw))
    return imu, start


def test_standing_still_for_an_hour_at_45_degrees():
    lat, h = math.radians(45.0), 100.0
    imu, start = _stationary(lat, h, math.radians(30.0), 3600.0)
    out = mechanize(imu, start)
    horizontal, vertical, speed = _errors(out, lat, 0.3, h, np.zeros(3))
    assert horizontal < 0.1  # Earth rate and gravity consistent: no Schuler excitation
    # the free-inertial vertical channel diverges as cosh(t sqrt(2 g / R)) (time constant
    # ~570 s, x280 over an hour); from exact inputs it only amplifies float64 rounding
    assert vertical < 1e-3
    assert speed < 1e-5
    roll, pitch, yaw = euler_from_quat(out.quat_nb[-1])
    assert max(abs(roll), abs(pitch)) < 1e-9 and abs(yaw - math.radians(30.0)) < 1e-9


def test_constant_rate_rotation_at_rest():
    """Spinning about the vertical at 1 rad/s: yaw advances by exactly rate x time."""
    lat, h, rate_z, fs, seconds = math.radians(45.0), 0.0, 1.0, 400.0, 60.0
    n = int(seconds * fs)
    t = np.arange(n + 1) / fs
    yaw = rate_z * t
    w_n, w_d = earth.RATE * math.cos(lat), -earth.RATE * math.sin(lat)
    # omega_ib_b = [0, 0, r] + Rz(-yaw) w_ie_n, averaged exactly over each interval
    s, c = np.sin(yaw), np.cos(yaw)
    dt = 1.0 / fs
    gyro = np.column_stack(
        [
            w_n * np.diff(s) / (rate_z * dt),
            w_n * np.diff(c) / (rate_z * dt),
            np.full(n, rate_z + w_d),
        ]
    )
    accel = np.tile([0.0, 0.0, -earth.gravity(lat, h)], (n, 1))
    imu = ImuStream(t=t[1:], gyro_b=gyro, accel_b=accel, sample_kind="interval_average")
    out = mechanize(imu, NavState(0.0, lat, 0.0, h, np.zeros(3), np.array([1.0, 0, 0, 0])))
    yaw_end = np.angle(np.exp(1j * rate_z * seconds))
    assert abs(np.angle(np.exp(1j * (euler_from_quat(out.quat_nb[-1])[2] - yaw_end)))) < 1e-8
    horizontal, _, speed = _errors(out, lat, 0.0, h, np.zeros(3))
    assert horizontal < 1e-3 and speed < 1e-5


def test_constant_acceleration_along_a_meridian():
    """Level, heading north, 1 m/s^2 from rest for 60 s: 1800 m of meridian arc, 60 m/s."""
    lat0, h, acc, fs, seconds = math.radians(30.0), 50.0, 1.0, 400.0, 60.0

    def lat_rate(t, y):
        return [acc * t / (earth.radii(y[0])[0] + h)]

    sol = solve_ivp(lat_rate, (0.0, seconds), [lat0], dense_output=True, rtol=1e-13, atol=1e-15)
    n = int(seconds * fs)
    t = np.arange(n + 1) / fs
    # body = NED (level, north): f_b = f_n, omega_ib_b = w_ie + w_en; averages by Gauss-Legendre
    x, w = np.polynomial.legendre.leggauss(5)
    nodes = t[:-1, None] + (0.5 * (x + 1.0)) / fs
    lat = sol.sol(nodes.ravel())[0].reshape(nodes.shape)
    v = np.zeros((*nodes.shape, 3))
    v[..., 0] = acc * nodes
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h, v)
    f = np.zeros_like(v)
    f[..., 0] = acc
    f = f + np.cross(2 * w_ie + w_en, v) - earth.gravity_n(lat, h)
    weights = 0.5 * w
    imu = ImuStream(
        t=t[1:],
        gyro_b=np.einsum("q,mqc->mc", weights, w_ie + w_en),
        accel_b=np.einsum("q,mqc->mc", weights, f),
        sample_kind="interval_average",
    )
    out = mechanize(imu, NavState(0.0, lat0, 0.0, h, np.zeros(3), np.array([1.0, 0, 0, 0])))
    lat_end = sol.sol(seconds)[0]
    horizontal, vertical, speed = _errors(out, lat_end, 0.0, h, np.array([acc * seconds, 0, 0]))
    assert horizontal < 1e-3 and vertical < 1e-3 and speed < 1e-5
    # and the expected arc length itself: 1/2 a T^2 along the meridian
    r_m = earth.radii(0.5 * (lat0 + lat_end))[0] + h
    assert (lat_end - lat0) * r_m == pytest.approx(0.5 * acc * seconds**2, rel=1e-6)


def test_irregular_intervals_and_a_dropped_sample():
    kin = resolve(load_scenario("paper"), 60.0)
    rng = np.random.default_rng(21)
    grid = (np.arange(24001) + rng.uniform(-0.2, 0.2, 24001)) / 400.0  # jittered stamps
    grid[0] = 0.0
    tr = truth_on_grid(kin, grid)
    start = NavState(0.0, tr.lat[0], tr.lon[0], tr.height_ell_m[0], tr.velocity_n[0], tr.quat_nb[0])
    imu = ImuStream(
        t=grid[1:], gyro_b=tr.gyro_b, accel_b=tr.accel_b, sample_kind="interval_average"
    )
    out = mechanize(imu, start)
    horizontal, vertical, speed = _errors(
        out, tr.lat[-1], tr.lon[-1], tr.height_ell_m[-1], tr.velocity_n[-1]
    )
    assert math.hypot(horizontal, vertical) < 0.05 and speed < 5e-3
    # a sample lost: its interval is bridged by the next sample's average, a bounded error
    keep = np.ones(imu.t.size, bool)
    keep[10_000] = False
    dropped = ImuStream(
        t=imu.t[keep],
        gyro_b=imu.gyro_b[keep],
        accel_b=imu.accel_b[keep],
        sample_kind="interval_average",
    )
    out = mechanize(dropped, start)
    horizontal, vertical, speed = _errors(
        out, tr.lat[-1], tr.lon[-1], tr.height_ell_m[-1], tr.velocity_n[-1]
    )
    assert math.hypot(horizontal, vertical) < 0.5 and speed < 0.02


def test_point_samples_and_resets():
    """Point samples integrate by the trapezoid; resets impose states after given samples."""
    imu, start = _stationary(math.radians(10.0), 0.0, 0.0, 10.0)
    point = ImuStream(t=imu.t, gyro_b=imu.gyro_b, accel_b=imu.accel_b, sample_kind="point")
    out = mechanize(point, start)
    assert _errors(out, start.lat, start.lon, 0.0, np.zeros(3))[0] < 1e-6
    lat_reset = start.lat + 1e-5
    resets = Resets(
        index=np.array([1999]),
        values=np.array([[lat_reset, start.lon, 0, 1, 0, 0]]),
        flags=np.array([RESET_HORIZONTAL | RESET_VELOCITY]),
    )
    out = mechanize(imu, start, resets)
    assert out.lat[1999] == lat_reset and out.velocity_n[1999, 0] == 1.0
    assert out.lat[2000] > lat_reset  # moving north at 1 m/s from there


@pytest.mark.parametrize("start_at", ["before the first sample", "between samples"])
def test_point_samples_integrate_as_their_trapezoids_means(start_at):
    """The mechanization makes each point sample's increment inside its loop, by the
    trapezoid with the sample before (the first sample itself where there is none before the
    start): the same as integrating those trapezoids' means as interval averages."""
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.002, 0.003, 4000))
    gyro = np.cumsum(rng.normal(0.0, 2e-3, (4000, 3)), axis=0)
    accel = np.cumsum(rng.normal(0.0, 2e-2, (4000, 3)), axis=0) + np.array([0.3, -0.2, -9.8])
    point = ImuStream(t=t, gyro_b=gyro, accel_b=accel, sample_kind="point")
    t0 = t[0] - 0.0025 if start_at == "before the first sample" else 0.5 * (t[999] + t[1000])
    start = NavState(
        t=t0,
        lat=math.radians(59.9),
        lon=math.radians(29.9),
        height_m=25.0,
        velocity_n=np.array([15.0, 12.0, -0.5]),
        quat_nb=quat_from_euler(0.02, -0.03, 0.7),
    )
    first = int(np.searchsorted(t, t0, side="right"))  # the first sample after the start
    before = max(first - 1, 0)

    def means(x):  # per interval ending at a sample after t0: the trapezoid's mean
        return 0.5 * (x[first:] + np.vstack([x[before : before + 1], x[first:-1]]))

    averages = ImuStream(
        t=t[first:], gyro_b=means(gyro), accel_b=means(accel), sample_kind="interval_average"
    )
    a, b = mechanize(point, start), mechanize(averages, start)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(a.lat, b.lat, rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.lon, b.lon, rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.height_m, b.height_m, rtol=0, atol=1e-8)
    np.testing.assert_allclose(a.velocity_n, b.velocity_n, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.quat_nb, b.quat_nb, rtol=0, atol=1e-12)


def test_fast_steps_flag_a_50_hz_imu_at_250_deg_s_and_not_a_400_hz_one():
    """Strapdown is not judged where the body turns faster than 200 deg/s and more than 4 deg
    in one sample: 250 deg/s is 5 deg a sample at 50 Hz, 0.625 deg at 400 Hz."""
    from replay.strapdown import fast_steps, too_fast

    for rate_hz, flagged in ((50.0, True), (400.0, False)):
        t = np.arange(1, 201) / rate_hz
        gyro = np.zeros((200, 3))
        gyro[100:150] = np.array([0.6, 0.0, -0.8]) * math.radians(250.0)  # |w| = 250 deg/s
        fast, angle = fast_steps(t, gyro)
        np.testing.assert_allclose(angle[100:150], math.radians(250.0) / rate_hz, rtol=1e-12)
        assert angle[0] == 0.0 and not angle[:100].any()
        assert fast[100:150].all() == flagged and not fast[:100].any() and not fast[150:].any()
        np.testing.assert_array_equal(too_fast(t, gyro), fast)
