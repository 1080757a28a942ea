"""Writing PX4 ULog files (``.ulg``): a simulated flight as a PX4 1.15 (or 1.14) autopilot logs it.

The file follows the ULog specification (docs.px4.io, "ULog File Format"), little-endian and
packed: a 16-byte header (the magic :data:`~replay.formats.ulog.ULOG_MAGIC`, version 1, the
start time in µs), then the definitions ('B' flag bits, 'F' formats, 'I' info, 'P' parameters)
and the data ('A' add_logged once per topic instance, then every 'D' data message in time
order). Every message is ``uint16 size`` (without this 3-byte header), ``uint8 type``, payload.
The formats are PX4's own, copied from real 1.15 and 1.14 logs (:data:`LAYOUTS`), trailing
``_padding`` fields included in the definition and left out of the data messages, as PX4's
logger does. pyulog is the oracle in the tests; its own writer (``ULog.write_ulog``) only writes a
parsed log back, field by field in Python, so it is not used.

Times are the flight's, µs since boot (``round(t * 1e6)``: exact for rates dividing 1 MHz).

=====================================  ==========================================================
topic                                  content (:func:`px4_log`)
=====================================  ==========================================================
``sensor_combined``                    ``gyro_rad`` / ``accelerometer_m_s2``: the IMU's interval
                                       averages (FRD, rad/s, m/s^2) at its rate, stamped at the
                                       end of their interval; ``*_integral_dt`` its length, µs
``vehicle_imu``                        ``delta_angle`` / ``delta_velocity`` = average x dt, at
                                       :attr:`Px4LogConfig.vehicle_imu_rate_hz` (every k-th
                                       interval: the logger's decimation; 2 Hz as PX4's default
                                       profile, or the IMU rate)
``vehicle_gps_position``, ``sensor_gps``  the fixes, ``timestamp`` = validity + ``EKF2_GPS_DELAY``
                                       (the time the receiver's message arrived); 1.15:
                                       ``latitude_deg`` .. ``altitude_msl_m`` (double), 1.14:
                                       ``lat`` / ``lon`` deg x 1e7, ``alt`` mm (MSL); ``eph``,
                                       ``epv``, ``s_variance_m_s`` the 1-sigma accuracies (0:
                                       unknown); no fix: position and velocity 0,
                                       ``vel_ned_valid`` false. ``sensor_gps`` at
                                       :attr:`Px4LogConfig.sensor_gps_rate_hz`
``vehicle_air_data``                   ``baro_pressure_pa``; ``baro_alt_meter`` its ISA altitude
                                       (``SENS_BARO_QNH`` 1013.25 hPa), ISA temperature and rho
``vehicle_magnetometer``               ``magnetometer_ga``: the field, gauss, FRD
``vehicle_attitude``,                  EKF2's estimate (when one is given) at
``vehicle_global_position``,           :attr:`Px4LogConfig.estimate_rate_hz`: the identity
``vehicle_local_position``,            quaternion before ``aligned_s``; the global position only
``estimator_status``                   from then (EKF2 publishes none without an origin); the
                                       local one about the first aligned sample, its valid flags
                                       false before; ``control_mode_flags`` tilt, yaw, GNSS,
                                       baro height (and 3-D mag) from ``aligned_s``, 0 before
``vehicle_*_groundtruth``              the truth (attitude, global position MSL, local position
                                       and velocity about its first sample), at its own rate
=====================================  ==========================================================

Fields the simulation has no value for (clipping, hdop, jamming, resets ...) are 0; ``heading``
of the GNSS is NaN (no dual-antenna heading), as PX4 sets it. Info messages: ``sys_name`` PX4,
``ver_sw_release`` of the version written, ``ver_hw`` ``INSREPLAY_SYNTH``, and every key of the
flight's metadata as ``insreplay_<key>`` (:func:`synth_metadata` reads them back), so that a
replay can use the spec, seed, geoid undulation and date the flight was made with.
"""

from __future__ import annotations

import calendar
import datetime as dt
import math
import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from replay import __version__, atmosphere, earth
from replay.flightlog import FIX_3D, FlightLog, NavStream
from replay.formats.atomic import atomic_output
from replay.formats.common import C_TYPES, interleave_rows
from replay.formats.ulog import (
    CS_GNSS_POS,
    CS_TILT_ALIGN,
    CS_YAW_ALIGN,
    INFO_PREFIX,
    ULOG_MAGIC,
    synth_metadata,
)
from replay.rotation import euler_from_quat

__all__ = [
    "INFO_PREFIX",
    "LAYOUTS",
    "Px4Log",
    "Px4LogConfig",
    "UlogFormat",
    "UlogTopic",
    "encode_ulog",
    "px4_log",
    "synth_metadata",
    "write_ulog_px4",
]

FloatArray = NDArray[np.float64]
Px4Version = Literal["1.15", "1.14"]

