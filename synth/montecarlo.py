"""Monte Carlo campaigns of the paper flight: simulate seeds, run schemes, summarise accuracy.

``python -m synth.montecarlo separate --seeds 30`` reproduces the paper's Table 1 set-up for the
separate scheme: both experiments, GNSS or baro height, restart 10 or 0.2 Hz, with and without
the receiver Kalman filter; it prints ensemble RMS, median per-run RMS and its 5-95 % range of
height, horizontal position and velocity, beside the paper's single-run heights, and the
consistency of the scheme's own sigma (position NEES, fraction within 3 sigma per NED axis).
As in the paper the INS is not restarted while GNSS is out; ``--baro-in-outages`` restarts the
height from the baro there too (``SeparateOptions.baro_during_outage``), and the header says
which.

Each run of either scheme is ``replay.pipeline.replay_log`` on the simulated flight with the
command's defaults, so that a run's figures are those of ``insreplay`` on the flight that
``inssynth --experiment E --seed S`` writes: the same start (at the first fix, the attitude drawn
from the stream of the seed and experiment: ``replay.initial.start_from_truth``), the same baro
datum and the same 10 Hz judging grid.

Each run is a pure function of (seed, experiment, options) returning sums of squared errors, so
a campaign can later be spread with Dask (``run_separate_configs`` and ``run_loose_one``
pickle; no global state).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import FlightLog
from replay.initial import HEADING_SIGMA_RAD, TILT_SIGMA_RAD
from replay.metrics import (
    QUANTITIES,
    Summary,
    consistency,
    scalar_errors,
    summarise,
)
from replay.pipeline import JUDGING_RATE_HZ, ReplayConfig, replay_log
from replay.separate import SeparateOptions
from replay.specs import SensorSpec, load_spec
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

FloatArray = NDArray[np.float64]

#: the paper's Table 1, height error RMS (m), separate scheme: (height source, restart Hz) -> m
PAPER_SEPARATE = {
    ("gnss", 10.0): 0.73,
    ("gnss", 0.2): 2.9,
    ("baro", 10.0): 1.67,
    ("baro", 0.2): 2.59,
}


@dataclass(frozen=True)
class RunResult:
    """Sums of squared errors and sample counts of one run, per quantity; the position
    errors normalised by the scheme's sigma: the sum of their squares over the three axes (NEES)
    and the count within 3 sigma per NED axis, over ``n_normalised`` samples."""

    seed: int
    experiment: int
    scheme: str
    sq_sums: dict[str, float]
    counts: dict[str, int]
    nees_sum: float = 0.0
    in3: tuple[int, int, int] = (0, 0, 0)
    n_normalised: int = 0


def separate_replay_config(
    flight: FlightLog, options: SeparateOptions, spec: SensorSpec
) -> ReplayConfig:
    """The ReplayConfig ``insreplay FLIGHT --scheme separate --height H --restart-hz HZ
    [--receiver-kf]`` uses (``ReplayConfig.for_log``), for ``options``.

    Raises
    ------
    ValueError
        ``options`` sets more than the replay does (height source, restart rate, receiver
        filter, baro restarts in outages): the Monte Carlo would not be the command's run.
    """
    replayed = SeparateOptions(
        height_source=options.height_source,
        restart_hz=options.restart_hz,
        receiver_kf=options.receiver_kf,
        baro_during_outage=options.baro_during_outage,
    )
    if replayed != options:
        raise ValueError(
            f"the replay runs the separate scheme as {replayed!r}, not {options!r}: only the "
            "height source, restart rate, receiver filter and baro in outages can be chosen"
        )
    return ReplayConfig.for_log(
        flight,
        spec=spec,
        schemes=("separate",),
        height_source=options.height_source,
        restart_hz=options.restart_hz,
        receiver_kf=options.receiver_kf,
        baro_during_outage=options.baro_during_outage,
    )


def separate_run_result(
    flight: FlightLog,
    options: SeparateOptions,
    spec: SensorSpec,
    seed: int,
    experiment: int,
) -> RunResult:
    """One configuration on one flight, as ``insreplay`` runs and judges it
    (``replay.pipeline.replay_log`` with :func:`separate_replay_config`): the start at the first
    fix (``replay.initial.start_from_truth`` with ``start_rng``), the pipeline's baro datum, the
    errors on the judging grid (``pipeline.JUDGING_RATE_HZ``), the NEES over the grid's rows
    whose sigma is finite and positive (as the command's ``consistency``)."""
    scheme = replay_log(flight, separate_replay_config(flight, options, spec)).schemes["separate"]
    err = scalar_errors(scheme.errors)
    rows = scheme.judged
    sq, n = {}, {}
    for q in QUANTITIES:
        x = getattr(err, q)[rows]
        x = x[np.isfinite(x)]
        sq[q], n[q] = float(np.sum(x**2)), int(x.size)
    e = scheme.errors.position_n[rows]
    sigma = scheme.solution.sigma_position_n[rows]
    ok = np.all(np.isfinite(e) & np.isfinite(sigma) & (sigma > 0), axis=1)
    z = e[ok] / sigma[ok]
    in3 = tuple(int(c) for c in np.sum(np.abs(z) < 3.0, axis=0))
    return RunResult(seed, experiment, scheme.name, sq, n, float(np.sum(z**2)), in3, len(z))


def paper_flight(seed: int, experiment: int, spec: SensorSpec) -> FlightLog:
    """The paper flight of one seed and experiment, as ``inssynth --experiment E --seed S``
    writes it: its metadata hold both, and they seed the start's attitude draw
    (``replay.initial.start_rng``)."""
    return simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], experiment=experiment),
    )


