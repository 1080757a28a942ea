"""Vectorised CDR encoding and decoding of a few fixed-layout ROS 2 messages.

The stock ``mcap_ros2`` serializer builds one Python object per message (some 10^4 messages/s).
Here whole columns of messages are packed and unpacked at once: all messages of one type that share
the ``header.frame_id`` length (and, for ``JointState``, the name list and array lengths) have the
same byte layout, so a batch of them is one ``(n, size)`` uint8 buffer viewed through a numpy
structured dtype with explicit offsets.

Wire format: ROS 2 CDR, XCDR1 little endian (encapsulation kind ``CDR_LE``). A 4-byte
encapsulation header ``00 01 00 00`` is followed by the fields in order, each primitive aligned to
its own size relative to the first byte after the header. A ``string`` is a uint32 length
(counting the terminating NUL) followed by the UTF-8 bytes and the NUL; an unbounded sequence is a
uint32 element count followed by the elements (aligned only when there is at least one); fixed
arrays and nested messages are inlined. The encoder writes no trailing padding (byte-identical to
``mcap_ros2``); the decoder accepts up to 3 trailing padding bytes (DDS middlewares pad the payload
to a multiple of 4) and ignores the two encapsulation option bytes.

Columns are keyed by dotted field paths of the message (``"orientation.w"``,
``"angular_velocity_covariance"``, ``"twist.linear.x"``, ``"status.status"``, ``"position"``),
see :data:`COLUMNS`. Values are in the units of the ROS message definitions (REP-103 axes, SI
units: rad, rad/s, m/s^2, Pa, degrees for NavSatFix latitude/longitude, metres).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike

from replay.jit import njit
from replay.plausibility import quiet_nans

__all__ = [
    "BULK_GROUPS",
    "COLUMNS",
    "MSGDEFS",
    "MSG_TYPES",
    "BulkDecoder",
    "decode",
    "decode_buffer",
    "encode",
]

IMU = "sensor_msgs/msg/Imu"
FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
QUATERNION_STAMPED = "geometry_msgs/msg/QuaternionStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
MAGNETIC_FIELD = "sensor_msgs/msg/MagneticField"

MSG_TYPES: tuple[str, ...] = (
    IMU,
    FLUID_PRESSURE,
    NAV_SAT_FIX,
    TWIST_STAMPED,
    QUATERNION_STAMPED,
    JOINT_STATE,
    MAGNETIC_FIELD,
)
"""The message types this module encodes and decodes (MCAP schema names)."""

# --------------------------------------------------------------------------------------------------
# Message definitions (ros2msg), keyed by "pkg/Name" as in the "MSG:" lines of a schema.

_DEFINITIONS: Mapping[str, str] = MappingProxyType(
    {
        "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
        "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
        "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
        "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
        "sensor_msgs/NavSatStatus": (
            "int8 STATUS_NO_FIX=-1\n"
            "int8 STATUS_FIX=0\n"
            "int8 STATUS_SBAS_FIX=1\n"
            "int8 STATUS_GBAS_FIX=2\n"
            "int8 status\n"
            "uint16 SERVICE_GPS=1\n"
            "uint16 SERVICE_GLONASS=2\n"
            "uint16 SERVICE_COMPASS=4\n"
            "uint16 SERVICE_GALILEO=8\n"
            "uint16 service\n"
        ),
        "sensor_msgs/Imu": (
            "std_msgs/Header header\n"
            "geometry_msgs/Quaternion orientation\n"
            "float64[9] orientation_covariance\n"
            "geometry_msgs/Vector3 angular_velocity\n"
            "float64[9] angular_velocity_covariance\n"
            "geometry_msgs/Vector3 linear_acceleration\n"
            "float64[9] linear_acceleration_covariance\n"
        ),
        "sensor_msgs/FluidPressure": (
            "std_msgs/Header header\nfloat64 fluid_pressure\nfloat64 variance\n"
        ),
        "sensor_msgs/NavSatFix": (
            "std_msgs/Header header\n"
            "sensor_msgs/NavSatStatus status\n"
            "float64 latitude\n"
            "float64 longitude\n"
            "float64 altitude\n"
            "float64[9] position_covariance\n"
            "uint8 COVARIANCE_TYPE_UNKNOWN=0\n"
            "uint8 COVARIANCE_TYPE_APPROXIMATED=1\n"
            "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN=2\n"
            "uint8 COVARIANCE_TYPE_KNOWN=3\n"
            "uint8 position_covariance_type\n"
        ),
        "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
        "geometry_msgs/QuaternionStamped": (
            "std_msgs/Header header\ngeometry_msgs/Quaternion quaternion\n"
        ),
        "sensor_msgs/MagneticField": (
            "std_msgs/Header header\n"
            "geometry_msgs/Vector3 magnetic_field\n"
            "float64[9] magnetic_field_covariance\n"
        ),
        "sensor_msgs/JointState": (
            "std_msgs/Header header\n"
            "string[] name\n"
            "float64[] position\n"
            "float64[] velocity\n"
            "float64[] effort\n"
        ),
    }
)


def _short_name(msg_type: str) -> str:
    """``"sensor_msgs/msg/Imu"`` -> ``"sensor_msgs/Imu"``."""
    pkg, _, name = msg_type.partition("/msg/")
    return f"{pkg}/{name}"


def _dependencies(short: str, found: list[str]) -> list[str]:
    """Append the nested message types of ``short`` to ``found`` in depth-first pre-order."""
    for line in _DEFINITIONS[short].splitlines():
        tokens = line.split()
        if tokens and "/" in tokens[0]:
            dep = tokens[0].split("[")[0]
            if dep not in found:
                found.append(dep)
                _dependencies(dep, found)
    return found


def _schema_text(msg_type: str) -> str:
    """Concatenated ros2msg definition as embedded in an MCAP schema (profile "ros2")."""
    short = _short_name(msg_type)
    parts = [_DEFINITIONS[short]]
    for dep in _dependencies(short, []):
        parts.append(f"{'=' * 80}\nMSG: {dep}\n{_DEFINITIONS[dep]}")
    return "".join(parts)


MSGDEFS: Mapping[str, str] = MappingProxyType({t: _schema_text(t) for t in MSG_TYPES})
"""Full ros2msg schema text (main definition, then ``====``/``MSG: pkg/Name`` sections for each
dependency) per message type, for an MCAP ``Schema`` with encoding ``"ros2msg"``."""

# --------------------------------------------------------------------------------------------------
# Field lists. A field is (kind, dotted path, fixed array length or 0 for a scalar).
# kinds: primitives "f8" "i4" "u4" "u2" "i1" "u1"; "string"; "string[]"; "f8[]".

_Field = tuple[str, str, int]
_PRIMITIVES: Mapping[str, str] = MappingProxyType(
    {"f8": "<f8", "i4": "<i4", "u4": "<u4", "u2": "<u2", "i1": "i1", "u1": "u1"}
)
_ENCAP = 4  # bytes of encapsulation header, not counted for alignment
_ENCAP_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_CHUNK_BYTES = 1 << 18  # messages are packed / unpacked ~256 KiB at a time (stays in L2 cache)


def _xyz(path: str, axes: str = "xyz") -> tuple[_Field, ...]:
    return tuple(("f8", f"{path}.{axis}", 0) for axis in axes)


_HEADER: tuple[_Field, ...] = (
    ("i4", "header.stamp.sec", 0),
    ("u4", "header.stamp.nanosec", 0),
    ("string", "header.frame_id", 0),
)
_BODIES: Mapping[str, tuple[_Field, ...]] = MappingProxyType(
    {
        IMU: (
            *_xyz("orientation", "xyzw"),
            ("f8", "orientation_covariance", 9),
            *_xyz("angular_velocity"),
            ("f8", "angular_velocity_covariance", 9),
            *_xyz("linear_acceleration"),
            ("f8", "linear_acceleration_covariance", 9),
        ),
        FLUID_PRESSURE: (("f8", "fluid_pressure", 0), ("f8", "variance", 0)),
        NAV_SAT_FIX: (
            ("i1", "status.status", 0),
            ("u2", "status.service", 0),
            ("f8", "latitude", 0),
            ("f8", "longitude", 0),
            ("f8", "altitude", 0),
            ("f8", "position_covariance", 9),
            ("u1", "position_covariance_type", 0),
        ),
        TWIST_STAMPED: (*_xyz("twist.linear"), *_xyz("twist.angular")),
        QUATERNION_STAMPED: _xyz("quaternion", "xyzw"),
        MAGNETIC_FIELD: (*_xyz("magnetic_field"), ("f8", "magnetic_field_covariance", 9)),
        JOINT_STATE: (
            ("string[]", "name", 0),
            ("f8[]", "position", 0),
            ("f8[]", "velocity", 0),
            ("f8[]", "effort", 0),
        ),
    }
)

COLUMNS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {t: tuple(path for kind, path, _ in body if kind != "string[]") for t, body in _BODIES.items()}
)
"""Column paths accepted by :func:`encode` per message type (``decode`` returns these plus
``"header.stamp_ns"``, ``"header.frame_id"`` and, for JointState, ``"name"``)."""


def _fields(msg_type: str) -> tuple[_Field, ...]:
    try:
        return _HEADER + _BODIES[msg_type]
    except KeyError:
        raise ValueError(f"unsupported message type {msg_type!r}; known: {MSG_TYPES}") from None


# --------------------------------------------------------------------------------------------------
# Layout of one message for given string lengths and sequence counts.


@dataclass(frozen=True)
class _Layout:
    """Byte layout of one message.

    Attributes
    ----------
    dtype
        Structured dtype of one whole message (itemsize = message length in bytes).
    size
        Bytes used by the fields, including the encapsulation header (<= ``dtype.itemsize``).
    counts
        ``(dtype field, value)`` of every uint32 string length / sequence count.
    strings
        ``(path, element index or -1, dtype field or "", bytes without the NUL)`` per string.
    values
        ``(path, dtype field or "", per-message shape, kind)`` per data column.
    """

    dtype: np.dtype
    size: int
    counts: tuple[tuple[str, int], ...]
    strings: tuple[tuple[str, int, str, int], ...]
    values: tuple[tuple[str, str, tuple[int, ...], str], ...]


def _align(offset: int, size: int) -> int:
    return offset + (-offset % size)


def _walk(
    fields: tuple[_Field, ...], length_at: Callable[[int, int], int], itemsize: int | None = None
) -> _Layout:
    """Lay out one message.

    Parameters
    ----------
    fields
        Field list of the message type.
    length_at
        ``length_at(byte_offset, unit_bytes)`` returns the uint32 string length (NUL included) or
        sequence count stored at ``byte_offset`` (from the start of the message, header included);
        each counted unit needs at least ``unit_bytes`` bytes after the length field. The decoder
        reads and bounds-checks it, the encoder returns the lengths it is going to write.
    itemsize
        Total message length in bytes when decoding: must be the laid-out size plus 0..3 padding
        bytes. ``None`` when encoding (itemsize = laid-out size).

    Raises
    ------
    ValueError
        ``itemsize`` does not match the layout (decoding only).
    """
    names: list[str] = ["_encap"]
    formats: list[object] = [("u1", _ENCAP)]
    offsets: list[int] = [0]
    counts: list[tuple[str, int]] = []
    strings: list[tuple[str, int, str, int]] = []
    values: list[tuple[str, str, tuple[int, ...], str]] = []
    off = 0  # relative to the end of the encapsulation header

    def put(name: str, fmt: object, rel: int) -> None:
        names.append(name)
        formats.append(fmt)
        offsets.append(_ENCAP + rel)

    def length(name: str, unit: int) -> int:
        nonlocal off
        off = _align(off, 4)
        value = length_at(_ENCAP + off, unit)
        put(f"{name}#len", "<u4", off)
        counts.append((f"{name}#len", value))
        off += 4
        return value

    def string(path: str, index: int) -> None:
        nonlocal off
        name = path if index < 0 else f"{path}[{index}]"
        n_with_nul = length(name, 1)
        nbytes = max(n_with_nul - 1, 0)
        field = ""
        if nbytes:
            field = f"{name}#str"
            put(field, ("u1", nbytes), off)
        strings.append((path, index, field, nbytes))
        off += n_with_nul

    for kind, path, count in fields:
        if kind in _PRIMITIVES:
            width = np.dtype(_PRIMITIVES[kind]).itemsize
            off = _align(off, width)
            put(path, (_PRIMITIVES[kind], (count,)) if count else _PRIMITIVES[kind], off)
            values.append((path, path, (count,) if count else (), kind))
            off += width * max(count, 1)
        elif kind == "string":
            string(path, -1)
        elif kind == "string[]":
            for index in range(length(path, 4)):
                string(path, index)
        elif kind == "f8[]":
            k = length(path, 8)
            field = ""
            if k:
                off = _align(off, 8)
                field = path
                put(path, ("<f8", (k,)), off)
                off += 8 * k
            values.append((path, field, (k,), "f8"))
        else:  # pragma: no cover - field tables are static
            raise AssertionError(kind)

    size = _ENCAP + off
    if itemsize is not None:
        if size > itemsize:
            raise ValueError(f"truncated: the fields need {size} bytes, the message has {itemsize}")
        if itemsize - size >= 4:
            raise ValueError(
                f"{itemsize - size} unexpected trailing bytes after the last field "
                f"(message has {itemsize} bytes, fields end at {size})"
            )
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize or size}
    )
    return _Layout(dtype, size, tuple(counts), tuple(strings), tuple(values))


def _reader(raw: bytes) -> Callable[[int, int], int]:
    """``length_at`` callback of :func:`_walk` that reads and bounds-checks lengths in ``raw``."""
    total = len(raw)

    def length_at(pos: int, unit: int) -> int:
        if pos + 4 > total:
            raise ValueError(f"truncated: length field at byte {pos}, message has {total} bytes")
        (value,) = _U32.unpack_from(raw, pos)
        if pos + 4 + value * unit > total:
            raise ValueError(
                f"length {value} at byte {pos} does not fit in the message ({total} bytes)"
            )
        return value

    return length_at


# --------------------------------------------------------------------------------------------------
# Encoding


def _stamp_parts(stamp_ns: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Split int64 nanoseconds into builtin_interfaces/Time ``sec`` (int32) and ``nanosec``."""
    stamp = np.asarray(stamp_ns)
    if stamp.ndim != 1:
        raise ValueError(f"stamp_ns must be 1-D (n,), got shape {stamp.shape}")
    if stamp.size == 0:
        stamp = stamp.astype(np.int64)
    if stamp.dtype.kind not in "iu":
        raise TypeError(f"stamp_ns must be integer nanoseconds, got dtype {stamp.dtype}")
    if stamp.dtype.kind == "u" and stamp.size and stamp.max() > np.iinfo(np.int64).max:
        raise ValueError("stamp_ns exceeds the int64 range")
    sec, nanosec = np.divmod(stamp.astype(np.int64), 1_000_000_000)
    info = np.iinfo(np.int32)
    if sec.size and (sec.min() < info.min or sec.max() > info.max):
        raise ValueError("stamp_ns is outside the int32 seconds range of builtin_interfaces/Time")
    return sec, nanosec