#: ULog file version in the header
FILE_VERSION = 1
#: ``ver_sw_release`` (0xAABBCCTT: major, minor, patch, type 255 = release)
VER_SW_RELEASE = MappingProxyType({"1.15": 0x010F00FF, "1.14": 0x010E00FF})
#: estimator_status.control_mode_flags bits besides the reader's (EKF2 filter_control_status)
CS_MAG_3D, CS_BARO_HGT = 1 << 5, 1 << 9
#: estimator_status.solution_status_flags of a healthy aligned EKF2 (attitude, velocity, position
#: horizontal relative / absolute, vertical absolute, predicted horizontal relative / absolute)
SOLUTION_OK = 0b11_0011_1111
#: device ids (PX4's bus-encoded ids: the same in every topic naming the sensor)
ACCEL_DEVICE_ID, GYRO_DEVICE_ID = 4259850, 4325386
BARO_DEVICE_ID, MAG_DEVICE_ID, GPS_DEVICE_ID = 6620172, 396825, 11141385
#: the accuracies EKF2's estimate states (eph, epv m; evh, evv m/s)
ESTIMATE_ACCURACY = MappingProxyType({"eph": 0.5, "epv": 0.8, "evh": 0.1, "evv": 0.1})
#: ISA sea-level density, kg/m^3 (eas2tas = sqrt(RHO0 / rho))
RHO0 = 1.225
_GAUSS_T = 1e-4
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])

# --- PX4's formats, as its logger defines them -------------------------------------------------

_SENSOR_COMBINED = (
    "uint64_t timestamp; float[3] gyro_rad; uint32_t gyro_integral_dt; "
    "int32_t accelerometer_timestamp_relative; float[3] accelerometer_m_s2; "
    "uint32_t accelerometer_integral_dt; uint8_t accelerometer_clipping; uint8_t gyro_clipping; "
    "uint8_t accel_calibration_count; uint8_t gyro_calibration_count;"
)
_VEHICLE_IMU = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint32_t accel_device_id; "
    "uint32_t gyro_device_id; float[3] delta_angle; float[3] delta_velocity; "
    "uint16_t delta_angle_dt; uint16_t delta_velocity_dt; uint8_t delta_angle_clipping; "
    "uint8_t delta_velocity_clipping; uint8_t accel_calibration_count; "
    "uint8_t gyro_calibration_count;"
)
_GPS_TAIL = (
    "float s_variance_m_s; float c_variance_rad; float eph; float epv; float hdop; float vdop; "
    "int32_t noise_per_ms; int32_t jamming_indicator; float vel_m_s; float vel_n_m_s; "
    "float vel_e_m_s; float vel_d_m_s; float cog_rad; int32_t timestamp_time_relative; "
    "float heading; float heading_offset; float heading_accuracy; float rtcm_injection_rate; "
    "uint16_t automatic_gain_control; uint8_t fix_type; uint8_t jamming_state; "
    "uint8_t spoofing_state; bool vel_ned_valid; uint8_t satellites_used; "
    "uint8_t selected_rtcm_instance;"
)
_SENSOR_GPS_115 = (
    "uint64_t timestamp; uint64_t timestamp_sample; double latitude_deg; double longitude_deg; "
    "double altitude_msl_m; double altitude_ellipsoid_m; uint64_t time_utc_usec; "
    f"uint32_t device_id; {_GPS_TAIL} bool rtcm_crc_failed; uint8_t rtcm_msg_used; "
    "uint8_t[2] _padding0;"
)
_SENSOR_GPS_114 = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint64_t time_utc_usec; uint32_t device_id; "
    f"int32_t lat; int32_t lon; int32_t alt; int32_t alt_ellipsoid; {_GPS_TAIL} "
    "uint8_t[4] _padding0;"
)
_AIR_DATA_HEAD = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint32_t baro_device_id; "
    "float baro_alt_meter; float baro_temp_celcius; float baro_pressure_pa; float rho;"
)
_MAGNETOMETER = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint32_t device_id; "
    "float[3] magnetometer_ga; uint8_t calibration_count; uint8_t[7] _padding0;"
)
_ATTITUDE = (
    "uint64_t timestamp; uint64_t timestamp_sample; float[4] q; float[4] delta_q_reset; "
    "uint8_t quat_reset_counter; uint8_t[7] _padding0;"
)
_GLOBAL_115 = (
    "uint64_t timestamp; uint64_t timestamp_sample; double lat; double lon; float alt; "
    "float alt_ellipsoid; float delta_alt; float delta_terrain; float eph; float epv; "
    "float terrain_alt; bool lat_lon_valid; bool alt_valid; uint8_t lat_lon_reset_counter; "
    "uint8_t alt_reset_counter; uint8_t terrain_reset_counter; bool terrain_alt_valid; "
    "bool dead_reckoning; uint8_t[5] _padding0;"
)
_GLOBAL_114 = (
    "uint64_t timestamp; uint64_t timestamp_sample; double lat; double lon; float alt; "
    "float alt_ellipsoid; float delta_alt; float eph; float epv; float terrain_alt; "
    "uint8_t lat_lon_reset_counter; uint8_t alt_reset_counter; bool terrain_alt_valid; "
    "bool dead_reckoning; uint8_t[4] _padding0;"
)
_LOCAL_HEAD = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint64_t ref_timestamp; double ref_lat; "
    "double ref_lon; float x; float y; float z; float[2] delta_xy; float delta_z; float vx; "
    "float vy; float vz; float z_deriv; float[2] delta_vxy; float delta_vz; float ax; float ay; "
    "float az; float heading;"
)
_LOCAL_FLAGS = (
    "bool xy_valid; bool z_valid; bool v_xy_valid; bool v_z_valid; uint8_t xy_reset_counter; "
    "uint8_t z_reset_counter; uint8_t vxy_reset_counter; uint8_t vz_reset_counter; "
    "uint8_t heading_reset_counter; bool heading_good_for_control; bool xy_global; "
    "bool z_global; bool dist_bottom_valid;"
)
_LOCAL_115 = (
    f"{_LOCAL_HEAD} float heading_var; float unaided_heading; float delta_heading; "
    "float tilt_var; float ref_alt; float dist_bottom; float dist_bottom_var; "
    "float delta_dist_bottom; float eph; float epv; float evh; float evv; float vxy_max; "
    f"float vz_max; float hagl_min; float hagl_max; {_LOCAL_FLAGS} "
    "uint8_t dist_bottom_reset_counter; uint8_t dist_bottom_sensor_bitfield; "
    "bool dead_reckoning; uint8_t[4] _padding0;"
)
_LOCAL_114 = (
    f"{_LOCAL_HEAD} float delta_heading; float ref_alt; float dist_bottom; float eph; float epv; "
    "float evh; float evv; float vxy_max; float vz_max; float hagl_min; float hagl_max; "
    f"{_LOCAL_FLAGS} uint8_t dist_bottom_sensor_bitfield; bool dead_reckoning; "
    "uint8_t[1] _padding0;"
)
_STATUS_HEAD = (
    "uint64_t timestamp; uint64_t timestamp_sample; uint64_t control_mode_flags; "
    "float[3] output_tracking_error; uint32_t filter_fault_flags; float pos_horiz_accuracy; "
    "float pos_vert_accuracy;"
)
_STATUS_RATIOS = (
    "float vel_test_ratio; float pos_test_ratio; float hgt_test_ratio; float tas_test_ratio; "
    "float hagl_test_ratio; float beta_test_ratio; float time_slip; uint32_t accel_device_id; "
    "uint32_t gyro_device_id; uint32_t baro_device_id; uint32_t mag_device_id;"
)
_RESETS = (
    "uint8_t reset_count_vel_ne; uint8_t reset_count_vel_d; uint8_t reset_count_pos_ne; "
    "uint8_t reset_count_pod_d; uint8_t reset_count_quat;"
)
_STATUS_115 = (
    f"{_STATUS_HEAD} float hdg_test_ratio; {_STATUS_RATIOS} float mag_inclination_deg; "
    "float mag_inclination_ref_deg; float mag_strength_gs; float mag_strength_ref_gs; "
    f"uint16_t gps_check_fail_flags; uint16_t solution_status_flags; {_RESETS} "
    "bool pre_flt_fail_innov_heading; bool pre_flt_fail_innov_height; "
    "bool pre_flt_fail_innov_pos_horiz; bool pre_flt_fail_innov_vel_horiz; "
    "bool pre_flt_fail_innov_vel_vert; bool pre_flt_fail_mag_field_disturbed; "
    "uint8_t health_flags; uint8_t timeout_flags; uint8_t[7] _padding0;"
)
_STATUS_114 = (
    f"{_STATUS_HEAD} float mag_test_ratio; {_STATUS_RATIOS} uint16_t gps_check_fail_flags; "
    f"uint16_t innovation_check_flags; uint16_t solution_status_flags; {_RESETS} "
    "bool pre_flt_fail_innov_heading; bool pre_flt_fail_innov_vel_horiz; "
    "bool pre_flt_fail_innov_vel_vert; bool pre_flt_fail_innov_height; "
    "bool pre_flt_fail_mag_field_disturbed; uint8_t health_flags; uint8_t timeout_flags; "
    "uint8_t[6] _padding0;"
)


