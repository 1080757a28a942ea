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
                            ``fields_updated`` = 0x3F (acc and gyro); with a magnetometer
                            x/y/zmag (gauss, the latest sample), ``fields_updated`` = 0x1FF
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

:func:`write_tlog_ardupilot` writes the other dialect, the telemetry an ArduPilot vehicle streams
(RAW_IMU, GPS_RAW_INT, ATTITUDE, SIMSTATE ...) of a
:class:`~replay.formats.dataflash_write.AutopilotLog`; its docstring lists the messages.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from replay import atmosphere
from replay.flightlog import (
    FIX_3D,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    MagStream,
    NavStream,
    SensorErrorStream,
)
from replay.formats import reference
from replay.formats.atomic import atomic_output
from replay.formats.common import (
    LogFormatError,
    ReadOptions,
    Skipped,
    clean_columns,
    file_metadata,
    gnss_latency_from_params,
    metadata_base,
    nav_from_sources,
    nav_params,
    satellite_summary,
)
from replay.formats.mavlink_bulk import MavBatch, decode_tlog, encode_tlog
from replay.formats.mcap_bulk import mapped_file
from replay.rotation import euler_from_quat, quat_from_euler
from replay.timebase import boot_segments, fit_offset_us, unwrap_counter

if TYPE_CHECKING:
    from replay.formats.dataflash_write import AutopilotLog

FloatArray = NDArray[np.float64]

#: record time of vehicle time 0: 2026-01-01T00:00:00Z, µs since the Unix epoch
EPOCH_BASE_US = 1_767_225_600_000_000
_GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06
_GPS_LEAP_S = 18
_UINT16_MAX = 65535
_FIX_NO, _FIX_3D_MAV = 1, 3
MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, MAV_STATE_ACTIVE = 1, 0, 4
HIGHRES_FIELDS_ACC_GYRO = 0x3F
HIGHRES_FIELDS_MAG = 0x1C0
SENSOR_ERROR_VECTORS = {
    "ACC_BIAS": "accel_bias_b",
    "ACC_DRIFT": "accel_drift_b",
    "GYR_BIAS": "gyro_bias_b",
    "GYR_DRIFT": "gyro_drift_b",
}
STATUSTEXT_PREFIX = "insreplay:"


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


def _latest(t_src: FloatArray, values: np.ndarray, t: FloatArray) -> np.ndarray:
    """The latest ``values`` row at or before each ``t`` (the first row before the first)."""
    k = np.searchsorted(t_src, np.asarray(t) + 1e-9, side="right") - 1
    return values[np.clip(k, 0, t_src.size - 1)]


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
        fields: dict[str, Any] = {
            "time_usec": _us(imu.t),
            "xacc": imu.accel_b[:, 0],
            "yacc": imu.accel_b[:, 1],
            "zacc": imu.accel_b[:, 2],
            "xgyro": imu.gyro_b[:, 0],
            "ygyro": imu.gyro_b[:, 1],
            "zgyro": imu.gyro_b[:, 2],
            "fields_updated": HIGHRES_FIELDS_ACC_GYRO,
            "id": 0,
        }
        if log.mag is not None and log.mag.t.size:
            # the latest magnetometer sample at each IMU stamp, gauss (HIGHRES_IMU's unit)
            field_g = _latest(log.mag.t, log.mag.field_b, imu.t) / _GAUSS_T
            fields |= {"xmag": field_g[:, 0], "ymag": field_g[:, 1], "zmag": field_g[:, 2]}
            fields["fields_updated"] = HIGHRES_FIELDS_ACC_GYRO | HIGHRES_FIELDS_MAG
        batches.append(MavBatch("HIGHRES_IMU", EPOCH_BASE_US + _us(imu.t), fields))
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


# --- the telemetry an ArduPilot vehicle streams ------------------------------------------------

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
#: custom mode, stabilize, manual input and safety-armed flags: an armed ArduPilot vehicle
MAV_MODE_ARMED = 0x01 | 0x10 | 0x40 | 0x80
MAV_PARAM_TYPE_REAL32 = 9
_G_MG = 9.80665e-3  # m/s^2 per milli-g, as ArduPilot scales RAW_IMU


def _int_round(x: FloatArray, lo: int, hi: int) -> NDArray[np.int64]:
    """Round to integers, clipped to a field's range (as ArduPilot's casts saturate)."""
    return np.clip(np.round(np.nan_to_num(x)), lo, hi).astype(np.int64)


def _stream_times(ap: AutopilotLog, rate_hz: float) -> FloatArray:
    ends = [ap.imu.t[-1], ap.truth.t[-1], ap.gnss.t[-1], ap.baro.t[-1]]
    n = math.floor(min(ends) * rate_hz + 1e-6)
    return np.arange(1, n + 1) / rate_hz


