"""MCAP with standard ROS 2 messages: insreplay's own topics, writer and reader.

Topics (REP-103 axes in every message: body FLU, world ENU; converted here and nowhere else):

========================  ===================================  ====================================
topic                     type                                 content
========================  ===================================  ====================================
``/imu``                  sensor_msgs/msg/Imu                  angular rate, specific force (FLU);
                                                               orientation unset (cov[0] = -1)
``/baro``                 sensor_msgs/msg/FluidPressure        static pressure, Pa; variance, Pa^2
``/gnss/fix``             sensor_msgs/msg/NavSatFix            lat/lon deg, ellipsoidal altitude;
                                                               STATUS_NO_FIX and NaN in outages
``/gnss/vel``             geometry_msgs/msg/TwistStamped       twist.linear = ENU velocity, m/s
                                                               (NaN while the fix is lost)
``/truth/fix``            sensor_msgs/msg/NavSatFix            true position (ellipsoidal)
``/truth/vel``            geometry_msgs/msg/TwistStamped       true ENU velocity (angular unused)
``/truth/attitude``       geometry_msgs/msg/QuaternionStamped  FLU body in ENU
``/truth/sensor_errors``  sensor_msgs/msg/JointState           named true sensor errors, FLU axes:
                                                               ``position[i]`` for ``name[i]``
========================  ===================================  ====================================

The header stamp and the MCAP log time are both the sensor's own time stamp (vehicle time since
boot, ns). A metadata record ``insreplay`` carries the generator, seed, scenario, outages, the IMU
sample kind (``interval_average``: each ``/imu`` sample is delta/dt over the preceding interval,
stamped at its end) and the geoid undulation used between ellipsoidal and MSL heights.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from replay import __version__, atmosphere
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
from replay.formats import ros2_cdr
from replay.formats.atomic import atomic_output
from replay.rotation import quat_enu_flu_from_quat_nb, quat_nb_from_quat_enu_flu

FloatArray = NDArray[np.float64]

IMU_TYPE = "sensor_msgs/msg/Imu"
PRESSURE_TYPE = "sensor_msgs/msg/FluidPressure"
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
TWIST_TYPE = "geometry_msgs/msg/TwistStamped"
QUAT_TYPE = "geometry_msgs/msg/QuaternionStamped"
JOINT_TYPE = "sensor_msgs/msg/JointState"

STATUS_NO_FIX, STATUS_FIX = -1, 0
SERVICE_GPS = 1
COVARIANCE_TYPE_UNKNOWN, COVARIANCE_TYPE_DIAGONAL_KNOWN = 0, 2

#: names in /truth/sensor_errors, in order (vectors in FLU body axes)
SENSOR_ERROR_NAMES = (
    *(
        f"{q}_{ax}"
        for q in ("accel_bias", "accel_drift", "gyro_bias", "gyro_drift")
        for ax in "xyz"
    ),
    "baro_dynamic_error",
)

_FLU = np.array([1.0, -1.0, -1.0])  # FRD <-> FLU, per component


class McapFormatError(ValueError):
    """An MCAP file cannot be read as an insreplay log (says which file and what)."""


def _ns(t: FloatArray) -> NDArray[np.int64]:
    return np.round(np.asarray(t) * 1e9).astype(np.int64)


def _enu(v_ned: FloatArray) -> FloatArray:
    return np.stack([v_ned[:, 1], v_ned[:, 0], -v_ned[:, 2]], axis=-1)


def _xyz(prefix: str, v: FloatArray) -> dict[str, FloatArray]:
    return {f"{prefix}.{ax}": v[:, i] for i, ax in enumerate("xyz")}


def _diag9(var: FloatArray) -> FloatArray:
    """(n, 3) variances -> (n, 9) row-major diagonal covariance."""
    out = np.zeros((var.shape[0], 9))
    out[:, [0, 4, 8]] = var
    return out


@dataclass(frozen=True)
class _Topic:
    topic: str
    msg_type: str
    frame_id: str
    stamp_ns: NDArray[np.int64]
    columns: Mapping[str, object]
    names: tuple[str, ...] = ()
    priority: int = 0


def _imu_topic(imu: ImuStream, gyro_var: float, accel_var: float) -> _Topic:
    n = imu.t.size
    orientation_cov = np.zeros(9)
    orientation_cov[0] = -1.0  # REP-145: no orientation estimate
    return _Topic(
        "/imu",
        IMU_TYPE,
        "imu_link",
        _ns(imu.t),
        {
            "orientation.w": 1.0,
            "orientation_covariance": orientation_cov,
            **_xyz("angular_velocity", imu.gyro_b * _FLU),
            "angular_velocity_covariance": _diag9(np.full((n, 3), gyro_var)),
            **_xyz("linear_acceleration", imu.accel_b * _FLU),
            "linear_acceleration_covariance": _diag9(np.full((n, 3), accel_var)),
        },
    )


def _fix_topic(
    topic: str,
    t: FloatArray,
    lat: FloatArray,
    lon: FloatArray,
    height: FloatArray,
    fix: NDArray[np.int8],
    h_acc: FloatArray,
    v_acc: FloatArray,
    frame_id: str,
) -> _Topic:
    ok = fix >= FIX_3D
    var = np.stack([h_acc**2, h_acc**2, v_acc**2], axis=-1)
    return _Topic(
        topic,
        FIX_TYPE,
        frame_id,
        _ns(t),
        {
            "status.status": np.where(ok, STATUS_FIX, STATUS_NO_FIX).astype(np.int8),
            "status.service": SERVICE_GPS,
            "latitude": np.degrees(lat),
            "longitude": np.degrees(lon),
            "altitude": height,
            "position_covariance": np.where(ok[:, None], _diag9(np.nan_to_num(var)), 0.0),
            "position_covariance_type": np.where(
                ok, COVARIANCE_TYPE_DIAGONAL_KNOWN, COVARIANCE_TYPE_UNKNOWN
            ).astype(np.uint8),
        },
        priority=1,
    )


def _topics(log: FlightLog, sensor_variances: Mapping[str, float]) -> list[_Topic]:
    """All topics of a synthetic log, as column batches."""
    out: list[_Topic] = []
    if log.imu is not None:
        out.append(
            _imu_topic(
                log.imu, sensor_variances.get("gyro", 0.0), sensor_variances.get("accel", 0.0)
            )
        )
    if log.baro is not None:
        if log.baro.pressure_pa is None:
            raise ValueError("the MCAP writer needs baro pressure")
        h = atmosphere.altitude_from_pressure(log.baro.pressure_pa)
        var_pa = (
            np.sqrt(sensor_variances.get("baro_m2", 0.0)) / atmosphere.altitude_per_pascal(h)
        ) ** 2
        out.append(
            _Topic(
                "/baro",
                PRESSURE_TYPE,
                "baro_link",
                _ns(log.baro.t),
                {"fluid_pressure": log.baro.pressure_pa, "variance": var_pa},
            )
        )
    if log.gnss is not None:
        g = log.gnss
        if g.height_datum != "ellipsoid":
            raise ValueError("NavSatFix altitude is ellipsoidal: convert GNSS heights first")
        out.append(
            _fix_topic(
                "/gnss/fix", g.t, g.lat, g.lon, g.height_m, g.fix, g.h_acc_m, g.v_acc_m, "gnss_link"
            )
        )
        out.append(
            _Topic(
                "/gnss/vel",
                TWIST_TYPE,
                "enu",
                _ns(g.t),
                _xyz("twist.linear", _enu(g.velocity_n)),
                priority=1,
            )
        )
    if log.truth is not None:
        tr = log.truth
        n = tr.t.size
        zeros = np.zeros(n)
        out.append(
            _fix_topic(
                "/truth/fix",
                tr.t,
                tr.lat,
                tr.lon,
                tr.height_m,
                np.full(n, FIX_3D, np.int8),
                zeros,
                zeros,
                "base_link",
            )
        )
        out.append(
            _Topic(
                "/truth/vel",
                TWIST_TYPE,
                "enu",
                _ns(tr.t),
                _xyz("twist.linear", _enu(tr.velocity_n)),
                priority=2,
            )
        )
        q = quat_enu_flu_from_quat_nb(tr.quat_nb)
        out.append(
            _Topic(
                "/truth/attitude",
                QUAT_TYPE,
                "enu",
                _ns(tr.t),
                {
                    "quaternion.w": q[:, 0],
                    "quaternion.x": q[:, 1],
                    "quaternion.y": q[:, 2],
                    "quaternion.z": q[:, 3],
                },
                priority=2,
            )
        )
    if log.sensor_errors is not None:
        e = log.sensor_errors
        values = np.column_stack(
            [
                e.accel_bias_b * _FLU,
                e.accel_drift_b * _FLU,
                e.gyro_bias_b * _FLU,
                e.gyro_drift_b * _FLU,
                e.baro_dynamic_error_m,
            ]
        )
        out.append(
            _Topic(
                "/truth/sensor_errors",
                JOINT_TYPE,
                "base_link",
                _ns(e.t),
                {"position": values},
                names=SENSOR_ERROR_NAMES,
                priority=3,
            )
        )
    return out


def write_mcap(
    path: str | os.PathLike[str],
    log: FlightLog,
    sensor_variances: Mapping[str, float] | None = None,
) -> int:
    """Write a synthetic flight log as MCAP (written to a temporary file, then renamed).

    Parameters
    ----------
    path : path-like
        Output ``.mcap``.
    log : FlightLog
        Streams to write; GNSS heights must be ellipsoidal.
    sensor_variances : mapping, optional
        Per-sample variances for the message covariance fields: ``"gyro"`` (rad/s)^2,
        ``"accel"`` (m/s^2)^2, ``"baro_m2"`` m^2 (converted to Pa^2).

    Returns
    -------
    int
        Number of messages written.
    """
    topics = _topics(log, sensor_variances or {})
    datas = [
        ros2_cdr.encode(tp.msg_type, tp.frame_id, tp.stamp_ns, tp.columns, tp.names)
        for tp in topics
    ]
    stamps = np.concatenate([tp.stamp_ns for tp in topics])
    which = np.concatenate([np.full(tp.stamp_ns.size, i) for i, tp in enumerate(topics)])
    row = np.concatenate([np.arange(tp.stamp_ns.size) for tp in topics])
    prio = np.concatenate([np.full(tp.stamp_ns.size, tp.priority) for tp in topics])
    order = np.lexsort((row, which, prio, stamps))
    with atomic_output(path) as f:
        writer = Writer(f, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024)
        writer.start(profile="ros2", library=f"insreplay {__version__}")
        channels = []
        schema_ids: dict[str, int] = {}
        for tp in topics:
            if tp.msg_type not in schema_ids:
                schema_ids[tp.msg_type] = writer.register_schema(
                    name=tp.msg_type,
                    encoding="ros2msg",
                    data=ros2_cdr.MSGDEFS[tp.msg_type].encode(),
                )
            channels.append(
                writer.register_channel(
                    topic=tp.topic, message_encoding="cdr", schema_id=schema_ids[tp.msg_type]
                )
            )
        add = writer.add_message
        for i, w, r in zip(order.tolist(), which[order].tolist(), row[order].tolist(), strict=True):
            stamp = int(stamps[i])
            add(channels[w], log_time=stamp, data=datas[w][r], publish_time=stamp)
        writer.add_metadata("insreplay", {k: str(v) for k, v in log.metadata.items()})
        writer.finish()
    return int(stamps.size)


# --- reading ----------------------------------------------------------------------------------


def _collect(path: Path) -> tuple[dict[str, list[bytes]], dict[str, str], dict[str, str]]:
    """Raw message bytes per topic (file order), topic -> type, and the insreplay metadata."""
    datas: dict[str, list[bytes]] = {}
    types: dict[str, str] = {}
    meta: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic not in datas:
                    datas[channel.topic] = []
                    types[channel.topic] = schema.name if schema is not None else ""
                datas[channel.topic].append(message.data)
            for record in reader.iter_metadata():
                if record.name == "insreplay":
                    meta.update(record.metadata)
    except OSError as exc:
        raise McapFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (McapError, ValueError, EOFError, KeyError, IndexError) as exc:
        raise McapFormatError(f"{path}: not a readable MCAP file: {exc}") from None
    return datas, types, meta


def _decode(
    path: Path, topic: str, datas: dict[str, list[bytes]], types: dict[str, str], msg_type: str
) -> dict[str, np.ndarray] | None:
    if topic not in datas:
        return None
    if types[topic] != msg_type:
        raise McapFormatError(f"{path}: topic {topic} has type {types[topic]}, expected {msg_type}")
    try:
        cols = ros2_cdr.decode(msg_type, datas[topic])
    except ValueError as exc:
        raise McapFormatError(f"{path}: topic {topic}: {exc}") from None
    order = np.argsort(cols["header.stamp_ns"], kind="stable")
    return {k: np.asarray(v)[order] for k, v in cols.items()}


def _t(cols: Mapping[str, np.ndarray]) -> FloatArray:
    return cols["header.stamp_ns"].astype(np.int64) / 1e9


def _vec(cols: Mapping[str, np.ndarray], prefix: str) -> FloatArray:
    return np.column_stack([cols[f"{prefix}.{ax}"] for ax in "xyz"]).astype(float)


def _ned(v_enu: FloatArray) -> FloatArray:
    return np.stack([v_enu[:, 1], v_enu[:, 0], -v_enu[:, 2]], axis=-1)


def read_mcap(path: str | os.PathLike[str]) -> FlightLog:
    """Read an insreplay MCAP log back into a :class:`FlightLog` (FRD / NED, SI, radians).

    Raises
    ------
    McapFormatError
        The file is unreadable or a topic does not have the expected type or layout.
    """
    path = Path(path)
    datas, types, meta = _collect(path)
    imu = baro = gnss = truth = errors = None
    if (c := _decode(path, "/imu", datas, types, IMU_TYPE)) is not None:
        imu = ImuStream(
            t=_t(c),
            gyro_b=_vec(c, "angular_velocity") * _FLU,
            accel_b=_vec(c, "linear_acceleration") * _FLU,
            sample_kind="interval_average"
            if meta.get("imu_sample_kind") == "interval_average"
            else "point",
        )
    if (c := _decode(path, "/baro", datas, types, PRESSURE_TYPE)) is not None:
        baro = BaroStream(t=_t(c), pressure_pa=c["fluid_pressure"].astype(float))
    if (c := _decode(path, "/gnss/fix", datas, types, FIX_TYPE)) is not None:
        ok = c["status.status"] >= STATUS_FIX
        cov = c["position_covariance"]
        n = ok.size
        vel = np.full((n, 3), np.nan)
        if (v := _decode(path, "/gnss/vel", datas, types, TWIST_TYPE)) is not None:
            # pair each velocity with the fix of the same stamp
            idx = np.searchsorted(c["header.stamp_ns"], v["header.stamp_ns"])
            hit = (idx < n) & (c["header.stamp_ns"][np.minimum(idx, n - 1)] == v["header.stamp_ns"])
            vel[idx[hit]] = _ned(_vec(v, "twist.linear"))[hit]
        gnss = GnssStream(
            t=_t(c),
            lat=np.radians(c["latitude"]),
            lon=np.radians(c["longitude"]),
            height_m=c["altitude"].astype(float),
            velocity_n=vel,
            fix=np.where(ok, FIX_3D, FIX_NONE).astype(np.int8),
            h_acc_m=np.where(ok, np.sqrt(cov[:, 0]), np.nan),
            v_acc_m=np.where(ok, np.sqrt(cov[:, 8]), np.nan),
            speed_acc_mps=np.full(n, np.nan),
            height_datum="ellipsoid",
            latency_s=float(meta["gnss_latency_s"]) if "gnss_latency_s" in meta else None,
        )
    fix = _decode(path, "/truth/fix", datas, types, FIX_TYPE)
    vel_t = _decode(path, "/truth/vel", datas, types, TWIST_TYPE)
    att = _decode(path, "/truth/attitude", datas, types, QUAT_TYPE)
    if fix is not None and vel_t is not None and att is not None:
        if not (
            np.array_equal(fix["header.stamp_ns"], vel_t["header.stamp_ns"])
            and np.array_equal(fix["header.stamp_ns"], att["header.stamp_ns"])
        ):
            raise McapFormatError(
                f"{path}: /truth/fix, /truth/vel and /truth/attitude stamps differ"
            )
        q = np.column_stack([att[f"quaternion.{ax}"] for ax in "wxyz"]).astype(float)
        truth = NavStream(
            t=_t(fix),
            lat=np.radians(fix["latitude"]),
            lon=np.radians(fix["longitude"]),
            height_m=fix["altitude"].astype(float),
            velocity_n=_ned(_vec(vel_t, "twist.linear")),
            quat_nb=quat_nb_from_quat_enu_flu(q),
            height_datum="ellipsoid",
        )
    if (c := _decode(path, "/truth/sensor_errors", datas, types, JOINT_TYPE)) is not None:
        names = tuple(c["name"][0]) if len(c["name"]) else ()
        if names != SENSOR_ERROR_NAMES:
            raise McapFormatError(f"{path}: /truth/sensor_errors names {names} are not ours")
        p = np.asarray(c["position"], dtype=float)
        errors = SensorErrorStream(
            t=_t(c),
            accel_bias_b=p[:, 0:3] * _FLU,
            accel_drift_b=p[:, 3:6] * _FLU,
            gyro_bias_b=p[:, 6:9] * _FLU,
            gyro_drift_b=p[:, 9:12] * _FLU,
            baro_dynamic_error_m=p[:, 12],
        )
    metadata = {"source": str(path), "format": "mcap", **meta}
    return FlightLog(
        imu=imu, baro=baro, gnss=gnss, truth=truth, sensor_errors=errors, metadata=metadata
    )