def _layouts(gps: str, air: str, glob: str, local: str, status: str) -> Mapping[str, str]:
    return MappingProxyType(
        {
            "sensor_combined": _SENSOR_COMBINED,
            "vehicle_imu": _VEHICLE_IMU,
            "vehicle_gps_position": gps,
            "sensor_gps": gps,
            "vehicle_air_data": air,
            "vehicle_magnetometer": _MAGNETOMETER,
            "vehicle_attitude": _ATTITUDE,
            "vehicle_global_position": glob,
            "vehicle_local_position": local,
            "estimator_status": status,
            "vehicle_attitude_groundtruth": _ATTITUDE,
            "vehicle_global_position_groundtruth": glob,
            "vehicle_local_position_groundtruth": local,
        }
    )


#: topic -> its format ("type[n] name;" ...), by PX4 version: as real 1.15 and 1.14 logs hold them
LAYOUTS: Mapping[str, Mapping[str, str]] = MappingProxyType(
    {
        "1.15": _layouts(
            _SENSOR_GPS_115,
            f"{_AIR_DATA_HEAD} float eas2tas; uint8_t calibration_count; uint8_t[7] _padding0;",
            _GLOBAL_115,
            _LOCAL_115,
            _STATUS_115,
        ),
        "1.14": _layouts(
            _SENSOR_GPS_114,
            f"{_AIR_DATA_HEAD} uint8_t calibration_count; uint8_t[3] _padding0;",
            _GLOBAL_114,
            _LOCAL_114,
            _STATUS_114,
        ),
    }
)

#: ULog type name -> wire dtype (pyulog reads bool as int8)
_WIRE = MappingProxyType({**C_TYPES, "bool": "u1", "char": "i1"})
_STRUCT = MappingProxyType({"int32_t": "<i", "uint32_t": "<I", "float": "<f", "uint8_t": "<B"})


