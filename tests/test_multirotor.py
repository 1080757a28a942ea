"""The multirotor scenario: hover, yaw on its own channel, thrust along the specific force.

Every flight here is noise-free (the ``ideal`` spec) and deterministic (seed 0), so the checks
are physical: what the ideal IMU measures against what the truth says the vehicle did.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from replay import earth
from replay.formats.mcap_log import read_mcap
from replay.rotation import euler_from_quat, mat_from_quat, quat_conjugate, quat_multiply
from replay.specs import load_spec
from replay.strapdown import NavState, mechanize
from synth.cli import main
from synth.scenario import (
    MultirotorKinematics,
    ScenarioError,
    load_scenario,
    resolve,
    scenario_from_toml,
)
from synth.simulate import SimulationConfig, simulate
from synth.trajectory import motion, truth_on_grid

#: the multirotor.toml flight: 360-degree yaw turn in the hover, then the long hover, s
YAW_TURN = (20.0, 35.0)
LONG_HOVER = (35.0, 65.0)
SIDEWAYS = (104.0, 114.6)  # 15 m east, nose north


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("multirotor"), load_spec("ideal"), SimulationConfig())


@pytest.fixture(scope="module")
def kin():
    return resolve(load_scenario("multirotor"))


def _between(t, span):
    return (t >= span[0]) & (t <= span[1])


def _attitude_error_rad(quat_a, quat_b):
    """Rotation angle between two attitudes, rad, well conditioned near zero."""
    dq = quat_multiply(quat_conjugate(quat_a), quat_b)
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., 1:], axis=-1), np.abs(dq[..., 0]))


def test_the_scenario_is_what_the_brief_asks(kin):
    assert isinstance(kin, MultirotorKinematics)
    assert 150.0 <= kin.duration_s <= 240.0
    t = np.arange(0.0, kin.duration_s, 0.01)
    m = motion(kin, t)
    above_start = m.height_msl - (kin.start.height_msl_m - 3.0)  # take-off point 3 m below
    assert above_start.min() == pytest.approx(3.0) and above_start.max() == pytest.approx(50.0)
    speed_h = np.linalg.norm(m.velocity_n[:, :2], axis=1)
    assert 4.5 < speed_h.max() <= 5.0 + 1e-9  # survey legs of 3-5 m/s
    # the long hover: still for 30 s
    hover = _between(t, LONG_HOVER)
    assert np.all(np.linalg.norm(m.velocity_n[hover], axis=1) == 0.0)
    # a full yaw turn before 60 s, in the hover
    turn = _between(t, YAW_TURN)
    assert np.ptp(np.unwrap(m.yaw[turn])) == pytest.approx(2.0 * math.pi, abs=1e-12)
    assert np.all(np.linalg.norm(m.velocity_n[turn], axis=1) == 0.0)
    # yaw independent of the course: sideways, east with the nose north
    side = _between(t, SIDEWAYS) & (speed_h > 1.0)
    course = np.arctan2(m.velocity_n[side, 1], m.velocity_n[side, 0])
    np.testing.assert_allclose(course, math.pi / 2, atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * m.yaw[side])), 0.0, atol=1e-12)
    # it tilts to accelerate, a few degrees
    assert 5.0 < np.degrees(np.max(np.hypot(m.roll, m.pitch))) < 10.0


def test_noise_free_flight_integrates_back_to_its_truth(flight):
    tr, imu = flight.truth, flight.imu
    start = NavState(tr.t[0], tr.lat[0], tr.lon[0], tr.height_m[0], tr.velocity_n[0], tr.quat_nb[0])
    out = mechanize(imu, start)
    assert out.t[-1] == tr.t[-1] == 240.0
    k = np.searchsorted(out.t, tr.t[1:])  # the solution at each truth time
    r_m, r_n = earth.radii(tr.lat[1:])
    north = (out.lat[k] - tr.lat[1:]) * (r_m + tr.height_m[1:])
    east = (out.lon[k] - tr.lon[1:]) * (r_n + tr.height_m[1:]) * np.cos(tr.lat[1:])
    position = np.linalg.norm([north, east, out.height_m[k] - tr.height_m[1:]], axis=0)
    speed = np.linalg.norm(out.velocity_n[k] - tr.velocity_n[1:], axis=1)
    attitude = _attitude_error_rad(out.quat_nb[k], tr.quat_nb[1:])
    # achieved: 0.50 mm and 6.4 um/s after 240 s (the largest along the way), attitude 1.1e-8 rad
    assert position[-1] < 1.5e-3 and speed[-1] < 2e-5
    assert position.max() < 1.5e-3 and speed.max() < 2e-5
    assert attitude.max() < 3e-8


def test_level_in_the_hover_with_minus_g_along_body_z(flight):
    tr, imu = flight.truth, flight.imu
    hover = _between(tr.t, LONG_HOVER)
    mat_nb = mat_from_quat(tr.quat_nb[hover])
    tilt = np.arccos(np.clip(mat_nb[:, 2, 2], -1.0, 1.0))  # body Z from the local vertical
    assert np.degrees(tilt).max() < 0.01
    samples = _between(imu.t, (LONG_HOVER[0] + 0.01, LONG_HOVER[1]))
    g = earth.gravity(tr.lat[hover][0], tr.height_m[hover][0])
    np.testing.assert_allclose(imu.accel_b[samples, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(imu.accel_b[samples, 2], -g, rtol=1e-12)
    # and the gyro sees the Earth's rate alone
    w_b = mat_nb[0].T @ earth.earth_rate_n(tr.lat[hover][0])
    np.testing.assert_allclose(imu.gyro_b[samples], np.tile(w_b, (samples.sum(), 1)), atol=1e-12)


def test_yaw_rate_follows_the_commanded_turn_and_the_position_stays_put(flight, kin):
    tr, imu = flight.truth, flight.imu
    lat = tr.lat[0]
    samples = _between(imu.t, (YAW_TURN[0] - 1.0, YAW_TURN[1] + 1.0))
    t, gyro = imu.t[samples], imu.gyro_b[samples]
    dt = np.diff(imu.t)[0]
    # level, so the body z rate is the yaw rate plus the Earth's down component
    yaw_rate = gyro[:, 2] - earth.RATE * -math.sin(lat)
    commanded = (kin.yaw_rate.integral(t) - kin.yaw_rate.integral(t - dt)) / dt  # interval mean
    np.testing.assert_allclose(yaw_rate, commanded, atol=1e-11)  # achieved 9e-13
    assert np.degrees(yaw_rate.max()) == pytest.approx(30.0, rel=1e-6)
    assert np.degrees(np.sum(yaw_rate) * dt) == pytest.approx(360.0, abs=1e-9)
    # the yaw the truth records is the one the gyro integrates to
    truth_t = _between(tr.t, YAW_TURN)
    gyro_yaw = np.interp(tr.t[truth_t], t, np.cumsum(yaw_rate) * dt)
    truth_yaw = np.unwrap(euler_from_quat(tr.quat_nb[truth_t])[2])
    offset = truth_yaw[0] - gyro_yaw[0]
    np.testing.assert_allclose(truth_yaw - offset, gyro_yaw, atol=1e-10)  # rad; achieved 5e-13
    # still: position and velocity do not move, no roll or pitch rate
    still = _between(tr.t, (YAW_TURN[0] - 3.0, LONG_HOVER[1]))
    assert np.ptp(tr.lat[still]) == 0.0 and np.ptp(tr.lon[still]) == 0.0
    assert np.ptp(tr.height_m[still]) == 0.0 and np.all(tr.velocity_n[still] == 0.0)
    np.testing.assert_allclose(gyro[:, :2], 0.0, atol=earth.RATE)


def test_thrust_axis_along_the_specific_force_throughout(flight, kin):
    imu, tr = flight.imu, flight.truth
    # the ideal accelerometer measures the full specific force in the body: along body Z only
    misalignment = np.hypot(imu.accel_b[:, 0], imu.accel_b[:, 1]) / -imu.accel_b[:, 2]
    assert misalignment.max() < 7e-7  # rad; achieved 2.2e-7 (transport rate, latitude change)
    # and in NED, from the kinematics: body Z against -f_n = g - a - (2 w_ie + w_en) x v
    m = motion(kin, tr.t)
    lat, h = tr.lat, tr.height_m
    w = 2.0 * earth.earth_rate_n(lat) + earth.transport_rate_n(lat, h, m.velocity_n)
    f_n = m.accel_n + np.cross(w, m.velocity_n) - earth.gravity_n(lat, h)
    body_z_n = mat_from_quat(tr.quat_nb)[:, :, 2]
    cosine = np.einsum("ni,ni->n", body_z_n, -f_n) / np.linalg.norm(f_n, axis=1)
    assert np.arccos(np.clip(cosine, -1.0, 1.0)).max() < 7e-7  # achieved 2.2e-7
    tilt = np.arccos(np.clip(body_z_n[:, 2], -1.0, 1.0))
    horizontal = np.linalg.norm(f_n[:, :2], axis=1)
    np.testing.assert_allclose(np.tan(tilt), horizontal / -f_n[:, 2], atol=7e-7)
    assert np.degrees(tilt.max()) > 5.0  # not trivially level


def test_body_rates_and_specific_force_are_continuous(flight, kin):
    imu = flight.imu
    # between consecutive 400 Hz samples: what a smooth flight gives, no steps
    gyro_step = np.abs(np.diff(imu.gyro_b, axis=0)).max()
    accel_step = np.abs(np.diff(imu.accel_b, axis=0)).max()
    assert gyro_step < 2e-3  # rad/s; achieved 1.2e-3 (the yaw ramps: 0.49 rad/s^2)
    assert accel_step < 1.5e-2  # m/s^2; achieved 7.2e-3 (the climbs' jerk: 2.9 m/s^3)
    # continuous, not merely small: ten times the rate gives a tenth of the step
    for span in ((63.0, 68.0), (78.0, 85.0), (143.0, 148.0)):  # climb, leg start, leg end
        coarse = truth_on_grid(kin, np.linspace(*span, 2001))
        fine = truth_on_grid(kin, np.linspace(*span, 20001))
        for q in ("gyro_b", "accel_b"):
            step_coarse = np.abs(np.diff(getattr(coarse, q), axis=0)).max()
            step_fine = np.abs(np.diff(getattr(fine, q), axis=0)).max()
            assert step_fine < 0.11 * step_coarse


def test_inssynth_writes_the_multirotor(tmp_path, capsys):
    out = tmp_path / "f.mcap"
    assert main(["--scenario", "multirotor", "-o", str(out), "--duration", "40", "-q"]) == 0
    log = read_mcap(out)
    assert log.metadata["scenario"] == "multirotor" and log.imu.t[-1] == 40.0
    assert log.gnss.t.size == 401 and log.baro.t.size == 4001


def test_repeated_it_flies_the_same_closed_pattern():
    scenario = load_scenario("multirotor")
    one_pass = resolve(dataclasses.replace(scenario, duration_s=None)).duration_s
    assert 238.0 < one_pass < scenario.duration_s == 240.0
    long = resolve(scenario, duration_s=2.0 * one_pass)
    t = np.linspace(0.0, one_pass, 2001)
    a, b = motion(long, t), motion(long, t + one_pass)
    np.testing.assert_allclose(b.velocity_n, a.velocity_n, atol=1e-12)
    np.testing.assert_allclose(b.height_msl, a.height_msl, atol=1e-9)
    np.testing.assert_allclose(np.cos(b.yaw - a.yaw), 1.0, atol=1e-12)
    # and it comes home: the horizontal offsets of one pass sum to nil (in metres; the legs fly
    # at different heights, so their angles differ by ~1e-5 relative: 5e-5 m achieved)
    end = truth_on_grid(long, np.linspace(0.0, one_pass, 20001))
    r_m, r_n = earth.radii(end.lat[0])
    h = end.height_ell_m[0]
    north = (end.lat[-1] - end.lat[0]) * (r_m + h)
    east = (end.lon[-1] - end.lon[0]) * (r_n + h) * math.cos(end.lat[0])
    assert math.hypot(north, east) < 5e-4 and end.height_ell_m[-1] == pytest.approx(h, abs=1e-9)


def test_bad_multirotor_scenarios_are_refused_with_where():
    start = "vehicle='multirotor'\n[start]\nlat_deg=10\nlon_deg=20\nheight_msl_m=5\nheading_deg=0\n"
    cases = {
        start.replace("multirotor", "blimp") + "[[segment]]\nkind='hover'\n": "vehicle must be",
        start + "speed_mps=3\n[[segment]]\nkind='hover'\n": "starts in a hover",
        start + "[[segment]]\nkind='turn'\nangle_deg=9\n": "kind must be",
        start + "[[segment]]\nkind='move'\nspeed_mps=3\n": "north_m/east_m/up_m",
        start + "[[segment]]\nkind='move'\nnorth_m=9\naccel_mps2=8\n": "accel_mps2",
        start + "[[segment]]\nkind='climb'\nto_height_m=9\nrate_mps=9\n": "peak acceleration",
        start + "[[segment]]\nkind='yaw'\nangle_deg=9\nrate_dps=400\n": "rate_dps",
        start + "[[segment]]\nkind='hover'\nbank_deg=9\n": "takes",
    }
    for text, message in cases.items():
        with pytest.raises(ScenarioError, match=message):
            scenario_from_toml(text, "m.toml")
