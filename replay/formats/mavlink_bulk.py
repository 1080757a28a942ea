"""Vectorised MAVLink 2 tlog encoder and bulk tlog frame decoder.

A *tlog* (MAVProxy / Mission Planner telemetry log) is a plain sequence of records, each an
8-byte big-endian unsigned record time (microseconds since the Unix epoch, the ground station's
clock) followed by one MAVLink frame:

* MAVLink 2: ``0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes LE),
  payload (len bytes), crc (2 bytes LE)`` and, when ``incompat_flags & 0x01``, a 13-byte
  signature;
* MAVLink 1: ``0xFE, len, seq, sysid, compid, msgid (1 byte), payload, crc``.

The CRC is CRC-16/MCRF4XX (pymavlink's ``x25crc``) over every byte after the magic up to the end
of the payload, followed by the message's ``CRC_EXTRA`` byte. MAVLink 2 strips trailing zero
bytes of the payload (keeping at least one), so a reader pads the payload back with zeros.

Message layouts come from pymavlink's ``ardupilotmega`` MAVLink 2.0 dialect (which includes
``common``): payload fields in wire order, extension fields last, little endian.

:func:`encode_tlog` turns columnar batches (:class:`MavBatch`) into tlog bytes with numpy, row
loops only over byte positions. :func:`decode_tlog` walks the records with a compiled (numba)
loop that checks every CRC, resynchronises over garbage, and then views the payloads of each
message id as one numpy structured array (:class:`TlogScan`).
"""

from __future__ import annotations

import functools
import mmap
import operator
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay.formats.common import C_TYPES
from replay.formats.mcap_bulk import release
from replay.jit import njit

__all__ = ["MavBatch", "TlogScan", "decode_tlog", "encode_tlog"]

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
HEADER_LEN_V2 = 10
HEADER_LEN_V1 = 6
TIMESTAMP_LEN = 8
CRC_LEN = 2
#: bytes of a decoded row before the payload: record time (8), sysid, compid, seq
_ROW_PREFIX = 11
#: tlog bytes of a MAVLink 2 record besides the payload: time, header, crc
_V2_OVERHEAD = TIMESTAMP_LEN + HEADER_LEN_V2 + CRC_LEN
#: the smallest possible record: time, MAVLink 1 header, empty payload, crc
_MIN_RECORD = TIMESTAMP_LEN + HEADER_LEN_V1 + CRC_LEN
#: bytes per chunk of the output assembly (bounds temporary memory)
_ASSEMBLY_CHUNK_BYTES = 1 << 22
#: rows per block of the encoder's row-wise work (keeps blocks in cache)
_ROW_BLOCK = 8192

_C_TYPES = C_TYPES
_HEADER_FIELDS = ("record_time_us", "sysid", "compid", "seq")

# frame status codes of the scanner
_GOOD = 0
_BAD_CRC = 1
_UNKNOWN = 2
_TRUNCATED = 3  # magic seen but the frame runs past the end of the data
_NEED_MORE = 4  # not even the magic byte is inside the data
_NOT_FRAME = 5
#: a good frame off the record grid that is followed by garbage is believed only if its record
#: time is this close to the last good record's (µs)
_PLAUSIBLE_GAP_US = 86_400e6
#: well-formed frames hopped over before their CRCs are checked together
_BATCH = 1024
#: bytes of records scanned and gathered per window
_WINDOW_BYTES = 1 << 18


# --------------------------------------------------------------------------------------------
# dialect
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _MessageSpec:
    """Wire layout of one MAVLink message.

    Attributes
    ----------
    name : str
        Message name, e.g. ``"HIGHRES_IMU"``.
    msgid : int
        Message id (0 .. 2**24 - 1).
    crc_extra : int
        CRC_EXTRA seed byte (0 .. 255).
    payload_dtype : numpy.dtype
        Packed little-endian structured dtype of the full payload in wire order (extensions
        included); ``itemsize`` is the full payload length in bytes.
    decoded_dtype : numpy.dtype
        ``record_time_us`` (<i8), ``sysid``, ``compid``, ``seq`` (u1) and then the payload
        fields, packed; a header name that a payload field already uses gets a ``mav_`` prefix.
    """

    name: str
    msgid: int
    crc_extra: int
    payload_dtype: np.dtype
    decoded_dtype: np.dtype


@dataclass(frozen=True, eq=False)
class _Dialect:
    """The ``ardupilotmega`` v2.0 dialect as lookup tables (read-only)."""

    by_name: Mapping[str, _MessageSpec]
    by_id: Mapping[int, _MessageSpec]
    crc_extra_table: NDArray[np.int16]  # (max_id + 1,), -1 for ids not in the dialect
    crc_table8: NDArray[np.uint16]  # (256,), one-byte X.25 step
    crc_table16: NDArray[np.uint16]  # (65536,), two-byte X.25 step
    crc_slices: NDArray[np.uint32]  # (8, 256), one-byte step then j zero bytes (slicing-by-8)


def _crc_shift_table(n_bits: int) -> NDArray[np.uint16]:
    """Table of the reflected CRC-16/MCRF4XX register after shifting in ``n_bits`` zero bits.

    Parameters
    ----------
    n_bits : int
        8 (table of 256 for a byte-wise step) or 16 (table of 65536 for a two-byte step).

    Returns
    -------
    numpy.ndarray
        (2**n_bits,) uint16, read-only.
    """
    reg = np.arange(1 << n_bits, dtype=np.uint32)
    for _ in range(n_bits):
        reg = np.where(reg & 1, (reg >> 1) ^ 0x8408, reg >> 1)
    table = reg.astype(np.uint16)
    table.flags.writeable = False
    return table


def _crc_slices() -> NDArray[np.uint32]:
    """(8, 256) uint32 tables of slicing-by-8: row j is the one-byte X.25 step followed by j
    zero bytes (read-only)."""
    table = np.empty((8, 256), dtype=np.uint32)
    table[0] = _crc_shift_table(8)
    for j in range(1, 8):
        table[j] = (table[j - 1] >> 8) ^ table[0][table[j - 1] & 0xFF]
    table.flags.writeable = False
    return table


