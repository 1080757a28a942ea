"""Tests of the vectorised ROS 2 CDR codec against mcap_ros2's reference serializer."""

from __future__ import annotations

import io
import struct
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from replay.formats import ros2_cdr
from replay.formats.ros2_cdr import COLUMNS, MSG_TYPES, MSGDEFS, decode, decode_buffer, encode
from replay.plausibility import quiet_nans

with warnings.catch_warnings():
    # mcap_ros2.reader warns about its own import (a docstring copied from mcap_ros1.reader)
    warnings.simplefilter("ignore", DeprecationWarning)
    from mcap_ros2.reader import read_ros2_messages

JOINT_STATE = "sensor_msgs/msg/JointState"
FRAME_IDS = ("", "a", "imu_link", "base_link_imu", "gnss_антенна")  # 13 chars; multi-byte UTF-8
JOINT_NAMES = ("baro_alt", "x", "temperature_c")
INT_RANGES = {
    "status.status": (np.int8, -128, 127),
    "status.service": (np.uint16, 0, 65535),
    "position_covariance_type": (np.uint8, 0, 255),
}
SEC_MIN, SEC_MAX = -(2**31), 2**31 - 1


def _schema(msg_type: str, schema_id: int = 1) -> Schema:
    return Schema(id=schema_id, name=msg_type, encoding="ros2msg", data=MSGDEFS[msg_type].encode())


def _stamps(n: int, rng: np.random.Generator) -> np.ndarray:
    """Random int64 ns stamps over the whole int32-seconds range, edges included."""
    edges = np.array([0, -1, SEC_MIN * 10**9, (SEC_MAX + 1) * 10**9 - 1, 999_999_999, 10**9])
    lo, hi = SEC_MIN * 10**9, (SEC_MAX + 1) * 10**9
    stamps = rng.integers(lo, hi, size=n, dtype=np.int64)
    stamps[: min(n, edges.size)] = edges[: min(n, edges.size)]
    return stamps


def _floats(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    values = rng.standard_normal(shape) * 10.0 ** rng.integers(-8, 8, size=shape)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, 1.7976931348623157e308])
    mask = rng.random(shape) < 0.1
    values[mask] = rng.choice(special, size=int(mask.sum()))
    return values


def _columns(msg_type: str, n: int, rng: np.random.Generator, k: int = 0) -> dict[str, Any]:
    columns: dict[str, Any] = {}
    for path in COLUMNS[msg_type]:
        if path in INT_RANGES:
            dtype, lo, hi = INT_RANGES[path]
            columns[path] = rng.integers(lo, hi, size=n, endpoint=True).astype(dtype)
        elif path.endswith("covariance"):
            columns[path] = _floats((n, 9), rng)
        elif msg_type == JOINT_STATE:
            if path == "position":
                columns[path] = _floats((n, k), rng)
        else:
            columns[path] = _floats((n,), rng)
    return columns


def _bits(value: Any) -> np.ndarray:
    """Compare floats by bit pattern (exact, NaN == NaN, -0.0 != 0.0)."""
    arr = np.asarray(value)
    return arr.view(np.uint64) if arr.dtype == np.float64 else arr


def _assert_exact(actual: Any, expected: Any, what: str) -> None:
    a, e = np.asarray(actual), np.asarray(expected)
    if e.dtype == np.float64 or a.dtype == np.float64:
        a, e = a.astype(np.float64), e.astype(np.float64)
    assert a.shape == e.shape, (what, a.shape, e.shape)
    assert np.array_equal(_bits(a), _bits(e)), what


