"""Bulk MCAP reader: every message of a file in a few numpy arrays per channel.

``mcap.reader`` spends a few µs of Python per message; an hour of 400 Hz IMU data is 1.44 M
messages. Here the container is parsed in bulk instead: compiled (numba) loops hop from record to
record and collect the message records of the top level and of each decompressed chunk as arrays
of (offset, length, channel id, log time, publish time); the payloads of each channel are then
copied back to back into one uint8 buffer, ready for :func:`replay.formats.ros2_cdr.decode_buffer`.

MCAP layout (https://mcap.dev/spec): ``\\x89MCAP0\\r\\n``, records, the same magic. A record is
``opcode: uint8, length: uint64 LE, body (length bytes)``. Strings are a uint32 byte count and
UTF-8 bytes; maps a uint32 byte count and key/value strings. The data section holds Header,
Schema, Channel, Message (``channel_id u16, sequence u32, log_time u64, publish_time u64, data``
to the end of the record), Chunk (``message_start_time u64, message_end_time u64,
uncompressed_size u64, uncompressed_crc u32, compression string, records`` as a uint64 byte count
and Schema/Channel/Message records, compressed with ``"zstd"``, ``"lz4"`` or ``""``),
MessageIndex, Attachment, Metadata and DataEnd; then the summary section (repeated Schema and
Channel records, Statistics, indexes) and the Footer.

The file is read sequentially from the start; the summary and the indexes are not needed, so a
truncated or damaged file still gives the messages of every intact record and chunk. Damage is
handled as follows (counted in :class:`McapScan`, never raised):

* A top-level record whose length runs past the end of the data: if it is a Chunk whose own
  fields delimit it (``40 + len(compression) + len(records)``) and a plausible record follows
  that end, the chunk is read with that length; otherwise the data is searched byte by byte for
  the next plausible record (a known opcode other than Header whose length fits the data and
  whose length-prefixed fields fit the record, followed by another such record or by the end of
  the data; a Footer must be followed by the magic, a Chunk needs nothing more as its CRC is
  checked) and reading resumes there. Once the file has used chunks, the search skips Schema,
  Channel and Message records: those belong inside chunks, and a damaged chunk's records (plain
  in an uncompressed chunk or in zstd's raw blocks) are not read without their CRC. When
  nothing plausible follows, the file is taken as truncated (so a chunk cut by the end of the
  data is lost whole).
* A Chunk whose declared length disagrees with its own fields is read with whichever end a
  plausible record follows (preferring the declared one); one whose header does not parse is a
  bad chunk, skipped by its declared length. A Footer not followed by the closing magic is a
  bad record, and reading goes on after it.
* A chunk that does not decompress, decompresses to another size than ``uncompressed_size``
  (zstd, lz4), fails its CRC (``uncompressed_crc``, the CRC-32 of ``zlib.crc32``, here
  computed by ISA-L, checked when non-zero) or uses an unknown compression is skipped whole;
  reading goes on with the next record. Inside a chunk, a record that runs past the end of the
  chunk stops the parsing of that chunk (the messages before it are kept, the chunk is counted
  bad).
* Records with unknown opcodes are skipped silently as the spec requires (counted). Inside a
  chunk, records other than Schema, Channel and Message are skipped the same way.
* Messages shorter than the 22-byte message header, with a log or publish time >= 2**63, on a
  channel id that no Channel record defines, and Message or Chunk records after DataEnd, are
  bad records (dropped). Schema, Channel and Metadata records whose fields do not parse are bad
  records too.

A Schema or Channel id defined twice keeps its first definition in reading order: top-level
records (data section and summary, in file order) come before the records inside chunks.
Messages are returned in file order per channel, not sorted by time; sort with
``np.argsort(log_time_ns, kind="stable")`` where needed.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import mmap
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from isal.isal_zlib import crc32  # zlib's CRC-32, 4x faster (ISA-L's SIMD): 0.1 s an hour

from replay.jit import njit

try:
    import zstandard
except ImportError:  # pragma: no cover - installed with mcap
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - installed with mcap
    lz4_frame = None

__all__ = [
    "MAGIC",
    "ChannelColumns",
    "ChannelMessages",
    "McapColumns",
    "McapScan",
    "decode_mcap",
    "mapped_file",
    "scan_mcap",
]

MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes at both ends of an MCAP file."""
_MAGIC_U64 = int.from_bytes(MAGIC, "little")

_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_CHUNK_INDEX = 0x08
_OP_ATTACHMENT = 0x09
_OP_ATTACHMENT_INDEX = 0x0A
_OP_STATISTICS = 0x0B
_OP_METADATA = 0x0C
_OP_METADATA_INDEX = 0x0D
_OP_SUMMARY_OFFSET = 0x0E
_OP_DATA_END = 0x0F

_RECORD_HEADER = 9  # opcode + uint64 length
_MESSAGE_HEADER = 22  # channel_id, sequence, log_time, publish_time
_FOOTER_LENGTH = 20

# walk status codes
_END = 0  # the walk reached the end of its range exactly
_PARTIAL = 1  # fewer than 9 bytes (a record header) were left
_OVERRUN = 2  # the record at `stop` claims more bytes than are left
_STOP = 3  # top level: the record at `stop` is a Footer, Chunk or DataEnd (handled in Python)

#: a chunk's uncompressed_size above this multiple of its compressed size is not trusted for the
#: buffer size estimate (it only guides allocation; the buffers grow when needed)
_MAX_RATIO = 64


@contextlib.contextmanager
def mapped_file(path: str | os.PathLike[str]) -> Iterator[mmap.mmap | bytes]:
    """A file's bytes, memory-mapped read-only (``b""`` for an empty file).

    A reader takes what it needs from the map and lets the system drop the pages it has read
    (:func:`release`), so that a large log never sits in memory whole. Raises ``OSError`` as
    ``open`` does.
    """
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            yield b""
            return
        view = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        yield view
    finally:
        try:
            view.close()
        except BufferError:  # an array still views it (a traceback's frame): freed with that
            pass


