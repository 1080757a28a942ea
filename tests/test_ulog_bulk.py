"""The bulk ULog decoder against pyulog (the oracle): every topic of real, synthetic, cut and
corrupted logs, field for field, bit for bit.

The real logs are read in place from ``../shared/realdata`` (skipped without them); every other
file is made in ``tmp_path`` or in memory: by ``replay.formats.ulog_write``, or message by
message here (nested formats, arrays, padding, messages of every type in the data section).
"""

from __future__ import annotations

import contextlib
import io
import struct
from pathlib import Path

import numpy as np
import pytest

from replay.formats.common import LogFormatError
from replay.formats.ulog import TOPICS, ULOG_MAGIC, parse_ulog, read_ulog
from replay.formats.ulog_bulk import SYNC_MAGIC, decode_ulog
from replay.formats.ulog_write import Px4LogConfig, encode_ulog, px4_log
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

pyulog = pytest.importorskip("pyulog")

IRIS = "px4_sitl_iris_box.ulg"  # PX4 1.9 SITL, no sync messages
GROUND = "px4_sitl_ground.ulg"  # PX4 1.13 SITL, a sync message every few seconds


def _oracle(data: bytes, topics=None):
    with contextlib.redirect_stdout(io.StringIO()):  # pyulog prints its corruption notes
        return pyulog.ULog(io.BytesIO(data), None if topics is None else list(topics))


def _assert_same(data: bytes, topics=None):
    """decode_ulog(data) equals pyulog's ULog(data, topics) in everything it holds."""
    ref = _oracle(data, topics)
    got = decode_ulog(data, topics)
    assert [(d.name, d.multi_id, d.msg_id) for d in got.datasets] == [
        (d.name, d.multi_id, d.msg_id) for d in ref.data_list
    ]
    for theirs, ours in zip(ref.data_list, got.datasets, strict=True):
        assert list(ours.data) == list(theirs.data), theirs.name
        for key, want in theirs.data.items():
            have = ours.data[key]
            assert have.dtype == want.dtype, (theirs.name, key)
            assert have.shape == want.shape, (theirs.name, key)
            assert have.tobytes() == want.tobytes(), (theirs.name, key)  # bits: NaNs too
    assert got.info == ref.msg_info_dict
    assert got.info_multiple == ref.msg_info_multiple_dict
    assert got.initial_parameters == ref.initial_parameters
    assert got.changed_parameters == ref.changed_parameters
    assert got.default_parameters == ref._default_parameters
    assert got.corrupted == ref.file_corruption
    assert got.last_timestamp_us == ref.last_timestamp
    assert got.n_sync == ref._sync_seq_cnt
    n_logged = len(ref.logged_messages) + sum(map(len, ref.logged_messages_tagged.values()))
    assert got.n_logged == n_logged
    assert got.dropout_ms.tolist() == [d.duration for d in ref.dropouts]
    assert got.dropout_timestamp_us.tolist() == [d.timestamp for d in ref.dropouts]
    return got, ref


def _cut_off_today(data: bytes, tmp_path: Path) -> bool:
    """Whether the pyulog path of ``replay.formats.ulog`` calls the file cut off."""
    path = tmp_path / "probe.ulg"
    path.write_bytes(data)
    return parse_ulog(path)[1]


# --- messages built here --------------------------------------------------------------------
def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _kv(type_name: str, key: str, raw: bytes) -> bytes:
    name = f"{type_name} {key}".encode()
    return struct.pack("<B", len(name)) + name + raw


def _add(multi_id: int, msg_id: int, name: str) -> bytes:
    return _msg("A", struct.pack("<BH", multi_id, msg_id) + name.encode())


#: a nested format with arrays and padding, as PX4 writes them
FORMATS = (
    b"wheel:uint64_t timestamp;float[2] rpm;bool ok;uint8_t[3] _padding0;",
    b"rover:uint64_t timestamp;wheel[2] wheels;int16_t t;char[4] tag;bool armed;"
    b"uint8_t[5] _padding0;",
    b"imu:uint64_t timestamp;float[3] gyro_rad;double x;int8_t k;uint8_t[7] _padding0;",
)
IMU = struct.Struct("<Q3fdb")


def _rover(i: int) -> bytes:
    w = struct.pack("<Q2f?3s", 10 * i, 1.5 * i, -i, i % 2 == 0, b"\x01\x02\x03")
    return _msg(
        "D", struct.pack("<H", 0) + struct.pack("<Q", 1000 * i) + w + w + b"\x07\x00tag!\x01"
    )