def run_separate_configs(
    seed: int, experiment: int, configs: Sequence[SeparateOptions], spec: SensorSpec
) -> list[RunResult]:
    """Simulate one seed of the paper flight and run every configuration on it as
    ``insreplay`` does (:func:`separate_run_result`)."""
    flight = paper_flight(seed, experiment, spec)
    return [separate_run_result(flight, options, spec, seed, experiment) for options in configs]


def separate_configs(baro_in_outages: bool = False) -> list[SeparateOptions]:
    """Table 1's four configurations, without and with the receiver filter; the height is
    restarted from the baro in GNSS outages only with ``baro_in_outages`` (not the paper's)."""
    return [
        SeparateOptions(
            height_source=h, restart_hz=hz, receiver_kf=kf, baro_during_outage=baro_in_outages
        )
        for h in ("gnss", "baro")
        for hz in (10.0, 0.2)
        for kf in (False, True)
    ]


def consistency_of_runs(results: Sequence[RunResult]) -> dict[tuple[int, str], FloatArray]:
    """Per (experiment, scheme): ``[NEES, in3 N, in3 E, in3 D]`` pooled over the runs'
    samples (NEES of the 3 position axes: 3 when the sigma is right)."""
    groups: dict[tuple[int, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.experiment, r.scheme), []).append(r)
    out = {}
    for key, runs in groups.items():
        n = max(sum(r.n_normalised for r in runs), 1)
        in3 = np.sum([r.in3 for r in runs], axis=0) / n
        out[key] = np.concatenate([[sum(r.nees_sum for r in runs) / n], in3])
    return out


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


