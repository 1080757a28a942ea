"""The long fuzzing run: mutants of the seed logs through a reader, in watched worker processes.

Each input is one :func:`fuzz.mutate.mutant` written to a scratch file and read with
:func:`replay.logs.read_log`, then described as ``insreplay --info`` does
(:func:`replay.logs.describe`). Its outcome (:func:`check`):

* ``read``: a FlightLog whose streams keep the readers' promises (times finite and strictly
  increasing, values finite, latitudes in range, every skipped-record count a positive
  integer);
* ``refused``: the tool's own error, :class:`~replay.formats.common.LogFormatError`, on one
  line naming the file;
* ``crash``: anything else: another exception, an error on several lines or without the file's
  name, a promise broken, or a warning printed;
* ``hang``: no answer within the time limit (the worker is killed and replaced), or an answer
  that took longer.

Memory is the rise of the worker's peak resident set over its size before the input (Linux:
``VmHWM`` reset through ``/proc/self/clear_refs``), so that numba's and numpy's allocations
count as much as Python's.
"""

from __future__ import annotations

import contextlib
import io
import math
import multiprocessing as mp
import os
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from multiprocessing.connection import Connection, wait
from pathlib import Path

import numpy as np

from fuzz.corpus import SEEDS, seeds
from fuzz.mutate import Mutant, apply, mutant

#: a worker's first input may take this much longer (its imports, numba's cache), s
START_S = 120.0
#: the peak per input byte is taken over inputs at least this large, bytes
RATIO_MIN_BYTES = 64 << 10
SUFFIX = {"dataflash": ".bin", "tlog": ".tlog", "mcap": ".mcap", "ulog": ".ulg"}


@dataclass(frozen=True)
class Outcome:
    """What one input did.

    Attributes
    ----------
    index : int
    outcome : {"read", "refused", "crash", "hang"}
    message : str
        The error (first line, or the broken promise); "" when read.
    seconds : float
    peak_bytes : int
        Rise of the peak resident set while reading, bytes (-1: not measured).
    size : int
        The input's size, bytes.
    mutant : dict
        :meth:`Mutant.as_json`.
    """

    index: int
    outcome: str
    message: str
    seconds: float
    peak_bytes: int
    size: int
    mutant: dict


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def _broken_promise(log) -> str:
    """The first promise of a FlightLog that ``log`` breaks, "" when none."""
    for name in ("imu", "baro", "gnss", "mag", "reference", "truth"):
        s = getattr(log, name)
        if s is None:
            continue
        t = s.t
        if t.size and not np.isfinite(t).all():
            return f"{name}: non-finite times"
        if t.size > 1 and not (np.diff(t) > 0).all():
            return f"{name}: times not strictly increasing"
    for stream, reasons in (log.metadata.get("skipped") or {}).items():
        for reason, n in reasons.items():
            if not (isinstance(n, int) and n > 0):
                return f"skipped count {stream}: {reason} = {n!r}"
    imu = log.imu
    if imu is not None and imu.t.size:
        if not (np.isfinite(imu.accel_b).all() and np.isfinite(imu.gyro_b).all()):
            return "imu: non-finite samples"
    gnss = log.gnss
    if gnss is not None and gnss.t.size:
        lat = gnss.lat[np.isfinite(gnss.lat)]
        if lat.size and np.abs(lat).max() > math.pi / 2:
            return "gnss: latitude beyond +-90 deg"
    return ""


def check(path: Path) -> tuple[str, str, float, int]:
    """Read ``path`` and describe it: ``(outcome, message, seconds, peak rise bytes)``."""
    from replay.formats.common import LogFormatError
    from replay.logs import describe, read_log

    measured = _reset_peak()
    before = _status_kib("VmRSS")
    started = time.perf_counter()
    outcome, message = "read", ""
    printed = io.StringIO()
    with (
        warnings.catch_warnings(record=True) as caught,
        contextlib.redirect_stdout(printed),
        contextlib.redirect_stderr(printed),
    ):
        warnings.simplefilter("always")
        try:
            log = read_log(path)
            describe(log)
            message = _broken_promise(log)
            if message:
                outcome = "crash"
        except LogFormatError as exc:
            text = str(exc)
            outcome, message = "refused", text
            if "\n" in text or str(path) not in text:
                outcome = "crash"
                message = "LogFormatError not one line naming the file: " + text[:300]
        except Exception as exc:  # what the fuzzer is for
            frame = traceback.extract_tb(exc.__traceback__)[-1]
            outcome = "crash"
            message = (
                f"{type(exc).__name__}: {str(exc)[:300]} "
                f"({Path(frame.filename).name}:{frame.lineno})"
            )
    if outcome != "crash" and printed.getvalue():
        outcome = "crash"
        message = f"printed: {printed.getvalue().strip()[:300]}"
    if outcome != "crash" and caught:
        w = caught[0]
        outcome = "crash"
        message = f"warning {w.category.__name__}: {w.message} ({Path(w.filename).name}:{w.lineno})"
    seconds = time.perf_counter() - started
    peak = (_status_kib("VmHWM") - before) * 1024 if measured else -1
    return outcome, message, seconds, peak