def _imu(i: int, msg_id: int = 1) -> bytes:
    row = IMU.pack(1000 * i + 5, 0.1 * i, np.nan, -0.5, 2.0**i, -3)
    return _msg("D", struct.pack("<H", msg_id) + row)


def _handmade(body: bytes | None = None, start_us: int = 100) -> bytes:
    """Header, 'B', formats, info and parameters, then ``body`` (or a default data section)."""
    head = ULOG_MAGIC + struct.pack("<BQ", 1, start_us)
    head += _msg("B", bytes(16) + bytes(24))
    head += b"".join(_msg("F", f) for f in FORMATS)
    head += _msg("I", _kv("char[5]", "sys_name", b"PX4ab"))
    head += _msg("I", _kv("uint32_t", "ver_sw_release", struct.pack("<I", 0x010F00C0)))
    head += _msg("P", _kv("float", "EKF2_GPS_DELAY", struct.pack("<f", 110.0)))
    head += _msg("Q", b"\x03" + _kv("int32_t", "SDLOG_PROFILE", struct.pack("<i", 1)))
    if body is None:
        body = _add(0, 0, "rover") + _add(2, 1, "imu")
        body += b"".join(_rover(i) + _imu(i) for i in range(20))
    return head + body


def _data_section_messages() -> bytes:
    """Every message type pyulog knows in the data section, a few it does not, and bad 'D's."""
    body = _add(0, 0, "rover") + _add(2, 1, "imu") + _add(0, 7, "no_such_format")
    body += _msg("S", SYNC_MAGIC)
    for i in range(30):
        body += _rover(i) + _imu(i)
        if i == 3:
            body += _msg("I", _kv("char[3]", "late_info", b"xyz"))
            body += _msg("M", b"\x00" + _kv("char[2]", "perf", b"ab"))
            body += _msg("M", b"\x01" + _kv("char[2]", "perf", b"cd"))
            body += _msg("P", _kv("int32_t", "SDLOG_MODE", struct.pack("<i", 2)))
            body += _msg("Q", b"\x04" + _kv("float", "X_Y", struct.pack("<f", 0.5)))
            body += _msg("L", b"6" + struct.pack("<Q", 1234) + b"hello")
            body += _msg("C", b"6" + struct.pack("<HQ", 3, 1234) + b"tagged")
            body += _msg("O", struct.pack("<H", 25))
        if i == 5:
            body += _msg("R", struct.pack("<H", 1))  # pyulog ignores remove_logged
            body += _msg("D", struct.pack("<H", 9) + bytes(16))  # no subscription
            body += _msg("D", struct.pack("<H", 1) + bytes(5))  # wrong size
            body += _msg("Z", b"unknown type")
        if i == 10:
            body += _add(1, 1, "imu")  # msg_id 1 re-added: pyulog drops what it had
            body += _add(0, 4, "rover")  # a second msg_id of the same instance
        if i > 10:
            body += _msg("D", struct.pack("<H", 4) + _rover(i)[5:])
        if i == 20:
            body += _msg("O", struct.pack("<H", 300))
            body += _msg("P", _kv("float", "EKF2_GPS_DELAY", struct.pack("<f", 90.0)))
    return body


@pytest.fixture(scope="module")
def synthetic() -> dict[str, bytes]:
    """A 12 s simulated flight as PX4 1.15 and 1.14 log it (replay.formats.ulog_write)."""
    flight = simulate(
        load_scenario("paper"),
        load_spec("mems"),
        SimulationConfig(seed=5, duration_s=12.0, truth_rate_hz=50.0),
    )
    return {
        v: encode_ulog(px4_log(flight, config=Px4LogConfig(version=v, vehicle_imu_rate_hz=50.0)))[0]
        for v in ("1.15", "1.14")
    }


# --- clean logs -----------------------------------------------------------------------------
def test_every_topic_of_the_real_logs_is_pyulogs(realdata: Path) -> None:
    logs = sorted(realdata.glob("*.ulg"))
    assert logs, f"no .ulg in {realdata}"
    for path in logs:
        data = path.read_bytes()
        got, _ = _assert_same(data)
        assert not got.cut_off and got.n_bad_data == 0
        assert got.n_data_messages == sum(d.records.size for d in got.datasets)
        filtered, _ = _assert_same(data, TOPICS)  # the reader's topics, as pyulog filters them
        assert {d.name for d in filtered.datasets} <= set(TOPICS)