def _getpath(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _ros_dict(
    msg_type: str,
    columns: Mapping[str, Any],
    i: int,
    frame_id: str,
    stamp_ns: int,
    names: Sequence[str],
) -> dict[str, Any]:
    """Message i as the nested dict mcap_ros2's serializer takes."""
    sec, nanosec = divmod(int(stamp_ns), 10**9)
    msg: dict[str, Any] = {"header": {"stamp": {"sec": sec, "nanosec": nanosec}}}
    msg["header"]["frame_id"] = frame_id
    if msg_type == JOINT_STATE:
        msg["name"] = list(names)
    for path in COLUMNS[msg_type]:
        value = np.asarray(columns[path])[i] if path in columns else None
        if value is None:
            continue
        node = msg
        *parents, leaf = path.split(".")
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value.tolist()
    return msg


def _ros2_serialize(msg_type: str, messages: Sequence[dict[str, Any]]) -> list[bytes]:
    """Serialize with mcap_ros2's own writer, then read the raw message bytes back."""
    buf = io.BytesIO()
    writer = Ros2Writer(buf, compression=CompressionType.NONE)
    schema = writer.register_msgdef(msg_type, MSGDEFS[msg_type])
    for t, message in enumerate(messages):
        writer.write_message("/topic", schema, message, log_time=t, publish_time=t)
    writer.finish()
    buf.seek(0)
    return [message.data for _s, _c, message in make_reader(buf).iter_messages()]


def _expected_frame(frames: Sequence[str]) -> np.ndarray:
    return np.array(frames, dtype=object)


# --------------------------------------------------------------------------------------------------
# Schemas


def test_msgdefs_layout() -> None:
    deps = {
        "sensor_msgs/msg/Imu": [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Quaternion",
            "geometry_msgs/Vector3",
        ],
        "sensor_msgs/msg/FluidPressure": ["std_msgs/Header", "builtin_interfaces/Time"],
        "sensor_msgs/msg/NavSatFix": [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "sensor_msgs/NavSatStatus",
        ],
        "geometry_msgs/msg/TwistStamped": [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Twist",
            "geometry_msgs/Vector3",
        ],
        "geometry_msgs/msg/QuaternionStamped": [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Quaternion",
        ],
        JOINT_STATE: ["std_msgs/Header", "builtin_interfaces/Time"],
        "sensor_msgs/msg/MagneticField": [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Vector3",
        ],
    }
    assert set(MSGDEFS) == set(MSG_TYPES) == set(deps)
    for msg_type, text in MSGDEFS.items():
        lines = text.splitlines()
        assert lines[0] == "std_msgs/Header header"
        seps = [i for i, line in enumerate(lines) if line.startswith("=")]
        assert all(lines[i] == "=" * 80 for i in seps)
        assert [lines[i + 1] for i in seps] == [f"MSG: {d}" for d in deps[msg_type]]
    navsat = MSGDEFS["sensor_msgs/msg/NavSatFix"]
    for constant in (
        "int8 STATUS_NO_FIX=-1",
        "int8 STATUS_GBAS_FIX=2",
        "uint16 SERVICE_GALILEO=8",
        "uint8 COVARIANCE_TYPE_KNOWN=3",
    ):
        assert constant in navsat
    assert "int32 sec\nuint32 nanosec\n" in navsat


def test_constants_parse_in_mcap_ros2() -> None:
    msg = DecoderFactory().decoder_for("cdr", _schema("sensor_msgs/msg/NavSatFix"))
    assert msg is not None
    data = encode("sensor_msgs/msg/NavSatFix", "gps", np.array([5]), {"status.status": -1})
    assert msg(data[0]).status.status == -1


# --------------------------------------------------------------------------------------------------
# Against mcap_ros2, per message type and frame_id length


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_encode_matches_mcap_ros2(msg_type: str, frame_id: str) -> None:
    """Our bytes decode with mcap_ros2; mcap_ros2's bytes decode with ours; they are identical."""
    rng = np.random.default_rng([MSG_TYPES.index(msg_type), FRAME_IDS.index(frame_id)])
    n = 25
    names = JOINT_NAMES if msg_type == JOINT_STATE else ()
    stamps = _stamps(n, rng)
    columns = _columns(msg_type, n, rng, k=len(names))
    ours = encode(msg_type, frame_id, stamps, columns, names)
    assert len(ours) == n

    # ours -> mcap_ros2 decoder
    ros_decode = DecoderFactory().decoder_for("cdr", _schema(msg_type))
    assert ros_decode is not None
    for i, data in enumerate(ours):
        assert data[:4] == b"\x00\x01\x00\x00"
        msg = ros_decode(data)
        sec, nanosec = divmod(int(stamps[i]), 10**9)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nanosec)
        assert msg.header.frame_id == frame_id
        for path in COLUMNS[msg_type]:
            expected = np.asarray(columns[path])[i] if path in columns else np.zeros(0)
            _assert_exact(_getpath(msg, path), expected, f"{msg_type} {path} message {i}")
        if msg_type == JOINT_STATE:
            assert msg.name == list(names)

    # mcap_ros2 serializer -> ours, and byte equality
    messages = [_ros_dict(msg_type, columns, i, frame_id, stamps[i], names) for i in range(n)]
    theirs = _ros2_serialize(msg_type, messages)
    assert theirs == ours
    decoded = decode(msg_type, theirs)
    _assert_exact(decoded["header.stamp_ns"], stamps, "header.stamp_ns")
    assert decoded["header.stamp_ns"].dtype == np.int64
    assert list(decoded["header.frame_id"]) == [frame_id] * n
    for path in COLUMNS[msg_type]:
        expected = columns.get(path, np.zeros((n, 0)))
        _assert_exact(decoded[path], expected, path)
        if path in INT_RANGES:
            assert decoded[path].dtype == INT_RANGES[path][0]
    if msg_type == JOINT_STATE:
        assert decoded["name"].shape == (n, len(names))
        assert all(list(row) == list(names) for row in decoded["name"])
    extra = {"header.stamp_ns", "header.frame_id"} | (
        {"name"} if msg_type == JOINT_STATE else set()
    )
    assert set(decoded) == set(COLUMNS[msg_type]) | extra


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_missing_fields_are_zero_and_broadcast(msg_type: str) -> None:
    n = 4
    stamps = np.arange(n, dtype=np.int64) * 10**8
    columns: dict[str, Any] = {}
    for path in COLUMNS[msg_type][:2]:
        columns[path] = np.arange(9.0) if path.endswith("covariance") else 2
    if msg_type == JOINT_STATE:
        columns = {"position": [1.5, -2.5]}
    names = ("a", "bb") if msg_type == JOINT_STATE else ()
    decoded = decode(msg_type, encode(msg_type, "map", stamps, columns, names))
    for path in COLUMNS[msg_type]:
        if msg_type == JOINT_STATE:
            width = 2 if path == "position" else 0
            expected = np.broadcast_to(columns.get(path, 0.0), (n, width))
        elif path.endswith("covariance"):
            expected = np.broadcast_to(columns.get(path, 0.0), (n, 9))
        else:
            expected = np.broadcast_to(columns.get(path, 0), (n,))
        _assert_exact(decoded[path], expected, path)


