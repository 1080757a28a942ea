"""The loosely coupled filter: consistency on seeded flights, gating, coloured noise, H rows."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from replay import atmosphere, earth
from replay.flightlog import FlightLog
from replay.loose import InitialUncertainty, LooseOptions, run_loose
from replay.metrics import errors
from replay.specs import load_spec
from synth.campaign import loose_start
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

SPEC = load_spec("vn100")


def _run(seed, experiment=1, height="baro", duration=None, options=None, edit=None):
    flight = simulate(
        load_scenario("paper"),
        SPEC,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], duration_s=duration),
    )
    if edit is not None:
        flight = edit(flight)
    start, init = loose_start(flight, SPEC, height, np.random.default_rng(seed))
    result = run_loose(
        flight, start, SPEC, init, options or LooseOptions(height_source=height), baro_offset_m=17.0
    )
    return flight, result, errors(result.solution.nav, flight.truth)


@pytest.fixture(scope="module")
def baro_runs():
    return [_run(seed) for seed in (11, 12)]


def test_baro_height_is_consistent_and_accurate(baro_runs):
    for _, result, err in baro_runs:
        sig = result.solution.sigma_position_n
        inside = np.abs(err.height_m) < 3 * sig[:, 2]
        assert inside.mean() >= 0.99  # height inside its own 3 sigma
        achieved = np.sqrt(np.mean(err.height_m**2))
        predicted = np.sqrt(np.mean(sig[:, 2] ** 2))
        assert achieved < 0.6  # SPEC's model: ~0.4 m is what a careful filter reaches
        assert 0.4 * predicted < achieved < 1.6 * predicted
        horizontal = np.sqrt(np.mean(err.horizontal_m**2))
        assert horizontal < 6.0 and horizontal < 3 * np.sqrt(
            np.mean(sig[:, 0] ** 2 + sig[:, 1] ** 2)
        )


def test_a_100_m_gnss_spike_is_rejected():
    def spike(flight: FlightLog) -> FlightLog:
        g = flight.gnss
        lat = g.lat.copy()
        k = int(np.searchsorted(g.t, 30.0))
        lat[k] += 100.0 / earth.radii(lat[k])[0]
        return dataclasses.replace(flight, gnss=dataclasses.replace(g, lat=lat))

    _, result, err = _run(13, duration=40.0, edit=spike)
    t, _, _, nis, accepted = result.diagnostics.arrays("gnss_position")
    k = int(np.argmin(np.abs(t - 30.0)))
    assert not accepted[k] and nis[k] > 100
    # and the solution did not jump
    near = (err.t > 29.9) & (err.t < 31.0)
    assert np.max(err.horizontal_m[near]) < 15.0


def test_coloured_noise_needs_handling():
    """Treating the tau = 1 s GNSS errors as white makes the filter overconfident."""
    nees = {}
    for mode in ("inflate", "white"):
        flight, result, _ = _run(
            14,
            height="gnss",
            duration=100.0,
            options=LooseOptions(height_source="gnss", coloured_noise=mode),
        )
        sol = result.solution
        tr = flight.truth
        lat = np.interp(sol.nav.t, tr.t, tr.lat)
        r_m = earth.radii(lat)[0]
        e_n = (sol.nav.lat - lat) * r_m
        nees[mode] = float(np.mean((e_n / sol.sigma_position_n[:, 0]) ** 2))
    assert nees["inflate"] < 3.0  # one axis: about 1 when consistent
    assert nees["white"] > 3 * nees["inflate"]


def _state_error(lat, lon, h, v, lat_i, lon_i, h_i, v_i):
    """The error state's position and velocity (error_model's definitions), INS minus true."""
    r_m, r_n = earth.radii(lat)
    return np.concatenate(
        [
            [(lat_i - lat) * (r_m + h), (lon_i - lon) * (r_n + h) * math.cos(lat), -(h_i - h)],
            v_i - v,
        ]
    )


def test_measurement_rows_against_finite_differences():
    """The filter's H rows are the Jacobians of its innovations with respect to the errors."""
    from replay.error_model import N_STATES
    from replay.measurements import baro_row, position_rows, velocity_rows

    lat, lon, h, v = math.radians(50.0), 0.2, 100.0, np.array([12.0, -3.0, 1.0])
    r_m, r_n = earth.radii(lat)

    def innovations(dx):
        """Perturb the INS by error dx (22,) about the truth; sensors read the truth."""
        lat_i = lat + dx[0] / (r_m + h)
        lon_i = lon + dx[1] / ((r_n + h) * math.cos(lat))
        h_i, v_i = h - dx[2], v + dx[3:6]
        dh_dyn = dx[21]  # the baro's own error
        baro = h_i - (h + dh_dyn)
        pos = _state_error(lat, lon, h, v, lat_i, lon_i, h_i, v_i)[:3]
        return np.concatenate([[baro], pos, v_i - v])

    jac = np.column_stack(
        [(innovations(0.5 * e) - innovations(-0.5 * e)) for e in np.eye(N_STATES)]
    )
    np.testing.assert_allclose(jac[0:1], baro_row(), atol=1e-9)
    np.testing.assert_allclose(jac[1:4], position_rows(3), atol=1e-9)
    np.testing.assert_allclose(jac[1:3], position_rows(2), atol=1e-9)
    np.testing.assert_allclose(jac[4:7], velocity_rows(), atol=1e-9)


