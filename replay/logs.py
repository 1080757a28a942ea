"""Open any supported log, describe what it holds, and decide whether it can be replayed.

Formats are told by their content (MCAP magic, DataFlash message header, MAVLink tlog records)
and only then by the file name, so a renamed file still opens.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from replay.flightlog import FIX_3D, FlightLog
from replay.formats.common import LogFormatError, ReadOptions

MCAP_MAGIC = b"\x89MCAP0\r\n"
DATAFLASH_HEAD = b"\xa3\x95"
#: below this IMU rate the replay is refused (unless forced), Hz
MIN_IMU_RATE_HZ = 20.0
#: below this IMU rate strapdown integration is degraded (warning), Hz
GOOD_IMU_RATE_HZ = 50.0
#: relative slack on both thresholds: a nominal 50 Hz logger measured at 49.99 Hz is 50 Hz
RATE_SLACK = 0.02


def detect_format(path: str | os.PathLike[str]) -> str:
    """``"mcap"``, ``"dataflash"``, ``"ulog"`` or ``"tlog"`` from the first bytes (then the
    extension)."""
    from replay.formats.ulog import ULOG_MAGIC

    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    if not head:
        raise LogFormatError(f"{path}: the file is empty")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(DATAFLASH_HEAD):
        return "dataflash"
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if len(head) > 8 and head[8] in (0xFD, 0xFE):
        return "tlog"
    by_suffix = {".mcap": "mcap", ".bin": "dataflash", ".tlog": "tlog", ".ulg": "ulog"}
    fmt = by_suffix.get(path.suffix.lower())
    if fmt is None:
        raise LogFormatError(
            f"{path}: not a log insreplay reads (MCAP, MAVLink tlog, DataFlash .bin, PX4 ULog "
            f".ulg): starts with {head[:8].hex(' ')}"
        )
    return fmt


def read_log(path: str | os.PathLike[str], options: ReadOptions | None = None) -> FlightLog:
    """Read a log of any supported format into a :class:`FlightLog`.

    Raises
    ------
    LogFormatError
        The file cannot be read or holds nothing usable (one line: file, what, where).
    """
    # a corrupted file's values (0, NaN, 1e38) make NaN and inf in the conversions; the readers
    # drop and count those rows (``clean_columns``), so numpy's warnings would say nothing more
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _read(detect_format(path), path, options)


def _read(fmt: str, path: str | os.PathLike[str], options: ReadOptions | None) -> FlightLog:
    if fmt == "mcap":
        from replay.formats.mcap_log import read_mcap

        return read_mcap(path, options)
    if fmt == "dataflash":
        from replay.formats.dataflash import read_dataflash

        return read_dataflash(path, options)
    if fmt == "ulog":
        from replay.formats.ulog import read_ulog

        return read_ulog(path, options)
    from replay.formats.tlog import read_tlog

    return read_tlog(path, options)


@dataclass(frozen=True)
class StreamInfo:
    """Count, rate and gaps of one stream."""

    count: int
    rate_hz: float
    t_start_s: float
    t_end_s: float
    gaps: int
    max_gap_s: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "rate_hz": round(self.rate_hz, 3),
            "t_start_s": round(self.t_start_s, 6),
            "t_end_s": round(self.t_end_s, 6),
            "gaps": self.gaps,
            "max_gap_s": round(self.max_gap_s, 6),
        }


def stream_info(t: np.ndarray) -> StreamInfo:
    """Count, rate and gaps of a stream's time stamps (s, increasing).

    A gap is an interval over 3x the mean interval; the rate is the number of the other
    intervals over their total length, so outages do not lower it and bursty arrival (telemetry
    placed by its record time) does not inflate it.
    """
    if t.size == 0:
        return StreamInfo(0, 0.0, float("nan"), float("nan"), 0, 0.0)
    if t.size == 1:
        return StreamInfo(1, 0.0, float(t[0]), float(t[0]), 0, 0.0)
    dt = np.diff(t)
    gaps = dt > 3.0 * dt.mean()
    steady = float(dt[~gaps].sum())
    return StreamInfo(
        count=int(t.size),
        rate_hz=float((~gaps).sum()) / steady if steady > 0 else 0.0,
        t_start_s=float(t[0]),
        t_end_s=float(t[-1]),
        gaps=int(gaps.sum()),
        max_gap_s=float(dt.max()),
    )


@dataclass(frozen=True)
class Usability:
    """Whether a log can be replayed, and what limits it."""

    replayable: bool
    problems: list[str] = field(default_factory=list)  # why it cannot be replayed
    warnings: list[str] = field(default_factory=list)  # what degrades the result
    #: the IMU is the only problem (too slow): a GNSS/baro-only result is still possible
    imu_too_slow: bool = False


def usability(log: FlightLog, force: bool = False) -> Usability:
    """Apply the rules: an IMU is needed, at >= 20 Hz (forceable), and a GNSS fix to aid it.

    Parameters
    ----------
    force : bool
        Replay an IMU below :data:`MIN_IMU_RATE_HZ` anyway (the problem becomes a warning).
    """
    problems: list[str] = []
    warnings: list[str] = []
    if log.imu is None or log.imu.t.size < 2:
        problems.append("no IMU data: nothing to integrate")
    else:
        rate = stream_info(log.imu.t).rate_hz
        if rate < MIN_IMU_RATE_HZ * (1 - RATE_SLACK):
            text = (
                f"IMU at {rate:.3g} Hz is too slow for strapdown integration (needs >= "
                f"{MIN_IMU_RATE_HZ:g} Hz; telemetry-rate IMU data cannot follow the motion)"
            )
            (warnings if force else problems).append(
                text
                + (
                    " [forced]"
                    if force
                    else ". To replay it: stream the IMU faster (ArduPilot's SRn_RAW_SENS, up "
                    "to 50 Hz on a fast link), replay the vehicle's DataFlash log (its IMU at "
                    "full rate), or pass --force to integrate these samples anyway"
                )
            )
        elif rate < GOOD_IMU_RATE_HZ * (1 - RATE_SLACK):
            warnings.append(
                f"IMU at {rate:.3g} Hz: strapdown integration will be degraded "
                f"(>= {GOOD_IMU_RATE_HZ:g} Hz recommended)"
            )
    if log.gnss is None or not np.any(log.gnss.fix >= FIX_3D):
        problems.append("no usable GNSS fix: nothing to aid the INS with")
    if log.baro is None:
        warnings.append("no barometer: only GNSS height is available")
    slow = log.imu is not None and log.imu.t.size >= 2 and not force and len(problems) == 1
    slow = slow and "too slow for strapdown" in problems[0]
    return Usability(
        replayable=not problems, problems=problems, warnings=warnings, imu_too_slow=slow
    )


def describe(log: FlightLog, force: bool = False) -> dict[str, Any]:
    """What ``insreplay --info`` reports, as a JSON-ready dict.

    Keys: ``log``, ``format``, ``duration_s``, ``streams`` ({name: {count, rate_hz, t_start_s,
    t_end_s, gaps, max_gap_s}}, absent streams left out), ``vehicle``, ``firmware``, ``clock``,
    ``selected``, ``skipped``, ``replayable``, ``problems``, ``warnings``, ``metadata``.
    """
    infos = {name: stream_info(s.t) for name, s in log.streams().items()}
    starts = [i.t_start_s for i in infos.values() if i.count]
    ends = [i.t_end_s for i in infos.values() if i.count]
    use = usability(log, force)
    meta = log.metadata
    extra_keys = {"source", "format", "vehicle", "firmware", "clock", "selected", "skipped"}
    info: dict[str, Any] = {
        "log": meta.get("source", ""),
        "format": meta.get("format", ""),
        "duration_s": round(max(ends) - min(starts), 6) if starts else 0.0,
        "streams": {name: i.as_dict() for name, i in infos.items()},
        "vehicle": meta.get("vehicle", ""),
        "firmware": meta.get("firmware", ""),
        "clock": meta.get("clock", ""),
        "selected": meta.get("selected", {}),
        "skipped": meta.get("skipped", {}),
        "replayable": use.replayable,
        "problems": use.problems,
        "warnings": use.warnings,
        "metadata": {k: v for k, v in meta.items() if k not in extra_keys},
    }
    if log.imu is not None:
        info["imu_sample_kind"] = log.imu.sample_kind
    if log.gnss is not None:
        fix = log.gnss.fix >= FIX_3D
        info["gnss_fix_fraction"] = round(float(fix.mean()), 4) if fix.size else 0.0
        info["gnss_height_datum"] = log.gnss.height_datum
        info["gnss_latency_s"] = log.gnss.latency_s
    return info


def format_info(info: dict[str, Any]) -> str:
    """The human-readable ``--info`` text."""
    lines = [f"{info['log']}: {info['format']}, {info['duration_s']:.1f} s"]
    who = " ".join(x for x in (info["vehicle"], info["firmware"]) if x)
    if who:
        lines.append(f"  vehicle   {who}")
    lines.append(
        f"  {'stream':13s} {'count':>8s} {'rate':>10s} {'from':>10s} {'to':>10s}  "
        f"{'gaps':>5s} {'max gap':>8s}  source"
    )
    for name, s in info["streams"].items():
        lines.append(
            f"  {name:13s} {s['count']:8d} {s['rate_hz']:8.2f}Hz {s['t_start_s']:9.2f}s "
            f"{s['t_end_s']:9.2f}s  {s['gaps']:5d} {s['max_gap_s']:7.2f}s  "
            f"{info['selected'].get(name, '')}"
        )
    if "imu_sample_kind" in info:
        lines.append(f"  IMU samples: {info['imu_sample_kind'].replace('_', ' ')}")
    if "gnss_fix_fraction" in info:
        latency = info["gnss_latency_s"]
        lines.append(
            f"  GNSS: 3D fix {100 * info['gnss_fix_fraction']:.1f} % of epochs, heights "
            f"{info['gnss_height_datum']}, latency "
            f"{'not stated' if latency is None else f'{latency:g} s'}"
            + (
                f", satellites {sats['median']:g} (median; {sats['min']}-{sats['max']})"
                if (sats := info["metadata"].get("gnss_satellites"))
                else ""
            )
        )
    if info["clock"]:
        lines.append(f"  clock: {info['clock']}")
    for stream, reasons in info["skipped"].items():
        text = ", ".join(f"{n} {reason}" for reason, n in reasons.items())
        lines.append(f"  skipped {stream}: {text}")
    verdict = "replayable" if info["replayable"] else "NOT replayable"
    lines.append(f"  {verdict}" + "".join(f"\n    - {p}" for p in info["problems"]))
    lines.extend(f"  warning: {w}" for w in info["warnings"])
    return "\n".join(lines)
