"""Strapdown and separate-scheme speed on one core, in IMU steps per second.

Run on purpose (not a test):  python benchmarks/bench_ins.py [--duration 3600]
A synthetic flight (default 1 h at 400 Hz, VN-100) is simulated once; then the best of three:
the mechanization alone (numba recursion over the whole flight), and the separate scheme with
baro height at 10 Hz and 0.2 Hz restarts, with and without the receiver Kalman filter.
"""

from __future__ import annotations

import argparse
import time

from timing import best

from replay.initial import initial_state
from replay.separate import SeparateOptions, run_separate
from replay.specs import load_spec
from replay.strapdown import mechanize
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    args = parser.parse_args()
    spec = load_spec("vn100")
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=1, duration_s=args.duration, outages=EXPERIMENTS[2]),
    )
    start, _ = initial_state(flight, "truth", t0=0.0)
    n = flight.imu.t.size
    mechanize(flight.imu, start)  # compile / load the numba cache
    seconds = best(lambda: mechanize(flight.imu, start))
    print(f"{args.duration:g} s flight, {n} IMU samples")
    print(
        f"  {'mechanization':34s} {seconds:7.3f} s {n / seconds / 1e6:6.2f} M steps/s "
        f"{seconds / n * 1e9:6.0f} ns/step"
    )
    for options in (
        SeparateOptions(height_source="baro", restart_hz=10.0),
        SeparateOptions(height_source="baro", restart_hz=0.2),
        SeparateOptions(height_source="gnss", restart_hz=10.0, receiver_kf=True),
    ):
        seconds = best(lambda o=options: run_separate(flight, start, spec, o, undulation_m=17.0))
        print(
            f"  {options.label():34s} {seconds:7.3f} s {n / seconds / 1e6:6.2f} M steps/s "
            f"{seconds / n * 1e9:6.0f} ns/step"
        )

    bench_loose(spec, args.duration, min(args.duration, 300.0))


def bench_loose(spec, duration: float, smoother_span: float) -> None:
    """The loose filter (baro 100 Hz, GNSS 10 Hz), compiled, over ``duration`` s; the RTS
    smoother over ``smoother_span`` s (its node storage runs the Python loop)."""
    import numpy as np

    from replay.loose import LooseOptions, run_loose
    from replay.smoother import smooth
    from synth.montecarlo import loose_start

    for span, store in ((duration, False), (smoother_span, True)):
        flight = simulate(load_scenario("paper"), spec, SimulationConfig(seed=1, duration_s=span))
        start, init = loose_start(flight, spec, "baro", np.random.default_rng(1))
        m = flight.imu.t.size

        def once(flight=flight, start=start, init=init, store=store):
            return run_loose(
                flight,
                start,
                spec,
                init,
                LooseOptions(height_source="baro"),
                baro_offset_m=17.0,
                store_smoother=store,
            )

        if not store:
            once()  # compile / load the numba cache
            seconds = best(once, 2)
            print(
                f"  {f'loose/baro compiled ({span:g} s)':34s} {seconds:7.3f} s "
                f"{m / seconds / 1e6:6.3f} M steps/s {seconds / m * 1e9:6.0f} ns/step"
            )
            continue
        result = once()
        t0 = time.perf_counter()
        smooth(result)
        seconds = time.perf_counter() - t0
        nodes = len(result.diagnostics.p_plus)
        print(
            f"  {f'RTS smoother ({span:g} s)':34s} {seconds:7.3f} s {m / seconds / 1e6:6.3f} M "
            f"steps/s {seconds / m * 1e9:6.0f} ns/step; {nodes} nodes, "
            f"{nodes * 3 * 22 * 22 * 8 / 1e6 / span * 3600:.0f} MB per hour of storage"
        )


if __name__ == "__main__":
    main()