def test_the_smoother_beats_the_filter_and_stays_consistent():
    from replay.smoother import smooth

    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=15, duration_s=60.0))
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(15))
    result = run_loose(
        flight, start, SPEC, init, LooseOptions(), baro_offset_m=17.0, store_smoother=True
    )
    smoothed = smooth(result)
    filt, smo = errors(result.solution.nav, flight.truth), errors(smoothed.nav, flight.truth)
    for q in ("horizontal_m", "height_m", "velocity_mps"):
        assert np.sqrt(np.mean(getattr(smo, q) ** 2)) < np.sqrt(np.mean(getattr(filt, q) ** 2)), q
    assert np.mean(np.abs(smo.height_m) < 3 * smoothed.sigma[:, 2]) >= 0.99
    assert np.all(smoothed.sigma[:, 2] <= result.solution.sigma_position_n[:, 2] + 1e-9)
    with pytest.raises(ValueError, match="store_smoother"):
        smooth(run_loose(flight, start, SPEC, init, LooseOptions(), baro_offset_m=17.0))


def test_lever_arm_row_against_finite_differences():
    """The antenna at p + mat_nb l: its position moves with the misalignment as [(C l) x] phi."""
    from replay.measurements import position_rows
    from replay.rotation import mat_from_euler, skew

    c = mat_from_euler(0.2, -0.1, 1.3)
    lever_b = np.array([0.5, -0.2, -0.3])

    def antenna(phi):
        return (np.eye(3) - skew(phi)) @ c @ lever_b  # the INS attitude (I - [phi x]) C

    jac = np.column_stack([(antenna(1e-6 * e) - antenna(-1e-6 * e)) / 2e-6 for e in np.eye(3)])
    h = position_rows(3, mat_nb=c, lever_b=lever_b)
    np.testing.assert_allclose(h[:, 6:9], jac, atol=1e-9)
    np.testing.assert_array_equal(h[:, 0:3], np.eye(3))


def test_a_mistuned_filter_shows_in_its_nis():
    """Told a baro 3x better than it is, the filter's baro NIS grows by about 3^2."""
    from replay.specs import spec_from_toml

    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=16, duration_s=40.0))
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(16))
    optimistic = spec_from_toml("[baro]\nnoise_sigma_m = 3.3\n", "optimistic.toml")
    mean_nis = {}
    for label, spec in (("true", SPEC), ("optimistic", optimistic)):
        result = run_loose(flight, start, spec, init, LooseOptions(), baro_offset_m=17.0)
        _, _, _, nis, _ = result.diagnostics.arrays("baro")
        mean_nis[label] = float(np.mean(nis[200:]))
    assert 0.8 < mean_nis["true"] < 1.2  # 1 degree of freedom
    assert mean_nis["optimistic"] > 5.0


