"""Bulk, format-driven decoder of ArduPilot DataFlash binary logs (``.bin``).

A DataFlash log is a plain sequence of messages, each ``0xA3, 0x95, <type id: uint8>,
<payload>``, with no checksum. The payload layout and the total message length (header
included) of every type id are defined in the log itself by FMT messages (type id 128, fixed
89-byte layout ``Type B, Length B, Name n, Format N, Columns Z``), which usually come first but
may appear anywhere (4.x firmware writes most of them lazily, just before a type's first
message, and FMTs may be repeated). Nothing is hard-coded here beyond FMT itself, so the layouts
of ArduPilot 3.1 to 4.x all decode.

Format characters (as in pymavlink's ``DFReader.FORMAT_TO_STRUCT``) and their decoded types:

======  =====================  ==========================================================
char    wire (little endian)   decoded field
======  =====================  ==========================================================
``a``   int16[32]              ``<i2`` subarray of shape (32,)
``b``   int8                   ``i1``
``B``   uint8                  ``u1``
``M``   uint8 (flight mode)    ``u1`` (pymavlink unpacks it as *signed* int8; equal < 128)
``h``   int16                  ``<i2``
``H``   uint16                 ``<u2``
``i``   int32                  ``<i4``
``I``   uint32                 ``<u4``
``q``   int64                  ``<i8``
``Q``   uint64                 ``<u8``
``f``   float32                ``<f4``
``d``   float64                ``<f8``
``g``   float16                ``<f4`` (exact)
``n``   char[4]                ``S4``
``N``   char[16]               ``S16``
``Z``   char[64]               ``S64``
``c``   int16 × 0.01           ``<f8`` = raw / 100.0
``C``   uint16 × 0.01          ``<f8`` = raw / 100.0
``e``   int32 × 0.01           ``<f8`` = raw / 100.0
``E``   uint32 × 0.01          ``<f8`` = raw / 100.0
``L``   int32 × 1e-7 (deg)     ``<f8`` = raw / 1e7
======  =====================  ==========================================================

The scaled characters are divided by ``1 / multiplier`` in float64, exactly as pymavlink's
``DFMessage`` does (which is not always the same float as multiplying by the multiplier), so
decoded values equal pymavlink's bit for bit. Like pymavlink by default, the FMTU/MULT
multipliers are *not* applied to the values: they (and the UNIT names) are only reported in
:class:`DataflashFormat`. Strings are C strings: bytes from the first NUL on are zeroed (as
pymavlink's ``null_term``), except in the ``Z`` columns of ``FILE`` messages, which hold raw
file contents (pymavlink returns those as raw bytes too).

:func:`scan_dataflash` walks the messages with one compiled (numba) loop, resynchronising over
corruption, and then views the payloads of each layout as one numpy structured array
(:class:`DataflashScan`).
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from replay.jit import njit
from replay.plausibility import quiet_nans

__all__ = ["DataflashFormat", "DataflashScan", "scan_dataflash"]

HEAD1 = 0xA3
HEAD2 = 0x95
HEADER_LEN = 3
FMT_TYPE = 128
FMT_LEN = 89
#: name of the leading field of every decoded array (byte offset of the message's header)
OFFSET_FIELD = "_offset"

#: format char -> (wire dtype, decoded dtype or None when the wire dtype is kept)
_FORMAT_TYPES: Mapping[str, tuple[str, str | None]] = MappingProxyType(
    {
        "a": ("(32,)<i2", None),
        "b": ("i1", None),
        "B": ("u1", None),
        "M": ("u1", None),
        "h": ("<i2", None),
        "H": ("<u2", None),
        "i": ("<i4", None),
        "I": ("<u4", None),
        "q": ("<i8", None),
        "Q": ("<u8", None),
        "f": ("<f4", None),
        "d": ("<f8", None),
        "g": ("<f2", "<f4"),
        "n": ("S4", None),
        "N": ("S16", None),
        "Z": ("S64", None),
        "c": ("<i2", "<f8"),
        "C": ("<u2", "<f8"),
        "e": ("<i4", "<f8"),
        "E": ("<u4", "<f8"),
        "L": ("<i4", "<f8"),
    }
)
#: pymavlink's per-format-char multipliers (``FORMAT_TO_STRUCT``)
_MULTIPLIERS: Mapping[str, float] = MappingProxyType(
    {"c": 0.01, "C": 0.01, "e": 0.01, "E": 0.01, "L": 1.0e-7}
)


def _dtype_table() -> Mapping[str, tuple[np.dtype, np.dtype]]:
    """Format char -> (wire dtype, decoded dtype); the same object when nothing is converted."""
    table = {}
    for char, (wire, out) in _FORMAT_TYPES.items():
        wire_dtype = np.dtype(wire)
        table[char] = (wire_dtype, wire_dtype if out is None else np.dtype(out))
    return MappingProxyType(table)


_DTYPES = _dtype_table()
_OFFSET_DTYPE = np.dtype("<i8")
_CHAR_FORMATS = frozenset("nNZ")
#: FMT's own layout, fixed (the FMT for type 128 in a log is checked against it, not used)
_FMT_FORMAT = "BBnNZ"
_FMT_COLUMNS = ("Type", "Length", "Name", "Format", "Columns")
_FMT_STRUCT = struct.Struct("<BB4s16s64s")
#: what a message or column name of a sane FMT is made of
_IDENTIFIER = re.compile(r"[A-Za-z0-9_]+")


def _size_table() -> NDArray[np.int64]:
    """(256,) payload bytes of each format char (by its byte value), -1 for invalid chars."""
    table = np.full(256, -1, dtype=np.int64)
    for char, (wire, _) in _FORMAT_TYPES.items():
        table[ord(char)] = np.dtype(wire).itemsize
    table.flags.writeable = False
    return table


_SIZES = _size_table()
_FMT_SELF = np.frombuffer(_FMT_FORMAT.encode("ascii") + b"\0", dtype=np.uint8)

# indices of the scanner's counters
_C_RECORDS = 0
_C_UNDECODABLE = 1
_C_UNKNOWN = 2
_C_BAD_BYTES = 3
_C_TRUNCATED = 4
_C_FORMAT_ERRORS = 5
_N_COUNTERS = 6


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DataflashFormat:
    """Layout of one message type as decoded by :func:`scan_dataflash`.

    Attributes
    ----------
    type_id : int
        Type id (0 .. 255) of the FMT that defined the layout (the latest one when several
        type ids carry the same name and layout).
    name : str
        Message name, e.g. ``"IMU"`` (NULs stripped, undecodable bytes backslash-escaped, as
        pymavlink's ``null_term``).
    length : int
        Message length in bytes including the 3 header bytes.
    format : str
        Format string, one char per column (see the module docstring).
    columns : tuple[str, ...]
        Field names of the decoded array, one per format char, in wire order (``_offset`` not
        included). They are the column names of the layout's first sane FMT, made unique: a
        repeated name gets a suffix ``_2``, ``_3``, ... (the first occurrence keeps the plain
        name, and a suffixed name never takes a name that the FMT lists itself); the columns of
        an FMT that lists no names and a column called ``_offset`` are named ``_col{k}``
        (k = 0-based column index) resp. ``_offset_2``.
    fmt_columns : tuple[str, ...]
        The column names exactly as listed by that FMT message.
    dtype : numpy.dtype
        Packed structured dtype of the decoded array: ``_offset`` (<i8) and ``columns``.
    units : tuple[str, ...] or None
        Unit name per column from FMTU ``UnitIds`` and UNIT messages (``""`` where none), or
        None without an FMTU for the type.
    multipliers : tuple[float, ...] or None
        Multiplier per column from FMTU ``MultIds`` and MULT messages (rounded to 7 significant
        digits, as pymavlink; NaN where none), or None without an FMTU. Not applied to the
        decoded values (pymavlink does not apply them either).
    instance_column : str or None
        The column marked ``#`` in FMTU ``UnitIds`` (sensor instance or EKF core, e.g. ``"I"``
        or ``"C"``), if any.
    """

    type_id: int
    name: str
    length: int
    format: str
    columns: tuple[str, ...]
    fmt_columns: tuple[str, ...]
    dtype: np.dtype
    units: tuple[str, ...] | None = None
    multipliers: tuple[float, ...] | None = None
    instance_column: str | None = None


@dataclass(eq=False)
class DataflashScan:
    """Result of :func:`scan_dataflash`.

    Attributes
    ----------
    messages : dict[str, numpy.ndarray]
        Message name -> (n_msg,) structured array (``DataflashFormat.dtype``) in file order:
        ``_offset`` (<i8, byte offset of the message's ``0xA3`` header in the data) and one
        field per column with the types of the module docstring (scaled columns as float64
        already divided as pymavlink does; strings as NUL-padded ``S4``/``S16``/``S64``).
        Only types with at least one message (and, with ``names``, only the named ones) appear,
        sorted by name. FMT messages themselves appear as ``"FMT"``.
    formats : dict[str, DataflashFormat]
        Message name -> layout, for every name with a usable FMT (whether it has messages or
        not, whatever ``names`` says), sorted by name.
    n_messages : int
        Good messages with a usable layout (FMT included), of all types whatever ``names``.
    n_bad_bytes : int
        Bytes skipped while resynchronising: garbage, corrupted messages, and the bodies of
        messages of an unknown type id (their length is unknown).
    n_unknown_type : int
        Messages skipped for want of a usable layout: headers ``A3 95 <id>`` met while
        resynchronising whose id has no FMT (yet), plus whole messages whose id has only
        inconsistent FMTs, plus messages of a layout dropped for a name clash, plus messages
        of a garbled FMT that no sane FMT stands in for (see :func:`scan_dataflash`).
    n_truncated : int
        0 or 1: the data ends inside a message (or inside its header).
    n_format_errors : int
        FMT messages ignored: their length does not match their format string (or the format
        has an unknown char, or it redefines FMT itself), plus one per layout dropped for a
        name clash.
    n_garbled_formats : int
        Consistent FMT messages ignored because their name or column names are garbled, or
        that only rename the columns of an earlier FMT of the same name and layout (see
        :func:`scan_dataflash`); not counted in ``n_format_errors``.
    garbled_formats : dict[str, int]
        The name of each garbled FMT (as decoded, non-printable chars escaped as by
        :func:`ascii`) -> the messages dropped with it (0 when a sane FMT decodes them; the
        others are counted in ``n_unknown_type`` too).
    """

    messages: dict[str, np.ndarray]
    formats: dict[str, DataflashFormat]
    n_messages: int
    n_bad_bytes: int
    n_unknown_type: int
    n_truncated: int
    n_format_errors: int
    n_garbled_formats: int = 0
    garbled_formats: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# compiled scanner
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _header_like(data, q, n):  # pragma: no cover - compiled
    """Whether a message may start at ``q``: ``A3 95`` (any id), the end of the data, or a
    prefix of ``A3 95`` cut by the end of the data."""
    if q >= n:
        return q == n
    if data[q] != HEAD1:
        return False
    return q + 1 == n or data[q + 1] == HEAD2


@njit(cache=True)
def _validated(data, q, n, lengths):  # pragma: no cover - compiled
    """Whether a message of a known length starts at ``q`` and another one follows it."""
    if q + HEADER_LEN > n or data[q] != HEAD1 or data[q + 1] != HEAD2:
        return False
    length = lengths[data[q + 2]]
    if length <= 0 or q + length > n:
        return False
    return _header_like(data, q + length, n)


@njit(cache=True)
def _any_validated(data, a, b, n, lengths):  # pragma: no cover - compiled
    """Whether a validated message starts anywhere in ``[a, b)``."""
    for q in range(a, b):
        if data[q] == HEAD1 and _validated(data, q, n, lengths):
            return True
    return False


@njit(cache=True)
def _tail_start(data, p, n, lengths):  # pragma: no cover - compiled
    """Earliest position in ``[p, n)`` where a message is cut by the end of the data (its
    header names a known length that runs past the end, or only ``A3`` / ``A3 95`` is left),
    or -1."""
    for q in range(p, n):
        if data[q] != HEAD1:
            continue
        left = n - q
        if left == 1:
            return q
        if data[q + 1] != HEAD2:
            continue
        if left == 2:
            return q
        length = lengths[data[q + 2]]
        if length > 0 and q + length > n:
            return q
    return -1


@njit(cache=True)
def _format_size(data, q, sizes):  # pragma: no cover - compiled
    """Payload bytes of the NUL-terminated format string at ``q`` (16 bytes), -1 if invalid."""
    total = 0
    for k in range(16):
        c = data[q + k]
        if c == 0:
            break
        w = sizes[c]
        if w < 0:
            return -1
        total += w
    return total


@njit(cache=True)
def _scan(data, sizes, fmt_self):  # pragma: no cover - compiled
    """Walk the messages of a DataFlash log, registering FMTs on the way.

    A message at ``p`` (``A3 95`` and a type id of known length that fits in the data) is
    taken when the position after it can start a message (``A3 95``, the end of the data, or a
    cut header at the end), or else when no *validated* message (known length, followed by
    ``A3 95`` or the end) starts inside it; otherwise, and after any other byte, the next
    validated message is searched byte by byte. Every accepted FMT is parsed at once: a
    consistent one (length = 3 + payload size of its format) for a type id opens a new layout
    *slot* unless it repeats the id's current FMT byte for byte; an inconsistent one is
    counted and only lends its length for framing to an id without a consistent FMT.

    Returns
    -------
    offsets : numpy.ndarray
        (m,) int64 header offsets of the messages with a layout, in file order.
    slots : numpy.ndarray
        (m,) int32 their layout slots (0 is FMT itself).
    slot_fmt : numpy.ndarray
        (n_slots,) int64 offset of the FMT message that opened each slot (-1 for slot 0).
    counts : numpy.ndarray
        (6,) int64: records, undecodable messages, unknown-type headers, bad bytes,
        truncated, format errors.
    """
    n = data.shape[0]
    lengths = np.zeros(256, dtype=np.int64)
    lengths[FMT_TYPE] = FMT_LEN
    cur_slot = np.full(256, -1, dtype=np.int64)
    cur_fmt = np.full(256, -1, dtype=np.int64)
    offsets = np.empty(n // 64 + 64, dtype=np.int64)
    slots = np.empty(n // 64 + 64, dtype=np.int32)
    slot_fmt = np.empty(64, dtype=np.int64)
    slot_fmt[0] = -1
    n_slots = 1
    n_rec = 0
    n_undecodable = 0
    n_unknown = 0
    n_bad = 0
    n_truncated = 0
    n_fmt_errors = 0
    p = 0
    while p < n:
        if p + HEADER_LEN <= n and data[p] == HEAD1 and data[p + 1] == HEAD2:
            tid = data[p + 2]
            length = lengths[tid]
            if length <= 0:
                n_unknown += 1
            elif p + length <= n and (
                _header_like(data, p + length, n)
                or not _any_validated(data, p + 1, p + length, n, lengths)
            ):
                slot = cur_slot[tid]
                if tid == FMT_TYPE:
                    slot = 0
                    ftype = data[p + 3]
                    flen = np.int64(data[p + 4])
                    size = _format_size(data, p + 9, sizes)
                    ok = size >= 0 and flen == size + HEADER_LEN
                    if ftype == FMT_TYPE:
                        if ok and flen == FMT_LEN:
                            for k in range(fmt_self.shape[0]):
                                if data[p + 9 + k] != fmt_self[k]:
                                    ok = False
                        else:
                            ok = False
                        if not ok:
                            n_fmt_errors += 1
                    elif ok:
                        prev = cur_fmt[ftype]
                        same = prev >= 0
                        if same:
                            for k in range(4, FMT_LEN):
                                if data[p + k] != data[prev + k]:
                                    same = False
                                    break
                        if not same:
                            if n_slots == slot_fmt.shape[0]:
                                grown = np.empty(2 * n_slots, dtype=np.int64)
                                grown[:n_slots] = slot_fmt
                                slot_fmt = grown
                            slot_fmt[n_slots] = p
                            cur_slot[ftype] = n_slots
                            cur_fmt[ftype] = p
                            lengths[ftype] = flen
                            n_slots += 1
                    else:
                        n_fmt_errors += 1
                        if cur_slot[ftype] < 0 and flen >= HEADER_LEN:
                            lengths[ftype] = flen
                if slot >= 0:
                    if n_rec == offsets.shape[0]:
                        grown_o = np.empty(2 * n_rec, dtype=np.int64)
                        grown_o[:n_rec] = offsets
                        offsets = grown_o
                        grown_s = np.empty(2 * n_rec, dtype=np.int32)
                        grown_s[:n_rec] = slots
                        slots = grown_s
                    offsets[n_rec] = p
                    slots[n_rec] = slot
                    n_rec += 1
                else:
                    n_undecodable += 1
                p += length
                continue
        # resynchronise: the next validated message
        g = p + 1
        while g + HEADER_LEN <= n:
            if data[g] == HEAD1 and data[g + 1] == HEAD2:
                if lengths[data[g + 2]] <= 0:
                    n_unknown += 1
                elif _validated(data, g, n, lengths):
                    break
            g += 1
        if g + HEADER_LEN > n:
            s = _tail_start(data, p, n, lengths)
            if s >= 0:
                n_truncated = 1
                n_bad += s - p
            else:
                n_bad += n - p
            break
        n_bad += g - p
        p = g
    counts = np.zeros(_N_COUNTERS, dtype=np.int64)
    counts[_C_RECORDS] = n_rec
    counts[_C_UNDECODABLE] = n_undecodable
    counts[_C_UNKNOWN] = n_unknown
    counts[_C_BAD_BYTES] = n_bad
    counts[_C_TRUNCATED] = n_truncated
    counts[_C_FORMAT_ERRORS] = n_fmt_errors
    return offsets[:n_rec].copy(), slots[:n_rec].copy(), slot_fmt[:n_slots].copy(), counts


@njit(cache=True)
def _group(offsets, slots, n_slots):  # pragma: no cover - compiled
    """Counting sort of the message offsets by slot (stable: file order within a slot).

    Returns (grouped offsets (m,) int64, bounds (n_slots + 1,) int64): the messages of slot
    ``s`` are ``grouped[bounds[s]:bounds[s + 1]]``.
    """
    bounds = np.zeros(n_slots + 1, dtype=np.int64)
    for i in range(slots.shape[0]):
        bounds[slots[i] + 1] += 1
    for s in range(n_slots):
        bounds[s + 1] += bounds[s]
    fill = bounds[:n_slots].copy()
    grouped = np.empty(offsets.shape[0], dtype=np.int64)
    for i in range(slots.shape[0]):
        s = slots[i]
        grouped[fill[s]] = offsets[i]
        fill[s] += 1
    return grouped, bounds


@njit(cache=True)
def _gather(data, offsets, payload_len, out):  # pragma: no cover - compiled
    """Fill ``out`` (k, 8 + payload_len) uint8: the little-endian int64 offset, then the
    payload bytes of each message at ``offsets``."""
    for r in range(offsets.shape[0]):
        q = offsets[r]
        for k in range(8):
            out[r, k] = (q >> (8 * k)) & 0xFF
        out[r, 8:] = data[q + HEADER_LEN : q + HEADER_LEN + payload_len]


# --------------------------------------------------------------------------------------------
# layouts
# --------------------------------------------------------------------------------------------
def _to_str(raw: bytes) -> str:
    """pymavlink's ``null_term(to_string(raw))``: decoded, cut at the first NUL."""
    text = raw.decode(errors="backslashreplace")
    cut = text.find("\0")
    return text if cut < 0 else text[:cut]


def _unique_columns(fmt_columns: tuple[str, ...], n_fields: int) -> tuple[str, ...]:
    """One unique, non-empty field name per format char (see ``DataflashFormat.columns``)."""
    names = [
        fmt_columns[k] if k < len(fmt_columns) and fmt_columns[k] else f"_col{k}"
        for k in range(n_fields)
    ]
    taken = set(names) | {OFFSET_FIELD}
    seen: set[str] = set()
    out = []
    for name in names:
        if name in seen or name == OFFSET_FIELD:
            j = 2
            while f"{name}_{j}" in taken:
                j += 1
            name = f"{name}_{j}"
            taken.add(name)
        seen.add(name)
        out.append(name)
    return tuple(out)


@dataclass(frozen=True)
class _FmtDef:
    """One consistent FMT definition (a layout slot of the scanner)."""

    type_id: int
    name: str
    length: int
    format: str
    fmt_columns: tuple[str, ...]

    @property
    def key(self) -> tuple[int, str]:
        """What two definitions must share to merge their messages under one name."""
        return (self.length, self.format)

    @property
    def sane(self) -> bool:
        """Whether the name and column names can be ArduPilot's: identifiers
        (``[A-Za-z0-9_]``), as many names as format chars (or none at all)."""
        return (
            _IDENTIFIER.fullmatch(self.name) is not None
            and all(_IDENTIFIER.fullmatch(c) for c in self.fmt_columns)
            and (not self.fmt_columns or len(self.fmt_columns) == len(self.format))
        )


@dataclass(frozen=True, eq=False)
class _Layout:
    """How to decode the payloads of one FMT definition."""

    fmt: DataflashFormat
    wire_dtype: np.dtype  # _offset + wire fields, packed; itemsize 8 + length - 3
    converted: tuple[tuple[str, np.dtype, float | None], ...]  # fields to convert / divide
    char_spans: tuple[tuple[int, int], ...]  # (byte offset in the row, width) of C strings


def _layout(definition: _FmtDef) -> _Layout:
    """Build the decoding layout of a consistent FMT definition."""
    columns = _unique_columns(definition.fmt_columns, len(definition.format))
    wire: list[tuple[str, np.dtype]] = [(OFFSET_FIELD, _OFFSET_DTYPE)]
    out: list[tuple[str, np.dtype]] = [(OFFSET_FIELD, _OFFSET_DTYPE)]
    converted = []
    char_spans = []
    pos = 8
    for col, char in zip(columns, definition.format, strict=True):
        wire_type, out_type = _DTYPES[char]
        wire.append((col, wire_type))
        out.append((col, out_type))
        if out_type is not wire_type:
            mult = _MULTIPLIERS.get(char)
            converted.append((col, out_type, None if mult is None else 1.0 / mult))
        if char in _CHAR_FORMATS and not (definition.name == "FILE" and char == "Z"):
            char_spans.append((pos, wire_type.itemsize))
        pos += wire_type.itemsize
    wire_dtype = np.dtype(wire)
    assert wire_dtype.itemsize == 8 + definition.length - HEADER_LEN
    return _Layout(
        fmt=DataflashFormat(
            type_id=definition.type_id,
            name=definition.name,
            length=definition.length,
            format=definition.format,
            columns=columns,
            fmt_columns=definition.fmt_columns,
            dtype=np.dtype(out) if converted else wire_dtype,
        ),
        wire_dtype=wire_dtype,
        converted=tuple(converted),
        char_spans=tuple(char_spans),
    )


def _slot_defs(buf: np.ndarray, slot_fmt: np.ndarray) -> list[_FmtDef]:
    """The definition of every slot (in file order), from the FMT bytes that opened it."""
    defs = [_FmtDef(FMT_TYPE, "FMT", FMT_LEN, _FMT_FORMAT, _FMT_COLUMNS)]
    for p in slot_fmt[1:].tolist():
        ftype, flen, name, fmt, columns = _FMT_STRUCT.unpack(
            buf[p + HEADER_LEN : p + FMT_LEN].tobytes()
        )
        col_text = _to_str(columns)
        fmt_columns = tuple(col_text.split(",")) if col_text else ()
        defs.append(_FmtDef(ftype, _to_str(name), flen, _to_str(fmt), fmt_columns))
    return defs


def _decode(buf: np.ndarray, offsets: np.ndarray, layout: _Layout) -> np.ndarray:
    """Decode the messages at ``offsets`` with ``layout``.

    Parameters
    ----------
    buf : numpy.ndarray
        (n,) uint8 log data.
    offsets : numpy.ndarray
        (k,) int64 header offsets, k >= 1, of messages that fit in ``buf``.
    layout : _Layout
        Their layout.

    Returns
    -------
    numpy.ndarray
        (k,) structured array of dtype ``layout.fmt.dtype``.
    """
    mat = np.empty((offsets.size, layout.wire_dtype.itemsize), dtype=np.uint8)
    _gather(buf, offsets, layout.fmt.length - HEADER_LEN, mat)
    for pos, width in layout.char_spans:
        chars = mat[:, pos : pos + width]
        chars[np.logical_or.accumulate(chars == 0, axis=1)] = 0
    wire = mat.view(layout.wire_dtype).reshape(offsets.size)
    quiet_nans(wire)  # corrupted bytes can make a signalling NaN, which raises at its first cast
    if not layout.converted:
        return wire
    out = np.empty(offsets.size, dtype=layout.fmt.dtype)
    converted = {col for col, _, _ in layout.converted}
    for col in layout.fmt.dtype.names:
        if col not in converted:
            out[col] = wire[col]
    for col, dtype, divisor in layout.converted:
        if divisor is None:
            out[col] = wire[col].astype(dtype)
        else:
            # pymavlink divides by 1 / multiplier (more accurate than multiplying)
            out[col] = wire[col].astype(np.float64) / divisor
    return out


def _text(value: object) -> str:
    """A decoded C string (pymavlink decodes UTF-8, else ISO-8859-1); "" for a field that is
    no string (a FMT that gives UNIT or FMTU other types)."""
    if not isinstance(value, bytes):
        return ""
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        return value.decode("ISO-8859-1")


def _with_units(
    formats: dict[str, DataflashFormat], tid_name: Mapping[int, str], decoded: Mapping
) -> dict[str, DataflashFormat]:
    """Attach FMTU/UNIT/MULT information (last message wins) to the formats."""
    fmtu = decoded.get("FMTU")
    if fmtu is None or not {"FmtType", "UnitIds", "MultIds"} <= set(fmtu.dtype.names):
        return formats
    unit_lookup: dict[str, str] = {}
    unit = decoded.get("UNIT")
    if unit is not None and {"Id", "Label"} <= set(unit.dtype.names):
        for uid, label in zip(unit["Id"].tolist(), unit["Label"].tolist(), strict=True):
            if isinstance(uid, int) and 0 <= uid < 0x110000:
                unit_lookup[chr(uid)] = _text(label)
    mult_lookup: dict[str, float] = {}
    mult = decoded.get("MULT")
    if mult is not None and {"Id", "Mult"} <= set(mult.dtype.names):
        for mid, value in zip(mult["Id"].tolist(), mult["Mult"].tolist(), strict=True):
            if isinstance(mid, int) and isinstance(value, int | float) and 0 <= mid < 0x110000:
                mult_lookup[chr(mid)] = float(f"{float(value):.7g}")
    latest: dict[str, tuple[str, str]] = {}
    for ftype, unit_ids, mult_ids in zip(
        fmtu["FmtType"].tolist(), fmtu["UnitIds"].tolist(), fmtu["MultIds"].tolist(), strict=True
    ):
        name = tid_name.get(ftype) if isinstance(ftype, int) else None
        if name is not None:
            latest[name] = (_text(unit_ids), _text(mult_ids))
    out = dict(formats)
    for name, (unit_ids, mult_ids) in latest.items():
        fmt = formats[name]
        n_col = len(fmt.columns)
        units = tuple(
            unit_lookup.get(unit_ids[k], "") if k < len(unit_ids) else "" for k in range(n_col)
        )
        mults = tuple(
            mult_lookup.get(mult_ids[k], math.nan) if k < len(mult_ids) else math.nan
            for k in range(n_col)
        )
        k_inst = unit_ids.find("#")
        instance = fmt.columns[k_inst] if 0 <= k_inst < n_col else None
        out[name] = DataflashFormat(
            type_id=fmt.type_id,
            name=fmt.name,
            length=fmt.length,
            format=fmt.format,
            columns=fmt.columns,
            fmt_columns=fmt.fmt_columns,
            dtype=fmt.dtype,
            units=units,
            multipliers=mults,
            instance_column=instance,
        )
    return out


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------
def _as_bytes_array(data: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """1-D uint8 view (no copy where possible) of bytes-like data or an array."""
    if isinstance(data, np.ndarray):
        if data.dtype.hasobject:
            raise TypeError(f"data must hold raw bytes, got an array of dtype {data.dtype}")
        arr = np.ascontiguousarray(data).reshape(-1)
        return arr if arr.dtype == np.uint8 else arr.view(np.uint8)
    if isinstance(data, str):
        raise TypeError("data must be bytes-like or a numpy array, got str")
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        raise TypeError(
            f"data must be bytes-like or a numpy array, got {type(data).__name__}"
        ) from None


def scan_dataflash(
    data: bytes | bytearray | memoryview | np.ndarray, names: Iterable[str] | None = None
) -> DataflashScan:
    """Decode all messages (or only the named types, faster) of a DataFlash log.

    One compiled pass walks the messages: ``A3 95 <id>``, then the length that the latest
    consistent FMT for ``id`` gave (FMTs are parsed as they come, so a message before its
    type's FMT is unknown). A message is taken when another header (or the end of the data)
    follows it, or else when no message that is itself followed by a header starts inside it
    (so a good message followed by garbage or by a corrupted header is kept, but one whose
    type id was corrupted into a longer type is not). Anywhere else the next message of a
    known length that is followed by a header (or the end) is searched byte by byte; the bytes
    skipped are ``n_bad_bytes``, ``A3 95`` headers met there with an id that has no FMT are
    ``n_unknown_type``, and a message cut by the end of the data sets ``n_truncated``. The
    format has no checksum, so a corrupted payload byte goes unnoticed, like in pymavlink.

    An FMT is consistent when its ``Length`` is 3 + the payload size of its format string
    (NUL-terminated, only known format chars); other FMTs are counted in ``n_format_errors``
    and ignored (their length still frames messages of an id that has no consistent FMT, which
    are then counted in ``n_unknown_type``). An FMT for type 128 must describe FMT's own fixed
    layout and is never used. A later consistent FMT that changes an id's layout applies to
    the messages after it.

    A consistent FMT is *garbled* when its name or a column name is not an identifier
    (``[A-Za-z0-9_]``) or it lists names but not one per format char: corrupted bytes in its
    strings (``n_garbled_formats``). Its messages are decoded with the first sane FMT of the
    same type id, length and format (the FMT it was a corrupted repeat of), or else dropped
    (``n_unknown_type``).

    Sane layouts are kept per FMT definition and merged by name when they agree (same length
    and format, even across type ids), with the column names of the first of them (a later
    repeat that only renames columns is taken for a corrupted one, and counted in
    ``n_garbled_formats``); when one name has different layouts, the latest FMT's layout is
    kept and every other one is dropped: one format error per dropped layout and its messages
    in ``n_unknown_type``. FMT messages are themselves decoded (name ``"FMT"``, FMT's fixed
    column names).

    Parameters
    ----------
    data : bytes, bytearray, memoryview or numpy.ndarray
        The log contents (bytes-like, or an array whose raw bytes are the log).
    names : iterable of str, optional
        Message names to decode (a single ``str`` is one name); None for all. The walk over
        the data and all counters are the same either way; only the arrays of other types are
        not built.

    Returns
    -------
    DataflashScan
        Decoded messages, layouts and counters.

    Raises
    ------
    TypeError
        If ``data`` is not bytes-like or a numpy array, or ``names`` holds a non-str. Malformed
        log data never raises.
    """
    buf = _as_bytes_array(data)
    wanted: frozenset[str] | None
    if names is None:
        wanted = None
    else:
        wanted = frozenset([names] if isinstance(names, str) else names)
        if not all(isinstance(name, str) for name in wanted):
            raise TypeError("names must be message names (str)")
    offsets, slots, slot_fmt, counts = _scan(buf, _SIZES, _FMT_SELF)
    grouped, bounds = _group(offsets, slots, slot_fmt.size)
    n_in_slot = np.diff(bounds)
    defs = _slot_defs(buf, slot_fmt)

    # a garbled FMT lends its messages to the first sane FMT of its type id and layout (a
    # repeat of it whose names were corrupted), or they are dropped
    sane = [s == 0 or definition.sane for s, definition in enumerate(defs)]
    first_sane: dict[tuple[int, int, str], int] = {}
    for s, definition in enumerate(defs):
        if sane[s]:
            first_sane.setdefault((definition.type_id, *definition.key), s)
    home = [
        s if sane[s] else first_sane.get((definition.type_id, *definition.key), -1)
        for s, definition in enumerate(defs)
    ]
    n_garbled = sane.count(False)

    # merge the sane slots by name; the latest layout (length and format) of a name wins
    # (slots are in file order), with the column names of its first sane FMT
    by_name: dict[str, list[int]] = {}
    for s, definition in enumerate(defs):
        if sane[s]:
            by_name.setdefault(definition.name, []).append(s)
    n_format_errors = int(counts[_C_FORMAT_ERRORS])
    n_renamed = 0
    garbled: dict[str, int] = {}
    kept: dict[str, list[int]] = {}
    for name, members in by_name.items():
        # FMT's fixed layout (slot 0) beats any FMT definition that claims its name
        key = defs[0 if name == "FMT" else members[-1]].key
        kept[name] = [s for s in members if defs[s].key == key and (name != "FMT" or s == 0)]
        n_format_errors += len(members) - len(kept[name])
        # a repeat that only renames columns is taken for a corrupted one
        renamed = [s for s in kept[name] if defs[s].fmt_columns != defs[kept[name][0]].fmt_columns]
        n_renamed += len(renamed)
        if renamed:
            garbled[name] = garbled.get(name, 0)
    layouts = {
        name: _layout(replace(defs[members[0]], type_id=defs[members[-1]].type_id))
        for name, members in kept.items()
    }
    formats = {name: layout.fmt for name, layout in layouts.items()}
    name_of = {s: name for name, members in kept.items() for s in members}
    tid_name = {defs[s].type_id: defs[s].name for s in sorted(name_of)}
    # every slot's messages go under the name of the slot that decodes them, if that was kept
    sources: dict[str, list[int]] = {name: [] for name in kept}
    n_dropped_msgs = 0
    for s in range(len(defs)):
        name = name_of.get(home[s])
        dropped = int(n_in_slot[s]) if name is None else 0
        n_dropped_msgs += dropped
        if name is not None and n_in_slot[s]:
            sources[name].append(s)
        if not sane[s]:
            printable = ascii(defs[s].name)[1:-1]
            garbled[printable] = garbled.get(printable, 0) + dropped

    decoded: dict[str, np.ndarray] = {}
    for name, members in sources.items():
        if wanted is not None and name not in wanted and name not in ("FMTU", "UNIT", "MULT"):
            continue
        parts = [grouped[bounds[s] : bounds[s + 1]] for s in members]
        if not parts:
            continue
        rows = parts[0] if len(parts) == 1 else np.sort(np.concatenate(parts), kind="stable")
        decoded[name] = _decode(buf, rows, layouts[name])

    formats = _with_units(formats, tid_name, decoded)
    messages = {
        name: arr for name, arr in sorted(decoded.items()) if wanted is None or name in wanted
    }
    n_messages = int(counts[_C_RECORDS]) - n_dropped_msgs
    return DataflashScan(
        messages=messages,
        formats=dict(sorted(formats.items())),
        n_messages=n_messages,
        n_bad_bytes=int(counts[_C_BAD_BYTES]),
        n_unknown_type=int(counts[_C_UNKNOWN] + counts[_C_UNDECODABLE]) + n_dropped_msgs,
        n_truncated=int(counts[_C_TRUNCATED]),
        n_format_errors=n_format_errors,
        n_garbled_formats=n_garbled + n_renamed,
        garbled_formats=dict(sorted(garbled.items())),
    )