def _payload_dtype(cls: type) -> np.dtype:
    """Packed wire-order structured dtype of a pymavlink message class."""
    formats = []
    for j, fname in enumerate(cls.ordered_fieldnames):
        ctype = cls.fieldtypes[cls.fieldnames.index(fname)]
        alen = int(cls.array_lengths[j])
        if ctype == "char":
            formats.append((fname, f"S{max(alen, 1)}"))
        elif ctype in _C_TYPES:
            formats.append((fname, _C_TYPES[ctype], (alen,)) if alen else (fname, _C_TYPES[ctype]))
        else:
            raise RuntimeError(f"{cls.msgname}.{fname}: unsupported MAVLink type {ctype!r}")
    dtype = np.dtype(formats)
    if dtype.itemsize != cls.unpacker.size:
        raise RuntimeError(
            f"{cls.msgname}: layout of {dtype.itemsize} bytes disagrees with pymavlink's "
            f"{cls.unpacker.size}"
        )
    return dtype


def _decoded_dtype(payload: np.dtype) -> np.dtype:
    """Header fields followed by the payload fields, packed (see :class:`TlogScan`)."""
    names = set(payload.names)
    header = []
    for base, fmt in zip(_HEADER_FIELDS, ("<i8", "u1", "u1", "u1"), strict=True):
        name = base
        while name in names:
            name = "mav_" + name
        header.append((name, fmt))
    body = [(name, payload.fields[name][0]) for name in payload.names]
    dtype = np.dtype(header + body)
    assert dtype.itemsize == _ROW_PREFIX + payload.itemsize
    return dtype


@functools.cache
def _dialect() -> _Dialect:
    """Load (once) the ``ardupilotmega`` MAVLink 2.0 dialect of pymavlink as numpy layouts."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    by_name: dict[str, _MessageSpec] = {}
    by_id: dict[int, _MessageSpec] = {}
    for msgid, cls in mavlink.mavlink_map.items():
        payload = _payload_dtype(cls)
        spec = _MessageSpec(
            name=cls.msgname,
            msgid=int(msgid),
            crc_extra=int(cls.crc_extra),
            payload_dtype=payload,
            decoded_dtype=_decoded_dtype(payload),
        )
        by_name[spec.name] = spec
        by_id[spec.msgid] = spec
    extra = np.full(max(by_id) + 1, -1, dtype=np.int16)
    for msgid, spec in by_id.items():
        extra[msgid] = spec.crc_extra
    extra.flags.writeable = False
    return _Dialect(
        by_name=MappingProxyType(by_name),
        by_id=MappingProxyType(by_id),
        crc_extra_table=extra,
        crc_table8=_crc_shift_table(8),
        crc_table16=_crc_shift_table(16),
        crc_slices=_crc_slices(),
    )


# --------------------------------------------------------------------------------------------
# encoder
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MavBatch:
    """Columnar rows of one MAVLink message type to be written to a tlog.

    Attributes
    ----------
    name : str
        MAVLink message name of the ``ardupilotmega`` dialect, e.g. ``"HIGHRES_IMU"``.
    record_time_us : numpy.ndarray
        (n,) int64 tlog record times, microseconds since the Unix epoch (>= 0). Any integer
        array-like is accepted and stored as a read-only int64 copy.
    fields : Mapping[str, ArrayLike]
        Payload field name -> value in MAVLink units (as on the wire: e.g. ``lat`` in degE7,
        ``time_usec`` in µs). A value is (n,) for a scalar field or (n, k) / (k,) for an array
        field of length k, or a scalar broadcast to all n rows. Missing fields are zero. Integer
        fields take integers, or floats that are rounded to the nearest integer; values outside
        the field's range raise. ``char[k]`` fields (e.g. ``DEBUG_VECT.name``,
        ``STATUSTEXT.text``) take a ``str`` (UTF-8 encoded) or ``bytes`` scalar, or an (n,)
        array of them, at most k bytes each.
    priority : int
        Tie-break among records with equal ``record_time_us``: lower priority first, then the
        order of the batches, then row order.
    """

    name: str
    record_time_us: np.ndarray
    fields: Mapping[str, ArrayLike] = field(default_factory=dict)
    priority: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise TypeError(f"MavBatch.name must be a str, got {type(self.name).__name__}")
        spec = _dialect().by_name.get(self.name)
        if spec is None:
            raise ValueError(f"unknown MAVLink message {self.name!r} (ardupilotmega dialect)")
        times = np.asarray(self.record_time_us)
        if times.ndim != 1:
            raise ValueError(f"{self.name}: record_time_us must be 1-D, got shape {times.shape}")
        if times.size == 0:
            times = times.astype(np.int64)
        elif times.dtype.kind not in "iu":
            raise TypeError(f"{self.name}: record_time_us must be integers, got {times.dtype}")
        elif int(times.min()) < 0 or int(times.max()) > np.iinfo(np.int64).max:
            raise ValueError(f"{self.name}: record_time_us outside 0 .. 2**63 - 1")
        times = times.astype(np.int64, copy=True)
        times.flags.writeable = False
        object.__setattr__(self, "record_time_us", times)
        unknown = sorted(set(self.fields) - set(spec.payload_dtype.names))
        if unknown:
            known = list(spec.payload_dtype.names)
            raise ValueError(f"{self.name} has no field(s) {unknown}; fields are {known}")
        object.__setattr__(self, "fields", MappingProxyType(dict(self.fields)))
        object.__setattr__(self, "priority", operator.index(self.priority))


def _coerce_chars(name: str, value: object, itemsize: int, n: int) -> np.ndarray:
    """(n,) ``S{itemsize}`` array from a str/bytes scalar or an array of them."""
    if isinstance(value, str):
        value = value.encode("utf-8")
    if isinstance(value, bytes | bytearray | np.bytes_):
        arr = np.array(bytes(value), dtype=f"S{max(len(value), 1)}")
    else:
        arr = np.asarray(value)
        if arr.dtype.kind == "U":
            arr = np.char.encode(arr, "utf-8")
        elif arr.dtype.kind == "O":
            items = [x.encode("utf-8") if isinstance(x, str) else bytes(x) for x in arr.ravel()]
            arr = np.array(items, dtype="S").reshape(arr.shape) if items else arr.astype("S1")
        elif arr.dtype.kind != "S":
            raise TypeError(f"field {name!r}: char field needs str or bytes, got {arr.dtype}")
    if arr.ndim > 1:
        raise ValueError(f"field {name!r}: char field must be a scalar or (n,), got {arr.shape}")
    if arr.size and int(np.char.str_len(arr).max()) > itemsize:
        raise ValueError(f"field {name!r}: string longer than char[{itemsize}]")
    try:
        return np.broadcast_to(arr.astype(f"S{itemsize}"), (n,))
    except ValueError:
        raise ValueError(f"field {name!r}: shape {arr.shape} does not fit {n} rows") from None


def _coerce_numbers(name: str, value: object, base: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Broadcast ``value`` to ``shape`` and check that it fits ``base``.

    Floats for an integer field are rounded to the nearest integer. The result is not cast yet
    (the assignment into the payload does that, block by block).
    """
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"field {name!r}: expected numbers, got dtype {arr.dtype}")
    if base.kind in "iu" and arr.size:
        info = np.iinfo(base)
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"field {name!r}: non-finite value for an integer field")
            arr = np.rint(arr)
            low, high = float(arr.min()), float(arr.max())
        else:
            low, high = int(arr.min()), int(arr.max())
        if low < info.min or high > info.max:
            raise ValueError(
                f"field {name!r}: values outside {base} range [{info.min}, {info.max}]"
            )
    try:
        return np.broadcast_to(arr, shape)
    except ValueError:
        raise ValueError(
            f"field {name!r}: shape {arr.shape} does not broadcast to {shape}"
        ) from None


