"""PX4 ULog flight logs (``.ulg``), PX4 1.9 through 1.15: streams of a FlightLog.

:mod:`replay.formats.ulog_bulk` decodes the file (pyulog, PX4's own parser, for the header and
definitions; the data messages in bulk, equal to pyulog's field for field); this module only
knows which topic and field carries what. Topics are ``name[multi_id]``; times are the topics'
``timestamp_sample`` where every sample has one (the sensor's time of validity), else
``timestamp``, both µs since boot on the autopilot's one clock (``hrt_absolute_time``), converted
once to float64 seconds.

==============  ==============================================================================
stream          topics (instance chosen by :class:`ReadOptions`)
==============  ==============================================================================
imu             ``vehicle_imu`` ``delta_angle`` / ``delta_velocity`` over ``*_dt`` (true
                increments, stored as their interval averages) of the EKF's IMU, where that
                instance is logged at least at the ``sensor_combined`` rate (the default
                logging profile logs it at 2 Hz); else ``sensor_combined`` ``gyro_rad`` /
                ``accelerometer_m_s2``, averages over ``*_integral_dt`` (interval averages) of
                the primary IMU, which the EKF uses. Body FRD, rad/s and m/s^2
baro            ``vehicle_air_data``: ``baro_pressure_pa`` Pa, ``baro_alt_meter`` m (standard
                atmosphere, QNH ``SENS_BARO_QNH``: pressure altitude when that is 1013.25 hPa)
gnss            ``vehicle_gps_position`` (the receiver the EKF uses) or ``sensor_gps``, whichever
                has more samples; before 1.15 ``lat`` / ``lon`` deg x 1e7 and ``alt`` mm MSL,
                from 1.15 ``latitude_deg``, ``longitude_deg``, ``altitude_msl_m``; velocity
                ``vel_n_m_s`` .. ``vel_d_m_s`` where ``vel_ned_valid``; ``eph``, ``epv``,
                ``s_variance_m_s`` (1 sigma, 0 = unknown) as the accuracies; ``fix_type`` as
                MAVLink numbers it (PX4's 0 and 8, extrapolated, count as no fix)
mag             ``vehicle_magnetometer`` ``magnetometer_ga`` (calibrated, body FRD), else
                ``sensor_mag`` (uncalibrated); gauss -> tesla
reference       EKF2: ``vehicle_attitude`` ``q`` (body FRD -> NED, Hamilton, scalar first, as
                ``quat_nb``) + ``vehicle_global_position`` (lat, lon deg, ``alt`` m MSL) +
                velocity from ``vehicle_global_position`` ``vel_n`` .. (1.9) or
                ``vehicle_local_position`` ``vx`` .. (later): the selected EKF2 instance
                (``estimator_selector_status``; where it switches instance, the estimate is
                split there and blanked for :data:`SWITCH_BLANK_S`, its validity taken from
                the first instance's status). ``ekf_core`` k > 0 takes instance k's
                ``estimator_attitude`` / ``_global_position`` / ``_local_position`` instead.
                Valid from ``estimator_status.control_mode_flags`` (tilt and yaw aligned;
                GNSS in use) and once the quaternion is no longer identity
truth           ``vehicle_attitude_groundtruth`` + ``vehicle_global_position_groundtruth``
                (+ ``vehicle_local_position_groundtruth`` velocity where the global topic has
                none), SITL only; samples with an identity quaternion (the simulator's state
                not yet set) are dropped
==============  ==============================================================================

Metadata besides the common keys: ``params`` (the :data:`PX4_PARAMS` and every ``EKF2_*``
noise and delay figure the log has), ``logging_profile`` (``SDLOG_PROFILE`` in words),
``logger_dropouts``, ``gnss_layout``, ``gnss_satellites``, ``imu_device`` / ``imu_note``,
``reference_valid``, ``reference_instances`` (the spans of each selected EKF2 instance, where it
switches), ``reference_height_datum``, ``reference_height_note``, ``reference_status``,
``truth_height_datum`` / ``truth_height_note`` / ``truth_height_offset_m`` (or ``truth_note``
where the truth topics hold no state), and ``compass_dec_deg`` from ``EKF2_MAG_DECL`` (the
declination EKF2 states; with ``EKF2_DECL_TYPE`` bit 0 it is the last one its lookup saved).
``skipped["file"]`` counts the logger's dropouts, a message cut off at the end, and the corrupted
stretches pyulog resynchronised over.

As for every format, ``gnss_satellites`` gives the satellites' range over
the 3-D fixes. :func:`parse_ulog` (pyulog's own parse, about 2e5 messages/s) is kept for the
tests and tools that want pyulog's objects; :func:`read_ulog` uses the bulk decoder.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import (
    FIX_2D,
    FIX_3D,
    FIX_NONE,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    MagStream,
    NavStream,
)
from replay.formats import reference
from replay.formats.common import (
    LogFormatError,
    ReadOptions,
    Skipped,
    clean_columns,
    file_metadata,
    flight_date_from_unix_us,
    metadata_base,
    nav_from_sources,
    satellite_summary,
)
from replay.formats.reference import Validity
from replay.formats.ulog_bulk import decode_ulog

FloatArray = NDArray[np.float64]
Topics = Mapping[tuple[str, int], Mapping[str, np.ndarray]]

#: the first bytes of every ULog file: "ULog", then 0x01 0x12 0x35 (a version byte follows)
ULOG_MAGIC = b"ULog\x01\x12\x35"
_GAUSS_T = 1e-4
#: ``accelerometer_timestamp_relative`` of a sensor_combined without an accelerometer sample
_RELATIVE_TIMESTAMP_INVALID = 0x7FFFFFFF
#: a vehicle_imu instance logged at this fraction of the sensor_combined rate or more is used
_FULL_RATE_FRACTION = 0.95
#: estimator_status.control_mode_flags bits (EKF2 ``filter_control_status``, 1.9 .. 1.15)
CS_TILT_ALIGN, CS_YAW_ALIGN, CS_GNSS_POS = 1 << 0, 1 << 1, 1 << 2
#: estimator_status.solution_status_flags: GPS glitch (PX4's bit 10; MAVLink's is "uninitialised")
SS_GPS_GLITCH = 1 << 10
#: the selected estimate is not judged this long after EKF2 switches its primary instance, s
SWITCH_BLANK_S = 1.0
#: the truth's heights are compared with the GNSS over this first stretch of fixes, s
TRUTH_DATUM_SPAN_S = 2.0
#: PX4 parameters kept in ``metadata["params"]`` (besides the EKF2 noise and delay figures)
PX4_PARAMS = (
    "SDLOG_PROFILE",
    "SDLOG_MODE",
    "MAV_TYPE",
    "IMU_INTEG_RATE",
    "IMU_GYRO_RATEMAX",
    "SENS_BARO_QNH",
    *(f"EKF2_{s}_POS_{a}" for s in ("GPS", "IMU") for a in "XYZ"),
    "EKF2_MAG_DECL",
    "EKF2_DECL_TYPE",
    "EKF2_MAG_TYPE",
    "EKF2_HGT_MODE",
    "EKF2_HGT_REF",
    "EKF2_AID_MASK",
    "EKF2_GPS_CTRL",
    "EKF2_MULTI_IMU",
    "EKF2_MULTI_MAG",
)
#: SDLOG_PROFILE bits
_PROFILE_BITS = (
    "default",
    "estimator replay",
    "thermal calibration",
    "system identification",
    "high rate",
    "debug",
    "sensor comparison",
    "computer vision",
    "raw FIFO gyro",
    "raw FIFO accel",
    "MAVLink tunnel",
)
#: MAV_TYPE -> the vehicle names the other readers use
_VEHICLES = {1: "plane", 2: "copter", 3: "copter", 4: "copter", 10: "rover", 12: "sub"}
_VEHICLES |= {13: "copter", 14: "copter", 15: "copter", 19: "plane", 20: "plane", 21: "plane"}
_VEHICLES |= {22: "plane", 29: "copter"}
#: the topics read (pyulog decodes no others)
TOPICS = (
    "sensor_combined",
    "vehicle_imu",
    "sensors_status_imu",
    "vehicle_gps_position",
    "sensor_gps",
    "vehicle_air_data",
    "vehicle_magnetometer",
    "sensor_mag",
    "vehicle_attitude",
    "vehicle_global_position",
    "vehicle_local_position",
    "estimator_status",
    "estimator_selector_status",
    "estimator_attitude",
    "estimator_global_position",
    "estimator_local_position",
    "vehicle_attitude_groundtruth",
    "vehicle_global_position_groundtruth",
    "vehicle_local_position_groundtruth",
)


class _TrackedBytes(io.BytesIO):
    """The file's bytes, remembering what the last read asked for and got (truncation)."""

    def __init__(self, data: bytes) -> None:
        super().__init__(data)
        self.last_read = (0, 0)

    def read(self, size: int | None = -1) -> bytes:
        out = super().read(size)
        self.last_read = (-1 if size is None else size, len(out))
        return out

    def cut_off(self) -> bool:
        """Whether pyulog's last read ran into the end of the file inside a message (its last
        read of a complete file asks for a 3-byte header and gets nothing)."""
        asked, got = self.last_read
        return asked > 0 and got < asked and not (asked == 3 and got == 0)


