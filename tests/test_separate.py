"""The separate scheme: restarts, outages, options; its statistics on seeded flights."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from replay import earth
from replay.flightlog import NavStream, usable_epochs
from replay.initial import initial_state
from replay.metrics import errors, state_errors
from replay.rotation import quat_from_rotvec, quat_multiply
from replay.separate import (
    SeparateOptions,
    StartSigma,
    baro_height_sigma,
    baro_sigma,
    free_ins_sigma,
    gm_integral_variance,
    gyro_attitude_variance,
    lowpass,
    receiver_filter,
    restart_schedule,
    run_separate,
)
from replay.specs import load_spec, spec_from_toml
from replay.strapdown import NavState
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


def _true_start(flight, t0=0.0):
    """The exact true state at the truth record at ``t0`` (the sigma model's default start)."""
    tr = flight.truth
    i = int(np.searchsorted(tr.t, t0 - 1e-9))
    return NavState(
        float(tr.t[i]),
        float(tr.lat[i]),
        float(tr.lon[i]),
        float(tr.height_m[i]),
        tr.velocity_n[i].copy(),
        tr.quat_nb[i].copy(),
    )


def _run(spec, options, experiment=2, seed=4, duration=None):
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], duration_s=duration),
    )
    start = _true_start(flight)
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


@pytest.mark.parametrize(("restart_hz", "experiment"), [(10.0, 1), (0.2, 1), (10.0, 2)])
def test_each_restart_uses_the_fix_of_its_own_time(restart_hz, experiment):
    """Started at the fix at 0.1 s (where ``insreplay`` starts on a synthesized log: its first
    fix, at 0 s, comes before the first IMU sample), the restart epochs ``0.1 + j / restart_hz``
    fall on fix times but differ from them by rounding, below them about one time in five: each
    must still take the fix of its own time, not the one 0.1 s older (the INS velocity after the
    restart is that fix's, its position the fix's), and every fix due is used once."""
    spec = load_spec("vn100")
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=2, outages=EXPERIMENTS[experiment], duration_s=60.0),
    )
    start = _true_start(flight, 0.1)
    assert start.t == 0.1 and np.any(flight.gnss.t == start.t)
    options = SeparateOptions(height_source="gnss", restart_hz=restart_hz)
    sol = run_separate(flight, start, spec, options, undulation_m=17.0)
    nav, g = sol.nav, flight.gnss
    imu_period = 1.0 / spec.imu.rate_hz
    # the fixes due: usable, after the start, on the restart grid (every fix at 10 Hz, one in
    # 50 at 0.2 Hz), up to the last IMU sample
    usable = usable_epochs(g)
    steps = (g.t - start.t) * restart_hz
    on_grid = np.abs(steps - np.round(steps)) < 1e-6 * restart_hz
    due = np.nonzero(usable & on_grid & (g.t > start.t + 1e-6) & (g.t <= nav.t[-1]))[0]
    # 0.2 .. 60 s: 599 fixes; 5.1 .. 55.1 s: 11; less the 330 of the outage at 22-55 s
    assert due.size == {(10.0, 1): 599, (0.2, 1): 11, (10.0, 2): 599 - 330}[restart_hz, experiment]
    # the INS right after each restart holds that fix's velocity and position
    rows = np.searchsorted(nav.t, g.t[due] - 1e-6)
    assert np.all(nav.t[rows] - g.t[due] < imu_period)
    np.testing.assert_allclose(nav.velocity_n[rows], g.velocity_n[due], rtol=0, atol=1e-9)
    np.testing.assert_allclose(nav.lat[rows], g.lat[due], rtol=0, atol=1e-12)
    np.testing.assert_allclose(nav.lon[rows], g.lon[due], rtol=0, atol=1e-12)
    np.testing.assert_allclose(nav.height_m[rows], g.height_m[due], rtol=0, atol=1e-6)
    # the schedule: every fresh restart on the fix of its time, each fix due once
    schedule = restart_schedule(nav.t, g.t, usable, float(start.t), restart_hz, spec.gnss.rate_hz)
    fresh = schedule.fresh
    np.testing.assert_array_equal(schedule.fix[fresh], due)
    assert np.all(np.abs(schedule.t[fresh] - g.t[schedule.fix[fresh]]) < 1e-6)
    assert np.all(np.abs(nav.t[schedule.imu_row[fresh]] - g.t[schedule.fix[fresh]]) < imu_period)
    assert sol.notes["restarts"] == f"{due.size} with GNSS of {schedule.t.size} epochs"
    assert schedule.t.size == math.floor((nav.t[-1] - start.t) * restart_hz + 1e-6)