# --------------------------------------------------------------------------------------------------
# Mixed layouts, chunking, padding


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_decode_mixed_frame_ids_scatters_in_order(msg_type: str) -> None:
    rng = np.random.default_rng(7)
    n_each = 700  # > one 256 KiB chunk in total for Imu
    names = JOINT_NAMES if msg_type == JOINT_STATE else ()
    datas: list[bytes] = []
    frames: list[str] = []
    stamps: list[np.ndarray] = []
    columns: list[dict[str, Any]] = []
    for frame_id in FRAME_IDS:
        s = _stamps(n_each, rng)
        c = _columns(msg_type, n_each, rng, k=len(names))
        datas += encode(msg_type, frame_id, s, c, names)
        frames += [frame_id] * n_each
        stamps.append(s)
        columns.append(c)
    order = rng.permutation(len(datas))
    decoded = decode(msg_type, [datas[i] for i in order])
    assert list(decoded["header.frame_id"]) == [frames[i] for i in order]
    _assert_exact(decoded["header.stamp_ns"], np.concatenate(stamps)[order], "stamp")
    for path in COLUMNS[msg_type]:
        if path in columns[0]:
            expected = np.concatenate([c[path] for c in columns])[order]
            _assert_exact(decoded[path], expected, path)


def test_decode_joint_state_with_different_names() -> None:
    rng = np.random.default_rng(3)
    lists = [("a", "b"), ("alpha", "beta"), ("b", "a"), ("", "ü")]
    datas: list[bytes] = []
    positions = []
    for names in lists * 3:
        pos = _floats((5, 2), rng)
        positions.append(pos)
        datas += encode(JOINT_STATE, "j", np.arange(5), {"position": pos}, names)
    decoded = decode(JOINT_STATE, datas)
    expected_names = [list(names) for names in lists * 3 for _ in range(5)]
    assert [list(row) for row in decoded["name"]] == expected_names
    _assert_exact(decoded["position"], np.concatenate(positions), "position")
    assert decoded["velocity"].shape == decoded["effort"].shape == (60, 0)