# --- workers ------------------------------------------------------------------------------


def _worker(conn: Connection, reader: str, run_seed: int, scratch: str) -> None:
    """Answer each index sent with its :class:`Outcome` (a None ends the worker)."""
    data = seeds(reader)
    path = Path(scratch) / f"input{SUFFIX[reader]}"
    for blob in data.values():  # imports and numba's compiles, before anything is measured
        path.write_bytes(blob)
        check(path)
    try:
        while (index := conn.recv()) is not None:
            m = mutant(data, reader, run_seed, index)
            blob = apply(data[m.seed], m.splices)
            path.write_bytes(blob)
            conn.send(("reading", index))  # the time limit counts from here
            outcome, message, seconds, peak = check(path)
            conn.send(Outcome(index, outcome, message, seconds, peak, len(blob), m.as_json()))
    except (BrokenPipeError, EOFError, KeyboardInterrupt):  # the run is over
        return


@dataclass
class _Slot:
    process: mp.process.BaseProcess
    conn: Connection
    scratch: str
    index: int | None = None
    started: float = 0.0
    #: answered once (its first answer includes its start: not held to the limit)
    warm: bool = False


def _start(ctx, reader: str, run_seed: int, scratch: str) -> _Slot:
    parent, child = ctx.Pipe()
    p = ctx.Process(target=_worker, args=(child, reader, run_seed, scratch), daemon=True)
    p.start()
    child.close()
    return _Slot(p, parent, scratch)


def run(
    reader: str,
    inputs: int,
    run_seed: int = 0,
    workers: int = 1,
    timeout_s: float = 10.0,
    first: int = 0,
) -> Iterator[Outcome]:
    """Outcomes of inputs ``first .. first + inputs - 1`` of ``reader``, as they finish.

    Parameters
    ----------
    reader : {"dataflash", "tlog", "mcap", "ulog"}
    inputs : int
    run_seed : int
        The run's seed: input ``k`` is :func:`fuzz.mutate.mutant` ``(seed, k)``.
    workers : int
        Worker processes (spawned: each imports the readers once and warms numba's cache).
    timeout_s : float
        An input not answered within this is a hang, s; its worker is killed and replaced.
    """
    seeds(reader)  # made once here, before the workers read them
    ctx = mp.get_context("spawn")
    todo = iter(range(first, first + inputs))
    with tempfile.TemporaryDirectory(prefix="insreplay-fuzz-", dir=_scratch_root()) as root:
        slots = []
        for w in range(workers):
            scratch = Path(root) / str(w)
            scratch.mkdir()
            slots.append(_start(ctx, reader, run_seed, str(scratch)))
        for slot in slots:
            _assign(slot, todo)
        try:
            while any(s.index is not None for s in slots):
                busy = [s for s in slots if s.index is not None]
                ready = wait([s.conn for s in busy], timeout=0.2)
                now = time.perf_counter()
                for i, slot in enumerate(slots):
                    if slot.index is None:
                        continue
                    if slot.conn in ready:
                        try:
                            outcome = slot.conn.recv()
                            if isinstance(outcome, tuple):  # it starts reading
                                slot.started = time.perf_counter()
                                continue
                        except EOFError:  # the worker died (a signal, the OOM killer)
                            yield _dead(reader, run_seed, slot, now)
                            slots[i] = _restart(ctx, slot, reader, run_seed, todo)
                            continue
                        if slot.warm and outcome.seconds > timeout_s:
                            outcome = replace(
                                outcome,
                                outcome="hang",
                                message=f"answered after {outcome.seconds:.3g} s, over the limit",
                            )
                        slot.warm = True
                        yield outcome
                        _assign(slot, todo)
                    elif now - slot.started > timeout_s + (0.0 if slot.warm else START_S):
                        yield _hang(reader, run_seed, slot, now)
                        slots[i] = _restart(ctx, slot, reader, run_seed, todo)
        finally:
            for slot in slots:
                with contextlib.suppress(OSError, BrokenPipeError):
                    slot.conn.send(None)
                slot.process.join(5)
                if slot.process.is_alive():
                    slot.process.kill()


