"""Reader speed on an hour of 400 Hz data, beside pymavlink and mcap_ros2 measured the same way.

Run on purpose (not a test):  python benchmarks/bench_readers.py [--duration 3600]
                              python benchmarks/bench_readers.py --mcap F.mcap --tlog F.tlog

The headline: ``read_log`` (file -> FlightLog) on the MCAP and on the tlog, in messages/s (all
messages of the file over the best wall time of three reads) and the peak RSS of a fresh
process that reads the log once. Given files (``--mcap``, ``--tlog``) are read as they are;
otherwise a synthetic flight of ``--duration`` s is written first (``--readers-only``: that
headline alone, without the container scans, the stock readers, DataFlash and ULog).

For MCAP and tlog a synthetic flight (default 1 h) is written once into a temporary folder, then:
- ``read_log`` end to end (file -> FlightLog of every stream), IMU messages/s and all messages/s;
- the container scan alone (``scan_mcap`` / ``decode_tlog``);
- the stock per-message decoders over a prefix of the same file: ``mcap_ros2``'s
  ``read_ros2_messages`` and pymavlink's ``recv_match`` loop, in messages/s.
For DataFlash: each real log in ../shared/realdata (when present) and one large log made by
repeating a real log's messages, ``read_log`` and ``scan_dataflash`` against pymavlink's
``DFReader`` ``recv_msg`` loop. For ULog: each real log's ``read_log`` and ``decode_ulog``
against pyulog reading every topic.
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from timing import best

from replay.formats import ros2_cdr
from replay.formats.dataflash_bulk import scan_dataflash
from replay.formats.mavlink_bulk import decode_tlog
from replay.formats.mcap_bulk import decode_mcap, mapped_file, scan_mcap
from replay.formats.mcap_log import write_mcap
from replay.formats.tlog import write_tlog
from replay.logs import read_log
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
BASELINE_MESSAGES = 200_000


def _row(label: str, n: int, seconds: float, n_imu: int | None = None) -> None:
    imu = f"{n_imu / seconds:12,.0f}" if n_imu is not None else " " * 12
    print(f"  {label:44s} {n:10d} msgs {seconds:8.3f} s {n / seconds:12,.0f} msg/s {imu} IMU/s")


def _pymavlink_rate(path: Path, limit: int) -> tuple[int, float]:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    t0 = time.perf_counter()
    n = 0
    while n < limit and conn.recv_match(blocking=False) is not None:
        n += 1
    return n, time.perf_counter() - t0


def _mcap_ros2_rate(path: Path, limit: int) -> tuple[int, float]:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    t0 = time.perf_counter()
    n = sum(1 for _ in itertools.islice(read_ros2_messages(str(path)), limit))
    return n, time.perf_counter() - t0


def _dfreader_rate(path: Path) -> tuple[int, float]:
    import contextlib
    import io

    from pymavlink import DFReader

    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):  # it prints skips
        t0 = time.perf_counter()
        reader = DFReader.DFReader_binary(str(path), zero_time_base=False)
        n = 0
        while reader.recv_msg() is not None:
            n += 1
        return n, time.perf_counter() - t0


def _imu_only(path: Path) -> int:
    """The IMU stream alone, the way the replay needs it first (MCAP: /imu only)."""
    if path.suffix == ".mcap":
        scan = scan_mcap(path.read_bytes(), topics=["/imu"])
        ch = next(iter(scan.channels.values()))
        cols = ros2_cdr.decode_buffer(ch.schema_name, ch.buffer, ch.offsets, ch.lengths)
        return cols["header.stamp_ns"].size
    scan = decode_tlog(path.read_bytes())
    return scan.messages["HIGHRES_IMU"].size


def _messages(path: Path) -> int:
    """Messages in a log (MCAP messages, tlog MAVLink frames), counted without decoding."""
    with mapped_file(path) as data:
        if path.suffix == ".mcap":
            scan = decode_mcap(data, lambda *_: None)
            return sum(c.n_messages for c in scan.channels.values())
        return decode_tlog(data, payloads=()).n_frames


def _fresh_peak_rss_mb(path: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall s) of a new process that imports the reader and reads ``path``
    once (its first read: the compiled kernels are loaded from numba's cache).

    The peak is the process's own high-water mark (``VmHWM`` in ``/proc/self/status``), not
    ``ru_maxrss``: Linux starts a child's ``ru_maxrss`` at what its parent held when it forked
    (measured: 1935 MB for an empty child of a 2 GB parent, whose own mark was 13 MB), and this
    benchmark's process holds the simulated flight."""
    code = (
        "import resource, sys, time\n"
        "from replay.logs import read_log\n"
        "t = time.perf_counter(); read_log(sys.argv[1]); t = time.perf_counter() - t\n"
        "try:\n"
        "    with open('/proc/self/status') as f:\n"
        "        kib = next(int(x.split()[1]) for x in f if x.startswith('VmHWM:'))\n"
        "except (OSError, StopIteration):  # not Linux: the rusage figure\n"
        "    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "print(kib / 1024, t)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], check=True, capture_output=True, text=True
    )
    rss, seconds = out.stdout.split()
    return float(rss), float(seconds)


