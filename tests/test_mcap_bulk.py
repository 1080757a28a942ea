"""Tests of the bulk MCAP reader against the mcap library, on intact and damaged files."""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from replay.formats import mcap_bulk, ros2_cdr
from replay.formats.mcap_bulk import MAGIC, McapScan, scan_mcap

SAMPLE_LOGS = Path(__file__).resolve().parents[1] / "sample_logs"

# (log time, publish time, payload) per channel id, in file order
Reference = dict[int, list[tuple[int, int, bytes]]]

COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


def _reference(data: bytes, topics: list[str] | None = None) -> Reference:
    """Messages as the mcap library reads them (file order)."""
    out: Reference = {}
    reader = make_reader(io.BytesIO(data))
    for _schema, channel, message in reader.iter_messages(topics, log_time_order=False):
        out.setdefault(channel.id, []).append(
            (message.log_time, message.publish_time, message.data)
        )
    return out


def _scanned(scan: McapScan) -> Reference:
    out: Reference = {}
    for cid, ch in scan.channels.items():
        assert ch.log_time_ns.dtype == ch.publish_time_ns.dtype == np.int64
        assert ch.offsets.dtype == ch.lengths.dtype == np.int64
        assert ch.buffer.dtype == np.uint8 and ch.buffer.ndim == 1
        n = len(ch)
        assert ch.log_time_ns.shape == ch.publish_time_ns.shape == ch.offsets.shape == (n,)
        assert ch.buffer.size == int(ch.lengths.sum())
        if n:  # back to back
            assert ch.offsets[0] == 0
            assert np.array_equal(ch.offsets[1:], np.cumsum(ch.lengths)[:-1])
            out[cid] = [
                (int(t), int(p), ch.payload(i))
                for i, (t, p) in enumerate(zip(ch.log_time_ns, ch.publish_time_ns, strict=True))
            ]
    assert scan.n_messages == sum(len(c) for c in scan.channels.values())
    return out