def format_table(
    table: dict[tuple[int, str], dict[str, Summary]],
    nees: dict[tuple[int, str], FloatArray] | None = None,
) -> str:
    """The campaign as a text table (ensemble RMS, median per-run RMS [5-95 %]; with ``nees``
    (:func:`consistency_of_runs`) the position NEES and the fractions within 3 sigma N E D)."""
    width = max([26] + [len(scheme) for _, scheme in table])
    lines = [
        f"exp  {'scheme':{width}s}  paper h | height m: ensemble  median [5-95 %]"
        "      | horizontal m: ensemble median | velocity m/s: ensemble median"
        + (" | pos NEES | in 3 sigma N E D" if nees is not None else "")
    ]
    for (exp, scheme), s in sorted(table.items()):
        parts = scheme.split("/")
        paper = PAPER_SEPARATE.get((parts[1], float(parts[2].removesuffix("Hz"))))
        h, p, v = s["height_m"], s["horizontal_m"], s["velocity_mps"]
        line = (
            f"{exp:3d}  {scheme:{width}s} {paper if paper is not None else float('nan'):6.2f} | "
            f"{h.ensemble_rms:8.2f} {h.median_rms:7.2f} [{h.p05_rms:5.2f}-{h.p95_rms:5.2f}] | "
            f"{p.ensemble_rms:8.2f} {p.median_rms:7.2f} | {v.ensemble_rms:8.3f} {v.median_rms:7.3f}"
        )
        if nees is not None:
            c = nees[(exp, scheme)]
            line += f" | {c[0]:8.2f} | {c[1]:.4f} {c[2]:.4f} {c[3]:.4f}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m synth.montecarlo", description=__doc__)
    parser.add_argument("scheme", choices=["separate", "loose"])
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument(
        "--update-interval",
        type=float,
        default=0.1,
        help="loose: filter epoch interval in GNSS outages, s (0: every baro sample)",
    )
    parser.add_argument(
        "--baro-in-outages",
        action="store_true",
        help="separate: restart the height from the baro in GNSS outages too (not the paper's)",
    )
    args = parser.parse_args(argv)
    spec = load_spec("vn100")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.scheme == "loose":
        print(
            f"loose filter, paper flight, {args.seeds} seeds, vn100 spec; start at the first "
            "fix (position/velocity from it, height from the first baro sample or the fix), "
            "attitude truth + N(0, 0.1 deg tilt, 1 deg heading); R inflated for coloured "
            f"noise; gate 99.9 %; epochs every GNSS fix and every {args.update_interval:g} s "
            "in outages (the baro samples since the last epoch update it one by one); "
            "statistics on the 10 Hz grid"
        )
        print(loose_campaign(list(seeds), spec, args.update_interval))
        return 0
    configs = separate_configs(args.baro_in_outages)
    results = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for experiment in (1, 2):
            results.extend(run_separate_configs(seed, experiment, configs, spec))
    in_outages = (
        "baro height restarts in GNSS outages too (--baro-in-outages; not the paper's)"
        if args.baro_in_outages
        else "no restart in GNSS outages (as the paper; --baro-in-outages restarts the baro "
        "height there)"
    )
    print(
        f"separate scheme, paper flight, {args.seeds} seeds ({args.first_seed}.."
        f"{args.first_seed + args.seeds - 1}), vn100 spec, each run as insreplay makes it "
        "(replay.pipeline.replay_log): start at the first fix (position/velocity from it, "
        "height from the first baro sample or the fix), attitude truth + N(0, "
        f"{math.degrees(TILT_SIGMA_RAD):g} deg tilt, {math.degrees(HEADING_SIGMA_RAD):g} deg "
        "heading) drawn from the stream of (seed, experiment) "
        "(replay.initial.start_from_truth, start_rng); the replay's baro datum; baro low-pass "
        f"{configs[0].baro_lowpass_hz} Hz; {in_outages}; statistics on the "
        f"{JUDGING_RATE_HZ:g} Hz judging grid; sigma: a free INS since the last restart from "
        "the spec, from the start's uncertainty (replay.separate.free_ins_sigma)"
    )
    print(format_table(summarise_runs(results), consistency_of_runs(results)))
    return 0


# --- the loosely coupled filter ---------------------------------------------------------------

#: the paper's Table 1 (docs/paper.md), loose scheme height error RMS (m)
PAPER_LOOSE = {"gnss": 0.6, "baro": 0.57}


def loose_start(flight, spec: SensorSpec, height_source: str, rng: np.random.Generator):
    """The start ``insreplay`` takes on a log with truth (``replay.initial.start_from_truth``),
    with a given draw stream; returns (start, InitialUncertainty)."""
    from replay.initial import start_from_truth
    from replay.loose import InitialUncertainty

    undulation = float(flight.metadata["geoid_undulation_m"])
    start, report = start_from_truth(
        flight, spec, height_source, rng, undulation_m=0.0, baro_offset_m=undulation
    )
    init = InitialUncertainty(
        report.sigma_position_m,
        report.sigma_height_m,
        report.sigma_velocity_mps,
        report.sigma_tilt_rad,
        report.sigma_heading_rad,
    )
    return start, init


