"""Strapdown and separate-scheme speed on one core, in IMU steps per second.

Run on purpose (not a test):  python benchmarks/bench_ins.py [--duration 3600]
A synthetic flight (default 1 h at 400 Hz, VN-100) is simulated once; then the best of three:
the mechanization alone (numba recursion over the whole flight), and the separate scheme with
baro height at 10 Hz and 0.2 Hz restarts, with and without the receiver Kalman filter; then
the loose filter (10 Hz epochs, and an epoch per baro sample), with the smoother's node storage,
and the RTS backward pass with its storage per hour.
"""

from __future__ import annotations

import argparse

from timing import best, paper_flight

from replay.initial import initial_state
from replay.separate import SeparateOptions, run_separate
from replay.strapdown import mechanize


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    args = parser.parse_args()
    spec, flight = paper_flight(args.duration)
    start, _ = initial_state(flight, "exact", t0=0.0)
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

    bench_loose(spec, flight)


def bench_loose(spec, flight) -> None:
    """The loose filter (baro 100 Hz batched into 10 Hz epochs, GNSS 10 Hz) alone and storing
    the smoother's nodes, the RTS backward pass with its storage per hour of flight, and the
    per-sample variant (an epoch at every baro sample) for comparison."""
    import numpy as np

    from replay.loose import LooseOptions, run_loose
    from replay.smoother import smooth
    from synth.campaign import loose_start

    start, init = loose_start(flight, spec, "baro", np.random.default_rng(1))
    m = flight.imu.t.size
    hours = (flight.imu.t[-1] - flight.imu.t[0]) / 3600.0

    def once(store=False, interval=0.1):
        return run_loose(
            flight,
            start,
            spec,
            init,
            LooseOptions(height_source="baro", update_interval_s=interval),
            baro_offset_m=17.0,
            store_smoother=store,
        )

    def line(label, seconds, extra=""):
        print(
            f"  {label:34s} {seconds:7.3f} s {m / seconds / 1e6:6.3f} M steps/s "
            f"{seconds / m * 1e9:6.0f} ns/step{extra}"
        )

    once()  # compile / load the numba cache
    line("loose/baro, 10 Hz epochs", best(once, 2))
    line("loose/baro, epoch per baro sample", best(lambda: once(interval=0.0), 1))
    result = once(store=True)
    line("loose/baro, storing smoother nodes", best(lambda: once(store=True), 1))
    nodes = result.diagnostics.smoother
    smooth(result)  # compile / load the cache
    line(
        "RTS smoother, one thread",
        best(lambda: smooth(result), 2),
        f"; {nodes.x_plus.shape[0]} nodes, {nodes.nbytes / 1e9 / hours:.2f} GB per hour",
    )
    line("RTS smoother, gains a block ahead", best(lambda: smooth(result, parallel=True), 2))


if __name__ == "__main__":
    main()
