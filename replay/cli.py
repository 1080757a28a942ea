"""``insreplay``: replay the integration schemes on flight logs, or describe them (``--info``).

A thin layer: reading is ``replay.logs``, the replay ``replay.pipeline``, the table and JSON
``replay.report``, the recording ``replay.recording`` and the exports ``replay.export``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import math
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from replay.formats.common import LogFormatError, ReadOptions

EXIT_OK, EXIT_USAGE, EXIT_INPUT, EXIT_REPLAY, EXIT_OUTPUT = 0, 2, 3, 4, 5
EPILOG = """\
defaults: both schemes; baro height when the log has a barometer, else GNSS; on a log with
truth the start a real system has (position and velocity from the first fix, height from the
baro or the fix, attitude = truth + a seeded 0.1 deg tilt / 1 deg heading draw), else the
autopilot's estimate, else an alignment from the data; the sensor spec the log names
(insreplay's own logs: vn100), else 'mems' (a consumer-MEMS flight controller) with its IMU
noise raised to what the log's samples show; the separate scheme as the paper has it (no height
restart in GNSS outages). Accuracy is against truth when the log has it, else against the
autopilot's estimate, else against GNSS, the table says which; every scheme is judged on one
10 Hz grid.

exit codes: 0 all logs done; 2 usage error; 3 a log is unreadable or unusable; 4 a replay
failed; 5 an output could not be written; 130 interrupted (Ctrl-C). With several logs each is
processed even when another fails, and the exit code is the worst of them.
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="insreplay",
        description="Replay the separate and the loosely coupled INS/GNSS/baro integration on "
        "MCAP, MAVLink tlog and DataFlash .bin flight logs, report their accuracy, and write "
        "rerun recordings and tables of the solutions. --info describes a log instead.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    run = p.add_argument_group("replay")
    run.add_argument(
        "--scheme", choices=["loose", "separate", "both"], default="both", help="default: both"
    )
    run.add_argument(
        "--height", choices=["baro", "gnss"], help="height aiding (default: see below)"
    )
    run.add_argument(
        "--restart-hz", type=float, default=10.0, help="separate scheme restart rate (10 Hz)"
    )
    run.add_argument(
        "--receiver-kf", action="store_true", help="separate: Kalman filter in the receiver path"
    )
    run.add_argument("--smooth", action="store_true", help="also run the RTS smoother (loose)")
    run.add_argument(
        "--full-rate",
        action="store_true",
        help="keep the solutions at every IMU sample in the recording and the export (the "
        "separate scheme, and the loose filter's corrected INS between its epochs; default: "
        "the 10 Hz grid every scheme is judged on)",
    )
    run.add_argument(
        "--init",
        choices=["truth", "exact", "reference", "align"],
        help="initial state (default: truth on a log with truth, as a real system starts: "
        "position and velocity from the first fix, attitude truth + a 0.1/1 deg draw; else "
        "reference, else align; exact, the true state itself, is for debugging)",
    )
    run.add_argument("--spec", metavar="NAME|FILE.toml", help="vn100, mems, ideal or a TOML file")
    run.add_argument(
        "--imu-noise",
        choices=["spec", "log"],
        help="IMU white noise: the spec's, or raised to what the log's samples show",
    )
    run.add_argument(
        "--gate", type=float, default=0.999, help="loose: chi-square gate probability (0.999)"
    )
    run.add_argument(
        "--update-interval",
        type=float,
        default=0.1,
        metavar="S",
        help="loose: epoch interval in GNSS outages, s (0.1; 0: every baro sample)",
    )
    run.add_argument(
        "--lever-arm",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="loose: IMU to GNSS antenna, body FRD, m (default: the log's GPS_POS1_* - "
        "INS_POS1_* parameters, else none)",
    )
    run.add_argument(
        "--reference",
        choices=["truth", "autopilot", "gnss", "none"],
        help="what the schemes are judged against (default: truth, else the autopilot's "
        "estimate where it is valid, else held-back GNSS fixes)",
    )
    run.add_argument(
        "--mag",
        choices=["auto", "on", "off"],
        default="auto",
        help="loose: the magnetometer's 3-axis field update, with hard-iron states (auto: "
        "when the log has a magnetometer)",
    )
    run.add_argument(
        "--gnss-accuracy",
        choices=["spec", "log", "max"],
        default="max",
        help="GNSS sigma per fix: the spec's, the receiver's reported accuracy where the log "
        "has it, or the larger of the two (default)",
    )
    out = p.add_argument_group("output")
    out.add_argument("-o", "--output", type=Path, metavar="OUT.rrd", help="rerun recording")
    out.add_argument(
        "--export", type=Path, metavar="OUT.parquet|OUT.csv", help="solution time series"
    )
    out.add_argument("--json", action="store_true", help="one JSON object per log, one per line")
    out.add_argument("--info", action="store_true", help="describe the log(s), do not replay")
    inp = p.add_argument_group("input")
    inp.add_argument(
        "--force", action="store_true", help="accept an IMU below 20 Hz (telemetry rates)"
    )
    inp.add_argument("--imu-instance", type=int, default=0, help="IMU instance (default: 0)")
    inp.add_argument("--baro-instance", type=int, default=0, help="barometer instance (0)")
    inp.add_argument("--gnss-instance", type=int, default=0, help="GNSS instance (default: 0)")
    inp.add_argument(
        "--ekf-core",
        type=int,
        default=None,
        help="EKF core of the reference (default: the estimator the autopilot flew on; a core "
        "named is taken even where it flew on DCM or a simulator's truth)",
    )
    inp.add_argument(
        "--topic",
        action="append",
        default=[],
        metavar="STREAM=TOPIC",
        help="MCAP topic for a stream, e.g. imu=/my/imu (repeatable)",
    )
    many = p.add_argument_group("many logs")
    many.add_argument(
        "--workers",
        type=int,
        metavar="K",
        help="replay the logs on a local Dask cluster of K worker processes (default: one "
        "after the other in this process)",
    )
    many.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="replay the logs on a running Dask cluster (the logs and outputs on a file system "
        "its workers share)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def _options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> ReadOptions:
    topics = {}
    for item in args.topic:
        stream, sep, topic = item.partition("=")
        if not sep or not stream or not topic:
            parser.error(f"--topic {item!r} is not STREAM=TOPIC")
        topics[stream] = topic
    return ReadOptions(
        imu=args.imu_instance,
        baro=args.baro_instance,
        gnss=args.gnss_instance,
        ekf_core=args.ekf_core,
        topics=topics,
    )


