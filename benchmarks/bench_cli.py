"""The whole insreplay job, as a user runs it, on 10 min, 1 h and 3 h of 400 Hz data.

Run on purpose (not a test)::

    python benchmarks/bench_cli.py [--durations 600,3600,10800] [--formats mcap,tlog]
                                   [--repeat 3] [--cache DIR] [--no-cold]

The flights (the paper scenario, VN-100: IMU 400 Hz, baro 100 Hz, GNSS 10 Hz, experiment 2's
outages, seed 1) are synthesized once with ``inssynth`` into ``--cache`` (default
``~/.cache/insreplay-bench``) and kept. For each log it prints, as one table:

- wall time (median of ``--repeat``) and peak RSS of ``insreplay LOG --smooth -o out.rrd``, of
  the same with ``--export out.parquet``, and of the first on one core (``taskset -c 0``);
- the CPU time (user + system, median) of the first, and that divided by the CPUs: the least
  wall time its work could take on them, however well it ran side by side;
- each stage of the first command in a fresh process (imports, read, loose filter, smoother,
  separate scheme, metrics and verdicts, recording, export), with the peak RSS after it, and
  the cyclic garbage collector's pauses over the whole job (``gc``, under the command's
  ``replay.gc_policy`` thresholds);
- the size of the ``.rrd``;

and, unless ``--no-cold``, the first run after install: ``insreplay`` on the bundled sample log
with an empty numba cache (``NUMBA_CACHE_DIR`` pointed at a new folder).

The packages' bytecode is written first (``compileall``), as a regular ``pip install`` does:
where ``PYTHONDONTWRITEBYTECODE`` is set (as on this project's VM) an edited checkout would
otherwise compile its sources at every start (0.1-0.15 s measured).
"""

from __future__ import annotations

import argparse
import compileall
import gc
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "paper_exp2.mcap"
STAGES = ("imports", "read", "loose", "smoother", "separate", "metrics", "recording", "export")