def release(data: object, start: int, end: int) -> int:
    """Let the system drop the pages of ``data[start:end]`` if ``data`` is a memory map (they
    are read back from the file if touched again); returns the page-aligned end released, where
    the next release starts."""
    if not isinstance(data, mmap.mmap):
        return start
    end -= end % mmap.PAGESIZE
    if end > start:
        data.madvise(mmap.MADV_DONTNEED, start, end - start)
        return end
    return start


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(eq=False)
class ChannelMessages:
    """The messages of one channel, in file order.

    Attributes
    ----------
    topic : str
        Channel topic, e.g. ``"/imu"``.
    schema_name : str
        Schema name, e.g. ``"sensor_msgs/msg/Imu"`` (``""`` when the channel has no schema or
        its Schema record is missing).
    schema_encoding : str
        Schema encoding, e.g. ``"ros2msg"`` (``""`` without a schema).
    schema_data : bytes
        Schema definition (``b""`` without a schema).
    message_encoding : str
        Message encoding, e.g. ``"cdr"``.
    log_time_ns : numpy.ndarray
        (n,) int64 MCAP log times, ns (the writer's epoch).
    publish_time_ns : numpy.ndarray
        (n,) int64 MCAP publish times, ns.
    buffer : numpy.ndarray
        (sum(lengths),) uint8: every message payload of the channel, back to back.
    offsets : numpy.ndarray
        (n,) int64 start of each payload in ``buffer``, bytes.
    lengths : numpy.ndarray
        (n,) int64 payload lengths, bytes.
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    buffer: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return int(self.lengths.size)

    def payload(self, i: int) -> bytes:
        """Payload of message ``i`` as bytes (for spot checks; use the arrays in bulk)."""
        start = int(self.offsets[i])
        return self.buffer[start : start + int(self.lengths[i])].tobytes()


@dataclass(eq=False)
class McapScan:
    """Result of :func:`scan_mcap`.

    Attributes
    ----------
    channels : dict[int, ChannelMessages]
        Every channel defined in the file (of the requested topics), by channel id, ascending;
        channels without messages are included with empty arrays.
    metadata : dict[str, dict[str, str]]
        Metadata records by name (records sharing a name are merged, later values winning).
    n_messages : int
        Messages returned (the sum over ``channels``).
    n_bad_chunks : int
        Chunks that failed to decompress, had the wrong size or CRC, used an unknown
        compression, or whose records did not parse to their end (messages before the failing
        record are kept).
    n_bad_records : int
        Malformed or unusable records: impossible lengths, fields that do not parse, messages
        shorter than their header, times >= 2**63, on undefined channels or after DataEnd.
    n_unknown_records : int
        Records with opcodes the spec does not define (or, inside chunks, does not allow there),
        skipped.
    truncated : bool
        The data ended before the Footer and closing magic, or inside a record.
    errors : list[str]
        Short notes on what went wrong, at most one per kind (the first, with its byte offset,
        and how many more there were).
    """

    channels: dict[int, ChannelMessages]
    metadata: dict[str, dict[str, str]]
    n_messages: int
    n_bad_chunks: int
    n_bad_records: int
    n_unknown_records: int
    truncated: bool
    errors: list[str]


#: ``decoder_for(topic, schema_name, message_encoding, count_hint)``: the decoder of a channel's
#: payloads (an object with ``add(src, starts, sizes, expected)``), or None to count them only
DecoderFor = Callable[[str, str, str, int], Any]


@dataclass(eq=False)
class ChannelColumns:
    """One channel of a decoding scan (:func:`decode_mcap`).

    Attributes
    ----------
    topic, schema_name, message_encoding : str
        As in :class:`ChannelMessages`.
    decoder : object or None
        What ``decoder_for`` gave for the channel, fed every payload of the channel in file
        order (None: the messages were counted only).
    n_messages : int
        Messages of the channel.
    """

    topic: str
    schema_name: str
    message_encoding: str
    decoder: Any
    n_messages: int = 0

    def feed(self, src: np.ndarray, starts: np.ndarray, sizes: np.ndarray, expected: int) -> None:
        self.n_messages += int(starts.size)
        if self.decoder is not None:
            self.decoder.add(src, starts, sizes, expected)


@dataclass(eq=False)
class McapColumns:
    """Result of :func:`decode_mcap`: the channels with messages, by id, and the counters of
    :class:`McapScan` (same meaning)."""

    channels: dict[int, ChannelColumns]
    metadata: dict[str, dict[str, str]]
    n_bad_chunks: int
    n_bad_records: int
    n_unknown_records: int
    truncated: bool
    errors: list[str]


# --------------------------------------------------------------------------------------------
# compiled record walking
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _u16(data, i):  # pragma: no cover - compiled
    # indices >= 0 taken as unsigned: no wraparound checks, so that the loads combine
    u = np.uint64(i)
    return np.int64(data[u]) | (np.int64(data[u + np.uint64(1)]) << 8)


@njit(cache=True, nogil=True, inline="always")
def _u32(data, i):  # pragma: no cover - compiled
    u = np.uint64(i)
    return (
        np.int64(data[u])
        | (np.int64(data[u + np.uint64(1)]) << 8)
        | (np.int64(data[u + np.uint64(2)]) << 16)
        | (np.int64(data[u + np.uint64(3)]) << 24)
    )


@njit(cache=True, nogil=True, inline="always")
def _i64(data, i):  # pragma: no cover - compiled
    """Little-endian uint64 at ``i`` as the int64 of the same bits (>= 2**63 is negative)."""
    u = np.uint64(i)
    bits = np.uint64(0)
    for k in range(8):
        bits |= np.uint64(data[u + np.uint64(k)]) << np.uint64(8 * k)
    return np.int64(bits)


@njit(cache=True, nogil=True, inline="always")
def _u64(data, i):  # pragma: no cover - compiled
    """Little-endian uint64 at ``i``."""
    return np.uint64(_i64(data, i))


@njit(cache=True, nogil=True)
def _skip_prefixed(data, o, limit, width):  # pragma: no cover - compiled
    """End of the ``width``-byte length-prefixed field at ``o``, or -1 if it passes ``limit``."""
    if o < 0 or o + width > limit:
        return np.int64(-1)
    if width == 4:
        count = np.uint64(_u32(data, o))
    else:
        count = _u64(data, o)
    o += width
    if count > np.uint64(limit - o):
        return np.int64(-1)
    return o + np.int64(count)


@njit(cache=True, nogil=True, inline="always")
def _body_fits(data, op, b, length):  # pragma: no cover - compiled
    """Whether the fields of a record (opcode ``op``, body at ``b``) fit in its ``length``.

    Fixed fields must be present and every length-prefixed field must end inside the record
    (trailing bytes are allowed: the spec lets records grow new fields). False for opcodes the
    spec does not define.
    """
    e = b + length
    o = np.int64(-1)
    if op == _OP_HEADER:
        o = _skip_prefixed(data, _skip_prefixed(data, b, e, 4), e, 4)
    elif op == _OP_FOOTER:
        return length >= _FOOTER_LENGTH
    elif op == _OP_SCHEMA:
        o = _skip_prefixed(data, b + 2, e, 4)
        o = _skip_prefixed(data, _skip_prefixed(data, o, e, 4), e, 4)
    elif op == _OP_CHANNEL:
        o = _skip_prefixed(data, b + 4, e, 4)
        o = _skip_prefixed(data, _skip_prefixed(data, o, e, 4), e, 4)
    elif op == _OP_MESSAGE:
        return length >= _MESSAGE_HEADER
    elif op == _OP_CHUNK:
        o = _skip_prefixed(data, _skip_prefixed(data, b + 28, e, 4), e, 8)
    elif op == _OP_MESSAGE_INDEX:
        o = _skip_prefixed(data, b + 2, e, 4)
    elif op == _OP_CHUNK_INDEX:
        o = _skip_prefixed(data, b + 32, e, 4)
        if o >= 0:
            o = _skip_prefixed(data, o + 8, e, 4)
        if o >= 0:
            o += 16
    elif op == _OP_ATTACHMENT:
        o = _skip_prefixed(data, _skip_prefixed(data, b + 16, e, 4), e, 4)
        o = _skip_prefixed(data, o, e, 8)
        if o >= 0:
            o += 4
    elif op == _OP_ATTACHMENT_INDEX:
        o = _skip_prefixed(data, _skip_prefixed(data, b + 40, e, 4), e, 4)
    elif op == _OP_STATISTICS:
        o = _skip_prefixed(data, b + 42, e, 4)
    elif op == _OP_METADATA:
        o = _skip_prefixed(data, _skip_prefixed(data, b, e, 4), e, 4)
    elif op == _OP_METADATA_INDEX:
        o = _skip_prefixed(data, b + 16, e, 4)
    elif op == _OP_SUMMARY_OFFSET:
        return length >= 17
    elif op == _OP_DATA_END:
        return length >= 4
    return 0 <= o <= e


@njit(cache=True, nogil=True)
def _plausible(data, q, end):  # pragma: no cover - compiled
    """End of a plausible top-level record at ``q`` (see :func:`_resync`), or -1."""
    if q < 0 or q + _RECORD_HEADER > end:
        return np.int64(-1)
    op = data[q]
    if op < _OP_FOOTER or op > _OP_DATA_END:
        return np.int64(-1)
    length = _u64(data, q + 1)
    if length > np.uint64(end - q - _RECORD_HEADER):
        return np.int64(-1)
    n = np.int64(length)
    if not _body_fits(data, op, q + _RECORD_HEADER, n):
        return np.int64(-1)
    r = q + _RECORD_HEADER + n
    if op == _OP_FOOTER and (r + 8 > end or _u64(data, r) != np.uint64(_MAGIC_U64)):
        return np.int64(-1)
    return r


@njit(cache=True, nogil=True)
def _resync(data, start, end, chunked):  # pragma: no cover - compiled
    """First ``q >= start`` where a plausible record starts, or -1.

    Plausible: a known opcode other than Header, a length that fits the data, length-prefixed
    fields that fit the record, and after it the end of the data or another plausible record. A
    Footer needs the closing magic instead, a Chunk nothing more (its CRC will tell): so the
    search stops at a damaged chunk rather than reading the records inside it (plain in an
    uncompressed chunk, and in the raw blocks zstd makes of incompressible data) as top-level
    records without a check. For the same reason, in a ``chunked`` file (one that has used
    chunks before the damage) Schema, Channel and Message records are not resynchronised to.
    """
    for q in range(start, end - _RECORD_HEADER + 1):
        r = _plausible(data, q, end)
        if r < 0:
            continue
        op = data[q]
        if chunked and (op == _OP_SCHEMA or op == _OP_CHANNEL or op == _OP_MESSAGE):
            continue
        if op == _OP_FOOTER or op == _OP_CHUNK or r == end or _plausible(data, r, end) >= 0:
            return np.int64(q)
    return np.int64(-1)


@njit(cache=True, nogil=True)
def _walk(data, start, end, top_level, msgs, others, indexed):  # pragma: no cover - compiled
    """Hop over the records in ``data[start:end]``.

    Parameters
    ----------
    data : numpy.ndarray
        uint8 bytes.
    start, end : int
        Byte range to walk.
    top_level : bool
        Stop at Footer, Chunk and DataEnd records (``_STOP``), which are handled in Python.
    msgs, others : numpy.ndarray
        Scratch tables (any number of rows), reused between calls; replaced by twice larger
        ones when full.
    indexed : numpy.ndarray
        (65536,) int64, top level: the entries of each channel's MessageIndex records are
        added (a hint of the message counts, for the size of the output arrays).

    Returns
    -------
    msgs : numpy.ndarray
        (>= n_msgs, 5) int64; the first ``n_msgs`` rows describe the message records of at
        least 22 bytes: record start, record length, channel id, log time, publish time (times
        as the int64 of the uint64 bits).
    n_msgs : int
    others : numpy.ndarray
        (>= n_others, 3) int64; the first ``n_others`` rows describe the records Python
        parses: Header (top level), Metadata (top level), Schema, Channel, and message records
        too short for their header: opcode, record start, record length.
    n_others : int
    n_unknown : int
        Records with an opcode the spec does not define (inside a chunk: does not allow there),
        skipped. Other known records (indexes, attachments, statistics, ...) are skipped
        silently.
    stop : int
        Where the walk stopped.
    status : int
        ``_END``, ``_PARTIAL``, ``_OVERRUN`` or (``top_level`` only) ``_STOP``.
    """
    n_msgs = 0
    n_others = 0
    n_unknown = 0
    p = start
    status = _END
    while p < end:
        if end - p < _RECORD_HEADER:
            status = _PARTIAL
            break
        op = np.int64(data[p])
        length = _u64(data, p + 1)
        if length > np.uint64(end - p - _RECORD_HEADER):
            status = _OVERRUN
            break
        n = np.int64(length)
        if top_level and (op == _OP_FOOTER or op == _OP_CHUNK or op == _OP_DATA_END):
            status = _STOP
            break
        if op == _OP_MESSAGE and n >= _MESSAGE_HEADER:
            if n_msgs == msgs.shape[0]:
                msgs = _grown(msgs, n_msgs, 2 * n_msgs + 256)
            b = p + _RECORD_HEADER
            msgs[n_msgs, 0] = p
            msgs[n_msgs, 1] = n
            msgs[n_msgs, 2] = _u16(data, b)
            msgs[n_msgs, 3] = _i64(data, b + 6)
            msgs[n_msgs, 4] = _i64(data, b + 14)
            n_msgs += 1
        elif not (
            op == _OP_SCHEMA
            or op == _OP_CHANNEL
            or op == _OP_MESSAGE
            or (top_level and (op == _OP_HEADER or op == _OP_METADATA))
        ):
            if top_level and op == _OP_MESSAGE_INDEX and n >= 6:
                b = p + _RECORD_HEADER
                entries = _u32(data, b + 2)
                if 6 + entries <= n:
                    indexed[_u16(data, b)] += entries // 16
            elif top_level and _OP_HEADER <= op <= _OP_DATA_END:
                pass  # known records the scan does not need
            else:
                n_unknown += 1
        else:
            if n_others == others.shape[0]:
                others = _grown(others, n_others, 2 * n_others + 16)
            others[n_others, 0] = op
            others[n_others, 1] = p
            others[n_others, 2] = n
            n_others += 1
        p += _RECORD_HEADER + n
    return msgs, n_msgs, others, n_others, n_unknown, p, status


@njit(cache=True, inline="always")
def _grown(rows, n, size):  # pragma: no cover - compiled
    """A (size, k) int64 table holding ``rows``' first ``n`` rows, copied element by element
    (a slice assignment would make numba compile its shape-mismatch message, seconds on a
    first run)."""
    out = np.empty((size, rows.shape[1]), dtype=np.int64)
    for i in range(n):
        for j in range(rows.shape[1]):
            out[i, j] = rows[i, j]
    return out


@njit(cache=True, nogil=True)
def _gather(src, starts, lengths, dst, pos):  # pragma: no cover - compiled
    """Copy ``src[starts[i]:starts[i] + lengths[i]]`` back to back into ``dst`` from ``pos``."""
    for i in range(starts.shape[0]):
        n = lengths[i]
        to = dst[pos : pos + n]
        fro = src[starts[i] : starts[i] + n]
        for k in range(n):  # an explicit loop over the views compiles to a plain copy
            to[k] = fro[k]
        pos += n
    return pos


# --------------------------------------------------------------------------------------------
# record bodies (few records: parsed in Python)
# --------------------------------------------------------------------------------------------
class _Malformed(ValueError):
    """A record's fields do not fit in it."""