def test_decode_joint_state_velocity_and_effort() -> None:
    cols = {"position": [1.0, 2.0], "velocity": [[3.0, 4.0]] * 3, "effort": 5.0}
    datas = encode(JOINT_STATE, "", np.arange(3), cols, ("p", "q"))
    ros = DecoderFactory().decoder_for("cdr", _schema(JOINT_STATE))
    assert ros is not None
    msg = ros(datas[0])
    assert (msg.position, msg.velocity, msg.effort) == ([1.0, 2.0], [3.0, 4.0], [5.0, 5.0])
    decoded = decode(JOINT_STATE, datas)
    _assert_exact(decoded["effort"], np.full((3, 2), 5.0), "effort")


def test_decode_accepts_dds_padding_and_empty_string_without_nul() -> None:
    msg_type = "sensor_msgs/msg/FluidPressure"
    base = encode(msg_type, "baro", np.array([1, 2, 3, 4]), {"fluid_pressure": 101325.0})
    padded = [base[0], base[1] + b"\0", base[2] + b"\0\0", base[3] + b"\0\0\0"]
    decoded = decode(msg_type, padded)
    _assert_exact(decoded["fluid_pressure"], np.full(4, 101325.0), "fluid_pressure")
    with pytest.raises(ValueError, match="message 1: 4 unexpected trailing bytes"):
        decode(msg_type, [base[0], base[1] + b"\0" * 4])
    # frame_id written with length 0 (no NUL) by some serializers: 4 + 8 + 4, then align to 8
    raw = b"\x00\x01\x00\x00" + struct.pack("<iI", 7, 9) + struct.pack("<I", 0)
    raw += b"\0" * 4 + struct.pack("<dd", 1.0, 2.0)
    decoded = decode(msg_type, [raw])
    assert decoded["header.frame_id"][0] == ""
    assert decoded["header.stamp_ns"][0] == 7 * 10**9 + 9
    _assert_exact(decoded["variance"], [2.0], "variance")


def test_empty_inputs() -> None:
    for msg_type in MSG_TYPES:
        assert encode(msg_type, "x", np.array([], dtype=np.int64), {}) == []
        decoded = decode(msg_type, [])
        assert decoded["header.stamp_ns"].shape == (0,)
        assert decoded["header.frame_id"].shape == (0,)
        for path in COLUMNS[msg_type]:
            assert decoded[path].shape[0] == 0


# --------------------------------------------------------------------------------------------------
# MCAP round trip


def test_mcap_round_trip() -> None:
    rng = np.random.default_rng(11)
    n = 40
    buf = io.BytesIO()
    writer = McapWriter(buf, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library="insreplay-test")
    written: dict[str, tuple[str, str, np.ndarray, dict[str, Any], tuple[str, ...]]] = {}
    for k, msg_type in enumerate(MSG_TYPES):
        topic = f"/t{k}"
        names = JOINT_NAMES if msg_type == JOINT_STATE else ()
        frame_id = FRAME_IDS[k % len(FRAME_IDS)]
        stamps = 1_700_000_000 * 10**9 + np.sort(rng.integers(0, 10**12, size=n))
        columns = _columns(msg_type, n, rng, k=len(names))
        schema_id = writer.register_schema(msg_type, "ros2msg", MSGDEFS[msg_type].encode())
        channel_id = writer.register_channel(topic, "cdr", schema_id)
        for stamp, data in zip(
            stamps, encode(msg_type, frame_id, stamps, columns, names), strict=True
        ):
            writer.add_message(channel_id, int(stamp), data, int(stamp))
        written[topic] = (msg_type, frame_id, stamps, columns, names)
    writer.finish()
    buf.seek(0)
    got: dict[str, list[Any]] = {topic: [] for topic in written}
    for message in read_ros2_messages(buf):
        got[message.channel.topic].append(message)
    for topic, (msg_type, frame_id, stamps, columns, names) in written.items():
        assert len(got[topic]) == n
        for i, message in enumerate(got[topic]):
            ros_msg = message.ros_msg
            assert message.schema.name == msg_type
            assert message.log_time_ns == stamps[i]
            stamp = ros_msg.header.stamp.sec * 10**9 + ros_msg.header.stamp.nanosec
            assert stamp == stamps[i]
            assert ros_msg.header.frame_id == frame_id
            for path in COLUMNS[msg_type]:
                expected = np.asarray(columns[path])[i] if path in columns else np.zeros(0)
                _assert_exact(_getpath(ros_msg, path), expected, f"{topic} {path}")
            if names:
                assert ros_msg.name == list(names)


