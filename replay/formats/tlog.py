"""MAVLink telemetry logs (``.tlog``): insreplay's own writer and reader.

A tlog record is an 8-byte big-endian time (µs since the Unix epoch, the logger's clock) and one
MAVLink 2 frame. insreplay writes its record times on the **vehicle clock**: record time =
``epoch_base + vehicle time``, with ``epoch_base`` stated by SYSTEM_TIME (``time_unix_usec`` -
``time_boot_ms``), so that messages with no time field (SIM_STATE) keep their time exactly.

Messages written (sysid 1, compid 1, MAVLink 2; FRD / NED axes as MAVLink defines them):

==================  ======  =====================================================================
message             rate    content
==================  ======  =====================================================================
HEARTBEAT           1 Hz    fixed wing, generic autopilot
SYSTEM_TIME         1 Hz    Unix time and time since boot
STATUSTEXT          once    ``insreplay:key=value`` lines of the log metadata
HIGHRES_IMU         IMU     ``time_usec``; x/y/z acc (m/s^2) and gyro (rad/s), float32;
                            ``fields_updated`` = 0x3F (acc and gyro)
SCALED_PRESSURE     baro    ``press_abs`` hPa (float32), ISA temperature at the true altitude
GPS_INPUT           GNSS    degE7 lat/lon, MSL alt, float NED velocity, accuracies; fix_type 1 in
                            outages (position and velocity zero then, as receivers report)
GPS_RAW_INT         GNSS    the same fix for ground-station tools (alt mm MSL, alt_ellipsoid)
SIM_STATE           truth   attitude quaternion and Euler angles, lat_int/lon_int degE7 (lat/lon
                            float deg too), MSL alt, NED velocity; IMU fields left zero
DEBUG_VECT          truth   true sensor errors (FRD): ``ACC_BIAS``, ``ACC_DRIFT``, ``GYR_BIAS``,
                            ``GYR_DRIFT`` (x, y, z) and ``BARO_DH`` (x = baro dynamic error, m)
==================  ======  =====================================================================

HIGHRES_IMU carries float32, so precision tests use the MCAP (float64) as the reference.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay import atmosphere
from replay.flightlog import (
    FIX_3D,
    FIX_NONE,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    NavStream,
    SensorErrorStream,
)
from replay.formats.atomic import atomic_output
from replay.formats.mavlink_bulk import MavBatch, decode_tlog, encode_tlog
from replay.rotation import euler_from_quat

FloatArray = NDArray[np.float64]

#: record time of vehicle time 0: 2026-01-01T00:00:00Z, µs since the Unix epoch
EPOCH_BASE_US = 1_767_225_600_000_000
_GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06
_GPS_LEAP_S = 18
_UINT16_MAX = 65535
_FIX_NO, _FIX_3D_MAV = 1, 3
MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, MAV_STATE_ACTIVE = 1, 0, 4
HIGHRES_FIELDS_ACC_GYRO = 0x3F
SENSOR_ERROR_VECTORS = {
    "ACC_BIAS": "accel_bias_b",
    "ACC_DRIFT": "accel_drift_b",
    "GYR_BIAS": "gyro_bias_b",
    "GYR_DRIFT": "gyro_drift_b",
}
STATUSTEXT_PREFIX = "insreplay:"


class TlogFormatError(ValueError):
    """A tlog cannot be read as an insreplay log (says which file and what)."""


def _us(t: FloatArray) -> NDArray[np.int64]:
    return np.round(np.asarray(t, dtype=float) * 1e6).astype(np.int64)


def _deg_e7(angle_rad: FloatArray) -> NDArray[np.int32]:
    return np.round(np.degrees(np.nan_to_num(angle_rad)) * 1e7).astype(np.int32)


def _gps_time(t: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """GPS week and time of week (ms) of vehicle times, with the fixed epoch base."""
    gps_ms = (
        EPOCH_BASE_US // 1000
        + np.round(t * 1e3).astype(np.int64)
        - (_GPS_EPOCH_UNIX_S - _GPS_LEAP_S) * 1000
    )
    week_ms = 7 * 86400 * 1000
    return gps_ms // week_ms, gps_ms % week_ms


def _metadata_lines(metadata: Mapping[str, str]) -> list[str]:
    lines = []
    for key, value in metadata.items():
        text = f"{STATUSTEXT_PREFIX}{key}={value}"
        if len(text) > 50:  # STATUSTEXT holds 50 characters: split long values
            lines.extend(text[i : i + 50] for i in range(0, len(text), 50))
        else:
            lines.append(text)
    return lines


def _housekeeping(duration_s: float, metadata: Mapping[str, str]) -> list[MavBatch]:
    t_s = np.arange(0.0, math.floor(duration_s) + 1.0)
    rec = EPOCH_BASE_US + _us(t_s)
    lines = _metadata_lines(metadata)
    return [
        MavBatch(
            "HEARTBEAT",
            rec,
            {
                "type": MAV_TYPE_FIXED_WING,
                "autopilot": MAV_AUTOPILOT_GENERIC,
                "system_status": MAV_STATE_ACTIVE,
                "mavlink_version": 3,
            },
            priority=-3,
        ),
        MavBatch(
            "SYSTEM_TIME",
            rec,
            {"time_unix_usec": rec, "time_boot_ms": _us(t_s) // 1000},
            priority=-2,
        ),
        MavBatch(
            "STATUSTEXT",
            np.full(len(lines), EPOCH_BASE_US, np.int64),
            {"severity": 6, "text": np.array([s.encode() for s in lines])},
            priority=-1,
        ),
    ]


def _gnss_batches(g: GnssStream, undulation_m: float) -> list[MavBatch]:
    ok = g.fix >= FIX_3D
    height_ell = g.height_m if g.height_datum == "ellipsoid" else g.height_m + undulation_m
    alt_msl = np.where(ok, height_ell - undulation_m, 0.0)
    vel = np.where(ok[:, None], np.nan_to_num(g.velocity_n), 0.0)
    h_acc = np.where(ok, np.nan_to_num(g.h_acc_m), 0.0)
    v_acc = np.where(ok, np.nan_to_num(g.v_acc_m), 0.0)
    s_acc = np.where(ok, np.nan_to_num(g.speed_acc_mps), 0.0)
    lat = np.where(ok, _deg_e7(g.lat), 0)
    lon = np.where(ok, _deg_e7(g.lon), 0)
    fix = np.where(ok, _FIX_3D_MAV, _FIX_NO)
    sats = np.where(ok, 12, 0)
    week, tow = _gps_time(g.t)
    rec = EPOCH_BASE_US + _us(g.t)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cog = np.where(
        speed > 0.1, np.round(np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) % 360 * 100), _UINT16_MAX
    )
    return [
        MavBatch(
            "GPS_INPUT",
            rec,
            {
                "time_usec": _us(g.t),
                "gps_id": 0,
                "ignore_flags": 0,
                "time_week_ms": tow,
                "time_week": week,
                "fix_type": fix,
                "lat": lat,
                "lon": lon,
                "alt": alt_msl,
                "hdop": float(_UINT16_MAX),
                "vdop": float(_UINT16_MAX),
                "vn": vel[:, 0],
                "ve": vel[:, 1],
                "vd": vel[:, 2],
                "speed_accuracy": s_acc,
                "horiz_accuracy": h_acc,
                "vert_accuracy": v_acc,
                "satellites_visible": sats,
            },
            priority=1,
        ),
        MavBatch(
            "GPS_RAW_INT",
            rec,
            {
                "time_usec": _us(g.t),
                "fix_type": fix,
                "lat": lat,
                "lon": lon,
                "alt": np.round(alt_msl * 1e3).astype(np.int32),
                "eph": _UINT16_MAX,
                "epv": _UINT16_MAX,
                "vel": np.round(speed * 100).astype(np.uint16),
                "cog": cog.astype(np.uint16),
                "satellites_visible": sats,
                "alt_ellipsoid": np.where(ok, np.round(np.nan_to_num(height_ell) * 1e3), 0).astype(
                    np.int32
                ),
                "h_acc": np.round(h_acc * 1e3).astype(np.uint32),
                "v_acc": np.round(v_acc * 1e3).astype(np.uint32),
                "vel_acc": np.round(s_acc * 1e3).astype(np.uint32),
            },
            priority=2,
        ),
    ]


def _truth_batches(log: FlightLog, undulation_m: float) -> list[MavBatch]:
    out: list[MavBatch] = []
    tr = log.truth
    if tr is not None:
        roll, pitch, yaw = euler_from_quat(tr.quat_nb)
        h_msl = tr.height_m - undulation_m if tr.height_datum == "ellipsoid" else tr.height_m
        fields: dict[str, object] = {
            "q1": tr.quat_nb[:, 0],
            "q2": tr.quat_nb[:, 1],
            "q3": tr.quat_nb[:, 2],
            "q4": tr.quat_nb[:, 3],
            "roll": roll,
            "pitch": pitch,
            "yaw": yaw,
            "lat": np.degrees(tr.lat),
            "lon": np.degrees(tr.lon),
            "alt": h_msl,
            "vn": tr.velocity_n[:, 0],
            "ve": tr.velocity_n[:, 1],
            "vd": tr.velocity_n[:, 2],
            "lat_int": _deg_e7(tr.lat),
            "lon_int": _deg_e7(tr.lon),
        }
        out.append(MavBatch("SIM_STATE", EPOCH_BASE_US + _us(tr.t), fields, priority=3))
    e = log.sensor_errors
    if e is not None:
        rec = EPOCH_BASE_US + _us(e.t)
        for name, attr in SENSOR_ERROR_VECTORS.items():
            v = getattr(e, attr)
            out.append(
                MavBatch(
                    "DEBUG_VECT",
                    rec,
                    {
                        "name": name.encode(),
                        "time_usec": _us(e.t),
                        "x": v[:, 0],
                        "y": v[:, 1],
                        "z": v[:, 2],
                    },
                    priority=4,
                )
            )
        out.append(
            MavBatch(
                "DEBUG_VECT",
                rec,
                {"name": b"BARO_DH", "time_usec": _us(e.t), "x": e.baro_dynamic_error_m},
                priority=4,
            )
        )
    return out


def write_tlog(path: str | os.PathLike[str], log: FlightLog) -> int:
    """Write a synthetic flight log as a MAVLink 2 tlog (temporary file, then rename).

    Returns the number of MAVLink messages written.
    """
    undulation = float(log.metadata.get("geoid_undulation_m", 0.0))
    ends = [s.t[-1] for s in (log.imu, log.baro, log.gnss, log.truth) if s is not None and s.t.size]
    batches = _housekeeping(max(ends, default=0.0), log.metadata)
    if log.imu is not None:
        imu = log.imu
        batches.append(
            MavBatch(
                "HIGHRES_IMU",
                EPOCH_BASE_US + _us(imu.t),
                {
                    "time_usec": _us(imu.t),
                    "xacc": imu.accel_b[:, 0],
                    "yacc": imu.accel_b[:, 1],
                    "zacc": imu.accel_b[:, 2],
                    "xgyro": imu.gyro_b[:, 0],
                    "ygyro": imu.gyro_b[:, 1],
                    "zgyro": imu.gyro_b[:, 2],
                    "fields_updated": HIGHRES_FIELDS_ACC_GYRO,
                    "id": 0,
                },
            )
        )
    if log.baro is not None:
        if log.baro.pressure_pa is None:
            raise ValueError("the tlog writer needs baro pressure")
        h = atmosphere.altitude_from_pressure(log.baro.pressure_pa)
        temp_c = atmosphere.T0 - atmosphere.LAPSE * h - 273.15
        batches.append(
            MavBatch(
                "SCALED_PRESSURE",
                EPOCH_BASE_US + _us(log.baro.t),
                {
                    "time_boot_ms": _us(log.baro.t) // 1000,
                    "press_abs": log.baro.pressure_pa / 100.0,
                    "temperature": np.round(temp_c * 100).astype(np.int16),
                },
            )
        )
    if log.gnss is not None:
        batches.extend(_gnss_batches(log.gnss, undulation))
    batches.extend(_truth_batches(log, undulation))
    data = encode_tlog(batches)
    with atomic_output(path) as f:
        f.write(data)
    return sum(int(b.record_time_us.size) for b in batches)


# --- reading ----------------------------------------------------------------------------------


def _statustext_metadata(msgs: Mapping[str, np.ndarray]) -> dict[str, str]:
    if "STATUSTEXT" not in msgs:
        return {}
    text = "".join(
        (raw.split(b"\0", 1)[0]).decode("utf-8", "replace") for raw in msgs["STATUSTEXT"]["text"]
    )
    meta: dict[str, str] = {}
    for chunk in text.split(STATUSTEXT_PREFIX)[1:]:
        key, _, value = chunk.partition("=")
        meta[key] = value
    return meta


def _boot_offset_us(msgs: Mapping[str, np.ndarray]) -> int:
    """Record time minus vehicle time, from SYSTEM_TIME (else time-stamped messages)."""
    if "SYSTEM_TIME" in msgs and msgs["SYSTEM_TIME"].size:
        m = msgs["SYSTEM_TIME"]
        return int(
            np.median(
                m["time_unix_usec"].astype(np.int64) - m["time_boot_ms"].astype(np.int64) * 1000
            )
        )
    if "HIGHRES_IMU" in msgs and msgs["HIGHRES_IMU"].size:
        m = msgs["HIGHRES_IMU"]
        return int(np.median(m["record_time_us"] - m["time_usec"].astype(np.int64)))
    return EPOCH_BASE_US


def read_tlog(path: str | os.PathLike[str]) -> FlightLog:
    """Read an insreplay tlog back into a :class:`FlightLog` (GNSS and truth heights MSL)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TlogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    scan = decode_tlog(data)
    msgs = scan.messages
    meta = _statustext_metadata(msgs)
    offset = _boot_offset_us(msgs)
    imu = baro = gnss = truth = errors = None
    if "HIGHRES_IMU" in msgs:
        m = msgs["HIGHRES_IMU"]
        imu = ImuStream(
            t=m["time_usec"].astype(np.int64) / 1e6,
            gyro_b=np.column_stack([m["xgyro"], m["ygyro"], m["zgyro"]]).astype(float),
            accel_b=np.column_stack([m["xacc"], m["yacc"], m["zacc"]]).astype(float),
            sample_kind="interval_average"
            if meta.get("imu_sample_kind") == "interval_average"
            else "point",
        )
    if "SCALED_PRESSURE" in msgs:
        m = msgs["SCALED_PRESSURE"]
        baro = BaroStream(
            t=m["time_boot_ms"].astype(np.int64) / 1e3,
            pressure_pa=m["press_abs"].astype(float) * 100.0,
        )
    if "GPS_INPUT" in msgs:
        m = msgs["GPS_INPUT"]
        ok = m["fix_type"] >= _FIX_3D_MAV
        nan = np.where(ok, 1.0, np.nan)
        gnss = GnssStream(
            t=m["time_usec"].astype(np.int64) / 1e6,
            lat=np.radians(m["lat"] / 1e7) * nan,
            lon=np.radians(m["lon"] / 1e7) * nan,
            height_m=m["alt"].astype(float) * nan,
            velocity_n=np.column_stack([m["vn"], m["ve"], m["vd"]]).astype(float) * nan[:, None],
            fix=np.where(ok, FIX_3D, FIX_NONE).astype(np.int8),
            h_acc_m=m["horiz_accuracy"].astype(float) * nan,
            v_acc_m=m["vert_accuracy"].astype(float) * nan,
            speed_acc_mps=m["speed_accuracy"].astype(float) * nan,
            height_datum="msl",
            latency_s=float(meta["gnss_latency_s"]) if "gnss_latency_s" in meta else None,
        )
    if "SIM_STATE" in msgs:
        m = msgs["SIM_STATE"]
        q = np.column_stack([m["q1"], m["q2"], m["q3"], m["q4"]]).astype(float)
        truth = NavStream(
            t=(m["record_time_us"] - offset) / 1e6,
            lat=np.radians(m["lat_int"] / 1e7),
            lon=np.radians(m["lon_int"] / 1e7),
            height_m=m["alt"].astype(float),
            velocity_n=np.column_stack([m["vn"], m["ve"], m["vd"]]).astype(float),
            quat_nb=q / np.linalg.norm(q, axis=1, keepdims=True),
            height_datum="msl",
        )
    if "DEBUG_VECT" in msgs:
        errors = _sensor_errors(path, msgs["DEBUG_VECT"])
    metadata = {
        "source": str(path),
        "format": "tlog",
        **meta,
        "tlog_bad_crc": str(scan.n_bad_crc),
        "tlog_garbage_bytes": str(scan.n_garbage_bytes),
    }
    return FlightLog(
        imu=imu, baro=baro, gnss=gnss, truth=truth, sensor_errors=errors, metadata=metadata
    )


def _sensor_errors(path: Path, m: np.ndarray) -> SensorErrorStream | None:
    names = np.array([raw.split(b"\0", 1)[0].decode("ascii", "replace") for raw in m["name"]])
    parts: dict[str, np.ndarray] = {}
    for name in (*SENSOR_ERROR_VECTORS, "BARO_DH"):
        parts[name] = m[names == name]
    sizes = {p.size for p in parts.values()}
    if sizes == {0}:
        return None
    if len(sizes) != 1:
        raise TlogFormatError(f"{path}: DEBUG_VECT sensor-error series have different lengths")
    t = parts["ACC_BIAS"]["time_usec"].astype(np.int64) / 1e6
    vec = {
        attr: np.column_stack([parts[name][ax] for ax in "xyz"]).astype(float)
        for name, attr in SENSOR_ERROR_VECTORS.items()
    }
    return SensorErrorStream(t=t, baro_dynamic_error_m=parts["BARO_DH"]["x"].astype(float), **vec)