def _scratch_root() -> str | None:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


def _assign(slot: _Slot, todo: Iterator[int]) -> None:
    slot.index = next(todo, None)
    slot.started = time.perf_counter()
    if slot.index is not None:
        slot.conn.send(slot.index)


def _restart(ctx, slot: _Slot, reader: str, run_seed: int, todo: Iterator[int]) -> _Slot:
    """A new worker in place of ``slot``'s (killed, its pipe closed), given the next input."""
    slot.process.kill()
    slot.process.join(5)
    slot.conn.close()
    fresh = _start(ctx, reader, run_seed, slot.scratch)
    _assign(fresh, todo)
    return fresh


def _lost(reader: str, run_seed: int, slot: _Slot, now: float, outcome: str, why: str) -> Outcome:
    """The outcome of an input its worker never answered (the mutant made again here)."""
    data = seeds(reader)
    assert slot.index is not None
    try:
        m: Mutant = mutant(data, reader, run_seed, slot.index)
    except Exception as exc:  # the mutator's own bug: said, not raised
        m = Mutant("", (), ())
        why += f"; the mutant cannot be made again: {type(exc).__name__}: {exc}"
    size = len(apply(data[m.seed], m.splices)) if m.seed else 0
    return Outcome(slot.index, outcome, why, now - slot.started, -1, size, m.as_json())


def _hang(reader: str, run_seed: int, slot: _Slot, now: float) -> Outcome:
    return _lost(reader, run_seed, slot, now, "hang", "no answer within the time limit")


def _dead(reader: str, run_seed: int, slot: _Slot, now: float) -> Outcome:
    code = slot.process.exitcode
    return _lost(reader, run_seed, slot, now, "crash", f"the worker died (exit code {code})")


# --- summary ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Summary:
    """The figures of a run of one reader."""

    reader: str
    inputs: int
    read: int
    refused: int
    crashes: int
    hangs: int
    slowest_s: float
    median_s: float
    peak_rise_max_mib: float
    peak_rise_per_input_byte_max: float
    largest_input_mib: float
    seconds: float

    def as_dict(self) -> dict:
        return asdict(self)


def summarise(reader: str, outcomes: list[Outcome], seconds: float) -> Summary:
    """The run's figures (peak rise per input byte: the largest peak rise over the input's
    size, among inputs of :data:`RATIO_MIN_BYTES` or more)."""
    by = {k: sum(o.outcome == k for o in outcomes) for k in ("read", "refused", "crash", "hang")}
    times = np.array([o.seconds for o in outcomes if o.outcome != "hang"] or [math.nan])
    measured = [o for o in outcomes if o.peak_bytes >= 0]
    peaks = np.array([o.peak_bytes for o in measured] or [0])
    # per byte: over the inputs of RATIO_MIN_BYTES or more (a 100-byte file's 1 MB of working
    # set says nothing of what a file makes the reader allocate)
    big = [o for o in measured if o.size >= RATIO_MIN_BYTES]
    ratio = max((o.peak_bytes / o.size for o in big), default=0.0)
    return Summary(
        reader=reader,
        inputs=len(outcomes),
        read=by["read"],
        refused=by["refused"],
        crashes=by["crash"],
        hangs=by["hang"],
        slowest_s=float(np.nanmax(times)),
        median_s=float(np.nanmedian(times)),
        peak_rise_max_mib=float(peaks.max() / 2**20),
        peak_rise_per_input_byte_max=float(ratio),
        largest_input_mib=float(max(o.size for o in outcomes) / 2**20) if outcomes else 0.0,
        seconds=seconds,
    )


def failing(reader: str, message: str) -> Callable[[bytes], bool]:
    """For :func:`fuzz.mutate.minimise`: whether bytes still crash with the same error type
    (the text up to the first colon), read in this process."""
    kind = message.split(":", 1)[0]

    def fails(blob: bytes) -> bool:
        with tempfile.TemporaryDirectory(dir=_scratch_root()) as d:
            path = Path(d) / f"m{SUFFIX[reader]}"
            path.write_bytes(blob)
            outcome, msg, _, _ = check(path)
        return outcome == "crash" and msg.split(":", 1)[0] == kind

    return fails


__all__ = ["SEEDS", "Outcome", "Summary", "check", "failing", "run", "summarise"]
