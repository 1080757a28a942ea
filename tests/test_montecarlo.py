"""The Monte Carlo campaigns: each run is the one ``insreplay`` makes of the same flight."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest

from replay.cli import main as insreplay
from replay.pipeline import ReplayConfig, replay_log
from replay.separate import SeparateOptions
from replay.specs import load_spec
from synth.cli import main as inssynth
from synth.montecarlo import (
    main,
    paper_flight,
    run_separate_configs,
    separate_configs,
    separate_replay_config,
)

SPEC = load_spec("vn100")


def _cli_separate(path: Path, options: SeparateOptions) -> dict:
    """``insreplay PATH --scheme separate ...`` for ``options``: its JSON entry of the scheme."""
    argv = [str(path), "--scheme", "separate", "--json", "--height", options.height_source]
    argv += ["--restart-hz", f"{options.restart_hz:g}"]
    argv += ["--receiver-kf"] if options.receiver_kf else []
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert insreplay(argv) == 0
    return json.loads(out.getvalue())["schemes"]["separate"]


@pytest.mark.parametrize(("seed", "experiment"), [(3, 1), (5, 2)])
def test_separate_runs_give_the_commands_figures(seed, experiment, tmp_path):
    """For each of Table 1's configurations, the Monte Carlo's per-run RMS, sample count and
    position NEES are what ``insreplay --scheme separate`` reports on the flight that
    ``inssynth --experiment E --seed S`` writes (an MCAP, read back: 1e-9 relative)."""
    path = tmp_path / f"paper_exp{experiment}_seed{seed}.mcap"
    argv = ["-o", str(path), "--experiment", str(experiment), "--seed", str(seed), "-q"]
    assert inssynth(argv) == 0
    configs = separate_configs()
    runs = run_separate_configs(seed, experiment, configs, SPEC)
    assert len(runs) == len(configs) == 8
    for options, run in zip(configs, runs, strict=True):
        cli = _cli_separate(path, options)
        assert run.scheme == cli["label"] == options.label()
        assert (run.seed, run.experiment) == (seed, experiment)
        for q, rms in cli["rms"].items():
            assert run.counts[q] == cli["samples"], q
            assert math.sqrt(run.sq_sums[q] / run.counts[q]) == pytest.approx(rms, rel=1e-9), q
        nees = cli["consistency"]["position_nees"]
        assert run.nees_sum / run.n_normalised == pytest.approx(nees, rel=1e-9)
        within = [c / run.n_normalised for c in run.in3]
        assert within == pytest.approx(cli["consistency"]["position_within_3sigma"], rel=1e-9)


def test_baro_in_outages_goes_through_the_replay_and_other_options_are_refused():
    flight = paper_flight(2, 2, SPEC)
    on = SeparateOptions(baro_during_outage=True)
    config = separate_replay_config(flight, on, SPEC)
    assert config.baro_during_outage and config.schemes == ("separate",)
    scheme = replay_log(flight, config).schemes["separate"]
    assert scheme.name == on.label() == "separate/baro/10Hz/baro-in-outages"
    # the CLI's defaults for the log, with these four options, and nothing else
    default = ReplayConfig.for_log(flight, schemes=("separate",))
    assert separate_replay_config(flight, SeparateOptions(), SPEC) == default
    with pytest.raises(ValueError, match="only the height source"):
        separate_replay_config(flight, SeparateOptions(imu_lowpass_hz=20.0), SPEC)


def test_the_header_says_how_the_start_is_made(capsys):
    assert main(["separate", "--seeds", "1"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "initial state exact" not in header
    for words in (
        "as insreplay makes it",
        "start at the first fix",
        "attitude truth + N(0, 0.1 deg tilt, 1 deg heading)",
        "start_from_truth",
        "the replay's baro datum",
        "10 Hz judging grid",
    ):
        assert words in header, words
