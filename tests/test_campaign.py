"""Campaigns: each task is the command's run, the results are the same on any cluster, the
outputs hold what they say."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from replay.cli import main as insreplay
from replay.cluster import run_tasks
from replay.specs import SpecError, load_spec, spec_from_toml, spec_with
from synth.campaign import (
    PAPER_HEIGHT_RMS,
    TaskResult,
    paper_campaign,
    run_task,
    simulate_task,
    table1_configurations,
)
from synth.campaign_cli import main as campaign_main
from synth.campaign_cli import parse_sweep
from synth.campaign_report import nees_band, why_not_the_paper
from synth.cli import main as inssynth
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

SPEC = load_spec("vn100")


@pytest.fixture(scope="module")
def campaign():
    return paper_campaign(SPEC)


def _same(a: TaskResult, b: TaskResult) -> None:
    """Every field of two task results equal, bit for bit (NaN where NaN)."""
    for f in dataclasses.fields(TaskResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), f.name
        else:
            assert x == y or (x != x and y != y), f.name


def test_the_configurations_are_table_1s():
    keys = [c.key for c in table1_configurations()]
    assert len(keys) == len(set(keys)) == 12
    assert set(PAPER_HEIGHT_RMS) <= set(keys)
    assert sum(k.startswith("separate/") for k in keys) == 8
    assert {k for k in keys if k.startswith("loose")} == {
        "loose/gnss",
        "loose/gnss/smoothed",
        "loose/baro",
        "loose/baro/smoothed",
    }


def test_the_shared_truth_gives_the_same_flight(campaign):
    """A task's flight, simulated with the truth computed once per process, is the flight
    ``simulate`` makes on its own, array for array."""
    alone = simulate(
        load_scenario("paper"), SPEC, SimulationConfig(7, EXPERIMENTS[2], experiment=2)
    )
    shared = simulate_task(campaign, 0, 7, 2)
    for stream in ("imu", "baro", "gnss", "mag", "truth", "sensor_errors"):
        x, y = getattr(alone, stream), getattr(shared, stream)
        for f in dataclasses.fields(x):
            u, v = getattr(x, f.name), getattr(y, f.name)
            if isinstance(u, np.ndarray):
                assert np.array_equal(u, v, equal_nan=True), (stream, f.name)
    assert alone.metadata == shared.metadata


def _cli(path: Path, argv: list[str]) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert insreplay([str(path), "--json", *argv]) == 0
    return json.loads(out.getvalue())["schemes"]


def test_a_task_gives_the_commands_figures(campaign, tmp_path):
    """Per configuration, the task's RMS, sample count and position NEES are what ``insreplay``
    reports on the flight ``inssynth --experiment 2 --seed 3`` writes (read back from MCAP)."""
    path = tmp_path / "f.mcap"
    assert inssynth(["-o", str(path), "--experiment", "2", "--seed", "3", "-q"]) == 0
    result = run_task(campaign, (0, 3, 2))
    cfgs = campaign.configurations
    checked = 0
    for cfg in cfgs:
        argv = ["--scheme", cfg.scheme, "--height", cfg.height_source]
        if cfg.scheme == "separate":
            argv += ["--restart-hz", f"{cfg.restart_hz:g}"] + (
                ["--receiver-kf"] if cfg.receiver_kf else []
            )
            if cfg.key not in ("separate/gnss/0.2Hz/kf", "separate/baro/10Hz"):
                continue  # two of the eight: each takes a replay
        elif not cfg.smoothed:
            continue  # the smoothed run's replay gives the filter's row too
        else:
            argv += ["--smooth"]
        schemes = _cli(path, argv)
        keys = (
            [cfg.key] if cfg.scheme == "separate" else [cfg.key, cfg.key.removesuffix("/smoothed")]
        )
        for key in keys:
            j = [c.key for c in cfgs].index(key)
            entry = next(s for s in schemes.values() if s["label"] == key)
            for q, (rms, n) in enumerate(zip(result.sq[j], result.counts[j], strict=True)):
                name = ("horizontal_m", "height_m", "velocity_mps", "attitude_deg")[q]
                assert n == entry["samples"], (key, name)
                assert math.sqrt(rms / n) == pytest.approx(entry["rms"][name], rel=1e-9), (
                    key,
                    name,
                )
            nees = entry["consistency"]["position_nees"]
            assert result.nees[j] / result.n_normalised[j] == pytest.approx(nees, rel=1e-9), key
            checked += 1
    assert checked == 6


def _fails_on_odd(shared, item):
    if item % 2:
        raise ValueError(f"odd item {item}")
    return shared * item


def test_a_failed_task_is_reported_and_the_others_kept():
    out = run_tasks(_fails_on_odd, [0, 1, 2, 3], 10, workers=1)
    assert [o.ok for o in out] == [True, False, True, False]
    assert [o.value for o in out if o.ok] == [0, 20]
    assert out[1].error.startswith("ValueError: odd item 1")
    assert all(o.seconds >= 0 for o in out)


def test_a_local_cluster_gives_the_serial_results_bit_for_bit(campaign):
    """Two worker processes of a LocalCluster: the same results in the same order, and a task
    that fails (a variant that does not exist) is reported while the others are kept."""
    tasks = [(0, 1, 1), (0, 2, 2), (5, 1, 1), (0, 3, 1)]
    serial = run_tasks(run_task, tasks, campaign, workers=1)
    spread = run_tasks(run_task, tasks, campaign, workers=2)
    assert [o.ok for o in serial] == [o.ok for o in spread] == [True, True, False, True]
    assert "IndexError" in spread[2].error
    assert {o.worker for o in spread if o.ok} <= {o.worker for o in spread} and all(
        o.worker.startswith("tcp://") for o in spread
    )
    for a, b in zip(serial, spread, strict=True):
        if a.ok:
            _same(a.value, b.value)


def _wait_for(path: Path, seconds: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > seconds:
            raise TimeoutError(f"{path} did not appear in {seconds} s")
        time.sleep(0.2)


def test_a_scheduler_and_a_worker_started_as_processes(campaign, tmp_path):
    """``dask scheduler`` and ``dask worker`` as their own processes on loopback, reached by
    address: the results equal the serial run's bit for bit."""
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    scheduler = subprocess.Popen(
        [
            *dask,
            "--scheduler-file",
            str(sched_file),
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    worker = None
    try:
        _wait_for(sched_file)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_worker",
                address,
                "--nthreads",
                "1",
                "--nworkers",
                "1",
                "--no-dashboard",
                "--host",
                "127.0.0.1",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(1, timeout=120)
        tasks = [(0, 4, 2), (0, 5, 1)]
        remote = run_tasks(run_task, tasks, campaign, scheduler=address)
        local = run_tasks(run_task, tasks, campaign, workers=1)
        for a, b in zip(local, remote, strict=True):
            assert a.ok and b.ok, b.error
            assert b.worker.startswith("tcp://127.0.0.1:")
            _same(a.value, b.value)
    finally:
        for p in (worker, scheduler):
            if p is not None:
                p.terminate()
                p.wait(30)


def test_the_command_writes_its_table_json_and_files(tmp_path):
    out_dir = tmp_path / "report"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = campaign_main(
            ["paper", "--runs", "2", "--workers", "1", "--json", "-q", "-o", str(out_dir)]
        )
    assert code == 0
    doc = json.loads(buf.getvalue())
    assert len(doc["rows"]) == 2 * 12 and not doc["failed"]
    assert doc["timing"]["tasks"] == 4 and doc["timing"]["workers"] == 1
    assert {"separate/gnss", "loose/gnss", "separate/baro", "convergence"} <= set(doc["notes"])
    frame = pd.read_parquet(out_dir / "runs.parquet")
    assert len(frame) == 2 * 2 * 12
    # the table's ensemble RMS is the root of the runs' pooled squares
    row = next(
        r for r in doc["rows"] if r["experiment"] == 2 and r["configuration"] == "loose/baro"
    )
    runs = frame[(frame.experiment == 2) & (frame.configuration == "loose/baro")]
    pooled = math.sqrt(np.sum(runs.height_m_rms**2 * runs.samples) / runs.samples.sum())
    assert row["height_m"]["ensemble_rms"] == pytest.approx(pooled, rel=1e-12)
    assert row["height_m"]["median_rms"] == pytest.approx(
        float(np.median(runs.height_m_rms)), rel=1e-12
    )
    report = (out_dir / "report.md").read_text()
    for name in ("rms_vs_paper.png", "outages_exp2.png", "bias_exp1.png", "nees_exp2.png"):
        assert f"]({name})" in report
        assert (out_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out_dir.glob(".*"))  # no temporary file left
    assert (out_dir / "report.md").stat().st_mode & 0o044  # the usual mode, not mkstemp's 0600


def test_a_filter_only_sweep_leaves_the_data_alone(tmp_path):
    """``--sweep filter.X``: each value is one row group; the data are the same in each, so a
    scheme that does not use the swept quantity gives the same figures, and the filter does
    not."""
    buf = io.StringIO()
    argv = ["--runs", "1", "--experiment", "1", "--workers", "1", "--json", "-q"]
    with contextlib.redirect_stdout(buf):
        assert campaign_main([*argv, "--sweep", "filter.gnss.position_gm_sigma=3,10"]) == 0
    rows = json.loads(buf.getvalue())["rows"]
    by = {(r["variant"], r["configuration"]): r for r in rows}
    assert {v for v, _ in by} == {"3", "10"}
    same = "separate/baro/10Hz"
    assert by["3", same]["height_m"] == by["10", same]["height_m"]
    assert by["3", "loose/gnss"]["height_m"] != by["10", "loose/gnss"]["height_m"]


def test_bad_arguments_exit_2_saying_why(capsys):
    assert campaign_main(["nosuchscenario", "--runs", "1", "--workers", "1"]) == 2
    assert "nosuchscenario" in capsys.readouterr().err
    assert campaign_main(["--scenario", "nosuchfile.toml", "--runs", "1", "--workers", "1"]) == 2
    assert "nosuchfile.toml" in capsys.readouterr().err
    assert campaign_main(["--sweep", "gnss.nosuch=1,2", "--runs", "1", "--workers", "1"]) == 2
    assert "unknown spec quantity" in capsys.readouterr().err
    with pytest.raises(ValueError, match="KEY=V1"):
        parse_sweep("gnss.position_gm_sigma")
    assert parse_sweep("data.baro.noise_sigma=1,2.5") == ("data", "baro.noise_sigma", [1.0, 2.5])


def test_spec_with_replaces_quantities_in_si():
    text = (
        'base = "vn100"\nname = "vn100"\n[baro]\nnoise_sigma_m = 3\n'
        "[imu.accel]\nnoise_density_ug_rthz = 200\n"
    )
    assert spec_with(
        "vn100", {"baro.noise_sigma": 3.0, "imu.accel.noise_density": 200e-6 * 9.80665}
    ) == (spec_from_toml(text))
    assert spec_with("vn100", {}) == SPEC
    with pytest.raises(SpecError, match="unknown spec quantity"):
        spec_with("vn100", {"baro.noise": 1.0})
    with pytest.raises(SpecError, match="finite"):
        spec_with("vn100", {"baro.noise_sigma": float("nan")})


def test_the_nees_band_is_the_chi_square_quantiles():
    from scipy.stats import chi2

    for runs in (1, 10, 100):
        lo, hi = nees_band(runs)
        assert lo == pytest.approx(chi2.ppf(0.025, 3 * runs) / runs, rel=1e-6)
        assert hi == pytest.approx(chi2.ppf(0.975, 3 * runs) / runs, rel=1e-6)


def test_the_gnss_height_limit_is_the_mean_of_the_fixes_errors():
    """The stated information limit is the standard deviation of the mean of a flight's GNSS
    height errors (simulated: 400 flights of the paper's receiver, 150 s at 10 Hz), within
    the sampling error of 400 runs."""
    from synth.sensors import gnss_measurements

    notes = why_not_the_paper(SPEC, 0.3, 150.0)
    limit = float(notes["loose/gnss"].split("better than ")[1].split(" m")[0])
    t = np.arange(1501) / 10.0
    means = []
    for seed in range(400):
        rng = _streams(seed)
        g, _, _ = gnss_measurements(
            rng,
            t,
            np.zeros(t.size),
            np.zeros(t.size),
            np.zeros(t.size),
            np.zeros((t.size, 3)),
            SPEC.gnss,
            (),
        )
        means.append(np.mean(g.height_m))
    sd = float(np.std(means))
    assert sd == pytest.approx(limit, rel=3 * 1 / math.sqrt(2 * 400) + 0.01)


def _streams(seed: int):
    from synth.sensors import random_streams

    return random_streams(seed)


def test_a_batch_of_logs_on_a_local_cluster_prints_what_one_process_prints(tmp_path, capsys):
    """``insreplay A B BAD --workers 2``: the same JSON lines, in the order given, and the same
    exit code (the bad log's) as in one process; the recordings are written by the workers."""
    root = Path(__file__).resolve().parents[1] / "sample_logs"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    logs = [str(root / "paper_exp1.mcap"), str(root / "paper_exp2.mcap"), str(bad)]
    runs = {}
    for label, extra in (("local", []), ("cluster", ["--workers", "2"])):
        out_dir = tmp_path / label
        out_dir.mkdir()
        code = insreplay([*logs, "--scheme", "loose", "--json", "-o", str(out_dir), *extra])
        lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        runs[label] = (code, lines, sorted(p.name for p in out_dir.iterdir()))
    assert runs["local"] == runs["cluster"]
    code, lines, written = runs["cluster"]
    assert code == 3 and [x["log"] for x in lines] == logs
    assert "error" in lines[2] and "schemes" in lines[0]
    assert written == ["paper_exp1.rrd", "paper_exp2.rrd"]


@pytest.mark.parametrize("baro_noise_m", [10.0, 1.3])
def test_the_bias_halving_time_is_the_height_channels_information(baro_noise_m):
    """The loose filter's vertical accelerometer bias sigma halves when the closed form for a
    bias seen through the baro height says (720 q / T^5, q the baro's white and Gauss-Markov
    PSD), within 10 %: the covariance, not one realisation, so one run tells."""
    from synth.campaign import Campaign, Variant, scenario_duration
    from synth.campaign_report import bias_halving_s

    spec = spec_with("vn100", {"baro.noise_sigma": baro_noise_m})
    loose = tuple(c for c in table1_configurations() if c.key == "loose/baro")
    c = Campaign(
        "paper", (Variant("x", spec, spec),), ((1, ()),), loose, scenario_duration("paper")
    )
    got = run_task(c, (0, 1, 1)).bz_converged_s[0]
    b = spec.baro
    q = b.noise_sigma_m**2 / b.rate_hz + 2 * b.dynamic_error.sigma**2 * b.dynamic_error.tau_s
    assert got == pytest.approx(bias_halving_s(q, spec.imu.accel.bias_sigma), rel=0.10)


def test_another_scenario_gets_no_paper_figures(capsys):
    """The paper's figures and notes are the paper flight's: a study on another scenario
    shows none of them."""
    argv = ["--scenario", "multirotor", "--data-spec", "mems", "--runs", "1", "--workers", "1"]
    assert campaign_main([*argv, "--json", "-q"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["scenario"] == "multirotor" and doc["notes"] == {}
    assert all(r["paper_height_m"] is None and r["why_not_the_paper"] is None for r in doc["rows"])
