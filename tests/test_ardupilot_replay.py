"""Synthetic ArduPilot logs replayed against their exact truth: the DataFlash .bin and the same
flight as the telemetry an ArduPilot vehicle streams (integer units, GPS_RAW_INT repeating
each fix, no vertical GNSS velocity, SIMSTATE as truth: attitude and horizontal position)."""

from __future__ import annotations

import numpy as np
import pytest

from replay.formats.dataflash import read_dataflash
from replay.formats.dataflash_write import write_dataflash
from replay.formats.tlog import read_tlog, write_tlog_ardupilot
from replay.pipeline import ReplayConfig, replay_log
from replay.specs import load_spec
from synth.ardupilot import ArdupilotConfig, autopilot_view
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SEED = 3


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    flight = simulate(load_scenario("multirotor"), load_spec("mems"), SimulationConfig(seed=SEED))
    view = autopilot_view(flight, ArdupilotConfig(imu_rate_hz=50.0))
    folder = tmp_path_factory.mktemp("ardupilot")
    write_dataflash(folder / "f.bin", view)
    write_tlog_ardupilot(folder / "f.tlog", autopilot_view(flight), stream_rate_hz=50.0)
    return read_dataflash(folder / "f.bin"), read_tlog(folder / "f.tlog")


def _replay(log):
    return replay_log(log, ReplayConfig.for_log(log, spec="mems"))


def test_the_streamed_tlog_aids_as_the_bin_does(logs):
    """Every fix of the streamed GPS_RAW_INT aids (one sample per fix time, no vertical
    velocity), and the loose figures against truth are those of the .bin. Achieved (seed 3):
    horizontal 2.38 m (tlog) against 2.39 m (.bin), attitude 0.44 and 0.62 deg."""
    bin_log, tlog = logs
    assert np.isnan(tlog.gnss.velocity_n[:, 2]).all()
    assert "repeat a fix" in tlog.metadata["gnss_repeats"]
    b, t = _replay(bin_log), _replay(tlog)
    n_fix = int((tlog.gnss.t > t.start_t).sum())
    pos = t.schemes["loose"].diagnostics.innovations["gnss_position"]
    assert pos.accepted.sum() >= 0.95 * n_fix
    rb, rt = b.schemes["loose"].accuracy.rms, t.schemes["loose"].accuracy.rms
    assert rt["horizontal_m"] <= 1.5 * rb["horizontal_m"]
    assert rt["attitude_deg"] <= 1.5 and rb["attitude_deg"] <= 1.5
    # SIMSTATE has no height and no velocity: nothing to judge there, and the table says so
    assert np.isnan(rt["height_m"]) and np.isnan(rt["velocity_mps"])
    assert t.notes["reference"] == "the truth has no height or velocity: not compared"
    assert b.reference.kind == t.reference.kind == "truth"