def _column(value: ArrayLike, shape: tuple[int, ...], kind: str, path: str) -> np.ndarray:
    """Validate one column and broadcast it to ``shape`` (n, ...)."""
    arr = np.asarray(value)
    if kind == "f8":
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"column {path!r}: expected real numbers, got dtype {arr.dtype}")
        arr = arr.astype(np.float64, copy=False)
    else:
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or not np.all(arr == np.trunc(arr)):
                raise ValueError(f"column {path!r}: integer field given non-integral values")
        elif arr.dtype.kind not in "biu":
            raise TypeError(f"column {path!r}: expected integers, got dtype {arr.dtype}")
        info = np.iinfo(_PRIMITIVES[kind])
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise ValueError(f"column {path!r}: values outside [{info.min}, {info.max}]")
    try:
        return np.broadcast_to(arr, shape)
    except ValueError:
        raise ValueError(
            f"column {path!r} of shape {arr.shape} does not broadcast to {shape}"
        ) from None


def encode(
    msg_type: str,
    frame_id: str,
    stamp_ns: np.ndarray,
    columns: Mapping[str, ArrayLike],
    names: Sequence[str] = (),
) -> list[bytes]:
    """Pack ``n`` messages of one type into CDR.

    Parameters
    ----------
    msg_type
        One of :data:`MSG_TYPES`, e.g. ``"sensor_msgs/msg/Imu"``.
    frame_id
        ``header.frame_id`` of every message.
    stamp_ns
        ``(n,)`` integer nanoseconds (e.g. since the Unix epoch) for ``header.stamp``:
        ``sec = stamp_ns // 10**9`` (floor, must fit int32), ``nanosec = stamp_ns % 10**9``.
    columns
        Field values keyed by dotted path (see :data:`COLUMNS`): scalar fields ``(n,)``,
        ``float64[9]`` fields ``(n, 9)``, JointState ``"position"``/``"velocity"``/``"effort"``
        ``(n, len(names))``; anything broadcasting to those shapes (scalars, ``(9,)``, ``(k,)``)
        is accepted. Units as in the ROS message (rad, rad/s, m/s^2, Pa, deg, m). Missing fields
        are zero; missing JointState arrays are empty. Integer fields (``status.status`` int8,
        ``status.service`` uint16, ``position_covariance_type`` uint8) are range-checked.
    names
        JointState only: the ``name`` list shared by all messages.

    Returns
    -------
    list of bytes
        One CDR message per stamp, each starting with the encapsulation header ``00 01 00 00``,
        without trailing padding (byte-identical to ``mcap_ros2``'s serializer).

    Raises
    ------
    ValueError
        Unknown message type or column, non-broadcastable or out-of-range values.
    TypeError
        Non-integer ``stamp_ns`` or non-numeric columns.
    """
    fields = _fields(msg_type)
    if names and msg_type != JOINT_STATE:
        raise ValueError(f"names= is only used by {JOINT_STATE}")
    known = COLUMNS[msg_type]
    unknown = sorted(set(columns) - set(known))
    if unknown:
        raise ValueError(f"unknown columns {unknown} for {msg_type}; known: {known}")
    if not isinstance(frame_id, str) or not all(isinstance(s, str) for s in names):
        raise TypeError("frame_id and names must be str")
    n = np.shape(stamp_ns)[0] if np.ndim(stamp_ns) == 1 else -1
    if n < 0:
        raise ValueError(f"stamp_ns must be 1-D (n,), got shape {np.shape(stamp_ns)}")

    texts = {("header.frame_id", -1): frame_id.encode("utf-8")}
    texts.update({("name", j): s.encode("utf-8") for j, s in enumerate(names)})
    planned = [len(texts["header.frame_id", -1]) + 1]
    if msg_type == JOINT_STATE:
        planned.append(len(names))
        planned.extend(len(texts["name", j]) + 1 for j in range(len(names)))
        planned.extend(
            len(names) if p in columns else 0 for p in ("position", "velocity", "effort")
        )
    pending = iter(planned)
    layout = _walk(fields, lambda _pos, _unit: next(pending))

    given = [
        (field, _column(columns[path], (n, *shape), kind, path))
        for path, field, shape, kind in layout.values
        if field and path in columns
    ]
    sec, nanosec = _stamp_parts(stamp_ns)
    # Packed ~256 KiB at a time into one reused buffer: constant fields are written once.
    step = max(1, _CHUNK_BYTES // layout.size)
    buf = np.zeros(min(n, step) * layout.size, dtype=np.uint8)
    recs = buf.view(layout.dtype)
    recs["_encap"] = np.frombuffer(_ENCAP_CDR_LE, dtype=np.uint8)
    for field, value in layout.counts:
        recs[field] = value
    for path, index, field, _nbytes in layout.strings:
        if field:
            recs[field] = np.frombuffer(texts[path, index], dtype=np.uint8)
    given += [("header.stamp.sec", sec), ("header.stamp.nanosec", nanosec)]
    messages: list[bytes] = []
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        part = recs[: hi - lo]
        for field, value in given:
            part[field] = value[lo:hi]
        messages += buf[: (hi - lo) * layout.size].view(f"V{layout.size}").tolist()
    return messages


# --------------------------------------------------------------------------------------------------
# Decoding

_MIN_SIZE = _ENCAP + 12  # encapsulation header, header.stamp, header.frame_id length
_RowsOf = Callable[[slice | np.ndarray, int], np.ndarray]


def _signature(layout: _Layout) -> tuple[object, ...]:
    """Output shapes of a layout (JointState: array lengths and the number of names)."""
    return (
        tuple((path, shape) for path, _f, shape, _k in layout.values),
        sum(1 for _p, index, _f, _n in layout.strings if index >= 0),
    )


class _Decoder:
    """Per-call decoding state: outputs, errors and decoded-string cache (no state is shared)."""

    def __init__(self, msg_type: str, n: int) -> None:
        self.msg_type = msg_type
        self.fields = _fields(msg_type)
        self.n = n
        self.out: dict[str, np.ndarray] | None = None
        self.signature: tuple[object, ...] | None = None
        self.reference = -1  # a message index with the reference signature
        self.errors: list[tuple[int, str]] = []
        self.texts: dict[bytes, str] = {}

    def group(self, rows_of: _RowsOf, idx: np.ndarray | None, size: int) -> None:
        """Decode all messages of length ``size`` (indices ``idx``, ``None`` = all, ascending).

        ``rows_of(dest, size)`` returns the messages ``dest`` (a slice or an index array of
        message indices) as an ``(m, size)`` uint8 array.
        """
        m = self.n if idx is None else idx.size
        if size < _MIN_SIZE:
            self.errors.append((0 if idx is None else int(idx[0]), f"too short ({size} bytes)"))
            return
        layouts: list[_Layout] = []
        step = max(1, _CHUNK_BYTES // size)
        for lo in range(0, m, step):
            hi = min(m, lo + step)
            dest: slice | np.ndarray = slice(lo, hi) if idx is None else idx[lo:hi]
            if not self.chunk(rows_of(dest, size), dest, layouts):
                return  # later messages of this group have higher indices than the error

    def chunk(self, rows: np.ndarray, dest: slice | np.ndarray, layouts: list[_Layout]) -> bool:
        """Decode equally long messages ``rows`` (m, size) into output rows ``dest``.

        ``layouts`` holds the layouts already seen for this size; new ones are appended. Returns
        False if an error was recorded.
        """
        m, size = rows.shape
        start = len(self.errors)
        bad = (rows[:, 0] != 0) | (rows[:, 1] != 1)
        limit = int(np.argmax(bad)) if bad.any() else m
        if limit < m:
            header = bytes(rows[limit, :2]).hex(" ")
            reason = f"encapsulation {header} is not CDR little endian (00 01)"
            self.errors.append((self.index(dest, limit), reason))
        flat = rows.reshape(-1)
        pending: np.ndarray | None = None if limit == m else np.arange(limit)
        tried = 0
        while pending is None or pending.size:
            if tried < len(layouts):
                layout = layouts[tried]
            else:
                first = 0 if pending is None else int(pending[0])
                try:
                    layout = _walk(self.fields, _reader(rows[first].tobytes()), size)
                except ValueError as exc:
                    # every message before `first` matched a valid layout
                    self.errors.append((self.index(dest, first), str(exc)))
                    break
                layouts.append(layout)
            tried += 1
            recs = flat.view(layout.dtype)
            match = np.ones(m if pending is None else pending.size, dtype=bool)
            for field, value in layout.counts:
                match &= (recs[field] if pending is None else recs[field][pending]) == value
            if pending is None and match.all():
                self.emit(recs, None, dest, layout)
                break
            positions = np.arange(m) if pending is None else pending
            if match.any():
                self.emit(recs, positions[match], dest, layout)
            pending = positions[~match]
        return len(self.errors) == start

    @staticmethod
    def index(dest: slice | np.ndarray, pos: int) -> int:
        """Global message index of chunk position ``pos``."""
        return int(dest.start + pos) if isinstance(dest, slice) else int(dest[pos])

    def emit(
        self, recs: np.ndarray, sel: np.ndarray | None, dest: slice | np.ndarray, layout: _Layout
    ) -> None:
        """Copy records ``recs[sel]`` (``None`` = all) into output rows ``dest[sel]``."""
        if sel is not None:
            dest = dest.start + sel if isinstance(dest, slice) else dest[sel]
        signature = _signature(layout)
        if self.out is None:
            self.allocate(layout)
            self.signature, self.reference = signature, self.index(dest, 0)
        elif signature != self.signature:
            self.errors.append(
                (
                    self.index(dest, 0),
                    f"array lengths {signature} differ from those of message "
                    f"{self.reference} {self.signature}",
                )
            )
            return
        out = self.out
        assert out is not None

        def take(field: str) -> np.ndarray:
            return recs[field] if sel is None else recs[field][sel]

        for path, field, _shape, _kind in layout.values:
            if field and not path.startswith("header.stamp."):
                out[path][dest] = take(field)
        sec = take("header.stamp.sec").astype(np.int64)
        out["header.stamp_ns"][dest] = sec * 1_000_000_000 + take("header.stamp.nanosec")
        for path, index, field, nbytes in layout.strings:
            target = (dest,) if index < 0 else (dest, index)
            if not nbytes:
                out[path][target] = ""
                continue
            block = take(field)  # (m, nbytes) uint8
            first = block[0]
            if (block == first).all():
                text = self.text(first.tobytes(), dest, 0)
                if text is not None:
                    out[path][target] = text
                continue
            keys = np.ascontiguousarray(block).view(f"V{nbytes}").ravel()
            uniq, first_pos, inverse = np.unique(keys, return_index=True, return_inverse=True)
            texts = np.empty(uniq.size, dtype=object)
            for u, key in enumerate(uniq):
                texts[u] = self.text(key.tobytes(), dest, int(first_pos[u]))
            out[path][target] = texts[inverse.ravel()]

    def text(self, data: bytes, dest: slice | np.ndarray, pos: int) -> str | None:
        """UTF-8 decode ``data`` (cached); record an error for message ``dest[pos]`` if invalid."""
        text = self.texts.get(data)
        if text is None:
            try:
                text = self.texts[data] = data.decode("utf-8")
            except UnicodeDecodeError as exc:
                self.errors.append((self.index(dest, pos), f"string is not valid UTF-8 ({exc})"))
        return text

    def allocate(self, layout: _Layout) -> None:
        n = self.n
        out = {"header.stamp_ns": np.empty(n, dtype=np.int64)}
        out["header.frame_id"] = np.empty(n, dtype=object)
        for path, _field, shape, kind in layout.values:
            if not path.startswith("header.stamp."):
                out[path] = np.empty((n, *shape), dtype=kind)
        if self.msg_type == JOINT_STATE:
            out["name"] = np.empty((n, _signature(layout)[1]), dtype=object)
        self.out = out

    def result(self) -> dict[str, np.ndarray]:
        if self.errors:
            index, reason = min(self.errors)
            raise ValueError(f"{self.msg_type} message {index}: {reason}")
        if self.out is None:  # no messages: shapes of a message without strings and arrays
            self.allocate(_walk(self.fields, lambda _pos, _unit: 0))
        assert self.out is not None
        for column in self.out.values():
            # corrupted bytes can make a signalling NaN, which raises at its first arithmetic
            quiet_nans(column)
        return self.out


def decode(msg_type: str, datas: Sequence[bytes]) -> dict[str, np.ndarray]:
    """Unpack ``n`` CDR messages of one type into columns.

    Parameters
    ----------
    msg_type
        One of :data:`MSG_TYPES`.
    datas
        ``n`` serialized messages (bytes-like), each with its 4-byte encapsulation header. They may
        differ in ``header.frame_id`` (and JointState in its name list); JointState messages must
        all have the same number of names, positions, velocities and efforts.

    Returns
    -------
    dict of str to numpy.ndarray
        ``"header.stamp_ns"`` ``(n,)`` int64 nanoseconds (``sec * 10**9 + nanosec``),
        ``"header.frame_id"`` ``(n,)`` object array of str, and every column of
        :data:`COLUMNS` (float64 ``(n,)`` or ``(n, 9)``; ``status.status`` int8,
        ``status.service`` uint16, ``position_covariance_type`` uint8; JointState ``"name"``
        ``(n, k)`` object array of str and ``"position"``/``"velocity"``/``"effort"``
        ``(n, k_i)`` float64), in message order. Every NaN is quiet: a signalling NaN (which
        corrupted bytes can make) gets its quiet bit set (:func:`replay.plausibility.quiet_nans`),
        so no arithmetic on the columns raises numpy's "invalid value encountered" warning.

    Raises
    ------
    ValueError
        Unknown message type, or a corrupt message: too short, trailing bytes beyond 3 bytes of
        padding, unsupported encapsulation, a string length or sequence count that does not fit,
        invalid UTF-8, or inconsistent JointState array lengths. The message names the lowest
        offending index (``"... message 17: ..."``).

    Notes
    -----
    Messages are grouped by total length. Each group is joined ~256 KiB at a time into an
    ``(m, size)`` uint8 buffer; the first message of a chunk whose layout is unknown is parsed in
    Python and every message whose length fields equal its ones shares the layout, so it is read
    through one structured view and scattered into the outputs.
    """
    _fields(msg_type)  # validate the type before touching the data
    if not isinstance(datas, list | tuple):
        datas = list(datas)
    n = len(datas)
    lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)

    def rows_of(dest: slice | np.ndarray, size: int) -> np.ndarray:
        if isinstance(dest, slice):
            raw = b"".join(datas[dest])
        else:
            raw = b"".join([datas[i] for i in dest.tolist()])
        return np.frombuffer(raw, dtype=np.uint8).reshape(-1, size)

    return _decode_groups(msg_type, lengths, rows_of)


def _decode_groups(msg_type: str, lengths: np.ndarray, rows_of: _RowsOf) -> dict[str, np.ndarray]:
    """Shared body of :func:`decode` and :func:`decode_buffer`: decode by groups of equal length.

    Parameters
    ----------
    msg_type
        Validated message type.
    lengths
        ``(n,)`` int64 message lengths in bytes.
    rows_of
        ``rows_of(dest, size)``: the messages ``dest`` (slice or ascending index array), all of
        length ``size``, as an ``(m, size)`` uint8 array.
    """
    n = lengths.size
    decoder = _Decoder(msg_type, n)
    if n and (lengths == lengths[0]).all():
        decoder.group(rows_of, None, int(lengths[0]))
    elif n:
        order = np.argsort(lengths, kind="stable")
        groups = np.split(order, np.flatnonzero(np.diff(lengths[order])) + 1)
        # in order of first message: the layout of message 0 is the reference for JointState
        for idx in sorted(groups, key=lambda idx: int(idx[0])):
            decoder.group(rows_of, idx, int(lengths[idx[0]]))
    return decoder.result()


def _index_array(value: ArrayLike, name: str) -> np.ndarray:
    """``value`` as a 1-D int64 array of non-negative integers (``ValueError`` otherwise)."""
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (n,), got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must be integers, got dtype {arr.dtype}")
    if arr.dtype.kind == "u" and int(arr.max()) > np.iinfo(np.int64).max:
        raise ValueError(f"{name} exceed the int64 range")
    arr = arr.astype(np.int64, copy=False)
    if int(arr.min()) < 0:
        raise ValueError(f"{name} must be >= 0")
    return arr


def decode_buffer(
    msg_type: str, buffer: np.ndarray, offsets: np.ndarray, lengths: np.ndarray
) -> dict[str, np.ndarray]:
    """Unpack ``n`` CDR messages stored in one byte buffer into columns.

    Same output as ``decode(msg_type, [bytes(buffer[o:o + l]) for o, l in zip(offsets,
    lengths)])`` (the same columns, values and errors, naming the same message index), without
    making a bytes object per message.

    Parameters
    ----------
    msg_type
        One of :data:`MSG_TYPES`.
    buffer
        1-D uint8 array (or any bytes-like object) holding the serialized messages, e.g.
        :attr:`replay.formats.mcap_bulk.ChannelMessages.buffer`.
    offsets
        ``(n,)`` integer start of each message in ``buffer``, bytes.
    lengths
        ``(n,)`` integer length of each message, bytes. Messages may lie anywhere in the buffer,
        in any order, and overlap.

    Returns
    -------
    dict of str to numpy.ndarray
        As :func:`decode`.

    Raises
    ------
    ValueError
        As :func:`decode`; also when ``buffer`` is not a 1-D uint8 array or bytes-like, or
        ``offsets``/``lengths`` are not 1-D non-negative integers of one shape that stay inside
        the buffer.

    Notes
    -----
    Equally long messages that lie back to back in the buffer (as the bulk MCAP reader lays
    them out) are viewed in place as ``(m, size)`` blocks, without copying; others are gathered
    ~256 KiB at a time.
    """
    _fields(msg_type)  # validate the type before touching the data
    if isinstance(buffer, np.ndarray):
        if buffer.ndim != 1 or buffer.dtype != np.uint8:
            raise ValueError(
                f"buffer must be a 1-D uint8 array, got {buffer.dtype} of shape {buffer.shape}"
            )
        buf = buffer
    else:
        try:
            buf = np.frombuffer(memoryview(buffer).cast("B"), dtype=np.uint8)
        except TypeError:
            raise ValueError(
                f"buffer must be a uint8 array or bytes-like, got {type(buffer).__name__}"
            ) from None
    starts = _index_array(offsets, "offsets")
    sizes = _index_array(lengths, "lengths")
    if starts.shape != sizes.shape:
        raise ValueError(f"offsets {starts.shape} and lengths {sizes.shape} differ in shape")
    if starts.size and int((starts + sizes).max()) > buf.size:
        raise ValueError(f"offsets + lengths run past the end of the buffer ({buf.size} bytes)")

    def rows_of(dest: slice | np.ndarray, size: int) -> np.ndarray:
        at = starts[dest]
        if at.size == 1 or (np.diff(at) == size).all():
            first = int(at[0])
            return buf[first : first + at.size * size].reshape(at.size, size)
        return buf[at[:, None] + np.arange(size)]

    return _decode_groups(msg_type, sizes, rows_of)


# --------------------------------------------------------------------------------------------------
# Bulk decoding of the columns a reader uses, straight into their final arrays
#
# A compiled loop reads message after message: the header, the frame_id's length and UTF-8
# bytes, then the body as a short program of runs of primitives (each run aligned, then stored
# into a group of output columns or skipped). It accepts and rejects exactly the messages that
# :func:`decode` accepts and rejects one at a time, and what it stores is bit for bit what
# :func:`decode` returns for those columns (signalling NaNs made quiet). Strings are checked,
# not kept; covariances are skipped but for the NavSatFix diagonal.

_KIND_F8, _KIND_I1, _KIND_U1, _KIND_U2 = 0, 1, 2, 3
_XYZ = ("x", "y", "z")

#: per message type: the output groups (name and what each column holds) and the body after
#: the header as runs of (kind, count, group or -1 to skip, first column in the group)
_BULK: Mapping[str, tuple[tuple[tuple[str, tuple[str, ...]], ...], tuple[tuple[int, ...], ...]]] = (
    MappingProxyType(
        {
            IMU: (
                (("angular_velocity", _XYZ), ("linear_acceleration", _XYZ)),
                (
                    (_KIND_F8, 4, -1, 0),  # orientation
                    (_KIND_F8, 9, -1, 0),
                    (_KIND_F8, 3, 0, 0),
                    (_KIND_F8, 9, -1, 0),
                    (_KIND_F8, 3, 1, 0),
                    (_KIND_F8, 9, -1, 0),
                ),
            ),
            FLUID_PRESSURE: (
                (("fluid_pressure", ("fluid_pressure",)),),
                ((_KIND_F8, 1, 0, 0), (_KIND_F8, 1, -1, 0)),
            ),
            NAV_SAT_FIX: (
                (
                    ("position", ("latitude", "longitude", "altitude")),
                    ("covariance_diagonal", ("[0]", "[4]", "[8]")),
                    ("status", ("status.status", "position_covariance_type", "")),
                ),
                (
                    (_KIND_I1, 1, 2, 0),
                    (_KIND_U2, 1, -1, 0),
                    (_KIND_F8, 3, 0, 0),
                    (_KIND_F8, 1, 1, 0),
                    (_KIND_F8, 3, -1, 0),
                    (_KIND_F8, 1, 1, 1),
                    (_KIND_F8, 3, -1, 0),
                    (_KIND_F8, 1, 1, 2),
                    (_KIND_U1, 1, 2, 1),
                ),
            ),
            TWIST_STAMPED: (
                (("twist.linear", _XYZ),),
                ((_KIND_F8, 3, 0, 0), (_KIND_F8, 3, -1, 0)),
            ),
            QUATERNION_STAMPED: (
                (("quaternion", ("x", "y", "z", "w")),),
                ((_KIND_F8, 4, 0, 0),),
            ),
            MAGNETIC_FIELD: (
                (("magnetic_field", _XYZ),),
                ((_KIND_F8, 3, 0, 0), (_KIND_F8, 9, -1, 0)),
            ),
        }
    )
)
BULK_GROUPS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        **{t: tuple(name for name, _ in groups) for t, (groups, _) in _BULK.items()},
        JOINT_STATE: ("position",),
    }
)
"""The column groups :class:`BulkDecoder` returns per message type, each an ``(n, width)``
float64 array: ``angular_velocity``, ``linear_acceleration``, ``twist.linear``,
``magnetic_field`` (x, y, z), ``quaternion`` (x, y, z, w), ``fluid_pressure`` (width 1),
NavSatFix ``position`` (latitude, longitude, altitude), ``covariance_diagonal``
(``position_covariance[0, 4, 8]``) and ``status`` (``status.status``,
``position_covariance_type``, 0), JointState ``position``."""


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _u32_at(src, i):  # pragma: no cover - compiled
    """The little-endian uint32 at ``i`` (indices unsigned: no wraparound checks, so that the
    four loads become one)."""
    u = np.uint64(i)
    return np.int64(
        np.uint32(src[u])
        | (np.uint32(src[u + np.uint64(1)]) << np.uint32(8))
        | (np.uint32(src[u + np.uint64(2)]) << np.uint32(16))
        | (np.uint32(src[u + np.uint64(3)]) << np.uint32(24))
    )


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _f8_bits(src, i):  # pragma: no cover - compiled
    """The little-endian float64 at ``i`` as its uint64 bits, a signalling NaN made quiet."""
    u = np.uint64(i)
    bits = np.uint64(0)
    for k in range(8):
        bits |= np.uint64(src[u + np.uint64(k)]) << np.uint64(8 * k)
    exponent = np.uint64(0x7FF0000000000000)
    quiet = np.uint64(0x0008000000000000)
    if bits & exponent == exponent and bits & (quiet - np.uint64(1)) and not bits & quiet:
        bits |= quiet
    return bits


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _utf8_ok(src, lo, hi):  # pragma: no cover - compiled
    """Whether ``src[lo:hi]`` is valid UTF-8 (as Python's strict decoder has it)."""
    i = lo
    while i < hi:
        c = src[i]
        if c < 0x80:
            i += 1
            continue
        if 0xC2 <= c <= 0xDF:
            n, low, high = 1, 0x80, 0xBF
        elif c == 0xE0:
            n, low, high = 2, 0xA0, 0xBF
        elif c == 0xED:
            n, low, high = 2, 0x80, 0x9F
        elif 0xE1 <= c <= 0xEF:
            n, low, high = 2, 0x80, 0xBF
        elif c == 0xF0:
            n, low, high = 3, 0x90, 0xBF
        elif 0xF1 <= c <= 0xF3:
            n, low, high = 3, 0x80, 0xBF
        elif c == 0xF4:
            n, low, high = 3, 0x80, 0x8F
        else:
            return False
        if i + n >= hi:
            return False
        if src[i + 1] < low or src[i + 1] > high:
            return False
        for j in range(2, n + 1):
            if src[i + j] & 0xC0 != 0x80:
                return False
        i += n + 1
    return True


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _string_end(src, a, size, off, unit):  # pragma: no cover - compiled
    """Checks of a uint32 length at message offset ``_ENCAP + off`` (``off`` 4-aligned
    first): it fits, and ``unit`` bytes per counted item fit after it. Returns (off after the
    length field, the length), off -1 when a check fails."""
    off += -off % 4
    pos = _ENCAP + off
    if pos + 4 > size:
        return np.int64(-1), np.int64(0)
    value = _u32_at(src, a + pos)
    if pos + 4 + value * unit > size:
        return np.int64(-1), np.int64(0)
    return off + 4, value


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _header_end(src, a, size):  # pragma: no cover - compiled
    """Offset (after the encapsulation) where the body of the message at ``src[a:a+size]``
    starts, or -1 if the encapsulation, the header or its frame_id does not decode."""
    if size < _MIN_SIZE or src[a] != 0 or src[a + 1] != 1:
        return np.int64(-1)
    off, n = _string_end(src, a, size, np.int64(8), np.int64(1))
    if off < 0 or (n > 1 and not _utf8_ok(src, a + _ENCAP + off, a + _ENCAP + off + n - 1)):
        return np.int64(-1)
    return off + n


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _stamp_ns(src, a):  # pragma: no cover - compiled
    sec = _u32_at(src, a + 4)
    if sec >= 1 << 31:
        sec -= 1 << 32
    return sec * 1_000_000_000 + _u32_at(src, a + 8)


