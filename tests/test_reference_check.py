"""The autopilot's heading checked against the log's own gyros (replay.reference_check)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from replay.reference_check import check_heading, without_attitude
from replay.rotation import euler_from_quat, quat_from_euler
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SPEC = load_spec("mems")


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=31, duration_s=120.0))


def _truth_nav(flight):
    from replay.pipeline import choose_reference

    return choose_reference(flight, "truth").nav


def _with_yaw(nav, extra_rad):
    roll, pitch, yaw = euler_from_quat(nav.quat_nb)
    return dataclasses.replace(nav, quat_nb=quat_from_euler(roll, pitch, yaw + extra_rad))


def test_a_reference_that_follows_the_vehicle_passes(flight):
    """The truth itself, against gyros with the spec's bias and noise: no window flagged."""
    check = check_heading(flight.imu, _truth_nav(flight), SPEC.imu.gyro.bias_sigma, flight.gnss)
    assert check.windows > 20
    assert check.spans == [] and check.unused == [] and check.note() == ""


def test_a_wandering_heading_is_found_and_only_the_longest_agreeing_stretch_is_used(flight):
    """The truth with its heading drifting 2 deg/s over 30-45 s (a compass pulling the EKF):
    the windows over the drift leave the gyros' bound (3 x 0.3 deg/s x 10 s + 3 deg = 12 deg,
    the drift makes 20), the stretch after it is the longest that agrees, and the reference's
    attitude is blanked everywhere else."""
    nav = _truth_nav(flight)
    t = nav.t
    drift = np.radians(2.0) * np.clip(t - 30.0, 0.0, 15.0)
    check = check_heading(flight.imu, _with_yaw(nav, drift), SPEC.imu.gyro.bias_sigma, flight.gnss)
    assert check.spans, "the drift was not found"
    a, b = check.spans[0][0], check.spans[-1][1]
    assert 20.0 <= a <= 32.0 and 43.0 <= b <= 55.0
    assert check.kept[0] == pytest.approx(b) and check.kept[1] == pytest.approx(t[-1])
    assert check.unused == [(pytest.approx(t[0]), pytest.approx(b))]
    assert "used only over" in check.note() and math.degrees(check.worst[2]) > 12.0
    blanked = without_attitude(nav, check.unused)
    inside = t <= b
    assert np.isnan(blanked.quat_nb[inside]).all() and np.isfinite(blanked.quat_nb[~inside]).all()


def test_a_heading_turning_at_rest_is_found():
    """On the ground the heading cannot change: an EKF turning 1 deg/s there (5 deg in a 10 s
    window, under the moving bound of 12 deg) is still caught, against the 3 deg floor."""
    from replay.flightlog import GnssStream, ImuStream, NavStream

    rng = np.random.default_rng(32)
    t = np.arange(0.0, 60.0, 0.01)
    gyro = rng.normal(0.0, 1e-3, (t.size, 3)) + np.radians([0.0, 0.0, 0.1])  # a bias, at rest
    accel = np.tile([0.0, 0.0, -9.81], (t.size, 1))
    imu = ImuStream(t, gyro, accel, "point")
    yaw = np.radians(1.0) * np.clip(t - 20.0, 0.0, 20.0)
    quat = quat_from_euler(np.zeros(t.size), np.zeros(t.size), yaw)
    zeros = np.zeros(t.size)
    ref = NavStream(t, zeros + 0.9, zeros + 0.5, zeros + 100.0, np.zeros((t.size, 3)), quat)
    g_t = t[::20]
    gnss = GnssStream(
        g_t,
        np.full(g_t.size, 0.9),
        np.full(g_t.size, 0.5),
        np.full(g_t.size, 100.0),
        np.zeros((g_t.size, 3)),
        np.full(g_t.size, 3, np.int8),
        *(np.full(g_t.size, np.nan),) * 3,
    )
    moving = check_heading(imu, ref, SPEC.imu.gyro.bias_sigma)  # without GNSS: no rest known
    assert moving.spans == []
    at_rest = check_heading(imu, ref, SPEC.imu.gyro.bias_sigma, gnss)
    assert at_rest.spans and at_rest.spans[0][0] >= 10.0 and at_rest.spans[-1][1] <= 50.0


