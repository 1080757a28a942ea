"""Sensor faults: ``inssynth --fault`` puts them in (``synth.faults``), the replay survives them
(``replay.imu_health``, the loose filter's gate and reset, the readers' cleaning), and
``synth.fault_study`` measures what each does, paired against the same flight without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay import earth
from replay.atmosphere import altitude_from_pressure
from replay.flightlog import ImuStream
from replay.imu_health import imu_health
from replay.loose import LooseOptions
from replay.specs import load_spec
from synth.cli import main as inssynth
from synth.fault_study import SEED, effect, flight, replay_as_user, scheme_result
from synth.faults import DEFAULTS, FaultError, apply_faults, parse_fault

SPEC = load_spec("vn100")
T_FAULT = 60.0


@pytest.fixture(scope="module")
def base():
    return flight(SEED, 100.0)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def clean(base, folder):
    return replay_as_user(base, folder, "clean")


def _run(base, folder, text: str):
    faults = [parse_fault(text)]
    faulty = replay_as_user(apply_faults(base, faults, SEED, SPEC.imu), folder, text.split("@")[0])
    return faults, faulty


# --- the option ---------------------------------------------------------------------------


def test_every_kind_parses_with_its_defaults_and_back():
    for kind, (size, duration) in DEFAULTS.items():
        f = parse_fault(f"{kind}@12.5")
        assert (f.kind, f.t_s, f.size, f.duration_s) == (kind, 12.5, size, duration)
        assert parse_fault(f.text()) == f
    f = parse_fault("imu-dropout@80::0.25")
    assert f.size is None and f.duration_s == 0.25
    assert parse_fault("gnss-step@60:50:5").duration_s == 5.0
    assert parse_fault("gyro-stuck@3:x").size == "x"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("bogus@1", "unknown kind 'bogus'"),
        ("gnss-spike", "give KIND@TIME"),
        ("gnss-spike@x", "TIME 'x' is not a number"),
        ("gnss-spike@-1", "TIME must be >= 0"),
        ("gnss-spike@1:nan", "SIZE must be finite"),
        ("imu-dropout@1:5", "imu-dropout takes no SIZE"),
        ("gnss-spike@1:5:2", "gnss-spike takes no DURATION"),
        ("accel-stuck@1:w", "axis x, y or z"),
        ("imu-duplicate@1:2.5", "a count >= 1"),
        ("gnss-step@1:2:3:4", "at most TIME:SIZE:DURATION"),
    ],
)
def test_a_bad_fault_says_what_is_wrong(text, message):
    with pytest.raises(FaultError, match=message):
        parse_fault(text)


def test_inssynth_takes_faults_and_refuses_bad_ones_in_one_line(tmp_path, capsys):
    out = tmp_path / "f.mcap"
    args = ["-o", str(out), "--duration", "20", "-q"]
    assert inssynth([*args, "--fault", "gnss-spike@5:100", "--fault", "imu-dropout@8::0.2"]) == 0
    assert out.exists()
    bad = tmp_path / "g.mcap"
    assert inssynth(["-o", str(bad), "--duration", "20", "--fault", "gnss-spike@30"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "TIME is outside the GNSS (0.0-20.0 s)" in err
    assert inssynth(["-o", str(tmp_path / "h.bin"), "--fault", "imu-dropout@15"]) == 2
    assert "sampling faults are for mcap and insreplay tlogs" in capsys.readouterr().err
    assert not bad.exists() and not (tmp_path / "h.bin").exists()


# --- what each fault does to the streams -----------------------------------------------------


def _ned_offsets(a, b):
    """NED displacement (k, 3) m from fixes ``a`` to fixes ``b`` (same rows)."""
    r_n, r_e = earth.radii(a.lat)
    north = (b.lat - a.lat) * (r_n + a.height_m)
    east = (b.lon - a.lon) * (r_e + a.height_m) * np.cos(a.lat)
    return np.column_stack([north, east, a.height_m - b.height_m])


def test_gnss_faults_move_the_fixes_they_name(base):
    g = base.gnss
    spike = apply_faults(base, [parse_fault("gnss-spike@60:100")], SEED, SPEC.imu).gnss
    d = _ned_offsets(g, spike)
    moved = np.flatnonzero(np.linalg.norm(d, axis=1) > 1e-6)
    assert moved.tolist() == [int(np.argmin(np.abs(g.t - 60.0)))]
    assert np.hypot(*d[moved[0], :2]) == pytest.approx(100.0, rel=1e-5)
    assert abs(d[moved[0], 2]) < 1e-3
    step = apply_faults(base, [parse_fault("gnss-step@60:20:10")], SEED, SPEC.imu).gnss
    d = np.linalg.norm(_ned_offsets(g, step), axis=1)
    inside = (g.t >= 60.0) & (g.t < 70.0)
    np.testing.assert_allclose(d[inside], 20.0, rtol=1e-5)
    assert np.all(d[~inside] == 0.0)
    vel = apply_faults(base, [parse_fault("gnss-velocity@60:5:1")], SEED, SPEC.imu).gnss
    dv = np.linalg.norm(vel.velocity_n - g.velocity_n, axis=1)
    inside = (g.t >= 60.0) & (g.t < 61.0)
    np.testing.assert_allclose(dv[inside], 5.0, rtol=1e-12)
    assert np.all(dv[~inside] == 0.0)
    burst = apply_faults(base, [parse_fault("gnss-multipath@60:15:10")], SEED, SPEC.imu).gnss
    d = _ned_offsets(g, burst)
    inside = (g.t >= 60.0) & (g.t < 70.0)
    assert np.all(d[~inside] == 0.0) and np.all(np.linalg.norm(d[inside], axis=1) > 0)
    assert 5.0 < np.sqrt(np.mean(d[inside, :2] ** 2)) < 30.0  # sigma 15 m, 100 correlated draws


def test_baro_faults_move_the_pressure_altitude_by_the_size(base):
    b = base.baro
    for text, rows in (
        ("baro-spike@60:50", np.abs(b.t - 60.0) == np.abs(b.t - 60.0).min()),
        ("baro-step@60:10", b.t >= 60.0),
    ):
        f = apply_faults(base, [parse_fault(text)], SEED, SPEC.imu).baro
        dh = altitude_from_pressure(f.pressure_pa) - altitude_from_pressure(b.pressure_pa)
        np.testing.assert_allclose(dh[rows], float(parse_fault(text).size), atol=1e-6)
        assert np.all(dh[~rows] == 0.0)


def test_imu_faults_change_the_samples_they_name(base):
    imu = base.imu
    gap = apply_faults(base, [parse_fault("imu-dropout@60::0.5")], SEED, SPEC.imu).imu
    assert imu.t.size - gap.t.size == 200
    assert np.max(np.diff(gap.t)) == pytest.approx(0.5 + 1 / 400)
    dup = apply_faults(base, [parse_fault("imu-duplicate@60:10")], SEED, SPEC.imu).imu
    assert dup.t.size == imu.t.size + 10 and int(np.sum(np.diff(dup.t) == 0)) == 10
    swap = apply_faults(base, [parse_fault("imu-reorder@60:10")], SEED, SPEC.imu).imu
    assert int(np.sum(np.diff(swap.t) < 0)) == 10
    np.testing.assert_array_equal(np.sort(swap.t), imu.t)
    sat = apply_faults(base, [parse_fault("accel-saturation@60:z:0.5")], SEED, SPEC.imu).imu
    rows = (imu.t >= 60.0) & (imu.t < 60.5)
    np.testing.assert_array_equal(sat.accel_b[rows, 2], -SPEC.imu.accel.range)  # z reads ~ -g
    np.testing.assert_array_equal(sat.accel_b[~rows], imu.accel_b[~rows])
    stuck = apply_faults(base, [parse_fault("gyro-stuck@60:x:2")], SEED, SPEC.imu).imu
    rows = (imu.t >= 60.0) & (imu.t < 62.0)
    assert np.unique(stuck.gyro_b[rows, 0]).size == 1
    np.testing.assert_array_equal(stuck.gyro_b[~rows], imu.gyro_b[~rows])


def test_a_clock_jump_moves_every_stamp_after_it(base):
    jumped = apply_faults(base, [parse_fault("clock-jump@60:5")], SEED, SPEC.imu)
    for name, stream in base.streams().items():
        t = getattr(jumped, name).t
        np.testing.assert_array_equal(t, np.where(stream.t >= 60.0, stream.t + 5.0, stream.t))


# --- IMU health ---------------------------------------------------------------------------


def test_a_clean_noisy_imu_has_no_faults_and_a_noise_free_one_is_not_judged(base):
    assert not imu_health(base.imu, SPEC.imu)
    quiet = ImuStream(t=base.imu.t, gyro_b=np.zeros_like(base.imu.gyro_b), accel_b=base.imu.accel_b)
    assert not [f for f in imu_health(quiet, SPEC.imu).faults if f.sensor == "gyro"]


def test_an_axis_quantized_about_as_coarsely_as_its_noise_is_not_judged_for_sticking(base):
    """Readings in steps of 2 sigma repeat by chance for many samples: not called stuck, and
    named as not checked; the finely resolved gyro still is checked."""
    imu = base.imu
    step = 2.0 * SPEC.imu.accel.noise_sigma(SPEC.imu.rate_hz)
    coarse = ImuStream(t=imu.t, gyro_b=imu.gyro_b, accel_b=np.round(imu.accel_b / step) * step)
    same = coarse.accel_b[1:, 0] == coarse.accel_b[:-1, 0]
    assert same.mean() > 0.1  # it does repeat, often
    health = imu_health(coarse, SPEC.imu)
    assert not health.faults and health.unjudged == ("accel x", "accel y", "accel z")
    stuck = apply_faults(base, [parse_fault("gyro-stuck@60:x:2")], SEED, SPEC.imu).imu
    coarse_stuck = ImuStream(t=imu.t, gyro_b=stuck.gyro_b, accel_b=coarse.accel_b)
    assert imu_health(coarse_stuck, SPEC.imu).counts() == {"gyro x stuck": 800}


def test_saturated_and_stuck_axes_are_found_with_their_spans(base):
    faulty = apply_faults(
        base,
        [parse_fault("accel-saturation@60:y:0.25"), parse_fault("gyro-stuck@70:z:1")],
        SEED,
        SPEC.imu,
    )
    health = imu_health(faulty.imu, SPEC.imu)
    assert health.counts() == {"accel y saturated": 100, "gyro z stuck": 400}
    assert [f.spans[0] for f in health.faults] == [
        pytest.approx((60.0, 60.2475)),
        pytest.approx((70.0, 70.9975)),
    ]
    repaired, shocks = health.repaired(faulty.imu)
    rows = (base.imu.t >= 60.0) & (base.imu.t < 60.25)
    # the replacement lies near the true reading (the flight's specific force is smooth)
    assert np.max(np.abs(repaired.accel_b[rows, 1] - base.imu.accel_b[rows, 1])) < 0.5
    assert shocks.t.size == 500 and np.all(shocks.var_velocity[:100] > 0)


# --- the replay under faults --------------------------------------------------------------


def test_a_100_m_gnss_spike_moves_the_loose_filter_by_under_a_metre(base, folder, clean):
    faults, faulty = _run(base, folder, "gnss-spike@60:100")
    e = effect(clean, faulty, faults, "loose")
    assert e.horizontal_growth_m < 1.0 and e.height_growth_m < 1.0, e
    assert sum(e.rejected.values()) + sum(e.dropped.values()) >= 1, e  # and it is said where
    sep = effect(clean, faulty, faults, "separate")
    assert sep.scheme.startswith("separate") and sep.verdict != "unjudged"


def test_a_50_m_spike_the_reader_keeps_is_rejected_by_the_gate(base, folder, clean):
    faults, faulty = _run(base, folder, "gnss-spike@60:50")
    e = effect(clean, faulty, faults, "loose")
    assert e.horizontal_growth_m < 1.0 and e.height_growth_m < 1.0, e
    assert e.rejected.get("gnss_position", 0) >= 1 and not e.dropped, e


def test_a_persistent_100_m_step_is_taken_back_by_the_reset_in_its_stated_time(base, folder, clean):
    faults, faulty = _run(base, folder, "gnss-step@60:100")
    e = effect(clean, faulty, faults, "loose")
    stated = LooseOptions().glitch_reset_s + 0.5  # the reset timer, then the next epochs
    assert e.resets >= 1 and e.follows_step_after_s is not None, e
    assert e.follows_step_after_s <= stated, e


def test_an_imu_gap_is_bridged_within_the_filters_own_3_sigma(base, folder, clean):
    """Half a second without IMU samples: one stretch (not split), no NaN, the covariance
    propagated over the gap (the tilt's sigma grows across it), and the errors through
    and after it inside 3 sigma."""
    _, faulty = _run(base, folder, "imu-dropout@60::0.5")
    assert "IMU segments" not in str(faulty.result.notes)  # bridged, not split
    res = scheme_result(faulty.result, "loose")
    sol = res.solution
    assert np.isfinite(sol.nav.lat).all() and np.isfinite(sol.sigma_position_n).all()
    t = sol.nav.t
    last, first = np.searchsorted(t, 60.0) - 1, np.searchsorted(t, 60.5)
    assert t[first] - t[last] > 0.4  # the gap is in the solution
    # tilt grows over the gap (the heading's is held by the magnetometer's updates)
    assert np.all(res.sigma_attitude_n[first, :2] > res.sigma_attitude_n[last, :2])
    near = (t >= 59.0) & (t <= 70.0)
    e, sigma = res.errors.position_n[near], sol.sigma_position_n[near]
    assert np.all(np.abs(e) <= 3.0 * sigma), np.max(np.abs(e) / sigma)


@pytest.mark.parametrize("text", ["accel-saturation@60:z:0.5", "gyro-saturation@60:x:0.5"])
def test_a_saturated_axis_is_named_in_each_verdict_and_costs_little(base, folder, clean, text):
    faults, faulty = _run(base, folder, text)
    sensor, axis = text.split("-")[0], text.split(":")[1]
    assert f"{sensor} {axis} saturated in 200 samples" in faulty.result.notes["imu faults"]
    for scheme in ("loose", "separate"):
        e = effect(clean, faulty, faults, scheme)
        assert any(r.startswith(f"IMU {sensor} {axis} saturated") for r in e.reasons), e
        assert e.horizontal_growth_m < 1.0 and e.height_growth_m < 1.0, e


def test_a_stuck_axis_is_named_and_the_filter_holds(base, folder, clean):
    faults, faulty = _run(base, folder, "accel-stuck@60:z:2")
    e = effect(clean, faulty, faults, "loose")
    assert any(r.startswith("IMU accel z stuck in 800 samples") for r in e.reasons), e
    assert e.height_growth_m < 1.0 and e.verdict == "consistent", e


@pytest.mark.parametrize("text", ["imu-duplicate@60:10", "imu-reorder@60:10"])
def test_duplicated_and_reordered_samples_are_dropped_or_put_back(base, folder, clean, text):
    """A repeated sample is dropped and counted; swapped samples come back in time order (the
    MCAP is written, like a recorder's, in log-time order) or are dropped, never integrated
    out of order."""
    faults, faulty = _run(base, folder, text)
    e = effect(clean, faulty, faults, "loose")
    assert all(k.startswith("imu:") for k in e.dropped), e
    if text.startswith("imu-duplicate"):
        assert e.dropped == {"imu: duplicate time": 10}, e
    assert e.horizontal_growth_m < 0.1 and e.height_growth_m < 0.1, e


def test_every_figure_of_a_faulty_replay_is_finite(base, folder, clean):
    _, faulty = _run(base, folder, "gnss-multipath@60:15:10")
    for key, res in faulty.result.schemes.items():
        for q, v in res.accuracy.as_dict().items() if hasattr(res.accuracy, "as_dict") else []:
            assert v is None or math.isfinite(v), (key, q)
        assert np.isfinite(res.solution.nav.lat).all(), key


def test_a_step_beyond_a_flight_controllers_receiver_noise_is_followed_in_time(folder):
    """On the mems spec (GNSS 0.5 m + 2 m Gauss-Markov) a 20 m step is beyond the gate: the
    filter rejects it, resets to the receiver after glitch_reset_s, and follows it."""
    spec = load_spec("mems")
    base = flight(SEED, 100.0, spec="mems")
    clean = replay_as_user(base, folder, "mems_clean")
    faults = [parse_fault("gnss-step@60:20")]
    faulty = replay_as_user(apply_faults(base, faults, SEED, spec.imu), folder, "mems_step")
    e = effect(clean, faulty, faults, "loose")
    assert e.resets >= 1 and e.rejected.get("gnss_position", 0) >= 1, e
    assert e.follows_step_after_s is not None, e
    assert e.follows_step_after_s <= LooseOptions().glitch_reset_s + 0.5, e


def test_a_clock_stepping_back_in_a_tlog_is_counted_not_miscounted(base, tmp_path):
    """Every stream's repeated stamps are dropped and counted, each count positive (the
    sensor-error vectors once counted their rows against a name of the wrong type: -5900)."""
    from replay.formats.tlog import write_tlog
    from replay.logs import read_log

    path = tmp_path / "jump.tlog"
    write_tlog(path, apply_faults(base, [parse_fault("clock-jump@60:-2")], SEED, SPEC.imu))
    skipped = read_log(path).metadata["skipped"]
    assert skipped["imu"] == {"duplicate time": 800}
    assert all(n > 0 for reasons in skipped.values() for n in reasons.values()), skipped
    assert skipped["sensor_errors"]["ACC_BIAS repeating a stamp"] == 100