@njit(cache=True, nogil=True)
def _decode_fixed(src, starts, sizes, runs, stamps, bits, values, row, bad):  # pragma: no cover
    """Decode the messages ``src[starts[i] : starts[i] + sizes[i]]`` of a fixed body ``runs``
    into rows ``row, row + 1, ...`` of ``stamps`` and the groups ``bits`` / ``values`` (the
    same (groups, capacity, width) array as uint64 and float64). ``bad``: [count of messages
    that do not decode, index of the first (-1 if none yet), index of ``starts[0]``], updated.
    Returns the next row."""
    sizes_of = (8, 1, 1, 2)
    for i in range(starts.shape[0]):
        a, size = starts[i], sizes[i]
        off = _header_end(src, a, size)
        if off >= 0:
            body = off
            for r in range(runs.shape[0]):
                width = sizes_of[runs[r, 0]]
                off += -off % width
                off += width * runs[r, 1]
            if _ENCAP + off > size or size - (_ENCAP + off) >= 4:
                off = -1
        if off < 0:
            if bad[1] < 0:
                bad[1] = bad[2] + i
            bad[0] += 1
            continue
        stamps[row] = _stamp_ns(src, a)
        off = body
        for r in range(runs.shape[0]):
            kind, count, group, col = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3]
            width = sizes_of[kind]
            off += -off % width
            if group >= 0:
                at = a + _ENCAP + off
                for j in range(count):
                    if kind == _KIND_F8:
                        bits[group, row, col + j] = _f8_bits(src, at + 8 * j)
                    elif kind == _KIND_I1:
                        values[group, row, col + j] = np.float64(np.int8(src[at + j]))
                    elif kind == _KIND_U1:
                        values[group, row, col + j] = np.float64(src[at + j])
                    else:
                        values[group, row, col + j] = np.float64(
                            np.int64(src[at + 2 * j]) | (np.int64(src[at + 2 * j + 1]) << 8)
                        )
            off += width * count
        row += 1
    return row


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def _joint_layout(src, a, size, out):  # pragma: no cover - compiled
    """Layout of the JointState message at ``src[a:a+size]``: ``out`` = (names, positions,
    velocities, efforts, byte offset of the positions in the message); False if it does not
    decode."""
    off = _header_end(src, a, size)
    if off < 0:
        return False
    off, names = _string_end(src, a, size, off, np.int64(4))
    if off < 0:
        return False
    for _ in range(names):
        off, n = _string_end(src, a, size, off, np.int64(1))
        if off < 0 or (n > 1 and not _utf8_ok(src, a + _ENCAP + off, a + _ENCAP + off + n - 1)):
            return False
        off += n
    out[0] = names
    for k in range(3):
        off, n = _string_end(src, a, size, off, np.int64(8))
        if off < 0:
            return False
        if n:
            off += -off % 8
        if k == 0:
            out[4] = _ENCAP + off
        out[1 + k] = n
        off += 8 * n
    return _ENCAP + off <= size and size - (_ENCAP + off) < 4


