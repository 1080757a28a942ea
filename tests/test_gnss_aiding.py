"""GNSS as the receiver gives it: per-component velocity, the receiver's accuracy, lever arms
from the log's parameters, and a warning when a scheme uses few fixes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from replay.flightlog import GnssStream
from replay.gnss_noise import gnss_noise
from replay.metrics import consistency
from replay.pipeline import ReplayConfig, replay_log
from replay.specs import GaussMarkovSpec, load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

MEMS = load_spec("mems")


def _gnss_with_accuracy(h_acc):
    """A GnssStream of len(h_acc) fixes reporting these horizontal and vertical accuracies."""
    n = len(h_acc)
    return GnssStream(
        t=np.arange(n) * 0.1,
        lat=np.full(n, 1.0),
        lon=np.full(n, 0.5),
        height_m=np.full(n, 100.0),
        velocity_n=np.zeros((n, 3)),
        fix=np.full(n, 3, np.int8),
        h_acc_m=np.asarray(h_acc, float),
        v_acc_m=np.asarray(h_acc, float),
        speed_acc_mps=np.full(n, np.nan),
    )


def test_the_accuracy_rule_and_the_white_and_markov_split():
    """max: the larger of the receiver's and the spec's sigma; log: the receiver's where known;
    spec: the spec's. Up to the spec's total both parts scale; above it the excess is white
    (the gate's R is the whole variance, the update's inflates only the Gauss-Markov part)."""
    spec = MEMS.gnss
    total = spec.position_sigma_m  # 2.06 m: 0.5 m white, 2 m Gauss-Markov
    acc = [np.nan, 0.0, 0.3, 5.0]
    g = _gnss_with_accuracy(acc)
    infl = 400.0
    gm2 = spec.position_gm.sigma**2
    for mode, expected in (
        ("spec", [total] * 4),
        ("max", [total, total, total, 5.0]),
        ("log", [total, total, 0.3, 5.0]),
    ):
        noise = gnss_noise(g, spec, mode, infl, 1.0)
        np.testing.assert_allclose(noise.sigma[:, 0], expected)
        np.testing.assert_allclose(noise.r_gate[:, :3], np.square(noise.sigma[:, :3]))
        assert not noise.from_log[:2].any()  # NaN and 0 are "unknown"
    noise = gnss_noise(g, spec, "max", infl, 1.0)
    # 5 m: the Gauss-Markov part stays the spec's, the rest is white (not inflated)
    np.testing.assert_allclose(noise.r_update[3, 0], (25.0 - gm2) + gm2 * infl)
    np.testing.assert_allclose(noise.r_update[0, 0], spec.position_sv_sigma_m**2 + gm2 * infl)
    # 0.3 m believed (log mode): both parts scaled by (0.3 / 2.06)^2
    noise = gnss_noise(g, spec, "log", infl, 1.0)
    k2 = (0.3 / total) ** 2
    np.testing.assert_allclose(
        noise.r_update[2, 0], k2 * (spec.position_sv_sigma_m**2 + gm2 * infl)
    )
    assert noise.from_log[2:, 0].all()
    with pytest.raises(ValueError, match="spec, log, max"):
        gnss_noise(g, spec, "median")


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("paper"), MEMS, SimulationConfig(seed=4, duration_s=90.0))


def _without_vertical_velocity(flight):
    vel = flight.gnss.velocity_n.copy()
    vel[:, 2] = np.nan  # as GPS_RAW_INT: speed and course, no vertical velocity
    return dataclasses.replace(flight, gnss=dataclasses.replace(flight.gnss, velocity_n=vel))


def test_fixes_without_vertical_velocity_still_aid_both_schemes(flight):
    """A receiver that gives no vertical velocity: every fix still aids (position, horizontal
    velocity), and the figures stay those of the full fix."""
    config = ReplayConfig.for_log(flight)
    full = replay_log(flight, config)
    cut = replay_log(_without_vertical_velocity(flight), config)
    n_fix = int((flight.gnss.t > cut.start_t).sum())
    loose = cut.schemes["loose"]
    pos = loose.diagnostics.innovations["gnss_position"]
    vel = loose.diagnostics.innovations["gnss_velocity"]
    assert pos.t.size == n_fix and pos.accepted.mean() >= 0.95
    assert vel.t.size == n_fix and np.isnan(vel.innovation[:, 2]).all()
    assert np.isfinite(vel.innovation[:, :2]).all()
    fresh = int(cut.schemes["separate"].solution.notes["restarts"].split()[0])
    assert fresh >= 0.95 * n_fix
    for key in ("loose", "separate"):
        a, b = full.schemes[key].accuracy.rms, cut.schemes[key].accuracy.rms
        assert b["horizontal_m"] < 1.5 * a["horizontal_m"], key
        assert b["height_m"] < 1.5 * a["height_m"] + 0.1, key
    assert not any(k.startswith("GNSS use") for k in cut.notes)


def test_receiver_sigmas_of_5_m_are_believed(flight):
    """Fixes with 5 m of white error, which the log's accuracy says, replayed with a spec that
    believes 2 m: with the receiver's sigma (max) the filter is consistent and gates out
    almost nothing; with the spec's alone it refuses most fixes and says so."""
    white = dataclasses.replace(
        MEMS.gnss, position_sv_sigma_m=5.0, position_gm=GaussMarkovSpec(0.0, 20.0)
    )
    data = simulate(
        load_scenario("paper"),
        dataclasses.replace(MEMS, gnss=white),
        SimulationConfig(seed=5, duration_s=150.0),
    )
    assert np.nanmedian(data.gnss.h_acc_m) == pytest.approx(5.0)
    config = ReplayConfig.for_log(data, spec=MEMS, schemes=("loose",))
    result = replay_log(data, config).schemes["loose"]
    pos = result.diagnostics.innovations["gnss_position"]
    c = consistency(
        result.errors.position_n[result.judged], result.solution.sigma_position_n[result.judged]
    )
    # achieved (seed 5): NEES 1.76, 0 of 1499 fixes gated out (the start takes the first
    # fix's 5 m too; with the spec's 2.06 m there it was 4.97, and 18.6 with GNSS height)
    assert 1.0 <= c.nees <= 5.0
    assert (~pos.accepted).mean() < 0.01
    gnss_height = replay_log(data, dataclasses.replace(config, height_source="gnss"))
    g = gnss_height.schemes["loose"]
    c = consistency(g.errors.position_n[g.judged], g.solution.sigma_position_n[g.judged])
    assert 1.0 <= c.nees <= 5.0  # achieved 2.93
    assert (~g.diagnostics.innovations["gnss_position"].accepted).mean() < 0.01
    assert "the receiver's set it at 100 %" in result.solution.notes["GNSS accuracy"]
    # the separate scheme restarts on fixes it takes to be 5 m good, not the spec's 2.06 m
    sep = replay_log(data, dataclasses.replace(config, schemes=("separate",)))
    sigma_n = sep.schemes["separate"].solution.sigma_position_n[:, 0]
    assert np.median(sigma_n) == pytest.approx(5.0, rel=0.05)
    spec_only = dataclasses.replace(config, gnss_accuracy="spec", height_source="gnss")
    with pytest.warns(UserWarning, match=r"loose/gnss used \d+ of \d+ fixes: the gate refused"):
        refused = replay_log(data, spec_only).schemes["loose"]
    assert (~refused.diagnostics.innovations["gnss_position"].accepted).mean() > 0.5