@dataclass(frozen=True)
class UlogFormat:
    """One 'F' format: its name and fields ``(type, array length or 0, name)``."""

    name: str
    fields: tuple[tuple[str, int, str], ...]

    @classmethod
    def parse(cls, name: str, text: str) -> UlogFormat:
        """From ``"uint64_t timestamp; float[3] gyro_rad; ..."``."""
        fields = []
        for item in filter(None, (s.strip() for s in text.split(";"))):
            kind, fname = item.split()
            base, _, count = kind.partition("[")
            if base not in _WIRE:
                raise ValueError(f"{name}: unsupported field type {kind!r}")
            fields.append((base, int(count.rstrip("]")) if count else 0, fname))
        if not fields or fields[0][2] != "timestamp" or fields[0][0] != "uint64_t":
            raise ValueError(f"{name}: a format must start with uint64_t timestamp")
        return cls(name, tuple(fields))

    @property
    def definition(self) -> bytes:
        """The 'F' payload: ``name:type name;type[n] name;...``."""
        parts = [f"{t}[{n}] {f};" if n else f"{t} {f};" for t, n, f in self.fields]
        return f"{self.name}:{''.join(parts)}".encode()

    @property
    def data_fields(self) -> tuple[tuple[str, int, str], ...]:
        """The fields a data message carries: all but the trailing padding."""
        fields = list(self.fields)
        while fields and fields[-1][2].startswith("_padding"):
            fields.pop()
        return tuple(fields)

    @property
    def dtype(self) -> np.dtype:
        """Packed dtype of a whole 'D' message: size, type, msg_id, then :attr:`data_fields`."""
        head = [("_size", "<u2"), ("_type", "u1"), ("_msg_id", "<u2")]
        body = [(f, _WIRE[t], (n,)) if n else (f, _WIRE[t]) for t, n, f in self.data_fields]
        return np.dtype(head + body)


@dataclass(frozen=True)
class UlogTopic:
    """The samples of one topic instance, as logged.

    Attributes
    ----------
    name : str
        Topic (and format) name.
    columns : Mapping[str, ndarray]
        By field name: (n,) arrays, (n, k) for a ``type[k]`` field; ``timestamp`` in µs. Cast
        to the field's type on writing; fields not given are 0.
    multi_id : int
        The topic's instance.
    priority : int
        Order among messages of the same timestamp (lower first).
    """

    name: str
    columns: Mapping[str, np.ndarray]
    multi_id: int = 0
    priority: int = 0

    @property
    def size(self) -> int:
        return int(np.asarray(self.columns["timestamp"]).shape[0])


@dataclass(frozen=True)
class Px4LogConfig:
    """What the PX4 log holds and how (defaults as PX4's default logging profile).

    Attributes
    ----------
    version : {"1.15", "1.14"}
        The formats of PX4 1.15 (GNSS ``latitude_deg`` ... in double) or 1.14 (``lat`` / ``lon``
        deg x 1e7, ``alt`` mm), and ``ver_sw_release``.
    gps_delay_ms : float
        EKF2_GPS_DELAY: fixes are stamped this long after their time of validity, ms.
    vehicle_imu_rate_hz : float or None
        Rate vehicle_imu is logged at, Hz (every k-th interval); None: not logged. At the IMU
        rate it holds every interval (and a reader takes it over sensor_combined).
    sensor_gps_rate_hz : float
        Rate sensor_gps is logged at, Hz (vehicle_gps_position has every fix).
    estimate_rate_hz : float
        Rate of EKF2's topics (vehicle_attitude, _global_position, _local_position,
        estimator_status), Hz: every k-th sample of the estimate given.
    mav_type : int
        MAV_TYPE (2: quadrotor, as the ArduPilot view's default vehicle).
    satellites : int
        satellites_used with a 3-D fix (not simulated), 0 without.
    """

    version: Px4Version = "1.15"
    gps_delay_ms: float = 110.0
    vehicle_imu_rate_hz: float | None = 2.0
    sensor_gps_rate_hz: float = 1.0
    estimate_rate_hz: float = 10.0
    mav_type: int = 2
    satellites: int = 12

    def __post_init__(self) -> None:
        if self.version not in LAYOUTS:
            raise ValueError(f"version must be one of {', '.join(LAYOUTS)}, got {self.version!r}")
        rates = (self.sensor_gps_rate_hz, self.estimate_rate_hz, self.vehicle_imu_rate_hz or 1.0)
        if not all(r > 0 for r in rates) or not self.gps_delay_ms >= 0:
            raise ValueError("rates must be > 0 and gps_delay_ms >= 0")


@dataclass(frozen=True)
class Px4Log:
    """What :func:`write_ulog_px4` writes: topics, parameters and info, before encoding.

    Attributes
    ----------
    topics : tuple of UlogTopic
    formats : Mapping[str, UlogFormat]
        By topic name (the version's :data:`LAYOUTS`).
    params : Mapping[str, int or float]
        Parameters ('P', int32_t for int, float for float), PX4's units (ms, deg, hPa).
    info : Mapping[str, str or int]
        Info messages ('I': char[] for str, uint32_t for int).
    start_us : int
        The header's start time, µs.
    """

    topics: tuple[UlogTopic, ...]
    formats: Mapping[str, UlogFormat]
    params: Mapping[str, int | float]
    info: Mapping[str, str | int] = field(default_factory=dict)
    start_us: int = 0


# --- encoding ----------------------------------------------------------------------------------