def _fill_payloads(dest: np.ndarray, batch: MavBatch, spec: _MessageSpec) -> None:
    """Pack the payloads of one batch into ``dest``.

    Parameters
    ----------
    dest : numpy.ndarray
        (n, full_len) uint8, rows possibly strided (a column range of the record matrix);
        receives the unstripped little-endian payloads.
    batch : MavBatch
        The rows.
    spec : _MessageSpec
        Their message.
    """
    n = dest.shape[0]
    columns = []
    for fname, value in batch.fields.items():
        fdtype = spec.payload_dtype.fields[fname][0]
        base, shape = fdtype.subdtype if fdtype.subdtype is not None else (fdtype, ())
        if base.kind == "S":
            columns.append((fname, _coerce_chars(fname, value, base.itemsize, n)))
        else:
            columns.append((fname, _coerce_numbers(fname, value, base, (n, *shape))))
    rows = dest.view(spec.payload_dtype).reshape(n)
    # block by block, so that the strided field writes stay in cache
    for a in range(0, n, _ROW_BLOCK):
        b = min(n, a + _ROW_BLOCK)
        dest[a:b] = 0
        block = rows[a:b]
        for fname, column in columns:
            block[fname] = column[a:b]


def _stripped_lengths(payload: np.ndarray) -> np.ndarray:
    """(g,) MAVLink 2 payload lengths: up to the last non-zero byte, at least 1.

    Peels zero bytes off the end, looking only at the rows still ending in zeros.
    """
    g, full = payload.shape
    plen = np.full(g, full, dtype=np.int64)
    rows = np.flatnonzero(payload[:, full - 1] == 0)
    j = full - 1
    while rows.size and j > 0:
        plen[rows] = j  # bytes j .. full - 1 are zero
        rows = rows[payload[rows, j - 1] == 0]
        j -= 1
    return plen


def _crc_rows(region: np.ndarray, table8: np.ndarray, table16: np.ndarray) -> np.ndarray:
    """X.25 CRC of every row of a (g, m) uint8 matrix, vectorised across rows.

    Two bytes are taken per step with the 16-bit table (``crc = T16[crc ^ word]``), an odd last
    byte with the 8-bit table.

    Returns
    -------
    numpy.ndarray
        (g,) uint16.
    """
    g, m = region.shape
    crc = np.full(g, 0xFFFF, dtype=np.uint16)
    n_words = m // 2
    if n_words:
        words = np.ascontiguousarray(region[:, : 2 * n_words]).view("<u2").T.copy()
        tmp = np.empty(g, dtype=np.uint16)
        for j in range(n_words):
            np.bitwise_xor(crc, words[j], out=tmp)
            np.take(table16, tmp, out=crc)
    if m % 2:
        index = (crc ^ region[:, -1]) & 0xFF
        crc = (crc >> 8) ^ table8[index]
    return crc


