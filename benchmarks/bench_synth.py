"""Synthesizer speed: simulation and log writing, in messages per second.

Run on purpose (not a test):  python benchmarks/bench_synth.py [--durations 150 3600]
Prints, per flight duration: simulation time, and for MCAP and tlog the write time, messages/s
and file size.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from replay.formats.mcap_log import write_mcap
from replay.formats.tlog import write_tlog
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[150.0, 3600.0])
    args = parser.parse_args()
    scenario, spec = load_scenario("paper"), load_spec("vn100")
    print(
        f"{'flight':>8} {'simulate':>9} {'format':>6} {'messages':>9} {'write':>8} "
        f"{'msg/s':>10} {'IMU msg/s':>10} {'size':>8}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for duration in args.durations:
            t0 = time.perf_counter()
            log = simulate(
                scenario,
                spec,
                SimulationConfig(seed=1, outages=EXPERIMENTS[2], duration_s=duration),
            )
            t_sim = time.perf_counter() - t0
            for fmt, writer in (("mcap", write_mcap), ("tlog", write_tlog)):
                path = Path(tmp) / f"bench.{fmt}"
                t0 = time.perf_counter()
                n = writer(path, log)
                t_write = time.perf_counter() - t0
                print(
                    f"{duration:7.0f}s {t_sim:8.2f}s {fmt:>6} {n:9d} {t_write:7.2f}s "
                    f"{n / t_write:10,.0f} {log.imu.t.size / t_write:10,.0f} "
                    f"{path.stat().st_size / 1e6:6.1f}MB"
                )


if __name__ == "__main__":
    main()