def run_loose_one(
    seed: int,
    experiment: int,
    height_source: str,
    spec: SensorSpec,
    update_interval_s: float = 0.1,
) -> dict:
    """One loose-filter run, as ``insreplay`` makes it (``replay.pipeline.replay_log`` with the
    command's defaults: the same start, datum and judging grid): squared-error sums, predicted
    variances, NEES, convergence."""
    from replay.error_model import ACC_BIAS
    from replay.pipeline import ReplayConfig, replay_log

    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=seed, outages=EXPERIMENTS[experiment], experiment=experiment),
    )
    config = ReplayConfig.for_log(
        flight,
        spec=spec,
        schemes=("loose",),
        smooth=True,
        height_source=height_source,
        update_interval_s=update_interval_s,
    )
    replayed = replay_log(flight, config)
    start_t = replayed.start_t
    smoothed = replayed.schemes["loose_smoothed"]
    se_s = smoothed.errors
    err_s, phi_s = scalar_errors(se_s), se_s.misalignment_n
    sigma_s = smoothed.solution.sigma_position_n
    loose = replayed.schemes["loose"]
    sol, diag, se = loose.solution, loose.diagnostics, loose.errors
    err = scalar_errors(se)
    phi, e_ned = se.misalignment_n, se.position_n
    tilt = np.hypot(phi[:, 0], phi[:, 1])
    heading = np.abs(phi[:, 2])
    within = consistency(
        np.column_stack([se.position_n, se.velocity_n, se.misalignment_n]),
        np.column_stack([sol.sigma_position_n, sol.sigma_velocity_n, loose.sigma_attitude_n]),
    ).within_3sigma
    sig = sol.sigma_position_n
    nees = np.sum((e_ned / sig) ** 2, axis=1)
    out = {
        "sq": {
            "height_m": np.sum(err.height_m**2),
            "horizontal_m": np.sum(err.horizontal_m**2),
            "velocity_mps": np.sum(err.velocity_mps**2),
            "tilt_deg": np.sum(np.degrees(tilt) ** 2),
            "heading_deg": np.sum(np.degrees(heading) ** 2),
        },
        "pred": {
            "height_m": np.sum(sig[:, 2] ** 2),
            "horizontal_m": np.sum(sig[:, 0] ** 2 + sig[:, 1] ** 2),
        },
        "sq_smoothed": {
            "height_m": np.sum(err_s.height_m**2),
            "horizontal_m": np.sum(err_s.horizontal_m**2),
            "velocity_mps": np.sum(err_s.velocity_mps**2),
            "tilt_deg": np.sum(np.degrees(np.hypot(phi_s[:, 0], phi_s[:, 1])) ** 2),
            "heading_deg": np.sum(np.degrees(phi_s[:, 2]) ** 2),
        },
        "pred_smoothed": {
            "height_m": np.sum(sigma_s[:, 2] ** 2),
            "horizontal_m": np.sum(sigma_s[:, 0] ** 2 + sigma_s[:, 1] ** 2),
        },
        "n": int(err.t.size),
        "n_smoothed": int(err_s.t.size),
        "nees_sum": float(np.sum(nees)),
        "in3sigma_height": float(np.mean(np.abs(e_ned[:, 2]) < 3 * sig[:, 2])),
        "within_3sigma": within,
        "rejected": dict(diag.rejected),
        "resets": diag.resets,
        "rms": dict(loose.accuracy.rms),
    }
    # vertical accelerometer bias: converged when the filter's sigma of the body-z bias first
    # drops below half its initial value (a rule on the covariance, not on one realisation)
    sigma_bz = diag.sigma[:, ACC_BIAS][:, 2]
    below = np.nonzero(sigma_bz < 0.5 * spec.imu.accel.bias_sigma)[0]
    out["bz_converged_s"] = float(diag.t[below[0]] - start_t) if below.size else float("nan")
    # ... and on the estimate: the time after which the body-z bias + drift estimate stays within
    # half the initial sigma of the truth for the rest of the flight
    est = diag.sensor_errors
    est_z = est[:, 2] + est[:, 5]
    se = flight.sensor_errors
    true_z = np.interp(diag.t, se.t, se.accel_bias_b[:, 2] + se.accel_drift_b[:, 2])
    outside = np.nonzero(np.abs(est_z - true_z) >= 0.5 * spec.imu.accel.bias_sigma)[0]
    if outside.size == 0:
        out["bz_settled_s"] = 0.0
    elif outside[-1] + 1 < len(diag.t):
        out["bz_settled_s"] = float(diag.t[outside[-1] + 1] - start_t)
    else:
        out["bz_settled_s"] = float("nan")
    # height error through each outage (experiment 2)
    out["outage_height_sq"] = [
        float(np.sum(err.height_m[(err.t >= a) & (err.t < b)] ** 2)) for a, b in EXPERIMENTS[2]
    ]
    out["outage_n"] = [int(np.sum((err.t >= a) & (err.t < b))) for a, b in EXPERIMENTS[2]]
    return out


