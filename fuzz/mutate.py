"""Mutations of a log file's bytes, generic and aware of each format's records.

Every mutation is recorded as a *splice* ``(position, bytes removed, bytes inserted)`` on the
buffer as it stands after the splices before it, so that a mutant is replayed exactly from its
clean seed and its recipe (:func:`apply`), and shrunk by dropping splices (:func:`minimise`).
The generators draw from a seeded :class:`numpy.random.Generator`; the same seed and index give
the same mutant on every machine.

The operators (:data:`OPERATORS`, by name):

* generic: byte and bit flips, truncation, inserted garbage, deleted spans, "interesting"
  integers (0, -1, 2^31 - 1, 2^63 ... in 1, 2, 4 and 8 bytes, both byte orders), NaN / inf /
  denormal / huge floats (float32 and float64) at aligned offsets;
* records (each format's framing, :func:`records`): a record duplicated, repeated a thousand
  times, deleted, or swapped with the next (reordered), and its length field set to an
  interesting value (an absurd length or count);
* per format: DataFlash FMT messages with a wrong length, type number, name or format
  characters; ULog 'F' definitions with unknown types, huge or zero array lengths, or fields
  dropped, and 'A' / 'D' messages naming other ids; MCAP chunks that claim huge uncompressed
  or record sizes, or another compression; MAVLink frames of a tlog whose float fields are
  set to NaN / inf / denormals with their CRC made good again (so that the values, not the
  CRC check, are what the reader meets).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

Splice = tuple[int, int, bytes]

#: integers a parser trips on: zero, sign and width boundaries
INTERESTING = (0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0x8000, 0xFFFF, 0x7FFFFFFF, 0x80000000,
               0xFFFFFFFF, 2**62, 2**63 - 1, 2**63, 2**64 - 1)  # fmt: skip
#: float bit patterns: NaN, +-inf, the smallest denormal, the largest finite, -0
_SPECIAL = (float("nan"), float("inf"), float("-inf"))
FLOATS32 = (*(struct.pack("<f", v) for v in (*_SPECIAL, 3.4e38, -0.0)), b"\x01" + bytes(3))
FLOATS64 = (*(struct.pack("<d", v) for v in (*_SPECIAL, 1.7e308, -0.0)), b"\x01" + bytes(7))

DATAFLASH_HEAD = b"\xa3\x95"
MCAP_MAGIC = b"\x89MCAP0\r\n"
ULOG_HEADER_BYTES = 16
DATAFLASH_FORMAT_CHARS = b"abBhHiIfdnNZcCeEqQLM"


@dataclass(frozen=True)
class Record:
    """One record of the file's framing: bytes ``[start, end)``; ``length_at`` / ``length_size``
    locate its length field (little-endian, ``length_size`` 0 where it has none); ``kind`` its
    type (DataFlash message id, MCAP opcode, ULog message type, MAVLink message id)."""

    start: int
    end: int
    kind: int
    length_at: int
    length_size: int


def _interesting_int(rng: np.random.Generator, width: int) -> bytes:
    value = int(INTERESTING[rng.integers(len(INTERESTING))]) & ((1 << (8 * width)) - 1)
    return value.to_bytes(width, "big" if rng.random() < 0.2 else "little")


# --- records ------------------------------------------------------------------------------


def records(data: bytes, fmt: str) -> list[Record]:
    """The records of ``data`` as far as its framing parses (to the first thing that does not).

    Parameters
    ----------
    data : bytes
    fmt : {"dataflash", "tlog", "mcap", "ulog"}
    """
    return _SCANNERS[fmt](data)


def _dataflash_records(data: bytes) -> list[Record]:
    """Messages from one ``A3 95`` head to the next (DataFlash has no length field: it comes
    from the FMT of the type byte)."""
    b = np.frombuffer(data, np.uint8)
    heads = np.flatnonzero((b[:-1] == DATAFLASH_HEAD[0]) & (b[1:] == DATAFLASH_HEAD[1]))
    heads = [int(h) for h in heads if h + 2 < len(data)]
    if not heads:
        return []
    ends = [*heads[1:], len(data)]
    return [Record(a, b, data[a + 2], 0, 0) for a, b in zip(heads, ends, strict=True)]


def _tlog_records(data: bytes) -> list[Record]:
    """8-byte big-endian time, then a MAVLink 1 (FE) or 2 (FD) frame."""
    out, i = [], 0
    while i + 18 <= len(data):
        magic, n = data[i + 8], data[i + 9]
        if magic == 0xFD:
            size = 12 + n + (13 if data[i + 10] & 1 else 0)
            msgid = int.from_bytes(data[i + 15 : i + 18], "little")
        elif magic == 0xFE:
            size, msgid = 8 + n, data[i + 13]
        else:
            break
        if i + 8 + size > len(data):
            break
        out.append(Record(i, i + 8 + size, msgid, i + 9, 1))
        i += 8 + size
    return out


def _mcap_records(data: bytes) -> list[Record]:
    """After the 8-byte magic: opcode u8, length u64, content."""
    out, i = [], len(MCAP_MAGIC)
    while i + 9 <= len(data):
        n = int.from_bytes(data[i + 1 : i + 9], "little")
        if i + 9 + n > len(data):
            break
        out.append(Record(i, i + 9 + n, data[i], i + 1, 8))
        i += 9 + n
    return out


def _ulog_records(data: bytes) -> list[Record]:
    """After the 16-byte header: size u16, type u8, payload."""
    out, i = [], ULOG_HEADER_BYTES
    while i + 3 <= len(data):
        n = int.from_bytes(data[i : i + 2], "little")
        if i + 3 + n > len(data):
            break
        out.append(Record(i, i + 3 + n, data[i + 2], i, 2))
        i += 3 + n
    return out


_SCANNERS: dict[str, Callable[[bytes], list[Record]]] = {
    "dataflash": _dataflash_records,
    "tlog": _tlog_records,
    "mcap": _mcap_records,
    "ulog": _ulog_records,
}


# --- generic operators --------------------------------------------------------------------


def _pos(rng: np.random.Generator, data: bytes, align: int = 1) -> int:
    return int(rng.integers(0, max(1, len(data) // align))) * align


def op_flip(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """1 to 32 bytes set to random values."""
    return [
        (_pos(rng, data), 1, bytes([int(rng.integers(256))]))
        for _ in range(int(rng.integers(1, 33)))
    ]


def op_bits(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """1 to 8 single-bit flips."""
    out = []
    for _ in range(int(rng.integers(1, 9))):
        p = _pos(rng, data)
        if p < len(data):
            out.append((p, 1, bytes([data[p] ^ (1 << int(rng.integers(8)))])))
    return out


def op_truncate(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """Cut off at a random byte."""
    p = _pos(rng, data)
    return [(p, len(data) - p, b"")]


def op_garbage(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """1 to 4096 random bytes inserted."""
    n = int(rng.integers(1, 4097))
    return [(_pos(rng, data), 0, rng.integers(0, 256, n, dtype=np.uint8).tobytes())]


def op_delete(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A span of 1 to 4096 bytes removed."""
    p = _pos(rng, data)
    return [(p, min(len(data) - p, int(rng.integers(1, 4097))), b"")]


