"""Shared by the benchmark scripts: best-of-n wall time."""

from __future__ import annotations

import time
from collections.abc import Callable


def best(fn: Callable[[], object], repeat: int = 3) -> float:
    """Best wall time of ``repeat`` calls, s (the first call also warms numba's cache)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def paper_flight(duration_s: float):
    """The benchmarks' flight: the paper scenario flown for ``duration_s`` (VN-100, seed 1,
    experiment 2's outages); returns (spec, FlightLog)."""
    from replay.specs import load_spec
    from synth.scenario import load_scenario
    from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

    spec = load_spec("vn100")
    config = SimulationConfig(seed=1, duration_s=duration_s, outages=EXPERIMENTS[2])
    return spec, simulate(load_scenario("paper"), spec, config)