def _finish_records(
    rec: np.ndarray,
    spec: _MessageSpec,
    times: np.ndarray,
    seq: np.ndarray,
    sysid: int,
    compid: int,
    dialect: _Dialect,
) -> np.ndarray:
    """Write time, header and CRC around the payloads of one message id, block by block.

    Parameters
    ----------
    rec : numpy.ndarray
        (g, 20 + full_len) uint8 record matrix holding the unstripped payloads in columns
        ``18 : 18 + full_len``; completed in place, row i holding its record in its first
        ``lengths[i]`` bytes.
    spec : _MessageSpec
        The message.
    times : numpy.ndarray
        (g,) int64 record times, µs.
    seq : numpy.ndarray
        (g,) sequence numbers 0 .. 255.
    sysid, compid : int
        Source ids.
    dialect : _Dialect
        CRC tables.

    Returns
    -------
    numpy.ndarray
        (g,) int64 record lengths in bytes (``20 + stripped payload length``).
    """
    g = rec.shape[0]
    full = rec.shape[1] - _V2_OVERHEAD
    lengths = np.empty(g, dtype=np.int64)
    time_bytes = times.astype(">u8").view(np.uint8).reshape(g, 8)
    header = np.array(
        [MAGIC_V2, 0, 0, 0, 0, sysid, compid, *spec.msgid.to_bytes(3, "little")],
        dtype=np.uint8,
    )
    for a in range(0, g, _ROW_BLOCK):
        b = min(g, a + _ROW_BLOCK)
        blk = rec[a:b]
        plen = _stripped_lengths(blk[:, 18 : 18 + full])
        blk[:, :8] = time_bytes[a:b]
        blk[:, 8:18] = header
        blk[:, 9] = plen
        blk[:, 12] = seq[a:b]
        blk[:, 18 + full :] = 0
        lengths[a:b] = _V2_OVERHEAD + plen
        if plen.min() == plen.max():  # the usual case: one payload length in the block
            end = 18 + int(plen[0])
            # CRC_EXTRA sits where the CRC goes, so the CRC input is blk[9 : end + 1]
            blk[:, end] = spec.crc_extra
            crc = _crc_rows(blk[:, 9 : end + 1], dialect.crc_table8, dialect.crc_table16)
            blk[:, end] = crc & 0xFF
            blk[:, end + 1] = crc >> 8
            continue
        rows = np.arange(b - a)
        blk[rows, 18 + plen] = spec.crc_extra
        crc = np.empty(b - a, dtype=np.uint16)
        by_len = np.argsort(plen, kind="stable")
        lens, starts = np.unique(plen[by_len], return_index=True)
        bounds = [*starts.tolist(), b - a]
        for k, length in enumerate(lens.tolist()):
            sel = by_len[bounds[k] : bounds[k + 1]]
            crc[sel] = _crc_rows(blk[sel, 9 : 19 + length], dialect.crc_table8, dialect.crc_table16)
        blk[rows, 18 + plen] = crc & 0xFF
        blk[rows, 19 + plen] = crc >> 8
    return lengths


