"""Tests of ``replay.formats.mavlink_bulk``: the vectorised tlog encoder and bulk decoder.

The reference throughout is pymavlink (``ardupilotmega`` MAVLink 2.0 dialect): its packer for
byte-exact frames, its parser and ``mavutil`` tlog reader for decoded values.
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from replay.formats.mavlink_bulk import MavBatch, TlogScan, decode_tlog, encode_tlog

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
T0_US = 1_700_000_000_000_000  # 2023-11-14, µs since the Unix epoch
HEADER_NAMES = ("record_time_us", "sysid", "compid", "seq")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _pymavlink_v20() -> Iterator[None]:
    """Make ``mavutil`` use the MAVLink 2.0 dialect, restoring its global state afterwards.

    ``mavutil`` picks the v1.0 dialect (no extension fields, no ids > 255) unless the
    environment variable MAVLINK20 is set, and sets that variable itself, for the whole
    process, the first time it reads a MAVLink 2 frame.
    """
    saved_env = os.environ.get("MAVLINK20")
    saved_module, saved_dialect = mavutil.mavlink, mavutil.current_dialect
    os.environ["MAVLINK20"] = "1"
    try:
        yield
    finally:
        if saved_env is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = saved_env
        mavutil.mavlink, mavutil.current_dialect = saved_module, saved_dialect


def _read_mavutil(path: Path) -> list:
    """Every message pymavlink's tlog reader returns (BAD_DATA included)."""
    with _pymavlink_v20():
        conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        try:
            out = []
            while (msg := conn.recv_match(blocking=False)) is not None:
                out.append(msg)
        finally:
            conn.close()
    return out


def _records(data: bytes) -> list[tuple[int, bytes]]:
    """Split a well-formed tlog into (record time µs, frame bytes), plain Python."""
    out = []
    p = 0
    while p < len(data):
        (t,) = struct.unpack(">Q", data[p : p + 8])
        magic, plen = data[p + 8], data[p + 9]
        if magic == 0xFD:
            size = 10 + plen + 2 + (13 if data[p + 10] & 1 else 0)
        else:
            size = 6 + plen + 2
        out.append((t, data[p + 8 : p + 8 + size]))
        p += 8 + size
    assert p == len(data)
    return out


def _tlog(records: list[tuple[int, bytes]]) -> bytes:
    return b"".join(struct.pack(">Q", t) + frame for t, frame in records)


def _as_pymavlink(value: object) -> object:
    """A numpy field value as pymavlink's decoder would give it."""
    if isinstance(value, bytes):
        return value.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def _same(ours: object, theirs: object) -> bool:
    if isinstance(ours, float) and isinstance(theirs, float):
        return ours == theirs or (np.isnan(ours) and np.isnan(theirs))
    if isinstance(ours, list) and isinstance(theirs, list):
        return len(ours) == len(theirs) and all(
            _same(a, b) for a, b in zip(ours, theirs, strict=True)
        )
    return ours == theirs and type(ours) is type(theirs)


def _payload_names(arr: np.ndarray) -> list[str]:
    """Payload field names of a decoded array (the four header fields come first)."""
    return list(arr.dtype.names[len(HEADER_NAMES) :])


def _header(arr: np.ndarray, base: str) -> str:
    """Name of a header field in a decoded array (``mav_`` prefixed on a clash)."""
    name = base
    while "mav_" + name in arr.dtype.names:
        name = "mav_" + name
    return name


