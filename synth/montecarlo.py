"""Monte Carlo campaigns of the paper flight: simulate seeds, run schemes, summarise accuracy.

``python -m synth.montecarlo separate --seeds 30`` reproduces SPEC.md's Table 1 set-up for the
separate scheme: both experiments, GNSS or baro height, restart 10 or 0.2 Hz, with and without
the receiver Kalman filter; it prints ensemble RMS, median per-run RMS and its 5-95 % range of
height, horizontal position and velocity, beside the paper's single-run heights.

Each run is a pure function of (seed, experiment, options) returning sums of squared errors, so
a campaign can later be spread with Dask (``run_one`` pickles; no global state).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from replay.initial import initial_state
from replay.metrics import QUANTITIES, Summary, errors, summarise
from replay.separate import SeparateOptions, run_separate
from replay.specs import SensorSpec, load_spec
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

#: SPEC.md Table 1, height error RMS (m), separate scheme: (height source, restart Hz) -> m
PAPER_SEPARATE = {
    ("gnss", 10.0): 0.73,
    ("gnss", 0.2): 2.9,
    ("baro", 10.0): 1.67,
    ("baro", 0.2): 2.59,
}


@dataclass(frozen=True)
class RunResult:
    """Sums of squared errors and sample counts of one run, per quantity."""

    seed: int
    experiment: int
    scheme: str
    sq_sums: dict[str, float]
    counts: dict[str, int]


def run_separate_configs(
    seed: int, experiment: int, configs: Sequence[SeparateOptions], spec: SensorSpec
) -> list[RunResult]:
    """Simulate one seed of the paper flight and run every configuration on it."""
    flight = simulate(
        load_scenario("paper"), spec, SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment])
    )
    undulation = float(flight.metadata["geoid_undulation_m"])
    start, _ = initial_state(flight, "truth", t0=float(flight.truth.t[0]))
    out = []
    for options in configs:
        sol = run_separate(flight, start, spec, options, undulation_m=undulation)
        err = errors(sol.nav, flight.truth)
        sq, n = {}, {}
        for q in QUANTITIES:
            x = getattr(err, q)
            x = x[np.isfinite(x)]
            sq[q], n[q] = float(np.sum(x**2)), int(x.size)
        out.append(RunResult(seed, experiment, options.label(), sq, n))
    return out


def separate_configs() -> list[SeparateOptions]:
    """Table 1's four configurations, without and with the receiver filter."""
    return [
        SeparateOptions(height_source=h, restart_hz=hz, receiver_kf=kf)
        for h in ("gnss", "baro")
        for hz in (10.0, 0.2)
        for kf in (False, True)
    ]


def summarise_runs(results: Sequence[RunResult]) -> dict[tuple[int, str], dict[str, Summary]]:
    """Per (experiment, scheme): a Summary per quantity."""
    groups: dict[tuple[int, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.experiment, r.scheme), []).append(r)
    return {
        key: {
            q: summarise([r.sq_sums[q] for r in runs], [r.counts[q] for r in runs])
            for q in QUANTITIES
        }
        for key, runs in groups.items()
    }


def format_table(table: dict[tuple[int, str], dict[str, Summary]]) -> str:
    """The campaign as a text table (ensemble RMS, median per-run RMS [5-95 %])."""
    lines = [
        "exp  scheme                      paper h | height m: ensemble  median [5-95 %]"
        "      | horizontal m: ensemble median | velocity m/s: ensemble median"
    ]
    for (exp, scheme), s in sorted(table.items()):
        parts = scheme.split("/")
        paper = PAPER_SEPARATE.get((parts[1], float(parts[2].removesuffix("Hz"))))
        h, p, v = s["height_m"], s["horizontal_m"], s["velocity_mps"]
        lines.append(
            f"{exp:3d}  {scheme:26s} {paper if paper is not None else float('nan'):6.2f} | "
            f"{h.ensemble_rms:8.2f} {h.median_rms:7.2f} [{h.p05_rms:5.2f}-{h.p95_rms:5.2f}] | "
            f"{p.ensemble_rms:8.2f} {p.median_rms:7.2f} | {v.ensemble_rms:8.3f} {v.median_rms:7.3f}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m synth.montecarlo", description=__doc__)
    parser.add_argument("scheme", choices=["separate"])
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--first-seed", type=int, default=1)
    args = parser.parse_args(argv)
    spec = load_spec("vn100")
    configs = separate_configs()
    results = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for experiment in (1, 2):
            results.extend(run_separate_configs(seed, experiment, configs, spec))
    print(
        f"separate scheme, paper flight, {args.seeds} seeds ({args.first_seed}.."
        f"{args.first_seed + args.seeds - 1}), vn100 spec, initial state from truth, "
        f"baro low-pass {configs[0].baro_lowpass_hz} Hz"
    )
    print(format_table(summarise_runs(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