def test_restart_schedule_off_the_fix_grid_and_before_the_first_fix():
    """Fixes offset from the restart grid (by 0.05 s) or rounded to nanoseconds, and restarts
    before the first fix."""
    t_imu = np.arange(1, 4001) / 400.0  # 0.0025 .. 10 s
    t_gnss = 0.05 + np.arange(100) / 10.0  # 0.05 .. 9.95 s
    usable = np.ones(t_gnss.size, bool)
    s = restart_schedule(t_imu, t_gnss, usable, 0.0, 10.0, 10.0)
    assert s.t.size == 100 and s.fresh.all()
    np.testing.assert_allclose(s.t - t_gnss[s.fix], 0.05, atol=1e-12)  # the last fix, 0.05 s old
    # nanosecond timestamps (as MCAP holds them), started on the fix at 0.05 s: the own fix
    ns = np.round(t_gnss * 1e9) / 1e9
    s = restart_schedule(np.round(t_imu * 1e9) / 1e9, ns, usable, ns[0], 10.0, 10.0)
    np.testing.assert_array_equal(s.fix, np.arange(1, 100))
    # a restart before the first fix has none (it must not take a fix from the future)
    s = restart_schedule(t_imu, t_gnss[20:], usable[20:], 0.0, 10.0, 10.0)
    assert not s.fresh[:20].any() and s.fresh[20:].all()
    # an outage: stale fixes are not fresh
    gap = usable.copy()
    gap[30:60] = False
    s = restart_schedule(t_imu, t_gnss, gap, 0.0, 10.0, 10.0)
    assert s.fresh.sum() == 70


def test_default_follows_spec_md_and_the_label_names_the_option():
    # docs/paper.md: no restart while GNSS is out; the option stays and is named when it acts
    assert SeparateOptions().baro_during_outage is False
    assert SeparateOptions().label() == "separate/baro/10Hz"
    on = SeparateOptions(baro_during_outage=True)
    assert on.label() == "separate/baro/10Hz/baro-in-outages"
    assert SeparateOptions(restart_hz=0.2, receiver_kf=True, baro_during_outage=True).label() == (
        "separate/baro/0.2Hz/kf/baro-in-outages"
    )
    # with GNSS height there is no baro to restart from: the option does nothing, is not named
    gnss = SeparateOptions(height_source="gnss", baro_during_outage=True)
    assert gnss.label() == "separate/gnss/10Hz"