class _Cursor:
    """Bounds-checked little-endian reads of one record body ``src[pos:end]``."""

    __slots__ = ("end", "pos", "src")

    def __init__(self, src: np.ndarray, pos: int, end: int) -> None:
        self.src, self.pos, self.end = src, pos, end

    def take(self, n: int) -> int:
        start = self.pos
        if n < 0 or start + n > self.end:
            raise _Malformed(f"field of {n} bytes at byte {start} passes the record end")
        self.pos = start + n
        return start

    def uint(self, n: int) -> int:
        start = self.take(n)
        return int.from_bytes(self.src[start : start + n].tobytes(), "little")

    def raw(self) -> bytes:
        n = self.uint(4)
        start = self.take(n)
        return self.src[start : start + n].tobytes()

    def string(self) -> str:
        return self.raw().decode("utf-8")

    def mapping(self) -> dict[str, str]:
        n = self.uint(4)
        stop = self.take(n) + n
        out: dict[str, str] = {}
        inner = _Cursor(self.src, stop - n, stop)
        while inner.pos < stop:
            key = inner.string()
            out[key] = inner.string()
        return out


@dataclass(frozen=True)
class _Schema:
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class _Channel:
    schema_id: int
    topic: str
    message_encoding: str
    metadata: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class _ChunkRef:
    """A top-level Chunk record: where its (compressed) records are and how to check them."""

    start: int  # byte offset of the record
    compression: str
    uncompressed_size: int
    crc: int
    records: tuple[int, int]  # [begin, end) of the compressed records in the file
    estimate: int  # bytes this chunk is expected to hold (for buffer sizing only)