def encode_tlog(batches: Sequence[MavBatch], sysid: int = 1, compid: int = 1) -> bytes:
    """Write batches of MAVLink messages as one MAVLink 2 tlog, vectorised with numpy.

    All rows are merged in record-time order (stable: equal ``record_time_us`` are ordered by
    ``priority``, then batch order, then row order); ``seq`` counts 0..255 and wraps in that
    final order. Payloads are packed as little-endian structured arrays, trailing zero bytes
    are stripped per row (MAVLink 2 rule, at least one byte kept) and the CRCs are computed
    with numpy across the rows of one (message id, payload length) group, a block of rows at a
    time, looping only over byte positions (two bytes per step with a 65536-entry table).

    Parameters
    ----------
    batches : Sequence[MavBatch]
        Rows to write; several batches may carry the same message.
    sysid, compid : int
        Source system and component id of every frame (0 .. 255).

    Returns
    -------
    bytes
        The tlog: records of 8-byte big-endian record time (µs) + unsigned MAVLink 2 frame.
    """
    for label, value in (("sysid", sysid), ("compid", compid)):
        if not 0 <= operator.index(value) <= 255:
            raise ValueError(f"{label} must be in 0 .. 255, got {value}")
    dialect = _dialect()
    batches = list(batches)
    for batch in batches:
        if not isinstance(batch, MavBatch):
            raise TypeError(f"expected MavBatch, got {type(batch).__name__}")
    sizes = [b.record_time_us.shape[0] for b in batches]
    total = int(sum(sizes))
    if total == 0:
        return b""
    times = np.concatenate([b.record_time_us for b in batches])
    priority = np.concatenate(
        [np.full(size, b.priority, dtype=np.int64) for b, size in zip(batches, sizes, strict=True)]
    )
    order = np.lexsort((np.arange(total), priority, times))
    position = np.empty(total, dtype=np.int64)
    position[order] = np.arange(total)
    starts = np.concatenate([[0], np.cumsum(sizes)])

    # one group per message id, rows in final order
    members: dict[str, list[int]] = {}
    for k, batch in enumerate(batches):
        if sizes[k]:
            members.setdefault(batch.name, []).append(k)
    groups: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # positions, records, lengths
    for name, ks in members.items():
        spec = dialect.by_name[name]
        full = spec.payload_dtype.itemsize
        pos = np.concatenate([position[starts[k] : starts[k + 1]] for k in ks])
        rec = np.empty((pos.size, _V2_OVERHEAD + full), dtype=np.uint8)
        if len(ks) == 1 and np.all(pos[1:] > pos[:-1]):  # rows already in tlog order
            _fill_payloads(rec[:, 18 : 18 + full], batches[ks[0]], spec)
        else:
            payload = np.empty((pos.size, full), dtype=np.uint8)
            for k, a in zip(ks, np.cumsum([0, *(sizes[k] for k in ks)]).tolist(), strict=False):
                _fill_payloads(payload[a : a + sizes[k]], batches[k], spec)
            in_order = np.argsort(pos, kind="stable")
            pos = pos[in_order]
            rec[:, 18 : 18 + full] = payload[in_order]
        lengths = _finish_records(rec, spec, times[order[pos]], pos & 0xFF, sysid, compid, dialect)
        groups.append((pos, rec, lengths))

    record_len = np.empty(total, dtype=np.int64)
    for pos, _, lengths in groups:
        record_len[pos] = lengths
    offsets = np.concatenate([[0], np.cumsum(record_len)])
    out = np.empty(int(offsets[-1]), dtype=np.uint8)
    width = max(rec.shape[1] for _, rec, _ in groups)
    chunk = max(1, _ASSEMBLY_CHUNK_BYTES // width)
    columns = np.arange(width)
    for a in range(0, total, chunk):
        b = min(total, a + chunk)
        spans = []
        for pos, rec, _ in groups:
            i0, i1 = np.searchsorted(pos, (a, b))
            if i1 > i0:
                spans.append((pos[i0:i1] - a, rec[i0:i1]))
        if len(spans) == 1:  # one message id fills the chunk: its rows are already in order
            mat = spans[0][1]
        else:
            mat = np.empty((b - a, width), dtype=np.uint8)
            for rows, rec in spans:
                mat[rows, : rec.shape[1]] = rec
        lens = record_len[a:b]
        dest = out[offsets[a] : offsets[b]]
        if lens.min() == lens.max():
            dest.reshape(b - a, int(lens[0]))[...] = mat[:, : int(lens[0])]
        else:
            dest[...] = mat[columns[: mat.shape[1]] < lens[:, None]]
    return out.tobytes()


# --------------------------------------------------------------------------------------------
# decoder
# --------------------------------------------------------------------------------------------
@dataclass(eq=False)
class TlogScan:
    """Result of :func:`decode_tlog`.

    Attributes
    ----------
    messages : dict[str, numpy.ndarray]
        Message name -> (n_msg,) structured array in file order with fields
        ``record_time_us`` (<i8, µs since the Unix epoch), ``sysid``, ``compid``, ``seq`` (u1)
        and then every payload field by name in wire order with its MAVLink type (little
        endian; array fields as subarrays, ``char[k]`` as ``S{k}`` bytes). A payload field that
        has a header name (``seq`` of MISSION_ITEM, PING, ...) keeps it and the header field
        is called ``mav_seq``. Only message types present in the data appear.
    n_frames : int
        Good frames decoded (MAVLink 1 included).
    n_bad_crc : int
        Frames skipped for a CRC mismatch.
    n_unknown_id : int
        Frames skipped because their message id is not in the dialect (CRC not checkable).
    n_garbage_bytes : int
        Bytes skipped while resynchronising.
    n_truncated : int
        0 or 1: the data ended inside a record.
    n_mavlink1 : int
        Good frames that were MAVLink 1.
    """

    messages: dict[str, np.ndarray]
    n_frames: int
    n_bad_crc: int
    n_unknown_id: int
    n_garbage_bytes: int
    n_truncated: int
    n_mavlink1: int


@njit(cache=True, nogil=True)
def _frame_shape(data, q, extra_table):  # pragma: no cover - compiled
    """A candidate tlog record at byte ``q`` before its CRC is checked.

    Returns (status, length, msgid, crc_extra): status ``_GOOD`` when the frame is complete in
    the data and names a dialect message (its CRC still to check), else ``_UNKNOWN``,
    ``_TRUNCATED``, ``_NEED_MORE`` or ``_NOT_FRAME`` (length as :func:`_frame_status` gives it).
    """
    n = data.shape[0]
    if q + TIMESTAMP_LEN + 1 > n:
        return _NEED_MORE, 0, -1, -1
    magic = data[q + 8]
    if magic == MAGIC_V2:
        if q + 11 > n:
            return _TRUNCATED, 0, -1, -1
        flags = data[q + 10]
        if flags & ~IFLAG_SIGNED & 0xFF:
            return _NOT_FRAME, 0, -1, -1
        header = HEADER_LEN_V2
        signature = SIGNATURE_LEN if flags & IFLAG_SIGNED else 0
    elif magic == MAGIC_V1:
        if q + 10 > n:
            return _TRUNCATED, 0, -1, -1
        header = HEADER_LEN_V1
        signature = 0
    else:
        return _NOT_FRAME, 0, -1, -1
    plen = np.int64(data[q + 9])
    length = TIMESTAMP_LEN + header + plen + CRC_LEN + signature
    if q + length > n:
        return _TRUNCATED, length, -1, -1
    if header == HEADER_LEN_V2:
        msgid = (
            np.int64(data[q + 15]) | (np.int64(data[q + 16]) << 8) | (np.int64(data[q + 17]) << 16)
        )
    else:
        msgid = np.int64(data[q + 13])
    extra = np.int64(extra_table[msgid]) if msgid < extra_table.shape[0] else np.int64(-1)
    if extra < 0:
        return _UNKNOWN, length, msgid, -1
    return _GOOD, length, msgid, extra


@njit(cache=True, nogil=True)
def _crc_end(data, q):  # pragma: no cover - compiled
    """End of the CRC'd bytes of the complete frame at ``q``: where its stored CRC is."""
    header = HEADER_LEN_V2 if data[q + TIMESTAMP_LEN] == MAGIC_V2 else HEADER_LEN_V1
    return q + TIMESTAMP_LEN + header + np.int64(data[q + 9])


@njit(cache=True, nogil=True)
def _stored_crc(data, end):  # pragma: no cover - compiled
    return np.int64(data[end]) | (np.int64(data[end + 1]) << 8)


@njit(cache=True, nogil=True)
def _frame_crc(data, q, extra, slices):  # pragma: no cover - compiled
    """X.25 CRC of the complete frame at ``q`` (every byte after the magic up to the end of the
    payload, then CRC_EXTRA ``extra``), eight bytes per step (slicing-by-8: ``slices[j]`` is the
    one-byte step followed by ``j`` zero bytes, so the eight look-ups of a step are independent
    of each other)."""
    k = np.uint64(q + TIMESTAMP_LEN + 1)
    end = np.uint64(_crc_end(data, q))
    c = np.uint32(0xFFFF)
    while k + np.uint64(8) <= end:
        x0 = (np.uint32(data[k]) ^ c) & np.uint32(0xFF)
        x1 = (np.uint32(data[k + np.uint64(1)]) ^ (c >> np.uint32(8))) & np.uint32(0xFF)
        c = (
            slices[7, x0]
            ^ slices[6, x1]
            ^ slices[5, data[k + np.uint64(2)]]
            ^ slices[4, data[k + np.uint64(3)]]
            ^ slices[3, data[k + np.uint64(4)]]
            ^ slices[2, data[k + np.uint64(5)]]
            ^ slices[1, data[k + np.uint64(6)]]
            ^ slices[0, data[k + np.uint64(7)]]
        )
        k += np.uint64(8)
    while k < end:
        c = (c >> np.uint32(8)) ^ slices[0, (c ^ np.uint32(data[k])) & np.uint32(0xFF)]
        k += np.uint64(1)
    c = (c >> np.uint32(8)) ^ slices[0, (c ^ np.uint32(extra)) & np.uint32(0xFF)]
    return np.int64(c)


@njit(cache=True, nogil=True)
def _frame_status(data, q, extra_table, slices):  # pragma: no cover - compiled
    """Status and record length of a candidate tlog record starting at byte ``q``."""
    status, length, _msgid, extra = _frame_shape(data, q, extra_table)
    if status != _GOOD:
        return status, length
    crc = _frame_crc(data, q, extra, slices)
    return (_GOOD if crc == _stored_crc(data, _crc_end(data, q)) else _BAD_CRC), length


@njit(cache=True, nogil=True)
def _first_bad_crc(data, offsets, extras, lo, hi, slices):  # pragma: no cover - compiled
    """The first ``i`` in ``[lo, hi)`` whose frame (complete, at ``offsets[i]``, CRC_EXTRA
    ``extras[i]``) fails its CRC, or ``hi``."""
    for i in range(lo, hi):
        q = offsets[i]
        if _frame_crc(data, q, extras[i], slices) != _stored_crc(data, _crc_end(data, q)):
            return i
    return hi


@njit(cache=True, nogil=True)
def _is_candidate(data, q):  # pragma: no cover - compiled
    """Whether byte ``q + 8`` exists and is a MAVLink magic byte."""
    if q + TIMESTAMP_LEN >= data.shape[0]:
        return False
    magic = data[q + TIMESTAMP_LEN]
    return magic == MAGIC_V2 or magic == MAGIC_V1


@njit(cache=True, nogil=True)
def _known_header(data, q, extra_table):  # pragma: no cover - compiled
    """Whether the header at ``q`` is complete in the data and names a dialect message id."""
    n = data.shape[0]
    if data[q + TIMESTAMP_LEN] == MAGIC_V2:
        if q + TIMESTAMP_LEN + HEADER_LEN_V2 > n:
            return False
        msgid = (
            np.int64(data[q + 15]) | (np.int64(data[q + 16]) << 8) | (np.int64(data[q + 17]) << 16)
        )
    else:
        if q + TIMESTAMP_LEN + HEADER_LEN_V1 > n:
            return False
        msgid = np.int64(data[q + 13])
    return msgid < extra_table.shape[0] and extra_table[msgid] >= 0


@njit(cache=True, nogil=True)
def _record_time(data, q):  # pragma: no cover - compiled
    """Big-endian record time at ``q`` as float64 µs (only for plausibility checks)."""
    t = np.uint64(0)
    for k in range(TIMESTAMP_LEN):
        t = (t << np.uint64(8)) | np.uint64(data[q + k])
    return np.float64(t)


@njit(cache=True, nogil=True)
def _confirmed_good(data, q, have_last, last_time, extra_table, slices):  # pragma: no cover
    """Whether a candidate off the record grid at ``q`` is a good frame worth resyncing to.

    Its CRC must pass and, to keep false frames inside garbage out (a random candidate passes
    a 16-bit CRC once in 65536), either the record after it must look like a record (magic
    byte in place, or the end of the data), or its record time must be within a day of the
    last good record's.
    """
    status, length = _frame_status(data, q, extra_table, slices)
    if status != _GOOD:
        return False
    if _frame_status(data, q + length, extra_table, slices)[0] != _NOT_FRAME:
        return True
    return have_last and abs(_record_time(data, q) - last_time) <= _PLAUSIBLE_GAP_US


@njit(cache=True, nogil=True)
def _resolve_gap(data, p, g, at_end, extra_table, slices):  # pragma: no cover - compiled
    """Explain the bytes ``[p, g)`` between record boundaries that hold no good frame.

    ``g`` is the start of the next good frame, or the end of the data (``at_end``). Finds the
    earliest start ``s`` (``p`` itself or a magic position) from which whole records with a bad
    CRC or an unknown id lead exactly to ``g``, or at the end of the data into a record cut
    short. Backward dynamic programming, so each position is examined once.

    Returns (s, kind): kind 0 when nothing fits (all garbage), 1 for a chain ending at ``g``,
    2 for a chain ending in a truncated record.
    """
    reach = np.zeros(g - p + 1, dtype=np.int8)
    reach[g - p] = 1
    best = -1
    for q in range(g - 1, p - 1, -1):
        if q != p and not _is_candidate(data, q):
            continue
        status, length = _frame_status(data, q, extra_table, slices)
        kind = 0
        if status == _BAD_CRC or status == _UNKNOWN:
            if q + length <= g:
                kind = reach[q + length - p]
        elif at_end and (status == _TRUNCATED or status == _NEED_MORE):
            # a record cut by the end of the data: at a record boundary anything goes,
            # elsewhere the header must at least be complete and name a known message
            if q == p or _known_header(data, q, extra_table):
                kind = 2
        reach[q - p] = kind
        if kind:
            best = q
    if best < 0:
        return p, 0
    return best, np.int64(reach[best - p])


@njit(cache=True, nogil=True)
def _put(data, q, full_len, floats, out, row):  # pragma: no cover - compiled
    """Write the good frame at ``q`` as row ``row`` of ``out``; returns ``row + 1``.

    A row (11 + ``full_len`` bytes) is the little-endian record time, sysid, compid, seq and
    the payload, zero-padded (or cut) to ``full_len`` bytes. The signalling NaNs of the float
    fields (``floats``: (k, 2) int64 byte offset in the row and width, 4 or 8) are made quiet,
    as :func:`replay.plausibility.quiet_nans` does.
    """
    dst = out[row]
    for k in range(8):  # big-endian record time -> little-endian int64
        dst[k] = data[q + 7 - k]
    if data[q + 8] == MAGIC_V2:
        header = HEADER_LEN_V2
        dst[8] = data[q + 13]
        dst[9] = data[q + 14]
        dst[10] = data[q + 12]
    else:
        header = HEADER_LEN_V1
        dst[8] = data[q + 11]
        dst[9] = data[q + 12]
        dst[10] = data[q + 10]
    m = min(np.int64(data[q + 9]), full_len)
    src = data[q + TIMESTAMP_LEN + header : q + TIMESTAMP_LEN + header + m]
    body = dst[_ROW_PREFIX:]
    for k in range(m):
        body[k] = src[k]
    for k in range(m, full_len):
        body[k] = 0
    for j in range(floats.shape[0]):
        o = floats[j, 0]
        if floats[j, 1] == 8:  # exponent all ones, quiet bit clear, mantissa not zero
            if dst[o + 7] & 0x7F == 0x7F and dst[o + 6] & 0xF8 == 0xF0:
                rest = dst[o + 6] & 0x07
                for k in range(6):
                    rest |= dst[o + k]
                if rest:
                    dst[o + 6] |= 0x08
        elif dst[o + 3] & 0x7F == 0x7F and dst[o + 2] & 0xC0 == 0x80:
            if (dst[o + 2] & 0x3F) | dst[o + 1] | dst[o]:
                dst[o + 2] |= 0x40
    return row + 1


@njit(cache=True, nogil=True)
def _scan(
    data, p, stop, state, counts, slot_of, taken, offsets, slots, scratch, tables
):  # pragma: no cover - compiled
    """Walk the tlog records that start in ``[p, stop)``, checking CRCs and resynchronising.

    In step with the records, a batch of well-formed frames is hopped over and their CRCs are
    checked together; the good ones are taken. Anywhere else (the record at ``p`` holds no
    good frame) the next good frame is searched byte by byte and the gap before it explained
    by :func:`_resolve_gap` (bad-CRC or unknown-id records, a truncated record, garbage).

    Parameters
    ----------
    state : numpy.ndarray
        (3,) float64 carried from call to call: whether a good frame was seen, the record time
        of the last one (µs), and (out) the number of good frames of this call.
    counts : numpy.ndarray
        (6,) int64 running ``[n_good, n_bad_crc, n_unknown, n_garbage, n_truncated,
        n_mavlink1]``.
    slot_of : numpy.ndarray
        int64 slot of each message id (-1: none yet).
    taken : numpy.ndarray
        int64 good frames per slot, incremented.
    offsets, slots : numpy.ndarray
        Out: record offset and slot of each good frame, at least ``(stop - p) //
        _MIN_RECORD + 1`` entries.
    scratch : numpy.ndarray
        (3, _BATCH) int64: record offsets, message ids and CRC_EXTRA of a batch.
    tables : tuple
        The dialect's CRC_EXTRA table and CRC slices.

    Returns (p, msgid): ``msgid`` -1 when the records before ``stop`` (or the data) are done,
    ``p`` then where the next call starts; else the good frame at ``p`` has message id
    ``msgid`` that has no slot yet, for the caller to give one (then call again from ``p``).
    """
    extra_table, slices = tables
    n_data = data.shape[0]
    stop = min(stop, n_data)
    at, msgids, extras = scratch[0], scratch[1], scratch[2]
    found = 0
    while p < stop:
        q = p
        n = 0
        status = _GOOD
        while q < stop and n < _BATCH:
            status, length, msgid, extra = _frame_shape(data, q, extra_table)
            if status != _GOOD:
                break
            at[n] = q
            msgids[n] = msgid
            extras[n] = extra
            n += 1
            q += length
        bad = _first_bad_crc(data, at, extras, 0, n, slices)
        for i in range(bad):
            k = slot_of[msgids[i]]
            if k < 0:  # the caller gives it a slot; the frame is taken on the next call
                bad = i
                status = -1
                break
            offsets[found] = at[i]
            slots[found] = k
            found += 1
            taken[k] += 1
            if data[at[i] + TIMESTAMP_LEN] == MAGIC_V1:
                counts[5] += 1
        counts[0] += bad
        if bad > 0:
            state[0] = 1.0
            state[1] = _record_time(data, at[bad - 1])
        if status == -1:
            state[2] = found
            return at[bad], msgids[bad]
        if bad < n:
            p = at[bad]
        else:
            p = q
            if status == _GOOD or p >= n_data:
                continue  # the batch or the window ended in step
        # the record at p holds no good frame
        g = p + 1
        while g + TIMESTAMP_LEN < n_data:
            if _is_candidate(data, g) and _confirmed_good(
                data, g, state[0] != 0.0, state[1], extra_table, slices
            ):
                break
            g += 1
        at_end = g + TIMESTAMP_LEN >= n_data
        if at_end:
            g = n_data
        s, kind = _resolve_gap(data, p, g, at_end, extra_table, slices)
        if kind == 0:
            counts[3] += g - p
        else:
            counts[3] += s - p
            r = s
            while r < g:
                status, length = _frame_status(data, r, extra_table, slices)
                if status == _BAD_CRC:
                    counts[1] += 1
                elif status == _UNKNOWN:
                    counts[2] += 1
                else:
                    counts[4] = 1
                    break
                r += length
        p = g
    state[2] = found
    return p, np.int64(-1)


@njit(cache=True, nogil=True)
def _group(slots, n, n_slots, order, starts):  # pragma: no cover - compiled
    """Counting sort of the frames ``0 .. n - 1`` by slot (stable): the frames of slot ``k``
    are ``order[starts[k] : starts[k + 1]]``, in file order."""
    starts[:] = 0
    for i in range(n):
        starts[slots[i] + 1] += 1
    for k in range(n_slots):
        starts[k + 1] += starts[k]
    fill = starts[:n_slots].copy()
    for i in range(n):
        k = slots[i]
        order[fill[k]] = i
        fill[k] += 1


@njit(cache=True, nogil=True)
def _gather(data, offsets, frames, full_len, floats, out, row):  # pragma: no cover - compiled
    """Write the good frames ``offsets[frames]`` (all of one message id) as the rows of
    ``out`` from ``row`` on (see :func:`_put`); returns the next row."""
    for i in frames:
        row = _put(data, offsets[i], full_len, floats, out, row)
    return row


def _as_bytes_array(data: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """1-D uint8 view (no copy where possible) of bytes-like data or an array."""
    if isinstance(data, np.ndarray):
        arr = np.ascontiguousarray(data).reshape(-1)
        return arr if arr.dtype == np.uint8 else arr.view(np.uint8)
    return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)


def _float_bytes(dtype: np.dtype) -> np.ndarray:
    """(k, 2) int64 byte offset and width of every float32 / float64 value in a row of
    ``dtype`` (subarray elements one by one)."""
    out = []
    for name in dtype.names:
        fdtype, offset = dtype.fields[name][:2]
        base = fdtype.base
        if base.kind == "f" and base.itemsize in (4, 8):
            count = int(np.prod(fdtype.shape)) if fdtype.shape else 1
            out.extend((offset + k * base.itemsize, base.itemsize) for k in range(count))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


@dataclass(eq=False)
class _Rows:
    """The decoded rows of one message id, growing window by window."""

    spec: _MessageSpec
    payloads: Collection[str] | None  # the messages whose payload is kept (None: all)
    used: int = 0

    def __post_init__(self) -> None:
        spec = self.spec
        if self.payloads is None or spec.name in self.payloads:
            self.dtype, self.full_len = spec.decoded_dtype, spec.payload_dtype.itemsize
        else:  # the header fields only
            names = spec.decoded_dtype.names[: len(_HEADER_FIELDS)]
            self.dtype = np.dtype([(name, spec.decoded_dtype.fields[name][0]) for name in names])
            self.full_len = 0
        self.floats = _float_bytes(self.dtype)
        self.buffer = np.empty((0, self.dtype.itemsize), dtype=np.uint8)

    def reserve(self, need: int, guess: int) -> None:
        """Room for ``need`` rows, allocating ``guess`` (>= need) when it must grow."""
        if need <= self.buffer.shape[0]:
            return
        grown = np.empty((max(need, guess), self.dtype.itemsize), dtype=np.uint8)
        grown[: self.used] = self.buffer[: self.used]
        self.buffer = grown

    def result(self) -> np.ndarray:
        """The rows as a structured array (the buffer trimmed in place)."""
        if self.buffer.shape[0] != self.used:
            self.buffer.resize((self.used, self.dtype.itemsize), refcheck=False)
        return self.buffer.view(self.dtype).reshape(self.used)


def decode_tlog(
    data: bytes | np.ndarray | mmap.mmap, payloads: Collection[str] | None = None
) -> TlogScan:
    """Bulk-decode a tlog into one structured array per message type.

    A compiled loop walks the records (8-byte time + frame), jumping ``8 + header + len + 2``
    (``+ 13`` for a signed MAVLink 2 frame); every frame's CRC (with CRC_EXTRA) is checked
    before any layout is applied. Where a record boundary holds no good frame, the next good
    frame is searched byte by byte and the gap is explained as whole records with a bad CRC or
    an unknown message id that lead exactly to it (counted, skipped), a record cut short by the
    end of the data (``n_truncated``), or else garbage (``n_garbage_bytes``). Off the record
    grid a frame that passes its CRC is believed only if the record after it looks like a
    record or its record time is within a day of the last good one's, which keeps false frames
    in garbage out (a random candidate passes a 16-bit CRC once in 65536); so a good frame is
    lost only when it is both preceded and followed by garbage and its time is off (or it is
    the first frame of the data). Good frames are grouped by message id; payloads shorter than
    the message (MAVLink 2 trailing-zero stripping, MAVLink 1 without extensions) are padded
    with zeros, longer ones cut to the dialect's length, and the rows are viewed as a numpy
    structured array. Never raises on malformed data.

    Parameters
    ----------
    data : bytes, numpy.ndarray or mmap.mmap
        The tlog contents (bytes-like, or an array whose raw bytes are the tlog). A memory map
        (:func:`replay.formats.mcap_bulk.mapped_file`) is given back to the system as it is
        read, so that the file never weighs on the memory as a whole.
    payloads : collection of str, optional
        Decode the payloads of these message types only; the others keep their header fields
        (``record_time_us``, ``sysid``, ``compid``, ``seq``) and their counts. ``None``: all.

    Returns
    -------
    TlogScan
        Decoded messages and counters.
    """
    buf = _as_bytes_array(data)
    dialect = _dialect()
    tables = (dialect.crc_extra_table, dialect.crc_slices)
    state = np.zeros(3, dtype=np.float64)
    counts = np.zeros(6, dtype=np.int64)
    slot_of = np.full(dialect.crc_extra_table.size, -1, dtype=np.int64)
    slots: list[_Rows] = []
    taken = np.zeros(0, dtype=np.int64)
    window = min(_WINDOW_BYTES, buf.size + 1)
    offsets = np.empty(window // _MIN_RECORD + 2, dtype=np.int64)
    frame_slots = np.empty_like(offsets)
    order = np.empty_like(offsets)
    starts = np.zeros(1, dtype=np.int64)
    scratch = np.empty((3, _BATCH), dtype=np.int64)
    p = released = 0
    while p < buf.size:
        stop, n = p + window, 0
        while True:
            p, msgid = _scan(
                buf,
                p,
                stop,
                state,
                counts,
                slot_of,
                taken,
                offsets[n:],
                frame_slots[n:],
                scratch,
                tables,
            )
            p, msgid, n = int(p), int(msgid), n + int(state[2])
            if msgid < 0:
                break
            # the first frame of this message id: a slot of its own
            slot_of[msgid] = len(slots)
            slots.append(_Rows(dialect.by_id[msgid], payloads))
            taken = np.append(taken, 0)
            starts = np.zeros(len(slots) + 1, dtype=np.int64)
        _group(frame_slots, n, len(slots), order, starts)
        for k, rows in enumerate(slots):
            frames = order[starts[k] : starts[k + 1]]
            if frames.size:
                # the rows so far, extrapolated from the share of the data read to the whole
                # (+5 %): one buffer in a uniform log
                rows.reserve(int(taken[k]), int(taken[k] * 1.05 * buf.size / max(p, 1)) + 64)
                rows.used = int(
                    _gather(
                        buf, offsets, frames, rows.full_len, rows.floats, rows.buffer, rows.used
                    )
                )
        released = release(data, released, p)
    messages = {rows.spec.name: rows.result() for rows in slots}
    messages = dict(sorted(messages.items()))
    n_good, n_bad, n_unknown, n_garbage, n_truncated, n_v1 = (int(c) for c in counts)
    return TlogScan(
        messages=messages,
        n_frames=n_good,
        n_bad_crc=n_bad,
        n_unknown_id=n_unknown,
        n_garbage_bytes=n_garbage,
        n_truncated=n_truncated,
        n_mavlink1=n_v1,
    )
