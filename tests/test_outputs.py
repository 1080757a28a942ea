"""Nothing lost: a full disk, a failed writer or Ctrl-C never leaves a partial output in place
of a good one, and each is said in one line with its exit code."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from python_child import run_python

import replay.recording
from replay.cli import main as insreplay

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "paper_exp2.mcap"
GOOD = b"a good file that must survive\n"


def _cli(*argv: str) -> subprocess.Popen:
    """``python -m replay.cli ARGV`` with this checkout's code, output captured."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "replay.cli", *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.fixture
def full_disk(tmp_path):
    """A 3 MiB tmpfs (too small for the sample log's smoothed recording), where this machine
    lets the tests mount one."""
    where = tmp_path / "full"
    where.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root and mount(8)")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(where)], check=False
    )
    if done.returncode != 0:
        pytest.skip("this machine does not let the tests mount a tmpfs")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


def test_a_full_disk_under_the_recording_exits_5_in_one_line(full_disk):
    proc = _cli(str(SAMPLE), "--smooth", "-o", str(full_disk / "out.rrd"))
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 5, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # ours only: none of rerun's own ERROR / WARN lines
    assert lines[0].startswith("insreplay: error: ") and "No space left" in lines[0]
    assert str(full_disk / "out.rrd") in lines[0]
    assert list(full_disk.iterdir()) == []