def _decompress(
    ref: _ChunkRef, data: np.ndarray, zstd: object | None
) -> tuple[np.ndarray | None, tuple[str, str]]:
    """The records of a chunk, or ``None`` and ``(kind, note)`` saying why not.

    ``zstd`` is the scan's ``zstandard.ZstdDecompressor`` (or ``None``).
    """
    begin, end = ref.records
    comp = data[begin:end]
    at = f"chunk at byte {ref.start}"
    if ref.compression == "":
        return comp, ("", "")
    library = {"zstd": zstd, "lz4": lz4_frame}.get(ref.compression)
    if library is None:
        return None, ("compression", f"{at}: unsupported compression {ref.compression!r}")
    expected = ref.uncompressed_size
    try:  # the decompressors raise assorted exception types on bad input
        if ref.compression == "zstd":
            size = zstandard.frame_content_size(comp)
            stored = size >= 0  # -1: not stored
        else:
            size = int(lz4_frame.get_frame_info(comp)["content_size"])
            stored = size > 0  # 0: not stored
        if stored and size != expected:
            return None, ("size", f"{at}: the frame holds {size} bytes, the header says {expected}")
        if ref.compression == "zstd":
            raw = zstd.decompress(comp, max_output_size=expected)  # type: ignore[attr-defined]
        else:
            raw = lz4_frame.decompress(comp)
    except Exception as exc:
        return None, ("decompress", f"{at}: {ref.compression} decompression failed ({exc})")
    records = np.frombuffer(raw, dtype=np.uint8)
    if records.size != expected:
        return None, ("size", f"{at}: decompressed to {records.size} bytes, not {expected}")
    return records, ("", "")


def _open_chunk(
    ref: _ChunkRef, data: np.ndarray, zstd: object | None
) -> tuple[np.ndarray | None, tuple[str, str]]:
    """The records of a chunk, decompressed and checked against its CRC (when non-zero), or
    None and ``(kind, note)`` saying why not."""
    records, failure = _decompress(ref, data, zstd)
    if records is not None and ref.crc and crc32(records) != ref.crc:
        return None, ("crc", f"chunk at byte {ref.start}: CRC mismatch")
    return records, failure