def bench_read_log(paths: list[Path]) -> None:
    """The headline: read_log msg/s (best of three) and a fresh process's peak RSS."""
    print("read_log (file -> FlightLog), best of 3 reads in one process; peak RSS of a new one:")
    for path in paths:
        n = _messages(path)
        seconds = best(lambda p=path: read_log(p))
        rss, first = _fresh_peak_rss_mb(path)
        print(
            f"  {path.name:24s} {path.stat().st_size / 1e6:6.0f} MB {n:9d} msgs {seconds:7.3f} s "
            f"{n / seconds:12,.0f} msg/s   new process: {first:6.2f} s, peak RSS {rss:5.0f} MB"
        )


def bench_synthetic(duration: float, folder: Path) -> None:
    flight = simulate(
        load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=1, duration_s=duration)
    )
    n_imu = flight.imu.t.size
    for fmt, writer in (("mcap", write_mcap), ("tlog", write_tlog)):
        path = folder / f"flight.{fmt}"
        n_all = writer(path, flight)
        data = path.read_bytes()
        print(f"{fmt}: {duration:g} s flight, {path.stat().st_size / 1e6:.0f} MB, {n_all} messages")
        _row(
            "read_log (file -> FlightLog, all streams)",
            n_all,
            best(lambda p=path: read_log(p)),
            n_imu,
        )
        scan = (lambda d=data: scan_mcap(d)) if fmt == "mcap" else (lambda d=data: decode_tlog(d))
        _row("container scan alone", n_all, best(scan))
        _row("IMU stream alone (scan + decode)", n_imu, best(lambda p=path: _imu_only(p)), n_imu)
        n, seconds = (_mcap_ros2_rate if fmt == "mcap" else _pymavlink_rate)(
            path, BASELINE_MESSAGES
        )
        name = "mcap_ros2 read_ros2_messages" if fmt == "mcap" else "pymavlink recv_match loop"
        _row(f"{name} (first {n} messages)", n, seconds)


def bench_dataflash(folder: Path) -> None:
    if not REALDATA.is_dir():
        print(f"dataflash: {REALDATA} absent, skipped")
        return
    logs = sorted(p for p in REALDATA.iterdir() if p.suffix.lower() == ".bin")
    print("dataflash (real logs):")
    for path in logs:
        data = path.read_bytes()
        n = scan_dataflash(data).n_messages
        _row(f"{path.name}: read_log", n, best(lambda p=path: read_log(p)))
        _row(f"{path.name}: scan_dataflash", n, best(lambda d=data: scan_dataflash(d)))
        _row(f"{path.name}: pymavlink DFReader loop", *_dfreader_rate(path))
    big = folder / "big.bin"
    base = next(p for p in logs if p.name.startswith("sitl_copter_loiter"))  # ends cleanly
    body = base.read_bytes()
    big.write_bytes(body * 14)
    n = scan_dataflash(big.read_bytes()).n_messages
    print(f"dataflash: {base.name} x 14, {big.stat().st_size / 1e6:.0f} MB")
    _row("read_log", n, best(lambda: read_log(big), 2))
    _row("pymavlink DFReader loop", *_dfreader_rate(big))