def test_the_lever_arm_comes_from_the_log_parameters(flight):
    params = {"GPS_POS1_X": 0.30, "GPS_POS1_Y": -0.05, "GPS_POS1_Z": -0.10, "INS_POS1_X": 0.02}
    log = dataclasses.replace(flight, metadata=dict(flight.metadata, params=params))
    config = ReplayConfig.for_log(log)
    assert config.lever_arm_b == pytest.approx((0.28, -0.05, -0.10))
    assert "GPS_POS1_* - INS_POS1_*" in config.lever_arm_source
    assert ReplayConfig.for_log(log, lever_arm_b=(0.0, 0.0, 0.0)).lever_arm_b == (0.0, 0.0, 0.0)
    assert ReplayConfig.for_log(flight).lever_arm_b == (0.0, 0.0, 0.0)
    result = replay_log(log, dataclasses.replace(config, schemes=("loose",)))
    assert "GPS_POS1_*" in result.notes["lever arm"]
    assert math.isfinite(result.schemes["loose"].accuracy.rms["horizontal_m"])
    px4 = {"EKF2_GPS_POS_X": 0.15, "EKF2_GPS_POS_Z": -0.2, "EKF2_IMU_POS_X": 0.05}
    px4_log = dataclasses.replace(flight, metadata=dict(flight.metadata, params=px4))
    config = ReplayConfig.for_log(px4_log)
    assert config.lever_arm_b == pytest.approx((0.10, 0.0, -0.2))
    assert "EKF2_GPS_POS_* - EKF2_IMU_POS_*" in config.lever_arm_source


def test_a_receiver_slower_than_the_spec_is_named(flight):
    """1 Hz fixes with a 5 Hz spec and 10 Hz restarts: most restart epochs find no fix fresh
    enough; the separate scheme says so, in its notes and as a warning."""
    g = flight.gnss
    keep = np.arange(0, g.t.size, 5)  # 5 Hz -> 1 Hz
    fields = ("t", "lat", "lon", "height_m", "velocity_n", "fix", "h_acc_m", "v_acc_m")
    slow = dataclasses.replace(g, **{k: getattr(g, k)[keep] for k in (*fields, "speed_acc_mps")})
    log = dataclasses.replace(flight, gnss=slow)
    with pytest.warns(UserWarning, match=r"restarted on \d+ of \d+ restart epochs.*5 Hz"):
        result = replay_log(log, ReplayConfig.for_log(log, schemes=("separate",)))
    assert "GNSS use (separate)" in result.notes