def _ahead(
    pool: ThreadPoolExecutor, data: np.ndarray, chunks: list[_ChunkRef], depth: int
) -> Iterator[tuple[np.ndarray | None, tuple[str, str]]]:
    """:func:`_open_chunk` of each chunk in order, run ``depth`` chunks ahead in ``pool``."""
    local = threading.local()  # a decompressor per worker thread (they are not thread-safe)

    def job(ref: _ChunkRef) -> tuple[np.ndarray | None, tuple[str, str]]:
        zstd = getattr(local, "zstd", None)
        if zstd is None and zstandard is not None:
            zstd = local.zstd = zstandard.ZstdDecompressor()
        return _open_chunk(ref, data, zstd)

    refs = iter(chunks)
    pending = collections.deque(pool.submit(job, ref) for ref in itertools.islice(refs, depth))
    while pending:
        done = pending.popleft()
        ref = next(refs, None)
        if ref is not None:
            pending.append(pool.submit(job, ref))
        yield done.result()


# --------------------------------------------------------------------------------------------
# the scan
# --------------------------------------------------------------------------------------------
class _Notes:
    """At most one note per kind: the first text and a count."""

    def __init__(self) -> None:
        self.first: dict[str, str] = {}
        self.count: dict[str, int] = {}

    def add(self, kind: str, text: str) -> None:
        self.first.setdefault(kind, text)
        self.count[kind] = self.count.get(kind, 0) + 1

    def as_list(self) -> list[str]:
        out = []
        for kind, text in self.first.items():
            more = self.count[kind] - 1
            out.append(f"{text} (and {more} more)" if more else text)
        return out


class _Sink:
    """Growing per-channel output: payload bytes and per-message pieces."""

    __slots__ = ("buffer", "lengths", "log", "publish", "used")

    def __init__(self) -> None:
        self.buffer = np.empty(0, dtype=np.uint8)
        self.used = 0
        self.lengths: list[np.ndarray] = []
        self.log: list[np.ndarray] = []
        self.publish: list[np.ndarray] = []


def _as_uint8(data: object) -> np.ndarray:
    """1-D uint8 view (no copy where possible) of bytes-like data or an array."""
    if isinstance(data, np.ndarray):
        try:
            arr = np.ascontiguousarray(data).reshape(-1)
            return arr if arr.dtype == np.uint8 else arr.view(np.uint8)
        except (TypeError, ValueError):
            raise ValueError(f"cannot read an array of dtype {data.dtype} as bytes") from None
    if isinstance(data, str):
        raise ValueError("scan_mcap needs bytes-like data, got str (open the file in 'rb' mode)")
    try:
        view = memoryview(data)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"scan_mcap needs bytes-like data, got {type(data).__name__}") from None
    if view.c_contiguous:
        return np.frombuffer(view.cast("B"), dtype=np.uint8)
    return np.frombuffer(view.tobytes(), dtype=np.uint8)