@pytest.mark.parametrize(
    ("height", "lever"), [("baro", (0.0, 0.0, 0.0)), ("gnss", (0.3, -0.1, -0.2))]
)
def test_a_noise_free_flight_stays_on_its_truth(height, lever):
    """Noise-free sensors (``ideal``) and an exact start: every measurement agrees with the INS,
    so the filter must stay on the truth through manoeuvres and an outage (the strapdown's own
    error, tens of micrometres here, is all that is left)."""
    ideal = load_spec("ideal")
    flight = simulate(
        load_scenario("paper"),
        ideal,
        SimulationConfig(seed=17, duration_s=40.0, outages=((20.0, 26.0),)),
    )
    undulation = float(flight.metadata["geoid_undulation_m"])
    if any(lever):  # the receiver reports the antenna, lever_b ahead of the IMU
        flight = _antenna_fixes(flight, np.asarray(lever))
    from replay.initial import initial_state

    start, _ = initial_state(flight, "exact", t0=float(flight.gnss.t[1]))
    init = InitialUncertainty(0.01, 0.01, 0.01, 1e-4, 1e-3)
    options = LooseOptions(height_source=height, lever_arm_b=lever)
    result = run_loose(
        flight, start, ideal, init, options, baro_offset_m=undulation, full_rate=True
    )
    assert "R floored" in result.solution.notes  # the ideal spec has no noise to build R from
    # at the epochs and, with full_rate, at every IMU sample between them (the INS as the
    # filter runs it): achieved at most 1.6e-5 m, 5e-6 m, 2.3e-6 m/s, 5.6e-6 deg
    full = result.full_rate
    k = np.clip(np.searchsorted(flight.truth.t, full.nav.t), 0, flight.truth.t.size - 1)
    on_truth = np.abs(flight.truth.t[k] - full.nav.t) < 1e-9  # no interpolated truth (50 Hz)
    for nav in (result.solution.nav, full.nav.rows(on_truth)):
        err = errors(nav, flight.truth)
        assert np.max(err.horizontal_m) < 5e-5 and np.max(np.abs(err.height_m)) < 2e-5
        assert np.max(err.velocity_mps) < 1e-5 and np.max(err.attitude_deg) < 2e-5
    assert not result.diagnostics.rejected and result.diagnostics.resets == 0
    # every sample after the start, and at each epoch's sample the epoch's own row
    imu_t = flight.imu.t
    assert np.array_equal(full.nav.t, imu_t[imu_t > start.t][: full.nav.t.size])
    assert full.nav.t[-1] >= result.solution.nav.t[-1]
    rows = np.searchsorted(full.nav.t, result.solution.nav.t)
    assert np.array_equal(full.nav.t[rows], result.solution.nav.t)
    assert np.array_equal(full.nav.lat[rows], result.solution.nav.lat)
    assert np.array_equal(full.nav.velocity_n[rows], result.solution.nav.velocity_n)
    assert np.array_equal(full.nav.quat_nb[rows], result.solution.nav.quat_nb)
    # the epoch in force at each sample: the last one at or before it
    t_epochs = result.diagnostics.t
    expected = np.searchsorted(result.diagnostics.t, full.nav.t, side="right") - 1
    held = full.epoch >= 0
    assert np.all(t_epochs[full.epoch[held]] <= full.nav.t[held] + 1e-12)
    assert np.mean(full.epoch == expected) > 0.99


