"""insreplay end to end: the table, the JSON, exit codes, the recording and the exports."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from replay.cli import main
from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log
from replay.recording import recording_id
from replay.specs import load_spec

SAMPLE = "sample_logs/paper_exp2.mcap"


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """One CLI run on the sample log writing a recording and a Parquet export, with its JSON."""
    out = tmp_path_factory.mktemp("replay")
    rrd, table = out / "exp2.rrd", out / "exp2.parquet"
    args = [SAMPLE, "--smooth", "-o", str(rrd), "--export", str(table), "--json"]
    return args, rrd, table, out


def _run(capsys, args):
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_table_on_the_sample_log(capsys):
    code, out, err = _run(capsys, [SAMPLE])
    assert code == 0, err
    assert "compared against: simulation truth  [truth]" in out
    assert "loose/baro " in out and "separate/baro/10Hz" in out
    assert "GNSS gaps (s): 21.9-55.0" in out  # the experiment's outages are reported
    assert "judged on: a 10 Hz grid" in out
    assert "start: 0.100 s, truth: position and velocity from the first fix" in out
    row = next(line for line in out.splitlines() if line.strip().startswith("loose/baro "))
    cells = row.split("|")
    horizontal_rms, height_rms = float(cells[1].split()[0]), float(cells[2].split()[0])
    # this run: 5.05 m and 0.425 m (the 50-seed ensemble: about 6 m and 0.38 m)
    assert horizontal_rms < 12.0 and height_rms < 1.0


def test_json_recording_and_export(replayed, capsys):
    args, rrd, table, _ = replayed
    code, out, err = _run(capsys, args)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    obj = json.loads(lines[0])
    assert obj["log"] == SAMPLE and obj["reference_kind"] == "truth"
    assert set(obj["schemes"]) == {"loose", "loose_smoothed", "separate"}
    for scheme in obj["schemes"].values():
        assert set(scheme["rms"]) == {"horizontal_m", "height_m", "velocity_mps", "attitude_deg"}
        assert all(v is not None and v >= 0 for v in scheme["rms"].values())
        assert all(scheme["max"][k] >= scheme["rms"][k] for k in scheme["rms"])
    loose, smoothed = obj["schemes"]["loose"], obj["schemes"]["loose_smoothed"]
    assert smoothed["rms"]["horizontal_m"] < loose["rms"]["horizontal_m"]
    assert 1.0 <= loose["consistency"]["position_nees"] <= 6.0  # 3 channels: about 3

    # the recording: entities, one series against the solution, the id from the log
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    paths = set(reader.store().schema().entity_paths())
    for entity in (
        "/loose/error/height",
        "/loose/error/height/plus3sigma",
        "/separate/error/north",
        "/loose_smoothed/error/height",
        "/loose/sensor/accel_bias/z",
        "/truth/sensor/accel_bias/z",
        "/loose/nis/gnss_position",
        "/height/baro",
        "/map/gnss",
        "/events",
    ):
        assert entity in paths, entity
    assert [str(i) for i in reader.store().schema().index_columns()] == ["Index(timeline:time)"]
    log = read_log(SAMPLE)
    config = ReplayConfig(spec=load_spec("vn100"), smooth=True)
    assert reader.recordings()[0].recording_id == recording_id(SAMPLE, repr(config))
    assert len(reader.blueprints()) == 1
    result = replay_log(log, config, name=SAMPLE)
    t_ns, values = _scalars(rrd, "/loose/error/height")
    loose = result.schemes["loose"]
    expected = -loose.errors.position_n[:, 2]
    np.testing.assert_array_equal(t_ns, np.round(loose.errors.t * 1e9).astype(np.int64))
    np.testing.assert_allclose(values, expected, rtol=0, atol=1e-12)

    # the Parquet export: columns with units, values of the solution
    frame = pd.read_parquet(table)
    assert set(frame["scheme"]) == {"loose/baro", "loose/baro/smoothed", "separate/baro/10Hz"}
    part = frame[frame["scheme"] == "loose/baro"]
    np.testing.assert_allclose(part["height_m"], loose.solution.nav.height_m)
    np.testing.assert_allclose(part["velocity_n_mps"], loose.solution.nav.velocity_n[:, 0])
    np.testing.assert_allclose(part["sigma_down_m"], loose.solution.sigma_position_n[:, 2])
    assert {"accel_bias_z_mps2", "sigma_gyro_bias_x_radps", "error_north_m"} <= set(frame)
    # written from the arrays as an Arrow table: read back, it is solution_frame's DataFrame
    from replay.export import solution_frame

    pd.testing.assert_frame_equal(frame, solution_frame(result))


def _scalars(path, entity):
    """(time ns, values) of one Scalars entity of a recording, time-sorted."""
    from rerun.chunk import RrdReader

    ts, vals = [], []
    for chunk in RrdReader(str(path)).stream().filter(content=entity, components="Scalars:scalars"):
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        ts.append(batch.column("time").cast(pa.int64()).to_numpy())
        vals.append(pc.list_flatten(batch.column("Scalars:scalars")).to_numpy(zero_copy_only=False))
    t, v = np.concatenate(ts), np.concatenate(vals)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _rerun_command() -> str:
    """The ``rerun`` executable of this interpreter's environment, else the one on PATH.

    rerun-sdk is a dependency, so the command must exist: a missing one fails the test rather
    than skipping it (a venv's ``bin`` is often not on PATH when its python runs pytest).
    """
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        pytest.fail(f"no rerun command beside {sys.executable} nor on PATH (rerun-sdk installs it)")
    return found


def _compare(rerun: str, first: Path, second: Path, home: Path) -> subprocess.CompletedProcess:
    """``rerun rrd compare --unordered``: the same content, whatever the order of the chunks.

    Chunk order and ids depend on how the SDK batched the data, so a plain compare of two runs of
    the same replay fails now and then. ``--unordered`` matches chunks by content. The diff of two
    different recordings can run to hundreds of MB, so only the end of stderr is kept.
    """
    env = dict(os.environ, HOME=str(home))  # the CLI writes its analytics settings there
    return subprocess.run(
        [rerun, "rrd", "compare", "--unordered", str(first), str(second)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        timeout=300,
    )


def test_rerun_accepts_the_recording(replayed, capsys, tmp_path):
    args, rrd, _, _ = replayed
    if not rrd.exists():
        assert main(args) == 0
        capsys.readouterr()
    rerun = _rerun_command()
    env = dict(os.environ, HOME=str(tmp_path))  # the CLI writes its analytics settings there
    done = subprocess.run(
        [rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    # deterministic: the same replay again holds the same content (no wall clock in it)
    again = tmp_path / "again.rrd"
    assert main([*args[:-5], "-o", str(again)]) == 0
    capsys.readouterr()
    same = _compare(rerun, rrd, again, tmp_path)
    assert same.returncode == 0, same.stderr[-4000:]


def test_rerun_compare_tells_different_replays_apart(tmp_path, capsys):
    """The comparison above can fail: another setting on the same log gives other content.

    A 30 s flight keeps it short: the diff of two full sample-log recordings takes 15-20 s.
    """
    from synth.cli import main as synth_main

    log = tmp_path / "short.mcap"
    assert synth_main(["-o", str(log), "--experiment", "2", "--duration", "30", "-q"]) == 0
    baro, gnss = tmp_path / "baro.rrd", tmp_path / "gnss.rrd"
    for height, out in (("baro", baro), ("gnss", gnss)):
        assert main([str(log), "--scheme", "loose", "--height", height, "-o", str(out)]) == 0
    capsys.readouterr()
    differ = _compare(_rerun_command(), baro, gnss, tmp_path)
    assert differ.returncode != 0
    assert "could not be matched" in differ.stderr  # told apart by content, not a crash


def test_csv_export_and_a_failed_output_leaves_nothing(tmp_path, capsys):
    csv = tmp_path / "out.csv"
    code, _, err = _run(capsys, [SAMPLE, "--scheme", "separate", "--export", str(csv)])
    assert code == 0, err
    frame = pd.read_csv(csv)
    assert set(frame["scheme"]) == {"separate/baro/10Hz"} and "height_m" in frame
    # an output that cannot be written: exit 5, one line, no partial file anywhere
    target = tmp_path / "no_such_dir" / "x.rrd"
    code, _, err = _run(capsys, [SAMPLE, "--scheme", "loose", "-o", str(target)])
    assert code == 5 and "cannot write" in err and "Traceback" not in err
    assert not target.parent.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_exit_codes(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    code, out, err = _run(capsys, [str(tmp_path / "missing.bin")])
    assert code == 3 and "missing.bin: cannot read" in err and "Traceback" not in err
    code, _, err = _run(capsys, [str(junk)])
    assert code == 3 and "junk.mcap" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as usage:
        main([SAMPLE, "--scheme", "kalman"])
    assert usage.value.code == 2
    with pytest.raises(SystemExit) as usage:
        main([SAMPLE, "--export", str(tmp_path / "out.xlsx")])
    assert usage.value.code == 2
    # several logs: each processed, one JSON line each, the exit code says one failed
    code, out, _ = _run(capsys, ["--json", "--scheme", "separate", str(junk), SAMPLE])
    assert code == 3
    first, second = (json.loads(line) for line in out.strip().splitlines())
    assert first["exit_code"] == 3 and "junk.mcap" in first["error"]
    assert second["reference_kind"] == "truth"


def test_real_logs(realdata, capsys, tmp_path):
    logs = {
        "sitl_copter_loiter.BIN": "truth",
        "plane40_box_pilot.BIN": "autopilot",
        "copter313_2014-10-18_20-04-24.bin": "autopilot",
    }
    rrd = tmp_path / "real"
    rrd.mkdir()
    code, out, err = _run(
        capsys, ["--json", "-o", str(rrd), *(str(realdata / name) for name in logs)]
    )
    assert code == 0, err
    objs = [json.loads(line) for line in out.strip().splitlines()]
    for obj, (name, kind) in zip(objs, logs.items(), strict=True):
        assert obj["log"].endswith(name) and obj["reference_kind"] == kind
        assert (rrd / f"{name.rsplit('.', 1)[0]}.rrd").is_file()
    loiter = objs[0]["schemes"]["loose"]["rms"]
    # SITL, near-perfect GNSS (test_the_sitl_loiter_against_its_own_ekf3): achieved 0.017 m
    # horizontal, 0.17 m height
    assert loiter["horizontal_m"] < 0.05 and loiter["height_m"] < 0.5
    # copter 3.3: ATT and no position; the attitude is compared, the position is not
    rms313 = objs[2]["schemes"]["loose"]["rms"]
    assert rms313["attitude_deg"] is not None and rms313["horizontal_m"] is None
    # a telemetry-rate tlog: no INS, what GNSS and baro say, with the reason and what to do
    code, out, err = _run(capsys, ["--json", str(realdata / "sitl_quadplane_vtol.tlog")])
    assert code == 0 and "too slow for strapdown" in err and "SRn_RAW_SENS" in err
    only = json.loads(out)
    assert list(only["schemes"]) == ["gnss_only"] and "no INS" in only["notes"]
    assert only["schemes"]["gnss_only"]["label"].endswith("/no-INS")


def test_a_truncated_log_is_replayed_and_says_so(tmp_path, capsys):
    """Cut at 60 %: the log keeps its metadata (written first), the replay runs on what is
    there with the log's own spec, and the loss is reported once."""
    cut = tmp_path / "cut.mcap"
    data = open(SAMPLE, "rb").read()
    cut.write_bytes(data[: int(0.6 * len(data))])
    code, out, err = _run(capsys, [str(cut), "--scheme", "loose"])
    assert code == 0, err
    assert "spec: vn100" in out and "skipped records: file: 1 truncated at the end" in out
    assert err.count("truncated at the end") == 1
    row = next(line for line in out.splitlines() if line.strip().startswith("loose/baro "))
    assert float(row.split("|")[2].split()[0]) < 0.6  # height RMS as on the whole log


def test_the_sitl_loiter_against_its_own_ekf3(realdata):
    """SITL loiter, three IMU segments, against SIM truth: the loose filter is within
    max(2x, EKF3's + d) of the log's own EKF3 (XKF1 core 0 at its own samples on the 10 Hz
    grid over the same spans, SIM interpolated linearly to them) in every channel, and its
    smoother no worse than the filter and within EKF3's + 0.02 m / 0.02 m/s in position and
    velocity.

    The vehicle lands at 307.19 s: one 25 Hz IMU sample reads -53.7 m/s^2 down, a shock
    shorter than the sample period. The replay replaces it by its neighbours' mean and takes
    the velocity change it may have made as uncertain: integrated as a 40 ms sample it set the
    filter 2.5 m off, replaced without that uncertainty the filter kept descending through the
    ground (height 0.17 m RMS, smoother 0.31 m)."""
    import dataclasses

    from replay.earth import radii
    from replay.logs import read_log
    from replay.metrics import state_errors
    from replay.pipeline import ReplayConfig, accuracy, replay_log

    log = read_log(realdata / "sitl_copter_loiter.BIN")
    k = np.searchsorted(log.imu.t, 307.18)
    assert log.imu.accel_b[k, 2] < -50.0  # the touchdown is in the log
    config = dataclasses.replace(ReplayConfig.for_log(log, schemes=("loose",)), smooth=True)
    result = replay_log(log, config)
    assert "307.19" in result.notes["imu spikes"] and "uncertain" in result.notes["imu spikes"]
    assert result.notes["segments"].startswith("3 IMU segments")
    loose, smoothed = result.schemes["loose"], result.schemes["loose_smoothed"]
    # EKF3 at its own samples on the 10 Hz grid over each segment's judged span, against SIM
    # interpolated linearly to them
    from replay.metrics import grid_rows

    nav = loose.solution.nav.rows(loose.judged)
    ref = dataclasses.replace(log.reference, height_datum=log.truth.height_datum)
    spans = [
        (float(np.min(x)), float(np.max(x)))
        for x in np.split(nav.t, np.nonzero(np.diff(nav.t) > 5.0)[0] + 1)
    ]
    inside = np.zeros(ref.t.size, bool)
    for a, b in spans:
        seg = (ref.t >= a) & (ref.t <= b)
        inside[np.nonzero(seg)[0][grid_rows(ref.t[seg])]] = True
    ekf = accuracy(state_errors(ref.rows(inside), log.truth)).rms
    ours, smo = loose.accuracy.rms, smoothed.accuracy.rms
    # the table's own autopilot row: the same EKF3 error, on the same rows
    row = result.schemes["autopilot"]
    assert row.verdict.value == "unjudged" and row.name.startswith("autopilot estimate (XKF1")
    for key, value in ekf.items():
        assert row.accuracy.rms[key] == pytest.approx(value, rel=0.05), key
    # achieved: loose 0.012 m, 0.015 m, 0.021 m/s, 0.56 deg; smoother 0.022 m, 0.013 m,
    # 0.006 m/s, 0.49 deg; EKF3 0.024 m, 0.068 m, 0.064 m/s, 0.72 deg
    margins = {"horizontal_m": 0.05, "height_m": 0.1, "velocity_mps": 0.05, "attitude_deg": 0.5}
    for key, d in margins.items():
        assert ours[key] <= max(2.0 * ekf[key], ekf[key] + d), key
    for key, d in (("horizontal_m", 0.02), ("height_m", 0.02), ("velocity_mps", 0.02)):
        assert smo[key] <= ekf[key] + d, key
    # SIM logs latitude in 1e-7 deg steps: horizontal figures closer than one step (1.1 cm)
    # are below what the truth resolves
    steps = np.diff(np.unique(log.truth.lat))
    quantum = float(steps[steps > 0].min() * radii(float(log.truth.lat[0]))[0])
    assert 0.005 < quantum < 0.02
    assert smo["horizontal_m"] <= ours["horizontal_m"] + quantum
    for key in ("height_m", "velocity_mps", "attitude_deg"):
        assert smo[key] <= ours[key], key


def test_a_telemetry_rate_tlog_gives_gnss_and_baro_only(tmp_path, capsys):
    """An ArduPilot tlog streamed at 4 Hz: no strapdown (the reason and the remedies are
    printed), a GNSS/baro-only result judged against the truth; --force integrates anyway."""
    from replay.flightlog import NavStream
    from replay.formats.tlog import write_tlog_ardupilot
    from replay.specs import load_spec
    from synth.ardupilot import autopilot_view
    from synth.scenario import load_scenario
    from synth.simulate import SimulationConfig, simulate

    flight = simulate(
        load_scenario("paper"), load_spec("mems"), SimulationConfig(seed=2, duration_s=60)
    )
    path = tmp_path / "slow.tlog"
    write_tlog_ardupilot(path, autopilot_view(flight), stream_rate_hz=4.0)
    code, out, err = _run(capsys, ["--json", str(path)])
    assert code == 0, err
    for remedy in ("SRn_RAW_SENS", "DataFlash", "--force"):
        assert remedy in err
    obj = json.loads(out)
    only = obj["schemes"]["gnss_only"]
    assert obj["reference_kind"] == "truth" and only["label"] == "gnss+baro/no-INS"
    # a 4 Hz stream shows 4 of the 5 Hz receiver's fixes a second: 239 in 60 s
    assert only["samples"] > 200
    # no worse than the raw fixes against the truth (the receiver filter smooths their noise)
    from replay.metrics import errors
    from replay.pipeline import choose_reference

    g = flight.gnss
    raw = NavStream(g.t, g.lat, g.lon, g.height_m, g.velocity_n, np.full((g.t.size, 4), np.nan))
    truth = choose_reference(flight).nav
    raw_rms = float(np.sqrt(np.nanmean(errors(raw, truth).horizontal_m ** 2)))
    assert only["rms"]["horizontal_m"] <= 1.1 * raw_rms
    assert only["rms"]["attitude_deg"] is None
    code, out, _ = _run(capsys, ["--json", "--force", "--scheme", "loose", str(path)])
    assert code == 0 and "loose" in json.loads(out)["schemes"]


def test_outputs_of_logs_with_the_same_name_do_not_overwrite_each_other(tmp_path, capsys):
    """ArduPilot numbers its logs per SD card: sd1/00000001 and sd2/00000001 get one output
    each, named by their folder; the same log given twice is refused before anything runs."""
    from replay.cli import distinct_names

    assert distinct_names([Path("a/sd1/x.bin"), Path("a/sd2/x.bin"), Path("b/y.bin")]) == [
        "sd1_x",
        "sd2_x",
        "y",
    ]
    logs = []
    for card in ("sd1", "sd2"):
        (tmp_path / card).mkdir()
        logs.append(tmp_path / card / "00000001.mcap")
        shutil.copy(SAMPLE, logs[-1])
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = _run(capsys, ["--scheme", "separate", "-o", str(out), *map(str, logs)])
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["sd1_00000001.rrd", "sd2_00000001.rrd"]
    with pytest.raises(SystemExit) as usage:
        main([str(logs[0]), str(logs[0]), "-o", str(out)])
    assert usage.value.code == 2
    assert "would both write" in capsys.readouterr().err


def test_the_soaring_plane_is_judged_where_its_imu_can_follow(realdata):
    """sitl_plane_soaring rolls at up to 770 deg/s on a 50 Hz IMU (15 deg a sample): those
    spans are left out of the figures, with a warning; the verdict is on the whole."""
    from replay.logs import read_log
    from replay.pipeline import ReplayConfig, replay_log

    log = read_log(realdata / "sitl_plane_soaring.bin")
    with pytest.warns(UserWarning, match="deg a sample"):
        result = replay_log(log, ReplayConfig.for_log(log))
    assert "fast rotation" in result.notes
    for s in result.schemes.values():
        assert s.accuracy.samples < s.judged.size and s.verdict is not None


@pytest.mark.parametrize("export", [False, True])
def test_a_recording_alone_does_not_import_pandas(tmp_path, export):
    """pyarrow would import pandas (0.5 s) at rerun's first conversion; with no export after
    the recording the command keeps it from doing so (replay.warmup.arrow_without_pandas), and
    the recording is still one rerun verifies. With an export pandas is imported and used."""
    from python_child import run_python

    rrd, table = tmp_path / "out.rrd", tmp_path / "out.parquet"
    args = [SAMPLE, "--scheme", "loose", "-o", str(rrd), *(["--export", str(table)] * export)]
    code = (
        "import sys\n"
        "from replay.cli import main\n"
        f"code = main({args!r})\n"
        "print(code, 'pandas' in sys.modules, sys.modules.get('pandas', 0) is None)\n"
    )
    out = run_python(code, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == f"0 {export} False"
    env = dict(os.environ, HOME=str(tmp_path))
    done = subprocess.run(
        [_rerun_command(), "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    assert table.exists() == export