class _Scanner:
    """State of one :func:`scan_mcap` call (nothing is shared between calls)."""

    def __init__(
        self,
        data: np.ndarray,
        topics: frozenset[str] | None,
        decoder_for: DecoderFor | None = None,
        source: object = None,
    ) -> None:
        self.data = data
        self.topics = topics
        self.decoder_for = decoder_for
        self.source = source  # the mmap the data views, if any: released as it is read
        self.released = 0
        self.targets: dict[int, ChannelColumns] = {}  # decoding: the channels decoded
        self.notes = _Notes()
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.sinks: dict[int, _Sink] = {}
        self.items: list[np.ndarray | _ChunkRef] = []  # top-level message blocks and chunks
        self.data_end = -1
        self.chunked = False  # a Chunk record has been seen at the top level
        self.n_bad_chunks = 0
        self.n_bad_records = 0
        self.n_unknown = 0
        self.truncated = False
        self.total_estimate = 0  # bytes of all items, for buffer sizing
        self.done_estimate = 0
        # walk tables, reused from chunk to chunk
        self.scratch_msgs = np.empty((0, 5), dtype=np.int64)
        self.scratch_others = np.empty((0, 3), dtype=np.int64)
        self.indexed = np.zeros(1 << 16, dtype=np.int64)

    # -- notes and counters ------------------------------------------------------------------
    def bad_record(self, kind: str, text: str, count: int = 1) -> None:
        self.n_bad_records += count
        self.notes.add(kind, text)

    def bad_chunk(self, kind: str, text: str) -> None:
        self.n_bad_chunks += 1
        self.notes.add(f"chunk-{kind}", text)

    # -- definitions ---------------------------------------------------------------------------
    def define(self, op: int, src: np.ndarray, start: int, length: int, where: str) -> None:
        """Parse a Schema, Channel or Metadata record (body ``src[start + 9 : ...]``)."""
        cur = _Cursor(src, start + _RECORD_HEADER, start + _RECORD_HEADER + length)
        try:
            if op == _OP_SCHEMA:
                sid = cur.uint(2)
                schema = _Schema(cur.string(), cur.string(), cur.raw())
                if sid == 0:
                    raise _Malformed("schema id 0 is reserved")
                self.register(self.schemas, sid, schema, f"schema {sid}", where)
            elif op == _OP_CHANNEL:
                cid, sid = cur.uint(2), cur.uint(2)
                topic, encoding = cur.string(), cur.string()
                channel = _Channel(sid, topic, encoding, tuple(cur.mapping().items()))
                self.register(self.channels, cid, channel, f"channel {cid}", where)
            else:
                name = cur.string()
                self.metadata.setdefault(name, {}).update(cur.mapping())
        except ValueError as exc:  # _Malformed, UnicodeDecodeError
            kind = {_OP_SCHEMA: "Schema", _OP_CHANNEL: "Channel"}.get(op, "Metadata")
            self.bad_record(f"bad-{kind}", f"{kind} record at {where}: {exc}")

    def register(self, table: dict, key: int, value: object, what: str, where: str) -> None:
        known = table.setdefault(key, value)
        if known != value:
            self.notes.add("conflict", f"{what} redefined differently at {where}; first kept")

    # -- phase 1: the top level ------------------------------------------------------------------
    def top_level(self) -> None:
        data, n = self.data, self.data.size
        pos = len(MAGIC)
        while True:
            msgs, n_msgs, others, n_others, n_unknown, stop, status = _walk(
                data, pos, n, True, self.scratch_msgs, self.scratch_others, self.indexed
            )
            self.scratch_msgs, self.scratch_others = msgs, others
            self.n_unknown += int(n_unknown)
            stop, status = int(stop), int(status)
            for op, start, length in others[:n_others].tolist():
                self.top_record(op, start, length)
            self.add_messages(msgs[:n_msgs].copy())
            if status == _END:
                self.truncated = True
                self.notes.add("truncated", f"data ends at byte {n} without a Footer")
                return
            if status == _PARTIAL:
                self.truncated = True
                self.notes.add("truncated", f"data ends inside a record header at byte {stop}")
                return
            op = int(data[stop])
            length = int.from_bytes(data[stop + 1 : stop + 9].tobytes(), "little")
            if status == _STOP:
                if op == _OP_FOOTER:
                    pos = self.footer(stop, length)
                    if pos < 0:
                        return
                elif op == _OP_CHUNK:
                    pos = self.chunk_record(stop, length)  # the declared length fits: >= 0
                else:
                    if self.data_end < 0:
                        self.data_end = stop
                    pos = stop + _RECORD_HEADER + length
                continue
            # _OVERRUN
            if op == _OP_CHUNK:
                pos = self.chunk_record(stop, length)
                if pos >= 0:
                    continue
            q = int(_resync(data, stop + 1, n, self.chunked))
            op_text = f"record at byte {stop} (opcode 0x{op:02x}) claims {length} bytes"
            if q < 0:
                self.truncated = True
                left = n - stop - _RECORD_HEADER
                self.notes.add("truncated", f"data ends inside a record: {op_text}, {left} left")
                return
            self.bad_record("resync", f"{op_text}, past the end; resynchronised at byte {q}")
            pos = q

    def footer(self, stop: int, length: int) -> int:
        """Check the Footer at ``stop``: -1 when reading is done, else where to go on."""
        data, n = self.data, self.data.size
        end = stop + _RECORD_HEADER + length
        if length >= _FOOTER_LENGTH and end <= n:
            tail = data[end : end + 8].tobytes()
            if tail == MAGIC:
                if end + 8 < n:
                    self.notes.add("trailing", f"{n - end - 8} bytes after the closing magic")
                return -1
            if end + 8 > n and MAGIC.startswith(tail):
                self.truncated = True
                self.notes.add("truncated", f"data ends inside the closing magic at byte {end}")
                return -1
        if end > n:  # length past the end: search on as for any other record
            q = int(_resync(data, stop + 1, n, self.chunked))
            if q < 0:
                self.truncated = True
                self.notes.add("truncated", f"data ends inside a Footer at byte {stop}")
                return -1
            self.bad_record("footer", f"bad Footer at byte {stop}; resynchronised at byte {q}")
            return q
        self.bad_record("footer", f"Footer at byte {stop} is not followed by the closing magic")
        return end

    def top_record(self, op: int, start: int, length: int) -> None:
        where = f"byte {start}"
        if op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
            self.define(op, self.data, start, length, where)
        elif op == _OP_MESSAGE:  # message records of >= 22 bytes are in `msgs`
            self.bad_record("short", f"Message record at {where} has only {length} bytes")
        elif op == _OP_HEADER and start != len(MAGIC):
            self.notes.add("header", f"Header record at {where}, not at byte 8")

    def add_messages(self, msgs: np.ndarray) -> None:
        """Queue top-level message records (in file order)."""
        if not msgs.shape[0]:
            return
        if self.data_end >= 0:
            where = f"byte {int(msgs[0, 0])}"
            self.bad_record("after-end", f"Message record after DataEnd at {where}", len(msgs))
            return
        self.items.append(msgs)
        self.total_estimate += int(msgs[:, 1].sum()) - _MESSAGE_HEADER * msgs.shape[0]

    def chunk_record(self, start: int, length: int) -> int:
        """Queue the Chunk at ``start`` (declared body ``length``); return where to go on.

        -1 when the declared length runs past the data and the chunk's own fields do not help.
        """
        data, n = self.data, self.data.size
        body = start + _RECORD_HEADER
        declared = body + length if length <= n - body else -1
        fixed = _Cursor(data, body, n)
        try:
            fixed.take(16)
            usize, crc = fixed.uint(8), fixed.uint(4)
            compression = fixed.raw().decode("utf-8")
            records_len = fixed.uint(8)
            self.chunked = True  # a chunk header, even if its records are cut short
            records = fixed.take(records_len)
            own = records + records_len
        except ValueError:
            if declared < 0:
                return -1
            self.bad_chunk("header", f"chunk at byte {start}: header does not parse")
            return declared
        if own != declared:
            at_declared = declared >= 0 and (declared == n or _plausible(data, declared, n) >= 0)
            at_own = own == n or _plausible(data, own, n) >= 0
            if 0 <= own < declared and (at_declared or not at_own):
                pass  # trailing bytes after the records (allowed)
            elif at_own:
                self.bad_record(
                    "chunk-length",
                    f"chunk at byte {start}: record length {length} disagrees with its fields "
                    f"({own - body}); read with the latter",
                )
                declared = own
            elif declared >= 0:
                self.bad_chunk("header", f"chunk at byte {start}: records pass the record end")
                return declared
            else:
                return -1
        if self.data_end >= 0:
            self.bad_record("after-end", f"Chunk record after DataEnd at byte {start}")
            return declared
        estimate = records_len
        if compression and usize <= _MAX_RATIO * records_len + (1 << 20):
            estimate = usize
        self.items.append(
            _ChunkRef(start, compression, usize, crc, (records, records + records_len), estimate)
        )
        self.total_estimate += estimate
        return declared

    # -- phase 2: chunks and payloads ------------------------------------------------------------
    def read_items(self, workers: int = 0) -> None:
        """Read the chunks and top-level messages in file order; with ``workers``, the chunks
        are decompressed and checked that many chunks ahead in a thread (zstd and the CRC let go
        of the GIL), while this one walks and decodes."""
        chunks = [item for item in self.items if isinstance(item, _ChunkRef)]
        opened: Iterator[tuple[np.ndarray | None, tuple[str, str]]]
        if workers and len(chunks) > 1:
            pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-chunks")
            opened = _ahead(pool, self.data, chunks, workers)
        else:
            pool = None
            zstd = zstandard.ZstdDecompressor() if zstandard is not None else None
            opened = (_open_chunk(ref, self.data, zstd) for ref in chunks)
        try:
            for item in self.items:
                if isinstance(item, _ChunkRef):
                    self.read_chunk(item, *next(opened))
                    self.released = release(self.source, self.released, item.records[1])
                else:
                    self.gather(item, self.data)
        finally:
            if pool is not None:
                opened.close()
                pool.shutdown(wait=True, cancel_futures=True)

    def read_chunk(
        self, ref: _ChunkRef, records: np.ndarray | None, failure: tuple[str, str]
    ) -> None:
        """Walk one decompressed, checked chunk (``records``, or None and why not); register
        its definitions, gather its messages."""
        self.done_estimate += ref.estimate
        if records is None:
            self.bad_chunk(*failure)
            return
        msgs, n_msgs, others, n_others, n_unknown, stop, status = _walk(
            records, 0, records.size, False, self.scratch_msgs, self.scratch_others, self.indexed
        )
        self.scratch_msgs, self.scratch_others = msgs, others
        self.n_unknown += int(n_unknown)
        for op, start, length in others[:n_others].tolist():
            where = f"byte {ref.start} + {start} of the chunk"
            if op == _OP_MESSAGE:
                self.bad_record("short", f"Message record at {where} has only {length} bytes")
            else:
                self.define(op, records, start, length, where)
        if status != _END:
            self.bad_chunk(
                "records",
                f"chunk at byte {ref.start}: record at +{stop} passes the chunk end; "
                f"{n_msgs} messages before it kept",
            )
        self.gather(msgs[:n_msgs], records, counted=True)

    def gather(self, msgs: np.ndarray, src: np.ndarray, counted: bool = False) -> None:
        """Append the payloads of message records ``msgs`` (in ``src``) to their channels."""
        if not counted:
            self.done_estimate += int(msgs[:, 1].sum()) - _MESSAGE_HEADER * msgs.shape[0]
        if not msgs.shape[0]:
            return
        good = (msgs[:, 3] >= 0) & (msgs[:, 4] >= 0)
        if not good.all():
            first = int(msgs[np.argmin(good), 0])
            self.bad_record(
                "time", f"message record at byte {first}: time >= 2**63", int((~good).sum())
            )
            msgs = msgs[good]
            if not msgs.shape[0]:
                return
        channel = msgs[:, 2]
        if channel.min() == channel.max():
            self.gather_channel(int(channel[0]), msgs, src)
            return
        order = np.argsort(channel.astype(np.uint16), kind="stable")
        sorted_ids = channel[order]
        bounds = [0, *(np.flatnonzero(np.diff(sorted_ids)) + 1).tolist(), order.size]
        for a, b in itertools.pairwise(bounds):
            self.gather_channel(int(sorted_ids[a]), msgs[order[a:b]], src)

    def gather_channel(self, cid: int, msgs: np.ndarray, src: np.ndarray) -> None:
        known = self.channels.get(cid)
        if known is not None and self.topics is not None and known.topic not in self.topics:
            return
        target = self.targets.get(cid)
        if target is None and self.decoder_for is not None and cid not in self.sinks:
            target = self.target(cid)  # None: defined later (if at all), staged till then
        if target is not None:
            starts = msgs[:, 0] + (_RECORD_HEADER + _MESSAGE_HEADER)
            target.feed(src, starts, msgs[:, 1] - _MESSAGE_HEADER, self.expected(target))
            return
        sink = self.sinks.get(cid)
        if sink is None:
            sink = self.sinks[cid] = _Sink()
        lengths = msgs[:, 1] - _MESSAGE_HEADER
        need = sink.used + int(lengths.sum())
        if need > sink.buffer.size:
            self.grow(sink, need)
        starts = msgs[:, 0] + (_RECORD_HEADER + _MESSAGE_HEADER)
        sink.used = int(_gather(src, starts, lengths, sink.buffer, sink.used))
        sink.lengths.append(lengths)
        sink.log.append(msgs[:, 3].copy())  # `msgs` may be a view of the reused walk table
        sink.publish.append(msgs[:, 4].copy())

    def grow(self, sink: _Sink, need: int) -> None:
        """Reallocate ``sink.buffer`` for at least ``need`` bytes, guessing the final size.

        The guess extrapolates the channel's share of the data read so far to the whole file
        (the buffer is trimmed at the end; untouched pages cost no memory), at least doubling.
        """
        done = max(self.done_estimate, 1)
        remaining = max(self.total_estimate - done, 0)
        guess = need + min(remaining, int(need * remaining / done * 1.05) + (1 << 16))
        capacity = max(need, 2 * sink.buffer.size, guess)
        try:
            grown = np.empty(capacity, dtype=np.uint8)
        except MemoryError:
            grown = np.empty(need, dtype=np.uint8)
        grown[: sink.used] = sink.buffer[: sink.used]
        sink.buffer = grown

    def target(self, cid: int) -> ChannelColumns | None:
        """The decoding target of channel ``cid``, made at its first messages; None while the
        channel or its schema is not defined."""
        channel = self.channels.get(cid)
        if channel is None or self.decoder_for is None:
            return None
        schema = self.schemas.get(channel.schema_id) if channel.schema_id else _Schema("", "", b"")
        if schema is None:
            return None
        hint = int(self.indexed[cid])
        decoder = self.decoder_for(channel.topic, schema.name, channel.message_encoding, hint)
        target = self.targets[cid] = ChannelColumns(
            channel.topic, schema.name, channel.message_encoding, decoder
        )
        return target

    def expected(self, target: ChannelColumns) -> int:
        """Messages a channel is expected to hold in all: its count so far extrapolated from
        the share of the data read (+5 %), for the size of its arrays when they must grow."""
        done = max(self.done_estimate, 1)
        share = max(self.total_estimate, done) / done
        return int(target.n_messages * share * 1.05) + 64

    def decoded(self) -> McapColumns:
        """The result of a decoding scan (staged messages of channels defined late decoded
        now, messages of undefined channels counted as bad records)."""
        for cid in sorted(self.sinks):
            sink = self.sinks.pop(cid)
            target = self.targets.get(cid) or self.target(cid)
            if target is None:
                self.sinks[cid] = sink  # never defined: counted below
                continue
            lengths = np.concatenate(sink.lengths)
            starts = np.zeros(lengths.size, dtype=np.int64)
            np.cumsum(lengths[:-1], out=starts[1:])
            target.feed(sink.buffer, starts, lengths, lengths.size)
        undefined = sorted(self.sinks)
        if undefined:
            lost = sum(sum(p.size for p in self.sinks[cid].lengths) for cid in undefined)
            self.bad_record(
                "undefined",
                f"{lost} messages on channel ids {undefined} without a Channel record",
                lost,
            )
        return McapColumns(
            channels={cid: self.targets[cid] for cid in sorted(self.targets)},
            metadata=self.metadata,
            n_bad_chunks=self.n_bad_chunks,
            n_bad_records=self.n_bad_records,
            n_unknown_records=self.n_unknown,
            truncated=self.truncated,
            errors=self.notes.as_list(),
        )

    # -- phase 3: results ------------------------------------------------------------------------
    def result(self) -> McapScan:
        channels: dict[int, ChannelMessages] = {}
        undefined = sorted(cid for cid in self.sinks if cid not in self.channels)
        if undefined:
            lost = sum(sum(p.size for p in self.sinks[cid].lengths) for cid in undefined)
            self.bad_record(
                "undefined",
                f"{lost} messages on channel ids {undefined} without a Channel record",
                lost,
            )
        for cid in sorted(self.channels):
            channel = self.channels[cid]
            if self.topics is not None and channel.topic not in self.topics:
                continue
            schema = self.schemas.get(channel.schema_id) if channel.schema_id else None
            if schema is None:
                if channel.schema_id:
                    self.notes.add(
                        "schema", f"channel {cid} uses schema {channel.schema_id}, never defined"
                    )
                schema = _Schema("", "", b"")
            sink = self.sinks.get(cid, _Sink())
            channels[cid] = _channel_messages(channel, schema, sink)
        return McapScan(
            channels=channels,
            metadata=self.metadata,
            n_messages=sum(len(c) for c in channels.values()),
            n_bad_chunks=self.n_bad_chunks,
            n_bad_records=self.n_bad_records,
            n_unknown_records=self.n_unknown,
            truncated=self.truncated,
            errors=self.notes.as_list(),
        )


