"""``insreplay``: inspect flight logs (``--info``); replaying the schemes comes in later issues.

Exit codes: 0 success; 2 usage error (or replay requested: not built yet); 3 a log is unreadable
or holds nothing usable. With several logs each is processed even when another fails.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from replay.formats.common import LogFormatError, ReadOptions

EXIT_OK, EXIT_USAGE, EXIT_INPUT = 0, 2, 3


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="insreplay",
        description="Read MCAP, MAVLink tlog and DataFlash .bin flight logs; --info reports "
        "what a log holds (streams, counts, rates, gaps, clock, firmware) and whether it can "
        "be replayed.",
    )
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    p.add_argument("--info", action="store_true", help="describe the log(s)")
    p.add_argument(
        "--json", action="store_true", help="with --info: one JSON object per log, one per line"
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="accept an IMU below 20 Hz (telemetry rates) as replayable",
    )
    p.add_argument("--imu-instance", type=int, default=0, help="IMU instance (default: 0)")
    p.add_argument("--baro-instance", type=int, default=0, help="barometer instance (default: 0)")
    p.add_argument("--gnss-instance", type=int, default=0, help="GNSS instance (default: 0)")
    p.add_argument(
        "--ekf-core", type=int, default=0, help="EKF core for the reference estimate (default: 0)"
    )
    p.add_argument(
        "--topic",
        action="append",
        default=[],
        metavar="STREAM=TOPIC",
        help="MCAP topic for a stream, e.g. imu=/my/imu (repeatable)",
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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    options = _options(args, parser)
    if not args.info:
        print(
            "insreplay: replaying the integration schemes is not built yet; "
            "use --info to inspect a log",
            file=sys.stderr,
        )
        return EXIT_USAGE
    codes = []
    for path in args.logs:
        try:
            codes.append(info_one(path, options, args.force, args.json))
        except Exception as exc:  # one bad log must not stop the others; no traceback by default
            if args.debug:
                raise
            print(
                f"insreplay: error: {path}: unexpected failure while reading: "
                f"{type(exc).__name__}: {exc} (rerun with --debug)",
                file=sys.stderr,
            )
            codes.append(EXIT_INPUT)
    return max(codes, default=EXIT_OK)


if __name__ == "__main__":
    sys.exit(main())