def bench_ulog() -> None:
    """Each PX4 ULog in ../shared/realdata: ``read_log`` end to end (the bulk decoder
    underneath), the bulk decoder alone on the reader's topics and on every topic, and pyulog
    decoding every topic; with the time an hour of such log takes."""
    if not REALDATA.is_dir():
        print(f"ulog: {REALDATA} absent, skipped")
        return
    from pyulog import ULog

    from replay.formats.ulog import TOPICS
    from replay.formats.ulog_bulk import decode_ulog

    print("ULog (replay.formats.ulog_bulk):")
    for path in sorted(REALDATA.glob("*.ulg")):
        data = path.read_bytes()
        seconds = best(lambda p=path: read_log(p))
        log = read_log(path)
        span = log.imu.t[-1] - log.imu.t[0]
        hot = sum(d.records.size for d in decode_ulog(data, TOPICS).datasets)
        bulk_hot = best(lambda d=data: decode_ulog(d, TOPICS))
        n = sum(d.records.size for d in decode_ulog(data).datasets)
        bulk_all = best(lambda d=data: decode_ulog(d))
        everything = best(lambda p=path: ULog(str(p)))
        print(
            f"  {path.name:32s} read_log {seconds:6.3f} s ({seconds / span * 3600:5.2f} s an hour)"
        )
        _row("decode_ulog, the reader's topics", hot, bulk_hot)
        _row("decode_ulog, every topic", n, bulk_all)
        _row("pyulog ULog, every topic", n, everything)
    _ulog_hour()


def _ulog_hour() -> None:
    """An hour of a simulated flight (IMU 400 Hz) as PX4 logs it: ``read_log``, the bulk
    decoder, and pyulog on the reader's topics (the fixed costs of the short real logs above
    weigh less here)."""
    from replay.formats.ulog import TOPICS, parse_ulog
    from replay.formats.ulog_bulk import decode_ulog
    from replay.formats.ulog_write import encode_ulog, px4_log

    flight = simulate(
        load_scenario("paper"), load_spec("mems"), SimulationConfig(seed=1, duration_s=3600.0)
    )
    data, _ = encode_ulog(px4_log(flight))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hour.ulg"
        path.write_bytes(data)
        hot = sum(d.records.size for d in decode_ulog(data, TOPICS).datasets)
        print(f"ULog: 1 h simulated, IMU 400 Hz, {len(data) / 1e6:.0f} MB")
        _row("read_log (file -> FlightLog)", hot, best(lambda: read_log(path), 2))
        _row("decode_ulog, the reader's topics", hot, best(lambda: decode_ulog(data, TOPICS), 2))
        _row("pyulog (parse_ulog), the reader's topics", hot, best(lambda: parse_ulog(path), 1))


def _write_flight(duration: float, folder: Path) -> list[Path]:
    flight = simulate(
        load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=1, duration_s=duration)
    )
    paths = [folder / "flight.mcap", folder / "flight.tlog"]
    write_mcap(paths[0], flight)
    write_tlog(paths[1], flight)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--mcap", type=Path, help="read this MCAP instead of a synthetic one")
    parser.add_argument("--tlog", type=Path, help="read this tlog instead of a synthetic one")
    parser.add_argument(
        "--readers-only", action="store_true", help="only the read_log headline, msg/s and RSS"
    )
    args = parser.parse_args()
    given = [p for p in (args.mcap, args.tlog) if p is not None]
    if given:
        bench_read_log(given)
        if args.readers_only:
            return
    with tempfile.TemporaryDirectory() as tmp:
        if not given:
            bench_read_log(_write_flight(args.duration, Path(tmp)))
            if args.readers_only:
                return
        bench_synthetic(args.duration, Path(tmp))
        bench_dataflash(Path(tmp))
    bench_ulog()


if __name__ == "__main__":
    main()