def _jsonable(value: Any) -> Any:
    """NaN and inf become null so that the output is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _error(path: Path, message: str) -> None:
    print(f"insreplay: error: {path}: {message}", file=sys.stderr)


class _Failed(Exception):
    """One log failed: its exit code and the one-line message (file and place included)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


class _Warnings:
    """Collects warnings and prints each distinct one once per log."""

    def __init__(self, path: Path) -> None:
        self.path, self.seen = path, set()

    def say(self, message: str) -> None:
        if message not in self.seen:
            self.seen.add(message)
            print(f"insreplay: warning: {self.path}: {message}", file=sys.stderr)

    @contextlib.contextmanager
    def catching(self) -> Iterator[None]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield
        for w in caught:
            self.say(str(w.message))


def info_one(path: Path, options: ReadOptions, force: bool, as_json: bool) -> int:
    """Print the description of one log; returns its exit code."""
    from replay.logs import describe, format_info, read_log

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            log = read_log(path, options)
    except LogFormatError as exc:
        print(f"insreplay: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    info = describe(log, force)
    if as_json:
        print(json.dumps(_jsonable(info), sort_keys=False))
    else:
        print(format_info(info))
    if info["skipped"]:
        from replay.formats.common import describe_skipped

        print(
            f"insreplay: warning: {path}: skipped records: {describe_skipped(info['skipped'])}",
            file=sys.stderr,
        )
    return EXIT_OK


def distinct_names(logs: list[Path]) -> list[str]:
    """A name per log for its outputs: its file stem, with as many parent folders in front
    (joined by ``_``) as it takes to tell logs with the same stem apart (ArduPilot numbers its
    logs per SD card: ``sd1/00000001.BIN`` and ``sd2/00000001.BIN`` become ``sd1_00000001``
    and ``sd2_00000001``). The same path given twice keeps one name (refused later)."""
    resolved = [p.resolve() for p in logs]
    depth = {p: 0 for p in resolved}

    def name(p: Path) -> str:
        parts = [*p.parent.parts[len(p.parent.parts) - depth[p] :]] if depth[p] else []
        return "_".join([*parts, p.stem]).lstrip("_/") or p.stem

    while True:
        names = {p: name(p) for p in resolved}
        clash = [p for p in resolved if sum(n == names[p] for n in names.values()) > 1]
        grow = [p for p in clash if depth[p] < len(p.parent.parts)]
        if not grow:
            return [names[p] for p in resolved]
        for p in grow:
            depth[p] += 1


def output_paths(base: Path | None, logs: list[Path], suffix: str) -> list[Path | None]:
    """Where each log's output goes: ``base`` itself for one log; for several, a file per log
    inside ``base`` when it is a directory, else ``<base stem>_<name><suffix>``, with the
    names of :func:`distinct_names`.

    Raises
    ------
    ValueError
        Two logs would write the same file (the same log given twice).
    """
    if base is None:
        return [None] * len(logs)
    if base.is_dir():
        out = [base / f"{n}{suffix}" for n in distinct_names(logs)]
    elif len(logs) == 1:
        out = [base]
    else:
        out = [
            base.with_name(f"{base.stem}_{n}{base.suffix or suffix}") for n in distinct_names(logs)
        ]
    seen: dict[Path, Path] = {}
    for log, path in zip(logs, out, strict=True):
        if path in seen:
            raise ValueError(f"{log} and {seen[path]} would both write {path}: give each log once")
        seen[path] = log
    return out


def refuse_overwriting_inputs(logs: list[Path], outputs: list[Path | None]) -> None:
    """Raises ValueError when an output would replace one of the logs read (an input is never
    overwritten)."""
    inputs = {p.resolve(): p for p in logs}
    for out in outputs:
        if out is not None and out.resolve() in inputs:
            raise ValueError(f"{out} is one of the logs read: an input is never overwritten")


def _config(args: argparse.Namespace, log: Any):
    """The ReplayConfig for one log: ``ReplayConfig.for_log`` with what the user gave."""
    from replay.pipeline import ReplayConfig

    return ReplayConfig.for_log(
        log,
        spec=args.spec,
        schemes=("loose", "separate") if args.scheme == "both" else (args.scheme,),
        height_source=args.height,
        restart_hz=args.restart_hz,
        receiver_kf=args.receiver_kf,
        smooth=args.smooth,
        init=args.init,
        gate_probability=args.gate,
        update_interval_s=args.update_interval,
        lever_arm_b=None if args.lever_arm is None else tuple(args.lever_arm),
        gnss_accuracy=args.gnss_accuracy,
        mag=args.mag,
        reference=args.reference,
        imu_noise=args.imu_noise,
        full_rate=args.full_rate,
    )


def replay_one(
    path: Path,
    args: argparse.Namespace,
    options: ReadOptions,
    rrd: Path | None = None,
    table: Path | None = None,
) -> tuple[int, dict[str, Any] | None]:
    """Read, replay and report one log; returns (exit code, JSON summary or None).

    Raises
    ------
    _Failed
        The log could not be read or replayed.
    """
    from tqdm import tqdm

    from replay.logs import read_log, usability
    from replay.specs import SpecError

    say = _Warnings(path)
    stages = 2 + bool(args.output) + bool(args.export)
    bar = tqdm(
        total=stages,
        desc=path.name,
        unit="stage",
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        leave=False,
    )
    with bar:
        bar.set_postfix_str("reading")
        try:
            with say.catching():
                log = read_log(path, options)
        except LogFormatError as exc:
            raise _Failed(EXIT_INPUT, str(exc)) from None
        skipped = log.metadata.get("skipped") or {}
        if skipped:
            from replay.formats.common import describe_skipped

            say.say(f"skipped records: {describe_skipped(skipped)}")
        use = usability(log, args.force)
        for text in use.warnings:
            say.say(text)
        if not use.replayable and not use.imu_too_slow:
            raise _Failed(EXIT_INPUT, f"{path}: cannot be replayed: " + "; ".join(use.problems))
        bar.update()
        try:
            config = _config(args, log)
        except (SpecError, ValueError) as exc:
            raise _Failed(EXIT_USAGE, f"{path}: {exc}") from None
        bar.set_postfix_str("filtering" + (" and smoothing" if config.smooth else ""))
        from replay.pipeline import ReplayError, replay_log, replay_without_ins
        from replay.warmup import import_writers

        try:
            with say.catching():
                if use.imu_too_slow:  # no INS: what the GNSS and the baro say, labelled so
                    say.say(f"no INS replay: {use.problems[0]}; GNSS/baro only")
                    result = replay_without_ins(log, config, use.problems[0], name=str(path))
                else:
                    writers = None
                    if rrd is not None or table is not None:  # their imports beside the filter
                        writers = functools.partial(
                            import_writers, rrd is not None, table is not None
                        )
                    result = replay_log(log, config, name=str(path), beside=writers)
        except ReplayError as exc:
            raise _Failed(EXIT_INPUT, f"{path}: {exc}") from None
        bar.update()
        code = EXIT_OK
        if rrd is not None:
            bar.set_postfix_str("writing the recording")
            code = max(
                code,
                _write(path, rrd, lambda: _recording(result, log, path, config, rrd, table)),
            )
            bar.update()
        if table is not None:
            from replay.export import write_export

            bar.set_postfix_str("writing the export")
            code = max(code, _write(path, table, lambda: write_export(result, table)))
            bar.update()
    from replay.report import format_table, summary

    if args.json:
        return code, summary(result)
    print(format_table(result))
    if rrd is not None and code == EXIT_OK:
        print(f"  recording: {rrd}  (open it with: rerun {rrd})")
    if table is not None and code == EXIT_OK:
        print(f"  export: {table}")
    return code, None


def _recording(
    result: Any, log: Any, path: Path, config: Any, rrd: Path, table: Path | None
) -> None:
    from replay.recording import recording_id, write_recording

    if table is None:  # no export after it: pyarrow need not import pandas for rerun
        from replay.warmup import arrow_without_pandas

        arrow_without_pandas()

    write_recording(result, log, rrd, recording_id(path, repr(config)), config=config)


def _write(path: Path, target: Path, write: Any) -> int:
    """Run one output writer; a failure is reported and leaves no partial file."""
    try:
        write()
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        _error(path, f"cannot write {target}: {reason}")
        return EXIT_OUTPUT
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (130 on Ctrl-C)."""
    from replay.errors import interruptible
    from replay.gc_policy import batch_thresholds

    with batch_thresholds():
        return interruptible("insreplay", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    options = _options(args, parser)
    if args.info and (args.output or args.export):
        parser.error("--info describes logs; it writes no recording or export")
    if args.export is not None and not args.export.is_dir():
        from replay.export import export_format

        try:
            export_format(args.export)
        except ValueError as exc:
            parser.error(str(exc))
    if not args.update_interval >= 0 or not args.restart_hz > 0 or not 0 < args.gate < 1:
        parser.error("--update-interval must be >= 0, --restart-hz > 0 and 0 < --gate < 1")
    try:
        rrds = output_paths(args.output, args.logs, ".rrd")
        tables = output_paths(args.export, args.logs, ".parquet")
        refuse_overwriting_inputs(args.logs, [*rrds, *tables])
    except ValueError as exc:
        parser.error(str(exc))
    if args.workers is not None and args.workers < 1:
        parser.error("--workers must be at least 1")
    items = list(zip(args.logs, rrds, tables, strict=True))
    if not args.info and (args.scheduler is not None or args.workers not in (None, 1)):
        return _replay_spread(items, args, options)
    if not args.info:  # a first run: the later stages' kernels compile in a second process
        from replay.warmup import start

        start()
    codes = []
    for item in items:  # in this process: the output streams as each log is done
        code, obj = _replay_guarded(item, args, options)
        codes.append(code)
        if args.json and obj is not None:
            print(json.dumps(_jsonable(obj)), flush=True)
    return max(codes, default=EXIT_OK)


def _replay_guarded(
    item: tuple[Path, Path | None, Path | None], args: argparse.Namespace, options: ReadOptions
) -> tuple[int, dict[str, Any] | None]:
    """One log replayed (or described, with ``--info``), its failure turned into an exit code
    and a JSON error entry."""
    path, rrd, table = item
    try:
        if args.info:
            return info_one(path, options, args.force, args.json), None
        return replay_one(path, args, options, rrd, table)
    except _Failed as exc:
        print(f"insreplay: error: {exc}", file=sys.stderr)
        return exc.code, {"log": str(path), "error": str(exc), "exit_code": exc.code}
    except Exception as exc:  # one bad log must not stop the others; no traceback by default
        from replay.errors import raised_by_interrupt

        if raised_by_interrupt(exc):
            raise KeyboardInterrupt from None
        if args.debug:
            raise
        message = f"replay failed: {type(exc).__name__}: {exc} (rerun with --debug)"
        _error(path, message)
        return EXIT_REPLAY, {"log": str(path), "error": message, "exit_code": EXIT_REPLAY}


def replay_captured(
    shared: tuple[argparse.Namespace, ReadOptions], item: tuple[Path, Path | None, Path | None]
) -> tuple[int, dict[str, Any] | None, str, str]:
    """One log on a worker: (exit code, JSON summary, what it printed to stdout, to stderr)."""
    args, options = shared
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code, obj = _replay_guarded(item, args, options)
    return code, obj, out.getvalue(), err.getvalue()


def _replay_spread(
    items: list[tuple[Path, Path | None, Path | None]],
    args: argparse.Namespace,
    options: ReadOptions,
) -> int:
    """The logs on a Dask cluster (``replay.cluster``); each log's table, warnings and JSON
    are printed in the order the logs were given."""
    from tqdm import tqdm

    from replay.cluster import run_tasks

    shared = (argparse.Namespace(**{**vars(args), "debug": False}), options)
    with tqdm(
        total=len(items), desc="logs", unit="log", file=sys.stderr, disable=not sys.stderr.isatty()
    ) as bar:
        outcomes = run_tasks(
            replay_captured,
            items,
            shared,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=lambda done, _n: bar.update(done - bar.n),
        )
    codes = []
    for outcome, (path, _, _) in zip(outcomes, items, strict=True):
        if outcome.ok:
            code, obj, out, err = outcome.value
            sys.stdout.write(out)
            sys.stderr.write(err)
        else:  # the worker itself failed (it died, or the result did not come back)
            message = f"replay failed on its worker: {outcome.error}"
            _error(path, message)
            code, obj = EXIT_REPLAY, {"log": str(path), "error": message, "exit_code": EXIT_REPLAY}
        codes.append(code)
        if args.json:
            print(json.dumps(_jsonable(obj)), flush=True)
    return max(codes, default=EXIT_OK)


if __name__ == "__main__":
    sys.exit(main())
