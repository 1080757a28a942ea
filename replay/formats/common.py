"""What every reader shares: the error type, read options, and the bookkeeping of skipped records.

A reader keeps every good record, drops bad ones (bad time stamps, NaN / inf values, values beyond
the physical limits of :mod:`replay.plausibility`, records of another boot) and counts them per
stream and reason in ``metadata["skipped"]``; it raises
:class:`LogFormatError` (file, what, where) only when nothing usable remains.
"""

from __future__ import annotations

import datetime
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay import plausibility
from replay.flightlog import NavStream
from replay.plausibility import DEFAULT_LIMITS, Limits
from replay.rows import rows_all
from replay.timebase import clean_times


class LogFormatError(ValueError):
    """A log cannot be read: one line saying which file, what is wrong, and where."""


@dataclass(frozen=True)
class ReadOptions:
    """Choices a user can make when a log holds several sources of one stream.

    Attributes
    ----------
    imu, baro, gnss, mag : int
        Sensor instance (0 = first), as the autopilot numbers them.
    ekf_core : int or None
        EKF core of the reference estimate (DataFlash XKF1 ``C``, PX4's EKF2 instance); None:
        the estimator the autopilot flew on (ArduPilot's ``AHRS_EKF_TYPE``, its first core).
        A core named explicitly is taken even where the autopilot flew on another estimator
        (DCM, or a simulator's truth).
    topics : mapping
        MCAP topic overrides by stream name (``{"imu": "/my/imu"}``).
    """

    imu: int = 0
    baro: int = 0
    gnss: int = 0
    mag: int = 0
    ekf_core: int | None = None
    topics: Mapping[str, str] = field(default_factory=dict)


class Skipped:
    """Counts of dropped records, ``{stream: {reason: count}}``."""

    def __init__(self) -> None:
        self.counts: dict[str, dict[str, int]] = {}

    def add(self, stream: str, reason: str, n: int) -> None:
        """Count ``n`` records of ``stream`` dropped for ``reason`` (ignores n == 0)."""
        if n:
            per = self.counts.setdefault(stream, {})
            per[reason] = per.get(reason, 0) + int(n)

    def as_dict(self) -> dict[str, dict[str, int]]:
        """A copy for the metadata."""
        return {k: dict(v) for k, v in self.counts.items()}


def clean_columns(
    stream: str,
    t: NDArray[np.float64],
    columns: Mapping[str, np.ndarray],
    skipped: Skipped,
    required: tuple[str, ...] | None = None,
    positive: tuple[str, ...] = (),
    limits: Limits | None = DEFAULT_LIMITS,
) -> tuple[NDArray[np.float64], dict[str, np.ndarray]]:
    """Drop samples with bad time stamps, non-finite or impossible values; count them.

    Each dropped sample is counted once, under the first reason it meets, in this order:
    non-finite time, non-finite value, non-positive column, a plausibility limit (in column
    order), a time fault (:func:`replay.timebase.clean_times`), a position jump, an attitude
    jump.

    Parameters
    ----------
    stream : str
        Stream name for the counts.
    t : (n,) float64
        Time stamps on the vehicle clock, s, in file order.
    columns : mapping of (n, ...) arrays
        The stream's data columns, SI.
    required : tuple of str, optional
        Columns that must be finite (default: all float columns). NaN in other columns is data
        (e.g. no velocity without a fix).
    positive : tuple of str
        Columns that must also be > 0 (pressures); other samples are counted as
        ``non-positive <column>``.
    limits : Limits or None
        Plausibility limits (:mod:`replay.plausibility`), applied to the columns it knows by
        name (``accel_b``, ``gyro_b``, ``lat``, ``lon``, ``height_m``, ``velocity_n``,
        ``field_b``, ``pressure_pa``, ...), and position jumps between consecutive kept samples
        where there are ``lat`` and ``lon``, and attitude jumps where there is a quaternion
        (``q``, ``quat_nb``). None applies none.

    Returns
    -------
    t, columns
        The kept samples, time strictly increasing.
    """
    t = np.asarray(t, dtype=np.float64)
    names = tuple(columns) if required is None else required
    finite = np.ones(t.shape, dtype=bool)
    for name in names:
        col = np.asarray(columns[name])
        if col.dtype.kind == "f":
            finite &= rows_all(np.isfinite(col))
    t_ok = np.isfinite(t)
    skipped.add(stream, "non-finite time", int((~t_ok).sum()))
    skipped.add(stream, "non-finite value", int((t_ok & ~finite).sum()))
    for name in positive:
        with np.errstate(invalid="ignore"):
            bad = t_ok & finite & ~(np.asarray(columns[name]) > 0.0)
        skipped.add(stream, f"non-positive {name}", int(bad.sum()))
        finite &= ~bad
    if limits is not None:
        for reason, implausible in plausibility.implausible(columns, limits):
            bad = t_ok & finite & implausible
            skipped.add(stream, reason, int(bad.sum()))
            finite &= ~bad
    cleaning = clean_times(np.where(finite, t, np.nan))
    for reason, n in cleaning.counts().items():
        if reason != "non-finite time":  # counted above, split into time and value
            skipped.add(stream, reason, n)
    keep = cleaning.keep
    if limits is not None and (position := plausibility.positions(columns)) is not None:
        k = np.flatnonzero(keep)
        jumps = plausibility.position_jumps(t[k], *(c[k] for c in position), limits=limits)
        skipped.add(stream, limits.reason("jump"), int(jumps.sum()))
        keep[k[jumps]] = False
    for name in plausibility.QUATERNION_COLUMNS if limits is not None else ():
        if name in columns:
            k = np.flatnonzero(keep)
            jumps = plausibility.attitude_jumps(np.asarray(columns[name])[k], limits=limits)
            skipped.add(stream, limits.reason("attitude"), int(jumps.sum()))
            keep[k[jumps]] = False
    if keep.all():  # the usual case: no copies
        return t, {name: np.asarray(col) for name, col in columns.items()}
    return t[keep], {name: np.asarray(col)[keep] for name, col in columns.items()}


