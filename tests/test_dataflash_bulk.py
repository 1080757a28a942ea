"""Tests of ``replay.formats.dataflash_bulk``: the bulk DataFlash (.bin) decoder.

The reference is pymavlink's ``DFReader_binary`` message loop: message counts per type and
decoded values of the real logs in ``../shared/realdata`` (skipped when that folder is absent)
and of small synthetic logs written here. Robustness is tested on excerpts of a real log with
garbage, cuts and corruption put in on purpose, and with hypothesis.
"""

from __future__ import annotations

import contextlib
import io
import math
import struct
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import DFReader

from replay.formats.dataflash_bulk import DataflashScan, scan_dataflash

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
LOGS = (
    "copter313_2014-10-18_20-04-24.bin",
    "copter344_mechanical_failure.bin",
    "copter36_chibios.bin",
    "plane40_box_pilot.BIN",
    "sitl_copter_loiter.BIN",
    "sitl_plane_soaring.bin",
)
#: types whose every message and field is compared with pymavlink (where present); of the
#: other types a seeded sample of messages is compared
BROAD = (
    "IMU", "IMU2", "BARO", "GPS", "GPA", "MAG", "ATT", "POS", "AHR2", "XKF1", "NKF1", "EKF1",
    "SIM", "SIM2", "CTUN", "PARM", "MSG", "FMT", "FMTU", "MODE",
)  # fmt: skip
SAMPLE_PER_TYPE = 40
#: ``struct`` codes to *write* each format char (``M`` as ArduPilot's uint8_t)
STRUCT_CODES = {
    "a": "32h", "b": "b", "B": "B", "M": "B", "h": "h", "H": "H", "i": "i", "I": "I",
    "q": "q", "Q": "Q", "f": "f", "d": "d", "g": "e", "n": "4s", "N": "16s", "Z": "64s",
    "c": "h", "C": "H", "e": "i", "E": "I", "L": "i",
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _real(name: str) -> Path:
    path = REALDATA / name
    if not path.is_file():
        pytest.skip(f"real log {name} not present in {REALDATA} (it lives beside the repo)")
    return path


def _read_pymavlink(path: Path) -> tuple[dict[str, list], DFReader.DFReader_binary]:
    """Every message of pymavlink's DFReader loop, by type (its chatter silenced)."""
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        reader = DFReader.DFReader_binary(str(path), zero_time_base=False)
        out: dict[str, list] = defaultdict(list)
        while (msg := reader.recv_msg()) is not None:
            out[msg.get_type()].append(msg)
    return dict(out), reader


def _text(value: bytes) -> str:
    """A C string as pymavlink decodes it (UTF-8, else ISO-8859-1)."""
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        return value.decode("ISO-8859-1")


def _assert_column_equal(name: str, col: str, char: str, ours: np.ndarray, theirs: list) -> None:
    """One decoded column against pymavlink's attribute values of the same messages."""
    where = f"{name}.{col} ({char!r})"
    if char in "nNZ":
        if name == "FILE" and char == "Z":
            # pymavlink returns FILE data as raw bytes; numpy drops trailing NULs of S64
            assert [v.rstrip(b"\0") for v in theirs] == ours.tolist(), where
        else:
            assert [_text(v) for v in ours.tolist()] == theirs, where
    elif char == "a":
        assert np.array_equal(ours, np.array([list(v) for v in theirs], dtype=np.int16)), where
    elif char == "M":
        # pymavlink unpacks M as a signed int8 (struct "b"); ArduPilot writes a uint8_t
        assert np.array_equal(ours.astype(np.int8), np.array(theirs, dtype=np.int8)), where
    elif ours.dtype.kind == "f":
        ref = np.array(theirs, dtype=np.float64)
        assert np.array_equal(ours.astype(np.float64), ref, equal_nan=True), where
    else:
        assert ours.dtype.kind in "iu", where
        assert all(isinstance(v, int) for v in theirs), where
        assert np.array_equal(ours, np.array(theirs, dtype=ours.dtype)), where


def _assert_matches_pymavlink(
    scan: DataflashScan, ref: dict[str, list], rng: np.random.Generator, sample: int | None
) -> int:
    """Compare the values of every type (all rows of BROAD types, else a sample).

    Returns the number of values compared.
    """
    n_values = 0
    for name, msgs in sorted(ref.items()):
        arr = scan.messages[name]
        fmt = scan.formats[name]
        rows = np.arange(len(msgs))
        if sample is not None and name not in BROAD and rows.size > sample:
            rows = np.sort(rng.choice(rows, size=sample, replace=False))
        # pymavlink's column k is ours too; a duplicate name reads its last occurrence there
        their_cols = msgs[0].fmt.columns
        if name != "FMT":
            assert fmt.fmt_columns == tuple(their_cols), name
        for k, raw_col in enumerate(their_cols):
            if their_cols.index(raw_col) != k:
                continue
            last = len(their_cols) - 1 - their_cols[::-1].index(raw_col)
            col = fmt.columns[last]
            theirs = [getattr(msgs[r], raw_col) for r in rows.tolist()]
            _assert_column_equal(name, col, fmt.format[last], arr[col][rows], theirs)
            n_values += rows.size
    return n_values


def _fmt_message(type_id: int, name: str, fmt: str, columns: str, length: int | None = None):
    """Bytes of an FMT message (``length`` defaults to the consistent one)."""
    size = struct.calcsize("<" + "".join(STRUCT_CODES[c] for c in fmt))
    body = struct.pack(
        "<BB4s16s64s",
        type_id,
        size + 3 if length is None else length,
        name.encode(),
        fmt.encode(),
        columns.encode(),
    )
    return b"\xa3\x95\x80" + body


def _message(type_id: int, fmt: str, values: list) -> bytes:
    """Bytes of one message (values as they go on the wire; ``a`` as 32 ints)."""
    flat = []
    for char, value in zip(fmt, values, strict=True):
        flat.extend(value if char == "a" else [value])
    return bytes([0xA3, 0x95, type_id]) + struct.pack(
        "<" + "".join(STRUCT_CODES[c] for c in fmt), *flat
    )


def _counts(scan: DataflashScan) -> dict[str, int]:
    return {name: arr.size for name, arr in scan.messages.items()}


def _same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two decoded arrays hold the same values (NaN equal to NaN), offsets aside."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return all(
        np.array_equal(a[n], b[n], equal_nan=a.dtype[n].kind == "f")
        for n in a.dtype.names
        if n != "_offset"
    )


