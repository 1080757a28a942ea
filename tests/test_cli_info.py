"""insreplay --info: the text, the JSON object, exit codes, several logs."""

import json

import pytest

from replay.cli import main

SAMPLE = "sample_logs/paper_exp2.mcap"


def test_info_text(capsys):
    assert main(["--info", SAMPLE]) == 0
    out = capsys.readouterr().out
    assert "mcap, 150.0 s" in out and "imu" in out and "400.00Hz" in out
    assert "IMU samples: interval average" in out and "replayable" in out


def test_info_json_keys_and_values(capsys):
    assert main(["--info", "--json", SAMPLE, "sample_logs/paper_exp2.tlog"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    for line in lines:
        info = json.loads(line)
        assert info["format"] in ("mcap", "tlog") and info["duration_s"] == pytest.approx(150.0)
        assert set(info["streams"]) == {"imu", "baro", "gnss", "truth", "sensor_errors"}
        assert info["streams"]["imu"]["count"] == 60000
        assert info["streams"]["imu"]["rate_hz"] == pytest.approx(400.0)
        assert info["streams"]["gnss"]["rate_hz"] == pytest.approx(10.0)
        assert info["replayable"] is True


def test_info_on_real_logs(realdata, capsys):
    code = main(
        [
            "--info",
            "--json",
            str(realdata / "sitl_quadplane_vtol.tlog"),
            str(realdata / "plane40_box_pilot.BIN"),
        ]
    )
    assert code == 0
    quad, plane = (json.loads(x) for x in capsys.readouterr().out.strip().splitlines())
    assert quad["format"] == "tlog" and not quad["replayable"]
    assert plane["format"] == "dataflash" and plane["streams"]["imu"]["rate_hz"] == pytest.approx(
        50.0, rel=0.01
    )
    assert {"imu", "baro", "gnss", "mag", "reference"} <= set(plane["streams"])


def test_exit_codes(tmp_path, capsys):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 1000)
    assert main(["--info", str(tmp_path / "missing.tlog")]) == 3
    assert main(["--info", str(junk)]) == 3
    err = capsys.readouterr().err
    assert "missing.tlog: cannot read" in err and "junk.bin" in err and "Traceback" not in err
    # one bad log does not stop the others, and the exit code says not all succeeded
    assert main(["--info", str(junk), SAMPLE]) == 3
    assert "mcap, 150.0 s" in capsys.readouterr().out
    with pytest.raises(SystemExit) as usage:
        main(["--info"])
    assert usage.value.code == 2
    with pytest.raises(SystemExit) as usage:
        main(["--info", SAMPLE, "-o", str(tmp_path / "x.rrd")])  # --info writes nothing
    assert usage.value.code == 2
