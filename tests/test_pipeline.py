"""The replay pipeline's choices: reference, spans, GNSS gaps, height datums, fallbacks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from replay import atmosphere, heights
from replay.flightlog import BaroStream
from replay.pipeline import (
    ReplayConfig,
    ReplayError,
    choose_reference,
    gnss_gaps,
    imu_segments,
    replay_log,
    replay_span,
)
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SPEC = load_spec("vn100")


@pytest.fixture(scope="module")
def flight():
    return simulate(
        load_scenario("paper"),
        SPEC,
        SimulationConfig(seed=21, duration_s=60.0, outages=((20.0, 30.0),)),
    )


def test_between_cuts_every_stream(flight):
    cut = flight.between(10.0, 20.0)
    for name, stream in cut.streams().items():
        assert stream.t.min() >= 10.0 and stream.t.max() <= 20.0, name
    assert cut.imu.gyro_b.shape == (cut.imu.t.size, 3)
    assert cut.gnss.fix.size == cut.gnss.t.size
    assert cut.metadata == flight.metadata


def test_gnss_gaps_are_the_outages(flight):
    gaps = gnss_gaps(flight)
    assert len(gaps) == 1
    a, b = gaps[0]
    assert a == pytest.approx(19.9, abs=0.11) and b == pytest.approx(30.0, abs=0.11)


def _without_imu(flight, t0, t1):
    """The flight with no IMU samples in (t0, t1)."""
    keep = (flight.imu.t < t0) | (flight.imu.t > t1)
    imu = dataclasses.replace(
        flight.imu,
        t=flight.imu.t[keep],
        gyro_b=flight.imu.gyro_b[keep],
        accel_b=flight.imu.accel_b[keep],
    )
    return dataclasses.replace(flight, imu=imu)


def test_an_imu_gap_splits_the_replay(flight):
    gapped = _without_imu(flight, 15.0, 18.0)
    segments = imu_segments(gapped)
    assert len(segments) == 2 and segments[0][1] < 15.0 and segments[1][0] > 18.0
    t0, t1, note = replay_span(gapped)
    assert t0 > 18.0 and t1 == pytest.approx(60.0) and "IMU data stops" in note
    # both stretches are replayed, each from a start of its own, and judged end to end
    result = replay_log(gapped, ReplayConfig.for_log(gapped, schemes=("loose", "separate")))
    assert result.notes["segments"].startswith("2 IMU segments")
    for key in ("loose", "separate"):
        s = result.schemes[key]
        t = s.solution.nav.t
        assert t[0] < 1.0 and t[-1] > 59.0 and not np.any((t > 15.0) & (t < 18.0))
    # achieved (seed 21, vn100): height 0.48 m loose, 1.67 m separate (0.28 and 1.61 without
    # the gap: the second start is 2 s before a 10 s outage)
    assert result.schemes["loose"].accuracy.rms["height_m"] < 1.0
    assert result.schemes["separate"].accuracy.rms["height_m"] < 3.0
    assert replay_span(flight)[2] == ""  # no gap, nothing said


def test_a_short_imu_gap_is_bridged_with_the_covariance_growing(flight):
    """0.5 s without IMU samples: one segment, propagated through, its sigma grown."""
    gapped = _without_imu(flight, 40.0, 40.5)
    assert len(imu_segments(gapped)) == 1
    result = replay_log(gapped, ReplayConfig.for_log(gapped, schemes=("loose",)))
    assert "segments" not in result.notes
    d = result.schemes["loose"].diagnostics
    before = d.sigma[np.searchsorted(d.t, 40.0) - 1, 3]  # north velocity sigma
    during = d.sigma[np.searchsorted(d.t, 40.45), 3]
    assert during > before
    assert result.schemes["loose"].accuracy.rms["horizontal_m"] < 5.0


def test_reference_order(flight):
    assert choose_reference(flight).kind == "truth"
    ref = flight.truth
    as_autopilot = dataclasses.replace(flight, truth=None, sensor_errors=None, reference=ref)
    assert choose_reference(as_autopilot).kind == "autopilot"
    bare = dataclasses.replace(flight, truth=None, sensor_errors=None)
    r = choose_reference(bare)
    assert r.kind == "gnss" and np.isnan(r.nav.quat_nb).all()


def test_relative_baro_altitudes_are_put_on_the_gnss_datum(flight):
    """A baro zeroed at arming (as ArduPilot's BARO.Alt) is offset by its median difference to
    the GNSS heights; ISA altitudes with a stated undulation take the undulation."""
    isa = atmosphere.altitude_from_pressure(flight.baro.pressure_pa)
    und = heights.gnss_undulation(flight)
    assert und == pytest.approx(17.0)
    offset, _ = heights.baro_offset(flight, isa, "isa_msl", und, flight.gnss.height_m, "ellipsoid")
    assert offset == und
    relative = BaroStream(t=flight.baro.t, altitude_m=isa - isa[0], altitude_datum="arming")
    log = dataclasses.replace(flight, baro=relative)
    offset, note = heights.baro_offset(
        log, relative.altitude_m, "arming", und, flight.gnss.height_m, "ellipsoid"
    )
    # the true offset is the first ISA altitude + undulation; 10 s of GNSS fixes with their
    # 10 m Gauss-Markov height error (tau = 1 s) pin it to a few metres
    assert abs(offset - (isa[0] + und)) < 8.0 and "median offset to GNSS" in note


def test_no_baro_no_fix_and_a_missing_reference_are_clear_errors(flight):
    no_baro = dataclasses.replace(flight, baro=None)
    with pytest.raises(ReplayError, match="no barometer"):
        replay_log(no_baro, ReplayConfig(height_source="baro"))
    gnss_height = replay_log(no_baro, ReplayConfig(height_source="gnss", schemes=("loose",)))
    assert gnss_height.schemes["loose"].name == "loose/gnss"
    no_fix = dataclasses.replace(
        flight, gnss=dataclasses.replace(flight.gnss, fix=np.zeros_like(flight.gnss.fix))
    )
    with pytest.raises(ReplayError, match="GNSS fix"):
        replay_log(no_fix)
    bare = dataclasses.replace(flight, truth=None, sensor_errors=None)
    with pytest.raises(ReplayError, match="truth"):
        replay_log(bare, ReplayConfig(init="truth"))
    # asked for nothing in particular, it falls back to an alignment and says so
    result = replay_log(bare, ReplayConfig(schemes=("separate",)))
    assert result.init.method == "align" and result.reference.kind == "gnss"


def test_the_config_refuses_nonsense():
    with pytest.raises(ValueError):
        ReplayConfig(schemes=("kalman",))
    with pytest.raises(ValueError):
        ReplayConfig(height_source="lidar")
    with pytest.raises(ValueError):
        ReplayConfig(restart_hz=0.0)


def test_gnss_latency_is_taken_out(flight):
    """Fixes logged 0.2 s after they were valid (ArduPilot's GPS_DELAY): stated, the replay
    matches the undelayed log; ignored, it is worse."""
    late = dataclasses.replace(flight.gnss, t=flight.gnss.t + 0.2, latency_s=0.2)
    delayed = dataclasses.replace(flight, gnss=late)
    # the exact start isolates the latency: from the honest start the first fixes' own
    # noise dominates the horizontal RMS of so short a flight
    config = ReplayConfig(schemes=("loose",), init="exact")
    base = replay_log(flight, config).schemes["loose"].accuracy.rms
    stated = replay_log(delayed, config)
    assert "gnss latency" in stated.notes
    rms = stated.schemes["loose"].accuracy.rms
    assert rms["horizontal_m"] == pytest.approx(base["horizontal_m"], rel=0.05)
    ignored = replay_log(
        dataclasses.replace(delayed, gnss=dataclasses.replace(late, latency_s=None)), config
    ).schemes["loose"]
    assert ignored.accuracy.rms["horizontal_m"] > 1.3 * rms["horizontal_m"]


def test_full_rate_keeps_every_imu_sample_and_judges_on_the_same_grid(flight):
    """``full_rate`` keeps every scheme at the IMU rate (the loose filter's INS between its
    epochs too) and changes no figure: the table is judged on the same 10 Hz grid."""
    config = ReplayConfig.for_log(flight, init="exact")
    grid = replay_log(flight, config)
    full = replay_log(flight, dataclasses.replace(config, full_rate=True))
    imu_t = flight.imu.t
    for key in ("loose", "separate"):
        g, f = grid.schemes[key], full.schemes[key]
        n_full = f.solution.nav.t.size
        assert n_full > 30 * g.solution.nav.t.size  # 400 Hz against 10 Hz
        assert np.all(np.isin(f.solution.nav.t, imu_t))
        assert np.array_equal(f.solution.nav.t[f.judged], g.solution.nav.t)
        assert f.accuracy == g.accuracy
        for a in (f.solution.sigma_position_n, f.sigma_sensor_errors, f.sensor_errors):
            assert a is None or (a.shape[0] == n_full and np.all(np.isfinite(a)))
    loose = full.schemes["loose"]
    assert "full rate" in loose.solution.notes
    # between epochs the INS runs on: its velocity changes from sample to sample
    assert np.all(np.diff(loose.solution.nav.velocity_n[:400], axis=0).any(axis=1))


def test_against_gnss_the_schemes_are_judged_on_fixes_they_did_not_use(flight):
    """Without truth or an autopilot estimate the fixes are the reference: the last 1 s of
    every 10 s is held back from both schemes and they are judged there, coasting. The
    separate scheme, restarted on every fix, no longer looks as good as the receiver is
    smooth (the issue measured 0.04 m against the fixes it restarts on)."""
    from replay.pipeline import HOLD_BACK_PERIOD_S, HOLD_BACK_S, hold_back_fixes

    gnss_only = dataclasses.replace(flight, truth=None, reference=None)
    schemes_log, ref = hold_back_fixes(gnss_only)
    t0 = flight.gnss.t[flight.gnss.fix >= 3][0]
    phase = np.mod(ref.nav.t - t0, HOLD_BACK_PERIOD_S)
    assert ref.at_own_times and np.all(phase >= HOLD_BACK_PERIOD_S - HOLD_BACK_S - 1e-9)
    held = np.isin(flight.gnss.t, ref.nav.t)
    assert np.all(schemes_log.gnss.fix[held] == 0) and np.all(schemes_log.gnss.fix[~held] >= 0)
    result = replay_log(gnss_only, ReplayConfig.for_log(gnss_only, init="align"))
    assert result.reference.kind == "gnss" and "held back" in result.reference.label
    loose = result.schemes["loose"]
    used = loose.diagnostics.innovations["gnss_position"].t
    held_t = result.reference.nav.t
    assert held_t.size >= 0.09 * np.count_nonzero(flight.gnss.fix >= 3)
    assert not np.isin(used, held_t).any()  # no held-back fix reached the filter
    for key in ("loose", "separate"):
        acc = result.schemes[key].accuracy
        assert acc.samples >= 0.9 * held_t.size
        assert acc.rms["horizontal_m"] > 0.1  # coasting 1 s, against a 2-10 m receiver
        assert np.isnan(acc.rms["attitude_deg"])


def test_fast_rotation_spans():
    """Samples turning more than 4 deg (at 50 Hz, above 200 deg/s) are found, widened by 0.5 s
    and merged; the largest rotation in one sample is reported. At 400 Hz the same rates are
    1 deg a sample: nothing is left out."""
    from replay.flightlog import ImuStream
    from replay.pipeline import FAST_MARGIN_S, fast_rotation

    t = np.arange(1, 501) * 0.02  # 50 Hz, 10 s
    gyro = np.zeros((t.size, 3))
    gyro[(t > 2.0) & (t < 2.5), 0] = np.radians(400.0)  # a roll at 400 deg/s: 8 deg a sample
    gyro[(t > 2.8) & (t < 3.0), 0] = np.radians(300.0)  # close enough to merge
    gyro[(t > 7.0) & (t < 7.1), 2] = np.radians(100.0)  # slow: not fast
    imu = ImuStream(t=t, gyro_b=gyro, accel_b=np.tile([0, 0, -9.8], (t.size, 1)))
    spans, per_sample = fast_rotation(imu)
    assert len(spans) == 1
    assert spans[0][0] == pytest.approx(2.02 - FAST_MARGIN_S) and spans[0][1] < 3.5
    assert per_sample == pytest.approx(8.0)
    assert fast_rotation(dataclasses.replace(imu, gyro_b=np.zeros_like(gyro))) is None
    t_fast = np.arange(1, 4001) * 0.0025
    gyro_fast = np.zeros((t_fast.size, 3))
    gyro_fast[(t_fast > 2.0) & (t_fast < 2.5), 0] = np.radians(400.0)
    accel = np.tile([0, 0, -9.8], (t_fast.size, 1))
    assert fast_rotation(ImuStream(t=t_fast, gyro_b=gyro_fast, accel_b=accel)) is None


def test_the_schemes_side_by_side_give_what_they_give_one_after_the_other(flight):
    """``parallel``: the separate scheme in a second thread beside the loose filter (where two
    CPUs are free) gives the same arrays, bit for bit, as the two run in turn."""
    config = ReplayConfig(spec=load_spec("vn100"), smooth=True)
    together = replay_log(flight, config)
    in_turn = replay_log(flight, dataclasses.replace(config, parallel=False))
    assert list(together.schemes) == list(in_turn.schemes)
    for key, a in together.schemes.items():
        b = in_turn.schemes[key]
        for name in ("t", "lat", "lon", "height_m", "velocity_n", "quat_nb"):
            np.testing.assert_array_equal(
                getattr(a.solution.nav, name), getattr(b.solution.nav, name)
            )
        np.testing.assert_array_equal(a.solution.sigma_position_n, b.solution.sigma_position_n)
        assert a.accuracy == b.accuracy and a.verdict == b.verdict


@pytest.mark.parametrize("cpus", [1, 2])
def test_the_smoother_runs_beside_the_judging_of_the_filter(flight, monkeypatch, cpus):
    """With two CPUs free the smoother runs in a second thread while this one judges the
    filter (its kernels release the GIL); with one, here, after it."""
    import threading

    import replay.cluster
    import replay.pipeline
    import replay.smoother

    monkeypatch.setattr(replay.cluster, "free_cpus", lambda: cpus)
    order: list[str] = []
    smooth, judged = replay.smoother.smooth, replay.pipeline._judged

    def spy_smooth(result, *args):
        order.append(f"smooth in {threading.current_thread().name}")
        return smooth(result, *args)

    def spy_judged(key, *args, **kwargs):
        if threading.current_thread() is threading.main_thread():
            order.append(f"judged {key}")
        return judged(key, *args, **kwargs)

    monkeypatch.setattr(replay.smoother, "smooth", spy_smooth)
    monkeypatch.setattr(replay.pipeline, "_judged", spy_judged)
    config = ReplayConfig(spec=load_spec("vn100"), smooth=True, schemes=("loose",))
    result = replay_log(flight, config)
    assert "loose_smoothed" in result.schemes
    (where,) = [o for o in order if o.startswith("smooth")]
    if cpus == 2:
        assert where.startswith("smooth in smoother")
    else:
        assert where == "smooth in MainThread"
        # one thread: the filter is judged before the smoother runs, the smoother's after
        smoothed_judged = order.index("judged loose_smoothed")
        assert order.index("judged loose") < order.index(where) < smoothed_judged


@pytest.mark.parametrize("cpus", [1, 2])
def test_beside_runs_once_in_the_second_thread_after_the_separate_scheme(flight, monkeypatch, cpus):
    """``beside`` (the CLI's imports of the writers): with two CPUs free, once, in the second
    thread, after the separate scheme there; with one, not at all. The results do not change."""
    import threading

    import replay.cluster
    import replay.pipeline

    monkeypatch.setattr(replay.cluster, "free_cpus", lambda: cpus)
    order: list[str] = []
    separate = replay.pipeline.run_separate

    def spy_separate(*args, **kwargs):
        out = separate(*args, **kwargs)
        order.append("separate")
        return out

    def beside():
        order.append(f"beside in {threading.current_thread().name}")
        if threading.current_thread() is threading.main_thread():
            raise AssertionError("beside ran in the main thread")
        raise RuntimeError("what beside raises is ignored")

    monkeypatch.setattr(replay.pipeline, "run_separate", spy_separate)
    config = ReplayConfig(spec=load_spec("vn100"))
    with_beside = replay_log(flight, config, beside=beside)
    if cpus == 1:
        assert order == ["separate"]
    else:
        assert len(order) == 2 and order[0] == "separate"
        assert order[1].startswith("beside in separate")
    plain = replay_log(flight, config)
    for key, a in with_beside.schemes.items():
        assert a.accuracy == plain.schemes[key].accuracy
    order.clear()  # the loose filter alone: beside still runs beside it
    replay_log(flight, dataclasses.replace(config, schemes=("loose",)), beside=beside)
    assert len(order) == (cpus == 2)