# --------------------------------------------------------------------------------------------------
# Encoder argument checks


def test_encode_rejects_bad_arguments() -> None:
    imu = "sensor_msgs/msg/Imu"
    navsat = "sensor_msgs/msg/NavSatFix"
    one = np.array([0])
    with pytest.raises(ValueError, match="unsupported message type"):
        encode("std_msgs/msg/String", "", one, {})
    with pytest.raises(ValueError, match="unknown columns"):
        encode(imu, "", one, {"orientation.q": 1.0})
    with pytest.raises(ValueError, match="does not broadcast"):
        encode(imu, "", np.arange(3), {"orientation_covariance": np.zeros((3, 8))})
    with pytest.raises(ValueError, match="outside"):
        encode(navsat, "", one, {"status.status": 128})
    with pytest.raises(ValueError, match="outside"):
        encode(navsat, "", one, {"status.service": -1})
    with pytest.raises(ValueError, match="non-integral"):
        encode(navsat, "", one, {"position_covariance_type": 1.5})
    with pytest.raises(ValueError, match="int32 seconds"):
        encode(imu, "", np.array([2**31 * 10**9]), {})
    with pytest.raises(ValueError, match="int32 seconds"):
        encode(imu, "", np.array([SEC_MIN * 10**9 - 1]), {})
    with pytest.raises(TypeError, match="integer nanoseconds"):
        encode(imu, "", np.array([1.5]), {})
    with pytest.raises(ValueError, match="1-D"):
        encode(imu, "", np.zeros((2, 2), dtype=np.int64), {})
    with pytest.raises(ValueError, match="names="):
        encode(imu, "", one, {}, names=("a",))
    with pytest.raises(ValueError, match="does not broadcast"):
        encode(JOINT_STATE, "", one, {"position": [1.0, 2.0, 3.0]}, names=("a", "b"))
    with pytest.raises(TypeError):
        encode(imu, b"imu", one, {})  # type: ignore[arg-type]


def test_stamp_split_floor_division() -> None:
    stamps = np.array([-1, -(10**9), -(10**9) - 1, 0, 10**9 - 1, 10**9])
    msgs = encode("sensor_msgs/msg/FluidPressure", "", stamps, {})
    parts = [struct.unpack_from("<iI", m, 4) for m in msgs]
    assert parts == [
        (-1, 999_999_999),
        (-1, 0),
        (-2, 999_999_999),
        (0, 0),
        (0, 999_999_999),
        (1, 0),
    ]
    _assert_exact(decode("sensor_msgs/msg/FluidPressure", msgs)["header.stamp_ns"], stamps, "t")


# --------------------------------------------------------------------------------------------------
# Corrupt input


def _valid(msg_type: str, n: int = 6, frame_id: str = "imu_link") -> list[bytes]:
    names = JOINT_NAMES if msg_type == JOINT_STATE else ()
    rng = np.random.default_rng(5)
    return encode(
        msg_type, frame_id, _stamps(n, rng), _columns(msg_type, n, rng, len(names)), names
    )


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_truncated_messages_raise_with_index(msg_type: str) -> None:
    datas = _valid(msg_type)
    full = len(datas[3])
    for cut in range(full):
        corrupt = list(datas)
        corrupt[3] = datas[3][:cut]
        with pytest.raises(ValueError, match=f"{msg_type} message 3: "):
            decode(msg_type, corrupt)


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_absurd_string_length_raises_with_index(msg_type: str) -> None:
    datas = _valid(msg_type)
    for length in (0xFFFFFFFF, 0x80000000, len(datas[2])):
        corrupt = list(datas)
        corrupt[2] = datas[2][:12] + struct.pack("<I", length) + datas[2][16:]
        with pytest.raises(ValueError, match="message 2: length"):
            decode(msg_type, corrupt)