def op_integer(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """An interesting integer of 1, 2, 4 or 8 bytes written over a random offset."""
    width = int(rng.choice([1, 2, 4, 8]))
    return [(_pos(rng, data), width, _interesting_int(rng, width))]


def op_float(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """1 to 16 NaN / inf / denormal / huge floats written over aligned offsets."""
    out = []
    for _ in range(int(rng.integers(1, 17))):
        table = FLOATS32 if rng.random() < 0.6 else FLOATS64
        value = table[int(rng.integers(len(table)))]
        out.append((_pos(rng, data, len(value)), len(value), value))
    return out


# --- record operators ---------------------------------------------------------------------


def _record(data: bytes, rng: np.random.Generator, fmt: str, kinds=None) -> Record | None:
    recs = records(data, fmt)
    if kinds is not None:
        recs = [r for r in recs if r.kind in kinds]
    return recs[int(rng.integers(len(recs)))] if recs else None


def op_duplicate(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A record (or a run of up to 8) repeated once to three times in place."""
    recs = records(data, fmt)
    if not recs:
        return []
    i = int(rng.integers(len(recs)))
    j = min(len(recs), i + int(rng.integers(1, 9)))
    a, b = recs[i].start, recs[j - 1].end
    return [(b, 0, data[a:b] * int(rng.integers(1, 4)))]


#: what :func:`op_repeat` adds at most, bytes (the inputs stay of a log's size)
REPEAT_BYTES = 4 << 20


def op_repeat(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """One record repeated up to 1000 times (at most :data:`REPEAT_BYTES`): work and memory
    from a short stretch of file."""
    r = _record(data, rng, fmt)
    if r is None:
        return []
    count = max(1, min(1000, REPEAT_BYTES // max(1, r.end - r.start)))
    return [(r.end, 0, data[r.start : r.end] * count)]


def op_drop(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A record removed."""
    r = _record(data, rng, fmt)
    return [] if r is None else [(r.start, r.end - r.start, b"")]


def op_reorder(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A record swapped with one up to 50 records later."""
    recs = records(data, fmt)
    if len(recs) < 2:
        return []
    i = int(rng.integers(len(recs) - 1))
    j = min(len(recs) - 1, i + int(rng.integers(1, 51)))
    a, b = recs[i], recs[j]
    middle = data[a.end : b.start]
    return [(a.start, b.end - a.start, data[b.start : b.end] + middle + data[a.start : a.end])]


def op_length(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A record's length field set to an interesting value (an absurd size)."""
    recs = [r for r in records(data, fmt) if r.length_size]
    if not recs:
        return []
    r = recs[int(rng.integers(len(recs)))]
    value = int(INTERESTING[rng.integers(len(INTERESTING))])
    value &= (1 << (8 * r.length_size)) - 1
    return [(r.length_at, r.length_size, value.to_bytes(r.length_size, "little"))]


# --- per-format operators -----------------------------------------------------------------


def op_dataflash_fmt(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A FMT message (type 128: Type u8, Length u8, Name char[4], Format char[16], Columns
    char[64]) with its length, type, name or format characters changed."""
    if fmt != "dataflash":
        return []
    r = _record(data, rng, fmt, kinds={128})
    if r is None or r.end - r.start < 25:
        return []
    body = r.start + 3
    choice = int(rng.integers(5))
    if choice == 0:  # the message length it states
        length = int(rng.choice([0, 1, 2, 3, 4, 255, int(rng.integers(256))]))
        return [(body + 1, 1, bytes([length]))]
    if choice == 1:  # the type it defines (another's, or FMT's own)
        return [(body, 1, bytes([int(rng.choice([128, 0, 255, int(rng.integers(256))]))]))]
    if choice == 2:  # the name
        return [(body + 2, 4, rng.integers(32, 127, 4, dtype=np.uint8).tobytes())]
    chars = bytearray(data[body + 6 : body + 22])
    for _ in range(int(rng.integers(1, 5))):
        k = int(rng.integers(16))
        pool = DATAFLASH_FORMAT_CHARS if choice == 3 else bytes(range(1, 256))
        chars[k] = pool[int(rng.integers(len(pool)))]
    return [(body + 6, 16, bytes(chars))]


_ULOG_TYPES = ("uint128_t", "float[65535]", "char[0]", "double[3]", "uint8_t", "bool[999999]",
               "nosuchtype", "int64_t[4294967295]")  # fmt: skip


def op_ulog_definition(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A ULog 'F' definition with one field's type replaced, a field dropped, or the name
    changed; its size header kept consistent, so the parser reads it as a definition. Or an
    'A' / 'D' message's id changed."""
    if fmt != "ulog":
        return []
    if rng.random() < 0.3:
        r = _record(data, rng, fmt, kinds={ord("A"), ord("D")})
        if r is None:
            return []
        at = r.start + 3 + (1 if r.kind == ord("A") else 0)
        return [(at, 2, _interesting_int(rng, 2))]
    r = _record(data, rng, fmt, kinds={ord("F")})
    if r is None:
        return []
    text = data[r.start + 3 : r.end].decode("latin-1")
    name, _, body = text.partition(":")
    fields = [f for f in body.split(";") if f]
    if not fields:
        return []
    k = int(rng.integers(len(fields)))
    choice = int(rng.integers(3))
    if choice == 0:
        field = fields[k].partition(" ")[2]
        fields[k] = f"{_ULOG_TYPES[int(rng.integers(len(_ULOG_TYPES)))]} {field}"
    elif choice == 1 and len(fields) > 1:
        del fields[k]
    else:
        name = name[: int(rng.integers(len(name) + 1))] + "x"
    payload = f"{name}:{';'.join(fields)};".encode("latin-1")
    return [(r.start, r.end - r.start, struct.pack("<HB", len(payload), ord("F")) + payload)]


def op_mcap_chunk(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """An MCAP chunk (opcode 6: start u64, end u64, uncompressed_size u64, uncompressed_crc
    u32, compression string, records u64-length byte array) claiming a huge uncompressed or
    records size, or another compression."""
    if fmt != "mcap":
        return []
    r = _record(data, rng, fmt, kinds={6})
    if r is None or r.end - r.start < 9 + 36:
        return []
    body = r.start + 9
    choice = int(rng.integers(3))
    if choice == 0:
        return [(body + 16, 8, _interesting_int(rng, 8))]
    comp_len = int.from_bytes(data[body + 28 : body + 32], "little")
    if choice == 1:
        return [(body + 32 + comp_len, 8, _interesting_int(rng, 8))]
    name = [b"", b"lz4", b"zstd", b"gzip", b"\xff" * 3][int(rng.integers(5))]
    return [(body + 28, 4 + comp_len, struct.pack("<I", len(name)) + name)]


def _mavlink_crc(frame: bytes, crc_extra: int) -> bytes:
    from pymavlink.generator.mavcrc import x25crc

    crc = x25crc(frame[1:])
    crc.accumulate([crc_extra])
    return struct.pack("<H", crc.crc)


def op_tlog_values(data: bytes, rng: np.random.Generator, fmt: str) -> list[Splice]:
    """A MAVLink 2 frame's payload with 1 to 4 float32 slots set to NaN / inf / denormal /
    huge, and its CRC made good (so the reader sees the values)."""
    if fmt != "tlog":
        return []
    from pymavlink.dialects.v20 import ardupilotmega

    recs = [r for r in records(data, fmt) if data[r.start + 8] == 0xFD]
    recs = [r for r in recs if r.kind in ardupilotmega.mavlink_map]
    if not recs:
        return []
    r = recs[int(rng.integers(len(recs)))]
    n = data[r.start + 9]
    if n < 4:
        return []
    frame = bytearray(data[r.start + 8 : r.start + 8 + 10 + n])
    for _ in range(int(rng.integers(1, 5))):
        k = 10 + int(rng.integers(n // 4)) * 4
        frame[k : k + 4] = FLOATS32[int(rng.integers(len(FLOATS32)))]
    crc = _mavlink_crc(bytes(frame), ardupilotmega.mavlink_map[r.kind].crc_extra)
    return [(r.start + 8, 12 + n, bytes(frame) + crc)]


Operator = Callable[[bytes, np.random.Generator, str], list[Splice]]

OPERATORS: dict[str, Operator] = {
    "flip": op_flip,
    "bits": op_bits,
    "truncate": op_truncate,
    "garbage": op_garbage,
    "delete": op_delete,
    "integer": op_integer,
    "float": op_float,
    "duplicate": op_duplicate,
    "repeat": op_repeat,
    "drop": op_drop,
    "reorder": op_reorder,
    "length": op_length,
    "dataflash-fmt": op_dataflash_fmt,
    "ulog-definition": op_ulog_definition,
    "mcap-chunk": op_mcap_chunk,
    "tlog-values": op_tlog_values,
}

#: the operators that apply to each format
FORMAT_OPERATORS: dict[str, tuple[str, ...]] = {
    fmt: tuple(
        name
        for name in OPERATORS
        if ("-" not in name or name.startswith(fmt + "-"))
        and not (fmt == "dataflash" and name == "length")  # its lengths are in the FMTs
    )
    for fmt in ("dataflash", "tlog", "mcap", "ulog")
}


# --- mutants ------------------------------------------------------------------------------


def apply(data: bytes, splices: Sequence[Splice]) -> bytes:
    """``data`` with each splice applied in turn (positions past the end clamp to it)."""
    buf = bytearray(data)
    for pos, n, new in splices:
        pos = min(pos, len(buf))
        buf[pos : pos + n] = new
    return bytes(buf)


@dataclass(frozen=True)
class Mutant:
    """A mutated log: the seed's name, the operators used and the splices that make it."""

    seed: str
    operators: tuple[str, ...]
    splices: tuple[Splice, ...]

    def as_json(self) -> dict:
        return {
            "seed": self.seed,
            "operators": list(self.operators),
            "splices": [[p, n, b.hex()] for p, n, b in self.splices],
        }

    @classmethod
    def from_json(cls, d: dict) -> Mutant:
        return cls(
            d["seed"],
            tuple(d["operators"]),
            tuple((int(p), int(n), bytes.fromhex(b)) for p, n, b in d["splices"]),
        )


def mutant(seeds: dict[str, bytes], fmt: str, seed: int, index: int) -> Mutant:
    """The ``index``-th mutant of the run ``seed``: one of the format's seed logs, with one to
    four operators applied in turn.

    Parameters
    ----------
    seeds : dict
        Seed logs of the format, by name (their order is the draw's).
    fmt : {"dataflash", "tlog", "mcap", "ulog"}
    seed, index : int
    """
    rng = np.random.default_rng([seed, index])
    names = sorted(seeds)
    name = names[int(rng.integers(len(names)))]
    data = seeds[name]
    ops = FORMAT_OPERATORS[fmt]
    used, splices = [], []
    for _ in range(int(rng.choice([1, 1, 2, 3, 4]))):
        op = ops[int(rng.integers(len(ops)))]
        new = OPERATORS[op](data, rng, fmt)
        if new:
            used.append(op)
            splices += new
            data = apply(data, new)
    return Mutant(name, tuple(used), tuple(splices))


def minimise(data: bytes, m: Mutant, fails: Callable[[bytes], bool]) -> Mutant:
    """The mutant with as few splices as still make ``fails`` true (one at a time dropped,
    then inserted bytes halved), ``data`` being its seed's clean bytes."""
    splices = list(m.splices)
    i = 0
    while i < len(splices):
        trial = splices[:i] + splices[i + 1 :]
        if trial and fails(apply(data, trial)):
            splices = trial
        else:
            i += 1
    for i, (p, n, new) in enumerate(splices):
        while len(new) > 1:
            trial = [*splices[:i], (p, n, new[: len(new) // 2]), *splices[i + 1 :]]
            if not fails(apply(data, trial)):
                break
            new = trial[i][2]
            splices = trial
    return Mutant(m.seed, m.operators, tuple(splices))