def _assert_same_messages(a: DataflashScan, b: DataflashScan, skip: tuple[str, ...] = ()):
    """Same types and values (byte offsets aside)."""
    assert set(a.messages) - set(skip) == set(b.messages) - set(skip)
    for name in set(a.messages) - set(skip):
        assert _same_rows(a.messages[name], b.messages[name]), name


@pytest.fixture(scope="module", params=LOGS)
def real_log(request) -> tuple[str, bytes, dict[str, list], DFReader.DFReader_binary]:
    """(file name, bytes, pymavlink messages by type, pymavlink reader) of each real log."""
    path = _real(request.param)
    ref, reader = _read_pymavlink(path)
    return request.param, path.read_bytes(), ref, reader


@pytest.fixture(scope="module")
def excerpt() -> tuple[bytes, DataflashScan]:
    """The messages of the first ~200 kB of a 4.5 log (cut at a message boundary)."""
    data = _real("sitl_copter_loiter.BIN").read_bytes()[:200_000]
    scan = scan_dataflash(data)
    ends = [
        int(arr["_offset"].max()) + scan.formats[name].length for name, arr in scan.messages.items()
    ]
    data = data[: max(ends)]
    return data, scan_dataflash(data)


def _boundaries(scan: DataflashScan) -> np.ndarray:
    """Sorted header offsets of all decoded messages."""
    return np.sort(np.concatenate([arr["_offset"] for arr in scan.messages.values()]))


