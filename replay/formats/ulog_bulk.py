"""Bulk decoder of PX4 ULog data messages (``.ulg``): no Python object per message.

A ULog file (docs.px4.io, "ULog File Format") is a 16-byte header (magic, version, start time
in µs), a definitions section ('B' flag bits, 'F' formats, 'I' / 'M' info, 'P' / 'Q'
parameters) and a data section. Every message is ``uint16 msg_size`` (payload bytes, without
this 3-byte header), ``uint8 msg_type``, payload; everything is packed little-endian. In the data
section 'A' (add_logged: ``uint8 multi_id, uint16 msg_id, char[] name``) binds a msg_id to a
topic instance, and each 'D' (data: ``uint16 msg_id``, then the topic's fields) is one sample.

pyulog (PX4's parser) stays the reference and parses the header and definitions
(``parse_header_only``: a few ms, the definitions' size does not grow with the log). The data
section is walked here, in four steps:

1. :func:`_frame` (numba) walks the message headers, recording the offset of every 'D' and of
   every other message besides 'S' sync (few: 'A', 'I', 'M', 'P', 'Q', 'L', 'C', 'O');
2. those few are parsed in Python as pyulog parses them (topic layouts from 'A', info and
   parameter changes, dropouts);
3. :func:`_assign` (numba) gives each 'D' the subscription its msg_id has at that point;
4. :func:`_gather` (numba) copies the payloads of each subscription into one contiguous
   buffer, viewed as a packed structured dtype whose field names are pyulog's: nested formats
   and arrays flattened (``gyro_rad[0]``, ``esc[1].esc_rpm``), trailing ``_padding*`` fields
   dropped, ``bool`` and ``char`` as int8.

What pyulog does with bad bytes is done the same way, so that the result equals pyulog's
``ULog(file, topics)`` field for field (``tests/test_ulog_bulk.py`` checks it on real, synthetic,
cut and corrupted logs):

- a message of an unknown type with a size of 0, a type of 0 or a size over 10000 is taken as
  corruption: the walk moves on by one byte and searches the rest of the file for the sync magic
  (:data:`SYNC_MAGIC`), resuming after it (once a search fails, no further searches); a message
  of an unknown type otherwise is skipped, unless its payload holds the sync magic;
- a 'D' whose msg_id has no subscription (and was not filtered out), or whose size is not its
  format's, is skipped and marks the file corrupted;
- a message too short for its fixed fields ('D' under 2 bytes, 'O' not 2, 'L' under 9, 'C'
  under 11, 'A' under 3, an 'I' / 'M' / 'P' / 'Q' whose value has the wrong size for its type,
  a 'D' without 8 bytes at its format's ``timestamp`` offset) ends the walk there, as pyulog's
  ``struct.error`` does;
- a message running past the end of the file ends the walk (``cut_off``); nothing is ever
  allocated from a size the file does not hold;
- with appended data (incompat flag bit 0), the data section is read in the same segments.

Differences from pyulog, by design:

- ``cut_off`` is true whenever the file ends inside a message; ``replay.formats.ulog``'s pyulog
  path misses one case (a 3-byte payload cut right after its header);
- a format nested into itself is a corrupt 'A' here; pyulog recurses until Python gives up;
- so is a format larger than a 'D' message can hold (65 533 bytes: its size is a uint16, the
  msg_id takes two), which pyulog expands field by field (``float[65535]``: 65 535 fields,
  150 MB and a second for a 150-byte definition);
- with appended data *and* a resynchronisation before an appended offset, the segments end at
  true file offsets (pyulog's position counter drifts after a sync search);
- the appended offsets are read from the 'B' message at offset 16 only (where PX4 writes it);
- corrupt definitions on which pyulog loops (it seeks back before a corrupt message cut by the
  end of the file, and reads it again, forever) are a :class:`LogFormatError` here.
"""

from __future__ import annotations

import contextlib
import io
import struct
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay.formats.common import LogFormatError
from replay.jit import njit

__all__ = ["SYNC_MAGIC", "UlogData", "UlogDataset", "decode_ulog"]