def test_joint_state_corrupt_counts() -> None:
    datas = _valid(JOINT_STATE, frame_id="abc")  # name count at byte 4 + 8 + 4 + 4 = 20
    assert struct.unpack_from("<I", datas[0], 20) == (3,)
    for count in (0xFFFFFFFF, 1000, 4):
        corrupt = list(datas)
        corrupt[4] = datas[4][:20] + struct.pack("<I", count) + datas[4][24:]
        with pytest.raises(ValueError, match="message 4: "):
            decode(JOINT_STATE, corrupt)
    # different (valid) array lengths within one stream
    other = encode(JOINT_STATE, "abc", np.array([1]), {"position": [1.0]}, ("x",))
    with pytest.raises(ValueError, match="message 6: array lengths"):
        decode(JOINT_STATE, [*datas, *other])


def test_other_corruptions() -> None:
    imu = "sensor_msgs/msg/Imu"
    datas = _valid(imu)
    with pytest.raises(ValueError, match="message 1: encapsulation 00 00"):
        decode(imu, [datas[0], b"\x00\x00" + datas[1][2:]])
    bad_utf8 = datas[2][:16] + b"\xff" + datas[2][17:]
    with pytest.raises(ValueError, match="message 2: string is not valid UTF-8"):
        decode(imu, [*datas[:2], bad_utf8, *datas[3:]])
    with pytest.raises(ValueError, match="message 0: too short"):
        decode(imu, [b""])
    # the lowest corrupt index wins, whatever group it is in
    corrupt = list(datas)
    corrupt[5] = datas[5][:50]
    corrupt[4] = datas[4][:12] + struct.pack("<I", 10**6) + datas[4][16:]
    corrupt[1] = bad_utf8
    with pytest.raises(ValueError, match="message 1: "):
        decode(imu, corrupt)
    corrupt[1] = datas[1]
    with pytest.raises(ValueError, match="message 4: "):
        decode(imu, corrupt)
    with pytest.raises(ValueError, match="unsupported message type"):
        decode("sensor_msgs/Imu", datas)


#: a signalling NaN (exponent all ones, quiet bit clear, mantissa 1): what corrupted bytes can be
_SNAN_BITS = 0x7FF0000000000001
_QUIET_BIT = 1 << 51
_SENTINEL = 1234.5678


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_signalling_nans_decode_quiet(msg_type: str) -> None:
    """Every float of message 1 a signalling NaN: it decodes to a NaN with its quiet bit set,
    so that neither decoding nor arithmetic on the columns warns "invalid value encountered"."""
    names = JOINT_NAMES if msg_type == JOINT_STATE else ()
    n = 3
    columns: dict[str, Any] = {}
    for path in COLUMNS[msg_type]:
        if path in INT_RANGES:
            columns[path] = np.zeros(n, dtype=INT_RANGES[path][0])
        elif msg_type == JOINT_STATE:
            if path == "position":
                columns[path] = np.full((n, len(names)), _SENTINEL)
        elif path.endswith("covariance"):
            columns[path] = np.full((n, 9), _SENTINEL)
        else:
            columns[path] = np.full(n, _SENTINEL)
    datas = encode(msg_type, "imu_link", np.arange(n) * 10**7, columns, names)
    sentinel = struct.pack("<d", _SENTINEL)
    assert sentinel in datas[1]
    datas[1] = datas[1].replace(sentinel, struct.pack("<Q", _SNAN_BITS))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for got in (decode(msg_type, datas), decode_buffer(msg_type, *_as_buffer(datas))):
            floats = [got[path] for path in COLUMNS[msg_type] if got[path].dtype == np.float64]
            assert floats
            for col in floats:
                assert np.isnan(col[1]).all() and not np.isnan(col[[0, 2]]).any()
                assert (np.atleast_1d(col[1]).view(np.uint64) & _QUIET_BIT).all()
                _ = col * 2.0 + 1.0  # would warn on a signalling NaN


_FUZZ = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(
    msg_type=st.sampled_from(MSG_TYPES),
    datas=st.lists(st.binary(max_size=400), max_size=6),
)
def test_random_bytes_never_raise_anything_but_value_error(
    msg_type: str, datas: list[bytes]
) -> None:
    try:
        decode(msg_type, datas)
    except ValueError:
        pass