def test_every_topic_of_the_synthetic_logs_is_pyulogs(synthetic: dict[str, bytes]) -> None:
    for data in synthetic.values():
        got, _ = _assert_same(data)
        assert not got.corrupted and not got.cut_off and got.n_data_messages > 1000
        _assert_same(data, ["sensor_combined", "vehicle_gps_position", "not_logged"])
        empty, _ = _assert_same(data, [])
        assert empty.datasets == ()


def test_nested_formats_arrays_and_padding_are_named_as_pyulog_names_them() -> None:
    got, _ = _assert_same(_handmade())
    rover = got.topics["rover", 0]
    assert list(rover)[:5] == [
        "timestamp",
        "wheels[0].timestamp",
        "wheels[0].rpm[0]",
        "wheels[0].rpm[1]",
        "wheels[0].ok",
    ]
    assert "wheels[1]._padding0[2]" in rover  # padding inside a nested format is kept
    assert not any(k.startswith("_padding") for k in rover)  # trailing padding dropped
    assert rover["armed"].dtype == np.int8 and rover["tag[0]"].dtype == np.int8
    assert rover["wheels[1].rpm[1]"].tolist() == [-i for i in range(20)]
    imu = got.topics["imu", 2]
    assert imu["x"].tolist() == [2.0**i for i in range(20)]
    assert np.isnan(imu["gyro_rad[1]"]).all() and imu["timestamp"].dtype == np.uint64


def test_every_message_type_of_the_data_section_as_pyulog() -> None:
    """Info, info multiple, parameter changes and defaults, log text, dropouts with the time of
    the last sample, unknown types, a remove, bad and orphan 'D's, a msg_id subscribed again."""
    data = _handmade(_data_section_messages())
    got, _ = _assert_same(data)
    assert got.corrupted and got.n_bad_data > 0
    assert got.info["late_info"] == "xyz" and got.info_multiple["perf"] == [["ab", "cd"]]
    assert got.dropout_ms.tolist() == [25, 300]
    assert [key for key, _ in got.topics] == ["imu", "rover"]  # imu[1] replaced imu[2]
    _assert_same(data, ["rover"])
    _assert_same(data, ["imu", "no_such_format"])