#: the 8 bytes of a ULog 'S' sync message's payload, which pyulog resynchronises on
SYNC_MAGIC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
_SYNC = np.frombuffer(SYNC_MAGIC, dtype=np.uint8)
FILE_HEADER_LEN = 16
MSG_HEADER_LEN = 3
#: the most a 'D' message's data can hold: its uint16 size less the uint16 msg_id, bytes
MAX_DATA_BYTES = 0xFFFF - 2
#: pyulog's bound on a plausible message size (larger ones of unknown type are corruption)
MAX_PLAUSIBLE_SIZE = 10000
#: a nested format deeper than this is taken as a corrupt definition
MAX_NESTING = 32
#: pyulog may read the definitions this many times the file's size (plus 1 MB), then it is
#: taken as looping (corrupt definitions can make it seek back forever)
READ_BUDGET = 64

#: ULog basic type -> (struct code, size in bytes, numpy type), as pyulog's ``_UNPACK_TYPES``
BASIC_TYPES: Mapping[str, tuple[str, int, type]] = MappingProxyType(
    {
        "int8_t": ("b", 1, np.int8),
        "uint8_t": ("B", 1, np.uint8),
        "int16_t": ("h", 2, np.int16),
        "uint16_t": ("H", 2, np.uint16),
        "int32_t": ("i", 4, np.int32),
        "uint32_t": ("I", 4, np.uint32),
        "int64_t": ("q", 8, np.int64),
        "uint64_t": ("Q", 8, np.uint64),
        "float": ("f", 4, np.float32),
        "double": ("d", 8, np.float64),
        "bool": ("?", 1, np.int8),
        "char": ("c", 1, np.int8),
    }
)

_D, _S = ord("D"), ord("S")
_CONTROL_TYPES = np.zeros(256, dtype=np.bool_)
for _c in "AIMPQLCO":
    _CONTROL_TYPES[ord(_c)] = True
_CONTROL_TYPES.flags.writeable = False

# how a segment of the data section ends (:func:`_frame`)
END_EOF = 0  # the file ends at a message boundary
END_CUT_HEADER = 1  # the file ends inside a message header
END_CUT = 2  # the file ends inside a message's payload
END_READ_UNTIL = 3  # the next message crosses the segment's end (appended data)
END_STOP = 4  # a message too short for its fixed fields (pyulog's struct.error)
#: a segment end beyond any file
_NO_END = 1 << 62


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class UlogDataset:
    """The samples of one topic instance, as pyulog's ``ULog.Data``.

    Attributes
    ----------
    name : str
        Topic name, e.g. ``"sensor_combined"``.
    multi_id : int
        Instance.
    msg_id : int
        The msg_id its 'A' message gave it.
    records : numpy.ndarray
        (n,) packed little-endian structured array, one record per 'D' message in file order.
    data : Mapping[str, numpy.ndarray]
        Field name -> (n,) view of ``records`` (pyulog's names and dtypes; units as the topic's
        uORB definition states).
    """

    name: str
    multi_id: int
    msg_id: int
    records: np.ndarray
    data: Mapping[str, np.ndarray]


@dataclass(frozen=True, eq=False)
class UlogData:
    """Result of :func:`decode_ulog`: what pyulog's ``ULog`` holds, in bulk.

    Attributes
    ----------
    datasets : tuple[UlogDataset, ...]
        Topic instances with data, in pyulog's ``data_list`` order (by name, multi_id).
    header : pyulog.ULog
        pyulog's parse of the header and definitions only (``message_formats``, flags ...).
    start_timestamp_us, last_timestamp_us : int
        The header's start time and the latest 'D' timestamp decoded, µs.
    info, info_multiple : dict
        ``msg_info_dict`` / ``msg_info_multiple_dict``: definitions, then the data section's.
    initial_parameters : dict[str, int | float]
    default_parameters : dict[int, dict[str, int | float]]
    changed_parameters : list[tuple[int, str, int | float]]
        (last timestamp µs, name, value) of each 'P' in the data section.
    dropout_ms, dropout_timestamp_us : numpy.ndarray
        (k,) uint16 duration (ms) and uint64 time (µs, the last 'D' timestamp before it) of
        each logger dropout ('O').
    n_logged : int
        'L' and 'C' log-text messages (not decoded).
    n_sync : int
        'S' sync messages.
    n_data_messages : int
        'D' messages walked, of every topic (filtered out or not, corrupt or not).
    n_bad_data : int
        'D' messages skipped: no subscription (and not filtered out), or a size not their
        format's.
    n_resync : int
        Sync searches that found the magic (bytes skipped over corruption).
    cut_off : bool
        The file ends inside a message (that message is dropped).
    corrupted : bool
        pyulog's ``file_corruption``.
    """

    datasets: tuple[UlogDataset, ...]
    header: Any
    start_timestamp_us: int
    last_timestamp_us: int
    info: dict[str, Any]
    info_multiple: dict[str, list[list[Any]]]
    initial_parameters: dict[str, Any]
    default_parameters: dict[int, dict[str, Any]]
    changed_parameters: list[tuple[int, str, Any]]
    dropout_ms: NDArray[np.uint16]
    dropout_timestamp_us: NDArray[np.uint64]
    n_logged: int
    n_sync: int
    n_data_messages: int
    n_bad_data: int
    n_resync: int
    cut_off: bool
    corrupted: bool

    @property
    def topics(self) -> dict[tuple[str, int], Mapping[str, np.ndarray]]:
        """(topic name, multi_id) -> {field: (n,) array}; of a key listed twice in
        ``datasets`` (re-added under another msg_id), the last, as a dict built from pyulog's
        ``data_list`` keeps it."""
        return {(d.name, d.multi_id): d.data for d in self.datasets}