def test_baro_height_during_outages_is_an_option():
    _, sol_with, with_baro = _run(
        PERFECT_AIDING,
        SeparateOptions(height_source="baro", baro_lowpass_hz=None, baro_during_outage=True),
    )
    _, sol_without, without = _run(
        PERFECT_AIDING, SeparateOptions(height_source="baro", baro_lowpass_hz=None)
    )
    assert sol_with.scheme.endswith("/baro-in-outages") and sol_without.scheme == (
        "separate/baro/10Hz"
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
    start = _true_start(flight)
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


def test_lowpass_is_scipys_first_order_recursion_on_every_column():
    """The oracle is scipy.signal.lfilter with the same coefficients and start state."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(32)
    alpha = 1.0 - math.exp(-2.0 * math.pi * 0.3 / 100.0)
    for x in (rng.normal(5.0, 1.0, 2000), rng.normal(0.0, 1.0, (2000, 3))):
        zi = (1.0 - alpha) * np.atleast_1d(x[0])
        expected, _ = lfilter(
            [alpha], [1.0, alpha - 1.0], x, axis=0, zi=zi[None, :] if x.ndim > 1 else zi
        )
        y = lowpass(x, 100.0, 0.3)
        assert y.shape == x.shape
        np.testing.assert_allclose(y, expected, rtol=0, atol=1e-12)
    assert lowpass(np.zeros((0, 3)), 100.0, 0.3).shape == (0, 3)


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
    """Baro height at 10 Hz, experiment 1, seeds 0-2.

    Measured: per-run RMS / baro_sigma 1.26 on average (the low-pass's lag in climbs and its
    start add to the steady sigma 1.02 m); within the scheme's 3 sigma 0.9987, 0.9987, 0.9993;
    normalised RMS 0.98, 0.98, 1.00.
    """
    spec = load_spec("vn100")
    rms = []
    for seed in range(3):
        _, sol, err = _run(spec, SeparateOptions(height_source="baro"), experiment=1, seed=seed)
        rms.append(np.sqrt(np.nanmean(err.height_m**2)))
        z = err.height_m / sol.sigma_position_n[:, 2]
        assert np.mean(np.abs(z) < 3) > 0.99
        assert 0.7 < np.sqrt(np.nanmean(z**2)) < 1.3
    sigma = baro_sigma(spec, SeparateOptions())
    assert 1.0 * sigma < np.mean(rms) < 1.6 * sigma


# --- the scheme's sigma (free_ins_sigma): the growth law, then a Monte Carlo ------------------


@pytest.mark.parametrize("tau", [0.05, 0.5, 10.0, 33.0, 400.0])
def test_gm_integral_variance_against_quadrature(tau):
    """Var of a stationary GM integrated once and twice, against the covariance summed."""
    sigma, tau_c, n = 2.0, 50.0, 1500
    du = tau / n
    u = (np.arange(n) + 0.5) * du
    r = sigma**2 * np.exp(-np.abs(u[:, None] - u[None, :]) / tau_c)
    for order, w in ((1, np.full(n, du)), (2, (tau - u) * du)):
        assert gm_integral_variance(np.array([tau]), sigma, tau_c, order)[0] == pytest.approx(
            w @ r @ w, rel=1e-4
        )
    # a random constant for tau << tau_c; the series and the closed form meet at x = 1e-2
    small = np.array([1e-4])
    assert gm_integral_variance(small, sigma, tau_c, 1)[0] == pytest.approx((sigma * 1e-4) ** 2)
    assert gm_integral_variance(small, sigma, tau_c, 2)[0] == pytest.approx((sigma * 1e-8 / 2) ** 2)
    edge = 1e-2 * tau_c * np.array([1 - 1e-9, 1 + 1e-9])
    lo, hi = gm_integral_variance(edge, sigma, tau_c, 2)
    assert hi == pytest.approx(lo, rel=1e-6)


def _straight(t0=0.0, t1=60.0, rate=100.0, speed=(15.0, 10.0, 0.0)):
    """A NavStream at constant velocity (no specific force but gravity: no heading terms)."""
    t = t0 + np.arange(1, int((t1 - t0) * rate) + 1) / rate
    n = t.size
    return NavStream(
        t=t,
        lat=np.full(n, 1.0),
        lon=np.zeros(n),
        height_m=np.full(n, 100.0),
        velocity_n=np.tile(speed, (n, 1)),
        quat_nb=np.tile([1.0, 0, 0, 0], (n, 1)),
    )


def _imu(text):
    return spec_from_toml('name = "one-term"\nbase = "ideal"\n' + text).imu


def test_growth_law_closed_forms_one_error_at_a_time():
    """Each IMU error alone gives the textbook growth after the restart at 10 s."""
    nav = _straight()
    t = nav.t
    g = earth.gravity(1.0, 100.0)
    p0, v0, h0 = 3.0, 0.1, 1.0
    restarts = dict(
        t0=0.0,
        v0=nav.velocity_n[0],
        t_pv=np.array([0.0, 10.0]),
        sigma_ne=np.full((2, 2), p0),
        sigma_v=np.full((2, 3), v0),
        t_h=np.array([0.0, 10.0]),
        sigma_h=np.full(2, h0),
    )
    after = t >= 10.0
    tau, t_r = t[after] - 10.0, 10.0

    def check(sig, horizontal_v, horizontal_p, vertical_v, vertical_p):
        np.testing.assert_allclose(sig.velocity_n[after, 0], horizontal_v, rtol=1e-9)
        np.testing.assert_allclose(sig.velocity_n[after, 1], horizontal_v, rtol=1e-9)
        np.testing.assert_allclose(sig.position_n[after, 0], horizontal_p, rtol=1e-9)
        np.testing.assert_allclose(sig.velocity_n[after, 2], vertical_v, rtol=1e-9)
        np.testing.assert_allclose(sig.position_n[after, 2], vertical_p, rtol=1e-9)

    # a constant accelerometer bias b: b tau in velocity, b tau^2 / 2 in position, every axis
    b = 4e-4
    sig = free_ins_sigma(nav, _imu(f"[imu.accel]\nbias_sigma_mps2 = {b}\n"), **restarts)
    v = np.hypot(v0, b * tau)
    check(
        sig,
        v,
        np.sqrt(p0**2 + (v0 * tau) ** 2 + (b * tau**2 / 2) ** 2),
        v,
        np.sqrt(h0**2 + (v0 * tau) ** 2 + (b * tau**2 / 2) ** 2),
    )
    # velocity random walk N: N^2 tau, N^2 tau^3 / 3
    nd = 1.13e-3
    sig = free_ins_sigma(nav, _imu(f"[imu.accel]\nnoise_density_mps2_rthz = {nd}\n"), **restarts)
    v = np.sqrt(v0**2 + nd**2 * tau)
    check(
        sig,
        v,
        np.sqrt(p0**2 + (v0 * tau) ** 2 + nd**2 * tau**3 / 3),
        v,
        np.sqrt(h0**2 + (v0 * tau) ** 2 + nd**2 * tau**3 / 3),
    )
    # a constant gyro bias b_g: the tilt b_g T (never reset) through gravity since the restart,
    # g b_g (T_r tau + tau^2 / 2) in velocity and g b_g (T_r tau^2 / 2 + tau^3 / 6) in position;
    # the vertical channel sees no tilt on a straight flight
    bg = 5e-5
    sig = free_ins_sigma(nav, _imu(f"[imu.gyro]\nbias_sigma_radps = {bg}\n"), **restarts)
    check(
        sig,
        np.hypot(v0, g * bg * (t_r * tau + tau**2 / 2)),
        np.sqrt(p0**2 + (v0 * tau) ** 2 + (g * bg * (t_r * tau**2 / 2 + tau**3 / 6)) ** 2),
        np.full(tau.size, v0),
        np.hypot(h0, v0 * tau),
    )
    np.testing.assert_allclose(sig.tilt, bg * t, rtol=1e-12)
    # angle random walk N_g: tilt N_g sqrt(T); velocity g^2 N_g^2 (T_r tau^2 + tau^3 / 3)
    ng = 5e-5
    sig = free_ins_sigma(nav, _imu(f"[imu.gyro]\nnoise_density_radps_rthz = {ng}\n"), **restarts)
    check(
        sig,
        np.sqrt(v0**2 + (g * ng) ** 2 * (t_r * tau**2 + tau**3 / 3)),
        np.sqrt(p0**2 + (v0 * tau) ** 2 + (g * ng) ** 2 * (t_r * tau**4 / 4 + tau**5 / 20)),
        np.full(tau.size, v0),
        np.hypot(h0, v0 * tau),
    )
    np.testing.assert_allclose(sig.tilt, ng * np.sqrt(t), rtol=1e-12)
    # the start's attitude sigma is carried: tilt psi0 gives g psi0 tau, heading none here
    sig = free_ins_sigma(nav, _imu(""), **restarts, tilt0=1e-3, heading0=2e-2)
    np.testing.assert_allclose(sig.velocity_n[after, 0], np.hypot(v0, g * 1e-3 * tau), rtol=1e-9)
    np.testing.assert_allclose(sig.heading, 2e-2)


def test_heading_acts_on_the_velocity_change_and_the_height_restarts_alone():
    nav = _straight()
    # a turn: the east velocity goes from 10 to -10 m/s between 20 and 30 s
    v = nav.velocity_n.copy()
    v[:, 1] = np.interp(nav.t, [20.0, 30.0], [10.0, -10.0])
    nav = replace(nav, velocity_n=v)
    common = dict(
        t0=0.0,
        v0=v[0],
        t_pv=np.array([0.0]),
        sigma_ne=np.zeros((1, 2)),
        sigma_v=np.zeros((1, 3)),
    )
    sig = free_ins_sigma(
        nav, _imu(""), **common, t_h=np.array([0.0]), sigma_h=np.zeros(1), heading0=0.01
    )
    k = np.searchsorted(nav.t, 40.0)
    # north error = heading x east velocity change; east unchanged by a north change of 0
    assert sig.velocity_n[k, 0] == pytest.approx(0.01 * 20.0, rel=1e-9)
    assert sig.velocity_n[k, 1] == pytest.approx(0.0, abs=1e-12)
    # the height restarted alone at 50 s (baro in an outage): its growth since is bounded by
    # the vertical velocity sigma now
    vd = _imu("[imu.accel]\nbias_sigma_mps2 = 1e-2\n")
    sig = free_ins_sigma(nav, vd, **common, t_h=np.array([0.0, 50.0]), sigma_h=np.array([0.0, 1.0]))
    k = np.searchsorted(nav.t, 55.0)
    assert sig.position_n[k, 2] == pytest.approx(np.hypot(1.0, sig.velocity_n[k, 2] * 5.0))


def test_sigma_restarts_at_the_receivers_and_the_baros():
    spec = load_spec("vn100")
    flight, sol, _ = _run(spec, SeparateOptions())
    t = sol.nav.t
    restart = np.isclose(t * 10, np.round(t * 10), atol=1e-6) & ~_in(t, EXPERIMENTS[2]) & (t > 1)
    gnss = spec.gnss
    np.testing.assert_allclose(sol.sigma_position_n[restart, :2], gnss.position_sigma_m)
    np.testing.assert_allclose(sol.sigma_velocity_n[restart], gnss.velocity_sigma_mps)
    baro = baro_height_sigma(t, sol.nav.velocity_n[:, 2], flight.baro.t[0], spec, SeparateOptions())
    np.testing.assert_allclose(sol.sigma_position_n[restart, 2], baro[restart])
    # the steady baro sigma plus the low-pass's lag: at least the former, within 1.5 m of it
    assert np.all(baro[t > 5] >= baro_sigma(spec, SeparateOptions()) - 1e-12)
    assert np.all(baro[t > 5] < baro_sigma(spec, SeparateOptions()) + 1.5)
    # through an outage every sigma grows, and the fix after it brings them back
    first = (t >= 22.0) & (t < 55.0)
    assert np.all(np.diff(sol.sigma_position_n[first], axis=0) >= 0)
    assert sol.sigma_position_n[first][-1, 0] > 2 * gnss.position_sigma_m
    assert "free INS since the last restart" in sol.notes["sigma"]


#: the Monte Carlo of the free INS: a flight with one 120 s outage, start attitude drawn
MC_SEEDS = range(12)
MC_OUTAGE = ((20.0, 140.0),)
TILT0, HEADING0 = math.radians(0.1), math.radians(1.0)


@pytest.fixture(scope="module")
def free_ins_runs():
    spec = load_spec("vn100")
    runs = []
    for seed in MC_SEEDS:
        flight = simulate(
            load_scenario("paper"), spec, SimulationConfig(seed=seed, outages=MC_OUTAGE)
        )
        start = _true_start(flight)
        phi = np.random.default_rng([seed, 99]).normal(0.0, [TILT0, TILT0, HEADING0])
        start = replace(start, quat_nb=quat_multiply(quat_from_rotvec(phi), start.quat_nb))
        sol = run_separate(
            flight,
            start,
            spec,
            SeparateOptions(),
            undulation_m=17.0,
            start_sigma=StartSigma(tilt_rad=TILT0, heading_rad=HEADING0),
        )
        se = state_errors(sol.nav, flight.truth)
        att = np.sqrt(gyro_attitude_variance(sol.nav.t - start.t, spec.imu.gyro))
        runs.append(
            dict(
                t=sol.nav.t,
                z=np.column_stack(
                    [se.position_n / sol.sigma_position_n, se.velocity_n / sol.sigma_velocity_n]
                ),
                z_att=se.misalignment_n
                / np.column_stack(
                    [np.hypot(TILT0, att), np.hypot(TILT0, att), np.hypot(HEADING0, att)]
                ),
            )
        )
    return runs


def test_sigma_is_honest_against_a_monte_carlo_of_the_free_ins(free_ins_runs):
    """Errors over 12 flights with a 120 s outage, normalised by the scheme's sigma.

    Measured (seeds 0-11), position N E D, velocity N E D: within 3 sigma in the outage 1.000
    each, with a fix >= 0.996 (over the flight >= 0.999); normalised RMS in the outage
    0.87 1.02 0.91 0.62 0.99 0.84, with a fix 1.04 0.99 1.05 1.03 0.97 1.04. Bounds: >= 99 %
    within 3 sigma, and the normalised RMS between 0.45 and 1.4 (a sigma at most about 2x
    conservative, and not optimistic beyond sampling: 12 flights hold few independent tilts).
    """
    t = np.concatenate([r["t"] for r in free_ins_runs])
    z = np.vstack([r["z"] for r in free_ins_runs])
    outage = _in(t, MC_OUTAGE)
    assert np.all(np.isfinite(z))
    for sel in (outage, ~outage):
        assert np.all(np.mean(np.abs(z[sel]) < 3.0, axis=0) >= 0.99)
        rms = np.sqrt(np.mean(z[sel] ** 2, axis=0))
        assert np.all((rms > 0.45) & (rms < 1.4)), rms


def test_attitude_sigma_is_honest_against_the_same_monte_carlo(free_ins_runs):
    """Tilt (N, E) and heading errors against :func:`gyro_attitude_variance` plus the start's.

    Measured: within 3 sigma 1.000 on each axis, normalised RMS N E D 0.97 0.62 1.02 (the tilt
    is a few random constants per flight: 12 flights scatter it). Bounds as above.
    """
    z = np.vstack([r["z_att"] for r in free_ins_runs])
    assert np.all(np.mean(np.abs(z) < 3.0, axis=0) >= 0.99)
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((rms > 0.45) & (rms < 1.4)), rms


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


@pytest.mark.parametrize(("factor", "low", "high"), [(1.0, 1.8, 2.2), (1 / 3, 14.0, 22.0)])
def test_the_restart_innovations_have_the_nis_they_should(factor, low, high):
    """The fixes against the free INS just before each restart: with the data's spec their mean
    NIS is 2 (two axes: measured 2.01-2.06 over seeds 0-2 of both experiments and heights);
    told every noise is 1/3 of what it is, about 9 x 2 (measured 18.1-18.5)."""
    from replay.pipeline import ReplayConfig, replay_log
    from synth.verdict_campaign import scaled_noise

    spec = load_spec("vn100")
    flight = simulate(
        load_scenario("paper"), spec, SimulationConfig(seed=4, outages=EXPERIMENTS[2])
    )
    config = ReplayConfig.for_log(
        flight,
        spec=scaled_noise(spec, factor),
        schemes=("separate",),
        gnss_accuracy="spec" if factor < 1 else "max",
    )
    sep = replay_log(flight, config).schemes["separate"]
    inn = sep.solution.innovations["gnss_position"]
    assert inn.t.size > 400 and low < float(np.mean(inn.nis)) < high
    # what they say where there is no truth (against one the NEES judges the scheme)
    from replay.pipeline import restart_diagnostics
    from replay.verdict import verdict

    v = verdict(restart_diagnostics(sep.solution))
    assert v.kinds and v.kinds[0].kind == "gnss_position"
    assert v.value == ("consistent" if factor == 1.0 else "overconfident"), v.reasons


@pytest.mark.parametrize("height", ["gnss", "baro"])
def test_the_thinned_solution_is_the_full_one_at_the_grid_rows(height):
    """``thin_hz``: the solution and its sigma at the judging grid's rows are the full-rate
    run's at those rows, bit for bit, and the restart innovations are the same."""
    from replay.metrics import grid_rows

    spec = load_spec("vn100")
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=3, outages=EXPERIMENTS[2], duration_s=200),
    )
    start = _true_start(flight)
    options = SeparateOptions(height_source=height, restart_hz=0.2)
    full = run_separate(flight, start, spec, options, undulation_m=17.0)
    thin = run_separate(flight, start, spec, options, undulation_m=17.0, thin_hz=10.0)
    rows = grid_rows(full.nav.t, 10.0)
    assert 1900 < rows.sum() < 2001 and thin.nav.t.size == rows.sum()
    expected = full.rows(rows)
    for name in ("t", "lat", "lon", "height_m", "velocity_n", "quat_nb"):
        np.testing.assert_array_equal(getattr(thin.nav, name), getattr(expected.nav, name))
    np.testing.assert_array_equal(thin.sigma_position_n, expected.sigma_position_n)
    np.testing.assert_array_equal(thin.sigma_velocity_n, expected.sigma_velocity_n)
    a, b = full.innovations["gnss_position"], thin.innovations["gnss_position"]
    np.testing.assert_array_equal(a.nis, b.nis)
    np.testing.assert_array_equal(a.innovation, b.innovation)


def test_the_velocity_integral_is_scipys_cumulative_trapezoid_from_the_start():
    """The displacement since the start that the sigma's heading terms use: scipy's own
    trapezoid over the start state and the rows, at every row."""
    from scipy.integrate import cumulative_trapezoid

    from replay.separate import _velocity_integral

    rng = np.random.default_rng(5)
    t0 = 10.0
    t = t0 + np.cumsum(rng.uniform(0.002, 0.003, 2000))
    velocity = np.cumsum(rng.normal(0.0, 0.05, (2000, 3)), axis=0) + np.array([12.0, -3.0, 0.5])
    v0 = np.array([11.9, -2.9, 0.4])
    expected = cumulative_trapezoid(np.vstack([v0, velocity]), np.concatenate([[t0], t]), axis=0)
    np.testing.assert_allclose(
        _velocity_integral(t0, v0, t, velocity), expected, rtol=1e-12, atol=1e-12
    )
    assert _velocity_integral(t0, v0, t[:0], velocity[:0]).shape == (0, 3)