def describe_skipped(skipped: Mapping[str, Mapping[str, int]]) -> str:
    """One line: ``imu: 3 time going backwards; gnss: 2 non-finite value``."""
    parts = []
    for stream, reasons in skipped.items():
        text = ", ".join(f"{n} {reason}" for reason, n in reasons.items())
        parts.append(f"{stream}: {text}")
    return "; ".join(parts)


#: parameters that state the GNSS receiver latency (ms), in order of precedence
LATENCY_PARAMS = ("GPS_DELAY_MS", "EK3_GPS_DELAY", "EK2_GPS_DELAY")


def gnss_latency_from_params(
    params: Mapping[str, float], instance: int = 0
) -> tuple[float | None, str]:
    """Receiver latency (s) stated by ArduPilot parameters, and the parameter it came from.

    ``GPS_DELAY_MS`` (``GPS_DELAY_MS2`` for the second receiver) when set above 0 (0 means
    "the driver's default", which the log does not state), else the EKF's ``EK3_GPS_DELAY`` /
    ``EK2_GPS_DELAY``. ``(None, "")`` when none is stated.
    """
    names = (f"GPS_DELAY_MS{instance + 1}" if instance else "GPS_DELAY_MS", *LATENCY_PARAMS[1:])
    for name in names:
        if params.get(name, 0.0) > 0.0:
            return params[name] / 1e3, name
    return None, ""


#: the autopilot parameters a replay uses, kept in ``metadata["params"]`` when a log has them:
#: antenna and IMU positions (lever arms), the declination, compass offsets, AHRS trims, the
#: receiver delays and the IMU's logged filtering
NAV_PARAMS = (
    *(f"GPS_POS{i}_{a}" for i in (1, 2) for a in "XYZ"),
    *(f"INS_POS{i}_{a}" for i in (1, 2, 3) for a in "XYZ"),
    "COMPASS_DEC",
    *(f"COMPASS_OFS_{a}" for a in "XYZ"),
    *(f"AHRS_TRIM_{a}" for a in "XYZ"),
    "AHRS_EKF_TYPE",
    "GPS_DELAY_MS",
    "GPS_DELAY_MS2",
    "EK3_GPS_DELAY",
    "EK2_GPS_DELAY",
    "INS_GYRO_FILTER",
    "INS_ACCEL_FILTER",
)


def nav_params(params: Mapping[str, float]) -> dict[str, float]:
    """The :data:`NAV_PARAMS` a log's parameters hold."""
    return {k: float(params[k]) for k in NAV_PARAMS if k in params}