# --- cut and corrupted copies ---------------------------------------------------------------
def test_cut_copies_give_pyulogs_samples_and_the_cut(synthetic, tmp_path: Path) -> None:
    """Cut at a message boundary, inside a header and inside a payload, all over the file."""
    data = synthetic["1.15"]
    rng = np.random.default_rng(1)
    points = sorted(set(rng.integers(len(data) // 3, len(data), 40).tolist()))
    for n in points:
        cut = data[:n]
        got, _ = _assert_same(cut)
        assert got.cut_off == _cut_off_today(cut, tmp_path), n


def test_a_cut_right_after_a_3_byte_messages_header_counts_as_cut(tmp_path: Path) -> None:
    """The documented difference: the pyulog path misses this cut, the bulk decoder counts it."""
    data = _handmade() + b"\x03\x00L"  # an 'L' of 3 bytes: its header, then the end
    got, _ = _assert_same(data)
    assert got.cut_off and not _cut_off_today(data, tmp_path)


def test_a_real_log_cut_anywhere(realdata: Path, tmp_path: Path) -> None:
    data = (realdata / IRIS).read_bytes()
    for frac in (0.31, 0.6, 0.97):
        cut = data[: int(len(data) * frac) + 1]
        got, _ = _assert_same(cut, TOPICS)
        assert got.cut_off == _cut_off_today(cut, tmp_path)


def _corrupt(data: bytes, start: int, rng: np.random.Generator) -> bytes:
    """One of: random bytes overwritten, a run of zeros, garbage inserted, a chunk deleted."""
    raw = bytearray(data)
    at = int(rng.integers(start, len(raw) - 64))
    kind = int(rng.integers(4))
    if kind == 0:
        for k in rng.integers(start, len(raw), 8):
            raw[int(k)] = int(rng.integers(256))
    elif kind == 1:
        raw[at : at + int(rng.integers(1, 40))] = bytes(int(rng.integers(1, 40)))
    elif kind == 2:
        raw[at:at] = rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
    else:
        del raw[at : at + int(rng.integers(1, 300))]
    return bytes(raw)


@pytest.mark.parametrize("seed", range(6))
def test_corrupted_synthetic_copies_as_pyulog(synthetic, seed: int) -> None:
    data = _handmade(_data_section_messages())
    rng = np.random.default_rng(seed)
    for _ in range(25):  # the data section only: pyulog can loop on corrupt definitions
        _assert_same(_corrupt(data, len(_handmade(b"")), rng))
    big = synthetic["1.14"]
    for _ in range(3):
        _assert_same(_corrupt(big, len(big) // 10, rng), TOPICS)


def test_corrupted_real_copies_resynchronise_as_pyulog(realdata: Path) -> None:
    """Real logs hold sync messages: corruption is skipped up to the next sync magic."""
    data = (realdata / GROUND).read_bytes()
    rng = np.random.default_rng(7)
    resynced = 0
    for _ in range(6):
        got, _ = _assert_same(_corrupt(data, len(data) // 10, rng), TOPICS)
        resynced += got.n_resync
    zeros = bytearray(data)
    zeros[len(data) // 2 : len(data) // 2 + 50] = bytes(50)  # type 0: a sync search
    got, _ = _assert_same(bytes(zeros), TOPICS)
    assert got.corrupted and got.n_resync >= 1 and resynced >= 1
    assert 0 < got.n_sync < 21  # the syncs skipped over are not counted, as in pyulog


def test_random_bytes_after_the_definitions_never_crash() -> None:
    """Whatever the data section holds: pyulog's result, and no allocation from a size the
    file does not hold."""
    rng = np.random.default_rng(3)
    base = _handmade(_add(0, 0, "rover"))
    for n in (1, 2, 3, 10, 100, 5000):
        for _ in range(5):
            junk = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            _assert_same(base + junk)
            _assert_same(base + _msg("D", b"\x00\x00") + junk)


def test_definitions_pyulog_loops_on_are_a_one_line_error() -> None:
    """A corrupt message (type 0) cut by the end of the definitions: pyulog seeks back before
    it, parses the parameters again and meets it again, forever; here, LogFormatError."""
    params = b"".join(
        _msg("P", _kv("float", f"P_{i:04d}", struct.pack("<f", i))) for i in range(400)
    )
    data = _handmade(b"") + params + struct.pack("<HB", 5000, 0) + bytes(100)
    with pytest.raises(LogFormatError, match="loops on corrupt bytes") as err:
        decode_ulog(data)
    assert "\n" not in str(err.value)


def test_appended_data_is_read_in_pyulogs_segments() -> None:
    """Incompat flag bit 0 with an appended offset (inside a message and at a boundary)."""
    data = bytearray(_handmade(_data_section_messages()))
    flags = 16 + 3
    data[flags + 8] = 1  # incompat[0]: data appended
    for offset in (len(data) // 2, len(data) // 2 + 1, len(data) * 3, 1 << 63):
        data[flags + 16 : flags + 24] = struct.pack("<Q", offset)
        _assert_same(bytes(data))


# --- the reader ------------------------------------------------------------------------------
def test_the_reader_counts_what_the_decoder_found(realdata: Path, tmp_path: Path) -> None:
    data = bytearray((realdata / GROUND).read_bytes())
    data[len(data) // 2 : len(data) // 2] = bytes(30)  # 30 zeros inserted
    path = tmp_path / "corrupt.ulg"
    path.write_bytes(bytes(data[: len(data) - 7]))
    log = read_ulog(path)
    skipped = log.metadata["skipped"]["file"]
    assert skipped["corrupted data (pyulog resynchronised)"] == 1
    assert skipped["truncated message at the end"] == 1
    ref = _oracle(bytes(data[: len(data) - 7]), ["sensor_combined"])
    n = ref.get_dataset("sensor_combined").data["timestamp"].size
    assert log.imu.t.size == n - sum(log.metadata["skipped"].get("imu", {}).values())


def test_a_header_pyulog_refuses_is_a_one_line_error(tmp_path: Path) -> None:
    bad = bytearray(_handmade())
    bad[16 + 3 + 8] = 0x80  # an incompatible flag nobody knows
    with pytest.raises(LogFormatError, match="cannot parse its header") as err:
        decode_ulog(bytes(bad))
    assert "\n" not in str(err.value)
    path = tmp_path / "flags.ulg"
    path.write_bytes(bytes(bad))
    with pytest.raises(LogFormatError, match=r"flags\.ulg: pyulog cannot parse"):
        read_ulog(path)