def _message(kind: str, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise ValueError(f"a '{kind}' message of {len(payload)} bytes exceeds 65535")
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _key_value(type_name: str, name: str, value: str | int | float) -> bytes:
    """The payload of an 'I' or 'P' message: key length, ``"type name"``, value."""
    if type_name.startswith("char["):
        raw = str(value).encode()
    else:
        raw = struct.pack(_STRUCT[type_name], value)
    key = f"{type_name} {name}".encode()
    if len(key) > 255:
        raise ValueError(f"info key {name!r} is too long")
    return struct.pack("<B", len(key)) + key + raw


def _info_message(name: str, value: str | int) -> bytes:
    if isinstance(value, int):
        return _message("I", _key_value("uint32_t", name, value))
    return _message("I", _key_value(f"char[{len(str(value).encode())}]", name, value))


def _param_message(name: str, value: int | float) -> bytes:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return _message("P", _key_value("int32_t", name, int(value)))
    return _message("P", _key_value("float", name, float(value)))


def _rows(topic: UlogTopic, fmt: UlogFormat, msg_id: int) -> np.ndarray:
    """The 'D' messages of one topic as one structured array."""
    dtype = fmt.dtype
    rows = np.zeros(topic.size, dtype)
    rows["_size"] = dtype.itemsize - 3
    rows["_type"] = ord("D")
    rows["_msg_id"] = msg_id
    for name, values in topic.columns.items():
        if name not in dtype.names or name.startswith("_"):
            raise ValueError(f"{topic.name}: no field {name!r} in its format")
        values = np.asarray(values)
        if values.dtype.kind == "f" and dtype[name].base.kind in "iu":
            if not np.isfinite(values).all():
                raise ValueError(f"{topic.name}.{name}: non-finite values for an integer field")
            values = np.round(values)
        rows[name] = values
    return rows


def _merge(parts: Sequence[np.ndarray], keys: Sequence[tuple[np.ndarray, int]]) -> bytes:
    """The messages of every part (structured arrays of different sizes) in timestamp order,
    equal times by priority, then part and row: one lexsort and one scatter of bytes."""
    blocks = [p.view(np.uint8).reshape(p.size, -1) for p in parts if p.size]
    if not blocks:
        return b""
    t = np.concatenate([k[0] for k, p in zip(keys, parts, strict=True) if p.size])
    prio = np.concatenate(
        [np.full(p.size, k[1]) for k, p in zip(keys, parts, strict=True) if p.size]
    )
    return interleave_rows(blocks, t, prio)


def encode_ulog(log: Px4Log) -> tuple[bytes, int]:
    """The bytes of a ULog file, and how many messages they hold.

    Parameters
    ----------
    log : Px4Log

    Returns
    -------
    data : bytes
        Header, 'B', 'F' (one per topic written), 'I', 'P', 'A' (one per topic instance), then
        the 'D' messages by timestamp.
    n_messages : int

    Raises
    ------
    ValueError
        A topic without a format, a field its format lacks, or non-finite values for an
        integer field.
    """
    topics = [tp for tp in log.topics if tp.size]
    names = list(dict.fromkeys(tp.name for tp in topics))
    missing = [n for n in names if n not in log.formats]
    if missing:
        raise ValueError(f"no format for {', '.join(missing)}")
    head = [ULOG_MAGIC + struct.pack("<BQ", FILE_VERSION, log.start_us)]
    head.append(_message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0)))
    head += [_message("F", log.formats[n].definition) for n in names]
    head += [_info_message(k, v) for k, v in log.info.items()]
    head += [_param_message(k, v) for k, v in log.params.items()]
    parts, keys = [], []
    for msg_id, tp in enumerate(topics):
        head.append(_message("A", struct.pack("<BH", tp.multi_id, msg_id) + tp.name.encode()))
        rows = _rows(tp, log.formats[tp.name], msg_id)
        parts.append(rows)
        keys.append((rows["timestamp"].astype(np.int64), tp.priority))
    data = _merge(parts, keys)
    return b"".join(head) + data, len(head) - 1 + sum(p.size for p in parts)


# --- a simulated flight as PX4 logs it ---------------------------------------------------------


def _us(t: FloatArray) -> NDArray[np.int64]:
    return np.round(np.asarray(t, dtype=float) * 1e6).astype(np.int64)


def _every(n: int, rate_hz: float, target_hz: float) -> NDArray[np.int64]:
    """Rows of every k-th sample from the first, k = rate / target (at least 1)."""
    k = max(1, round(rate_hz / target_hz))
    return np.arange(0, n, k)


def _rate_hz(t: FloatArray) -> float:
    return float(1.0 / np.median(np.diff(t))) if t.size > 1 else 1.0


def _fit(fmt: UlogFormat, columns: dict[str, Any]) -> dict[str, Any]:
    """``columns`` less the fields this version's format lacks (1.14 has fewer)."""
    have = {f for _, _, f in fmt.data_fields}
    return {k: v for k, v in columns.items() if k in have}