def loose_campaign(seeds: Sequence[int], spec: SensorSpec, update_interval_s: float = 0.1) -> str:
    """Both experiments and both height sources over the seeds, as a text report."""
    lines = [
        "exp height paper | height m: ens median [5-95 %] pred | horiz m: ens median pred |"
        " vel m/s | tilt deg | heading deg | NEES pos | h in 3sig | a_z conv s (median)"
    ]
    outages = []
    for experiment in (1, 2):
        for hs in ("baro", "gnss"):
            runs = [run_loose_one(s, experiment, hs, spec, update_interval_s) for s in seeds]
            n_s = sum(r["n_smoothed"] for r in runs)
            n = np.array([r["n"] for r in runs], float)

            def stat(key, runs=runs, n=n):
                s = np.array([r["sq"][key] for r in runs])
                per = np.sqrt(s / n)
                return (
                    math.sqrt(s.sum() / n.sum()),
                    float(np.median(per)),
                    float(np.percentile(per, 5)),
                    float(np.percentile(per, 95)),
                )

            def pred(key, runs=runs, n=n):
                return math.sqrt(sum(r["pred"][key] for r in runs) / n.sum())

            h, hz, v = stat("height_m"), stat("horizontal_m"), stat("velocity_mps")
            tl, hd = stat("tilt_deg"), stat("heading_deg")
            nees = sum(r["nees_sum"] for r in runs) / n.sum()
            smoothed = {
                k: (
                    math.sqrt(sum(r["sq_smoothed"][k] for r in runs) / n_s),
                    math.sqrt(sum(r["pred_smoothed"][k] for r in runs) / n_s)
                    if k in ("height_m", "horizontal_m")
                    else math.nan,
                )
                for k in ("height_m", "horizontal_m", "velocity_mps", "tilt_deg", "heading_deg")
            }
            in3 = float(np.mean([r["in3sigma_height"] for r in runs]))
            conv_all = np.array([r["bz_converged_s"] for r in runs])
            met = np.isfinite(conv_all)
            settled_all = np.array([r["bz_settled_s"] for r in runs])
            settled = (
                f"{np.median(settled_all[np.isfinite(settled_all)]):.1f}"
                if np.isfinite(settled_all).any()
                else "never"
            )
            conv = float(np.median(conv_all[met])) if met.any() else float("nan")
            lines.append(
                f"{experiment:3d} {hs:5s} {PAPER_LOOSE[hs]:5.2f} | {h[0]:5.3f} {h[1]:5.3f} "
                f"[{h[2]:.3f}-{h[3]:.3f}] {pred('height_m'):5.3f} | {hz[0]:5.2f} {hz[1]:5.2f} "
                f"{pred('horizontal_m'):5.2f} | {v[0]:6.3f} | {tl[0]:6.3f} | {hd[0]:6.3f} | "
                f"{nees:5.2f} | {in3:6.4f} | {conv:6.1f}"
            )
            outages.append(
                f"  exp {experiment}, {hs}: smoothed height RMS {smoothed['height_m'][0]:.3f} m "
                f"(predicted {smoothed['height_m'][1]:.3f}), smoothed horizontal RMS "
                f"{smoothed['horizontal_m'][0]:.2f} m (predicted {smoothed['horizontal_m'][1]:.2f})"
                f", velocity {smoothed['velocity_mps'][0]:.3f} m/s, tilt "
                f"{smoothed['tilt_deg'][0]:.3f} deg, heading {smoothed['heading_deg'][0]:.3f} deg"
                f"; a_z sigma halved in {int(met.sum())}/{len(runs)} runs; a_z estimate within "
                f"0.5 sigma0 of the truth for good after {settled} s (median; "
                f"{int(np.isfinite(settled_all).sum())}/{len(runs)} runs settle)"
            )
            if experiment == 2:
                sq = np.sum([r["outage_height_sq"] for r in runs], axis=0)
                cnt = np.sum([r["outage_n"] for r in runs], axis=0)
                outages.append(
                    f"  exp 2, {hs} height, height RMS through the outages "
                    + ", ".join(
                        f"{a:g}-{b:g} s: {math.sqrt(q / c):.3f} m"
                        for (a, b), q, c in zip(EXPERIMENTS[2], sq, cnt, strict=True)
                    )
                )
            within = np.mean([r["within_3sigma"] for r in runs], axis=0)
            outages.append(
                f"  exp {experiment}, {hs}: within 3 sigma, position N E D "
                + " ".join(f"{w:.4f}" for w in within[0:3])
                + ", velocity N E D "
                + " ".join(f"{w:.4f}" for w in within[3:6])
                + ", misalignment N E D "
                + " ".join(f"{w:.4f}" for w in within[6:9])
            )
            rejected: dict[str, int] = {}
            for r in runs:
                for k, c in r["rejected"].items():
                    rejected[k] = rejected.get(k, 0) + c
            outages.append(
                f"  exp {experiment}, {hs}: gated out {rejected}, resets "
                f"{sum(r['resets'] for r in runs)}"
            )
    return "\n".join(lines + outages)


if __name__ == "__main__":
    sys.exit(main())
