"""The paper campaign's time: N runs x both experiments x all 12 configurations.

Run on purpose (not a test)::

    python benchmarks/bench_campaign.py [--runs 100] [--workers 1,2] [--scheduler ADDR]

For each worker count it runs the campaign of ``insreplay-campaign paper --runs N`` on a fresh
``LocalCluster`` of that many single-threaded worker processes (``--scheduler`` instead: on that
cluster), warm (the numba cache filled by one task in this process first), and prints one table:
wall time; the start-up (from the call to the first task's start: the cluster and the workers'
imports); the tasks' summed compute; from then on, the workers' time outside the tasks' own calls
(scheduling, transfer, a worker's first unpickling) per task and as a fraction of a task; and
the speed-up over one worker. The CPU topology is printed first (``lscpu``). On a cluster of
your own, start ``dask scheduler`` and ``dask worker ADDR --nthreads 1 --nworkers K`` on each
machine (each with insreplay installed) and pass ``--scheduler tcp://HOST:8786``.
"""

from __future__ import annotations

import argparse
import subprocess
import time


def topology() -> str:
    """The CPU lines of ``lscpu`` (model, sockets, cores, threads), or the CPU count."""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        import os

        return f"{os.cpu_count()} CPUs"
    keep = ("Model name", "Socket(s)", "Core(s) per socket", "Thread(s) per core", "CPU(s):")
    return "; ".join(
        " ".join(line.split()) for line in text.splitlines() if line.strip().startswith(keep)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--workers", default="1,2", help="worker counts, comma separated")
    parser.add_argument("--scheduler", help="a running Dask scheduler instead of local clusters")
    args = parser.parse_args()

    from replay.cluster import run_tasks
    from replay.specs import load_spec
    from synth.campaign import paper_campaign, run_task

    campaign = paper_campaign(load_spec("vn100"))
    tasks = campaign.tasks(range(1, args.runs + 1))
    print(f"CPU: {topology()}")
    t0 = time.perf_counter()
    run_task(campaign, tasks[0])  # fills the numba cache the workers load
    print(
        f"{len(tasks)} tasks ({args.runs} runs x {len(campaign.experiments)} experiments, "
        f"{len(campaign.configurations)} configurations each); one task in this process, "
        f"warm-up: {time.perf_counter() - t0:.2f} s"
    )
    print(
        f"{'cluster':20s} {'wall s':>7s} {'start s':>8s} {'compute s':>10s} {'per task s':>10s} "
        f"{'outside per task':>20s} {'speed-up':>9s}"
    )
    counts = [None] if args.scheduler else [int(w) for w in args.workers.split(",")]
    first_wall = None
    for workers in counts:
        t_epoch, t0 = time.time(), time.perf_counter()
        out = run_tasks(
            run_task, tasks, campaign, workers=workers, scheduler=args.scheduler, in_process=False
        )
        wall = time.perf_counter() - t0
        failed = [o for o in out if not o.ok]
        compute = sum(o.seconds for o in out if o.ok)
        n_workers = len({o.worker for o in out}) if workers is None else workers
        # start-up: from the call to the first task's start (the cluster and the workers'
        # imports); then the workers' time outside the tasks' own calls, per task
        first = min(o.started for o in out)
        last = max(o.started + o.seconds for o in out)
        outside = ((last - first) * n_workers - compute) / len(out)
        first_wall = first_wall or wall
        label = args.scheduler if workers is None else f"LocalCluster x{workers}"
        print(
            f"{label:20s} {wall:7.1f} {first - t_epoch:8.1f} {compute:10.1f} "
            f"{compute / len(out):10.3f} {outside:9.3f} s "
            f"({100 * outside * len(out) / compute:4.1f} %) "
            f"{first_wall / wall:8.2f}x" + (f"  {len(failed)} FAILED" if failed else "")
        )


if __name__ == "__main__":
    main()