def _mixed_batches(rng: np.random.Generator) -> list[MavBatch]:
    """Nine message types, ~480 rows, record-time ties within and across batches."""

    def times(n: int) -> np.ndarray:  # unsorted, many ties (1 ms grid over 0.2 s)
        return T0_US + rng.integers(0, 200, n) * 1000

    def f32(n: int, scale: float = 1.0, shape: tuple[int, ...] = ()) -> np.ndarray:
        return (rng.normal(size=(n, *shape)) * scale).astype(np.float32)

    def ints(n: int, dtype: type, low: int | None = None) -> np.ndarray:
        info = np.iinfo(dtype)
        lo = info.min if low is None else low
        return rng.integers(lo, info.max, n, dtype=dtype, endpoint=True)

    n_imu = 300
    imu = {
        "time_usec": ints(n_imu, np.uint64),
        **{k: f32(n_imu, 9.8) for k in ("xacc", "yacc", "zacc")},
        **{k: f32(n_imu, 0.5) for k in ("xgyro", "ygyro", "zgyro")},
        **{k: f32(n_imu, 0.3) for k in ("xmag", "ymag", "zmag")},
        "abs_pressure": (1013.25 + f32(n_imu, 5.0)).astype(np.float32),
        "diff_pressure": f32(n_imu, 0.1),
        "pressure_alt": f32(n_imu, 100.0),
        "temperature": f32(n_imu, 10.0),
        "fields_updated": ints(n_imu, np.uint16),
        "id": ints(n_imu, np.uint8),
    }
    for key in ("fields_updated", "id", "temperature"):  # trailing zeros on every 5th row
        imu[key][::5] = 0
    batches = [
        MavBatch("HIGHRES_IMU", times(n_imu), imu, priority=1),
        MavBatch(
            "SCALED_PRESSURE",
            times(40),
            {
                "time_boot_ms": ints(40, np.uint32),
                "press_abs": f32(40, 1000.0),
                "press_diff": f32(40),
                "temperature": ints(40, np.int16),
                "temperature_press_diff": ints(40, np.int16),
            },
        ),
        MavBatch(
            "GPS_RAW_INT",
            times(30),
            {
                "time_usec": ints(30, np.uint64),
                "fix_type": 3,
                "lat": ints(30, np.int32),
                "lon": ints(30, np.int32),
                "alt": ints(30, np.int32),
                "eph": ints(30, np.uint16),
                "epv": ints(30, np.uint16),
                "vel": ints(30, np.uint16),
                "cog": ints(30, np.uint16),
                "satellites_visible": ints(30, np.uint8),
                "alt_ellipsoid": ints(30, np.int32),
                "h_acc": ints(30, np.uint32),
                "v_acc": ints(30, np.uint32),
                "vel_acc": ints(30, np.uint32),
                "hdg_acc": ints(30, np.uint32),
                "yaw": ints(30, np.uint16),
            },
            priority=-1,
        ),
        MavBatch(
            "GPS_INPUT",
            times(30),
            {
                "time_usec": ints(30, np.uint64),
                "gps_id": 1,
                "ignore_flags": ints(30, np.uint16),
                "time_week_ms": ints(30, np.uint32),
                "time_week": 2290,
                "fix_type": 3,
                "lat": ints(30, np.int32),
                "lon": ints(30, np.int32),
                "alt": f32(30, 100.0),
                "hdop": f32(30),
                "vdop": f32(30),
                "vn": f32(30),
                "ve": f32(30),
                "vd": f32(30),
                "speed_accuracy": f32(30),
                "horiz_accuracy": f32(30),
                "vert_accuracy": f32(30),
                "satellites_visible": 12,
                "yaw": ints(30, np.uint16),
            },
        ),
        MavBatch(
            "SIM_STATE",
            times(30),
            {
                **{
                    k: f32(30)
                    for k in (
                        "q1 q2 q3 q4 roll pitch yaw xacc yacc zacc xgyro ygyro zgyro "
                        "lat lon alt std_dev_horz std_dev_vert vn ve vd"
                    ).split()
                },
                "lat_int": ints(30, np.int32),
                "lon_int": ints(30, np.int32),
            },
        ),
        MavBatch(
            "DEBUG_VECT",
            times(20),
            {
                "name": np.array(["abcdefghij"[: k % 11] for k in range(20)]),
                "time_usec": ints(20, np.uint64),
                "x": f32(20),
                "y": f32(20),
                "z": f32(20),
            },
        ),
        MavBatch(
            "STATUSTEXT",
            times(5),
            {
                "severity": np.arange(5, dtype=np.uint8),
                "text": [b"", "hello", "x" * 50, b"EKF3 IMU0 is using GPS", "a\x00b"],
                "id": np.array([0, 0, 7, 0, 1]),
                "chunk_seq": 0,
            },
        ),
        MavBatch(
            "HEARTBEAT",
            times(10),
            {
                "type": 2,
                "autopilot": 3,
                "base_mode": ints(10, np.uint8),
                "custom_mode": ints(10, np.uint32),
                "system_status": 4,
                "mavlink_version": 3,
            },
            priority=2,
        ),
        MavBatch(
            "SYSTEM_TIME",
            times(10),
            {"time_unix_usec": ints(10, np.uint64), "time_boot_ms": ints(10, np.uint32)},
        ),
    ]
    return batches