def flight(cache: Path, duration_s: float, fmt: str) -> Path:
    """The cached synthetic flight of ``duration_s`` as ``fmt`` (synthesized on first use)."""
    path = cache / f"paper_vn100_exp2_seed1_{duration_s:g}s.{fmt}"
    if not path.exists():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".part." + fmt)
        t0 = time.perf_counter()
        subprocess.run(
            [
                "inssynth",
                "-o",
                str(tmp),
                "--format",
                fmt,
                "--imu",
                "vn100",
                "--experiment",
                "2",
                "--seed",
                "1",
                "--duration",
                f"{duration_s:g}",
                "-q",
            ],
            check=True,
        )
        tmp.rename(path)
        print(f"  synthesized {path.name} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


def run(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float, float]:
    """Wall time (s), peak RSS (GB) and CPU time (user + system, s) of one command (its own
    rusage, via wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode() if proc.stderr else ""
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {code}: {err[-2000:]}")
    return wall, usage.ru_maxrss / 1e6, usage.ru_utime + usage.ru_stime


def timed(cmd: list[str], repeat: int) -> tuple[float, float, float]:
    """Median wall time, the largest peak RSS and the median CPU time of ``repeat`` runs."""
    runs = [run(cmd) for _ in range(repeat)]
    return (
        statistics.median(w for w, _, _ in runs),
        max(r for _, r, _ in runs),
        statistics.median(c for _, _, c in runs),
    )


def stages_child(log_path: str, out_dir: str) -> None:
    """In this (fresh) process: the CLI's job stage by stage, as JSON on stdout.

    The stages are timed by wrapping the functions the pipeline calls (benchmark-side only);
    ``metrics`` is the judging of every scheme (errors against the reference, accuracy,
    verdicts), ``loose`` the filter alone."""
    from replay.gc_policy import BATCH_THRESHOLDS

    gc.set_threshold(*BATCH_THRESHOLDS)  # as the command runs (replay.cli.main)
    t_start = time.perf_counter()
    marks: dict[str, float] = dict.fromkeys(STAGES, 0.0)
    rss: dict[str, float] = {}
    pauses = [0.0, 0.0]  # the collector's: total, start of the current one

    def collector(phase: str, info: dict) -> None:
        if phase == "start":
            pauses[1] = time.perf_counter()
        else:
            pauses[0] += time.perf_counter() - pauses[1]

    gc.callbacks.append(collector)

    def peak() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6

    import replay.cli  # noqa: F401  (what the command imports before it reads)
    import replay.pipeline as pipeline
    import replay.smoother as smoother
    from replay.export import write_export
    from replay.logs import read_log
    from replay.recording import recording_id, write_recording

    marks["imports"] = time.perf_counter() - t_start
    rss["imports"] = peak()

    def wrap(module, name: str, stage: str, exclusive: tuple[str, ...] = ()) -> None:
        inner = getattr(module, name)

        def timed_call(*args, **kwargs):
            before = {s: marks[s] for s in exclusive}
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            spent = time.perf_counter() - t0 - sum(marks[s] - before[s] for s in exclusive)
            marks[stage] += spent
            rss[stage] = peak()
            return out

        setattr(module, name, timed_call)

    wrap(pipeline, "run_loose", "loose")
    wrap(smoother, "smooth", "smoother")
    wrap(pipeline, "run_separate", "separate")
    wrap(pipeline, "_judged", "metrics")
    wrap(pipeline, "verdict_of", "metrics")

    t0 = time.perf_counter()
    log = read_log(log_path)
    marks["read"] = time.perf_counter() - t0
    rss["read"] = peak()
    config = pipeline.ReplayConfig.for_log(log, smooth=True)
    t0 = time.perf_counter()
    result = pipeline.replay_log(log, config, name=log_path)
    replay_s = time.perf_counter() - t0
    rrd = Path(out_dir) / "out.rrd"
    t0 = time.perf_counter()
    write_recording(result, log, rrd, recording_id(log_path, repr(config)), config=config)
    marks["recording"] = time.perf_counter() - t0
    rss["recording"] = peak()
    t0 = time.perf_counter()
    write_export(result, Path(out_dir) / "out.parquet")
    marks["export"] = time.perf_counter() - t0
    rss["export"] = peak()
    inner = sum(marks[s] for s in ("loose", "smoother", "separate", "metrics"))
    marks["replay, rest"] = replay_s - inner
    marks["total"] = time.perf_counter() - t_start
    marks["gc"] = pauses[0]
    json.dump(
        {
            "seconds": marks,
            "rss_gb": rss,
            "rrd_mb": rrd.stat().st_size / 1e6,
            "imu_samples": int(log.imu.t.size),
        },
        sys.stdout,
    )


def stages(log: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            [sys.executable, __file__, "--stages-of", str(log), "--out-dir", tmp],
            check=True,
            capture_output=True,
            text=True,
        )
    return json.loads(out.stdout)


def cold_first_run() -> float:
    """Wall time of the first run after install on the sample log, numba cache empty."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        wall, _, _ = run(
            ["insreplay", str(SAMPLE), "--smooth", "-o", str(Path(tmp) / "s.rrd")], env
        )
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", default="600,3600,10800")
    parser.add_argument("--formats", default="mcap,tlog")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "insreplay-bench")
    parser.add_argument("--no-cold", action="store_true", help="skip the cold-cache first run")
    parser.add_argument("--stages-of", help=argparse.SUPPRESS)
    parser.add_argument("--out-dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.stages_of:
        stages_child(args.stages_of, args.out_dir)
        return
    durations = [float(d) for d in args.durations.split(",")]
    formats = args.formats.split(",")
    root = Path(__file__).resolve().parents[1]
    for package in ("replay", "synth"):
        compileall.compile_dir(root / package, quiet=1)
    taskset = shutil.which("taskset")
    print(f"{os.cpu_count()} CPUs; wall = median of {args.repeat}; RSS = peak resident set")
    if not args.no_cold:
        print(
            f"first run after install (empty numba cache), {SAMPLE.name}: {cold_first_run():.1f} s"
        )
    cpus = os.cpu_count() or 1
    header = ["log", "smooth -o", "CPU (/CPUs)", "+ --export", "1 core", *STAGES, "rest", "gc"]
    header.append("rrd MB")
    print(" | ".join(header))
    for duration in durations:
        for fmt in formats:
            log = flight(args.cache, duration, fmt)
            repeat = args.repeat if duration <= 3600 else 1
            with tempfile.TemporaryDirectory() as tmp:
                base = ["insreplay", str(log), "--smooth", "-o", str(Path(tmp) / "o.rrd")]
                run(base)  # warm: the numba cache and the page cache
                smooth = timed(base, repeat)
                export = timed([*base, "--export", str(Path(tmp) / "o.parquet")], repeat)
                one = timed(["taskset", "-c", "0", *base], repeat) if taskset else None
            st = stages(log)
            sec, rss = st["seconds"], st["rss_gb"]
            cells = [
                f"{duration / 60:g} min {fmt}",
                f"{smooth[0]:.2f} s {smooth[1]:.2f} GB",
                f"{smooth[2]:.2f} s ({smooth[2] / cpus:.2f} s)",
                f"{export[0]:.2f} s {export[1]:.2f} GB",
                f"{one[0]:.2f} s" if one else "-",
                *(f"{sec[s]:.2f} s {rss.get(s, float('nan')):.2f} GB" for s in STAGES),
                f"{sec['replay, rest']:.2f} s",
                f"{sec['gc']:.2f} s",
                f"{st['rrd_mb']:.0f}",
            ]
            print(" | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