# --------------------------------------------------------------------------------------------
# compiled loops
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _find(buf, a, b, sync):  # pragma: no cover - compiled
    """First offset in ``[a, b - 8]`` where ``sync`` (8 bytes) starts, or -1."""
    first = sync[0]
    for k in range(a, b - 7):
        if buf[k] != first:
            continue
        same = True
        for j in range(1, 8):
            if buf[k + j] != sync[j]:
                same = False
                break
        if same:
            return k
    return -1


@njit(cache=True)
def _frame(buf, start, read_until, stop_at, has_sync, controls, sync, d_off, c_off):
    # pragma: no cover - compiled
    """Walk one segment of the data section from ``start`` as pyulog's ``_read_file_data``.

    Returns ``(pos, reason, has_sync, n_d, n_c, n_sync, n_resync, corrupt)``: the offset after
    the last byte read, how the segment ended (``END_*``), the sync-search state, the 'D' and
    control messages found (offsets written while they fit in ``d_off`` / ``c_off``), 'S'
    messages, successful sync searches, and whether an unknown message type meant corruption.
    The message at ``stop_at`` (if any) ends the segment after it.
    """
    n = buf.size
    pos = start
    n_d = 0
    n_c = 0
    n_sync = 0
    n_resync = 0
    corrupt = False
    reason = END_EOF
    while True:
        if pos + MSG_HEADER_LEN > n:
            reason = END_EOF if pos >= n else END_CUT_HEADER
            pos = max(pos, n)
            break
        size = np.int64(buf[pos]) | (np.int64(buf[pos + 1]) << 8)
        kind = buf[pos + 2]
        body = pos + MSG_HEADER_LEN
        end = body + size
        if end > n:
            reason = END_CUT
            pos = n
            break
        if end > read_until:
            reason = END_READ_UNTIL
            pos = end
            break
        if kind == _D:
            if size < 2:
                reason = END_STOP
                pos = end
                break
            if n_d < d_off.size:
                d_off[n_d] = pos
            n_d += 1
        elif kind == _S:
            n_sync += 1
        elif controls[kind]:
            if n_c < c_off.size:
                c_off[n_c] = pos
            n_c += 1
        elif kind == 0 or size == 0 or size > MAX_PLAUSIBLE_SIZE:  # corruption
            corrupt = True
            pos += 1
            if has_sync:
                k = _find(buf, pos, n, sync)
                if k >= 0:
                    pos = k + 8
                    n_resync += 1
                else:
                    has_sync = False
            continue
        else:  # an unknown type: skipped, unless its payload holds the sync magic
            if has_sync:
                k = _find(buf, body, end, sync)
                if k >= 0:
                    corrupt = True
                    n_resync += 1
                    pos = k + 8
                    continue
            pos = end
            continue
        if pos == stop_at:
            reason = END_STOP
            pos = end
            break
        pos = end
    return pos, reason, has_sync, n_d, n_c, n_sync, n_resync, corrupt