def lever_arm_from_params(
    params: Mapping[str, float], instance: int = 0
) -> tuple[tuple[float, float, float] | None, str]:
    """The IMU-to-antenna lever arm (body FRD, m) that the autopilot's parameters state, and
    how: ArduPilot's ``GPS_POSn_*`` (the antenna about the body origin) minus ``INS_POS1_*``
    (the IMU's), or PX4's ``EKF2_GPS_POS_*`` minus ``EKF2_IMU_POS_*``. ``(None, "")`` when no
    antenna or IMU position is set."""
    for gps_name, ins_name in (
        (f"GPS_POS{instance + 1}_{{}}", "INS_POS1_{}"),
        ("EKF2_GPS_POS_{}", "EKF2_IMU_POS_{}"),
    ):
        gps = [params.get(gps_name.format(a), 0.0) for a in "XYZ"]
        ins = [params.get(ins_name.format(a), 0.0) for a in "XYZ"]
        if any(gps) or any(ins):
            arm = tuple(float(g - i) for g, i in zip(gps, ins, strict=True))
            how = f"{gps_name.format('*')} - {ins_name.format('*')}"
            return arm, f"{how} = ({arm[0]:g}, {arm[1]:g}, {arm[2]:g}) m"
    return None, ""


#: the GPS epoch (week 0, day 0), for a receiver's week number
GPS_EPOCH = datetime.date(1980, 1, 6)
#: a plausible flight date: after the GPS epoch, before the next century
_DATE_RANGE = (datetime.date(1990, 1, 1), datetime.date(2100, 1, 1))


def flight_date_from_gps_week(week: ArrayLike, ms_of_week: ArrayLike) -> str:
    """The date (ISO, UTC to within the leap seconds) of the first plausible GPS week and
    millisecond of week, or ``""``."""
    week, ms = np.asarray(week, float).ravel(), np.asarray(ms_of_week, float).ravel()
    for w, t in zip(week, ms, strict=False):
        if not (np.isfinite(w) and np.isfinite(t)) or w <= 0 or not 0 <= t < 604_800_000:
            continue
        date = GPS_EPOCH + datetime.timedelta(weeks=int(w), milliseconds=float(t))
        if _DATE_RANGE[0] <= date < _DATE_RANGE[1]:
            return date.isoformat()
    return ""


def flight_date_from_unix_us(unix_us: ArrayLike) -> str:
    """The date (ISO, UTC) of the first plausible Unix time in microseconds, or ``""``."""
    for us in np.asarray(unix_us, float).ravel():
        if not np.isfinite(us) or us <= 0:
            continue
        date = datetime.datetime.fromtimestamp(us / 1e6, tz=datetime.UTC).date()
        if _DATE_RANGE[0] <= date < _DATE_RANGE[1]:
            return date.isoformat()
    return ""


#: C scalar type names (MAVLink XML, ULog formats) -> little-endian numpy dtypes
C_TYPES: Mapping[str, str] = MappingProxyType(
    {
        "float": "<f4",
        "double": "<f8",
        "int8_t": "i1",
        "uint8_t": "u1",
        "int16_t": "<i2",
        "uint16_t": "<u2",
        "int32_t": "<i4",
        "uint32_t": "<u4",
        "int64_t": "<i8",
        "uint64_t": "<u8",
    }
)


def satellite_summary(satellites: ArrayLike) -> dict[str, float] | None:
    """``{"min", "median", "max"}`` of the satellites used over the 3-D fixes given, or None
    when there are none (``metadata["gnss_satellites"]``)."""
    sats = np.asarray(satellites, float).ravel()
    sats = sats[np.isfinite(sats)]
    if not sats.size:
        return None
    return {"min": int(sats.min()), "median": float(np.median(sats)), "max": int(sats.max())}


def interleave_rows(blocks: list[np.ndarray], t: np.ndarray, priority: np.ndarray) -> bytes:
    """Fixed-size records of several kinds as one byte string in time order (equal times by
    priority, then by block and row): one lexsort and one bounded scatter of bytes, no Python
    object per record. For the log writers (DataFlash, ULog).

    Parameters
    ----------
    blocks : list of (n_i, size_i) uint8 arrays
        Each kind's records, one row a record.
    t, priority : (sum n_i,) arrays
        Each record's time stamp and its priority at equal stamps, in block order.
    """
    if not blocks:
        return b""
    sizes = np.array([b.shape[0] for b in blocks])
    total = int(sizes.sum())
    order = np.lexsort((np.arange(total), priority, t))
    position = np.empty(total, np.int64)
    position[order] = np.arange(total)
    lengths = np.repeat([b.shape[1] for b in blocks], sizes)
    offsets = np.zeros(total + 1, np.int64)
    offsets[1:] = np.cumsum(lengths[order])
    out = np.empty(int(offsets[-1]), np.uint8)
    start = 0
    for b in blocks:
        dest = offsets[position[start : start + b.shape[0]]]
        for a in range(0, b.shape[0], 1 << 16):  # bounded index arrays
            d = dest[a : a + (1 << 16)]
            out[(d[:, None] + np.arange(b.shape[1])).ravel()] = b[a : a + (1 << 16)].ravel()
        start += b.shape[0]
    return out.tobytes()