def _write_file(
    compression: str = "zstd",
    chunked: bool = True,
    seed: int = 0,
    n: int = 400,
    chunk_size: int = 4096,
    crcs: bool = True,
) -> tuple[bytes, dict[str, Any]]:
    """A file with three schemas, five channels (one without schema, one without messages),
    messages of random lengths (0 .. 300 bytes) interleaved, two metadata records and an
    attachment."""
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    writer = Writer(
        buf,
        chunk_size=chunk_size,
        compression=COMPRESSIONS[compression],
        use_chunking=chunked,
        enable_crcs=crcs,
    )
    writer.start(profile="x-test", library="insreplay-test")
    s1 = writer.register_schema("pkg/msg/A", "ros2msg", b"float64 a\n")
    s2 = writer.register_schema("pkg/msg/B", "jsonschema", b'{"type": "object"}')
    s3 = writer.register_schema("pkg/msg/C", "ros2msg", "string ü\n".encode())
    channels = [
        writer.register_channel("/a", "cdr", s1, {"k": "v"}),
        writer.register_channel("/b", "json", s2),
        writer.register_channel("/raw", "application/octet-stream", 0),
        writer.register_channel("/c", "cdr", s3),
        writer.register_channel("/empty", "cdr", s1),
    ]
    writer.add_metadata("first", {"a": "1", "b": "zwei"})
    which = rng.choice(4, size=n, p=[0.5, 0.2, 0.2, 0.1])
    log_times = rng.integers(0, 2**63 - 1, size=n, dtype=np.int64)
    log_times[: n // 2] = np.sort(rng.integers(0, 10**12, size=n // 2))
    for i in range(n):
        size = int(rng.integers(0, 300)) if i % 7 else 0
        writer.add_message(
            channels[int(which[i])],
            int(log_times[i]),
            rng.integers(0, 256, size=size, dtype=np.uint8).tobytes(),
            int(rng.integers(0, 2**63 - 1)),
            sequence=i,
        )
        if i == n // 2:
            writer.add_attachment(5, 6, "note.txt", "text/plain", b"attached")
            writer.add_metadata("second", {"x": ""})
    writer.finish()
    return buf.getvalue(), {"channels": channels}


def _chunks(data: bytes) -> list[tuple[int, int, dict[int, int]]]:
    """(start, end, messages per channel) of every chunk, from the summary's chunk index."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    out = []
    for index in summary.chunk_indexes:
        start = index.chunk_start_offset
        stream = io.BytesIO(data[start + 9 : start + index.chunk_length])
        chunk = Chunk.read(ReadDataStream(stream))
        counts: dict[int, int] = {}
        for record in breakup_chunk(chunk):
            if isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
        out.append((start, start + index.chunk_length, counts))
    return out


def _assert_prefix(got: Reference, full: Reference) -> None:
    for cid, messages in got.items():
        assert messages == full[cid][: len(messages)], cid


# --------------------------------------------------------------------------------------------------
# Intact files


@pytest.mark.parametrize(
    ("compression", "chunked"),
    [("zstd", True), ("lz4", True), ("none", True), ("none", False), ("zstd", False)],
)
def test_round_trip_against_mcap_library(compression: str, chunked: bool) -> None:
    data, info = _write_file(compression, chunked)
    scan = scan_mcap(data)
    assert _scanned(scan) == _reference(data)
    assert (scan.n_bad_chunks, scan.n_bad_records, scan.n_unknown_records) == (0, 0, 0)
    assert not scan.truncated and scan.errors == []
    assert scan.metadata == {"first": {"a": "1", "b": "zwei"}, "second": {"x": ""}}
    a, b, raw, c, empty = (scan.channels[cid] for cid in info["channels"])
    assert (a.topic, a.schema_name, a.schema_encoding, a.message_encoding) == (
        "/a",
        "pkg/msg/A",
        "ros2msg",
        "cdr",
    )
    assert a.schema_data == b"float64 a\n"
    assert (b.schema_name, b.schema_encoding, b.message_encoding) == (
        "pkg/msg/B",
        "jsonschema",
        "json",
    )
    assert (raw.schema_name, raw.schema_encoding, raw.schema_data) == ("", "", b"")
    assert c.schema_data == "string ü\n".encode()
    assert empty.topic == "/empty" and len(empty) == 0 and empty.buffer.size == 0
    assert list(scan.channels) == sorted(scan.channels)


@pytest.mark.parametrize("chunked", [True, False])
def test_topic_filter(chunked: bool) -> None:
    data, _ = _write_file("zstd", chunked, seed=1)
    scan = scan_mcap(data, topics=["/b", "/c", "/nonexistent"])
    assert {ch.topic for ch in scan.channels.values()} == {"/b", "/c"}
    assert _scanned(scan) == _reference(data, ["/b", "/c"])
    single = scan_mcap(data, topics="/raw")
    assert [ch.topic for ch in single.channels.values()] == ["/raw"]
    assert _scanned(single) == _reference(data, ["/raw"])


def test_input_types() -> None:
    data, _ = _write_file("lz4", seed=2, n=50)
    expected = _reference(data)
    for variant in (
        bytearray(data),
        memoryview(data),
        np.frombuffer(data, dtype=np.uint8),
        np.frombuffer(data[: len(data) // 8 * 8], dtype=np.uint64),  # truncated to 8-byte words
    ):
        got = _scanned(scan_mcap(variant))
        if isinstance(variant, np.ndarray) and variant.dtype == np.uint64:
            _assert_prefix(got, expected)
        else:
            assert got == expected
    for bad in ("not bytes", 12, [1, 2, 3], None, np.array(["x"], dtype=object)):
        with pytest.raises(ValueError):
            scan_mcap(bad)  # type: ignore[arg-type]


def test_file_order_is_kept_and_sortable() -> None:
    data, info = _write_file("zstd", seed=3)
    ch = scan_mcap(data).channels[info["channels"][0]]
    expected = [t for t, _p, _d in _reference(data)[info["channels"][0]]]
    assert ch.log_time_ns.tolist() == expected
    order = np.argsort(ch.log_time_ns, kind="stable")
    assert ch.log_time_ns[order].tolist() == sorted(expected)


@pytest.mark.parametrize("name", ["paper_exp1.mcap", "paper_exp2.mcap"])
def test_sample_logs_match_mcap_library(name: str) -> None:
    data = (SAMPLE_LOGS / name).read_bytes()
    scan = scan_mcap(data)
    assert scan.errors == [] and not scan.truncated
    assert _scanned(scan) == _reference(data)
    topics = {ch.topic: ch for ch in scan.channels.values()}
    assert len(topics["/imu"]) == 60_000
    assert topics["/imu"].schema_name == "sensor_msgs/msg/Imu"
    assert "insreplay" in scan.metadata
    imu = topics["/imu"]
    decoded = ros2_cdr.decode_buffer(imu.schema_name, imu.buffer, imu.offsets, imu.lengths)
    assert np.array_equal(decoded["header.stamp_ns"], imu.log_time_ns)


# --------------------------------------------------------------------------------------------------
# mcap_ros2 writer and CDR decoding


def _getpath(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def test_mcap_ros2_writer_file_decodes_like_mcap_ros2() -> None:
    rng = np.random.default_rng(4)
    buf = io.BytesIO()
    writer = Ros2Writer(buf, chunk_size=2048)
    imu = writer.register_msgdef("sensor_msgs/msg/Imu", ros2_cdr.MSGDEFS["sensor_msgs/msg/Imu"])
    baro = writer.register_msgdef(
        "sensor_msgs/msg/FluidPressure", ros2_cdr.MSGDEFS["sensor_msgs/msg/FluidPressure"]
    )
    joints = writer.register_msgdef(
        "sensor_msgs/msg/JointState", ros2_cdr.MSGDEFS["sensor_msgs/msg/JointState"]
    )
    for i in range(120):
        t = 10**9 + i * 2_500_000
        stamp = {"sec": t // 10**9, "nanosec": t % 10**9}
        header = {"stamp": stamp, "frame_id": "imu_link" if i % 3 else "imu"}
        vec = {k: float(v) for k, v in zip("xyz", rng.standard_normal(3), strict=True)}
        writer.write_message(
            "/imu",
            imu,
            {
                "header": header,
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [-1.0] + [0.0] * 8,
                "angular_velocity": vec,
                "angular_velocity_covariance": rng.standard_normal(9).tolist(),
                "linear_acceleration": {"x": 0.1, "y": -0.2, "z": 9.81},
                "linear_acceleration_covariance": [0.0] * 9,
            },
            log_time=t,
            publish_time=t + 7,
        )
        if i % 4 == 0:
            writer.write_message(
                "/baro",
                baro,
                {"header": header, "fluid_pressure": 101325.0 - i, "variance": 4.0},
                log_time=t,
            )
        if i % 10 == 0:
            writer.write_message(
                "/joints",
                joints,
                {
                    "header": header,
                    "name": ["a", "bb"],
                    "position": rng.standard_normal(2).tolist(),
                    "velocity": [],
                    "effort": [],
                },
                log_time=t,
            )
    writer.finish()
    data = buf.getvalue()
    scan = scan_mcap(data)
    assert _scanned(scan) == _reference(data)
    assert scan.errors == []
    factory = DecoderFactory()
    reader = make_reader(io.BytesIO(data), decoder_factories=[factory])
    expected: dict[str, list[Any]] = {}
    for _s, channel, _m, ros_msg in reader.iter_decoded_messages(log_time_order=False):
        expected.setdefault(channel.topic, []).append(ros_msg)
    for ch in scan.channels.values():
        cols = ros2_cdr.decode_buffer(ch.schema_name, ch.buffer, ch.offsets, ch.lengths)
        msgs = expected[ch.topic]
        assert len(msgs) == len(ch)
        assert list(cols["header.frame_id"]) == [m.header.frame_id for m in msgs]
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
        assert cols["header.stamp_ns"].tolist() == stamps
        for path in ros2_cdr.COLUMNS[ch.schema_name]:
            want = np.array([_getpath(m, path) for m in msgs], dtype=np.float64)
            assert np.array_equal(cols[path].astype(np.float64), want.reshape(cols[path].shape))
        if ch.topic == "/imu":
            assert np.array_equal(ch.publish_time_ns, ch.log_time_ns + 7)


# --------------------------------------------------------------------------------------------------
# Damage


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_truncated_files_keep_complete_chunks(compression: str) -> None:
    data, _ = _write_file(compression, seed=5, n=300, chunk_size=2048)
    full = _reference(data)
    chunks = _chunks(data)
    assert len(chunks) >= 8
    rng = np.random.default_rng(5)
    cuts = {0, 1, 7, 8, 9, 20, len(data) - 1, len(data) - 8, len(data) - 9}
    cuts |= {c for start, end, _ in chunks[:6] for c in (start, start + 1, end - 1, end, end + 5)}
    cuts |= set(rng.integers(0, len(data), size=10).tolist())
    for cut in sorted(cuts):
        scan = scan_mcap(data[:cut])
        got = _scanned(scan)
        _assert_prefix(got, full)
        n_got = sum(map(len, got.values()))
        complete = sum(sum(c.values()) for _s, end, c in chunks if end <= cut)
        if cut >= len(MAGIC):
            assert scan.truncated, cut
            assert any("ends" in e for e in scan.errors), (cut, scan.errors)
        # a cut chunk is lost whole, even uncompressed (its CRC cannot be checked)
        assert n_got == complete, cut
    assert not scan_mcap(data).truncated


def test_flipped_byte_in_compressed_chunk() -> None:
    data, _ = _write_file("zstd", seed=6, n=300, chunk_size=2048)
    full = _reference(data)
    chunks = _chunks(data)
    for k in (0, 3, len(chunks) - 1):
        start, end, counts = chunks[k]
        corrupt = bytearray(data)
        corrupt[(start + end) // 2] ^= 0x5A
        scan = scan_mcap(bytes(corrupt))
        assert scan.n_bad_chunks == 1, scan.errors
        got = _scanned(scan)
        for cid, messages in full.items():
            before = sum(c.get(cid, 0) for _s, e, c in chunks if e <= start)
            expect = messages[:before] + messages[before + counts.get(cid, 0) :]
            # chunk 0 also held the Schema and Channel records: the summary repeats them
            assert got.get(cid, []) == expect, (k, cid)
        assert any("chunk at byte" in e for e in scan.errors)
        assert not scan.truncated


def test_crc_mismatch_in_uncompressed_chunk() -> None:
    data, _ = _write_file("none", seed=7, n=200, chunk_size=2048)
    _start, end, counts = _chunks(data)[2]
    corrupt = bytearray(data)
    corrupt[end - 3] ^= 0x01  # inside the last message payload
    scan = scan_mcap(bytes(corrupt))
    assert scan.n_bad_chunks == 1
    assert any("CRC" in e for e in scan.errors)
    assert scan.n_messages == sum(map(len, _reference(data).values())) - sum(counts.values())
    # without CRCs the damage goes unnoticed, as in the mcap library
    plain, _ = _write_file("none", seed=7, n=200, chunk_size=2048, crcs=False)
    scan = scan_mcap(plain)
    assert scan.n_bad_chunks == 0 and _scanned(scan) == _reference(plain)


@pytest.mark.parametrize("chunked", [True, False])
def test_garbage_in_the_middle_resynchronises(chunked: bool) -> None:
    data, _ = _write_file("zstd", chunked, seed=8, n=200, chunk_size=2048)
    full = _reference(data)
    if chunked:
        at = _chunks(data)[3][0]  # a chunk start
    else:  # a message record start near the middle
        at = _record_starts(data)[len(_record_starts(data)) // 2]
    rng = np.random.default_rng(8)
    garbage = rng.integers(0, 256, size=1000, dtype=np.uint8).tobytes()
    garbage = b"\x06" + b"\xff" * 8 + garbage  # a "chunk" of impossible length first
    scan = scan_mcap(data[:at] + garbage + data[at:])
    assert _scanned(scan) == full
    assert scan.n_bad_records >= 1 and not scan.truncated
    assert any("resynchronised" in e for e in scan.errors), scan.errors


def _record_starts(data: bytes) -> list[int]:
    """Byte offsets of the top-level records (from the magic to the Footer)."""
    starts, pos = [], len(MAGIC)
    while pos < len(data) - len(MAGIC):
        starts.append(pos)
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        pos += 9 + length
    return starts


def test_impossible_chunk_length_is_recovered_from_its_fields() -> None:
    data, _ = _write_file("lz4", seed=9, n=200, chunk_size=2048)
    start = _chunks(data)[1][0]
    for length in (2**64 - 1, 2**40, 5):
        corrupt = bytearray(data)
        corrupt[start + 1 : start + 9] = struct.pack("<Q", length)
        scan = scan_mcap(bytes(corrupt))
        assert _scanned(scan) == _reference(data), length
        assert scan.n_bad_records == 1 and scan.n_bad_chunks == 0
        assert any("disagrees" in e for e in scan.errors)


def test_records_past_the_chunk_end() -> None:
    """An uncompressed chunk without CRC whose inner record length is wrong: the messages
    before it are kept, the chunk is counted bad, reading goes on."""
    data, _ = _write_file("none", seed=10, n=200, chunk_size=2048, crcs=False)
    start, end, counts = _chunks(data)[2]
    (clen,) = struct.unpack_from("<I", data, start + 9 + 28)
    records = start + 9 + 40 + clen
    inner = _record_starts_in(data, records, end)
    victim = inner[len(inner) // 2]
    corrupt = bytearray(data)
    corrupt[victim + 1 : victim + 9] = struct.pack("<Q", 2**33)
    scan = scan_mcap(bytes(corrupt))
    assert scan.n_bad_chunks == 1
    full = _reference(data)
    total = sum(map(len, full.values()))
    assert total - sum(counts.values()) < scan.n_messages < total
    assert any("passes the chunk end" in e for e in scan.errors)


def _record_starts_in(data: bytes, pos: int, end: int) -> list[int]:
    starts = []
    while pos < end:
        starts.append(pos)
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        pos += 9 + length
    return starts


def test_unknown_records_are_skipped_and_counted() -> None:
    data, _ = _write_file("zstd", seed=11, n=100)
    at = _chunks(data)[1][0]
    user = bytes([0x80]) + struct.pack("<Q", 3) + b"abc"
    scan = scan_mcap(data[:at] + user + user + data[at:])
    assert scan.n_unknown_records == 2 and scan.n_bad_records == 0 and scan.errors == []
    assert _scanned(scan) == _reference(data)


def test_bad_records_and_odd_values() -> None:
    """Malformed Channel/Metadata, short messages, times >= 2**63, undefined channels."""
    buf = io.BytesIO()
    writer = Writer(buf, use_chunking=False)
    writer.start()
    good = writer.register_channel("/good", "raw", 0)
    writer.add_message(good, 1, b"one", 2)
    writer.add_message(good, 2**63, b"late", 3)  # log time >= 2**63
    writer.add_message(77, 4, b"orphan", 5)  # channel 77 is never defined
    writer.add_message(good, 5, b"two", 6)
    writer.finish()
    data = buf.getvalue()
    # a Channel record whose topic length runs past the record, a short message, a Metadata
    # record with invalid UTF-8
    bad_channel = bytes([0x04]) + struct.pack("<QHHI", 10, 9, 0, 50) + b"ab"
    short = bytes([0x05]) + struct.pack("<Q", 4) + b"\x01\x00\x00\x00"
    bad_meta = bytes([0x0C]) + struct.pack("<QI", 10, 2) + b"\xff\xfe" + struct.pack("<I", 0)
    at = _record_starts(data)[2]
    scan = scan_mcap(data[:at] + bad_channel + short + bad_meta + data[at:])
    assert [ch.topic for ch in scan.channels.values()] == ["/good"]
    got = _scanned(scan)
    assert got == {good: [(1, 2, b"one"), (5, 6, b"two")]}
    assert scan.n_bad_records == 5  # channel, short, metadata, late, orphan
    kinds = " | ".join(scan.errors)
    for word in ("Channel record", "only 4 bytes", "Metadata record", "2**63", "channel ids [77]"):
        assert word in kinds, (word, kinds)


@pytest.mark.parametrize(
    "blob",
    [b"", b"\x89MCA", MAGIC, MAGIC + b"\x01", b"hello world" * 10, b"\x00" * 100, MAGIC * 3],
)
def test_not_mcap_or_tiny(blob: bytes) -> None:
    scan = scan_mcap(blob)
    assert scan.channels == {} and scan.n_messages == 0
    if not blob.startswith(MAGIC):
        assert any("not an MCAP file" in e for e in scan.errors)
        assert not scan.truncated
    else:
        assert scan.truncated or scan.n_bad_records


def test_records_after_data_end_and_bad_footer() -> None:
    data, info = _write_file("none", False, seed=15, n=40)
    starts = _record_starts(data)
    data_end = next(p for p in starts if data[p] == 0x0F)
    stray = bytes([0x05]) + struct.pack("<QHIQQ", 25, info["channels"][0], 0, 1, 2) + b"abc"
    scan = scan_mcap(
        data[:data_end] + data[data_end : data_end + 13] + stray + data[data_end + 13 :]
    )
    assert _scanned(scan) == _reference(data)
    assert scan.n_bad_records == 1 and any("after DataEnd" in e for e in scan.errors)
    # a Footer whose closing magic is damaged: a bad record, then the data ends
    broken = data[:-8] + b"\x89MCAP0\r\x0b"
    scan = scan_mcap(broken)
    assert _scanned(scan) == _reference(data)
    assert scan.truncated and any("closing magic" in e for e in scan.errors)


def test_channel_with_missing_schema() -> None:
    buf = io.BytesIO()
    writer = Writer(buf, use_chunking=False)
    writer.start()
    cid = writer.register_channel("/x", "cdr", 9)  # schema 9 is never written
    writer.add_message(cid, 1, b"payload", 1)
    writer.finish()
    scan = scan_mcap(buf.getvalue())
    ch = scan.channels[cid]
    assert (ch.schema_name, ch.schema_encoding, ch.schema_data) == ("", "", b"")
    assert ch.payload(0) == b"payload"
    assert any("schema 9" in e for e in scan.errors)


def test_trailing_bytes_after_the_magic() -> None:
    data, _ = _write_file("zstd", seed=12, n=60)
    scan = scan_mcap(data + b"junk")
    assert _scanned(scan) == _reference(data)
    assert any("after the closing magic" in e for e in scan.errors) and not scan.truncated


def test_no_mutable_module_state() -> None:
    for name, value in vars(mcap_bulk).items():
        if not name.startswith("__"):
            assert not isinstance(value, list | dict | set | np.ndarray | bytearray), name


# --------------------------------------------------------------------------------------------------
# Fuzz: mutated and truncated files never raise, never give more messages


def _small_file(chunked: bool) -> bytes:
    return _write_file("zstd" if chunked else "none", chunked, seed=13, n=24, chunk_size=512)[0]


_SMALL = {chunked: _small_file(chunked) for chunked in (True, False)}
_SMALL_REF = {chunked: _reference(data) for chunked, data in _SMALL.items()}
_FUZZ = settings(deadline=None, max_examples=200, suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(
    chunked=st.booleans(),
    edits=st.lists(
        st.tuples(
            st.sampled_from(["set", "insert", "delete", "truncate"]),
            st.integers(0, 10_000),
            st.binary(min_size=1, max_size=12),
        ),
        min_size=1,
        max_size=3,
    ),
)
def test_mutations_never_raise(chunked: bool, edits: list[tuple[str, int, bytes]]) -> None:
    data = bytearray(_SMALL[chunked])
    opcode_forged = False
    for op, pos, blob in edits:
        pos %= len(data) + 1
        if op == "set":
            window = blob[: len(data) - pos]
            opcode_forged |= b"\x05" in window
            data[pos : pos + len(window)] = window
        elif op == "insert":
            data[pos:pos] = blob
            opcode_forged |= b"\x05" in blob
        elif op == "delete":
            del data[pos : pos + len(blob)]
        else:
            del data[pos:]
    scan = scan_mcap(bytes(data))
    got = _scanned(scan)
    for ch in scan.channels.values():
        assert ch.buffer.size == int(ch.lengths.sum())
    original = _SMALL_REF[chunked]
    if not opcode_forged:
        # Never more messages than the original. Not asserted when a 0x05 byte was written: a
        # top-level record (say a MessageIndex) whose opcode byte becomes 0x05 reads as a valid
        # Message, and without checksums no reader can tell. (Deletions could in principle
        # also realign the walk onto a stray 0x05; 60 000 random trials never did.)
        assert scan.n_messages <= sum(map(len, original.values()))
    if all(op == "truncate" for op, _p, _b in edits):
        _assert_prefix(got, original)


def test_empty_channel_messages_arrays() -> None:
    data, _ = _write_file("zstd", seed=14, n=30)
    scan = scan_mcap(data, topics=["/empty"])
    (empty,) = scan.channels.values()
    for arr in (empty.log_time_ns, empty.publish_time_ns, empty.offsets, empty.lengths):
        assert arr.shape == (0,) and arr.dtype == np.int64