@njit(cache=True)
def _assign(
    buf, d_off, ev_off, ev_id, ev_sub, sub_size, sub_toff, cur, filtered, q_off, last_ts
):  # pragma: no cover - compiled
    """Give each 'D' (offsets ``d_off``, in file order) the subscription of its msg_id.

    ``ev_*`` are the 'A' messages in file order (``ev_sub`` -1: filtered out), ``cur`` (65536,)
    the current subscription per msg_id (updated), ``filtered`` the msg_ids filtered out
    (updated). ``q_off`` are offsets at which the last timestamp is wanted ('O', 'P').

    Returns ``(d_sub, counts, q_ts, last_ts, n_bad, stop)``: subscription per 'D' (-1: none),
    'D' per subscription, the last timestamp at each ``q_off``, the last timestamp, the 'D'
    skipped as corrupt, and the index of the 'D' that ended the walk (no 8 timestamp bytes at
    its format's offset: kept, then the end, as in pyulog) or -1.
    """
    n = d_off.size
    d_sub = np.full(n, -1, dtype=np.int32)
    counts = np.zeros(sub_size.size, dtype=np.int64)
    q_ts = np.zeros(q_off.size, dtype=np.uint64)
    e = 0
    q = 0
    n_bad = 0
    stop = -1
    for i in range(n):
        o = d_off[i]
        while e < ev_off.size and ev_off[e] < o:
            if ev_sub[e] >= 0:
                cur[ev_id[e]] = ev_sub[e]
            else:
                filtered[ev_id[e]] = True
            e += 1
        while q < q_off.size and q_off[q] < o:
            q_ts[q] = last_ts
            q += 1
        size = np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)
        msg_id = np.int64(buf[o + 3]) | (np.int64(buf[o + 4]) << 8)
        s = cur[msg_id]
        if s < 0:
            if not filtered[msg_id]:
                n_bad += 1
            continue
        data_size = size - 2
        if data_size != sub_size[s]:  # pyulog: itemsize <= size <= max_data_size (= itemsize)
            n_bad += 1
            continue
        d_sub[i] = s
        counts[s] += 1
        t = sub_toff[s]
        if t + 8 > data_size:
            stop = i
            break
        p = o + MSG_HEADER_LEN + 2 + t
        ts = np.uint64(0)
        for j in range(8):
            ts |= np.uint64(buf[p + j]) << np.uint64(8 * j)
        if ts > last_ts:
            last_ts = ts
    if stop < 0:
        while e < ev_off.size:
            if ev_sub[e] >= 0:
                cur[ev_id[e]] = ev_sub[e]
            else:
                filtered[ev_id[e]] = True
            e += 1
    while q < q_off.size:
        q_ts[q] = last_ts
        q += 1
    return d_sub, counts, q_ts, last_ts, n_bad, stop


@njit(cache=True)
def _gather(buf, d_off, d_sub, keep, sub_size, sub_base, out):  # pragma: no cover - compiled
    """Copy the payload (after the msg_id) of each 'D' of a kept subscription to
    ``out[sub_base[s] + k * sub_size[s]:]``, k counting that subscription's messages."""
    fill = np.zeros(sub_size.size, dtype=np.int64)
    for i in range(d_off.size):
        s = d_sub[i]
        if s < 0 or not keep[s]:
            continue
        size = sub_size[s]
        src = d_off[i] + MSG_HEADER_LEN + 2
        dst = sub_base[s] + fill[s] * size
        for j in range(size):
            out[dst + j] = buf[src + j]
        fill[s] += 1


# --------------------------------------------------------------------------------------------
# the few other messages, parsed as pyulog parses them
# --------------------------------------------------------------------------------------------
class _Stop(Exception):
    """A message too short for its fixed fields: pyulog's ``struct.error``, the walk ends."""


class _Corrupt(Exception):
    """A message pyulog skips as corrupt (its IndexError, KeyError, ValueError)."""


def _text(raw: bytes) -> str:
    return str(raw, "utf-8", "ignore")