def _ulog_bytes(path: Path) -> bytes:
    """The file's bytes; LogFormatError when unreadable or without the ULog magic."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    if not data.startswith(ULOG_MAGIC):
        raise LogFormatError(
            f"{path}: not a ULog file (no ULog magic {ULOG_MAGIC.hex(' ')}): starts with "
            f"{data[:8].hex(' ') or 'nothing (empty)'}"
        )
    return data


def parse_ulog(path: str | os.PathLike[str], topics: tuple[str, ...] | None = TOPICS) -> Any:
    """Parse a ULog file with pyulog: ``(ULog, cut_off)``.

    Parameters
    ----------
    path : path-like
    topics : tuple of str or None
        Topics to decode (None: all).

    Returns
    -------
    ulog : pyulog.ULog
    cut_off : bool
        The file ends inside a message (a truncated log; pyulog drops that message).

    Raises
    ------
    LogFormatError
        Unreadable, not a ULog file, or a header pyulog cannot parse.
    """
    from pyulog import ULog

    path = Path(path)
    stream = _TrackedBytes(_ulog_bytes(path))
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pyulog prints its corruption notes
            ulog = ULog(stream, list(topics) if topics is not None else None)
    except Exception as exc:  # pyulog raises its own, struct's and index errors on bad bytes
        text = str(exc).strip() or type(exc).__name__
        raise LogFormatError(f"{path}: pyulog cannot parse it: {text}") from None
    return ulog, stream.cut_off()


def _time_s(d: Mapping[str, np.ndarray]) -> FloatArray:
    """Times, s: ``timestamp_sample`` where every sample has one, else ``timestamp`` (µs)."""
    ts = d.get("timestamp_sample")
    if ts is not None and ts.size and np.all(ts > 0):
        return ts.astype(np.float64) / 1e6
    return d["timestamp"].astype(np.float64) / 1e6


def _vec(d: Mapping[str, np.ndarray], base: str, n: int = 3) -> FloatArray:
    """The array field ``base[0]`` .. ``base[n-1]`` as an (m, n) float64 array."""
    return np.column_stack([d[f"{base}[{i}]"] for i in range(n)]).astype(np.float64)


def _rate_hz(t: FloatArray) -> float:
    """Mean sample rate over the span, Hz (0 with fewer than two samples)."""
    return float((t.size - 1) / (t[-1] - t[0])) if t.size > 1 and t[-1] > t[0] else 0.0


def _instances(topics: Topics, name: str) -> list[int]:
    return sorted(k for (n, k) in topics if n == name)


def _firmware(info: Mapping[str, Any]) -> str:
    """``PX4 1.15.0 beta`` from ``ver_sw_release`` (0xAABBCCTT: major, minor, patch, type)."""
    v = info.get("ver_sw_release")
    if not isinstance(v, int) or v == 0:
        return "PX4" if info.get("sys_name") == "PX4" else ""
    kind = v & 0xFF
    label = (
        "dev"
        if kind < 64
        else "alpha"
        if kind < 128
        else "beta"
        if kind < 192
        else "rc"
        if kind < 255
        else ""
    )
    text = f"PX4 {v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"
    return f"{text} {label}".strip()


def _params(params: Mapping[str, float]) -> dict[str, float]:
    """The parameters a replay or its reader may use (:data:`PX4_PARAMS`, EKF2 figures)."""
    keep = {k: float(params[k]) for k in PX4_PARAMS if k in params}
    keep |= {
        k: float(v)
        for k, v in params.items()
        if k.startswith("EKF2_") and ("NOISE" in k or k.endswith("_DELAY"))
    }
    return dict(sorted(keep.items()))


def _profile(value: float) -> str:
    """SDLOG_PROFILE in words: ``"default, estimator replay"``."""
    bits = int(value)
    names = [name for i, name in enumerate(_PROFILE_BITS) if bits >> i & 1]
    rest = bits & ~((1 << len(_PROFILE_BITS)) - 1)
    if rest:
        names.append(f"bits 0x{rest:x}")
    return f"{bits}: " + (", ".join(names) if names else "none")


def _ekf_instance(topics: Topics) -> tuple[int, str]:
    """The EKF2 instance selected first and how it is known (its switches: :func:`_switches`)."""
    sel = topics.get(("estimator_selector_status", 0))
    if sel is None or not sel["timestamp"].size:
        return 0, "one EKF2 instance (no estimator_selector_status)"
    k = int(sel["primary_instance"][0])
    how = f"estimator_selector_status.primary_instance {k}"
    if switches := _switches(topics):
        how += "; switches " + ", ".join(f"to {b} at {_fmt(t)}" for t, _, b in switches)
    return k, how


def _switches(topics: Topics) -> list[tuple[float, int, int]]:
    """Where EKF2's selector changes its primary instance: ``[(t s, from, to), ...]``, at the
    first selector sample that names the new one."""
    sel = topics.get(("estimator_selector_status", 0))
    if sel is None or sel["timestamp"].size < 2:
        return []
    primary = sel["primary_instance"].astype(np.int64)
    t = _time_s(sel)
    at = np.flatnonzero(primary[1:] != primary[:-1]) + 1
    return [(float(t[i]), int(primary[i - 1]), int(primary[i])) for i in at]


def _split_at_switches(
    nav: NavStream, switches: list[tuple[float, int, int]], first: int
) -> tuple[NavStream, list[dict[str, float | int]], str]:
    """The selected estimate split at EKF2's instance switches: blank for
    :data:`SWITCH_BLANK_S` after each (the vehicle_* topics step to the new instance's estimate
    there, and may still carry the old one's samples), with the instance in charge of each span
    (``[{"instance", "from_s", "to_s"}]``) and a note."""
    if not switches:
        return nav, [], ""
    from replay.reference_check import without_spans
    from replay.timebase import inside_spans

    spans = [(t, t + SWITCH_BLANK_S) for t, _, _ in switches]
    blanked = without_spans(nav, spans)
    n_blank = int(inside_spans(nav.t, spans).sum())
    edges = [float(nav.t[0]) if nav.t.size else math.nan] + [t for t, _, _ in switches]
    ends = [t for t, _, _ in switches] + [float(nav.t[-1]) if nav.t.size else math.nan]
    owners = [first] + [b for _, _, b in switches]
    parts = [
        {"instance": k, "from_s": a, "to_s": b} for k, a, b in zip(owners, edges, ends, strict=True)
    ]
    note = "; split at EKF2 instance switches (" + ", ".join(
        f"{a} -> {b} at {_fmt(t)}" for t, a, b in switches
    )
    note += f"): each blanked for {SWITCH_BLANK_S:g} s after it, {n_blank} samples"
    return blanked, parts, note


def _imu_device(topics: Topics, instance: int) -> int | None:
    """The gyro device id of the EKF's IMU (estimator_status, else sensors_status_imu)."""
    for key, col in (
        (("estimator_status", instance), "gyro_device_id"),
        (("estimator_selector_status", 0), "gyro_device_id"),
        (("sensors_status_imu", 0), "gyro_device_id_primary"),
    ):
        d = topics.get(key)
        if d is not None and col in d and d[col].size and int(d[col][0]) != 0:
            return int(d[col][0])
    return None


def _imu(
    topics: Topics, options: ReadOptions, skipped: Skipped, meta: dict, ekf: int
) -> ImuStream | None:
    """The IMU: the EKF's vehicle_imu increments where logged at full rate, else
    sensor_combined (module docstring). ``ekf`` is the selected EKF2 instance."""
    sc = topics.get(("sensor_combined", 0))
    device = _imu_device(topics, ekf)
    vi_ids = _instances(topics, "vehicle_imu")
    if options.imu:
        if options.imu not in vi_ids:
            have = ", ".join(map(str, vi_ids)) or "none"
            raise LogFormatError(
                f"IMU instance {options.imu} is not in the log (vehicle_imu instances: {have})"
            )
        k = options.imu
    else:
        by_device = [
            i
            for i in vi_ids
            if device is not None and int(topics["vehicle_imu", i]["gyro_device_id"][0]) == device
        ]
        k = by_device[0] if by_device else (vi_ids[0] if vi_ids else -1)
    vi = topics.get(("vehicle_imu", k))
    sc_rate = _rate_hz(sc["timestamp"].astype(np.float64) / 1e6) if sc is not None else 0.0
    vi_rate = _rate_hz(_time_s(vi)) if vi is not None else 0.0
    if device is not None:
        meta["imu_device"] = f"gyro device id {device} (0x{device:06x}), the EKF's"
    if vi is not None and (sc is None or vi_rate >= _FULL_RATE_FRACTION * sc_rate):
        with np.errstate(divide="ignore", invalid="ignore"):
            gyro = _vec(vi, "delta_angle") / (vi["delta_angle_dt"].astype(float)[:, None] / 1e6)
            accel = _vec(vi, "delta_velocity") / (
                vi["delta_velocity_dt"].astype(float)[:, None] / 1e6
            )
        columns = {"gyro_b": gyro, "accel_b": accel}
        if "delta_velocity_clipping" in vi:
            columns["clipped"] = vi["delta_velocity_clipping"] != 0
        t, cols = clean_columns("imu", _time_s(vi), columns, skipped)
        meta["selected"]["imu"] = f"vehicle_imu[{k}] delta_angle / delta_velocity"
        return ImuStream(t=t, sample_kind="interval_average", **cols)
    if options.imu:
        raise LogFormatError(
            f"IMU instance {options.imu}: vehicle_imu[{options.imu}] is logged at only "
            f"{vi_rate:.3g} Hz; sensor_combined ({sc_rate:.3g} Hz) holds the primary IMU only"
        )
    if sc is None:
        return None
    t_raw = sc["timestamp"].astype(np.float64) / 1e6  # the gyro's sample time, end of interval
    gyro = _vec(sc, "gyro_rad")
    accel = _vec(sc, "accelerometer_m_s2")
    no_accel = sc["accelerometer_timestamp_relative"] == _RELATIVE_TIMESTAMP_INVALID
    skipped.add("imu", "no accelerometer sample", int(no_accel.sum()))
    columns = {"gyro_b": gyro, "accel_b": accel}
    if "accelerometer_clipping" in sc:  # per axis bits: the accelerometer clipped in the interval
        columns["clipped"] = sc["accelerometer_clipping"] != 0
    if "accelerometer_integral_dt" in sc:  # the part of its interval each average covers
        columns["covered_s"] = sc["accelerometer_integral_dt"].astype(np.float64) / 1e6
    if no_accel.any():
        t_raw = t_raw[~no_accel]
        columns = {name: col[~no_accel] for name, col in columns.items()}
    t, cols = clean_columns("imu", t_raw, columns, skipped)
    why = f"vehicle_imu at {vi_rate:.3g} Hz" if vi is not None else "no vehicle_imu"
    meta["selected"]["imu"] = f"sensor_combined (primary IMU; {why})"
    spacing = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    integral = float(np.median(sc["gyro_integral_dt"])) / 1e6
    note = f"sensor_combined averages over gyro_integral_dt {integral * 1e3:.2f} ms (median)"
    note += f", logged every {spacing * 1e3:.2f} ms"
    if np.isfinite(spacing) and integral < 0.9 * spacing:
        note += ": each sample averages only the last part of its interval (logger decimation)"
    meta["imu_note"] = note
    clipping = {
        name: int((sc[col] != 0).sum())
        for name, col in (("accel", "accelerometer_clipping"), ("gyro", "gyro_clipping"))
        if col in sc and (sc[col] != 0).any()
    }
    if clipping:
        meta["imu_clipping_samples"] = clipping
    return ImuStream(t=t, sample_kind="interval_average", **cols)


def _fix(fix_type: np.ndarray) -> NDArray[np.int8]:
    """PX4 fix_type (0-1 none, 2 2D, 3 3D, 4 DGPS, 5 RTK float, 6 RTK fixed, 8 extrapolated)
    numbered as MAVLink GPS_FIX_TYPE (1 none, 2 2D, 3 3D, 4-6 the same)."""
    f = fix_type.astype(np.int8)
    return np.where((f >= FIX_2D) & (f <= 6), f, FIX_NONE).astype(np.int8)


def _gnss_topic(topics: Topics, options: ReadOptions) -> tuple[str, Mapping[str, np.ndarray]]:
    """``(label, fields)`` of the GNSS topic to read (``("", {})`` when there is none)."""
    if options.gnss:
        d = topics.get(("sensor_gps", options.gnss))
        if d is None:
            have = ", ".join(map(str, _instances(topics, "sensor_gps"))) or "none"
            raise LogFormatError(
                f"GNSS instance {options.gnss} is not in the log (sensor_gps instances: {have})"
            )
        return f"sensor_gps[{options.gnss}]", d
    found = [
        (name, topics[name, 0])
        for name in ("vehicle_gps_position", "sensor_gps")
        if (name, 0) in topics
    ]
    if not found:
        return "", {}
    name, d = max(found, key=lambda nd: nd[1]["timestamp"].size)  # first wins a tie
    return f"{name}[0]", d


#: a receiver velocity that disagrees with its fixes' own displacement by more (RMS, horizontal,
#: between consecutive fixes) is not used when the receiver does not mark it valid, m/s
VELOCITY_AGREEMENT_MPS = 0.5


def _velocity_agreement(
    t: FloatArray, lat_deg: FloatArray, lon_deg: FloatArray, vel: FloatArray, ok: NDArray
) -> float | None:
    """RMS (m/s) of the horizontal velocity (mean of two consecutive fixes) against their
    displacement over the interval; None with fewer than 10 pairs or no motion."""
    k = np.nonzero(ok)[0]
    if k.size < 11:
        return None
    a, b = k[:-1], k[1:]
    dt = t[b] - t[a]
    good = (dt > 0) & (dt < 1.0)
    a, b, dt = a[good], b[good], dt[good]
    if a.size < 10:
        return None
    radius = 6_371_000.0
    lat = np.radians(lat_deg)
    d_n = np.radians(lat_deg[b] - lat_deg[a]) * radius / dt
    d_e = np.radians(lon_deg[b] - lon_deg[a]) * radius * np.cos(lat[a]) / dt
    mean = 0.5 * (vel[a, :2] + vel[b, :2])
    if np.max(np.hypot(mean[:, 0], mean[:, 1])) < 1.0:
        return None  # no motion to tell a velocity from a zero
    return float(np.sqrt(np.mean((mean[:, 0] - d_n) ** 2 + (mean[:, 1] - d_e) ** 2)))


def _gnss(
    topics: Topics, options: ReadOptions, skipped: Skipped, meta: dict, params: Mapping
) -> GnssStream | None:
    """GNSS fixes in either field layout; NaN position and velocity without a 3-D fix."""
    label, d = _gnss_topic(topics, options)
    if not label:
        return None
    if "latitude_deg" in d:  # PX4 1.15 and later
        lat_deg, lon_deg = d["latitude_deg"].astype(float), d["longitude_deg"].astype(float)
        alt = d["altitude_msl_m"].astype(float)
        meta["gnss_layout"] = "latitude_deg, longitude_deg, altitude_msl_m (PX4 1.15 and later)"
    else:
        lat_deg, lon_deg = d["lat"].astype(float) / 1e7, d["lon"].astype(float) / 1e7
        alt = d["alt"].astype(float) / 1e3
        meta["gnss_layout"] = "lat, lon deg x 1e7, alt mm (PX4 before 1.15)"
    fix = _fix(d["fix_type"])
    nan = np.where(fix >= FIX_3D, 1.0, np.nan)
    vel = np.column_stack([d[f"vel_{a}_m_s"] for a in "ned"]).astype(float)
    vel_ok = np.ones(fix.size)
    if "vel_ned_valid" in d:
        valid = d["vel_ned_valid"] != 0
        if not valid[fix >= FIX_3D].any():  # PX4 1.9's SITL never sets it
            t_s = d["timestamp"].astype(np.float64) / 1e6
            agree = _velocity_agreement(t_s, lat_deg, lon_deg, vel, fix >= FIX_3D)
            if agree is not None and agree < VELOCITY_AGREEMENT_MPS:
                valid[:] = True
                meta["gnss_velocity_note"] = (
                    f"vel_ned_valid is 0 on every fix, but the velocities agree with the fixes' "
                    f"own displacement to {agree:.2f} m/s RMS: used"
                )
            else:
                meta["gnss_velocity_note"] = "vel_ned_valid is 0 on every fix: no velocity"
        vel_ok = np.where(valid, 1.0, np.nan)
    vel *= (nan * vel_ok)[:, None]

    def accuracy(col: str) -> FloatArray:  # 0 (and below) means "not reported"
        v = d[col].astype(float)
        return np.where(v > 0.0, v, np.nan) * nan

    t, cols = clean_columns(
        "gnss",
        d["timestamp"].astype(np.float64) / 1e6,  # the time EKF2_GPS_DELAY is stated from
        {
            "lat": np.radians(lat_deg) * nan,
            "lon": np.radians(lon_deg) * nan,
            "height_m": alt * nan,
            "velocity_n": vel,
            "fix": fix,
            "h_acc_m": accuracy("eph"),
            "v_acc_m": accuracy("epv"),
            "speed_acc_mps": accuracy("s_variance_m_s"),
        },
        skipped,
        required=(),
    )
    if "satellites_used" in d and (sats := satellite_summary(d["satellites_used"][fix >= FIX_3D])):
        meta["gnss_satellites"] = sats
    latency = None
    if params.get("EKF2_GPS_DELAY", 0.0) > 0.0:
        latency = float(params["EKF2_GPS_DELAY"]) / 1e3
        meta["gnss_latency_source"] = "parameter EKF2_GPS_DELAY"
    meta["selected"]["gnss"] = label
    if "time_utc_usec" in d and "flight_date" not in meta:
        if date := flight_date_from_unix_us(d["time_utc_usec"][fix >= FIX_3D]):
            meta["flight_date"] = date
            meta["flight_date_source"] = f"{label} time_utc_usec"
    return GnssStream(t=t, height_datum="msl", latency_s=latency, **cols)


def _baro(
    topics: Topics, options: ReadOptions, skipped: Skipped, meta: dict, params: Mapping
) -> BaroStream | None:
    """vehicle_air_data pressure, and its ISA altitude where QNH is the standard one."""
    d = topics.get(("vehicle_air_data", options.baro))
    if d is None:
        if options.baro:
            have = ", ".join(map(str, _instances(topics, "vehicle_air_data"))) or "none"
            raise LogFormatError(
                f"baro instance {options.baro} is not in the log (vehicle_air_data: {have})"
            )
        return None
    columns = {"pressure_pa": d["baro_pressure_pa"].astype(float)}
    qnh = float(params.get("SENS_BARO_QNH", 1013.25))
    if abs(qnh - 1013.25) < 0.005:
        columns["altitude_m"] = d["baro_alt_meter"].astype(float)
    else:
        meta["baro_note"] = f"baro_alt_meter is on QNH {qnh:g} hPa, not ISA: pressure only"
    t, cols = clean_columns("baro", _time_s(d), columns, skipped, positive=("pressure_pa",))
    meta["selected"]["baro"] = f"vehicle_air_data[{options.baro}]"
    return BaroStream(t=t, altitude_datum="isa_msl", **cols)


def _mag(topics: Topics, options: ReadOptions, skipped: Skipped, meta: dict) -> MagStream | None:
    """Magnetometer field, tesla, body FRD."""
    k = options.mag
    if ("vehicle_magnetometer", k) in topics:
        d, label = topics["vehicle_magnetometer", k], f"vehicle_magnetometer[{k}]"
        field = _vec(d, "magnetometer_ga")
    elif ("sensor_mag", k) in topics:
        d, label = topics["sensor_mag", k], f"sensor_mag[{k}] (uncalibrated)"
        field = np.column_stack([d["x"], d["y"], d["z"]]).astype(float)
    else:
        return None
    t, cols = clean_columns("mag", _time_s(d), {"field_b": field * _GAUSS_T}, skipped)
    meta["selected"]["mag"] = label
    return MagStream(t=t, **cols)


def _first(t: FloatArray, ok: NDArray[np.bool_]) -> float:
    return float(t[np.argmax(ok)]) if ok.size and ok.any() else math.nan


def _fmt(t: float) -> str:
    return "never" if math.isnan(t) else f"{t:.2f} s"


def _first_fix_s(gnss: GnssStream | None) -> float:
    if gnss is None:
        return math.nan
    return _first(gnss.t, (gnss.fix >= FIX_3D) & np.isfinite(gnss.lat))


def _later(a: float, b: float) -> float:
    """The later of two times, NaN (never) when either is."""
    return math.nan if math.isnan(a) or math.isnan(b) else max(a, b)


def _validity(
    status: Mapping[str, np.ndarray] | None,
    label: str,
    t_q: float,
    first_fix_s: float,
    n_identity: int = 0,
) -> Validity:
    """Where the EKF's output is valid: from its control-mode flags (tilt and yaw aligned;
    GNSS position in use), and not before ``t_q``, its first quaternion that is not identity.
    Without a status: attitude from ``t_q``, position from the first 3-D fix.

    Parameters
    ----------
    status : mapping of arrays or None
        The instance's estimator_status.
    label : str
        Its name, for ``how``.
    t_q : float
        First time the quaternion is not identity, s (NaN: never).
    first_fix_s : float
        First 3-D GNSS fix, s (NaN: none).
    n_identity : int
        How many samples before ``t_q`` hold the identity quaternion.
    """
    if status is not None and "control_mode_flags" in status and status["timestamp"].size:
        ts = status["timestamp"].astype(np.float64) / 1e6
        flags = status["control_mode_flags"].astype(np.int64)
        aligned = (flags & CS_TILT_ALIGN != 0) & (flags & CS_YAW_ALIGN != 0)
        gnss = aligned & (flags & CS_GNSS_POS != 0)
        t_att, t_pos = _first(ts, aligned), _first(ts, gnss)
        how = (
            f"{label}.control_mode_flags: tilt and yaw aligned from {_fmt(t_att)}, GNSS "
            f"position in use from {_fmt(t_pos)}"
        )
        if not math.isnan(t_pos) and (lost := (ts > t_pos) & ~gnss).any():
            how += f" (not in use in {int(lost.sum())} of the later samples, kept)"
        if n_identity:
            how += f"; the quaternion is identity in its first {n_identity} samples, until "
            how += _fmt(t_q)
    else:
        t_att, t_pos = t_q, first_fix_s
        how = "no estimator_status: attitude from its first non-identity quaternion "
        how += f"({_fmt(t_q)}), position from the first 3-D GNSS fix ({_fmt(first_fix_s)})"
    t_att = _later(t_att, t_q)
    return Validity(t_att, _later(t_pos, t_att), how)


def _identity(q: FloatArray) -> NDArray[np.bool_]:
    """Rows that are exactly the identity (or all zero): an attitude not yet set."""
    return np.all(q == (1.0, 0.0, 0.0, 0.0), axis=1) | np.all(q == 0.0, axis=1)


def _velocity(
    gpos: Mapping[str, np.ndarray] | None,
    lpos: Mapping[str, np.ndarray] | None,
    skipped: Skipped,
    stream: str,
    names: list[str],
) -> tuple[FloatArray, FloatArray] | None:
    """NED velocity (t, (m, 3)) from a global position topic's vel_n.. (1.9), else a local
    position topic's vx.. where ``v_xy_valid`` and ``v_z_valid``; ``names`` gets its source."""
    if gpos is not None and "vel_n" in gpos:
        d, cols, which = gpos, ("vel_n", "vel_e", "vel_d"), "global"
    elif lpos is not None and "vx" in lpos:
        d, cols, which = lpos, ("vx", "vy", "vz"), "local"
    else:
        return None
    v = np.column_stack([d[c] for c in cols]).astype(float)
    if which == "local" and "v_xy_valid" in d:
        v[d["v_xy_valid"] == 0, :2] = np.nan
        v[d["v_z_valid"] == 0, 2] = np.nan
    t, c = clean_columns(stream, _time_s(d), {"v": v}, skipped, required=())
    names.append(which)
    return t, c["v"]


def _position(
    gpos: Mapping[str, np.ndarray] | None, skipped: Skipped, stream: str
) -> tuple[FloatArray, ...] | None:
    if gpos is None or not gpos["timestamp"].size:
        return None
    t, c = clean_columns(
        stream,
        _time_s(gpos),
        {
            "lat": np.radians(gpos["lat"].astype(float)),
            "lon": np.radians(gpos["lon"].astype(float)),
            "h": gpos["alt"].astype(float),
        },
        skipped,
    )
    return t, c["lat"], c["lon"], c["h"]


def _reference(
    topics: Topics,
    options: ReadOptions,
    skipped: Skipped,
    meta: dict,
    gnss: GnssStream | None,
    ekf: tuple[int, str],
) -> NavStream | None:
    """EKF2's estimate, valid where it is (module docstring), with its datum stated."""
    k = options.ekf_core or 0
    if k:
        have = _instances(topics, "estimator_attitude")
        if k not in have:
            raise LogFormatError(
                f"EKF core {k} is not in the log (estimator_attitude instances: "
                f"{', '.join(map(str, have)) or 'none'})"
            )
        names = ("estimator_attitude", "estimator_global_position", "estimator_local_position")
        att, gpos, lpos = (topics.get((n, k)) for n in names)
        instance, how = k, f"ekf_core {k}"
        label = f"estimator_attitude[{k}] + estimator_global_position[{k}] (EKF2 instance {k})"
    else:
        names = ("vehicle_attitude", "vehicle_global_position", "vehicle_local_position")
        att, gpos, lpos = (topics.get((n, 0)) for n in names)
        instance, how = ekf
        label = f"vehicle_attitude + vehicle_global_position (EKF2 instance {instance}: {how})"
    if att is None or not att["timestamp"].size:
        return None
    q_raw = _vec(att, "q", 4)
    t_raw = _time_s(att)
    ident = _identity(q_raw)
    t_q = _first(t_raw, ~ident)
    t, cols = clean_columns("reference", t_raw, {"q": q_raw}, skipped)
    position = _position(gpos, skipped, "reference")
    vel_from: list[str] = []
    velocity = _velocity(gpos, lpos, skipped, "reference", vel_from)
    status = topics.get(("estimator_status", instance))
    validity = _validity(
        status, f"estimator_status[{instance}]", t_q, _first_fix_s(gnss), int(ident.sum())
    )
    if position is None:
        validity = Validity(
            validity.attitude_from_s, math.nan, validity.how + f"; no {names[1]}: no position"
        )
    nav = nav_from_sources(t, cols["q"], position, velocity, "msl")
    valid = reference.blank(nav, validity)
    if not k:
        valid, parts, note = _split_at_switches(valid, _switches(topics), instance)
        if parts:
            meta["reference_instances"] = parts
            validity = Validity(
                validity.attitude_from_s, validity.position_from_s, validity.how + note
            )
    judged = valid if np.isfinite(valid.height_m).any() else nav
    datum = reference.height_datum(judged, gnss)
    if vel_from:
        label += f", velocity from {names[1] if vel_from[0] == 'global' else names[2]}"
    meta["selected"]["reference"] = label
    meta["reference_valid"] = validity.as_dict()
    meta["reference_height_datum"] = datum.datum
    meta["reference_height_note"] = datum.note
    if status is not None and "solution_status_flags" in status:
        ss = status["solution_status_flags"].astype(np.int64)
        faults = status.get("filter_fault_flags", np.zeros(0))
        meta["reference_status"] = {
            "samples": int(ss.size),
            "gps_glitch": int((ss & SS_GPS_GLITCH != 0).sum()),
            "filter_faults": int((np.asarray(faults) != 0).sum()),
        }
    return valid


def _truth_datum(truth: NavStream, gnss: GnssStream | None) -> tuple[str, str, float]:
    """(datum, note, offset m) of the truth's heights, by the GNSS MSL heights over the first
    :data:`TRUTH_DATUM_SPAN_S` of fixes the truth covers (the vehicle on the ground)."""
    from replay.timebase import interp_columns

    h = truth.height_m
    ok = np.isfinite(h)
    if not ok.any():
        return "unknown", "the truth has no heights", math.nan
    if gnss is None:
        return "msl", "taken as MSL (the simulator's altitude): no GNSS to check it", math.nan
    fix = (gnss.fix >= FIX_3D) & np.isfinite(gnss.height_m)
    fix &= (gnss.t >= truth.t[ok][0]) & (gnss.t <= truth.t[ok][-1])
    if not fix.any():
        return "msl", "taken as MSL: no GNSS fix while the truth has heights", math.nan
    t_fix = gnss.t[fix]
    first = t_fix <= t_fix[0] + TRUTH_DATUM_SPAN_S
    h_truth = interp_columns(t_fix[first], truth.t[ok], h[ok], 1.0)
    diff = gnss.height_m[fix][first] - h_truth
    if not np.isfinite(diff).any():
        return "unknown", "the truth has no heights within 1 s of the first fixes", math.nan
    offset = float(np.nanmedian(diff))
    span = f"over the first {TRUTH_DATUM_SPAN_S:g} s of fixes ({t_fix[0]:.2f} s on)"
    text = f"{offset:+.2f} m (median) from the GNSS MSL heights {span}"
    if abs(offset) <= reference.MSL_TOLERANCE_M:
        return "msl", f"MSL (the simulator's altitude): {text}", offset
    return "unknown", f"the truth's heights are {text}: their datum is unknown", offset


def _truth(
    topics: Topics, skipped: Skipped, meta: dict, gnss: GnssStream | None
) -> NavStream | None:
    """The simulator's ground truth (SITL), its height datum stated (module docstring)."""
    att = topics.get(("vehicle_attitude_groundtruth", 0))
    if att is None or not att["timestamp"].size:
        return None
    gpos = topics.get(("vehicle_global_position_groundtruth", 0))
    lpos = topics.get(("vehicle_local_position_groundtruth", 0))
    q = _vec(att, "q", 4)
    t_raw = _time_s(att)
    unset = _identity(q)
    skipped.add("truth", "identity quaternion (the simulator's state not set)", int(unset.sum()))
    if unset.all():
        meta["truth_note"] = (
            "vehicle_attitude_groundtruth holds the identity quaternion throughout: the "
            "simulator published no state, there is no truth"
        )
        return None
    t, cols = clean_columns("truth", t_raw[~unset], {"q": q[~unset]}, skipped)
    position = _position(gpos, skipped, "truth")
    vel_from: list[str] = []
    velocity = _velocity(gpos, lpos, skipped, "truth", vel_from)
    nav = nav_from_sources(t, cols["q"], position, velocity, "msl", max_gap_s=1.0)
    datum, note, offset = _truth_datum(nav, gnss)
    if lpos is not None and "z" in lpos and lpos["z"].size:
        z0 = float(lpos["z"][0])
        ref_alt = float(lpos["ref_alt"][0]) if "ref_alt" in lpos else math.nan
        note += (
            f"; vehicle_local_position_groundtruth.z reads {z0:+.2f} m at its start (down, about "
            f"its origin at ref_alt {ref_alt:.2f} m): not used"
        )
    if datum == "unknown":
        nav = NavStream(
            t=nav.t,
            lat=nav.lat,
            lon=nav.lon,
            height_m=np.full(nav.t.shape, np.nan),
            velocity_n=nav.velocity_n,
            quat_nb=nav.quat_nb,
            height_datum="msl",
        )
        note += "; the truth's heights are left out"
    meta["truth_height_datum"] = datum
    meta["truth_height_note"] = note
    if np.isfinite(offset):
        meta["truth_height_offset_m"] = offset
    source = "vehicle_attitude_groundtruth"
    if position is not None:
        source += " + vehicle_global_position_groundtruth"
    if vel_from == ["local"]:
        source += " + vehicle_local_position_groundtruth velocity"
    meta["selected"]["truth"] = source
    return nav


def _dropouts(durations_ms: np.ndarray, skipped: Skipped, meta: dict) -> None:
    """The logger's dropouts (their durations, ms) into ``skipped["file"]`` and
    ``metadata["logger_dropouts"]``."""
    ms = [float(d) for d in durations_ms]
    skipped.add("file", "logger dropouts", len(ms))
    meta["logger_dropouts"] = {
        "count": len(ms),
        "total_s": sum(ms) / 1e3,
        "longest_s": (max(ms) / 1e3) if ms else 0.0,
    }


#: info keys carrying a synthesized flight's metadata (``replay.formats.ulog_write``):
#: ``insreplay_seed`` ...
INFO_PREFIX = "insreplay_"


def synth_metadata(info: Mapping[str, Any]) -> dict[str, str]:
    """The flight metadata an insreplay-written ULog carries in its info messages
    (``insreplay_<key>``), by key; empty for any other ULog.

    Parameters
    ----------
    info : mapping
        pyulog's ``ULog.msg_info_dict``.
    """
    return {k[len(INFO_PREFIX) :]: str(v) for k, v in info.items() if k.startswith(INFO_PREFIX)}


def read_ulog(path: str | os.PathLike[str], options: ReadOptions | None = None) -> FlightLog:
    """Read a PX4 ULog ``.ulg`` into a :class:`FlightLog` (module docstring for sources).

    Parameters
    ----------
    path : path-like
    options : ReadOptions, optional
        ``imu`` / ``gnss`` / ``baro`` / ``mag`` instance (0: the EKF's IMU, the receiver it
        uses, instance 0), ``ekf_core`` (0: the selected EKF2 instance).

    Returns
    -------
    FlightLog
        Times in s since boot; metadata as the module docstring says.

    Raises
    ------
    LogFormatError
        Unreadable, not a ULog file, no data messages (truncated in its definitions), none of
        the topics mapped here, or an instance the options ask for that the log lacks. One
        line: the file and what is wrong.
    """
    options = options or ReadOptions()
    path = Path(path)
    data = _ulog_bytes(path)  # its errors name the file
    try:
        ulog = decode_ulog(data, TOPICS)
    except LogFormatError as exc:
        raise LogFormatError(f"{path}: {exc}") from None
    cut_off = ulog.cut_off
    where = f"{path.stat().st_size} bytes" + (", cut off inside a message" if cut_off else "")
    if not ulog.datasets:
        corrupt = "corrupted, " if ulog.corrupted else ""
        raise LogFormatError(
            f"{path}: a ULog without data messages of the topics insreplay reads ({corrupt}"
            f"{where}; it needs sensor_combined or vehicle_imu, vehicle_gps_position or "
            "sensor_gps, vehicle_air_data)"
        )
    topics = ulog.topics
    skipped = Skipped()
    skipped.add("file", "truncated message at the end", int(cut_off))
    skipped.add("file", "corrupted data (pyulog resynchronised)", int(ulog.corrupted))
    meta: dict[str, Any] = metadata_base(path, "ulog")
    info = ulog.info
    meta |= file_metadata(synth_metadata(info), skipped)  # a synthesized flight's seed, spec ...
    params = {
        k: v
        for k, v in ulog.initial_parameters.items()
        if isinstance(v, int | float) and math.isfinite(v)
    }
    skipped.add("file", "parameters not finite numbers", len(ulog.initial_parameters) - len(params))
    meta["vehicle"] = _VEHICLES.get(int(params.get("MAV_TYPE", -1)), "")
    meta["firmware"] = _firmware(info)
    if info.get("ver_hw"):
        meta["hardware"] = str(info["ver_hw"])
    meta["clock"] = (
        "ULog timestamps: µs since boot (hrt_absolute_time); sensors at timestamp_sample "
        "where logged, sensor_combined and GNSS at timestamp"
    )
    meta["selected"] = {}
    if kept := _params(params):
        meta["params"] = kept
    if "SDLOG_PROFILE" in params:
        meta["logging_profile"] = _profile(params["SDLOG_PROFILE"])
    if params.get("EKF2_MAG_DECL", 0.0) != 0.0:
        meta["compass_dec_deg"] = f"{float(params['EKF2_MAG_DECL']):.6f}"
    _dropouts(ulog.dropout_ms, skipped, meta)
    ekf = _ekf_instance(topics)
    meta["ekf_instances"] = len(_instances(topics, "estimator_status")) or 1
    try:
        gnss = _gnss(topics, options, skipped, meta, params)
        log = FlightLog(
            imu=_imu(topics, options, skipped, meta, ekf[0]),
            baro=_baro(topics, options, skipped, meta, params),
            gnss=gnss,
            mag=_mag(topics, options, skipped, meta),
            reference=_reference(topics, options, skipped, meta, gnss, ekf),
            truth=_truth(topics, skipped, meta, gnss),
            metadata=meta,
        )
    except LogFormatError as exc:  # a choice the log cannot meet
        raise LogFormatError(f"{path}: {exc}") from None
    except (KeyError, ValueError) as exc:  # a layout without the fields we need
        raise LogFormatError(f"{path}: unexpected topic layout: {exc}") from None
    if log.imu is None and log.gnss is None and log.baro is None:
        names = sorted({n for n, _ in topics})
        raise LogFormatError(
            f"{path}: none of the IMU, GNSS or baro topics insreplay reads ({where}; it has "
            f"{', '.join(names)})"
        )
    meta["skipped"] = skipped.as_dict()
    return log