# --------------------------------------------------------------------------------------------
# real logs against pymavlink
# --------------------------------------------------------------------------------------------
def test_counts_and_formats_match_pymavlink(real_log) -> None:
    name, data, ref, reader = real_log
    scan = scan_dataflash(data)
    assert _counts(scan) == {k: len(v) for k, v in ref.items()}
    assert scan.n_messages == sum(len(v) for v in ref.values())
    assert scan.n_bad_bytes == 0
    assert scan.n_unknown_type == 0
    assert scan.n_truncated in (0, 1)
    # copter344 (3.4.4) has an FMT for BAR3 with Length 33 and format "QffcfI" (29 bytes)
    assert scan.n_format_errors == (1 if name.startswith("copter344") else 0)
    if name.startswith("copter344"):
        assert "BAR3" not in scan.formats
    # the layouts equal pymavlink's, FMTU units and instance fields included
    for fmt in scan.formats.values():
        theirs = reader.formats[fmt.type_id]
        assert (theirs.name, theirs.len, theirs.format) == (fmt.name, fmt.length, fmt.format)
        if fmt.name == "FMT":
            continue
        assert tuple(theirs.columns) == fmt.fmt_columns
        assert theirs.instance_field == fmt.instance_column
        if theirs.units is None:
            assert fmt.units is None
            continue
        # pymavlink folds the MULT into a unit prefix for columns without a format multiplier
        expect = []
        for k, unit in enumerate(fmt.units):
            mult = fmt.multipliers[k]
            if unit and fmt.format[k] not in "cCeEL" and not math.isnan(mult):
                prefix = DFReader.MULT_TO_PREFIX.get(mult)
                unit = f"{prefix}{unit}" if prefix is not None else f"{mult:.4g} {unit}"
            expect.append(unit)
        assert list(theirs.units) == expect, fmt.name


def test_values_match_pymavlink(real_log) -> None:
    _, data, ref, _ = real_log
    scan = scan_dataflash(data)
    rng = np.random.default_rng(20240611)
    assert _assert_matches_pymavlink(scan, ref, rng, SAMPLE_PER_TYPE) > 10_000
    present = set(BROAD) & set(ref)
    assert {"IMU", "GPS", "ATT", "PARM", "FMT"} <= present


def test_legacy_copter313_layouts() -> None:
    """ArduCopter 3.1.3: TimeMS stamps, GPS week time, and a 4-column FMT for FMT itself."""
    scan = scan_dataflash(_real("copter313_2014-10-18_20-04-24.bin").read_bytes())
    assert scan.formats["IMU"].columns[0] == "TimeMS"
    gps = scan.messages["GPS"]
    assert {"TimeMS", "Week", "T", "Lat", "Lng"} <= set(gps.dtype.names)
    assert gps["Lat"].dtype == np.float64 and np.all(np.abs(gps["Lat"]) <= 90.0)
    # GPS.TimeMS is the GPS time of week (ms), GPS.T the time since boot (ms)
    assert np.all(gps["TimeMS"] < 7 * 86_400_000) and np.all(np.diff(gps["T"].astype(int)) >= 0)
    # the log's FMT for type 128 lists only Type,Length,Name,Format: FMT keeps its own layout
    assert scan.formats["FMT"].columns == ("Type", "Length", "Name", "Format", "Columns")
    assert scan.messages["FMT"]["Columns"][scan.messages["FMT"]["Name"] == b"IMU"][0].startswith(
        b"TimeMS,"
    )
    assert "STRT" in scan.formats and scan.formats["STRT"].length == 3


def test_instances_of_45_log() -> None:
    scan = scan_dataflash(_real("sitl_copter_loiter.BIN").read_bytes())
    assert scan.formats["IMU"].instance_column == "I"
    assert scan.formats["XKF1"].instance_column == "C"
    assert set(np.unique(scan.messages["IMU"]["I"]).tolist()) == {0, 1}
    assert scan.formats["IMU"].units[0] == "s" and scan.formats["IMU"].multipliers[0] == 1e-6
    for name in ("IMU", "XKF1", "SIM2"):
        assert np.all(np.diff(scan.messages[name]["_offset"]) > 0)