def _antenna_fixes(flight: FlightLog, lever_b: np.ndarray) -> FlightLog:
    """The flight with GNSS positions and velocities moved to an antenna at ``lever_b``."""
    from replay.rotation import mat_from_quat
    from replay.timebase import interp_columns, interp_quaternions

    g, truth = flight.gnss, flight.truth
    q = interp_quaternions(g.t, truth.t, truth.quat_nb)
    arm_n = np.einsum("kij,j->ki", mat_from_quat(q), lever_b)
    r_m, r_n = earth.radii(g.lat)
    gyro = interp_columns(g.t, flight.imu.t, flight.imu.gyro_b)
    arm_v = np.einsum("kij,kj->ki", mat_from_quat(q), np.cross(gyro, lever_b))
    moved = dataclasses.replace(
        g,
        lat=g.lat + arm_n[:, 0] / (r_m + g.height_m),
        lon=g.lon + arm_n[:, 1] / ((r_n + g.height_m) * np.cos(g.lat)),
        height_m=g.height_m - arm_n[:, 2],
        velocity_n=g.velocity_n + arm_v,
    )
    return dataclasses.replace(flight, gnss=moved)


def test_position_nees_over_seeds_is_that_of_three_dof():
    """A small Monte Carlo: the filter's position errors against its own covariance. NEES of
    N, E, D errors has mean 3 for a consistent filter; coloured GNSS noise and the finite
    seeds leave it between 2 and 4.5 (the 50-seed campaign gives 2.6-2.9)."""
    nees = []
    for seed in (21, 22, 23, 24):
        flight, result, _ = _run(seed, duration=60.0)
        from replay.metrics import state_errors

        se = state_errors(result.solution.nav, flight.truth)
        sig = result.solution.sigma_position_n
        nees.append(np.mean(np.sum((se.position_n / sig) ** 2, axis=1)))
    assert 2.0 < np.mean(nees) < 4.5, nees


def test_velocity_lever_arm_row_against_finite_differences():
    """The antenna moves at v + mat_nb (w x l): with the misalignment as [(C (w x l)) x] phi."""
    from replay.measurements import velocity_rows
    from replay.rotation import mat_from_euler, skew

    c = mat_from_euler(-0.3, 0.2, 2.1)
    lever_b, w_b = np.array([0.4, 0.1, -0.25]), np.array([0.3, -0.5, 0.8])

    def antenna_velocity(phi):
        return (np.eye(3) - skew(phi)) @ c @ np.cross(w_b, lever_b)

    jac = np.column_stack(
        [(antenna_velocity(1e-6 * e) - antenna_velocity(-1e-6 * e)) / 2e-6 for e in np.eye(3)]
    )
    h = velocity_rows(mat_nb=c, lever_b=lever_b, w_b=w_b)
    np.testing.assert_allclose(h[:, 6:9], jac, atol=1e-9)
    np.testing.assert_array_equal(h[:, 3:6], np.eye(3))


def test_an_earlier_baro_sample_row_sees_the_down_error_as_it_was():
    """A baro sample taken a s before the epoch it updates saw the down error e_D - a e_vD
    (the error state's velocity integrated back): its row against finite differences."""
    from replay.measurements import baro_row

    age = 0.07

    def innovation(dx):
        down_then = dx[2] - age * dx[5]  # e_D(t - a) with d(e_D)/dt = e_vD
        return -down_then - dx[21]

    jac = np.array([innovation(0.5 * e) - innovation(-0.5 * e) for e in np.eye(22)])
    np.testing.assert_allclose(baro_row(age)[0], jac, atol=1e-12)


def test_batched_epochs_keep_the_per_sample_filters_accuracy():
    """10 Hz epochs, each taking the baro samples since the last one, use the same information
    as an epoch per sample: the two filters' heights differ by far less than their error, and
    their accuracies agree."""
    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=18, duration_s=80.0))
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(18))
    out = {}
    for interval in (0.0, 0.1):
        options = LooseOptions(update_interval_s=interval)
        result = run_loose(flight, start, SPEC, init, options, baro_offset_m=17.0)
        out[interval] = (result, errors(result.solution.nav, flight.truth))
    (per_sample, e0), (batched, e1) = out[0.0], out[0.1]
    assert batched.diagnostics.t.size * 9 < per_sample.diagnostics.t.size  # 10x fewer epochs
    nav0, nav1 = per_sample.solution.nav, batched.solution.nav
    diff = np.interp(nav1.t, nav0.t, nav0.height_m) - nav1.height_m
    rms1 = np.sqrt(np.mean(e1.height_m**2))
    assert np.sqrt(np.mean(diff**2)) < 0.05 * rms1
    common = np.isin(e0.t, e1.t)  # the 10 Hz epochs are a subset of the per-sample ones
    assert common.sum() == e1.t.size
    assert 0.97 < rms1 / np.sqrt(np.mean(e0.height_m[common] ** 2)) < 1.03


