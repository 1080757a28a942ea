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
``/mag``                  sensor_msgs/msg/MagneticField        field in the body (FLU), tesla;
                                                               covariance diagonal (0: unknown)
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
from typing import Any

import numpy as np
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
    MagStream,
    NavStream,
    SensorErrorStream,
)
from replay.formats import ros2_cdr
from replay.formats.atomic import atomic_output
from replay.formats.common import (
    LogFormatError,
    ReadOptions,
    Skipped,
    clean_columns,
    file_metadata,
    nav_from_sources,
)
from replay.formats.mcap_bulk import ChannelColumns, decode_mcap, mapped_file
from replay.rotation import quat_enu_flu_from_quat_nb, quat_nb_from_quat_enu_flu

FloatArray = NDArray[np.float64]

IMU_TYPE = "sensor_msgs/msg/Imu"
PRESSURE_TYPE = "sensor_msgs/msg/FluidPressure"
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
TWIST_TYPE = "geometry_msgs/msg/TwistStamped"
QUAT_TYPE = "geometry_msgs/msg/QuaternionStamped"
JOINT_TYPE = "sensor_msgs/msg/JointState"
MAG_TYPE = ros2_cdr.MAGNETIC_FIELD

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
#: uncompressed chunk size: ~2.5 s of the paper's streams, so corruption costs at most that
_CHUNK_BYTES = 1024 * 1024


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
    if log.mag is not None:
        m = log.mag
        out.append(
            _Topic(
                "/mag",
                MAG_TYPE,
                "imu_link",
                _ns(m.t),
                {
                    **_xyz("magnetic_field", m.field_b * _FLU),
                    "magnetic_field_covariance": _diag9(
                        np.full((m.t.size, 3), sensor_variances.get("mag_t2", 0.0))
                    ),
                },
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
        ``"accel"`` (m/s^2)^2, ``"baro_m2"`` m^2 (converted to Pa^2), ``"mag_t2"`` T^2.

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
        writer = Writer(f, compression=CompressionType.ZSTD, chunk_size=_CHUNK_BYTES)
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
        # the metadata first: a file cut short keeps its spec, seed and geoid undulation
        writer.add_metadata("insreplay", {k: str(v) for k, v in log.metadata.items()})
        add = writer.add_message
        for i, w, r in zip(order.tolist(), which[order].tolist(), row[order].tolist(), strict=True):
            stamp = int(stamps[i])
            add(channels[w], log_time=stamp, data=datas[w][r], publish_time=stamp)
        writer.finish()
    return int(stamps.size)


# --- reading any ROS 2 MCAP ----------------------------------------------------------------------

#: stream -> (message type, preferred topic); the truth topics are insreplay's own
_STREAM_TYPES = {
    "imu": (IMU_TYPE, "/imu"),
    "baro": (PRESSURE_TYPE, "/baro"),
    "gnss": (FIX_TYPE, "/gnss/fix"),
    "gnss_vel": (TWIST_TYPE, "/gnss/vel"),
    "mag": (ros2_cdr.MAGNETIC_FIELD, "/mag"),
}
_TRUTH_TOPICS = {
    "/truth/fix": FIX_TYPE,
    "/truth/vel": TWIST_TYPE,
    "/truth/attitude": QUAT_TYPE,
    "/truth/sensor_errors": JOINT_TYPE,
}
_UNIX_NS = 10**17  # stamps above this (1973 on) are Unix time, not time since boot


def _choose(
    channels: list[ChannelColumns], stream: str, options: ReadOptions, path: Path
) -> ChannelColumns | None:
    """The channel of a stream: the --topic override, else the preferred name, else the largest."""
    msg_type, preferred = _STREAM_TYPES[stream]
    wanted = options.topics.get(stream)
    if wanted is not None:
        for ch in channels:
            if ch.topic == wanted:
                if ch.schema_name != msg_type:
                    raise LogFormatError(
                        f"{path}: topic {wanted} is {ch.schema_name}, "
                        f"a {stream} stream needs {msg_type}"
                    )
                return ch
        raise LogFormatError(
            f"{path}: no topic {wanted} (topics: {', '.join(sorted(c.topic for c in channels))})"
        )
    candidates = [c for c in channels if c.schema_name == msg_type and c.topic not in _TRUTH_TOPICS]
    if not candidates:
        return None
    named = [c for c in candidates if c.topic == preferred]
    return named[0] if named else max(candidates, key=lambda c: c.n_messages)


def _decoder_for(
    topic: str, schema_name: str, message_encoding: str, hint: int
) -> ros2_cdr.BulkDecoder | None:
    """The bulk decoder of a channel of a type this reader reads (CDR), else None."""
    if message_encoding == "cdr" and schema_name in ros2_cdr.MSG_TYPES:
        return ros2_cdr.BulkDecoder(schema_name, hint)
    return None


def _decode_channel(
    ch: ChannelColumns, path: Path, skipped: Skipped, stream: str
) -> dict[str, np.ndarray] | None:
    """The decoded columns of a channel; the messages that do not decode are skipped and
    counted (all of them: the channel cannot be read)."""
    decoder = ch.decoder
    if decoder is None:  # a reader's type, so not in CDR
        skipped.add(
            stream,
            f"messages in {ch.message_encoding or 'no'} encoding on {ch.topic}",
            ch.n_messages,
        )
        return None
    skipped.add(stream, "undecodable messages", decoder.n_bad)
    if decoder.n_bad and not decoder.rows:
        raise LogFormatError(f"{path}: topic {ch.topic}: {decoder.error()}")
    cols = decoder.result()
    if ch.schema_name == JOINT_TYPE:
        cols["name"] = decoder.names
    return cols


def _stamp_s(cols: Mapping[str, np.ndarray], origin_ns: int) -> FloatArray:
    return (cols["header.stamp_ns"].astype(np.int64) - origin_ns) / 1e9


def _ned(v_enu: FloatArray) -> FloatArray:
    return np.stack([v_enu[:, 1], v_enu[:, 0], -v_enu[:, 2]], axis=-1)


def _pair_velocity(t_fix: FloatArray, t_vel: FloatArray, vel: FloatArray) -> FloatArray:
    """GNSS velocity onto the fixes: the same stamp, or the nearest within half an epoch."""
    out = np.full((t_fix.size, 3), np.nan)
    if t_vel.size == 0 or t_fix.size == 0:
        return out
    k = np.clip(np.searchsorted(t_vel, t_fix), 0, t_vel.size - 1)
    k_prev = np.maximum(k - 1, 0)
    k = np.where(np.abs(t_vel[k_prev] - t_fix) < np.abs(t_vel[k] - t_fix), k_prev, k)
    half = 0.5 * float(np.median(np.diff(t_fix))) if t_fix.size > 1 else 0.05
    near = np.abs(t_vel[k] - t_fix) <= half
    out[near] = vel[k[near]]
    return out


def read_mcap(path: str | os.PathLike[str], options: ReadOptions | None = None) -> FlightLog:
    """Read an MCAP of ROS 2 messages (insreplay's own or any other) into a :class:`FlightLog`.

    Streams are chosen by message type (sensor_msgs/msg/Imu, FluidPressure, NavSatFix,
    geometry_msgs/msg/TwistStamped), preferring insreplay's topic names, then the busiest topic;
    ``options.topics`` overrides. REP-103 frames (FLU, ENU) become FRD / NED. Time is the header
    stamp; Unix-time stamps are counted from the whole second before the first one (stated in
    ``metadata["clock"]``). insreplay's ``/truth/*`` topics become ``truth`` and
    ``sensor_errors``.

    Raises
    ------
    LogFormatError
        Unreadable, not MCAP, or no message of a known type.
    """
    options = options or ReadOptions()
    path = Path(path)
    try:
        with mapped_file(path) as data:
            scan = decode_mcap(data, _decoder_for)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    channels = [c for c in scan.channels.values() if c.n_messages]
    if not channels:
        why = "; ".join(scan.errors) or "no messages"
        raise LogFormatError(f"{path}: not a readable MCAP: {why}")
    skipped = Skipped()
    skipped.add("file", "chunks that failed to decompress or check", scan.n_bad_chunks)
    skipped.add("file", "records with impossible lengths", scan.n_bad_records)
    skipped.add("file", "truncated at the end", int(scan.truncated))
    meta: dict[str, Any] = {"source": str(path), "format": "mcap", "selected": {}}
    meta |= file_metadata(scan.metadata.get("insreplay", {}), skipped)
    by_topic = {c.topic: c for c in channels}
    decoded: dict[str, dict[str, np.ndarray]] = {}
    for stream in _STREAM_TYPES:
        ch = _choose(channels, stream, options, path)
        if ch is not None and (cols := _decode_channel(ch, path, skipped, stream)) is not None:
            decoded[stream] = cols
            meta["selected"][stream] = ch.topic
    for topic, msg_type in _TRUTH_TOPICS.items():
        ch = by_topic.get(topic)
        if ch is not None and ch.schema_name == msg_type:
            cols = _decode_channel(ch, path, skipped, "truth")
            if cols is not None:
                decoded[topic] = cols
    stamps = [
        int(c["header.stamp_ns"].min()) for c in decoded.values() if c["header.stamp_ns"].size
    ]
    if not stamps:
        raise LogFormatError(
            f"{path}: no sensor_msgs Imu, FluidPressure, NavSatFix or "
            f"TwistStamped messages (topics: {', '.join(sorted(by_topic))})"
        )
    first = min(stamps)
    origin = (first // 10**9) * 10**9 if first > _UNIX_NS else 0
    meta["clock"] = (
        "header stamps (s since boot)"
        if origin == 0
        else f"header stamps in Unix time, counted from {origin // 10**9} s"
    )
    kind = "interval_average" if meta.get("imu_sample_kind") == "interval_average" else "point"
    log = FlightLog(
        imu=_imu(decoded, origin, skipped, kind),
        baro=_baro(decoded, origin, skipped),
        gnss=_gnss(decoded, origin, skipped, meta),
        mag=_mag(decoded, origin, skipped),
        truth=_truth(decoded, origin, skipped, path),
        sensor_errors=_errors(decoded, origin, skipped, path),
        metadata=meta,
    )
    meta["skipped"] = skipped.as_dict()
    return log


def _imu(decoded, origin: int, skipped: Skipped, kind: str) -> ImuStream | None:
    c = decoded.get("imu")
    if c is None:
        return None
    gyro_b, accel_b = c["angular_velocity"], c["linear_acceleration"]
    gyro_b *= _FLU  # in place: the decoded columns are the stream's
    accel_b *= _FLU
    t, cols = clean_columns(
        "imu", _stamp_s(c, origin), {"gyro_b": gyro_b, "accel_b": accel_b}, skipped
    )
    return ImuStream(t=t, sample_kind=kind, **cols)  # type: ignore[arg-type]


def _mag(decoded, origin: int, skipped: Skipped) -> MagStream | None:
    c = decoded.get("mag")
    if c is None:
        return None
    field_b = c["magnetic_field"]
    field_b *= _FLU  # tesla, FLU -> FRD, in place
    t, cols = clean_columns("mag", _stamp_s(c, origin), {"field_b": field_b}, skipped)
    return MagStream(t=t, **cols)


def _baro(decoded, origin: int, skipped: Skipped) -> BaroStream | None:
    c = decoded.get("baro")
    if c is None:
        return None
    pressure = c["fluid_pressure"][:, 0]
    t, cols = clean_columns(
        "baro", _stamp_s(c, origin), {"pressure_pa": pressure}, skipped, positive=("pressure_pa",)
    )
    return BaroStream(t=t, altitude_datum="isa_msl", **cols)


def _gnss(decoded, origin: int, skipped: Skipped, meta: dict) -> GnssStream | None:
    c = decoded.get("gnss")
    if c is None:
        return None
    ok = c["status"][:, 0] >= STATUS_FIX
    nan = np.where(ok, 1.0, np.nan)
    cov = c["covariance_diagonal"]  # position_covariance[0], [4], [8]
    known = c["status"][:, 1] != COVARIANCE_TYPE_UNKNOWN
    t = _stamp_s(c, origin)
    vel = np.full((t.size, 3), np.nan)
    if (v := decoded.get("gnss_vel")) is not None:
        order = np.argsort(v["header.stamp_ns"], kind="stable")
        vel = _pair_velocity(t, _stamp_s(v, origin)[order], _ned(v["twist.linear"])[order])
    with np.errstate(invalid="ignore"):
        h_acc = np.where(ok & known, np.sqrt(np.maximum(cov[:, 0], cov[:, 1])), np.nan)
        v_acc = np.where(ok & known, np.sqrt(cov[:, 2]), np.nan)
    t, cols = clean_columns(
        "gnss",
        t,
        {
            "lat": np.radians(c["position"][:, 0]) * nan,
            "lon": np.radians(c["position"][:, 1]) * nan,
            "height_m": c["position"][:, 2] * nan,
            "velocity_n": vel * nan[:, None],
            "fix": np.where(ok, FIX_3D, FIX_NONE).astype(np.int8),
            "h_acc_m": h_acc,
            "v_acc_m": v_acc,
            "speed_acc_mps": np.full(t.size, np.nan),
        },
        skipped,
        required=(),
    )
    latency = meta.get("gnss_latency_s")
    return GnssStream(
        t=t, height_datum="ellipsoid", latency_s=None if latency is None else float(latency), **cols
    )


def _truth(decoded, origin: int, skipped: Skipped, path: Path) -> NavStream | None:
    """The truth from ``/truth/attitude``, ``/truth/fix`` and ``/truth/vel`` (optional), each
    through the plausibility limits (:func:`clean_columns`, counted under ``"truth"``); None
    without attitude or position, or when the limits drop all of either."""
    fix, vel, att = (decoded.get(k) for k in ("/truth/fix", "/truth/vel", "/truth/attitude"))
    if fix is None or att is None:
        return None
    q = quat_nb_from_quat_enu_flu(att["quaternion"][:, [3, 0, 1, 2]])  # x y z w -> w x y z
    t, cq = clean_columns("truth", _stamp_s(att, origin), {"q": q}, skipped)
    tf, cf = clean_columns(
        "truth",
        _stamp_s(fix, origin),
        {
            "lat": np.radians(fix["position"][:, 0]),
            "lon": np.radians(fix["position"][:, 1]),
            "h": fix["position"][:, 2].copy(),
        },
        skipped,
    )
    if t.size == 0 or tf.size == 0:  # every record dropped (corrupted bytes)
        return None
    position = (tf, cf["lat"], cf["lon"], cf["h"])
    velocity = None
    if vel is not None:
        tv, cv = clean_columns(
            "truth", _stamp_s(vel, origin), {"v": _ned(vel["twist.linear"])}, skipped
        )
        velocity = (tv, cv["v"]) if tv.size else None
    same = np.array_equal(tf, t) and (velocity is None or np.array_equal(velocity[0], t))
    if same:  # our own logs: one stamp per record, no interpolation
        v = velocity[1] if velocity is not None else np.full((t.size, 3), np.nan)
        return NavStream(
            t=t,
            lat=position[1],
            lon=position[2],
            height_m=position[3],
            velocity_n=v,
            quat_nb=cq["q"],
            height_datum="ellipsoid",
        )
    return nav_from_sources(t, cq["q"], position, velocity, "ellipsoid", max_gap_s=1.0)


def _errors(decoded, origin: int, skipped: Skipped, path: Path) -> SensorErrorStream | None:
    c = decoded.get("/truth/sensor_errors")
    if c is None or not c["header.stamp_ns"].size:
        return None
    if c["name"] != SENSOR_ERROR_NAMES:  # the names of the first message
        skipped.add(
            "sensor_errors", "unknown layout of /truth/sensor_errors", c["header.stamp_ns"].size
        )
        return None
    p = c["position"]
    t, cols = clean_columns("sensor_errors", _stamp_s(c, origin), {"p": p}, skipped)
    p = cols["p"]
    return SensorErrorStream(
        t=t,
        accel_bias_b=p[:, 0:3] * _FLU,
        accel_drift_b=p[:, 3:6] * _FLU,
        gyro_bias_b=p[:, 6:9] * _FLU,
        gyro_drift_b=p[:, 9:12] * _FLU,
        baro_dynamic_error_m=p[:, 12],
    )