def test_names_filter(excerpt) -> None:
    data, full = excerpt
    some = scan_dataflash(data, names=["IMU", "BARO", "FMTU", "NOPE"])
    assert set(some.messages) == {"IMU", "BARO", "FMTU"}
    for name, arr in some.messages.items():
        assert arr.dtype == full.messages[name].dtype
        assert _same_rows(arr, full.messages[name])
        assert np.array_equal(arr["_offset"], full.messages[name]["_offset"])
    counters = ("n_messages", "n_bad_bytes", "n_unknown_type", "n_truncated", "n_format_errors")
    for attr in counters:
        assert getattr(some, attr) == getattr(full, attr)
    assert some.formats.keys() == full.formats.keys()
    assert some.formats["IMU"].units == full.formats["IMU"].units
    one = scan_dataflash(data, names="IMU")
    assert list(one.messages) == ["IMU"]
    assert scan_dataflash(data, names=[]).messages == {}


# --------------------------------------------------------------------------------------------
# synthetic logs
# --------------------------------------------------------------------------------------------
#: every format char, in two types (a format string has at most 16 chars)
ALL_CHARS = ("abBMhHiIqQfd", "gnNZcCeEL")


def _all_chars_values(fmt: str, rng: np.random.Generator, k: int) -> list:
    """Wire values for one message of format ``fmt`` (edge values in rows 0 and 1 mod 3)."""
    edge = k % 3
    ints = {
        "b": (-128, 127), "B": (0, 255), "M": (0, 255), "h": (-32768, 32767),
        "H": (0, 65535), "i": (-(2**31), 2**31 - 1), "I": (0, 2**32 - 1),
        "q": (-(2**63), 2**63 - 1), "Q": (0, 2**64 - 1), "c": (-32768, 32767),
        "C": (0, 65535), "e": (-(2**31), 2**31 - 1), "E": (0, 2**32 - 1),
        "L": (-1_800_000_000, 1_800_000_000),
    }  # fmt: skip
    values: list = []
    for char in fmt:
        if char in ints:
            low, high = ints[char]
            mid = int(rng.integers(low, high, dtype=np.uint64 if char == "Q" else np.int64))
            values.append(low if edge == 0 else high if edge == 1 else mid)
        elif char == "a":
            values.append([int(x) for x in rng.integers(-32768, 32768, size=32)])
        elif char in "fdg":
            x = float(rng.normal() * 1e3) if edge == 2 else (math.nan if edge else -0.0)
            values.append(float(np.float16(x)) if char == "g" else x)
        else:
            width = {"n": 4, "N": 16, "Z": 64}[char]
            text = bytes(rng.integers(32, 127, size=int(rng.integers(0, width + 1))).tolist())
            values.append(text + (b"\0junk" if edge == 2 else b""))
    return values