def test_the_real_logs(realdata):
    """plane40_box_pilot: XKF1's heading turns 1.5 deg/s on the ground while the gyros read
    under 0.2 deg/s, its own gyro-bias estimate swinging from +4.5 to -0.9 deg/s; the SITL
    loiter's EKF3 follows its gyros throughout."""
    from replay.logs import read_log

    plane = read_log(realdata / "plane40_box_pilot.BIN")
    check = check_heading(plane.imu, plane.reference, SPEC.imu.gyro.bias_sigma, plane.gnss)
    assert any(a <= 75.0 and b >= 85.0 for a, b in check.spans)
    loiter = read_log(realdata / "sitl_copter_loiter.BIN")
    check = check_heading(loiter.imu, loiter.reference, SPEC.imu.gyro.bias_sigma, loiter.gnss)
    assert check.windows > 10 and check.spans == []


def test_a_reference_that_leaves_the_receiver_is_not_used_there(flight):
    """The truth as a reference passes against its own fixes; pulled 30 m east for 20 s (an
    EKF fusing a glitch; the receiver reports 2.1 m and the flight is at 20 m/s: the bound is
    15 m), those 20 s are not used, and nothing else is."""
    from replay.earth import radii
    from replay.reference_check import check_position, without_spans

    nav = _truth_nav(flight)
    assert check_position(nav, flight.gnss).spans == []
    pulled = (nav.t > 50.0) & (nav.t < 70.0)
    r_n = radii(nav.lat)[1]
    lon = nav.lon + np.where(pulled, 30.0 / (r_n * np.cos(nav.lat)), 0.0)
    check = check_position(dataclasses.replace(nav, lon=lon), flight.gnss)
    assert len(check.spans) == 1
    a, b = check.spans[0]
    assert 50.0 <= a <= 51.5 and 68.5 <= b <= 70.0
    assert check.worst[1] == pytest.approx(30.0, abs=6.0)  # the pull and the receiver's error
    assert "not usable" in check.note()
    blanked = without_spans(nav, check.spans)
    gone = (nav.t >= a) & (nav.t <= b)
    assert np.isnan(blanked.lat[gone]).all() and np.isnan(blanked.quat_nb[gone]).all()
    assert np.isfinite(blanked.lat[~gone]).all()


def test_the_failing_px4_flight_says_its_ekf2_is_not_a_reference(realdata):
    """px4_real_quad_ekf_failure: EKF2 leaves its receiver by up to 9.6 m (accuracy 0.6 m)
    from 116.6 s on: the table, the JSON and the recording say it is not usable there, and
    both schemes still get a verdict."""
    from replay.logs import read_log
    from replay.pipeline import ReplayConfig, replay_log
    from replay.report import summary

    log = read_log(realdata / "px4_real_quad_ekf_failure.ulg")
    result = replay_log(log, ReplayConfig.for_log(log))
    assert result.reference.kind == "autopilot" and "NOT USABLE" in result.reference.label
    (a, b), *_ = result.reference_unusable
    assert 110.0 < a < 118.0 and b > 124.0
    assert "predicts each fix within" in result.notes["reference position"]
    obj = summary(result)
    assert obj["reference_unusable_s"] and obj["reference_unusable_s"][0][0] == pytest.approx(
        a, abs=1e-3
    )
    for key in ("loose", "separate"):
        assert result.schemes[key].verdict.value in (
            "consistent",
            "overconfident",
            "underconfident",
            "diverged",
            "unjudged",
        )
    assert result.schemes["loose"].verdict.value != "consistent"