def test_the_compiled_rts_pass_is_the_textbook_recursion():
    from replay.smoother import backward_pass, predicted_covariances

    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=19, duration_s=20.0))
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(19))
    result = run_loose(flight, start, SPEC, init, baro_offset_m=17.0, store_smoother=True)
    nodes = result.diagnostics.smoother
    assert not nodes.reset.any()
    assert nodes.structured.all()
    s, var, ok = backward_pass(nodes)
    assert ok
    # textbook RTS with explicit inverses, in the closed-loop form of replay.smoother, on the
    # nodes unpacked to full matrices (P- as the pass rebuilds it: the next test checks it
    # against the filter's own)
    p_plus, phi = nodes.matrices()
    p_minus = predicted_covariances(nodes)
    np.testing.assert_array_equal(p_plus, np.swapaxes(p_plus, 1, 2))
    n = nodes.x_plus.shape[0]
    s_ref, ps = np.zeros((n, 22)), p_plus[-1]
    var_ref = np.empty((n, 22))
    var_ref[-1] = np.diag(ps)
    for k in range(n - 2, -1, -1):
        c = p_plus[k] @ phi[k + 1].T @ np.linalg.inv(p_minus[k + 1])
        s_ref[k] = c @ (s_ref[k + 1] + nodes.x_plus[k + 1])
        ps = p_plus[k] + c @ (ps - p_minus[k + 1]) @ c.T
        var_ref[k] = np.diag(ps)
    np.testing.assert_allclose(s, s_ref, rtol=1e-6, atol=1e-9 * np.abs(s_ref).max())
    np.testing.assert_allclose(var, var_ref, rtol=1e-6, atol=0)
    # the storage an hour of flight needs at 10 Hz epochs: packed, without P-, 0.15 GB (it
    # was 0.42, then 0.21 with P- packed too)
    per_hour = nodes.nbytes / (nodes.t[-1] - nodes.t[0]) * 3600.0
    assert per_hour < 0.16e9


def test_the_smoother_rebuilds_the_filters_own_predicted_covariance():
    """The nodes keep P+, Phi and Qd, not P-: the backward pass rebuilds P- with the filter's
    arithmetic. With GNSS heights nothing updates the filter in an outage, so its P+ there is
    its P-: the rebuilt P- must be it to the bit, the shocks added inside the outage (a second
    of clipping: one per IMU sample, tens an epoch) included. Where fixes came in, the update
    can only have lowered each variance from the rebuilt P-, the north one at every fix."""
    from replay.smoother import predicted_covariances

    result, shocks = _shocked_run()
    nodes = result.diagnostics.smoother
    p_plus, _ = nodes.matrices()
    p_minus = predicted_covariances(nodes)
    assert np.isnan(p_minus[0]).all()  # it follows the initial covariance: not held
    quiet = (nodes.t > 15.2) & (nodes.t < 21.8)  # no fix: nothing updates P
    assert quiet.sum() > 60
    np.testing.assert_array_equal(p_minus[quiet], p_plus[quiet])
    added = nodes.shock_epoch[nodes.shock_epoch >= 0]
    assert added.size == shocks.t.size and np.all(quiet[added])
    assert np.bincount(added).max() > 10  # many shocks at one epoch, added in their order
    updated = (nodes.t < 14.8) | (nodes.t > 22.2)  # a fix at every epoch
    updated[0] = False
    d_plus = np.diagonal(p_plus[updated], axis1=1, axis2=2)
    d_minus = np.diagonal(p_minus[updated], axis1=1, axis2=2)
    assert np.all(d_plus <= d_minus * (1.0 + 1e-12))
    assert np.all(d_plus[:, 0] < d_minus[:, 0])  # each fix lowers the north variance