def test_every_format_char_matches_pymavlink(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    log = b""
    for type_id, fmt in zip((200, 201), ALL_CHARS, strict=True):
        name = f"AL{type_id - 199}"
        log += _fmt_message(type_id, name, fmt, ",".join(f"C{c}" for c in fmt))
    for k in range(30):
        for type_id, fmt in zip((200, 201), ALL_CHARS, strict=True):
            log += _message(type_id, fmt, _all_chars_values(fmt, rng, k))
    path = tmp_path / "all.bin"
    path.write_bytes(log)
    scan = scan_dataflash(log)
    ref, _ = _read_pymavlink(path)
    assert _counts(scan) == {"FMT": 2, "AL1": 30, "AL2": 30} == {k: len(v) for k, v in ref.items()}
    _assert_matches_pymavlink(scan, ref, rng, None)
    one, two = scan.messages["AL1"], scan.messages["AL2"]
    assert one.dtype["Ca"] == np.dtype(("<i2", (32,)))
    assert one["CM"][1] == 255  # pymavlink says -1
    assert one["CQ"][1] == 2**64 - 1 and one["Cq"][0] == -(2**63)
    assert two["CL"].dtype == np.float64 and two["CL"][0] == -1_800_000_000 / 1e7
    assert two["Cc"][0] == -327.68 and two["CE"][1] == (2**32 - 1) / 100.0
    assert two["Cg"].dtype == np.float32
    # a C string ends at its first NUL
    assert b"\0" not in b"".join(two["CZ"].tolist()) and b"junk" not in two["CZ"][2]
    assert (scan.n_bad_bytes, scan.n_unknown_type, scan.n_format_errors) == (0, 0, 0)


def test_layout_rules() -> None:
    """Duplicate columns, repeated and redefined FMTs, names shared by type ids."""
    log = b"".join(
        [
            _fmt_message(10, "DUP", "Bhh", "A,A,A_2"),
            _message(10, "Bhh", [1, 2, 3]),
            _fmt_message(10, "DUP", "Bhh", "A,A,A_2"),  # identical repeat
            _message(10, "Bhh", [4, 5, 6]),
            # same name and layout under another id: merged in file order
            _fmt_message(11, "DUP", "Bhh", "A,A,A_2"),
            _message(11, "Bhh", [7, 8, 9]),
            _message(10, "Bhh", [10, 11, 12]),
            # a name redefined with another layout: the later layout wins
            _fmt_message(20, "CHG", "B", "X"),
            _message(20, "B", [1]),
            _fmt_message(21, "CHG", "H", "Y"),
            _message(21, "H", [500]),
            _message(20, "B", [2]),
            # an id redefined with another name: messages follow the latest FMT
            _fmt_message(30, "OLD", "i", "V"),
            _message(30, "i", [-5]),
            _fmt_message(30, "NEW", "f", "W"),
            _message(30, "f", [2.5]),
            _fmt_message(40, "NOC", "BB", ""),  # no column names
            _message(40, "BB", [1, 2]),
            _fmt_message(41, "OFS", "B", "_offset"),
            _message(41, "B", [9]),
        ]
    )
    scan = scan_dataflash(log)
    dup = scan.messages["DUP"]
    assert scan.formats["DUP"].columns == ("A", "A_3", "A_2")
    assert scan.formats["DUP"].fmt_columns == ("A", "A", "A_2")
    assert dup["A"].tolist() == [1, 4, 7, 10] and dup["A_3"].tolist() == [2, 5, 8, 11]
    assert np.all(np.diff(dup["_offset"]) > 0) and scan.formats["DUP"].type_id == 11
    assert scan.messages["CHG"].dtype.names == ("_offset", "Y")
    assert scan.messages["CHG"]["Y"].tolist() == [500]
    assert scan.messages["OLD"]["V"].tolist() == [-5]
    assert scan.messages["NEW"]["W"].tolist() == [2.5]
    assert scan.formats["NOC"].columns == ("_col0", "_col1")
    assert scan.messages["OFS"]["_offset_2"].tolist() == [9]
    # CHG's first layout (one FMT, two messages) is dropped
    assert scan.n_format_errors == 1 and scan.n_unknown_type == 2
    assert scan.n_messages == 9 + 4 + 1 + 2 + 2  # FMTs, DUP, CHG, OLD and NEW, NOC and OFS
    assert (scan.n_bad_bytes, scan.n_truncated) == (0, 0)


def test_units_from_fmtu() -> None:
    log = b"".join(
        [
            _fmt_message(1, "UNIT", "QbZ", "TimeUS,Id,Label"),
            _fmt_message(2, "MULT", "Qbd", "TimeUS,Id,Mult"),
            _fmt_message(3, "FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds"),
            _fmt_message(9, "SENS", "QBfL", "TimeUS,I,Val,Lat"),
            _message(1, "QbZ", [0, ord("s"), b"s"]),
            _message(1, "QbZ", [0, ord("#"), b"instance"]),
            _message(2, "Qbd", [0, ord("F"), float(np.float32(1e-6))]),
            _message(2, "Qbd", [0, ord("-"), 0.0]),
            _message(3, "QBNN", [0, 9, b"s#sd", b"F--G"]),
            _message(9, "QBfL", [1, 0, 1.5, 10]),
        ]
    )
    fmt = scan_dataflash(log).formats["SENS"]
    assert fmt.units == ("s", "instance", "s", "")
    assert fmt.multipliers[:3] == (1e-6, 0.0, 0.0) and math.isnan(fmt.multipliers[3])
    assert fmt.instance_column == "I"
    assert scan_dataflash(log).formats["UNIT"].units is None


# --------------------------------------------------------------------------------------------
# robustness
# --------------------------------------------------------------------------------------------
def test_bad_input_types() -> None:
    for bad in ("A3 95", 17, None, [0xA3, 0x95], 1.5):
        with pytest.raises(TypeError):
            scan_dataflash(bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        scan_dataflash(np.array([b"x"], dtype=object))
    with pytest.raises(TypeError):
        scan_dataflash(b"", names=[1])  # type: ignore[list-item]
    empty = scan_dataflash(b"")
    assert empty.messages == {} and empty.n_messages == 0 and empty.n_bad_bytes == 0


def test_input_kinds_agree(excerpt) -> None:
    data, scan = excerpt
    for variant in (bytearray(data), memoryview(data), np.frombuffer(data, dtype=np.uint8).copy()):
        _assert_same_messages(scan_dataflash(variant), scan)
    assert scan.n_messages > 3000 and scan.n_bad_bytes == 0 and scan.n_truncated == 0


def test_garbage_between_messages(excerpt) -> None:
    data, scan = excerpt
    rng = np.random.default_rng(11)
    bounds = _boundaries(scan)
    cuts = np.sort(rng.choice(bounds[1:], size=25, replace=False)).tolist()
    # garbage of random bytes, zeros, 0xFF, and false headers of a known type id
    imu_id = scan.formats["IMU"].type_id
    garbage = [bytes(rng.integers(0, 256, size=int(rng.integers(1, 300))).tolist()) for _ in cuts]
    garbage[0] = b"\0" * 512
    garbage[1] = b"\xff" * 249
    garbage[2] = bytes([0xA3, 0x95, imu_id]) + b"\x01" * 10
    garbage[3] = bytes([0xA3, 0x95, 0x80, 0xA3])
    garbage[4] = bytes([0xA3])
    pieces, prev = [], 0
    for cut, junk in zip(cuts, garbage, strict=True):
        pieces += [data[prev:cut], junk]
        prev = cut
    pieces.append(data[prev:])
    dirty = b"".join(pieces)
    got = scan_dataflash(dirty)
    _assert_same_messages(got, scan)
    assert got.n_messages == scan.n_messages
    assert got.n_bad_bytes == sum(len(g) for g in garbage)
    assert got.n_truncated == 0 and got.n_format_errors == 0


def test_truncated_final_message(excerpt) -> None:
    data, scan = excerpt
    last = int(_boundaries(scan)[-1])
    for keep in (1, 2, 3, 7, len(data) - last - 1):
        got = scan_dataflash(data[: last + keep])
        assert got.n_truncated == 1, keep
        assert got.n_messages == scan.n_messages - 1
        assert got.n_bad_bytes == 0 and got.n_unknown_type == 0
    assert scan_dataflash(data + b"\xa3\x95").n_truncated == 1
    tail = scan_dataflash(data + b"\x00\x01\x02")
    assert (tail.n_truncated, tail.n_bad_bytes, tail.n_messages) == (0, 3, scan.n_messages)


def test_corrupted_header_byte(excerpt) -> None:
    data, scan = excerpt
    bounds = _boundaries(scan)
    imu = scan.messages["IMU"]
    target = int(imu["_offset"][5])
    length = scan.formats["IMU"].length
    for k, value in ((0, 0x00), (1, 0x00), (0, 0x95)):
        bad = bytearray(data)
        bad[target + k] = value
        got = scan_dataflash(bytes(bad))
        assert got.n_messages == scan.n_messages - 1
        assert got.n_bad_bytes == length
        assert got.n_truncated == 0
        assert got.messages["IMU"].size == imu.size - 1
        kept = np.delete(imu, 5)
        assert _same_rows(got.messages["IMU"], kept)
        assert np.array_equal(got.messages["IMU"]["_offset"], kept["_offset"])
        _assert_same_messages(got, scan, skip=("IMU",))
    assert target in bounds


def test_unknown_type_id(excerpt) -> None:
    data, scan = excerpt
    used = {fmt.type_id for fmt in scan.formats.values()}
    unused = next(t for t in range(255, 0, -1) if t not in used)
    bounds = _boundaries(scan).tolist()
    at = bounds[len(bounds) // 2]
    foreign = bytes([0xA3, 0x95, unused]) + bytes(range(30))
    got = scan_dataflash(data[:at] + foreign + data[at:])
    _assert_same_messages(got, scan)
    assert (got.n_unknown_type, got.n_bad_bytes, got.n_messages) == (1, 33, scan.n_messages)
    # a message whose type id was changed to an unused one
    bad = bytearray(data)
    target = bounds[len(bounds) // 3]
    victim = next(n for n, a in scan.messages.items() if target in a["_offset"])
    bad[target + 2] = unused
    got = scan_dataflash(bytes(bad))
    assert got.n_unknown_type == 1 and got.n_messages == scan.n_messages - 1
    assert got.n_bad_bytes == scan.formats[victim].length
    _assert_same_messages(got, scan, skip=(victim,))


def test_corrupted_fmt(excerpt) -> None:
    data, scan = excerpt
    fmts = scan.messages["FMT"]
    row = int(np.flatnonzero(fmts["Name"] == b"BARO")[0])
    at = int(fmts["_offset"][row])
    n_baro = scan.messages["BARO"].size
    # an unknown format char: the FMT is ignored, BARO messages are still framed by its length
    bad = bytearray(data)
    bad[at + 9] = ord("?")
    got = scan_dataflash(bytes(bad))
    assert got.n_format_errors == 1 and "BARO" not in got.formats
    assert got.n_unknown_type == n_baro and got.n_bad_bytes == 0
    assert got.n_messages == scan.n_messages - n_baro
    _assert_same_messages(got, scan, skip=("BARO", "FMT"))
    # a wrong Length: the FMT is ignored, BARO messages are skipped, nothing else is lost
    for wrong in (scan.formats["BARO"].length - 4, scan.formats["BARO"].length + 9, 0):
        bad = bytearray(data)
        bad[at + 4] = wrong
        got = scan_dataflash(bytes(bad))
        assert got.n_format_errors == 1 and "BARO" not in got.messages
        assert got.n_messages == scan.n_messages - n_baro
        _assert_same_messages(got, scan, skip=("BARO", "FMT"))
        assert got.messages["FMT"].size == fmts.size
    # an FMT that tries to redefine FMT itself is ignored
    bad = bytearray(data)
    bad[at + 3] = 0x80
    got = scan_dataflash(bytes(bad))
    assert got.n_format_errors == 1
    assert got.formats["FMT"].columns == ("Type", "Length", "Name", "Format", "Columns")


def test_message_before_its_fmt() -> None:
    body = _message(50, "If", [3, 1.0])
    log = _fmt_message(60, "OTH", "B", "X") + body + _fmt_message(50, "LATE", "If", "T,V") + body
    got = scan_dataflash(log)
    assert _counts(got) == {"FMT": 2, "LATE": 1}
    assert (got.n_unknown_type, got.n_bad_bytes) == (1, len(body))


@settings(deadline=None, max_examples=100)
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete"]),
            st.floats(0.0, 1.0, allow_nan=False),
            st.binary(min_size=1, max_size=40),
        ),
        max_size=8,
    ),
    keep=st.floats(0.0, 1.0, allow_nan=False),
)
def test_mutations_never_raise_or_invent_messages(excerpt, edits, keep) -> None:
    data, scan = excerpt
    buf = bytearray(data)
    for kind, where, blob in edits:
        at = int(where * len(buf))
        if kind == "flip":
            buf[at : at + len(blob)] = bytes(
                b ^ x for b, x in zip(buf[at : at + len(blob)], blob, strict=False)
            )
        elif kind == "insert":
            buf[at:at] = blob
        else:
            del buf[at : at + len(blob)]
    cut = bytes(buf[: int(keep * len(buf))])
    got = scan_dataflash(cut)
    assert 0 <= got.n_messages <= scan.n_messages
    assert 0 <= got.n_bad_bytes <= len(cut) and got.n_truncated in (0, 1)
    assert got.n_unknown_type >= 0 and got.n_format_errors >= 0
    assert sum(a.size for a in got.messages.values()) == got.n_messages
    for name, arr in got.messages.items():
        offsets = arr["_offset"]
        assert np.all(np.diff(offsets) > 0)
        assert np.all(offsets + got.formats[name].length <= len(cut))
        heads = np.frombuffer(cut, dtype=np.uint8)
        assert np.all(heads[offsets] == 0xA3) and np.all(heads[offsets + 1] == 0x95)