def _channel_messages(channel: _Channel, schema: _Schema, sink: _Sink) -> ChannelMessages:
    def joined(pieces: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)

    lengths = joined(sink.lengths)
    offsets = np.zeros(lengths.size, dtype=np.int64)
    np.cumsum(lengths[:-1], out=offsets[1:])
    buffer = sink.buffer
    if buffer.size != sink.used:
        if buffer.flags.owndata and buffer.base is None:
            buffer.resize(sink.used, refcheck=False)  # trims in place, no copy
        else:
            buffer = buffer[: sink.used].copy()
    return ChannelMessages(
        topic=channel.topic,
        schema_name=schema.name,
        schema_encoding=schema.encoding,
        schema_data=schema.data,
        message_encoding=channel.message_encoding,
        log_time_ns=joined(sink.log),
        publish_time_ns=joined(sink.publish),
        buffer=buffer,
        offsets=offsets,
        lengths=lengths,
    )


def scan_mcap(data: bytes | np.ndarray, topics: Iterable[str] | None = None) -> McapScan:
    """Bulk-read every message (or only those of the named topics) of an MCAP, in file order.

    Parameters
    ----------
    data : bytes-like or numpy.ndarray
        The whole file (``bytes``, ``bytearray``, ``memoryview``, ``mmap``, or an array whose
        raw bytes are the file). Not copied: payloads of uncompressed chunks and unchunked
        messages are read from it directly.
    topics : iterable of str, optional
        Only return channels with these topics (a single ``str`` is one topic). ``None``: all.

    Returns
    -------
    McapScan
        Messages per channel in file order (sort with ``np.argsort(log_time_ns,
        kind="stable")`` for log-time order), metadata, and counters of what was skipped; see
        the module docstring for how damage is handled. A file without the leading magic gives
        an empty scan with a note in ``errors``.

    Raises
    ------
    ValueError
        ``data`` is not bytes-like. Malformed content never raises.

    Notes
    -----
    Chunks are decompressed one at a time (single-threaded) and their payloads copied once,
    into per-channel buffers sized from the chunk headers and trimmed at the end. The result
    holds no reference to ``data``.
    """
    buf = _as_uint8(data)
    wanted = None
    if topics is not None:
        wanted = frozenset([topics] if isinstance(topics, str) else topics)
    scanner = _Scanner(buf, wanted)
    if buf[: len(MAGIC)].tobytes() != MAGIC:
        head = buf[: len(MAGIC)].tobytes()
        scanner.notes.add("magic", f"not an MCAP file: starts with {head!r}, not {MAGIC!r}")
        return scanner.result()
    scanner.top_level()
    scanner.read_items()
    return scanner.result()