def test_a_baro_step_is_rejected_then_reset_to():
    """A baro that steps by 100 m (10 sigma: a new datum) is first gated out, then, rejected for
    longer than glitch_reset_s, the INS height is reset to it and its samples are accepted."""

    def step(flight: FlightLog) -> FlightLog:
        h = atmosphere.altitude_from_pressure(flight.baro.pressure_pa)
        h[flight.baro.t > 20.0] += 100.0
        baro = dataclasses.replace(flight.baro, pressure_pa=atmosphere.pressure_from_altitude(h))
        return dataclasses.replace(flight, baro=baro)

    _, result, err = _run(22, duration=40.0, edit=step)
    t, _, _, _, accepted = result.diagnostics.arrays("baro")
    assert result.diagnostics.resets >= 1
    # when: glitch_reset_s (5 s) after the step was first gated out, at 20 s
    reset_t = result.diagnostics.reset_t
    assert reset_t.size == result.diagnostics.resets and 25.0 <= reset_t[0] <= 26.0
    after = t > 20.0
    assert not accepted[after & (t < 21.0)].any()  # the step is gated out first...
    assert accepted[after & (t > 27.0)].mean() > 0.99  # ...and followed after the reset
    late = err.t > 27.0
    np.testing.assert_allclose(err.height_m[late], 100.0, atol=3.0)  # on the baro's new datum


def test_a_shock_the_imu_missed_is_corrected_at_the_next_fixes():
    """A 1.5 m/s velocity step no IMU sample shows (a touchdown between samples) leaves the
    INS that far off. Told of the shock (``Shocks``: its velocity variance added to P), the
    filter takes the next fixes' word for it and recovers at once; not told, it takes many
    seconds, its velocity errors far outside its own 3-sigma."""
    from replay.loose import Shocks

    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=18, duration_s=40.0))
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(18))
    imu = flight.imu
    k = int(np.searchsorted(imu.t, 25.0))
    accel = imu.accel_b.copy()
    step = 1.5  # m/s, along body z
    accel[k, 2] += step / (imu.t[k] - imu.t[k - 1])  # the INS gets a step the truth lacks
    shocked = dataclasses.replace(flight, imu=dataclasses.replace(imu, accel_b=accel))
    shock = Shocks(imu.t[k : k + 1], np.array([step**2]), np.zeros(1))
    after = {}
    for told in (False, True):
        result = run_loose(
            shocked,
            start,
            SPEC,
            init,
            LooseOptions(),
            baro_offset_m=17.0,
            shocks=shock if told else None,
        )
        sol = result.solution
        e = errors(sol.nav, flight.truth)
        window = (sol.nav.t > 25.5) & (sol.nav.t < 30.0)
        after[told] = float(np.sqrt(np.mean(e.velocity_mps[window] ** 2)))
        within = np.abs(e.velocity_mps[window]) < 3 * np.linalg.norm(
            sol.sigma_velocity_n[window], axis=1
        )
        assert within.mean() > 0.95 if told else within.mean() < 0.05
    # achieved: 0.07 m/s told, 1.46 m/s not (until the gate's reset 5 s on)
    assert after[True] < 0.3 * after[False]