def _info_value(data: bytes) -> tuple[str, str, Any]:
    """(type, key, value) of an 'I' / 'P' payload: ``uint8 key_len, "type key", value``."""
    if not data:
        raise _Stop
    key_len = data[0]
    parts = _text(data[1 : 1 + key_len]).split(" ")
    if len(parts) < 2:
        raise _Corrupt
    type_name, key = parts[0], parts[1]
    raw = data[1 + key_len :]
    if type_name.startswith("char["):
        return type_name, key, _text(raw)
    if type_name in BASIC_TYPES:
        code, size, _ = BASIC_TYPES[type_name]
        if len(raw) != size:
            raise _Stop
        return type_name, key, struct.unpack("<" + code, raw)[0]
    return type_name, key, raw


@dataclass(frozen=True, eq=False)
class _Layout:
    """A subscription ('A'): the topic instance and its flattened format."""

    name: str
    multi_id: int
    msg_id: int
    dtype: np.dtype
    timestamp_offset: int


def _fields(formats: Mapping[str, Any], type_name: str, depth: int) -> list:
    """A format's ``(type, array size, name)`` fields; corrupt when unknown or nested deeper than
    :data:`MAX_NESTING`."""
    if depth > MAX_NESTING:
        raise _Corrupt
    try:
        return formats[type_name].fields
    except KeyError:
        raise _Corrupt from None


def _flatten(formats: Mapping[str, Any], type_name: str, prefix: str, out: list, depth: int):
    """pyulog's ``_parse_nested_type``: (field name, basic type) of a format, nested types and
    arrays flattened."""
    for field_type, array_size, field_name in _fields(formats, type_name, depth):
        if field_type in BASIC_TYPES:
            if array_size > 0:
                out += [(f"{prefix}{field_name}[{i}]", field_type) for i in range(array_size)]
            else:
                out.append((prefix + field_name, field_type))
        elif array_size > 0:
            for i in range(array_size):
                _flatten(formats, field_type, f"{prefix}{field_name}[{i}].", out, depth + 1)
        else:
            _flatten(formats, field_type, f"{prefix}{field_name}.", out, depth + 1)


def _layout(data: bytes, formats: Mapping[str, Any], known: dict[str, Any]) -> _Layout:
    """The subscription an 'A' payload makes (pyulog's ``_MessageAddLogged``); ``known``
    caches each topic's (dtype, timestamp offset) or the exception its format raises."""
    if len(data) < 3:
        raise _Stop
    multi_id, msg_id = struct.unpack("<BH", data[:3])
    name = _text(data[3:])
    if name not in known:
        try:
            known[name] = _dtype(name, formats)
        except _Corrupt as exc:
            known[name] = exc
    if isinstance(known[name], _Corrupt):
        raise _Corrupt
    return _Layout(name, multi_id, msg_id, *known[name])


def _size(formats: Mapping[str, Any], type_name: str, depth: int = 0) -> int:
    """A format's size in bytes, nested types and arrays counted, without expanding them."""
    total = 0
    for field_type, array_size, _ in _fields(formats, type_name, depth):
        if field_type in BASIC_TYPES:
            one = BASIC_TYPES[field_type][1]
        else:
            one = _size(formats, field_type, depth + 1)
        total += one * max(array_size, 1)
        if total > MAX_DATA_BYTES:
            raise _Corrupt
    return total


def _dtype(name: str, formats: Mapping[str, Any]) -> tuple[np.dtype, int]:
    """A topic's packed dtype and the offset of its ``timestamp`` field, bytes; a format larger
    than a data message can hold (:data:`MAX_DATA_BYTES`) is corrupt, and is not expanded."""
    _size(formats, name)
    fields: list[tuple[str, str]] = []
    _flatten(formats, name, "", fields, 0)
    while fields and fields[-1][0].startswith("_padding"):
        fields.pop()
    t_off = 0
    for field_name, field_type in fields:
        if field_name == "timestamp":
            break
        t_off += BASIC_TYPES[field_type][1]
    try:
        dtype = np.dtype([(f, BASIC_TYPES[t][2]) for f, t in fields]).newbyteorder("<")
    except ValueError:  # a field name twice
        raise _Corrupt from None
    return dtype, t_off


