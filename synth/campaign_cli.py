"""``insreplay-campaign``: the paper's Table 1 over many seeds, or a user's study, on one machine or
a Dask cluster.

``insreplay-campaign paper --runs 100`` simulates the paper flight for seeds 1..100 in both
experiments (each flight once, in memory), runs every configuration of Table 1 on it as
``insreplay`` does, and prints our figures beside the paper's with the reasons where they cannot
match. ``-o DIR`` writes ``runs.parquet`` (one row per run and configuration), ``report.md`` and
its plots. By default the tasks run on a local Dask cluster sized to the machine; ``--workers 1``
runs them in this process, ``--scheduler tcp://HOST:8786`` on a running cluster. The results are
the same whatever runs them.

Exit codes: 0 done; 2 bad arguments, scenario or spec; 4 some tasks failed (the others are
reported); 5 an output could not be written.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from replay.cluster import Outcome, free_cpus, run_tasks
from replay.initial import HEADING_SIGMA_RAD, TILT_SIGMA_RAD
from replay.pipeline import JUDGING_RATE_HZ
from replay.separate import SeparateOptions
from replay.specs import SpecError, load_spec, spec_with
from synth.campaign import (
    Campaign,
    TaskResult,
    Variant,
    run_task,
    scenario_duration,
    summarise_results,
    table1_configurations,
)
from synth.campaign_report import (
    format_convergence,
    format_table,
    rows_json,
    why_not_the_paper,
    write_outputs,
)
from synth.scenario import ScenarioError, load_scenario
from synth.simulate import EXPERIMENTS, format_outages, parse_outages

EXIT_OK, EXIT_USAGE, EXIT_TASKS, EXIT_OUTPUT = 0, 2, 4, 5
#: the experiment number of a user's own outage windows (it seeds the draws with the seed)
CUSTOM_EXPERIMENT = 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="insreplay-campaign",
        description="Monte Carlo campaigns of simulated flights: every configuration of the "
        "paper's Table 1 (separate: GNSS or baro height, restart 10 or 0.2 Hz, with and without "
        "the receiver filter; loose: GNSS or baro height, and its smoother) on each seed, "
        "summarised beside the paper.",
        epilog="Example: insreplay-campaign paper --runs 100 -o campaign/",
    )
    p.add_argument(
        "scenario",
        nargs="?",
        default="paper",
        help="a bundled scenario (paper, multirotor) or a scenario file (default: paper)",
    )
    p.add_argument(
        "--scenario",
        dest="scenario_file",
        metavar="NAME|FILE.toml",
        help="the same as the positional SCENARIO, for a study's command line",
    )
    p.add_argument("--runs", type=int, default=100, help="seeds per experiment (default 100)")
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument(
        "--experiment",
        type=int,
        nargs="+",
        choices=sorted(EXPERIMENTS),
        help="the paper's experiments: 1 no outages, 2 GNSS outages at "
        + format_outages(EXPERIMENTS[2])
        + " (default: both)",
    )
    p.add_argument(
        "--outages",
        help="instead of the paper's experiments: GNSS outage windows START-END in s, comma "
        f"separated (experiment {CUSTOM_EXPERIMENT} in the tables)",
    )
    p.add_argument("--data-spec", default="vn100", help="the spec the data is made with")
    p.add_argument(
        "--filter-spec",
        help="the spec the schemes are told (default: the data's): a mis-tuning study",
    )
    p.add_argument(
        "--sweep",
        metavar="[data.|filter.]SECTION.QUANTITY=V1,V2,...",
        help="one table row group per value, in SI units (e.g. gnss.position_gm_sigma=2,5,10); "
        "data. or filter. changes only that side, else both",
    )
    p.add_argument(
        "--workers",
        type=int,
        help=f"Dask worker processes on this machine (default: the {free_cpus()} CPUs free); 1 "
        "runs in this process",
    )
    p.add_argument("--scheduler", help="a running Dask scheduler's address, tcp://HOST:8786")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("-o", "--output", type=Path, help="directory for runs.parquet and report.md")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def parse_sweep(text: str) -> tuple[str, str, list[float]]:
    """``"filter.gnss.position_gm_sigma=2,5"`` -> ``("filter", "gnss.position_gm_sigma",
    [2.0, 5.0])``; the side is ``"both"`` without a prefix. Raises ValueError when malformed."""
    key, sep, values = text.partition("=")
    if not sep or not values.strip():
        raise ValueError(f"--sweep {text!r} is not KEY=V1,V2,...")
    side = "both"
    for prefix in ("data.", "filter."):
        if key.startswith(prefix):
            side, key = prefix[:-1], key[len(prefix) :]
    try:
        numbers = [float(v) for v in values.split(",")]
    except ValueError:
        raise ValueError(f"--sweep {text!r}: the values must be numbers") from None
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"--sweep {text!r}: the values must be finite")
    return side, key, numbers


def build_campaign(args: argparse.Namespace) -> Campaign:
    """The campaign the arguments describe (raises SpecError, ScenarioError, ValueError)."""
    load_scenario(args.scenario)  # fails here, before any worker starts
    data_src, filter_src = args.data_spec, args.filter_spec or args.data_spec
    if args.sweep:
        side, key, values = parse_sweep(args.sweep)
        variants = []
        for v in values:
            d = spec_with(data_src, {key: v} if side in ("both", "data") else {})
            f = spec_with(filter_src, {key: v} if side in ("both", "filter") else {})
            variants.append(Variant(f"{v:g}", d, f))
    else:
        d, f = load_spec(data_src), load_spec(filter_src)
        variants = [Variant(d.name if d == f else f"{d.name}/{f.name}", d, f)]
    if args.outages is not None:
        experiments = ((CUSTOM_EXPERIMENT, parse_outages(args.outages)),)
    else:
        numbers = args.experiment or ([1, 2] if args.scenario == "paper" else [1])
        experiments = tuple((e, EXPERIMENTS[e]) for e in sorted(set(numbers)))
    return Campaign(
        scenario=args.scenario,
        variants=tuple(variants),
        experiments=experiments,
        configurations=table1_configurations(),
        duration_s=scenario_duration(args.scenario),
    )


def header(campaign: Campaign, seeds: range, where: str, sweep: str | None) -> str:
    v0 = campaign.variants[0]
    specs = (
        f"data spec {v0.data_spec.name}, filter spec {v0.filter_spec.name}"
        if v0.data_spec != v0.filter_spec
        else f"spec {v0.data_spec.name}"
    )
    exps = "; ".join(
        f"experiment {e}: " + (f"GNSS out {format_outages(o)} s" if o else "no outages")
        for e, o in campaign.experiments
    )
    return (
        f"{campaign.scenario} flight ({campaign.duration_s:g} s), {len(seeds)} seeds "
        f"({seeds.start}..{seeds.stop - 1}), {specs}"
        + (f", swept {sweep}" if sweep else "")
        + f"; {exps}. Each run as insreplay makes it (replay.pipeline.replay_log with the "
        "command's defaults): start at the first fix, attitude truth + N(0, "
        f"{math.degrees(TILT_SIGMA_RAD):g} deg tilt, {math.degrees(HEADING_SIGMA_RAD):g} deg "
        "heading) drawn from the stream of (seed, experiment); the replay's baro datum; the "
        f"separate scheme not restarted in GNSS outages (as the paper); statistics on the "
        f"{JUDGING_RATE_HZ:g} Hz judging grid. Ran {where}."
    )


def _progress(quiet: bool, total: int):
    if quiet:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="task", file=sys.stderr, desc="campaign")

    def tick(done: int, _n: int) -> None:
        bar.update(done - bar.n)

    return tick, bar


def timing(outcomes: Sequence[Outcome], t_epoch: float, wall_s: float, workers: int) -> dict:
    """Wall time; the start-up (from the call at ``t_epoch``, s since the epoch, to the first
    task's start: a cluster's start and its workers' imports); the tasks' compute; and from
    then on the workers' time outside the tasks' own calls, per task and as a fraction of a
    task."""
    done = [o for o in outcomes if math.isfinite(o.seconds)]
    total = sum(o.seconds for o in done)
    n = max(len(done), 1)
    first = min((o.started for o in done), default=t_epoch)
    last = max((o.started + o.seconds for o in done), default=t_epoch)
    outside = ((last - first) * workers - total) / n
    return {
        "wall_s": wall_s,
        "workers": workers,
        "tasks": len(outcomes),
        "startup_s": first - t_epoch,
        "task_compute_s": total,
        "mean_task_s": total / n,
        "overhead_per_task_s": outside,
        "overhead_fraction": outside / (total / n) if total else math.nan,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (130 on Ctrl-C)."""
    from replay.errors import interruptible
    from replay.gc_policy import batch_thresholds

    with batch_thresholds():
        return interruptible("insreplay-campaign", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.scenario_file is not None:
        args.scenario = args.scenario_file
    if args.runs < 1:
        print("insreplay-campaign: --runs must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    try:
        campaign = build_campaign(args)
    except (SpecError, ScenarioError, ValueError) as exc:
        print(f"insreplay-campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    seeds = range(args.first_seed, args.first_seed + args.runs)
    tasks = campaign.tasks(seeds)
    if args.scheduler:
        where, n_workers = f"on the Dask cluster at {args.scheduler}", None
    else:
        n_workers = args.workers or free_cpus()  # one CPU: in this process
        where = (
            "in one process"
            if n_workers == 1
            else f"on a local Dask cluster of {n_workers} worker processes"
        )
    tick, bar = _progress(args.quiet, len(tasks))
    t_epoch, t0 = time.time(), time.perf_counter()
    try:
        outcomes = run_tasks(
            run_task,
            tasks,
            campaign,
            workers=n_workers,
            scheduler=args.scheduler,
            progress=tick,
        )
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if args.scheduler:
        n_workers = len({o.worker for o in outcomes if o.worker}) or 1
    results: list[TaskResult] = [o.value for o in outcomes if o.ok]
    failed = [
        f"variant {campaign.variants[tasks[o.index][0]].label}, seed {tasks[o.index][1]}, "
        f"experiment {tasks[o.index][2]}: {o.error}"
        for o in outcomes
        if not o.ok
    ]
    rows = summarise_results(campaign, results)
    spec = campaign.variants[0].filter_spec
    paper = campaign.scenario == "paper"
    lowpass_hz = SeparateOptions().baro_lowpass_hz or 0.0
    notes = why_not_the_paper(spec, lowpass_hz, campaign.duration_s) if paper else {}
    head = header(campaign, seeds, where, args.sweep)
    clock = timing(outcomes, t_epoch, wall, n_workers or 1)
    if args.json:
        doc = {
            "campaign": head,
            "scenario": campaign.scenario,
            "seeds": [seeds.start, seeds.stop - 1],
            "experiments": {str(e): [list(w) for w in o] for e, o in campaign.experiments},
            "sweep": args.sweep,
            "rows": rows_json(rows, notes),
            "notes": notes,
            "failed": failed,
            "timing": clock,
        }
        print(json.dumps(doc, indent=1))
    clock_line = (
        f"{len(tasks)} tasks in {wall:.1f} s {where}: {clock['startup_s']:.1f} s to the "
        f"first task's start, then per task {clock['mean_task_s']:.2f} s of compute and "
        f"{clock['overhead_per_task_s'] * 1e3:.0f} ms ({100 * clock['overhead_fraction']:.1f} "
        "%) outside it"
    )
    if not args.json:
        print(head)
        print(format_table(rows, args.sweep, notes))
        print(format_convergence(rows, paper))
        if notes:
            print("Where the paper's figures cannot be matched:")
        for k, v in notes.items():
            print(f"  {k}: {v}")
        print(clock_line)
    for f in failed:
        print(f"insreplay-campaign: task failed: {f}", file=sys.stderr)
    if args.output is not None:
        try:
            written = write_outputs(
                args.output, campaign, results, rows, head, notes, failed, args.sweep, clock_line
            )
        except OSError as exc:
            print(f"insreplay-campaign: cannot write {args.output}: {exc}", file=sys.stderr)
            return EXIT_OUTPUT
        if not args.json:
            print("wrote " + ", ".join(str(p) for p in written))
    return EXIT_TASKS if failed else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