def test_a_clipping_accelerometer_grows_the_velocity_variance():
    """Samples the autopilot marks clipped, and those up to 1 s after, each add
    (4.9 m/s^2 x dt)^2 of velocity variance (PX4 EKF2's clipping noise); the filter's
    velocity sigma after a second of clipping is larger by about that much, and nothing else
    changes before it."""
    from replay.loose import CLIPPED_ACCEL_SIGMA_MPS2, CLIPPED_HOLD_S, Shocks

    flight = simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=19, duration_s=30.0))
    imu = flight.imu
    clipped = (imu.t > 20.0) & (imu.t < 21.0) & (np.arange(imu.t.size) % 50 == 0)
    shocks = Shocks.from_clipping(imu.t, clipped)
    held = (imu.t > imu.t[clipped][0] - 1e-9) & (imu.t <= imu.t[clipped][-1] + CLIPPED_HOLD_S)
    assert shocks.t.size == held.sum()
    dt = np.median(np.diff(imu.t))
    np.testing.assert_allclose(shocks.var_velocity, (CLIPPED_ACCEL_SIGMA_MPS2 * dt) ** 2, rtol=0.01)
    start, init = loose_start(flight, SPEC, "baro", np.random.default_rng(19))
    plain = run_loose(flight, start, SPEC, init, LooseOptions(), baro_offset_m=17.0)
    told = run_loose(flight, start, SPEC, init, LooseOptions(), baro_offset_m=17.0, shocks=shocks)
    t = plain.solution.nav.t
    before, during = t < 19.9, (t > 21.5) & (t < 22.0)
    s0, s1 = plain.solution.sigma_velocity_n, told.solution.sigma_velocity_n
    np.testing.assert_array_equal(s0[before], s1[before])
    assert np.all(s1[during] > s0[during])


def test_averages_that_miss_part_of_their_interval_leave_a_shock_uncertain():
    """A logger that keeps 4 ms averages of 5 ms intervals: a touchdown's 2.4 m/s impulse, in
    one interval, is seen for 4/5 of it; the rest (0.48 m/s) is the 1-sigma taken, smooth
    motion adds nothing."""
    from replay.loose import Shocks

    t = np.arange(1, 2001) * 0.005
    accel = np.tile([0.0, 0.0, -9.81], (t.size, 1))
    accel[1000, 2] -= 2.4 / 0.005  # the impulse in one interval
    covered = np.full(t.size, 0.004)
    shocks = Shocks.from_coverage(t, accel, covered)
    assert shocks is not None and set(np.round(shocks.t, 3)) == {t[1000].round(3), t[1001].round(3)}
    np.testing.assert_allclose(np.sqrt(shocks.var_velocity), 2.4 / 0.005 * 0.001, rtol=1e-9)
    assert Shocks.from_coverage(t, np.tile([0.0, 0.0, -9.81], (t.size, 1)), covered) is None


@pytest.mark.parametrize(
    ("height", "lever"), [("baro", (0.0, 0.0, 0.0)), ("gnss", (0.3, -0.1, -0.2))]
)
def test_the_compiled_loop_allocates_nothing_per_epoch(height, lever):
    """numba's own count of the loop's allocations is the same for a flight twice as long:
    its arrays are made once, before the first sample (the issue asks for no allocation per
    event)."""
    from numba.core.runtime import _nrt_python, rtsys

    counts = []
    for duration in (40.0, 80.0):
        flight = simulate(
            load_scenario("paper"), SPEC, SimulationConfig(seed=3, duration_s=duration)
        )
        start, init = loose_start(flight, SPEC, height, np.random.default_rng(3))
        options = LooseOptions(height_source=height, lever_arm_b=lever)

        def once(flight=flight, start=start, init=init, options=options):
            return run_loose(
                flight, start, SPEC, init, options, baro_offset_m=17.0, store_smoother=True
            )

        once()  # compiled or loaded before counting
        enabled = _nrt_python.memsys_stats_enabled()
        _nrt_python.memsys_enable_stats()
        try:
            before = rtsys.get_allocation_stats().alloc
            result = once()
            counts.append(rtsys.get_allocation_stats().alloc - before)
        finally:
            if not enabled:
                _nrt_python.memsys_disable_stats()
        assert result.diagnostics.smoother.x_plus.shape[0] > 10 * duration - 5  # 10 Hz epochs
    assert counts[0] == counts[1], counts