@dataclass
class _State:
    """What persists between the segments of the data section (pyulog's ULog attributes)."""

    info: dict[str, Any]
    info_multiple: dict[str, list[list[Any]]]
    defaults: dict[int, dict[str, Any]]
    last_ts: int
    has_sync: bool = True
    corrupt: bool = False
    changed: list[tuple[int, str, Any]] = field(default_factory=list)
    dropout_ms: list[int] = field(default_factory=list)
    dropout_ts: list[int] = field(default_factory=list)
    filtered: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(65536, np.bool_))
    n_logged: int = 0
    n_sync: int = 0
    n_data: int = 0
    n_bad: int = 0
    n_resync: int = 0
    known: dict[str, Any] = field(default_factory=dict)  # topic -> (dtype, t_off) or _Corrupt


def _parse_control(
    kind: int, data: bytes, formats: Mapping[str, Any], known: dict[str, Any]
) -> tuple[str, Any]:
    """One non-'D' message as pyulog parses it: (action, argument); raises _Stop, _Corrupt."""
    if kind == ord("I"):
        return "info", _info_value(data)
    if kind == ord("M"):
        if len(data) < 1:
            raise _Stop
        return "multiple", (data[0], *_info_value(data[1:]))
    if kind == ord("P"):
        return "param", _info_value(data)
    if kind == ord("Q"):
        if len(data) < 1:
            raise _Stop
        return "default", (data[0], *_info_value(data[1:]))
    if kind == ord("A"):
        return "add", _layout(data, formats, known)
    if kind == ord("L"):
        if len(data) < 9:
            raise _Stop
        return "logged", None
    if kind == ord("C"):
        if len(data) < 11:
            raise _Stop
        return "logged", None
    if len(data) != 2:  # 'O'
        raise _Stop
    return "dropout", struct.unpack("<H", data)[0]


def _apply(state: _State, action: str, arg: Any, ts: int) -> None:
    """Apply one parsed message to the state, as pyulog does (``ts``: the last timestamp)."""
    if action == "info":
        state.info[arg[1]] = arg[2]
    elif action == "multiple":
        continued, _, key, value = arg
        if key in state.info_multiple:
            if continued:
                state.info_multiple[key][-1].append(value)
            else:
                state.info_multiple[key].append([value])
        else:
            state.info_multiple[key] = [[value]]
    elif action == "param":
        state.changed.append((ts, arg[1], arg[2]))
    elif action == "default":
        bits, _, key, value = arg
        for bit in range(8):
            if bits >> bit & 1:  # pyulog files bit b under (1 << b) - 1: 0, 1, 3, 7 ...
                state.defaults.setdefault((1 << bit) - 1, {})[key] = value
    elif action == "logged":
        state.n_logged += 1
    elif action == "dropout":
        state.dropout_ms.append(arg)
        state.dropout_ts.append(ts)


