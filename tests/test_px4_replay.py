"""PX4 logs judged (issue 13): the SITL box against its ground truth beside EKF2's own error,
the nominal real flight against EKF2, the failing one with its EKF2 flagged (in
test_reference_check). Read in place from ../shared/realdata; skipped without it."""

from __future__ import annotations

import numpy as np
import pytest

from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log


@pytest.fixture(scope="module")
def iris(realdata):
    import dataclasses

    log = read_log(realdata / "px4_sitl_iris_box.ulg")
    config = dataclasses.replace(ReplayConfig.for_log(log), smooth=True)
    return log, replay_log(log, config)


MARGINS = {"horizontal_m": 0.05, "height_m": 0.1, "velocity_mps": 0.05, "attitude_deg": 0.5}


def test_the_sitl_box_against_its_truth_beside_ekf2(iris):
    """PX4 1.9 SITL, a 12 x 10 m box: started from the truth at the first fix it covers,
    judged against the ground truth, with EKF2's own error at its own samples over the same
    span (the table's autopilot row), within max(2x, EKF2's + the real-log margins) in every
    channel. Its magnetometer reads -42 uT along gravity where the Earth has +43 (left out,
    said); EKF2 fused it, and its attitude is 1.9 deg off the truth where the loose filter's
    is under 1 deg. The logger keeps 4 ms averages of ~5 ms intervals (80 % of the time): the
    touchdown's impulse, seen for 4/5 of its interval, is taken as uncertain for the rest.

    Achieved: loose 0.119 m, 0.066 m, 0.143 m/s, 0.75 deg; EKF2 0.116 m, 0.148 m, 0.132 m/s,
    1.93 deg (without the coverage rule the velocity was 0.185 m/s, over its 0.182)."""
    _, result = iris
    assert result.init.method == "truth" and result.reference.kind == "truth"
    assert "does not read the Earth's field" in result.notes["magnetometer"]
    assert "cover 80 %" in result.notes["imu coverage"]
    loose, ekf2 = result.schemes["loose"].accuracy.rms, result.schemes["autopilot"].accuracy.rms
    assert result.schemes["autopilot"].accuracy.samples > 300
    for key, d in MARGINS.items():
        assert loose[key] <= max(2 * ekf2[key], ekf2[key] + d), key
    assert loose["attitude_deg"] < 1.0 < ekf2["attitude_deg"]


def test_the_sitl_box_smoother(iris):
    """The smoother: better than the filter in horizontal position, velocity and attitude;
    its height wanders within its own sigma (0.27 m against the filter's 0.07: the spec's
    1 m Gauss-Markov baro against SITL's exact one, which a 0.1 m baro spec removes)."""
    _, result = iris
    loose, smo = result.schemes["loose"], result.schemes["loose_smoothed"]
    for key in ("horizontal_m", "velocity_mps", "attitude_deg"):
        assert smo.accuracy.rms[key] < loose.accuracy.rms[key], key
    down = np.abs(smo.errors.position_n[smo.judged, 2])
    sigma = smo.solution.sigma_position_n[smo.judged, 2]
    assert np.mean(down < 3 * sigma) > 0.99


@pytest.fixture(scope="module")
def sixc(realdata):
    log = read_log(realdata / "px4_real_quad_pixhawk6c.ulg")
    return log, replay_log(log, ReplayConfig.for_log(log, schemes=("loose",)))


def test_the_nominal_real_flight_against_ekf2(sixc):
    """px4_real_quad_pixhawk6c (PX4 1.14, GPS at 2 Hz): against EKF2, within 1 m horizontal
    and 3 deg attitude. Its compass reads 65.5 uT where the model has 49 (left out, said);
    EKF2's heading leaves the gyros in its first 20 s (not compared there)."""
    _, result = sixc
    assert result.reference.kind == "autopilot"
    assert "65.5 uT" in result.notes["magnetometer"]
    rms = result.schemes["loose"].accuracy.rms
    assert rms["horizontal_m"] < 1.0 and rms["attitude_deg"] < 3.0


def test_the_nominal_real_flight_reads_underconfident_for_its_receiver(sixc):
    """Why the 6C's verdict is underconfident and not the issue's consistent: its 2 Hz
    receiver's fixes move far less from fix to fix than the mems spec's GNSS (0.5 m white and a
    2 m Gauss-Markov of 20 s: 2.06 m a fix) says. The position innovations are 0.13 / 0.18 m
    RMS, under a tenth of the gate's sqrt(R); the baro's, whose spec fits, are at their sigma.
    A consistent verdict would need a spec fitted to this receiver, which the issue forbids."""
    _, result = sixc
    loose = result.schemes["loose"]
    assert loose.verdict.value == "underconfident"
    assert any("gnss_position" in r for r in loose.verdict.reasons)
    ratio = {}
    for kind in ("gnss_position", "baro"):
        inn = loose.diagnostics.innovations[kind]
        ok = np.isfinite(inn.nis)
        y = inn.innovation.reshape(inn.t.size, -1)[ok]
        r_gate = inn.r_gate.reshape(inn.t.size, -1)[ok][:, : y.shape[1]]
        ratio[kind] = np.sqrt(np.mean(y**2, axis=0) / np.mean(r_gate, axis=0))
    assert np.all(ratio["gnss_position"] < 0.1), ratio
    assert np.all((ratio["baro"] > 0.7) & (ratio["baro"] < 1.4)), ratio
