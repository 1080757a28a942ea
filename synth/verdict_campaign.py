"""The Monte Carlo that fixes ``replay.verdict``'s thresholds, on the paper flight.

``python -m synth.verdict_campaign --seeds 30`` simulates each seed of both experiments
(``synth.simulate.EXPERIMENTS``) with the vn100 spec and replays both schemes with both height
sources, as ``insreplay`` does (``ReplayConfig.for_log``), with the filter believing:

- ``matched``: the data's spec;
- ``over``: every noise sigma of the spec 1/3 of the data's (:func:`scaled_noise`): the filter
  believes its sensors 3x better than they are;
- ``over_spec``: as ``over``, with ``--gnss-accuracy spec`` (the receiver's reported accuracy
  ignored): under the default ``max`` the receiver's accuracy, which is the data's, sets the
  GNSS sigmas, so ``over`` mis-tunes only the IMU, the baro and the magnetometer;
- ``under``: every noise sigma 3x the data's;
- ``step``: the data's spec, on a flight whose GNSS positions jump 100 m north at 60 s and
  stay there (the truth does not);
- ``gyro``: the data's spec, on a flight whose gyros carry an unmodelled bias of 1 deg/s per
  axis.

It prints, per case, scheme and height source, the fraction of runs per verdict and the
distribution (median [min-max]) of each statistic. Importable without side effects; each run
is a pure function of (seed, experiment, case).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence

import numpy as np

from replay.flightlog import FlightLog
from replay.pipeline import ReplayConfig, replay_log
from replay.specs import GaussMarkovSpec, SensorSpec, load_spec
from replay.verdict import DEFAULT_THRESHOLDS, Thresholds, Verdict, verdict_of
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

CASES = ("matched", "over", "over_spec", "under", "step", "gyro")
STEP_M, STEP_T = 100.0, 60.0
GYRO_BIAS_RADPS = math.radians(1.0)


def scaled_noise(spec: SensorSpec, factor: float) -> SensorSpec:
    """``spec`` with every noise sigma (biases, drifts, white noise, baro, GNSS, magnetometer)
    multiplied by ``factor``; the correlation times and rates kept."""

    def gm(g: GaussMarkovSpec) -> GaussMarkovSpec:
        return dataclasses.replace(g, sigma=g.sigma * factor)

    def triad(s):
        return dataclasses.replace(
            s,
            bias_sigma=s.bias_sigma * factor,
            drift=gm(s.drift),
            noise_density=s.noise_density * factor,
        )

    imu = dataclasses.replace(spec.imu, accel=triad(spec.imu.accel), gyro=triad(spec.imu.gyro))
    baro = dataclasses.replace(
        spec.baro,
        dynamic_error=gm(spec.baro.dynamic_error),
        noise_sigma_m=spec.baro.noise_sigma_m * factor,
    )
    g = spec.gnss
    gnss = dataclasses.replace(
        g,
        position_sv_sigma_m=g.position_sv_sigma_m * factor,
        position_gm=gm(g.position_gm),
        velocity_sys_sigma_mps=g.velocity_sys_sigma_mps * factor,
        velocity_gm=gm(g.velocity_gm),
    )
    mag = spec.mag
    if mag is not None:
        mag = dataclasses.replace(
            mag, noise_sigma=mag.noise_sigma * factor, hard_iron_sigma=mag.hard_iron_sigma * factor
        )
    return dataclasses.replace(
        spec, name=f"{spec.name}x{factor:g}", imu=imu, baro=baro, gnss=gnss, mag=mag
    )


def with_gnss_step(flight: FlightLog, step_m: float = STEP_M, t_step: float = STEP_T) -> FlightLog:
    """The flight with its GNSS latitudes ``step_m`` further north from ``t_step`` on."""
    from replay import earth

    g = flight.gnss
    r_n, _ = earth.radii(g.lat)
    lat = np.where(g.t >= t_step, g.lat + step_m / (r_n + g.height_m), g.lat)
    return dataclasses.replace(flight, gnss=dataclasses.replace(g, lat=lat))


def with_gyro_bias(flight: FlightLog, bias_radps: float = GYRO_BIAS_RADPS) -> FlightLog:
    """The flight with ``bias_radps`` added to each gyro axis."""
    imu = flight.imu
    return dataclasses.replace(flight, imu=dataclasses.replace(imu, gyro_b=imu.gyro_b + bias_radps))


def case_flight(flight: FlightLog, spec: SensorSpec, case: str) -> tuple[FlightLog, SensorSpec]:
    """(the flight the schemes see, the spec they believe) of one case."""
    if case == "matched":
        return flight, spec
    if case in ("over", "over_spec"):
        return flight, scaled_noise(spec, 1.0 / 3.0)
    if case == "under":
        return flight, scaled_noise(spec, 3.0)
    if case == "step":
        return with_gnss_step(flight), spec
    if case == "gyro":
        return with_gyro_bias(flight), spec
    raise ValueError(f"case must be one of {CASES}")


def run_case(
    flight: FlightLog,
    spec: SensorSpec,
    case: str,
    height: str,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> dict[str, Verdict]:
    """Both schemes on one case of one flight: {scheme key: Verdict}."""
    seen, believed = case_flight(flight, spec, case)
    accuracy = "spec" if case == "over_spec" else "max"
    config = ReplayConfig.for_log(seen, spec=believed, height_source=height, gnss_accuracy=accuracy)
    result = replay_log(seen, config)
    return {
        key: verdict_of(s, result.reference.kind, thresholds) for key, s in result.schemes.items()
    }


def run_seed(
    seed: int,
    experiment: int,
    cases: Sequence[str] = CASES,
    heights: Sequence[str] = ("baro", "gnss"),
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> list[tuple[int, int, str, str, str, Verdict]]:
    """One simulated flight, every case and height: (seed, experiment, case, height, scheme,
    Verdict) rows."""
    spec = load_spec("vn100")
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], experiment=experiment),
    )
    rows = []
    for case in cases:
        for h in heights:
            for key, v in run_case(flight, spec, case, h, thresholds).items():
                rows.append((seed, experiment, case, h, key, v))
    return rows


def _dist(x: Sequence[float]) -> str:
    a = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return "-"
    return f"{np.median(a):.3g} [{a.min():.3g}-{a.max():.3g}]"


def report(rows: Sequence[tuple[int, int, str, str, str, Verdict]]) -> str:
    """Per (case, experiment, height, scheme): the verdicts' fractions and the statistics'
    distributions (median [min-max] over runs)."""
    groups: dict[tuple, list[Verdict]] = {}
    for _, exp, case, h, key, v in rows:
        groups.setdefault((case, exp, h, key), []).append(v)
    lines = []
    for (case, exp, h, key), vs in groups.items():
        counts = {}
        for v in vs:
            counts[v.value] = counts.get(v.value, 0) + 1
        frac = ", ".join(f"{k} {c}/{len(vs)}" for k, c in sorted(counts.items()))
        lines.append(f"{case:8s} exp {exp} {h:4s} {key:8s}: {frac}")
        kinds = sorted({k.kind for v in vs for k in v.kinds})
        for kind in kinds:
            ks = [k for v in vs for k in v.kinds if k.kind == kind]
            lines.append(
                f"    {kind:14s} NIS/expected {_dist([k.ratio for k in ks])}, expected "
                f"{_dist([k.expected_nis for k in ks])} of {_dist([k.rows for k in ks])} rows, "
                f"rejected {_dist([k.rejected_fraction for k in ks])}"
            )
        lines.append(
            f"    NEES/3 {_dist([v.nees / 3 if v.nees is not None else None for v in vs])}, "
            f"resets {_dist([v.resets if v.resets is not None else None for v in vs])}"
        )
        odd = [v for v in vs if v.value != vs[0].value]
        for v in odd[:2]:
            lines.append(f"    e.g. {v.value}: {'; '.join(v.reasons)}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m synth.verdict_campaign", description=__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    parser.add_argument("--out", help="also write one JSON line per run and scheme here")
    args = parser.parse_args(argv)
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for exp in EXPERIMENTS:
            rows += run_seed(seed, exp, args.cases)
    print(report(rows))
    if args.out:
        import json

        with open(args.out, "w") as f:
            for seed, exp, case, h, key, v in rows:
                line = {"seed": seed, "experiment": exp, "case": case, "height": h}
                f.write(json.dumps({**line, "scheme": key, **v.as_dict()}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