def _ardupilot_imu_batches(ap: AutopilotLog, t: FloatArray) -> list[MavBatch]:
    k = np.clip(np.searchsorted(ap.imu.t, t + 1e-9, side="right") - 1, 0, ap.imu.t.size - 1)
    t_imu = ap.imu.t[k]
    acc = _int_round(ap.imu.accel_b[k] / _G_MG, -32768, 32767)
    gyro = _int_round(ap.imu.gyro_b[k] * 1e3, -32768, 32767)
    if ap.mag is not None and ap.mag.t.size:
        mag = _int_round(_latest(ap.mag.t, ap.mag.field_b, t) / _MGAUSS_T, -32768, 32767)
    else:
        mag = np.zeros((t.size, 3), np.int64)
    temp = _int_round(np.full(t.size, 45.0) * 100, -32768, 32767)
    common = {
        "xacc": acc[:, 0],
        "yacc": acc[:, 1],
        "zacc": acc[:, 2],
        "xgyro": gyro[:, 0],
        "ygyro": gyro[:, 1],
        "zgyro": gyro[:, 2],
        "xmag": mag[:, 0],
        "ymag": mag[:, 1],
        "zmag": mag[:, 2],
        "temperature": temp,
    }
    rec = EPOCH_BASE_US + _us(t)
    return [
        MavBatch("RAW_IMU", rec, {"time_usec": _us(t_imu), "id": 0, **common}, priority=1),
        MavBatch("SCALED_IMU2", rec, {"time_boot_ms": _us(t_imu) // 1000, **common}, priority=2),
    ]


def _ardupilot_gps_batch(ap: AutopilotLog, t: FloatArray) -> MavBatch:
    """GPS_RAW_INT at the stream rate: the latest fix logged by then, repeated until the next."""
    g = ap.gnss
    k = np.searchsorted(g.t, t + 1e-9, side="right") - 1
    have = k >= 0
    k = np.maximum(k, 0)
    ok = have & (g.fix[k] >= FIX_3D) & np.isfinite(g.lat[k])
    vel = np.where(ok[:, None], np.nan_to_num(g.velocity_n[k]), 0.0)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cog = np.round(np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) % 360 * 100) % 36000
    h_msl = np.where(ok, np.nan_to_num(g.height_m[k]), 0.0)

    def acc(x: FloatArray, scale: float) -> NDArray[np.int64]:
        return np.where(ok, _int_round(np.nan_to_num(x[k]) * scale, 0, 2**32 - 1), 0)

    return MavBatch(
        "GPS_RAW_INT",
        EPOCH_BASE_US + _us(t),
        {
            # ArduPilot stamps the fix with the time it was received (since boot), 0 before one
            "time_usec": np.where(have, _us(g.t[k]), 0),
            "fix_type": np.where(ok, _FIX_3D_MAV, np.where(have, _FIX_NO, 0)),
            "lat": np.where(ok, _deg_e7(g.lat[k]), 0),
            "lon": np.where(ok, _deg_e7(g.lon[k]), 0),
            "alt": np.round(h_msl * 1e3).astype(np.int64),
            "eph": np.where(ok, 80, _UINT16_MAX),
            "epv": np.where(ok, 120, _UINT16_MAX),
            "vel": _int_round(speed * 100, 0, _UINT16_MAX - 1),
            "cog": cog.astype(np.int64),
            "satellites_visible": np.where(ok, 12, 0),
            "alt_ellipsoid": np.round((h_msl + np.where(ok, ap.undulation_m, 0.0)) * 1e3),
            "h_acc": acc(g.h_acc_m, 1e3),
            "v_acc": acc(g.v_acc_m, 1e3),
            "vel_acc": acc(g.speed_acc_mps, 1e3),
        },
        priority=4,
    )


def _ardupilot_nav_batches(ap: AutopilotLog, t: FloatArray) -> list[MavBatch]:
    rec = EPOCH_BASE_US + _us(t)
    boot_ms = _us(t) // 1000
    e = ap.estimate
    k = np.clip(np.searchsorted(e.t, t + 1e-9, side="right") - 1, 0, e.t.size - 1)
    roll, pitch, yaw = euler_from_quat(e.quat_nb[k])
    rates = _latest(ap.imu.t, ap.imu.gyro_b, t)
    out = [
        MavBatch(
            "ATTITUDE",
            rec,
            {
                "time_boot_ms": boot_ms,
                "roll": roll,
                "pitch": pitch,
                "yaw": yaw,
                "rollspeed": rates[:, 0],
                "pitchspeed": rates[:, 1],
                "yawspeed": rates[:, 2],
            },
            priority=5,
        )
    ]
    has = np.isfinite(e.lat[k])  # the position is streamed from the EKF origin on
    vel = e.velocity_n[k][has]
    out.append(
        MavBatch(
            "GLOBAL_POSITION_INT",
            rec[has],
            {
                "time_boot_ms": boot_ms[has],
                "lat": _deg_e7(e.lat[k][has]),
                "lon": _deg_e7(e.lon[k][has]),
                "alt": np.round(e.height_m[k][has] * 1e3),
                "relative_alt": np.round((e.height_m[k][has] - float(ap.origin[3])) * 1e3),
                "vx": _int_round(vel[:, 0] * 100, -32768, 32767),
                "vy": _int_round(vel[:, 1] * 100, -32768, 32767),
                "vz": _int_round(vel[:, 2] * 100, -32768, 32767),
                "hdg": np.round(np.degrees(yaw[has]) % 360 * 100) % 36000,
            },
            priority=6,
        )
    )
    tr = ap.truth
    j = np.clip(np.searchsorted(tr.t, t + 1e-9, side="right") - 1, 0, tr.t.size - 1)
    t_roll, t_pitch, t_yaw = euler_from_quat(tr.quat_nb[j])
    out.append(
        MavBatch(
            "SIMSTATE",
            rec,
            {
                "roll": t_roll,
                "pitch": t_pitch,
                "yaw": t_yaw,
                "lat": _deg_e7(tr.lat[j]),
                "lng": _deg_e7(tr.lon[j]),
            },
            priority=7,
        )
    )
    return out


def write_tlog_ardupilot(
    path: str | os.PathLike[str], ap: AutopilotLog, stream_rate_hz: float = 50.0
) -> int:
    """Write the telemetry an ArduPilot vehicle streams of ``ap`` as a MAVLink 2 tlog.

    Every stream message is sent at ``stream_rate_hz`` (as SRn_* set it), each the latest value
    the vehicle has at the send time; record times are the vehicle clock plus
    :data:`EPOCH_BASE_US` (no link delay):

    ===================  =========================================================================
    HEARTBEAT 1 Hz       ``ap.mav_type``, MAV_AUTOPILOT_ARDUPILOTMEGA, armed, active
    SYSTEM_TIME 1 Hz     Unix time and time since boot
    PARAM_VALUE once     every parameter of ``ap.params`` (REAL32), at the start
    STATUSTEXT           ``ap.texts`` (no insreplay metadata: this is the vehicle's telemetry)
    RAW_IMU              the latest IMU point sample: mG, mrad/s, mgauss (int16, rounded: the
                         quantisation is real), ``time_usec`` = the sample's time
    SCALED_IMU2          the same sensor's sample in the same units (one simulated IMU)
    SCALED_PRESSURE      hPa (float32), cdegC
    GPS_RAW_INT          the latest fix received (repeated until the next, with its own
                         ``time_usec``), degE7, alt mm MSL, ``vel`` cm/s, ``cog`` cdeg,
                         h_acc / v_acc mm, vel_acc mm/s; no vertical velocity
    ATTITUDE             the estimate (trim out of roll / pitch), rad; rates from the IMU
    GLOBAL_POSITION_INT  the estimate from the EKF origin on: degE7, mm MSL, mm above the origin,
                         cm/s, hdg cdeg
    SIMSTATE             the truth: Euler angles (rad) and degE7 position (no height, velocity or
                         IMU fields: ArduPilot's SIMSTATE has no height or velocity)
    ===================  =========================================================================

    Returns
    -------
    int
        Number of MAVLink messages written.
    """
    if not stream_rate_hz > 0:
        raise ValueError(f"stream rate must be > 0 Hz, got {stream_rate_hz}")
    t = _stream_times(ap, stream_rate_hz)
    end = float(t[-1]) if t.size else 0.0
    t_s = np.arange(0.0, math.floor(end) + 1.0)
    rec_s = EPOCH_BASE_US + _us(t_s)
    names = sorted(ap.params)
    text_t = np.array([x for x, _ in ap.texts], float)
    batches = [
        MavBatch(
            "HEARTBEAT",
            rec_s,
            {
                "type": ap.mav_type,
                "autopilot": MAV_AUTOPILOT_ARDUPILOTMEGA,
                "base_mode": MAV_MODE_ARMED,
                "system_status": MAV_STATE_ACTIVE,
                "mavlink_version": 3,
            },
            priority=-3,
        ),
        MavBatch(
            "SYSTEM_TIME",
            rec_s,
            {"time_unix_usec": rec_s, "time_boot_ms": _us(t_s) // 1000},
            priority=-2,
        ),
        MavBatch(
            "PARAM_VALUE",
            np.full(len(names), EPOCH_BASE_US, np.int64),
            {
                "param_id": np.array([n.encode() for n in names]),
                "param_value": np.array([ap.params[n] for n in names], float),
                "param_type": MAV_PARAM_TYPE_REAL32,
                "param_count": len(names),
                "param_index": np.arange(len(names)),
            },
            priority=-1,
        ),
        MavBatch(
            "STATUSTEXT",
            EPOCH_BASE_US + _us(text_t),
            {"severity": 6, "text": np.array([x.encode() for _, x in ap.texts])},
            priority=-1,
        ),
    ]
    batches.extend(_ardupilot_imu_batches(ap, t))
    b = ap.baro
    kb = np.clip(np.searchsorted(b.t, t + 1e-9, side="right") - 1, 0, b.t.size - 1)
    batches.append(
        MavBatch(
            "SCALED_PRESSURE",
            EPOCH_BASE_US + _us(t),
            {
                "time_boot_ms": _us(t) // 1000,
                "press_abs": b.pressure_pa[kb] / 100.0,
                "temperature": _int_round(ap.baro_temperature_c[kb] * 100, -32768, 32767),
            },
            priority=3,
        )
    )
    batches.append(_ardupilot_gps_batch(ap, t))
    batches.extend(_ardupilot_nav_batches(ap, t))
    data = encode_tlog(batches)
    with atomic_output(path) as f:
        f.write(data)
    return sum(int(x.record_time_us.size) for x in batches)


# --- reading any tlog ---------------------------------------------------------------------------

_UNIX_US = 10**15  # a time_usec above this is Unix time (2001 onwards), not time since boot
_MG = 9.80665e-3  # m/s^2 per milli-g
_MGAUSS_T = 1e-7  # tesla per milligauss
_GAUSS_T = 1e-4
#: messages whose time field is the vehicle's time since boot, in µs (``_us``) or ms
_BOOT_TIMED = {
    "SYSTEM_TIME": "time_boot_ms",
    "ATTITUDE": "time_boot_ms",
    "GLOBAL_POSITION_INT": "time_boot_ms",
    "SCALED_IMU": "time_boot_ms",
    "SCALED_IMU2": "time_boot_ms",
    "SCALED_IMU3": "time_boot_ms",
    "SCALED_PRESSURE": "time_boot_ms",
    "SCALED_PRESSURE2": "time_boot_ms",
    "SCALED_PRESSURE3": "time_boot_ms",
    "RAW_IMU": "time_usec",
    "HIGHRES_IMU": "time_usec",
}
_IMU_SOURCES = (
    ("HIGHRES_IMU", 0),
    ("RAW_IMU", 0),
    ("SCALED_IMU", 0),
    ("SCALED_IMU2", 1),
    ("SCALED_IMU3", 2),
)
_BARO_SOURCES = (("SCALED_PRESSURE", 0), ("SCALED_PRESSURE2", 1), ("SCALED_PRESSURE3", 2))
_VEHICLE_HINTS = (
    "HEARTBEAT",
    "SYS_STATUS",
    "ATTITUDE",
    "RAW_IMU",
    "HIGHRES_IMU",
    "SCALED_IMU",
    "GPS_RAW_INT",
    "GPS_INPUT",
    "SCALED_PRESSURE",
    "GLOBAL_POSITION_INT",
)
#: messages whose payload fields the reader uses; of the others it keeps the header fields
#: (record time, sysid) for the clock, the boots and the counts
_PAYLOADS = frozenset(
    {
        *_BOOT_TIMED,
        *(name for name, _ in _IMU_SOURCES),
        *(name for name, _ in _BARO_SOURCES),
        "HEARTBEAT",
        "GPS_INPUT",
        "GPS_RAW_INT",
        "HIL_GPS",
        "GPS2_RAW",
        "PARAM_VALUE",
        "STATUSTEXT",
        "EKF_STATUS_REPORT",
        "AHRS2",
        "AHRS3",
        "SIM_STATE",
        "SIMSTATE",
        "AUTOPILOT_VERSION",
        "DEBUG_VECT",
    }
)
_GCS_TYPE = 6  # MAV_TYPE_GCS
_ANCHOR_MAX_US = 1_000_000  # an untimed message borrows the time of a timed one this recent


@dataclass
class _Clock:
    """How a tlog's records are put on the vehicle clock."""

    offset_us: int  # logger time - vehicle time, fitted over the chosen boot
    unix_to_boot_us: int | None  # vehicle boot time in Unix µs (from SYSTEM_TIME), if known
    record_range_us: tuple[int, int]  # the chosen boot's records
    note: str
    anchor_record_us: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    anchor_boot_us: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _rows(m: np.ndarray, keep: NDArray[np.bool_]) -> np.ndarray:
    """``m[keep]``, or ``m`` itself when every row is kept (no copy)."""
    return m if keep.all() else m[keep]


def _vehicle_sysid(msgs: Mapping[str, np.ndarray]) -> int:
    """The system id of the vehicle: the one sending most sensor and state messages (not a GCS)."""
    counts: dict[int, int] = {}
    for name in _VEHICLE_HINTS:
        m = msgs.get(name)
        if m is None or not m.size:
            continue
        ids = m["sysid"]
        if name == "HEARTBEAT":
            ids = ids[m["type"] != _GCS_TYPE]
        for sysid, n in enumerate(np.bincount(ids.astype(np.int64), minlength=256)):
            if n:
                counts[sysid] = counts.get(sysid, 0) + int(n)
    if not counts:
        raise ValueError("no vehicle messages")
    return max(counts, key=lambda k: counts[k])


def _boot_pairs(msgs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(record µs, boot µs) of every message that carries the vehicle's boot time."""
    rec, boot = [], []
    for name, fieldname in _BOOT_TIMED.items():
        m = msgs.get(name)
        if m is None or not m.size:
            continue
        r = m["record_time_us"]
        if fieldname == "time_boot_ms":
            b = unwrap_counter(m[fieldname], 32) * 1000
        else:
            b = m[fieldname].astype(np.int64)
            ok = (b > 0) & (b < _UNIX_US)
            if not ok.all():
                r, b = r[ok], b[ok]
        rec.append(r.astype(np.int64))
        boot.append(b)
    if not rec:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    r, b = np.concatenate(rec), np.concatenate(boot)
    order = np.argsort(r, kind="stable")
    return r[order], b[order]


def _clock(msgs: Mapping[str, np.ndarray]) -> _Clock:
    rec, boot = _boot_pairs(msgs)
    full = (
        min(int(m["record_time_us"].min()) for m in msgs.values()),
        max(int(m["record_time_us"].max()) for m in msgs.values()),
    )
    if rec.size == 0:
        return _Clock(
            full[0],
            None,
            full,
            "no time-stamped vehicle messages: times are the logger's clock from the first record",
        )
    seg = boot_segments(rec, boot)
    n_seg = int(seg[-1]) + 1
    best = int(np.argmax(np.bincount(seg)))
    sel = seg == best
    lo = int(rec[sel][0]) if best > 0 else full[0]
    hi = int(rec[seg == best + 1][0]) - 1 if best + 1 < n_seg else full[1]
    offset = fit_offset_us(rec[sel], boot[sel])
    jitter = np.percentile((rec[sel] - boot[sel] - offset) / 1e6, [5, 95])
    note = (
        "vehicle time since boot from time_boot_ms / time_usec; messages without a time field "
        "take the time of the latest time-stamped message received before them (the fitted "
        f"logger-vehicle offset when that is over {_ANCHOR_MAX_US / 1e6:g} s older); record-time "
        f"jitter 5-95 % {jitter[0]:+.3f} .. {jitter[1]:+.3f} s"
    )
    if n_seg > 1:
        note += f"; the log spans {n_seg} boots, boot {best + 1} (most samples) is used"
    unix = None
    st = msgs.get("SYSTEM_TIME")
    if st is not None and st.size:
        ok = st["time_unix_usec"] > _UNIX_US
        if ok.any():
            unix = int(
                np.median(
                    st["time_unix_usec"][ok].astype(np.int64)
                    - unwrap_counter(st["time_boot_ms"], 32)[ok] * 1000
                )
            )
    return _Clock(offset, unix, (lo, hi), note, rec[sel], boot[sel])


def _select(
    msgs: Mapping[str, np.ndarray], sysid: int, clock: _Clock, skipped: Skipped
) -> dict[str, np.ndarray]:
    """Messages of the vehicle in the chosen boot; counts the rest."""
    out = {}
    lo, hi = clock.record_range_us
    for name, m in msgs.items():
        mine = m["sysid"] == sysid
        in_boot = (m["record_time_us"] >= lo) & (m["record_time_us"] <= hi)
        skipped.add(name, "other boot", int((mine & ~in_boot).sum()))
        out[name] = _rows(m, mine & in_boot)
    return out


def _time_s(
    m: np.ndarray, clock: _Clock, fieldname: str | None, zero_is_unset: bool = False
) -> NDArray[np.float64]:
    """Vehicle time of each message, s: its own time field, or the record time less the offset.

    ``zero_is_unset``: a zero ``time_usec`` means "not stamped" (ArduPilot's GPS_RAW_INT before
    the first fix) and gives NaN.
    """
    if fieldname is None:
        rec = m["record_time_us"].astype(np.int64)
        t_us = rec - clock.offset_us
        if clock.anchor_record_us.size:
            k = np.searchsorted(clock.anchor_record_us, rec, side="right") - 1
            lag = rec - clock.anchor_record_us[np.maximum(k, 0)]
            near = (k >= 0) & (lag <= _ANCHOR_MAX_US)
            anchored = clock.anchor_boot_us[np.maximum(k, 0)] + lag
            t_us = np.where(near, anchored, t_us)
        return t_us / 1e6
    if fieldname == "time_boot_ms":
        return unwrap_counter(m[fieldname], 32) / 1e3
    us = m[fieldname].astype(np.int64)
    if clock.unix_to_boot_us is not None:
        us = np.where(us > _UNIX_US, us - clock.unix_to_boot_us, us)
    valid = (us < _UNIX_US) & ((us > 0) if zero_is_unset else (us >= 0))
    return np.where(valid, us / 1e6, np.nan)


def _xyz(m: np.ndarray, prefix: str, suffix: str = "", scale: float = 1.0) -> FloatArray:
    """(n, 3) float64 of the fields x/y/z + prefix + suffix, times ``scale``."""
    out = np.empty((m.size, 3))
    for i, ax in enumerate("xyz"):
        out[:, i] = m[f"{ax}{prefix}{suffix}"]
    if scale != 1.0:
        out *= scale
    return out


def _imu(msgs, options: ReadOptions, clock: _Clock, skipped: Skipped, meta: dict):
    """The IMU (and magnetometer) stream of the first source present; the IMU messages are
    taken out of ``msgs`` (the largest rows of a log: gone once their columns are read)."""
    sources = {name: msgs.pop(name) for name, _ in _IMU_SOURCES if name in msgs}
    for name, instance in _IMU_SOURCES:
        m = sources.pop(name, None)
        if m is None or not m.size:
            continue
        if name == "HIGHRES_IMU":
            m = _rows(m, m["id"] == options.imu)
            if not m.size:
                continue
            gyro, accel = _xyz(m, "gyro"), _xyz(m, "acc")
            mag = _xyz(m, "mag", scale=_GAUSS_T)
        elif instance != options.imu:
            continue
        else:  # RAW_IMU (ArduPilot fills mG, mrad/s, mgauss) and SCALED_IMU*
            gyro, accel = _xyz(m, "gyro", scale=1e-3), _xyz(m, "acc", scale=_MG)
            mag = _xyz(m, "mag", scale=_MGAUSS_T)
        t = _time_s(m, clock, _BOOT_TIMED[name])
        del m, sources  # the rows, before the columns are checked
        t, cols = clean_columns("imu", t, {"gyro_b": gyro, "accel_b": accel, "mag": mag}, skipped)
        meta["selected"]["imu"] = f"{name} (instance {options.imu})"
        kind = "interval_average" if meta.get("imu_sample_kind") == "interval_average" else "point"
        imu = ImuStream(t=t, gyro_b=cols["gyro_b"], accel_b=cols["accel_b"], sample_kind=kind)
        mag_stream = None
        if np.any(cols["mag"]):  # its own limits: an impossible field drops no IMU sample
            t_mag, c_mag = clean_columns("mag", t, {"field_b": cols["mag"]}, skipped)
            mag_stream = MagStream(t=t_mag, field_b=c_mag["field_b"])
        return imu, mag_stream
    return None, None


def _baro(msgs, options: ReadOptions, clock: _Clock, skipped: Skipped, meta: dict):
    for name, instance in _BARO_SOURCES:
        m = msgs.get(name)
        if instance != options.baro or m is None or not m.size:
            continue
        t = _time_s(m, clock, "time_boot_ms")
        pressure = m["press_abs"].astype(float) * 100.0
        t, cols = clean_columns(
            "baro", t, {"pressure_pa": pressure}, skipped, positive=("pressure_pa",)
        )
        meta["selected"]["baro"] = name
        return BaroStream(t=t, altitude_datum="isa_msl", **cols)
    return None


def _gnss(msgs, options: ReadOptions, clock: _Clock, skipped: Skipped, meta: dict):
    name = "GPS_INPUT" if options.gnss == 0 and msgs.get("GPS_INPUT", np.zeros(0)).size else None
    if name is None:
        for cand in ("GPS_RAW_INT", "HIL_GPS") if options.gnss == 0 else ("GPS2_RAW",):
            if msgs.get(cand) is not None and msgs[cand].size:
                name = cand
                break
    if name is None:
        return None
    m = msgs[name]
    if name == "GPS_INPUT":
        m = m[m["gps_id"] == options.gnss]
    fix = m["fix_type"].astype(np.int8)
    ok = fix >= FIX_3D
    nan = np.where(ok, 1.0, np.nan)
    lat = np.radians(m["lat"] / 1e7) * nan
    lon = np.radians(m["lon"] / 1e7) * nan
    if name == "GPS_INPUT":
        height = m["alt"].astype(float) * nan
        vel = np.column_stack([m["vn"], m["ve"], m["vd"]]).astype(float)
        h_acc, v_acc = m["horiz_accuracy"].astype(float), m["vert_accuracy"].astype(float)
        s_acc = m["speed_accuracy"].astype(float)
    else:
        height = m["alt"] / 1e3 * nan
        speed = m["vel"] / 100.0
        cog = np.radians(m["cog"] / 100.0)
        known = (m["vel"] != _UINT16_MAX) & (m["cog"] != _UINT16_MAX)
        vd = m["vd"] / 100.0 if name == "HIL_GPS" else np.full(m.size, np.nan)
        vel = np.column_stack([speed * np.cos(cog), speed * np.sin(cog), vd])
        vel[~known, :2] = np.nan
        if name == "HIL_GPS":
            vel = np.column_stack([m["vn"], m["ve"], m["vd"]]) / 100.0

        def acc(field: str) -> FloatArray:
            if field in m.dtype.names:
                a = m[field].astype(float) / 1e3
                return np.where(a > 0, a, np.nan)
            return np.full(m.size, np.nan)

        h_acc, v_acc, s_acc = acc("h_acc"), acc("v_acc"), acc("vel_acc")
    vel = vel * nan[:, None]
    t = _time_s(m, clock, "time_usec", zero_is_unset=name != "GPS_INPUT")
    columns = {
        "lat": lat,
        "lon": lon,
        "height_m": height,
        "velocity_n": vel,
        "fix": fix,
        "h_acc_m": np.where(ok, h_acc, np.nan),
        "v_acc_m": np.where(ok, v_acc, np.nan),
        "speed_acc_mps": np.where(ok, s_acc, np.nan),
    }
    # a streamed GPS_RAW_INT repeats the last fix (its time_usec) at the stream rate: one
    # sample per fix time is the receiver's
    repeat = np.concatenate([[False], (np.diff(t) == 0) & (t[1:] > 0)]) if t.size else t > 0
    if repeat.any():
        t = t[~repeat]
        columns = {k: v[~repeat] for k, v in columns.items()}
        meta["gnss_repeats"] = (
            f"{int(repeat.sum())} {name} messages repeat a fix (streamed faster than the "
            "receiver's rate): one sample per fix time kept"
        )
    if "satellites_visible" in m.dtype.names:
        sats = satellite_summary(m["satellites_visible"][ok & (m["satellites_visible"] != 255)])
        if sats:
            meta["gnss_satellites"] = sats
    t, cols = clean_columns("gnss", t, columns, skipped, required=())
    meta["selected"]["gnss"] = name
    latency = meta.get("gnss_latency_s")
    if latency is None:
        latency, source = gnss_latency_from_params(_params(msgs), options.gnss)
        if source:
            meta["gnss_latency_source"] = f"parameter {source}"
    return GnssStream(
        t=t, height_datum="msl", latency_s=None if latency is None else float(latency), **cols
    )


def _params(msgs: Mapping[str, np.ndarray]) -> dict[str, float]:
    """PARAM_VALUE messages as ``{name: value}`` (the last value of each name)."""
    m = msgs.get("PARAM_VALUE")
    if m is None or not m.size:
        return {}
    return {
        raw.split(b"\0", 1)[0].decode("ascii", "replace"): float(v)
        for raw, v in zip(m["param_id"], m["param_value"], strict=True)
    }


def _texts(msgs, clock: _Clock) -> list[tuple[float, str]]:
    """STATUSTEXT lines with their vehicle times, s (insreplay's own metadata lines left out)."""
    st = msgs.get("STATUSTEXT")
    if st is None or not st.size:
        return []
    t = _time_s(st, clock, None)
    return [
        (float(ti), raw.split(b"\0", 1)[0].decode("ascii", "replace"))
        for ti, raw in zip(t, st["text"], strict=True)
        if not raw.startswith(STATUSTEXT_PREFIX.encode())
    ]


def _reference_validity(
    msgs, clock: _Clock, t: FloatArray, euler: FloatArray, t_pos: float, params, name: str
) -> reference.Validity:
    """Where ATTITUDE + GLOBAL_POSITION_INT is valid: the simulator's state (AHRS_EKF_TYPE=10)
    throughout; else EKF_STATUS_REPORT flags, the EKF's STATUSTEXT lines, or frozen attitude."""
    if int(params.get("AHRS_EKF_TYPE", -1)) == 10:
        return reference.Validity(
            float(t[0]) if t.size else math.nan,
            t_pos,
            "AHRS_EKF_TYPE=10: the estimate is the simulator's state, valid throughout",
        )
    if name != "ATTITUDE":  # AHRS2 / AHRS3: a secondary estimator, no status
        return reference.combine(None, None, t, euler, t_pos, f"the first {name} position")
    status = None
    rep = msgs.get("EKF_STATUS_REPORT")
    if rep is not None and rep.size and np.any(rep["flags"]):
        status = reference.from_status(
            _time_s(rep, clock, None), rep["flags"], "EKF_STATUS_REPORT.flags"
        )
    ekf = {3: "EKF3", 2: "EKF2"}.get(int(params.get("AHRS_EKF_TYPE", 3)), "EKF3")
    by_text = reference.from_texts(_texts(msgs, clock), ekf, 0)
    return reference.combine(status, by_text, t, euler, t_pos, "the first GLOBAL_POSITION_INT")


def _reference(
    msgs,
    clock: _Clock,
    skipped: Skipped,
    meta: dict,
    params: Mapping[str, float] | None = None,
    gnss: GnssStream | None = None,
) -> NavStream | None:
    """ATTITUDE + GLOBAL_POSITION_INT (or AHRS2 / AHRS3), valid where it is used
    (:mod:`replay.formats.reference`): trim put back, samples before alignment or GNSS use
    NaN, ``metadata["reference_valid"]``, ``["reference_trim_deg"]`` and the height datum."""
    params = params or {}
    att = msgs.get("ATTITUDE")
    name, timed = "ATTITUDE", "time_boot_ms"
    for fallback in ("AHRS2", "AHRS3"):  # no time field: placed on the vehicle clock
        if att is None or not att.size:
            att, name, timed = msgs.get(fallback), fallback, None
    if att is None or not att.size:
        return None
    t = _time_s(att, clock, timed)
    euler = np.column_stack([att["roll"], att["pitch"], att["yaw"]]).astype(float)
    trim = reference.trim_rad(params)
    q = quat_from_euler(*reference.untrim(euler, trim).T)
    t, cols = clean_columns("reference", t, {"q": q, "e": euler}, skipped)
    pos = vel = None
    gpi = msgs.get("GLOBAL_POSITION_INT")
    source = name
    if gpi is not None and gpi.size:
        tp = _time_s(gpi, clock, "time_boot_ms")
        geo = np.column_stack(
            [np.radians(gpi["lat"] / 1e7), np.radians(gpi["lon"] / 1e7), gpi["alt"] / 1e3]
        )
        v = np.column_stack([gpi["vx"], gpi["vy"], gpi["vz"]]) / 100.0
        tp, c = clean_columns("reference", tp, {"geo": geo, "v": v}, Skipped())
        pos = (tp, c["geo"][:, 0], c["geo"][:, 1], c["geo"][:, 2])
        vel = (tp, c["v"])
        source += " + GLOBAL_POSITION_INT"
    elif name in ("AHRS2", "AHRS3"):
        pos = (t, np.radians(att["lat"] / 1e7), np.radians(att["lng"] / 1e7), att["altitude"])
    meta["selected"]["reference"] = source
    meta["reference_trim_deg"] = reference.trim_metadata(trim, name)
    nav = nav_from_sources(t, cols["q"], pos, vel, "msl")
    t_pos = float(pos[0][0]) if pos is not None and pos[0].size else math.nan
    validity = _reference_validity(msgs, clock, t, cols["e"], t_pos, params, name)
    valid = reference.blank(nav, validity)
    datum = reference.height_datum(valid if np.isfinite(valid.height_m).any() else nav, gnss)
    meta["reference_valid"] = validity.as_dict()
    meta["reference_height_datum"] = datum.datum
    meta["reference_height_note"] = datum.note
    return valid


def _truth(msgs, clock: _Clock, skipped: Skipped, meta: dict) -> NavStream | None:
    m = msgs.get("SIM_STATE")
    if m is not None and m.size:
        t = _time_s(m, clock, None)
        q = np.column_stack([m["q1"], m["q2"], m["q3"], m["q4"]]).astype(float)
        has_int = "lat_int" in m.dtype.names and np.any(m["lat_int"])
        lat = np.radians(m["lat_int"] / 1e7) if has_int else np.radians(m["lat"].astype(float))
        lon = np.radians(m["lon_int"] / 1e7) if has_int else np.radians(m["lon"].astype(float))
        cols = {
            "quat_nb": q / np.linalg.norm(q, axis=1, keepdims=True),
            "lat": lat,
            "lon": lon,
            "height_m": m["alt"].astype(float),
            "velocity_n": np.column_stack([m["vn"], m["ve"], m["vd"]]).astype(float),
        }
        t, cols = clean_columns("truth", t, cols, skipped)
        meta["selected"]["truth"] = "SIM_STATE"
        return NavStream(t=t, height_datum="msl", **cols)
    m = msgs.get("SIMSTATE")
    if m is not None and m.size:  # ArduPilot SITL: attitude and position, no height or velocity
        t = _time_s(m, clock, None)
        q = quat_from_euler(
            m["roll"].astype(float), m["pitch"].astype(float), m["yaw"].astype(float)
        )
        t, cols = clean_columns(
            "truth",
            t,
            {"q": q, "lat": np.radians(m["lat"] / 1e7), "lon": np.radians(m["lng"] / 1e7)},
            skipped,
        )
        meta["selected"]["truth"] = "SIMSTATE (no height or velocity)"
        return nav_from_sources(
            t, cols["q"], (t, cols["lat"], cols["lon"], np.full(t.size, np.nan)), None, "msl"
        )
    return None


def _firmware(msgs: Mapping[str, np.ndarray]) -> tuple[str, str]:
    """(vehicle, firmware) from HEARTBEAT, AUTOPILOT_VERSION and STATUSTEXT."""
    vehicle = firmware = ""
    hb = msgs.get("HEARTBEAT")
    if hb is not None and hb.size:
        kind = int(np.bincount(hb["type"].astype(np.int64)).argmax())
        enum = mavlink.enums["MAV_TYPE"].get(kind)
        vehicle = enum.name.removeprefix("MAV_TYPE_").lower() if enum else str(kind)
    st = msgs.get("STATUSTEXT")
    if st is not None and st.size:
        for raw in st["text"]:
            text = raw.split(b"\0", 1)[0].decode("ascii", "replace")
            if text.startswith(("ArduCopter", "ArduPlane", "ArduRover", "ArduSub", "APM:")):
                return vehicle, text
    av = msgs.get("AUTOPILOT_VERSION")
    if av is not None and av.size:
        v = int(av["flight_sw_version"][0])
        firmware = f"{v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"
    return vehicle, firmware


def read_tlog(path: str | os.PathLike[str], options: ReadOptions | None = None) -> FlightLog:
    """Read any MAVLink telemetry log into a :class:`FlightLog` on the vehicle clock.

    Streams: ``imu`` (HIGHRES_IMU, RAW_IMU, SCALED_IMU/2/3 by instance), ``baro``
    (SCALED_PRESSURE/2/3), ``gnss`` (GPS_INPUT, GPS_RAW_INT, HIL_GPS; heights MSL),
    ``mag``, ``reference`` (ATTITUDE + GLOBAL_POSITION_INT, or AHRS2 / AHRS3), ``truth`` (SIM_STATE,
    SIMSTATE) and insreplay's DEBUG_VECT sensor errors. Messages of other systems (a GCS) and of
    other boots are left out and counted.

    Raises
    ------
    LogFormatError
        Unreadable, or no MAVLink frames at all.
    """
    options = options or ReadOptions()
    path = Path(path)
    try:
        with mapped_file(path) as data:
            size = len(data)
            scan = decode_tlog(data, _PAYLOADS)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    msgs = {k: v for k, v in scan.messages.items() if v.size}
    if not msgs:
        raise LogFormatError(
            f"{path}: no MAVLink frames found in {size} bytes "
            f"({scan.n_garbage_bytes} unreadable, {scan.n_bad_crc} with a bad CRC)"
        )
    skipped = Skipped()
    skipped.add("file", "bytes of garbage", scan.n_garbage_bytes)
    skipped.add("file", "frames with a bad CRC", scan.n_bad_crc)
    skipped.add("file", "frames of unknown message id", scan.n_unknown_id)
    skipped.add("file", "truncated record at the end", scan.n_truncated)
    try:
        sysid = _vehicle_sysid(msgs)
    except ValueError:
        raise LogFormatError(
            f"{path}: no vehicle messages (only {', '.join(sorted(msgs))})"
        ) from None
    mine = {k: _rows(v, v["sysid"] == sysid) for k, v in msgs.items()}
    clock = _clock({k: v for k, v in mine.items() if v.size})
    msgs = _select(msgs, sysid, clock, skipped)
    del scan, mine  # the rows not selected go now, the IMU's once it is read
    meta: dict[str, Any] = metadata_base(path, "tlog")
    meta |= file_metadata(_statustext_metadata(msgs), skipped)
    meta["vehicle"], meta["firmware"] = _firmware(msgs)
    meta["sysid"] = str(sysid)
    meta["clock"] = clock.note
    meta["selected"] = {}
    params = _params(msgs)
    if kept := nav_params(params):
        meta["params"] = kept
    imu, mag = _imu(msgs, options, clock, skipped, meta)
    gnss = _gnss(msgs, options, clock, skipped, meta)
    log = FlightLog(
        imu=imu,
        baro=_baro(msgs, options, clock, skipped, meta),
        gnss=gnss,
        mag=mag,
        reference=_reference(msgs, clock, skipped, meta, params, gnss),
        truth=_truth(msgs, clock, skipped, meta),
        sensor_errors=_sensor_errors(msgs["DEBUG_VECT"], skipped) if "DEBUG_VECT" in msgs else None,
        metadata=meta,
    )
    meta["skipped"] = skipped.as_dict()
    return log


def _statustext_metadata(msgs: Mapping[str, np.ndarray]) -> dict[str, str]:
    """insreplay's own ``insreplay:key=value`` STATUSTEXT lines (long values run on)."""
    if "STATUSTEXT" not in msgs:
        return {}
    text = "".join(
        raw.split(b"\0", 1)[0].decode("utf-8", "replace")
        for raw in msgs["STATUSTEXT"]["text"]
        if raw.startswith(STATUSTEXT_PREFIX.encode()) or not raw.startswith(b"Ardu")
    )
    meta: dict[str, str] = {}
    for chunk in text.split(STATUSTEXT_PREFIX)[1:]:
        key, _, value = chunk.partition("=")
        meta[key] = value
    return meta


def _sensor_errors(m: np.ndarray, skipped: Skipped) -> SensorErrorStream | None:
    """insreplay's DEBUG_VECT sensor-error series, aligned on the stamps all five share."""
    names = np.ascontiguousarray(m["name"])  # fixed-width bytes: compare without trailing NULs
    stamps = m["time_usec"]
    rows = {
        name: np.flatnonzero(names == name.encode()) for name in (*SENSOR_ERROR_VECTORS, "BARO_DH")
    }
    if any(r.size == 0 for r in rows.values()):
        return None
    common = stamps[rows["ACC_BIAS"]]
    if not (
        all(np.array_equal(stamps[r], common) for r in rows.values())
        and np.all(np.diff(common.astype(np.int64)) > 0)
    ):  # not the usual case of five complete series
        for r in rows.values():
            common = np.intersect1d(common, stamps[r])
        for name, r in rows.items():
            _, first = np.unique(stamps[r], return_index=True)
            kept = r[first]  # one record per stamp
            rows[name] = kept[np.isin(stamps[kept], common)]
            skipped.add("sensor_errors", f"{name} repeating a stamp", int(r.size - kept.size))
            skipped.add(
                "sensor_errors",
                f"{name} without its companions",
                int(kept.size - rows[name].size),
            )

    def vector(r: NDArray[np.int64]) -> FloatArray:
        out = np.empty((r.size, 3))
        for i, ax in enumerate("xyz"):
            out[:, i] = m[ax][r]
        return out

    return SensorErrorStream(
        t=common.astype(np.int64) / 1e6,
        baro_dynamic_error_m=m["x"][rows["BARO_DH"]].astype(float),
        **{attr: vector(rows[name]) for name, attr in SENSOR_ERROR_VECTORS.items()},
    )