#: the keys of a synthesized flight's metadata (``synth.simulate``) a log may carry as text
#: (MCAP metadata, tlog STATUSTEXT, ULog info): taken from a file, only these are kept, and the
#: numbers among them only where they parse and lie in range (min, max)
SYNTH_KEYS: dict[str, tuple[float, float] | None] = {
    "generator": None,
    "scenario": None,
    "seed": (0.0, 2.0**63),
    "experiment": None,
    "spec": None,
    "duration_s": (0.0, 1e7),
    "outages_s": None,
    "imu_sample_kind": None,
    "imu_time_stamp": None,
    "geoid_undulation_m": (-200.0, 200.0),
    "gnss_latency_s": (0.0, 10.0),
    "start_lat_deg": (-90.0, 90.0),
    "start_lon_deg": (-360.0, 360.0),
    "start_height_msl_m": (-1e4, 1e5),
    "flight_date": None,
    "magnetic_model": None,
    "declination_deg_model": (-180.0, 180.0),
    "compass_dec_deg": (-180.0, 180.0),
    "mag_hard_iron_b_ut": None,
}


def file_metadata(raw: Mapping[str, Any], skipped: Skipped) -> dict[str, str]:
    """A synthesized flight's metadata as a file states it, checked: keys of
    :data:`SYNTH_KEYS` only (a file never sets the reader's own keys), numbers that parse and lie
    in range, a ``seed`` that is an integer, a ``flight_date`` that is an ISO date; the rest is
    dropped and counted (``skipped["file"]["metadata values not understood"]``)."""
    import datetime as dt

    out: dict[str, str] = {}
    bad = 0
    for key, value in raw.items():
        text = str(value)
        if key not in SYNTH_KEYS:
            bad += 1
            continue
        bounds = SYNTH_KEYS[key]
        try:
            if bounds is not None and text != "":
                x = float(text)
                if not bounds[0] <= x <= bounds[1]:
                    raise ValueError(text)
            if key == "seed" and text:
                int(text)
            if key == "flight_date" and text:
                dt.date.fromisoformat(text)
        except ValueError:
            bad += 1
            continue
        out[key] = text
    skipped.add("file", "metadata values not understood", bad)
    return out


def metadata_base(path: Any, fmt: str) -> dict[str, Any]:
    """The metadata every reader starts from."""
    return {"source": str(path), "format": fmt}


def nav_from_sources(
    t: NDArray[np.float64],
    quat_nb: NDArray[np.float64],
    position: tuple[NDArray[np.float64], ...] | None,
    velocity: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    height_datum: str,
    max_gap_s: float = 2.0,
) -> NavStream:
    """A NavStream on the attitude times ``t`` from separately timed sources.

    Parameters
    ----------
    t, quat_nb : (n,), (n, 4)
        Attitude samples (these set the stream's times).
    position : (t_pos, lat, lon, height) or None
        Interpolated linearly onto ``t``; NaN where absent or across gaps over ``max_gap_s``.
    velocity : (t_vel, velocity_n (m, 3)) or None
    """
    from replay.timebase import interp_columns

    n = t.size
    cols: dict[str, np.ndarray] = {"quat_nb": quat_nb}
    if position is not None:
        t_pos, lat, lon, h = position
        geo = interp_columns(t, t_pos, np.column_stack([lat, lon, h]), max_gap_s)
        cols |= {"lat": geo[:, 0], "lon": geo[:, 1], "height_m": geo[:, 2]}
    else:
        cols |= {
            "lat": np.full(n, np.nan),
            "lon": np.full(n, np.nan),
            "height_m": np.full(n, np.nan),
        }
    if velocity is not None:
        cols["velocity_n"] = interp_columns(t, velocity[0], velocity[1], max_gap_s)
    else:
        cols["velocity_n"] = np.full((n, 3), np.nan)
    return NavStream(t=t, height_datum=height_datum, **cols)  # type: ignore[arg-type]