@_FUZZ
@given(
    msg_type=st.sampled_from(MSG_TYPES),
    frame_id=st.sampled_from(FRAME_IDS),
    edits=st.lists(
        st.tuples(st.integers(0, 400), st.integers(0, 255), st.sampled_from(["set", "cut", "ins"])),
        min_size=1,
        max_size=4,
    ),
)
def test_mutated_messages_decode_like_mcap_ros2_or_raise_value_error(
    msg_type: str, frame_id: str, edits: list[tuple[int, int, str]]
) -> None:
    """Differential fuzz: when we accept a mutated message, mcap_ros2 decodes the same values."""
    datas = _valid(msg_type, n=3, frame_id=frame_id)
    data = bytearray(datas[1])
    for pos, byte, op in edits:
        pos = min(pos, len(data))
        if op == "set" and pos < len(data):
            data[pos] = byte
        elif op == "cut":
            del data[pos:]
        else:
            data[pos:pos] = bytes([byte])
    mutated = [datas[0], bytes(data), datas[2]]
    try:
        decoded = decode(msg_type, mutated)
    except ValueError as exc:
        assert "message 1:" in str(exc)
        return
    ros_decode = DecoderFactory().decoder_for("cdr", _schema(msg_type))
    assert ros_decode is not None
    msg = ros_decode(bytes(data))
    assert decoded["header.frame_id"][1] == msg.header.frame_id
    stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert decoded["header.stamp_ns"][1] == stamp
    for path in COLUMNS[msg_type]:
        expected = np.array(_getpath(msg, path))
        if expected.dtype == np.float64:
            quiet_nans(expected)  # a mutated float may be a signalling NaN, which we make quiet
        _assert_exact(decoded[path][1], expected, path)
    if msg_type == JOINT_STATE:
        assert list(decoded["name"][1]) == msg.name


def test_module_has_no_mutable_globals() -> None:
    for name, value in vars(ros2_cdr).items():
        if name.startswith("__"):
            continue
        assert not isinstance(value, list | dict | set | np.ndarray | bytearray), name


# --------------------------------------------------------------------------------------------------
# decode_buffer: the same path as decode, from one byte buffer