def _imu_topics(flight: FlightLog, config: Px4LogConfig, formats) -> list[UlogTopic]:
    imu = flight.imu
    t_us = _us(imu.t)
    step = int(np.median(np.diff(t_us)))
    dt_us = np.diff(t_us, prepend=t_us[0] - step)
    n = t_us.size
    out = [
        UlogTopic(
            "sensor_combined",
            {
                "timestamp": t_us,
                "gyro_rad": imu.gyro_b,
                "gyro_integral_dt": dt_us,
                "accelerometer_timestamp_relative": np.zeros(n, np.int64),
                "accelerometer_m_s2": imu.accel_b,
                "accelerometer_integral_dt": dt_us,
                "accel_calibration_count": np.ones(n, np.int64),
                "gyro_calibration_count": np.ones(n, np.int64),
            },
        )
    ]
    if config.vehicle_imu_rate_hz is not None:
        if dt_us.max() > 0xFFFF:
            raise ValueError("vehicle_imu holds intervals up to 65.535 ms: the IMU is too slow")
        k = _every(n, _rate_hz(imu.t), config.vehicle_imu_rate_hz)
        dt_s = dt_us[k, None] / 1e6
        out.append(
            UlogTopic(
                "vehicle_imu",
                {
                    "timestamp": t_us[k],
                    "timestamp_sample": t_us[k],
                    "accel_device_id": np.full(k.size, ACCEL_DEVICE_ID),
                    "gyro_device_id": np.full(k.size, GYRO_DEVICE_ID),
                    "delta_angle": imu.gyro_b[k] * dt_s,
                    "delta_velocity": imu.accel_b[k] * dt_s,
                    "delta_angle_dt": dt_us[k],
                    "delta_velocity_dt": dt_us[k],
                    "accel_calibration_count": np.ones(k.size, np.int64),
                    "gyro_calibration_count": np.ones(k.size, np.int64),
                },
            )
        )
    return out


def _utc_us(flight: FlightLog) -> int:
    """Unix time of the flight's t = 0, µs: midnight UTC of ``flight_date`` (0 without one)."""
    date = str(flight.metadata.get("flight_date", ""))
    try:
        day = dt.date.fromisoformat(date)
    except ValueError:
        return 0
    return calendar.timegm(day.timetuple()) * 1_000_000


def _gnss_topics(
    flight: FlightLog, config: Px4LogConfig, formats, undulation: float
) -> list[UlogTopic]:
    g = flight.gnss
    fix3d = (g.fix >= FIX_3D) & np.isfinite(g.lat) & np.isfinite(g.height_m)
    h_ell = g.height_m if g.height_datum == "ellipsoid" else g.height_m + undulation
    h_msl = h_ell - undulation
    lat_deg = np.where(fix3d, np.degrees(g.lat), 0.0)
    lon_deg = np.where(fix3d, np.degrees(g.lon), 0.0)
    h_msl, h_ell = np.where(fix3d, h_msl, 0.0), np.where(fix3d, h_ell, 0.0)
    vel_ok = fix3d & np.isfinite(g.velocity_n).all(axis=1)
    vel = np.where(vel_ok[:, None], g.velocity_n, 0.0)
    t_us = _us(g.t + config.gps_delay_ms / 1e3)
    utc = _utc_us(flight)

    def known(v: FloatArray) -> FloatArray:  # 0: not reported
        return np.where(fix3d & np.isfinite(v), v, 0.0)

    n = t_us.size
    columns: dict[str, Any] = {
        "timestamp": t_us,
        "timestamp_sample": t_us,
        "time_utc_usec": np.where(fix3d, _us(g.t) + utc, 0) if utc else np.zeros(n, np.int64),
        "device_id": np.full(n, GPS_DEVICE_ID),
        "s_variance_m_s": known(g.speed_acc_mps),
        "eph": known(g.h_acc_m),
        "epv": known(g.v_acc_m),
        "vel_m_s": np.hypot(vel[:, 0], vel[:, 1]),
        "vel_n_m_s": vel[:, 0],
        "vel_e_m_s": vel[:, 1],
        "vel_d_m_s": vel[:, 2],
        "cog_rad": np.arctan2(vel[:, 1], vel[:, 0]),
        "heading": np.full(n, np.nan),
        "fix_type": g.fix.astype(np.int64),
        "vel_ned_valid": vel_ok,
        "satellites_used": np.where(fix3d, config.satellites, 0),
    }
    if config.version == "1.14":
        columns |= {
            "lat": lat_deg * 1e7,
            "lon": lon_deg * 1e7,
            "alt": h_msl * 1e3,
            "alt_ellipsoid": h_ell * 1e3,
        }
    else:
        columns |= {
            "latitude_deg": lat_deg,
            "longitude_deg": lon_deg,
            "altitude_msl_m": h_msl,
            "altitude_ellipsoid_m": h_ell,
        }
    fast = UlogTopic("vehicle_gps_position", columns, priority=1)
    k = _every(n, _rate_hz(g.t), config.sensor_gps_rate_hz)
    slow = UlogTopic("sensor_gps", {c: np.asarray(v)[k] for c, v in columns.items()}, priority=1)
    return [fast, slow]


def _baro_topic(flight: FlightLog, formats) -> UlogTopic:
    b = flight.baro
    if b.pressure_pa is None:
        raise ValueError("the flight's baro has no pressure")
    p = b.pressure_pa
    h = atmosphere.altitude_from_pressure(p)  # SENS_BARO_QNH 1013.25 hPa: the ISA altitude
    temp_k = atmosphere.T0 - atmosphere.LAPSE * h
    rho = p / (atmosphere.R_AIR * temp_k)
    t_us = _us(b.t)
    columns = {
        "timestamp": t_us,
        "timestamp_sample": t_us,
        "baro_device_id": np.full(t_us.size, BARO_DEVICE_ID),
        "baro_alt_meter": h,
        "baro_temp_celcius": temp_k - 273.15,
        "baro_pressure_pa": p,
        "rho": rho,
        "eas2tas": np.sqrt(RHO0 / rho),
        "calibration_count": np.ones(t_us.size, np.int64),
    }
    return UlogTopic("vehicle_air_data", _fit(formats["vehicle_air_data"], columns), priority=2)