def _shocked_run():
    """The filter's run over a 30 s flight with a GNSS outage and a second of clipping inside
    it (one shock per IMU sample: tens an epoch), GNSS heights, with the smoother's nodes; and
    the shocks."""
    from replay.loose import Shocks

    flight = simulate(
        load_scenario("paper"),
        SPEC,
        SimulationConfig(seed=20, duration_s=30.0, outages=((15.0, 22.0),)),
    )
    imu = flight.imu
    clipped = (imu.t > 17.0) & (imu.t < 18.0) & (np.arange(imu.t.size) % 7 == 0)
    shocks = Shocks.from_clipping(imu.t, clipped)
    start, init = loose_start(flight, SPEC, "gnss", np.random.default_rng(20))
    options = LooseOptions(height_source="gnss")
    result = run_loose(flight, start, SPEC, init, options, store_smoother=True, shocks=shocks)
    return result, shocks


def _with_resets(nodes):
    """The nodes with resets put at four epochs, two of them adjacent."""
    reset = nodes.reset.copy()
    reset[[50, 63, 64, 140]] = True
    return dataclasses.replace(nodes, reset=reset)


@pytest.mark.parametrize("cpus", [1, 2])
def test_the_backward_pass_in_blocks_and_threads_is_the_one_pass_to_the_bit(monkeypatch, cpus):
    """In blocks of 7 nodes, the gains computed a block ahead in a second thread (two CPUs) or
    in turn (one), the pass gives the arrays of one block over all nodes to the bit: the
    shocks' bookkeeping and the restarts at resets cross the blocks' edges."""
    import threading

    import replay.cluster
    import replay.smoother

    nodes = _with_resets(_shocked_run()[0].diagnostics.smoother)
    assert np.bincount(nodes.shock_epoch[nodes.shock_epoch >= 0]).max() > 10
    monkeypatch.setattr(replay.smoother, "BLOCK", nodes.t.size)
    s_one, var_one, ok_one = replay.smoother.backward_pass(nodes)
    assert ok_one
    monkeypatch.setattr(replay.smoother, "BLOCK", 7)
    monkeypatch.setattr(replay.cluster, "free_cpus", lambda: cpus)
    threads = set()
    gains = replay.smoother._gains

    def spy_gains(*args):
        threads.add(threading.current_thread().name.split("_")[:2] == ["smoother", "gains"])
        return gains(*args)

    monkeypatch.setattr(replay.smoother, "_gains", spy_gains)
    s, var, ok = replay.smoother.backward_pass(nodes, parallel=True)
    assert ok
    np.testing.assert_array_equal(s, s_one)
    np.testing.assert_array_equal(var, var_one)
    assert threads == {cpus == 2}  # the gains' thread: a second one only with two CPUs
    at_reset = np.flatnonzero(nodes.reset)[1:] - 1  # s is zero where the pass restarted
    assert not s[at_reset].any() and s[at_reset + 1].any()


@pytest.mark.parametrize("block", [7, 1000])
def test_the_backward_pass_stops_at_a_predicted_covariance_not_positive_definite(
    monkeypatch, block
):
    """A P- that is not positive definite (a negative process noise at one node) stops the
    pass there, in whichever block it falls: the nodes after it are smoothed as in a pass
    without it, and the smoother says why it cannot go on."""
    import replay.smoother

    result = _shocked_run()[0]
    nodes = _with_resets(result.diagnostics.smoother)
    monkeypatch.setattr(replay.smoother, "BLOCK", block)
    s_good, var_good, _ = replay.smoother.backward_pass(nodes)
    qd = nodes.qd.copy()
    qd[200, 0] = -1e6  # the north velocity's: P-_200 is not positive definite
    bad = dataclasses.replace(nodes, qd=qd)
    s, var, ok = replay.smoother.backward_pass(bad, parallel=True)
    assert not ok
    np.testing.assert_array_equal(s[200:], s_good[200:])
    np.testing.assert_array_equal(var[200:], var_good[200:])
    assert not s[:199].any()  # nothing below the node whose gain could not be solved
    diagnostics = dataclasses.replace(result.diagnostics, smoother=bad)
    with pytest.raises(ValueError, match="not positive definite"):
        replay.smoother.smooth(dataclasses.replace(result, diagnostics=diagnostics))
