"""The separate scheme: restarts, outages, options; its statistics on seeded flights."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay.initial import initial_state
from replay.metrics import errors
from replay.separate import SeparateOptions, baro_sigma, lowpass, receiver_filter, run_separate
from replay.specs import load_spec, spec_from_toml
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

# a real IMU with perfect aiding: what the scheme does is then visible alone
PERFECT_AIDING = spec_from_toml("""
name = "vn100-imu-perfect-aiding"
[baro]
dynamic_sigma_m = 0
noise_sigma_m = 0
[gnss]
position_sv_sigma_m = 0
position_gm_sigma_m = 0
velocity_sys_sigma_mps = 0
velocity_gm_sigma_mps = 0
""")


def _run(spec, options, experiment=2, seed=4, duration=None):
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], duration_s=duration),
    )
    start, _ = initial_state(flight, "truth", t0=0.0)
    sol = run_separate(flight, start, spec, options, undulation_m=17.0)
    return flight, sol, errors(sol.nav, flight.truth)


def _in(t, windows):
    return np.any([(t >= a) & (t < b) for a, b in windows], axis=0)


def test_restarts_with_perfect_aiding_and_free_flight_in_outages():
    _flight, sol, err = _run(PERFECT_AIDING, SeparateOptions(height_source="gnss", restart_hz=10))
    outage = _in(err.t, EXPERIMENTS[2])
    # with a fix the INS is restarted from the truth every 0.1 s: errors stay tiny
    assert np.nanmax(err.horizontal_m[~outage & (err.t > 1)]) < 0.05
    assert np.nanmax(np.abs(err.height_m[~outage & (err.t > 1)])) < 0.05
    # no restart while the receiver has no fix: the free INS drifts (a VN-100, 33 s)
    in_first = (err.t > 50.0) & (err.t < 55.0)
    assert np.nanmax(err.horizontal_m[in_first]) > 1.0
    # and the first fix after the outage brings it back
    after = (err.t > 55.2) & (err.t < 56.0)
    assert np.nanmax(err.horizontal_m[after]) < 0.05
    assert "restarts" in sol.notes


def test_baro_height_during_outages_is_an_option():
    _, _, with_baro = _run(
        PERFECT_AIDING, SeparateOptions(height_source="baro", baro_lowpass_hz=None)
    )
    _, _, without = _run(
        PERFECT_AIDING,
        SeparateOptions(height_source="baro", baro_lowpass_hz=None, baro_during_outage=False),
    )
    outage = _in(with_baro.t, EXPERIMENTS[2])
    assert np.nanmax(np.abs(with_baro.height_m[outage])) < 0.05
    # without it the free vertical channel drifts in the outages (VN-100: decimetres in 33 s)
    assert (
        np.nanmax(np.abs(without.height_m[outage]))
        > 4 * np.nanmax(np.abs(with_baro.height_m[outage])) + 0.1
    )


def test_bias_compensation_reduces_free_inertial_drift():
    # constant biases only (no drift, no noise) and perfect aiding: compensation is exact
    fixed = spec_from_toml(
        'name = "fixed-bias"\nbase = "ideal"\n[imu]\nbias_mode = "fixed"\n[imu.accel]\n'
        "bias_sigma_mps2 = 4e-4\n[imu.gyro]\nbias_sigma_radps = 5e-5\n"
    )
    b_a, b_g = fixed.imu.accel.bias_sigma, fixed.imu.gyro.bias_sigma
    _, _, raw = _run(fixed, SeparateOptions(height_source="gnss"))
    _, _, comp = _run(
        fixed,
        SeparateOptions(height_source="gnss", accel_bias_b=(b_a,) * 3, gyro_bias_b=(b_g,) * 3),
    )
    outage = _in(raw.t, EXPERIMENTS[2])
    assert np.nanmax(raw.horizontal_m[outage]) > 1.0  # the biases alone drift metres
    assert np.nanmax(comp.horizontal_m[outage]) < 0.05


def test_bias_from_still_needs_a_still_period():
    flight = simulate(load_scenario("paper"), load_spec("vn100"), SimulationConfig(duration_s=5))
    start, _ = initial_state(flight, "truth", t0=0.0)
    with pytest.raises(ValueError, match="no still period"):
        run_separate(flight, start, load_spec("vn100"), SeparateOptions(bias_from_still=True))


def test_lowpass_time_constant_and_baro_sigma():
    x = np.concatenate([np.zeros(100), np.ones(900)])
    y = lowpass(x, 100.0, 1.0)
    # first order, discretised exactly for a held input: 1 - exp(-2 pi f_c t) after the step
    m = np.arange(1, 901)
    np.testing.assert_allclose(y[100:], 1 - np.exp(-2 * math.pi * 1.0 * m / 100.0), atol=1e-12)
    # the filtered white noise has the sigma baro_sigma says
    spec = load_spec("vn100")
    rng = np.random.default_rng(31)
    noise = lowpass(rng.normal(0, 10.0, 400_000), 100.0, 0.3)
    expected = math.sqrt(baro_sigma(spec, SeparateOptions(baro_lowpass_hz=0.3)) ** 2 - 0.3**2)
    assert noise.std() == pytest.approx(expected, rel=0.1)


def test_receiver_filter_smooths_and_its_sigma_is_honest():
    spec = load_spec("vn100")
    flight = simulate(load_scenario("paper"), spec, SimulationConfig(seed=6, duration_s=150))
    geo, _vel, sig_p, _ = receiver_filter(flight.gnss, spec.gnss, 1.0)
    tr = flight.truth
    k = np.searchsorted(tr.t, flight.gnss.t)
    r_m = 6.37e6
    raw_n = (flight.gnss.lat - tr.lat[k]) * r_m
    kf_n = (geo[:, 0] - tr.lat[k]) * r_m
    assert np.sqrt(np.mean(kf_n**2)) < 0.6 * np.sqrt(np.mean(raw_n**2))
    inside = np.abs(kf_n) < 3 * sig_p[:, 0]
    assert inside.mean() > 0.95


def test_separate_baro_height_statistics_over_seeds():
    """Baro height at 10 Hz: per-run RMS near the filtered baro sigma, consistently over seeds."""
    spec = load_spec("vn100")
    rms = []
    for seed in range(3):
        _, sol, err = _run(spec, SeparateOptions(height_source="baro"), experiment=1, seed=seed)
        rms.append(np.sqrt(np.nanmean(err.height_m**2)))
        # errors within the scheme's own 3 sigma nearly always
        assert np.mean(np.abs(err.height_m) < 3 * sol.sigma_position_n[:, 2]) > 0.95
    sigma = baro_sigma(spec, SeparateOptions())
    assert 0.6 * sigma < np.mean(rms) < 2.0 * sigma


def test_runs_on_a_real_dataflash_log_against_the_autopilot(realdata):
    """Any FlightLog from the readers: point samples at 25 Hz, baro datum calibrated on GNSS."""
    from replay.logs import read_log

    log = read_log(realdata / "sitl_copter_loiter.BIN")
    t0 = float(log.gnss.t[log.gnss.fix >= 3][0]) + 1.0
    start, report = initial_state(log, "reference", t0=t0)
    assert report.method == "reference" and report.sigma_heading_rad > 0
    sol = run_separate(log, start, load_spec("vn100"), SeparateOptions(height_source="baro"))
    assert "median offset to GNSS" in sol.notes["baro datum"]
    err = errors(sol.nav, log.reference)
    flying = np.isfinite(err.horizontal_m)
    assert flying.mean() > 0.5
    # the autopilot's EKF and the restarted INS agree within GNSS and baro accuracy
    assert np.sqrt(np.nanmean(err.horizontal_m**2)) < 5.0
    assert np.sqrt(np.nanmean(err.height_m**2)) < 5.0


def test_align_levels_on_the_ground(realdata):
    from replay.logs import read_log
    from replay.rotation import euler_from_quat

    log = read_log(realdata / "sitl_copter_loiter.BIN")
    state, report = initial_state(log, "align", t0=float(log.imu.t[0]) + 5.0)
    assert report.note.startswith("levelled over the still period")
    q_ref = log.reference.quat_nb[np.searchsorted(log.reference.t, state.t)]
    roll, pitch, _ = euler_from_quat(state.quat_nb)
    roll_ref, pitch_ref, _ = euler_from_quat(q_ref)
    assert abs(np.degrees(roll - roll_ref)) < 1.0 and abs(np.degrees(pitch - pitch_ref)) < 1.0