def _expected_order(batches: list[MavBatch]) -> list[tuple[int, int]]:
    """(batch index, row index) in tlog order, from the documented tie rule."""
    keys = [
        (int(t), b.priority, k, i)
        for k, b in enumerate(batches)
        for i, t in enumerate(b.record_time_us)
    ]
    return [(k, i) for _, _, k, i in sorted(keys)]


def _field_value(batch: MavBatch, name: str, row: int, dtype: np.dtype) -> object:
    """The value of one field of one row as the encoder must have written it."""
    if name not in batch.fields:
        return np.zeros((), dtype)[()]
    value = batch.fields[name]
    if isinstance(value, str | bytes):
        value = [value] * batch.record_time_us.size
    elif np.ndim(value) == 0:
        value = np.full(batch.record_time_us.size, value)
    item = value[row]
    if dtype.kind == "S":
        return item.encode() if isinstance(item, str) else bytes(item)
    base, shape = dtype.subdtype if dtype.subdtype else (dtype, ())
    return np.asarray(item).astype(base).reshape(shape)[()] if shape else base.type(item)


def _pymavlink_message(name: str, values: dict[str, object]):
    """A pymavlink message object of ``name`` with numpy field values."""
    cls = next(c for c in mavlink2.mavlink_map.values() if c.msgname == name)
    kwargs = {}
    for field in cls.fieldnames:
        v = values[field]
        if isinstance(v, bytes):
            kwargs[field] = v
        elif isinstance(v, np.ndarray):
            kwargs[field] = v.tolist()
        else:
            kwargs[field] = v.item()
    return cls(**kwargs)


@pytest.fixture(scope="module")
def dtypes() -> dict[str, np.dtype]:
    """Decoded dtype of every message type of the mixed batches."""
    names = [b.name for b in _mixed_batches(np.random.default_rng(0))]
    data = encode_tlog([MavBatch(n, [0]) for n in names])
    return {n: a.dtype for n, a in decode_tlog(data).messages.items()}


@pytest.fixture(scope="module")
def mixed() -> tuple[list[MavBatch], bytes, TlogScan]:
    batches = _mixed_batches(np.random.default_rng(20240611))
    data = encode_tlog(batches, sysid=42, compid=7)
    return batches, data, decode_tlog(data)


def _small_tlog() -> tuple[bytes, int]:
    """A valid tlog of 24 frames: MAVLink 2 (one signed) and MAVLink 1; returns (data, n)."""
    rng = np.random.default_rng(7)
    n = 20
    data = encode_tlog(
        [
            MavBatch(
                "ATTITUDE",
                T0_US + np.arange(n) * 10_000,
                {"time_boot_ms": np.arange(n) * 10, "roll": rng.normal(size=n).astype(np.float32)},
            ),
            MavBatch("STATUSTEXT", [T0_US + 5], {"severity": 6, "text": "small"}),
        ]
    )
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    v1 = [
        mavlink2.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3).pack(mav, force_mavlink1=True),
        mavlink2.MAVLink_system_time_message(123456789, 777).pack(mav, force_mavlink1=True),
    ]
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    signed = mavlink2.MAVLink_system_time_message(987654321, 888).pack(mav)
    records = _records(data)
    records[3:3] = [(T0_US + 20_001, v1[0]), (T0_US + 20_002, signed)]
    records.append((T0_US + 10**6, v1[1]))
    return _tlog(records), len(records)


# --------------------------------------------------------------------------------------------
# encoder
# --------------------------------------------------------------------------------------------
def test_encoder_bytes_equal_pymavlink_packer(mixed, dtypes):
    """Every frame equals pymavlink's ``pack`` of the same values, seq and ids."""
    batches, data, _ = mixed
    mav = mavlink2.MAVLink(None, srcSystem=42, srcComponent=7)
    expected = []
    for k, (bi, row) in enumerate(_expected_order(batches)):
        batch = batches[bi]
        dtype = dtypes[batch.name]
        names = _payload_names(np.zeros(0, dtype))
        values = {f: _field_value(batch, f, row, dtype.fields[f][0]) for f in names}
        mav.seq = k % 256
        frame = _pymavlink_message(batch.name, values).pack(mav)
        expected.append((int(batch.record_time_us[row]), frame))
    assert data == _tlog(expected)