def _mag_topic(flight: FlightLog) -> UlogTopic:
    m = flight.mag
    t_us = _us(m.t)
    return UlogTopic(
        "vehicle_magnetometer",
        {
            "timestamp": t_us,
            "timestamp_sample": t_us,
            "device_id": np.full(t_us.size, MAG_DEVICE_ID),
            "magnetometer_ga": m.field_b / _GAUSS_T,
            "calibration_count": np.ones(t_us.size, np.int64),
        },
        priority=3,
    )


def _nav_topics(
    names: tuple[str, str, str],
    nav: NavStream,
    valid: NDArray[np.bool_],
    undulation: float,
    formats,
    priority: int,
    accuracy: Mapping[str, float],
) -> list[UlogTopic]:
    """Attitude, global position (valid rows only) and local position (about the first valid
    row; zero and flagged invalid before it) of ``nav``, heights converted to MSL."""
    h_ell = nav.height_m if nav.height_datum == "ellipsoid" else nav.height_m + undulation
    t_us = _us(nav.t)
    n = t_us.size
    quat = np.where(valid[:, None], nav.quat_nb, _IDENTITY)
    _, _, yaw = euler_from_quat(quat)
    att = UlogTopic(names[0], {"timestamp": t_us, "timestamp_sample": t_us, "q": quat}, 0, priority)
    g = np.flatnonzero(valid)
    glob = {
        "timestamp": t_us[g],
        "timestamp_sample": t_us[g],
        "lat": np.degrees(nav.lat[g]),
        "lon": np.degrees(nav.lon[g]),
        "alt": h_ell[g] - undulation,
        "alt_ellipsoid": h_ell[g],
        "eph": np.full(g.size, accuracy["eph"]),
        "epv": np.full(g.size, accuracy["epv"]),
        "lat_lon_valid": np.ones(g.size, bool),
        "alt_valid": np.ones(g.size, bool),
    }
    k0 = int(g[0]) if g.size else 0
    origin = (nav.lat[k0], nav.lon[k0], h_ell[k0])
    ned = earth.geodetic_to_ned(nav.lat, nav.lon, h_ell, origin) if g.size else np.zeros((n, 3))
    ned = np.where(valid[:, None], ned, 0.0)
    vel = np.where(valid[:, None], nav.velocity_n, 0.0)
    ref = np.where(valid, 1.0, 0.0)
    local = {
        "timestamp": t_us,
        "timestamp_sample": t_us,
        "ref_timestamp": np.where(valid, t_us[k0], 0),
        "ref_lat": ref * math.degrees(origin[0]),
        "ref_lon": ref * math.degrees(origin[1]),
        "ref_alt": ref * (origin[2] - undulation),
        "x": ned[:, 0],
        "y": ned[:, 1],
        "z": ned[:, 2],
        "vx": vel[:, 0],
        "vy": vel[:, 1],
        "vz": vel[:, 2],
        "z_deriv": vel[:, 2],
        "heading": yaw,
        **{k: np.where(valid, v, 0.0) for k, v in accuracy.items()},
        **{
            k: valid
            for k in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid", "xy_global", "z_global")
        },
        "heading_good_for_control": valid,
    }
    return [
        att,
        UlogTopic(names[1], _fit(formats[names[1]], glob), 0, priority),
        UlogTopic(names[2], _fit(formats[names[2]], local), 0, priority),
    ]


def _status_topic(
    t_us: NDArray[np.int64], aligned: NDArray[np.bool_], has_mag: bool, formats
) -> UlogTopic:
    flags = CS_TILT_ALIGN | CS_YAW_ALIGN | CS_GNSS_POS | CS_BARO_HGT | (CS_MAG_3D if has_mag else 0)
    n = t_us.size
    columns = {
        "timestamp": t_us,
        "timestamp_sample": t_us,
        "control_mode_flags": np.where(aligned, flags, 0),
        "solution_status_flags": np.where(aligned, SOLUTION_OK, 0),
        "pos_horiz_accuracy": np.where(aligned, ESTIMATE_ACCURACY["eph"], 0.0),
        "pos_vert_accuracy": np.where(aligned, ESTIMATE_ACCURACY["epv"], 0.0),
        "accel_device_id": np.full(n, ACCEL_DEVICE_ID),
        "gyro_device_id": np.full(n, GYRO_DEVICE_ID),
        "baro_device_id": np.full(n, BARO_DEVICE_ID),
        "mag_device_id": np.full(n, MAG_DEVICE_ID if has_mag else 0),
    }
    return UlogTopic("estimator_status", _fit(formats["estimator_status"], columns), priority=5)


def _declination_deg(metadata: Mapping[str, Any]) -> float:
    """EKF2_MAG_DECL: ``compass_dec_deg``, else ``declination_deg_model``, else 0 (deg)."""
    for key in ("compass_dec_deg", "declination_deg_model"):
        value = metadata.get(key)
        if value not in (None, ""):
            return float(value)
    return 0.0


