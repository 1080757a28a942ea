"""Reader speed on an hour of 400 Hz data, beside pymavlink and mcap_ros2 measured the same way.

Run on purpose (not a test):  python benchmarks/bench_readers.py [--duration 3600]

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
import tempfile
import time
from pathlib import Path

from timing import best

from replay.formats import ros2_cdr
from replay.formats.dataflash_bulk import scan_dataflash
from replay.formats.mavlink_bulk import decode_tlog
from replay.formats.mcap_bulk import scan_mcap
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bench_synthetic(args.duration, Path(tmp))
        bench_dataflash(Path(tmp))
    bench_ulog()


if __name__ == "__main__":
    main()