def test_round_trip_values_order_seq(mixed):
    batches, _, scan = mixed
    order = _expected_order(batches)
    assert scan.n_frames == len(order) > 256
    assert (scan.n_bad_crc, scan.n_unknown_id, scan.n_garbage_bytes) == (0, 0, 0)
    assert (scan.n_truncated, scan.n_mavlink1) == (0, 0)
    assert sorted(scan.messages) == sorted({b.name for b in batches})
    cursor = Counter()
    for k, (bi, row) in enumerate(order):
        batch = batches[bi]
        arr = scan.messages[batch.name]
        got = arr[cursor[batch.name]]
        cursor[batch.name] += 1
        assert got[_header(arr, "record_time_us")] == batch.record_time_us[row]
        assert got[_header(arr, "seq")] == k % 256
        assert (got[_header(arr, "sysid")], got[_header(arr, "compid")]) == (42, 7)
        for name in _payload_names(arr):
            want = _field_value(batch, name, row, arr.dtype.fields[name][0])
            np.testing.assert_array_equal(got[name], want, err_msg=f"{batch.name}.{name}")
    assert all(cursor[name] == len(arr) for name, arr in scan.messages.items())
    times = np.concatenate([a["record_time_us"] for a in scan.messages.values()])
    assert times.dtype == np.int64


def test_pymavlink_reads_encoded_tlog(mixed, dtypes, tmp_path):
    batches, data, _ = mixed
    path = tmp_path / "mixed.tlog"
    path.write_bytes(data)
    msgs = _read_mavutil(path)
    order = _expected_order(batches)
    assert [m.get_type() for m in msgs] == [batches[bi].name for bi, _ in order]
    for k, (msg, (bi, row)) in enumerate(zip(msgs, order, strict=True)):
        batch = batches[bi]
        t_us = int(batch.record_time_us[row])
        assert msg._timestamp == t_us * 1.0e-6  # pymavlink: float seconds, tusec * 1e-6
        assert (msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()) == (k % 256, 42, 7)
        for name in msg.fieldnames:
            want = _as_pymavlink(_field_value(batch, name, row, dtypes[batch.name].fields[name][0]))
            assert _same(want, getattr(msg, name)), (batch.name, name, want, getattr(msg, name))