@njit(cache=True, nogil=True)
def _decode_joint(src, starts, sizes, reference, stamps, bits, row, bad):  # pragma: no cover
    """:func:`_decode_fixed` for JointState: the positions into ``bits[0]``. ``reference``:
    the (names, positions, velocities, efforts) of the first message that decodes, -1 before
    one is found; a message with other counts does not decode. Returns (the next row, the
    index of a message that decodes while ``reference`` is unset (for the caller to set it
    and call again from there), else -1)."""
    layout = np.zeros(5, dtype=np.int64)
    for i in range(starts.shape[0]):
        a, size = starts[i], sizes[i]
        ok = _joint_layout(src, a, size, layout)
        if ok and reference[0] < 0:
            return row, i
        if ok:
            for k in range(4):
                ok = ok and layout[k] == reference[k]
        if not ok:
            if bad[1] < 0:
                bad[1] = bad[2] + i
            bad[0] += 1
            continue
        stamps[row] = _stamp_ns(src, a)
        for j in range(layout[1]):
            bits[0, row, j] = _f8_bits(src, a + layout[4] + 8 * j)
        row += 1
    return row, -1


class BulkDecoder:
    """Decodes the messages of one channel, batch after batch, into preallocated columns.

    Parameters
    ----------
    msg_type
        One of :data:`MSG_TYPES`.
    capacity
        Messages expected (a hint: the arrays grow past it, and are cut to the count).

    Attributes
    ----------
    n_messages
        Messages given so far (decoded or not).
    n_bad
        Messages that did not decode (as :func:`decode` would reject each alone); skipped.
    first_bad
        Index and bytes of the first of them, or None.
    names
        JointState: the names of the first message that decodes (a tuple of str), else ().
    """

    def __init__(self, msg_type: str, capacity: int = 0) -> None:
        _fields(msg_type)
        self.msg_type = msg_type
        self.n_messages = self.n_bad = self.rows = 0
        self.first_bad: tuple[int, bytes] | None = None
        self.names: tuple[str, ...] = ()
        self.reference = np.full(4, -1, dtype=np.int64)
        if msg_type == JOINT_STATE:
            groups, self.runs = 1, np.zeros((0, 4), dtype=np.int64)
            self.width = -1  # known from the first message that decodes
        else:
            spec, runs = _BULK[msg_type]
            groups, self.runs = len(spec), np.array(runs, dtype=np.int64)
            self.width = max(len(columns) for _, columns in spec)
        self.capacity = max(int(capacity), 0)
        self.stamps = np.empty(self.capacity, dtype=np.int64)
        self.bits = np.zeros((groups, self.capacity, max(self.width, 0)), dtype=np.uint64)

    def _grow(self, need: int, guess: int) -> None:
        """Room for ``need`` rows (``guess`` if larger); the decoded rows are kept."""
        if need <= self.capacity:
            return
        capacity = max(need, guess, 2 * self.capacity)
        stamps = np.empty(capacity, dtype=np.int64)
        stamps[: self.rows] = self.stamps[: self.rows]
        bits = np.zeros((self.bits.shape[0], capacity, max(self.width, 0)), dtype=np.uint64)
        bits[:, : self.rows] = self.bits[:, : self.rows]
        self.stamps, self.bits, self.capacity = stamps, bits, capacity

    def add(self, src: np.ndarray, starts: np.ndarray, sizes: np.ndarray, guess: int = 0) -> None:
        """Decode the messages ``src[starts[i] : starts[i] + sizes[i]]`` (in order; ``src`` a
        1-D uint8 array, ``starts`` and ``sizes`` int64 arrays that stay inside it).

        ``guess``: the messages the channel is now expected to hold in all, for the arrays'
        size when they must grow.
        """
        n = int(starts.size)
        self._grow(self.rows + n, guess)
        bad = np.array([0, -1, 0], dtype=np.int64)
        if self.msg_type != JOINT_STATE:
            values = self.bits.view(np.float64)
            self.rows = int(
                _decode_fixed(
                    src, starts, sizes, self.runs, self.stamps, self.bits, values, self.rows, bad
                )
            )
        lo = 0
        while self.msg_type == JOINT_STATE and lo < n:
            bad[2] = lo
            row, first = _decode_joint(
                src, starts[lo:], sizes[lo:], self.reference, self.stamps, self.bits, self.rows, bad
            )
            self.rows = int(row)
            if first < 0:
                break
            lo += int(first)  # the first message that decodes: the reference layout
            self._reference(src[starts[lo] : starts[lo] + sizes[lo]].tobytes())
        if bad[0]:
            self.n_bad += int(bad[0])
            if self.first_bad is None:
                i = int(bad[1])
                self.first_bad = (
                    self.n_messages + i,
                    src[starts[i] : starts[i] + sizes[i]].tobytes(),
                )
        self.n_messages += n

    def _reference(self, message: bytes) -> None:
        """Take a JointState message that decodes as the reference: its counts, its names, and
        the width of the positions."""
        layout = _walk(_fields(JOINT_STATE), _reader(message), len(message))
        counts = dict(layout.counts)
        self.reference[:] = [
            counts["name#len"],
            counts["position#len"],
            counts["velocity#len"],
            counts["effort#len"],
        ]
        self.names = tuple(decode(JOINT_STATE, [message])["name"][0])
        self.width = int(self.reference[1])
        self.bits = np.zeros((1, self.capacity, self.width), dtype=np.uint64)

    def error(self) -> str:
        """Why the first message that did not decode fails, as :func:`decode` says it (``""``
        when all decoded)."""
        if self.first_bad is None:
            return ""
        index, message = self.first_bad
        try:
            decode(self.msg_type, [message])
        except ValueError as exc:
            return str(exc).replace(" message 0: ", f" message {index}: ", 1)
        return f"{self.msg_type} message {index}: its counts differ from the first message's"

    def result(self) -> dict[str, np.ndarray]:
        """``"header.stamp_ns"`` (n,) int64 and the groups of :data:`BULK_GROUPS` (n, width)
        float64, for the n messages that decoded, in order."""
        n = self.rows
        values = self.bits.view(np.float64)
        out = {"header.stamp_ns": self.stamps[:n]}
        for g, name in enumerate(BULK_GROUPS[self.msg_type]):
            out[name] = values[g, :n]
        return out
