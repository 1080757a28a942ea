"""The whole insreplay job on an hour of 400 Hz data, stage by stage.

Run on purpose (not a test):  python benchmarks/bench_cli.py [--duration 3600]

A synthetic flight (default 1 h, VN-100, experiment 2's outages) is written once as a tlog into
a temporary folder; then, timed one after the other as ``insreplay LOG --smooth -o OUT.rrd
--export OUT.parquet`` runs them: reading, the replay (loose filter, RTS smoother and the
separate scheme, with their errors against truth), the rerun recording and the Parquet export,
with the recording's size. A first untimed replay loads numba's cache.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from timing import paper_flight

from replay.export import write_export
from replay.formats.tlog import write_tlog
from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log
from replay.recording import recording_id, write_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    args = parser.parse_args()
    spec, flight = paper_flight(args.duration)
    config = ReplayConfig(spec=spec, smooth=True)
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "flight.tlog"
        write_tlog(log_path, flight)
        replay_log(read_log(log_path).between(0.0, 60.0), config)  # numba cache
        stages = []
        t0 = time.perf_counter()
        log = read_log(log_path)
        stages.append(("read the tlog", time.perf_counter() - t0))
        t0 = time.perf_counter()
        result = replay_log(log, config, name=str(log_path))
        stages.append(("replay: loose + smoother + separate", time.perf_counter() - t0))
        rrd = Path(tmp) / "flight.rrd"
        t0 = time.perf_counter()
        write_recording(result, log, rrd, recording_id(log_path, repr(config)))
        stages.append(("rerun recording", time.perf_counter() - t0))
        t0 = time.perf_counter()
        write_export(result, Path(tmp) / "flight.parquet")
        stages.append(("Parquet export", time.perf_counter() - t0))
        size = rrd.stat().st_size
    n = flight.imu.t.size
    print(f"{args.duration:g} s flight, {n} IMU samples")
    for label, seconds in stages:
        print(f"  {label:38s} {seconds:7.2f} s {seconds / n * 1e9:7.0f} ns per IMU sample")
    total = sum(s for _, s in stages)
    print(f"  {'total':38s} {total:7.2f} s; recording {size / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