def test_trailing_zeros_are_stripped_and_padded_back():
    imu = MavBatch(
        "HIGHRES_IMU",
        T0_US + np.arange(5),
        {
            "time_usec": np.array([0, 1, 0, 0, 0], dtype=np.uint64),
            "xacc": np.array([0, 0, 1.5, 0, 0], dtype=np.float32),
            "id": np.array([0, 0, 0, 3, 0]),
            "fields_updated": np.array([0, 0, 0, 0, 0x100]),
        },
    )
    gps = MavBatch("GPS_RAW_INT", [T0_US + 9], {"lat": -1, "fix_type": 3})  # no extensions
    data = encode_tlog([imu, gps])
    records = _records(data)
    # all-zero row keeps one byte; time_usec=1 is one byte (LE); xacc ends at byte 12;
    # id is the last byte (63); fields_updated=0x100 has its high byte at 62; GPS_RAW_INT
    # ends at fix_type (byte 28, uint8 fields go last in wire order), shorter than its base
    # length of 30 bytes and without the extensions
    assert [frame[1] for _, frame in records] == [1, 1, 12, 63, 62, 29]
    mav = mavlink2.MAVLink(None)
    parsed = [mav.parse_buffer(frame)[0] for _, frame in records]
    assert [m.get_type() for m in parsed] == ["HIGHRES_IMU"] * 5 + ["GPS_RAW_INT"]
    assert [m.time_usec for m in parsed[:5]] == [0, 1, 0, 0, 0]
    assert [m.xacc for m in parsed[:5]] == [0.0, 0.0, 1.5, 0.0, 0.0]
    assert [m.id for m in parsed[:5]] == [0, 0, 0, 3, 0]
    assert (parsed[5].lat, parsed[5].fix_type, parsed[5].alt_ellipsoid) == (-1, 3, 0)
    scan = decode_tlog(data)
    assert scan.n_frames == 6
    got = scan.messages["HIGHRES_IMU"]
    np.testing.assert_array_equal(got["time_usec"], [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(got["xacc"], [0, 0, 1.5, 0, 0])
    np.testing.assert_array_equal(got["id"], [0, 0, 0, 3, 0])
    np.testing.assert_array_equal(got["fields_updated"], [0, 0, 0, 0, 0x100])
    for name in ("yacc", "temperature", "pressure_alt"):
        np.testing.assert_array_equal(got[name], 0)
    g = scan.messages["GPS_RAW_INT"][0]
    assert (g["lat"], g["fix_type"], g["h_acc"], g["yaw"]) == (-1, 3, 0, 0)


def test_header_field_renamed_on_clash():
    """MISSION_ITEM has a payload field ``seq``: the header one is then ``mav_seq``."""
    batches = [
        MavBatch("HEARTBEAT", [0]),
        MavBatch("MISSION_ITEM", [1, 2], {"seq": [7, 8], "x": 47.5, "command": 16}),
    ]
    got = decode_tlog(encode_tlog(batches)).messages["MISSION_ITEM"]
    assert got.dtype.names[:5] == ("record_time_us", "sysid", "compid", "mav_seq", "param1")
    assert got["seq"].tolist() == [7, 8] and got["mav_seq"].tolist() == [1, 2]
    assert got["x"].tolist() == [47.5, 47.5] and got["command"].tolist() == [16, 16]


def test_tie_rule_and_seq_wrap():
    a = MavBatch("SYSTEM_TIME", [5, 5, 7], {"time_boot_ms": [1, 2, 3]}, priority=1)
    b = MavBatch("HEARTBEAT", [5, 7], {"custom_mode": [10, 11]})
    c = MavBatch("SYSTEM_TIME", [5], {"time_boot_ms": [4]})
    scan = decode_tlog(encode_tlog([a, b, c]))
    # t=5: priority 0 first (b before c: batch order), then a's rows; t=7: b, then a
    st_ = scan.messages["SYSTEM_TIME"]
    hb = scan.messages["HEARTBEAT"]
    assert st_["time_boot_ms"].tolist() == [4, 1, 2, 3]
    assert st_["seq"].tolist() == [1, 2, 3, 5]
    assert hb["custom_mode"].tolist() == [10, 11] and hb["seq"].tolist() == [0, 4]
    assert st_["record_time_us"].tolist() == [5, 5, 5, 7]

    n = 600
    rows = MavBatch("SYSTEM_TIME", np.arange(n)[::-1].copy(), {"time_boot_ms": np.arange(n)})
    got = decode_tlog(encode_tlog([rows], sysid=255, compid=0)).messages["SYSTEM_TIME"]
    np.testing.assert_array_equal(got["seq"], np.arange(n) % 256)
    np.testing.assert_array_equal(got["time_boot_ms"], np.arange(n)[::-1])
    np.testing.assert_array_equal(got["record_time_us"], np.arange(n))
    assert set(got["sysid"].tolist()) == {255} and set(got["compid"].tolist()) == {0}


def test_encoder_input_checks():
    with pytest.raises(ValueError, match="unknown MAVLink message"):
        MavBatch("NOT_A_MESSAGE", [0])
    with pytest.raises(ValueError, match="no field"):
        MavBatch("ATTITUDE", [0], {"rol": 1.0})
    with pytest.raises(TypeError):
        MavBatch("ATTITUDE", [0.5])
    with pytest.raises(ValueError):
        MavBatch("ATTITUDE", [-1])
    with pytest.raises(ValueError, match="range"):
        encode_tlog([MavBatch("HEARTBEAT", [0], {"type": 256})])
    with pytest.raises(ValueError, match="char"):
        encode_tlog([MavBatch("DEBUG_VECT", [0], {"name": "eleven chars"})])
    with pytest.raises(ValueError, match="broadcast"):
        encode_tlog([MavBatch("ATTITUDE", [0, 1], {"roll": [1.0, 2.0, 3.0]})])
    with pytest.raises(ValueError):
        encode_tlog([MavBatch("ATTITUDE", [0])], sysid=256)
    assert encode_tlog([]) == b"" and encode_tlog([MavBatch("ATTITUDE", [])]) == b""
    # floats for integer fields are rounded; array fields broadcast from (k,)
    scan = decode_tlog(
        encode_tlog(
            [
                MavBatch("GPS_RAW_INT", [0, 1], {"lat": [473977418.4, -1.6]}),
                MavBatch("SERVO_OUTPUT_RAW", [2], {"servo1_raw": 1500}),
                MavBatch("HIL_ACTUATOR_CONTROLS", [3, 4], {"controls": np.arange(16) / 8}),
            ]
        )
    )
    assert scan.messages["GPS_RAW_INT"]["lat"].tolist() == [473977418, -2]
    # char fields from arrays of bytes or of objects
    for names in (np.array([b"a", b"bc"]), np.array(["a", b"bc"], dtype=object)):
        got = decode_tlog(encode_tlog([MavBatch("DEBUG_VECT", [0, 1], {"name": names})]))
        assert got.messages["DEBUG_VECT"]["name"].tolist() == [b"a", b"bc"]
    np.testing.assert_array_equal(
        scan.messages["HIL_ACTUATOR_CONTROLS"]["controls"], np.tile(np.arange(16) / 8, (2, 1))
    )


# --------------------------------------------------------------------------------------------
# decoder robustness
# --------------------------------------------------------------------------------------------
def _values(scan: TlogScan) -> dict[str, list]:
    return {k: v.tolist() for k, v in scan.messages.items()}


def test_garbage_between_records(mixed):
    _, data, clean = mixed
    rng = np.random.default_rng(3)
    records = _records(data)
    no_magic = np.setdiff1d(np.arange(256), [0xFD, 0xFE]).astype(np.uint8)
    pieces = []
    inserted = 0
    for k, (t, frame) in enumerate(records):
        # before the first record, and on both sides of records 37, 74, ... (a good frame
        # followed by garbage is believed for its record time, near the last good one's)
        if k % 37 == 0 or (k > 37 and k % 37 == 1):
            junk = rng.choice(no_magic, size=int(rng.integers(1, 60))).tobytes()
            pieces.append(junk)
            inserted += len(junk)
        pieces.append(struct.pack(">Q", t) + frame)
    tail = rng.choice(no_magic, size=25).tobytes()
    scan = decode_tlog(b"".join(pieces) + tail)
    assert scan.n_garbage_bytes == inserted + len(tail)
    assert (scan.n_frames, scan.n_bad_crc, scan.n_truncated) == (clean.n_frames, 0, 0)
    assert _values(scan) == _values(clean)

    # garbage full of magic bytes and plausible header bytes: every good frame is still found
    pieces = []
    inserted = 0
    for k, (t, frame) in enumerate(records):
        if k % 23 == 5:
            junk = rng.choice(np.array([0xFD, 0xFE, 0x00, 0x01, 0x21], np.uint8), size=40)
            junk = junk.tobytes() + rng.integers(0, 256, 30, dtype=np.uint8).tobytes()
            pieces.append(junk)
            inserted += len(junk)
        pieces.append(struct.pack(">Q", t) + frame)
    scan = decode_tlog(np.frombuffer(b"".join(pieces), dtype=np.uint8))
    assert (scan.n_frames, scan.n_truncated) == (clean.n_frames, 0)
    assert _values(scan) == _values(clean)
    # whatever was not called garbage was taken as whole (>= 16-byte) bad/unknown records
    not_garbage = inserted - scan.n_garbage_bytes
    assert not_garbage >= 16 * (scan.n_bad_crc + scan.n_unknown_id) >= 0


def test_truncated_last_record(mixed):
    _, data, clean = mixed
    last = len(_records(data)[-1][1]) + 8
    for cut in (1, 3, 8, last - 9, last - 10, last - 12):  # in crc, payload, header, time
        scan = decode_tlog(data[:-cut])
        assert (scan.n_frames, scan.n_truncated) == (clean.n_frames - 1, 1), cut
        assert (scan.n_garbage_bytes, scan.n_bad_crc, scan.n_unknown_id) == (0, 0, 0), cut
    empty = decode_tlog(b"")
    assert (empty.n_frames, empty.n_truncated, empty.messages) == (0, 0, {})
    assert decode_tlog(data[:5]).n_truncated == 1


def test_flipped_byte_fails_crc(mixed):
    _, data, clean = mixed
    records = _records(data)
    start = sum(8 + len(f) for _, f in records[:10])
    for offset in (8 + 10 + 2, 8 + len(records[10][1]) - 1):  # payload byte, crc byte
        bad = bytearray(data)
        bad[start + offset] ^= 0x40
        scan = decode_tlog(bytes(bad))
        assert (scan.n_frames, scan.n_bad_crc) == (clean.n_frames - 1, 1)
        assert (scan.n_garbage_bytes, scan.n_truncated) == (0, 0)
        name = mavlink2.mavlink_map[records[10][1][7]].msgname
        want = {k: v for k, v in _values(clean).items()}
        lost = sum(1 for _, f in records[:10] if f[7] == records[10][1][7])
        want[name] = want[name][:lost] + want[name][lost + 1 :]
        if not want[name]:
            del want[name]
        assert _values(scan) == want


def test_unknown_message_id(mixed):
    _, data, clean = mixed
    records = _records(data)
    payload = b"\x01\x02\x03\x04"
    unknown = bytes([0xFD, len(payload), 0, 0, 9, 1, 1, 0xDE, 0xBC, 0x0A]) + payload + b"\x12\x34"
    assert 0x0ABCDE not in mavlink2.mavlink_map
    records[50:50] = [(T0_US, unknown)]
    scan = decode_tlog(_tlog(records))
    assert (scan.n_frames, scan.n_unknown_id, scan.n_garbage_bytes) == (clean.n_frames, 1, 0)
    assert _values(scan) == _values(clean)


def test_mavlink1_and_signed_frames(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=4)
    mav.seq = 17
    hb = mavlink2.MAVLink_heartbeat_message(1, 3, 89, 123456, 4, 3).pack(mav, force_mavlink1=True)
    att = mavlink2.MAVLink_attitude_message(1000, 0.1, -0.2, 3.0, 0.01, 0.02, 0.03)
    att1 = att.pack(mav, force_mavlink1=True)
    # a MAVLink 1 GPS_RAW_INT with only the base fields (30 bytes, no extensions)
    base = struct.pack("<QiiiHHHHBB", 123, 473977418, 85455939, 500000, 90, 100, 250, 18000, 3, 11)
    head = bytes([0xFE, len(base), 18, 3, 4, 24])
    crc = mavlink2.x25crc(head[1:] + base)
    crc.accumulate(bytes([mavlink2.MAVLink_gps_raw_int_message.crc_extra]))
    gps1 = head + base + struct.pack("<H", crc.crc)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 2
    mav.signing.timestamp = 1234
    signed = att.pack(mav)
    assert signed[2] & 1 and len(signed) == 10 + signed[1] + 2 + 13
    data = _tlog([(T0_US + 1, hb), (T0_US + 2, att1), (T0_US + 3, gps1), (T0_US + 4, signed)])
    scan = decode_tlog(data)
    assert (scan.n_frames, scan.n_mavlink1, scan.n_garbage_bytes, scan.n_bad_crc) == (4, 3, 0, 0)
    h = scan.messages["HEARTBEAT"][0]
    assert (h["type"], h["autopilot"], h["base_mode"], h["custom_mode"]) == (1, 3, 89, 123456)
    assert (h["sysid"], h["compid"], h["seq"], h["record_time_us"]) == (3, 4, 17, T0_US + 1)
    a = scan.messages["ATTITUDE"]
    np.testing.assert_array_equal(a["pitch"], np.float32(-0.2))
    np.testing.assert_array_equal(a["record_time_us"], [T0_US + 2, T0_US + 4])
    g = scan.messages["GPS_RAW_INT"][0]
    assert (g["lat"], g["satellites_visible"], g["alt_ellipsoid"], g["yaw"]) == (
        473977418,
        11,
        0,
        0,
    )
    path = tmp_path / "v1.tlog"
    path.write_bytes(data)
    msgs = _read_mavutil(path)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "ATTITUDE", "GPS_RAW_INT", "ATTITUDE"]
    assert (msgs[2].lat, msgs[2].alt_ellipsoid) == (473977418, 0)
    assert msgs[3].pitch == float(a["pitch"][1])


_SMALL, _SMALL_N = _small_tlog()


def test_small_tlog_is_valid():
    scan = decode_tlog(_SMALL)
    assert (scan.n_frames, scan.n_mavlink1, scan.n_garbage_bytes, scan.n_truncated) == (
        _SMALL_N,
        2,
        0,
        0,
    )
    assert scan.messages["SYSTEM_TIME"]["time_boot_ms"].tolist() == [888, 777]
    for same in (bytearray(_SMALL), memoryview(_SMALL), np.frombuffer(_SMALL, np.uint8)):
        assert _values(decode_tlog(same)) == _values(scan)


def _check_scan(scan: TlogScan, n_max: int) -> None:
    assert 0 <= scan.n_frames <= n_max
    assert sum(len(a) for a in scan.messages.values()) == scan.n_frames
    assert min(scan.n_bad_crc, scan.n_unknown_id, scan.n_garbage_bytes, scan.n_mavlink1) >= 0
    assert scan.n_truncated in (0, 1) and scan.n_mavlink1 <= scan.n_frames


@settings(
    deadline=None,
    max_examples=150,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    edits=st.lists(st.tuples(st.integers(0, len(_SMALL) - 1), st.integers(0, 255)), max_size=12),
    inserts=st.lists(st.tuples(st.integers(0, len(_SMALL)), st.binary(max_size=20)), max_size=4),
    keep=st.integers(0, len(_SMALL)),
)
def test_mutations_never_raise(edits, inserts, keep):
    buf = bytearray(_SMALL)
    for pos, value in edits:
        buf[pos] = value
    for pos, junk in sorted(inserts, reverse=True):
        buf[pos:pos] = junk
    scan = decode_tlog(bytes(buf[:keep]))
    _check_scan(scan, _SMALL_N)
    if not edits and not inserts:
        assert scan.n_frames <= _SMALL_N
        assert scan.n_truncated == 0 or keep < len(_SMALL)


@settings(deadline=None, max_examples=100, derandomize=True)
@given(st.binary(max_size=3000))
def test_random_bytes_never_raise(blob):
    _check_scan(decode_tlog(blob), len(blob) // 16 + 1)
    _check_scan(decode_tlog(_SMALL[:100] + blob + _SMALL[100:]), _SMALL_N + len(blob) // 16)


# --------------------------------------------------------------------------------------------
# real tlogs
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fname", ["sitl_copter_pymavtut.tlog", "sitl_quadplane_vtol.tlog"])
def test_real_tlog_matches_pymavlink(fname):
    path = REALDATA / fname
    if not path.exists():
        pytest.skip(f"{path} not present (real logs live in ../shared/realdata of the project)")
    msgs = [m for m in _read_mavutil(path) if m.get_type() != "BAD_DATA"]
    scan = decode_tlog(path.read_bytes())
    assert Counter(m.get_type() for m in msgs) == {k: len(v) for k, v in scan.messages.items()}
    assert scan.n_frames == len(msgs)
    by_type: dict[str, list] = {}
    for m in msgs:
        by_type.setdefault(m.get_type(), []).append(m)
    for name, ms in by_type.items():
        arr = scan.messages[name]
        t_us = arr[_header(arr, "record_time_us")]
        assert [m._timestamp for m in ms] == (t_us * 1.0e-6).tolist(), name
        assert [m.get_seq() for m in ms] == arr[_header(arr, "seq")].tolist(), name
        assert [m.get_srcSystem() for m in ms] == arr[_header(arr, "sysid")].tolist(), name
        assert [m.get_srcComponent() for m in ms] == arr[_header(arr, "compid")].tolist(), name
        for field in _payload_names(arr):
            theirs = [getattr(m, field) for m in ms]
            column = arr[field]
            if column.dtype.kind == "S":
                assert [_as_pymavlink(bytes(v)) for v in column] == theirs, (name, field)
            else:
                np.testing.assert_array_equal(
                    column, np.asarray(theirs, dtype=column.dtype), err_msg=f"{name}.{field}"
                )
    # spot checks of a few types with physical meaning
    att = scan.messages["ATTITUDE"]
    assert np.all(np.abs(att["roll"]) <= np.pi) and np.all(np.abs(att["yaw"]) <= np.pi)
    gps = scan.messages["GPS_RAW_INT"]
    assert np.all(np.abs(gps["lat"]) <= 90 * 10**7)
    assert len(scan.messages["RAW_IMU"]) and len(scan.messages["SCALED_PRESSURE"])
