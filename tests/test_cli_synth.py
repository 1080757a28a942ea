"""The inssynth command: summary, arguments, exit codes, and no half-written files."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from replay.formats import mcap_log
from replay.formats.mcap_log import read_mcap
from replay.specs import PRESETS, load_spec
from synth.cli import main
from synth.scenario import BUILTIN


def test_writes_a_log_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "short.mcap"
    assert main(["-o", str(out), "--experiment", "2", "--seed", "4", "--duration", "30"]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "imu      12000 samples at 400 Hz" in text
    assert "22-55,64-95,100-120,135-145" in text
    log = read_mcap(out)
    assert log.imu.t[-1] == 30.0 and log.metadata["experiment"] == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["short.mcap"]


def test_console_script_runs(tmp_path):
    out = tmp_path / "x.tlog"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "synth.cli",
            "-o",
            str(out),
            "--duration",
            "5",
            "--imu",
            "ideal",
            "--outages",
            "1-2",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > 100_000 and "1-2 s" in done.stdout


def test_help_calls_only_the_noise_free_spec_noise_free(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    for name in PRESETS:
        spec = load_spec(name)
        rate = spec.imu.rate_hz
        noise_free = (
            spec.imu.gyro.noise_sigma(rate) == 0
            and spec.imu.accel.noise_sigma(rate) == 0
            and spec.baro.noise_sigma_m == 0
        )
        assert (f"{name} (noise-free" in text) == noise_free, name
    assert "ideal (noise-free" in text


BAD_ARGUMENTS = pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-o", "x.txt"], "must end in .mcap, .tlog or .bin"),
        (["-o", "x.bin", "--format", "mcap"], "does not match the extension"),
        (["-o", "x.mcap", "--dialect", "ardupilot"], "--dialect is for tlog"),
        (["-o", "x.tlog", "--stream-rate", "10"], "--stream-rate is for"),
        (["-o", "x.bin", "--imu-rate", "10"], "within 25 to 400 Hz"),
        (["-o", "x.bin", "--imu-rate", "30"], "must divide"),
        (["-o", "x.mcap", "--experiment", "3"], "invalid choice"),
        (["-o", "x.mcap", "--experiment", "2", "--outages", "1-2"], "not allowed with"),
        (["-o", "x.mcap", "--duration", "-1"], "--duration must be > 0"),
        (["-o", "x.mcap", "--outages", "5-3"], "start < end"),
        (["-o", "x.mcap", "--outages", "soon"], "START-END"),
        (["-o", "x.mcap", "--imu", "missing.toml"], "cannot read sensor spec"),
        (["-o", "x.mcap", "--scenario", "missing.toml"], "cannot read scenario"),
        (["-o", "x.mcap", "--truth-rate", "33"], "must divide"),
    ],
)


def _run(args: list[str]) -> int:
    """main(), with argparse's own exits turned into return codes."""
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code)


@BAD_ARGUMENTS
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    assert _run(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_missing_output_folder_is_a_usage_error(tmp_path, capsys):
    assert _run(["-o", str(tmp_path / "no" / "such.mcap"), "--duration", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_failed_write_keeps_the_old_file_and_leaves_no_partial(tmp_path, monkeypatch, capsys):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"the good old log")

    def explode(self):  # the disk fills up after the chunks went out, before the summary
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mcap_log.Writer, "finish", explode)
    assert main(["-o", str(out), "--duration", "2"]) == 3
    assert out.read_bytes() == b"the good old log"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.mcap"]
    assert "No space left on device" in capsys.readouterr().err


def test_output_gets_the_usual_file_mode(tmp_path):
    out = tmp_path / "mode.tlog"
    assert main(["-o", str(out), "--duration", "1", "--quiet"]) == 0
    mask = os.umask(0o022)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask


def test_writes_an_ardupilot_bin(tmp_path, capsys):
    from pymavlink import DFReader

    from replay.formats.dataflash import read_dataflash

    out = tmp_path / "f.bin"
    args = ["--format", "bin", "--imu-rate", "50", "--imu", "mems", "--duration", "20"]
    assert main([*args, "-o", str(out)]) == 0
    assert "ArduPilot 4.x DataFlash: IMU logged at 50 Hz" in capsys.readouterr().out
    log = read_dataflash(out)
    assert log.imu.t.size == 1000 and log.truth.t.size == 1001  # truth at min(50, IMU rate)
    reader = DFReader.DFReader_binary(str(out))
    assert reader.recv_match(type="IMU") is not None


def test_writes_an_ardupilot_tlog_and_a_default_bin_without_format(tmp_path, capsys):
    from replay.formats.tlog import read_tlog

    out = tmp_path / "f.tlog"
    args = ["--dialect", "ardupilot", "--stream-rate", "25", "--imu", "mems", "--duration", "15"]
    assert main([*args, "--format", "tlog", "-o", str(out)]) == 0
    log = read_tlog(out)
    assert log.metadata["selected"]["imu"].startswith("RAW_IMU")
    assert log.imu.t.size == 15 * 25
    assert main(["-o", str(tmp_path / "g.bin"), "--duration", "12", "-q"]) == 0
    assert (tmp_path / "g.bin").stat().st_size > 10_000


def test_imu_rate_sets_the_simulated_rate_of_mcap(tmp_path):
    out = tmp_path / "r.mcap"
    assert main(["-o", str(out), "--imu-rate", "200", "--duration", "3", "-q"]) == 0
    log = read_mcap(out)
    assert log.imu.t.size == 600
    assert log.truth.t.size == 151  # 50 Hz


@pytest.mark.skipif("multirotor" not in BUILTIN, reason="no multirotor scenario yet")
def test_the_readme_forms_with_the_multirotor_scenario(tmp_path):
    out = tmp_path / "m.bin"
    args = ["--format", "bin", "--imu-rate", "50", "--scenario", "multirotor", "-o", str(out)]
    assert main([*args, "--duration", "40", "-q"]) == 0
    out = tmp_path / "m.tlog"
    args = ["--format", "tlog", "--dialect", "ardupilot", "--stream-rate", "50"]
    assert main([*args, "--scenario", "multirotor", "-o", str(out), "--duration", "40", "-q"]) == 0