def _as_buffer(
    datas: Sequence[bytes], rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Messages back to back, or (with ``rng``) scattered in shuffled slots with gaps."""
    lengths = np.array([len(d) for d in datas], dtype=np.int64)
    if rng is None:
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        return np.frombuffer(b"".join(datas), dtype=np.uint8), offsets, lengths
    slot = np.maximum(lengths, 1) + rng.integers(0, 5, size=len(datas))
    place = rng.permutation(len(datas))
    starts = np.concatenate([[0], np.cumsum(slot[place])[:-1]])
    offsets = np.empty(len(datas), dtype=np.int64)
    offsets[place] = starts + 3
    buf = rng.integers(0, 256, size=int(slot.sum()) + 3, dtype=np.uint8)
    for data, off in zip(datas, offsets.tolist(), strict=True):
        buf[off : off + len(data)] = np.frombuffer(data, dtype=np.uint8)
    return buf, offsets, lengths


def _assert_same_columns(got: Mapping[str, np.ndarray], want: Mapping[str, np.ndarray]) -> None:
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
        if value.dtype == object:
            assert got[key].tolist() == value.tolist(), key
        else:
            assert np.array_equal(_bits(got[key]), _bits(value)), key


def _outcome(fn: Any, *args: Any) -> tuple[str, Any]:
    try:
        return "ok", fn(*args)
    except ValueError as exc:
        return "error", str(exc)


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_decode_buffer_matches_decode(msg_type: str) -> None:
    rng = np.random.default_rng([42, MSG_TYPES.index(msg_type)])
    names = JOINT_NAMES if msg_type == JOINT_STATE else ()
    datas: list[bytes] = []
    for frame_id in FRAME_IDS:
        n = 300
        datas += encode(
            msg_type, frame_id, _stamps(n, rng), _columns(msg_type, n, rng, len(names)), names
        )
    if msg_type == "sensor_msgs/msg/FluidPressure":  # DDS padding: other lengths, same layout
        datas[5] += b"\0\0"
    datas = [datas[i] for i in rng.permutation(len(datas))]
    want = decode(msg_type, datas)
    for scatter in (None, rng):
        buf, offsets, lengths = _as_buffer(datas, scatter)
        _assert_same_columns(decode_buffer(msg_type, buf, offsets, lengths), want)
    # one layout back to back: the zero-copy path
    same = encode(msg_type, "imu", np.arange(1000), {}, names)
    buf, offsets, lengths = _as_buffer(same)
    _assert_same_columns(decode_buffer(msg_type, buf, offsets, lengths), decode(msg_type, same))
    _assert_same_columns(
        decode_buffer(msg_type, buf.tobytes(), offsets.astype(np.uint32), lengths),
        decode(msg_type, same),
    )
    _assert_same_columns(
        decode_buffer(msg_type, buf[:0], offsets[:0], lengths[:0]), decode(msg_type, [])
    )


@pytest.mark.parametrize("msg_type", MSG_TYPES)
def test_decode_buffer_errors_match_decode(msg_type: str) -> None:
    datas = _valid(msg_type)
    cases: list[list[bytes]] = []
    for cut in (0, 3, 15, len(datas[3]) - 1):
        cases.append([*datas[:3], datas[3][:cut], *datas[4:]])
    for length in (0xFFFFFFFF, len(datas[2])):
        cases.append([*datas[:2], datas[2][:12] + struct.pack("<I", length) + datas[2][16:]])
    cases.append([datas[0], b"\x00\x00" + datas[1][2:], *datas[2:]])
    cases.append([*datas[:4], datas[4] + b"\0" * 4])
    if msg_type == JOINT_STATE:
        other = encode(JOINT_STATE, "abc", np.array([1]), {"position": [1.0]}, ("x",))
        cases.append([*datas, *other])
    else:
        cases.append([*datas[:2], datas[2][:16] + b"\xff" + datas[2][17:], *datas[3:]])
    rng = np.random.default_rng(9)
    for case in cases:
        kind, want = _outcome(decode, msg_type, case)
        assert kind == "error"
        for scatter in (None, rng):
            assert _outcome(decode_buffer, msg_type, *_as_buffer(case, scatter)) == (kind, want)


def test_decode_buffer_rejects_bad_arguments() -> None:
    imu = "sensor_msgs/msg/Imu"
    datas = _valid(imu, n=3)
    buf, offsets, lengths = _as_buffer(datas)
    with pytest.raises(ValueError, match="unsupported message type"):
        decode_buffer("x/msg/Y", buf, offsets, lengths)
    bad_calls: list[tuple[Any, Any, Any]] = [
        (buf.view(np.int8), offsets, lengths),
        (buf.reshape(3, -1), offsets, lengths),
        ("text", offsets, lengths),
        (buf, offsets[:2], lengths),
        (buf, offsets.astype(float), lengths),
        (buf, -offsets - 1, lengths),
        (buf, offsets + 1, lengths),
        (buf, offsets, lengths.reshape(3, 1)),
        (buf, offsets, np.array([2**64 - 1] * 3, dtype=np.uint64)),
    ]
    for args in bad_calls:
        with pytest.raises(ValueError):
            decode_buffer(imu, *args)


@_FUZZ
@given(
    msg_type=st.sampled_from(MSG_TYPES),
    edits=st.lists(
        st.tuples(st.integers(0, 5), st.integers(0, 400), st.integers(0, 255)),
        max_size=4,
    ),
    scatter=st.booleans(),
)
def test_decode_buffer_fuzz_matches_decode(
    msg_type: str, edits: list[tuple[int, int, int]], scatter: bool
) -> None:
    datas = [bytearray(d) for d in _valid(msg_type, n=6)]
    for which, pos, byte in edits:
        data = datas[which]
        if pos < len(data):
            data[pos] = byte
        else:
            del data[pos % (len(data) + 1) :]
    messages = [bytes(d) for d in datas]
    want = _outcome(decode, msg_type, messages)
    got = _outcome(
        decode_buffer,
        msg_type,
        *_as_buffer(messages, np.random.default_rng(1) if scatter else None),
    )
    assert got[0] == want[0]
    if want[0] == "ok":
        _assert_same_columns(got[1], want[1])
    else:
        assert got[1] == want[1]