def _segment(
    buf: NDArray[np.uint8],
    start: int,
    read_until: int,
    formats: Mapping[str, Any],
    wanted: frozenset[str] | None,
    state: _State,
) -> tuple[int, int, list[UlogDataset]]:
    """Decode one segment of the data section (pyulog's ``_read_file_data``).

    Returns the offset after the last byte read, how the segment ended (``END_*``) and the
    topic instances with data, in pyulog's order before its sort (the last subscribed first).
    """
    cap_d = max(1024, (buf.size - min(start, buf.size)) // 24)
    cap_c = 1024
    stop_at = -1
    while True:
        d_off = np.empty(cap_d, dtype=np.int64)
        c_off = np.empty(cap_c, dtype=np.int64)
        pos, reason, has_sync, n_d, n_c, n_sync, n_resync, corrupt = _frame(
            buf, start, read_until, stop_at, state.has_sync, _CONTROL_TYPES, _SYNC, d_off, c_off
        )
        if n_d <= cap_d and n_c <= cap_c:
            break
        cap_d, cap_c = max(cap_d, n_d), max(cap_c, n_c)
    d_off, c_off = d_off[:n_d], c_off[:n_c]
    # the other messages, parsed (not applied yet: a later stop may cut them off)
    parsed: list[tuple[int, str, Any]] = []
    stop_offset = -1
    parse_corrupt = False
    for o in c_off.tolist():
        size = int(buf[o]) | int(buf[o + 1]) << 8
        data = buf[o + MSG_HEADER_LEN : o + MSG_HEADER_LEN + size].tobytes()
        try:
            parsed.append((o, *_parse_control(int(buf[o + 2]), data, formats, state.known)))
        except _Stop:
            stop_offset = o
            break
        except _Corrupt:
            parsed.append((o, "corrupt", None))
    if stop_offset >= 0:
        d_off = d_off[: np.searchsorted(d_off, stop_offset)]
    layouts: list[_Layout] = []
    sub_at: dict[int, int] = {}  # offset of a subscribing 'A' -> its index in layouts
    ev_off, ev_id, ev_sub = [], [], []
    for o, action, arg in parsed:
        if action == "add":
            ev_off.append(o)
            ev_id.append(arg.msg_id)
            if wanted is None or arg.name in wanted:
                sub_at[o] = len(layouts)
                layouts.append(arg)
            ev_sub.append(sub_at.get(o, -1))
    q_off = np.array([o for o, a, _ in parsed if a in ("param", "dropout")], dtype=np.int64)
    cur = np.full(65536, -1, dtype=np.int32)
    filtered = state.filtered.copy()
    d_sub, counts, q_ts, last_ts, n_bad, stop = _assign(
        buf,
        d_off,
        np.array(ev_off, dtype=np.int64),
        np.array(ev_id, dtype=np.int64),
        np.array(ev_sub, dtype=np.int64),
        np.array([lay.dtype.itemsize for lay in layouts], dtype=np.int64),
        np.array([lay.timestamp_offset for lay in layouts], dtype=np.int64),
        cur,
        filtered,
        q_off,
        np.uint64(state.last_ts),
    )
    if stop >= 0:
        stop_offset = int(d_off[stop])
        d_off, d_sub = d_off[: stop + 1], d_sub[: stop + 1]
    if stop_offset >= 0:  # walk again to the stop, for the state after it
        none = np.empty(0, dtype=np.int64)
        pos, reason, has_sync, n_d, _, n_sync, n_resync, corrupt = _frame(
            buf, start, read_until, stop_offset, state.has_sync, _CONTROL_TYPES, _SYNC, none, none
        )
        parsed = [p for p in parsed if p[0] < stop_offset]
    state.filtered = filtered
    state.has_sync = bool(has_sync)
    state.corrupt |= bool(corrupt) or n_bad > 0
    state.last_ts = int(last_ts)
    state.n_sync += int(n_sync)
    state.n_data += int(n_d)
    state.n_bad += int(n_bad)
    state.n_resync += int(n_resync)
    q_index = {o: int(t) for o, t in zip(q_off.tolist(), q_ts.tolist(), strict=True)}
    # pyulog's subscriptions dict: msg_id -> the last 'A' of it, in first-insertion order
    final: dict[int, int] = {}
    for o, action, arg in parsed:
        if action == "corrupt":
            parse_corrupt = True
        elif action == "add":
            if o in sub_at:
                final[arg.msg_id] = sub_at[o]
        else:
            _apply(state, action, arg, q_index.get(o, 0))
    state.corrupt |= parse_corrupt
    keep = np.zeros(len(layouts), dtype=np.bool_)
    for s in final.values():
        keep[s] = counts[s] * layouts[s].dtype.itemsize > 0
    sizes = np.array([lay.dtype.itemsize for lay in layouts], dtype=np.int64)
    nbytes = np.where(keep, counts * sizes, 0) if layouts else np.zeros(0, np.int64)
    base = np.concatenate(([0], np.cumsum(nbytes)[:-1])) if layouts else nbytes
    out = np.empty(int(nbytes.sum()), dtype=np.uint8)
    if keep.any():
        _gather(buf, d_off, d_sub, keep, sizes, base.astype(np.int64), out)
    datasets = []
    for s in reversed(final.values()):
        if not keep[s]:
            continue
        lay = layouts[s]
        records = out[base[s] : base[s] + nbytes[s]].view(lay.dtype)
        data = {name: records[name] for name in lay.dtype.names}
        datasets.append(UlogDataset(lay.name, lay.multi_id, lay.msg_id, records, data))
    return int(pos), int(reason), datasets


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------
class _Looping(Exception):
    """pyulog reads the definitions over and over (a corrupt message near the end of the file
    makes it seek back before that message, and it never gets past it)."""


class _EndTracked(io.BytesIO):
    """The file's bytes, remembering where pyulog stopped reading when it closes them, and
    refusing to be read more than :data:`READ_BUDGET` times over (pyulog would loop)."""

    end = 0

    def __init__(self, data: bytes) -> None:
        super().__init__(data)
        self.budget = READ_BUDGET * len(data) + (1 << 20)

    def read(self, size: int | None = -1) -> bytes:
        out = super().read(size)
        self.budget -= len(out)
        if self.budget < 0:
            raise _Looping
        return out

    def close(self) -> None:
        if not self.closed:
            self.end = self.tell()
        super().close()


def _appended_offsets(data: bytes) -> list[int]:
    """The appended-data offsets of the 'B' flag-bits message at offset 16 (0s at the end
    removed, as pyulog does)."""
    p = FILE_HEADER_LEN
    if len(data) < p + MSG_HEADER_LEN + 40 or data[p + 2] != ord("B"):
        return []
    offsets = list(struct.unpack("<3Q", data[p + MSG_HEADER_LEN + 16 : p + MSG_HEADER_LEN + 40]))
    while offsets and offsets[-1] == 0:
        offsets.pop()
    return offsets


def decode_ulog(data: bytes, topics: Iterable[str] | None = None) -> UlogData:
    """Decode a ULog file's bytes: pyulog's ``ULog(file, topics)``, in bulk.

    Parameters
    ----------
    data : bytes
        The whole file.
    topics : iterable of str, optional
        Topic names to decode (None: all; empty: none), as pyulog's message filter list.

    Returns
    -------
    UlogData
        Datasets field for field equal to pyulog's ``data_list`` (module docstring).

    Raises
    ------
    LogFormatError
        pyulog cannot parse the header or the definitions (too short, not a ULog, unknown
        incompatible flags ...). One line.
    """
    from pyulog import ULog

    data = bytes(data)
    stream = _EndTracked(data)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pyulog prints its corruption notes
            header = ULog(stream, [], parse_header_only=True)
    except _Looping:
        raise LogFormatError(
            "pyulog cannot parse its header or definitions: it loops on corrupt bytes (read "
            f"{READ_BUDGET} times the file's size)"
        ) from None
    except Exception as exc:  # pyulog raises its own, struct's and index errors on bad bytes
        text = str(exc).strip() or type(exc).__name__
        raise LogFormatError(f"pyulog cannot parse its header or definitions: {text}") from None
    buf = np.frombuffer(data, dtype=np.uint8)
    wanted = None if topics is None else frozenset(topics)
    formats = header.message_formats
    state = _State(
        info=dict(header.msg_info_dict),
        info_multiple={k: [list(v) for v in vs] for k, vs in header.msg_info_multiple_dict.items()},
        defaults={
            k: dict(v)
            for k in ((1 << b) - 1 for b in range(8))
            if (v := header.get_default_parameters(k))
        },
        last_ts=int(header.start_timestamp),
        corrupt=bool(header.file_corruption),
    )
    datasets: list[UlogDataset] = []
    pos, reason = stream.end, END_EOF
    segments = _appended_offsets(data) if header.has_data_appended else []
    for offset in segments:
        pos, reason, found = _segment(buf, pos, min(offset, _NO_END), formats, wanted, state)
        datasets += found
        datasets.sort(key=lambda d: (d.name, d.multi_id))
        if offset > sys.maxsize:  # pyulog cannot seek there
            state.corrupt = True
            break
        pos = offset
    pos, reason, found = _segment(buf, pos, _NO_END, formats, wanted, state)
    datasets += found
    datasets.sort(key=lambda d: (d.name, d.multi_id))
    return UlogData(
        datasets=tuple(datasets),
        header=header,
        start_timestamp_us=int(header.start_timestamp),
        last_timestamp_us=state.last_ts,
        info=state.info,
        info_multiple=state.info_multiple,
        initial_parameters=dict(header.initial_parameters),
        default_parameters=state.defaults,
        changed_parameters=state.changed,
        dropout_ms=np.array(state.dropout_ms, dtype=np.uint16),
        dropout_timestamp_us=np.array(state.dropout_ts, dtype=np.uint64),
        n_logged=state.n_logged,
        n_sync=state.n_sync,
        n_data_messages=state.n_data,
        n_bad_data=state.n_bad,
        n_resync=state.n_resync,
        cut_off=reason in (END_CUT_HEADER, END_CUT),
        corrupted=state.corrupt,
    )