def px4_log(
    flight: FlightLog,
    estimate: NavStream | None = None,
    aligned_s: float = math.nan,
    config: Px4LogConfig | None = None,
) -> Px4Log:
    """What a PX4 autopilot logs of ``flight`` (module docstring for each topic).

    Parameters
    ----------
    flight : FlightLog
        From :func:`synth.simulate.simulate`: interval-average IMU (end-of-interval times),
        GNSS, baro with pressure, and optionally magnetometer and truth; metadata (its
        ``geoid_undulation_m`` puts heights on MSL, ``flight_date`` gives UTC times).
    estimate : NavStream, optional
        EKF2's estimate (any height datum); logged at ``config.estimate_rate_hz``.
    aligned_s : float
        When EKF2 aligns, s: before it the quaternion is identity, there is no global position
        and the status flags are 0. Needed with ``estimate``.
    config : Px4LogConfig, optional

    Returns
    -------
    Px4Log

    Raises
    ------
    ValueError
        No IMU or GNSS, a baro without pressure, or an estimate without ``aligned_s``.
    """
    config = config or Px4LogConfig()
    if flight.imu is None or flight.imu.t.size < 2 or flight.gnss is None:
        raise ValueError("the flight needs an IMU (two samples or more) and GNSS")
    if estimate is not None and not math.isfinite(aligned_s):
        raise ValueError("an estimate needs the time EKF2 aligns (aligned_s)")
    formats = {n: UlogFormat.parse(n, text) for n, text in LAYOUTS[config.version].items()}
    undulation = float(flight.metadata.get("geoid_undulation_m", 0.0))
    topics = _imu_topics(flight, config, formats)
    topics += _gnss_topics(flight, config, formats, undulation)
    if flight.baro is not None:
        topics.append(_baro_topic(flight, formats))
    if flight.mag is not None:
        topics.append(_mag_topic(flight))
    if estimate is not None:
        k = _every(estimate.t.size, _rate_hz(estimate.t), config.estimate_rate_hz)
        est = estimate.rows(k)
        aligned = (est.t >= aligned_s) & np.isfinite(est.lat) & np.isfinite(est.height_m)
        names = ("vehicle_attitude", "vehicle_global_position", "vehicle_local_position")
        topics += _nav_topics(names, est, aligned, undulation, formats, 4, ESTIMATE_ACCURACY)
        topics.append(_status_topic(_us(est.t), aligned, flight.mag is not None, formats))
    if flight.truth is not None:
        tr = flight.truth
        names = tuple(
            f"vehicle_{s}_groundtruth" for s in ("attitude", "global_position", "local_position")
        )
        zero = dict.fromkeys(ESTIMATE_ACCURACY, 0.0)
        topics += _nav_topics(names, tr, np.ones(tr.t.size, bool), undulation, formats, 6, zero)
    rate = round(_rate_hz(flight.imu.t))
    params: dict[str, int | float] = {
        "SDLOG_PROFILE": 1,  # default
        "SDLOG_MODE": 0,
        "MAV_TYPE": int(config.mav_type),
        "IMU_INTEG_RATE": int(rate),
        "SENS_BARO_QNH": 1013.25,
        "EKF2_GPS_DELAY": float(config.gps_delay_ms),
        "EKF2_MAG_DECL": _declination_deg(flight.metadata),
        "EKF2_DECL_TYPE": 0,  # EKF2 uses EKF2_MAG_DECL
        "EKF2_MAG_TYPE": 0 if flight.mag is not None else 5,  # automatic; none
        "EKF2_HGT_REF": 0,  # baro
        "EKF2_GPS_CTRL": 7,
        "EKF2_MULTI_IMU": 0,
        **{f"EKF2_{s}_POS_{a}": 0.0 for s in ("GPS", "IMU") for a in "XYZ"},
        # PX4's default tuning (not the simulation's noise)
        "EKF2_GYR_NOISE": 0.015,
        "EKF2_ACC_NOISE": 0.35,
        "EKF2_GPS_P_NOISE": 0.5,
        "EKF2_GPS_V_NOISE": 0.3,
        "EKF2_BARO_NOISE": 3.5,
        "EKF2_MAG_NOISE": 0.05,
        "EKF2_BARO_DELAY": 0.0,
        "EKF2_MAG_DELAY": 0.0,
    }
    meta = {str(k): str(v) for k, v in flight.metadata.items()}
    meta["gnss_latency_s"] = f"{config.gps_delay_ms / 1e3:g}"  # the fixes' stamps here
    info: dict[str, str | int] = {
        "sys_name": "PX4",
        "ver_sw_release": VER_SW_RELEASE[config.version],
        "ver_hw": "INSREPLAY_SYNTH",
        "sys_os_name": f"insreplay {__version__}",
        "time_ref_utc": 0,
        **{INFO_PREFIX + k: v for k, v in meta.items()},
    }
    starts = [int(np.asarray(tp.columns["timestamp"]).min()) for tp in topics if tp.size]
    return Px4Log(tuple(topics), formats, params, info, start_us=max(0, min(starts)))


def write_ulog_px4(
    path: str | os.PathLike[str],
    flight: FlightLog,
    estimate: NavStream | None = None,
    aligned_s: float = math.nan,
    config: Px4LogConfig | None = None,
) -> int:
    """Write ``flight`` as the ULog a PX4 autopilot would log (temporary file, then rename).

    Parameters
    ----------
    path : path-like
        Output ``.ulg``; its folder must exist.
    flight, estimate, aligned_s, config
        As :func:`px4_log`.

    Returns
    -------
    int
        Number of messages written (definitions included).

    Raises
    ------
    ValueError
        As :func:`px4_log` (nothing is written).
    OSError
        The file cannot be written (nothing is left behind).
    """
    data, n_messages = encode_ulog(px4_log(flight, estimate, aligned_s, config))
    with atomic_output(path) as f:
        f.write(data)
    return n_messages