def decode_mcap(
    data: bytes | np.ndarray | mmap.mmap, decoder_for: DecoderFor, ahead: int = 2
) -> McapColumns:
    """Read every message of an MCAP, in file order, into the decoders ``decoder_for`` gives.

    The container is read as :func:`scan_mcap` reads it (the same damage handling and
    counters), but the payloads are not staged: each chunk is decompressed and its CRC checked
    once, ``ahead`` chunks in advance in a second thread, and the messages of each channel are
    handed to its decoder straight from the chunk (``decoder.add(src, starts, sizes,
    expected)``: the payloads ``src[starts[i] : starts[i] + sizes[i]]`` and the messages the
    channel is expected to hold in all). A decoder is asked for at a channel's first messages,
    with the count its MessageIndex records state (0 without them) as a hint. A memory map is
    released as it is read (:func:`mapped_file`).

    Parameters
    ----------
    data : bytes-like, numpy.ndarray or mmap.mmap
        The whole file.
    decoder_for : callable
        ``(topic, schema_name, message_encoding, count_hint) -> decoder or None``.
    ahead : int
        Chunks decompressed in advance in a second thread (0: none, all in this thread).

    Returns
    -------
    McapColumns
    """
    buf = _as_uint8(data)
    scanner = _Scanner(buf, None, decoder_for, data if isinstance(data, mmap.mmap) else None)
    if buf[: len(MAGIC)].tobytes() != MAGIC:
        head = buf[: len(MAGIC)].tobytes()
        scanner.notes.add("magic", f"not an MCAP file: starts with {head!r}, not {MAGIC!r}")
        return scanner.decoded()
    scanner.top_level()
    scanner.read_items(ahead)
    return scanner.decoded()