@pytest.mark.parametrize("piped", [True, False], ids=["piped", "in_memory"])
def test_a_failed_write_of_the_recording_exits_5_and_keeps_the_old_file(
    monkeypatch, tmp_path, capsys, piped
):
    """The disk fills part-way through writing the recording (ENOSPC): exit 5 in one line,
    the old file as it was, no temporary file left; whether rerun's encoder writes through
    our pipe (where ``/proc/self/fd`` is) or into memory."""
    import errno

    if not piped:
        monkeypatch.setattr(replay.recording, "_OWN_FDS", tmp_path / "no such directory")
    target = tmp_path / "out.rrd"
    target.write_bytes(GOOD)
    real = replay.recording.atomic_output

    @contextlib.contextmanager
    def filling(path):
        with real(path) as f:

            class Full:
                def write(self, data: bytes) -> None:
                    f.write(data[: len(data) // 2])  # half of it, then the disk is full
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

            yield Full()

    monkeypatch.setattr(replay.recording, "atomic_output", filling)
    assert insreplay([str(SAMPLE), "--scheme", "loose", "-o", str(target)]) == 5
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot write {target}: No space left on device" in err[0], err
    assert target.read_bytes() == GOOD
    assert _leftovers(tmp_path) == []


def test_ctrl_c_while_the_recording_is_written_keeps_the_old_file(monkeypatch, tmp_path, capsys):
    """An interrupt in the middle of writing: exit 130, one line, the old file as it was, no
    temporary file left."""
    target = tmp_path / "out.rrd"
    target.write_bytes(GOOD)
    real = replay.recording._heights

    def interrupted(*args, **kw):
        real(*args, **kw)  # part of the recording is written by now
        raise KeyboardInterrupt

    monkeypatch.setattr(replay.recording, "_heights", interrupted)
    assert insreplay([str(SAMPLE), "--scheme", "loose", "-o", str(target)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["insreplay: interrupted; no partial output was left"]
    assert target.read_bytes() == GOOD
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("delay_s", [1.0, 3.0, 5.0, 6.5])
def test_sigint_at_any_moment_leaves_either_file_whole(tmp_path, delay_s):
    """SIGINT to a real run at several moments: it ends with 0 (done: a whole recording and
    export) or 130 (the old files untouched), never a partial file."""
    rrd, table = tmp_path / "out.rrd", tmp_path / "out.parquet"
    rrd.write_bytes(GOOD)
    table.write_bytes(GOOD)
    proc = _cli(str(SAMPLE), "--smooth", "-o", str(rrd), "--export", str(table))
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode in (0, 130), err
    if proc.returncode == 130:
        assert "interrupted" in err and "Traceback" not in err
    for path in (rrd, table):
        data = path.read_bytes()
        assert data == GOOD or data[:4] in (b"RRF2", b"PAR1"), path
    assert rrd.read_bytes() == GOOD or rrd.read_bytes()[:4] == b"RRF2"
    assert _leftovers(tmp_path) == []


def test_outputs_are_independent_a_failed_export_keeps_the_recording(tmp_path, capsys):
    """Each output is whole or absent on its own: the export cannot be written (its folder does
    not exist), so the run exits 5 saying so, and the recording it did write stays whole."""
    rrd = tmp_path / "out.rrd"
    table = tmp_path / "missing" / "out.parquet"
    assert (
        insreplay([str(SAMPLE), "--scheme", "loose", "-o", str(rrd), "--export", str(table)]) == 5
    )
    err = capsys.readouterr().err
    assert f"cannot write {table}" in err
    assert rrd.read_bytes()[:4] == b"RRF2"
    assert not table.parent.exists() and _leftovers(tmp_path) == []


def test_ctrl_c_inside_compiled_code_is_an_interrupt_not_a_failed_replay(monkeypatch, capsys):
    """A SIGINT while numba's code runs comes back as a SystemError caused by the
    KeyboardInterrupt: it is said as an interrupt (130), not as a failed replay (4)."""
    import replay.cli

    def compiled_call(*_args, **_kw):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(run) returned a result with an exception set") from exc

    monkeypatch.setattr(replay.cli, "replay_one", compiled_call)
    assert insreplay([str(SAMPLE)]) == 130
    assert capsys.readouterr().err.strip() == "insreplay: interrupted; no partial output was left"


def test_an_input_is_never_overwritten(tmp_path, capsys):
    """An output path that is one of the logs read is refused before anything runs (exit 2),
    and the log is untouched."""
    log = tmp_path / "flight.mcap"
    log.write_bytes(SAMPLE.read_bytes())
    before = log.read_bytes()
    with pytest.raises(SystemExit) as info:
        insreplay([str(log), "-o", str(log)])
    assert info.value.code == 2
    assert "an input is never overwritten" in capsys.readouterr().err
    assert log.read_bytes() == before


def test_the_command_leaves_with_its_code_after_the_exit_handlers():
    """replay.errors.leave: the atexit handlers run, what they and the command print arrives
    (stdout a pipe: buffered), and the exit code is the command's."""
    done = run_python(
        "import atexit, sys\n"
        "from replay.errors import leave\n"
        "atexit.register(lambda: print('handler ran'))\n"
        "print('the table')\n"
        "sys.stderr.write('a warning\\n')\n"
        "leave(5)\n"
        "print('not reached')\n"
    )
    assert done.returncode == 5
    assert done.stdout.splitlines() == ["the table", "handler ran"]
    assert done.stderr.splitlines() == ["a warning"]


def test_leave_returns_for_the_ordinary_exit_while_another_thread_runs():
    done = run_python(
        "import threading, sys\n"
        "from replay.errors import leave\n"
        "stop = threading.Event()\n"
        "worker = threading.Thread(target=stop.wait)\n"
        "worker.start()\n"
        "code = leave(4)\n"
        "print('returned', code)\n"
        "stop.set()\n"
        "sys.exit(code)\n"
    )
    assert done.returncode == 4
    assert done.stdout.strip() == "returned 4"


def test_insreplay_as_a_command_exits_with_its_code(tmp_path):
    rrd = tmp_path / "out.rrd"
    good = _cli(str(SAMPLE), "-o", str(rrd))
    out, err = good.communicate(timeout=600)
    assert good.returncode == 0, err
    assert "loose/baro" in out and rrd.stat().st_size > 0
    bad = _cli(str(tmp_path / "missing.mcap"))
    out, err = bad.communicate(timeout=600)
    assert bad.returncode != 0 and "missing.mcap" in err
