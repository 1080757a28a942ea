"""Writing ArduPilot DataFlash logs (``.bin``): the messages an ArduPilot vehicle logs.

Two parts:

* :func:`encode_dataflash`, a vectorised encoder of columnar batches (:class:`DfBatch`) in the
  layouts of :data:`LAYOUTS_4X` / :data:`LAYOUTS_3X` (format characters, column names, units
  and multipliers as ArduPilot 4.5 and 3.4 / 3.6 write them: checked against real logs of those
  versions, see :mod:`replay.formats.dataflash_bulk` for the characters). The log starts with
  FMT for every type, the UNIT and MULT tables and FMTU per type, as 4.x writes them; then all
  rows merged in ``TimeUS`` order (stable: equal times by batch priority, then batch order).
* :class:`AutopilotLog`, what an ArduPilot vehicle knows of a flight (SI units, vehicle clock),
  and :func:`write_dataflash`, which turns it into the messages below. The telemetry writer
  (:func:`replay.formats.tlog.write_tlog_ardupilot`) streams the same object.

==========  ==================================================================================
message     content (4.x layout; 3.x: no ``I`` / ``C`` instance columns)
==========  ==================================================================================
PARM        every parameter of :attr:`AutopilotLog.params` at TimeUS 0 (4.x: ``Default`` = value)
MSG         :attr:`AutopilotLog.texts` (firmware line first, then the EKF's messages)
IMU         GyrX.. rad/s, AccX.. m/s^2 (float32): the point samples of ``imu``; GHz/AHz the rate
GPS, GPA    Status, GMS/GWk (GPS time of validity), Lat/Lng degE7, Alt cm MSL, Spd, GCrs, VZ;
            HAcc/VAcc/SAcc in cm; TimeUS the time the fix is logged (validity + GPS_DELAY_MS)
BARO        Alt m (relative to the ground at arming), Press Pa, Temp cdegC, CRt m/s
MAG         MagX.. mGauss after the offsets, OfsX.. = COMPASS_OFS_* (omitted without ``mag``)
SIM, SIM2   truth: Roll/Pitch/Yaw cdeg, Alt m MSL, Lat/Lng degE7, quaternion; SIM2 NED
            position from the EKF origin and velocity (4.x only: SIM2 came with 4.0)
XKF1, XKF4  the estimate (Roll/Pitch/Yaw cdeg, VN/VE/VD, PN/PE/PD from the EKF origin); XKF4
            innovation ratios and solution status. 3.x: EKF1 / EKF4 instead
ORGN        the EKF origin, once, when it is set
POS         the estimate's Lat/Lng and MSL altitude (4.x only, from the origin on)
==========  ==================================================================================

No Python object per row: each batch becomes one numpy structured array; the merge is one
lexsort and one scatter of bytes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay import earth
from replay.flightlog import FIX_3D, BaroStream, GnssStream, ImuStream, MagStream, NavStream
from replay.formats.atomic import atomic_output
from replay.formats.common import interleave_rows
from replay.rotation import euler_from_quat

__all__ = [
    "LAYOUTS_3X",
    "LAYOUTS_4X",
    "AutopilotLog",
    "DfBatch",
    "DfLayout",
    "encode_dataflash",
    "gps_week_ms",
    "write_dataflash",
]

FloatArray = NDArray[np.float64]
HEAD = (0xA3, 0x95)
FMT_ID = 128
LayoutName = Literal["4.x", "3.x"]

#: format char -> wire dtype (as replay.formats.dataflash_bulk reads them)
_WIRE = MappingProxyType(
    {
        "b": "i1",
        "B": "u1",
        "M": "u1",
        "h": "<i2",
        "H": "<u2",
        "i": "<i4",
        "I": "<u4",
        "q": "<i8",
        "Q": "<u8",
        "f": "<f4",
        "d": "<f8",
        "n": "S4",
        "N": "S16",
        "Z": "S64",
        "c": "<i2",
        "C": "<u2",
        "e": "<i4",
        "E": "<u4",
        "L": "<i4",
    }
)
#: scaled chars: value in the log's unit -> raw integer = round(value * scale)
_SCALE = MappingProxyType({"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7})

#: UNIT table (id -> label), as ArduPilot 4.5 writes it (the subset our layouts use)
UNITS = MappingProxyType(
    {
        "-": "",
        "#": "instance",
        "s": "s",
        "m": "m",
        "n": "m/s",
        "o": "m/s/s",
        "E": "rad/s",
        "d": "deg",
        "h": "degheading",
        "k": "deg/s",
        "D": "deglatitude",
        "U": "deglongitude",
        "G": "Gauss",
        "P": "Pa",
        "O": "degC",
        "S": "satellites",
        "z": "Hz",
        "r": "rad",
    }
)
#: MULT table (id -> multiplier), as ArduPilot 4.5 writes it
MULTS = MappingProxyType(
    {
        "-": 0.0,
        "?": 1.0,
        "0": 1.0,
        "1": 10.0,
        "2": 100.0,
        "A": 1e-1,
        "B": 1e-2,
        "C": 1e-3,
        "D": 1e-4,
        "E": 1e-5,
        "F": 1e-6,
        "G": 1e-7,
    }
)


@dataclass(frozen=True)
class DfLayout:
    """One DataFlash message type: id, format characters, columns, FMTU unit and mult ids."""

    name: str
    type_id: int
    format: str
    columns: tuple[str, ...]
    units: str
    mults: str

    def __post_init__(self) -> None:
        n = len(self.format)
        if not (len(self.columns) == len(self.units) == len(self.mults) == n):
            raise ValueError(f"{self.name}: format, columns, units and mults differ in length")
        if any(c not in _WIRE for c in self.format):
            raise ValueError(f"{self.name}: unsupported format characters in {self.format!r}")

    @property
    def dtype(self) -> np.dtype:
        """Packed wire dtype of a whole message, the 3-byte header included."""
        head = [("_h1", "u1"), ("_h2", "u1"), ("_id", "u1")]
        return np.dtype(
            head + [(c, _WIRE[f]) for c, f in zip(self.columns, self.format, strict=True)]
        )

    @property
    def length(self) -> int:
        """Total message length in bytes (FMT's ``Length``)."""
        return self.dtype.itemsize


def _layouts(rows: Sequence[tuple[str, int, str, str, str, str]]) -> Mapping[str, DfLayout]:
    return MappingProxyType(
        {
            name: DfLayout(name, type_id, fmt, tuple(cols.split(",")), units, mults)
            for name, type_id, fmt, cols, units, mults in rows
        }
    )


_COMMON = (
    ("FMT", FMT_ID, "BBnNZ", "Type,Length,Name,Format,Columns", "-b---", "-----"),
    ("UNIT", 177, "QbZ", "TimeUS,Id,Label", "s--", "F--"),
    ("FMTU", 178, "QBNN", "TimeUS,FmtType,UnitIds,MultIds", "s---", "F---"),
    ("MULT", 179, "Qbd", "TimeUS,Id,Mult", "s--", "F--"),
    ("MSG", 59, "QZ", "TimeUS,Message", "s-", "F-"),
    ("ORGN", 71, "QBLLe", "TimeUS,Type,Lat,Lng,Alt", "s#DUm", "F-GGB"),
)
#: ArduPilot 4.5 layouts (the ones sitl_copter_loiter.BIN carries)
LAYOUTS_4X = _layouts(
    (
        *_COMMON,
        ("PARM", 32, "QNff", "TimeUS,Name,Value,Default", "s---", "F---"),
        (
            "IMU",
            163,
            "QBffffffIIfBBHH",
            "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
            "s#EEEooo--O--zz",
            "F-000000-----00",
        ),
        (
            "GPS",
            90,
            "QBBIHBcLLeffffB",
            "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
            "s#-s-S-DUmnhnh-",
            "F--C-0BGGB000--",
        ),
        (
            "GPA",
            91,
            "QBCCCCfBIHfHH",
            "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta,Und,RTCMFU,RTCMFD",
            "s#-mmnd-ssm--",
            "F-BBBB0-CC0--",
        ),
        (
            "BARO",
            64,
            "QBffcfIffB",
            "TimeUS,I,Alt,Press,Temp,CRt,SMS,Offset,GndTemp,Health",
            "s#mPOnsmO-",
            "F-00B0C?0-",
        ),
        (
            "MAG",
            109,
            "QBhhhhhhhhhBI",
            "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S",
            "s#GGGGGGGGG-s",
            "F-CCCCCCCCC-F",
        ),
        (
            "SIM",
            75,
            "QccCfLLffff",
            "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4",
            "sddhmDU----",
            "FBBB0GG0000",
        ),
        (
            "SIM2",
            252,
            "Qdddfffff",
            "TimeUS,PN,PE,PD,VN,VE,VD,As,ASpdU",
            "smmmnnnnn",
            "F00000000",
        ),
        (
            "XKF1",
            44,
            "QBccCfffffffccce",
            "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH",
            "s#ddhnnnnmmmkkkm",
            "F-BBB0000000BBBB",
        ),
        (
            "XKF4",
            47,
            "QBcccccfffHBIHb",
            "TimeUS,C,SV,SP,SH,SM,SVT,errRP,OFN,OFE,FS,TS,SS,GPS,PI",
            "s#------mm-----",
            "F-------??-----",
        ),
        ("POS", 72, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt", "sDUmmm", "FGG000"),
    )
)
#: ArduPilot 3.4 / 3.6 layouts: no instance columns, PARM without Default, EKF1 / EKF4 (the
#: legacy EKF), no SIM2 and no POS
LAYOUTS_3X = _layouts(
    (
        *_COMMON,
        ("PARM", 129, "QNf", "TimeUS,Name,Value", "s--", "F--"),
        (
            "IMU",
            133,
            "QffffffIIfBBHH",
            "TimeUS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
            "sEEEooo--O--zz",
            "F000000-----00",
        ),
        (
            "GPS",
            130,
            "QBIHBcLLefffB",
            "TimeUS,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,U",
            "s-s-S-DUmnhn-",
            "F-C-0BGGB000-",
        ),
        ("GPA", 195, "QCCCCBIH", "TimeUS,VDop,HAcc,VAcc,SAcc,VV,SMS,Delta", "s-mmn-ss", "FBBBB-CC"),
        (
            "BARO",
            139,
            "QffcfIff",
            "TimeUS,Alt,Press,Temp,CRt,SMS,Offset,GndTemp",
            "smPOnsmO",
            "F00B0C?0",
        ),
        (
            "MAG",
            168,
            "QhhhhhhhhhBI",
            "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ,Health,S",
            "sGGGGGGGGG-s",
            "FCCCCCCCCC-F",
        ),
        (
            "SIM",
            142,
            "QccCfLLffff",
            "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4",
            "sddhmDU----",
            "FBBB0GG0000",
        ),
        (
            "EKF1",
            152,
            "QccCfffffffccc",
            "TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ",
            "sddhnnnnmmmkkk",
            "FBBB0000000BBB",
        ),
        (
            "EKF4",
            155,
            "QcccccccbbHBHH",
            "TimeUS,SV,SP,SH,SMX,SMY,SMZ,SVT,OFN,OFE,FS,TS,SS,GPS",
            "s-------------",
            "F-------------",
        ),
    )
)


@dataclass(frozen=True, eq=False)
class DfBatch:
    """Columnar rows of one DataFlash message type.

    Attributes
    ----------
    name : str
        Message name of the layout table (``"IMU"``, ``"GPS"`` ...).
    fields : Mapping[str, ArrayLike]
        Column -> values in the log's units (as the reader decodes them: degrees, metres, cdeg
        columns in degrees, Lat/Lng in degrees): scaled characters (``c C e E L``) are rounded
        to their integers here. ``TimeUS`` (µs) is required; scalars broadcast; missing
        columns are zero; strings are bytes or str.
    priority : int
        Tie-break among rows with equal TimeUS: lower first.
    """

    name: str
    fields: Mapping[str, ArrayLike]
    priority: int = 0


def _rows(batch: DfBatch, layout: DfLayout) -> np.ndarray:
    """The batch as a structured array of whole messages (header included)."""
    unknown = sorted(set(batch.fields) - set(layout.columns))
    if unknown:
        raise ValueError(f"{layout.name} has no column(s) {unknown}; columns are {layout.columns}")
    if "TimeUS" not in batch.fields:
        raise ValueError(f"{layout.name}: TimeUS is required")
    n = max(np.shape(v)[0] if np.ndim(v) else 1 for v in batch.fields.values())
    out = np.zeros(n, dtype=layout.dtype)
    out["_h1"], out["_h2"], out["_id"] = HEAD[0], HEAD[1], layout.type_id
    for col, char in zip(layout.columns, layout.format, strict=True):
        if col not in batch.fields:
            continue
        value = batch.fields[col]
        if char in "nNZ":
            arr = np.asarray(value)
            if arr.dtype.kind == "U":
                arr = np.char.encode(arr, "ascii")
            width = out.dtype[col].itemsize
            if arr.size and int(np.char.str_len(arr).max()) > width:
                raise ValueError(f"{layout.name}.{col}: string longer than {width} bytes")
            out[col] = np.broadcast_to(arr.astype(f"S{width}"), (n,))
            continue
        arr = np.asarray(value, dtype=np.float64 if char in _SCALE else None)
        if char in _SCALE:
            arr = np.round(arr * _SCALE[char])
        wire = out.dtype[col]
        if wire.kind in "iu":
            arr = np.asarray(np.round(arr) if np.asarray(arr).dtype.kind == "f" else arr)
            info = np.iinfo(wire)
            if arr.size and (np.min(arr) < info.min or np.max(arr) > info.max):
                raise ValueError(f"{layout.name}.{col}: values outside {wire} ({char!r})")
        out[col] = np.broadcast_to(arr, (n,))
    return out


def _header(layouts: Mapping[str, DfLayout]) -> list[np.ndarray]:
    """FMT of every type (FMT's own first), then the UNIT, MULT and FMTU rows at TimeUS 0."""
    fmt = layouts["FMT"]
    items = [fmt, *(lay for name, lay in layouts.items() if name != "FMT")]
    rows = np.zeros(len(items), dtype=fmt.dtype)
    rows["_h1"], rows["_h2"], rows["_id"] = HEAD[0], HEAD[1], FMT_ID
    rows["Type"] = [lay.type_id for lay in items]
    rows["Length"] = [lay.length for lay in items]
    rows["Name"] = [lay.name.encode() for lay in items]
    rows["Format"] = [lay.format.encode() for lay in items]
    rows["Columns"] = [",".join(lay.columns).encode() for lay in items]
    typed = items[1:]
    tables = (
        DfBatch(
            "UNIT", {"TimeUS": 0, "Id": [ord(k) for k in UNITS], "Label": list(UNITS.values())}
        ),
        DfBatch("MULT", {"TimeUS": 0, "Id": [ord(k) for k in MULTS], "Mult": list(MULTS.values())}),
        DfBatch(
            "FMTU",
            {
                "TimeUS": 0,
                "FmtType": [lay.type_id for lay in typed],
                "UnitIds": [lay.units for lay in typed],
                "MultIds": [lay.mults for lay in typed],
            },
        ),
    )
    return [rows, *(_rows(b, layouts[b.name]) for b in tables)]


def encode_dataflash(
    batches: Sequence[DfBatch], layouts: Mapping[str, DfLayout] = LAYOUTS_4X
) -> bytes:
    """DataFlash log bytes: the header (FMT, UNIT, MULT, FMTU), then every row by TimeUS.

    Parameters
    ----------
    batches : sequence of DfBatch
        Rows to write; several batches may carry the same message.
    layouts : mapping of DfLayout
        :data:`LAYOUTS_4X` or :data:`LAYOUTS_3X` (or your own; FMT, UNIT, MULT and FMTU needed).

    Returns
    -------
    bytes
    """
    head = _header(layouts)
    parts: list[np.ndarray] = []
    times, prio = [], []
    for batch in batches:
        layout = layouts.get(batch.name)
        if layout is None:
            raise ValueError(f"no layout {batch.name!r} (layouts: {', '.join(layouts)})")
        rows = _rows(batch, layout)
        if not rows.size:
            continue
        parts.append(rows.view(np.uint8).reshape(rows.size, -1))
        times.append(rows["TimeUS"].astype(np.int64))
        prio.append(np.full(rows.size, batch.priority, np.int64))
    head_bytes = b"".join(h.tobytes() for h in head)
    if not parts:
        return head_bytes
    return head_bytes + interleave_rows(parts, np.concatenate(times), np.concatenate(prio))


def gps_week_ms(t_s: FloatArray, epoch_base_us: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """GPS week and time of week (ms) of vehicle times ``t_s`` (s) whose 0 is Unix
    ``epoch_base_us`` (µs), with the 18 s of leap seconds since 1980."""
    gps_ms = (
        epoch_base_us // 1000
        + np.round(np.asarray(t_s) * 1e3).astype(np.int64)
        - (_GPS_EPOCH_UNIX_S - _GPS_LEAP_S) * 1000
    )
    week_ms = 7 * 86400 * 1000
    return gps_ms // week_ms, gps_ms % week_ms


_GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06
_GPS_LEAP_S = 18
#: record time of vehicle time 0 in insreplay's logs: 2026-01-01T00:00:00Z, µs since the Unix epoch
EPOCH_BASE_US = 1_767_225_600_000_000


@dataclass(frozen=True)
class AutopilotLog:
    """What an ArduPilot vehicle knows of one flight, in SI units on its clock (s since boot).

    Built by :func:`synth.ardupilot.autopilot_view`; written by :func:`write_dataflash` and
    :func:`replay.formats.tlog.write_tlog_ardupilot`.

    Attributes
    ----------
    params : Mapping[str, float]
        Parameters as ArduPilot stores them (COMPASS_DEC rad, GPS_DELAY_MS ms, AHRS_TRIM_X rad).
    imu : ImuStream
        Point samples as ArduPilot logs them (after its low-pass filter), rad/s and m/s^2, FRD.
    gnss : GnssStream
        Fixes, ``t`` = the time they are logged (validity + GPS_DELAY_MS), heights MSL.
    gnss_validity_s : (n,) float64
        Time of validity of each fix, s (GPS week / ms are computed from it).
    baro : BaroStream
        ``pressure_pa`` and ``altitude_m`` relative to the ground at arming.
    baro_temperature_c : (n,) float64
        Baro temperature, degC.
    truth : NavStream
        The simulator's truth (SIM), heights MSL.
    estimate : NavStream
        The autopilot's estimate (XKF1 / POS), heights MSL; its roll and pitch have the AHRS trim
        taken out; NaN position before the origin is set.
    estimate_ned_m : (n, 3) float64
        The estimate's position from the EKF origin, m (0 before the origin is set).
    origin : (4,) float64
        Time (s) the EKF origin was set, its latitude and longitude (rad) and MSL height (m).
    aligned_s : float
        Time of the EKF's tilt alignment, s: the estimate is unaligned before it.
    texts : tuple of (float, str)
        Text messages (MSG / STATUSTEXT) with their times.
    mag : MagStream or None
        The field after ArduPilot's offset correction, tesla, FRD.
    mag_offsets_t : (3,) float64
        The offsets ArduPilot adds (COMPASS_OFS_*), tesla.
    undulation_m : float
        Geoid undulation (ellipsoid minus MSL), m.
    mav_type : int
        MAVLink MAV_TYPE of the vehicle (2 quadrotor, 1 fixed wing).
    """

    params: Mapping[str, float]
    imu: ImuStream
    gnss: GnssStream
    gnss_validity_s: FloatArray
    baro: BaroStream
    baro_temperature_c: FloatArray
    truth: NavStream
    estimate: NavStream
    estimate_ned_m: FloatArray
    origin: FloatArray
    aligned_s: float
    texts: tuple[tuple[float, str], ...] = ()
    mag: MagStream | None = None
    mag_offsets_t: FloatArray = field(default_factory=lambda: np.zeros(3))
    undulation_m: float = 0.0
    mav_type: int = 2


def _us(t: ArrayLike) -> NDArray[np.int64]:
    return np.round(np.asarray(t, dtype=float) * 1e6).astype(np.int64)


def _yaw_deg(yaw_rad: FloatArray) -> FloatArray:
    """Heading in [0, 360) deg, rounded to the cdeg the log holds (360.00 wraps to 0)."""
    return np.round(np.degrees(yaw_rad) % 360.0, 2) % 360.0


def _instance(layouts: Mapping[str, DfLayout], name: str, key: str = "I") -> dict[str, int]:
    return {key: 0} if key in layouts[name].columns else {}


def _gnss_batches(ap: AutopilotLog, layouts: Mapping[str, DfLayout]) -> list[DfBatch]:
    g = ap.gnss
    ok = (g.fix >= FIX_3D) & np.isfinite(g.lat)
    week, tow = gps_week_ms(ap.gnss_validity_s, EPOCH_BASE_US)
    v = np.where(ok[:, None], np.nan_to_num(g.velocity_n), 0.0)
    course = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
    t_us = _us(g.t)
    gps = {
        "TimeUS": t_us,
        "Status": np.where(ok, FIX_3D, 1),
        "GMS": tow,
        "GWk": week,
        "NSats": np.where(ok, 12, 0),
        "HDop": np.where(ok, 0.8, 99.99),
        "Lat": np.where(ok, np.degrees(np.nan_to_num(g.lat)), 0.0),
        "Lng": np.where(ok, np.degrees(np.nan_to_num(g.lon)), 0.0),
        "Alt": np.where(ok, np.nan_to_num(g.height_m), 0.0),
        "Spd": np.hypot(v[:, 0], v[:, 1]),
        "GCrs": course,
        "VZ": v[:, 2],
        "U": 1,
    } | _instance(layouts, "GPS")
    delta_ms = np.diff(np.round(ap.gnss_validity_s * 1e3), prepend=np.nan)
    gpa = {
        "TimeUS": t_us,
        "VDop": np.where(ok, 1.2, 99.99),
        "HAcc": np.where(ok, np.nan_to_num(g.h_acc_m), 0.0),
        "VAcc": np.where(ok, np.nan_to_num(g.v_acc_m), 0.0),
        "SAcc": np.where(ok, np.nan_to_num(g.speed_acc_mps), 0.0),
        "VV": 1,
        "SMS": t_us // 1000,
        "Delta": np.nan_to_num(delta_ms, nan=0.0),
    } | _instance(layouts, "GPA")
    if "Und" in layouts["GPA"].columns:
        gpa["Und"] = ap.undulation_m
    return [DfBatch("GPS", gps, priority=2), DfBatch("GPA", gpa, priority=3)]


def _estimate_batches(ap: AutopilotLog, layouts: Mapping[str, DfLayout]) -> list[DfBatch]:
    e = ap.estimate
    roll, pitch, yaw = euler_from_quat(e.quat_nb)
    t_us = _us(e.t)
    name = "XKF1" if "XKF1" in layouts else "EKF1"
    vd = e.velocity_n[:, 2]
    kf1 = {
        "TimeUS": t_us,
        "Roll": np.degrees(roll),
        "Pitch": np.degrees(pitch),
        "Yaw": _yaw_deg(yaw),
        "VN": e.velocity_n[:, 0],
        "VE": e.velocity_n[:, 1],
        "VD": vd,
        "dPD": vd,
        "PN": ap.estimate_ned_m[:, 0],
        "PE": ap.estimate_ned_m[:, 1],
        "PD": ap.estimate_ned_m[:, 2],
        # GX..: the EKF's gyro bias estimate (0 here), cdeg/s
        "GX": 0.0,
        "GY": 0.0,
        "GZ": 0.0,
    } | _instance(layouts, name, "C")
    if "OH" in layouts[name].columns:
        kf1["OH"] = np.where(np.isfinite(e.height_m), np.nan_to_num(e.height_m), 0.0)
    aligned = e.t >= ap.aligned_s
    status = np.where(aligned, 0x33F, 0x080)  # attitude .. pred_horiz_pos_abs | const_pos_mode
    ratio = np.where(aligned, 0.1, 0.0)
    name4 = "XKF4" if "XKF4" in layouts else "EKF4"
    kf4 = {"TimeUS": t_us, "SV": ratio, "SP": ratio, "SH": ratio, "SVT": 0.0, "SS": status}
    kf4 |= (
        {"SM": ratio, "errRP": 0.01}
        if name4 == "XKF4"
        else {"SMX": ratio, "SMY": ratio, "SMZ": ratio}
    )
    kf4 |= _instance(layouts, name4, "C")
    out = [DfBatch(name, kf1, priority=6), DfBatch(name4, kf4, priority=7)]
    if "POS" in layouts:
        has = np.isfinite(e.lat)
        h_home = float(ap.origin[3])
        out.append(
            DfBatch(
                "POS",
                {
                    "TimeUS": t_us[has],
                    "Lat": np.degrees(e.lat[has]),
                    "Lng": np.degrees(e.lon[has]),
                    "Alt": e.height_m[has],
                    "RelHomeAlt": e.height_m[has] - h_home,
                    "RelOriginAlt": e.height_m[has] - h_home,
                },
                priority=8,
            )
        )
    return out


def autopilot_batches(ap: AutopilotLog, layout: LayoutName = "4.x") -> list[DfBatch]:
    """The rows of every message of ``ap`` (module docstring), in the given layout."""
    layouts = LAYOUTS_4X if layout == "4.x" else LAYOUTS_3X
    names = sorted(ap.params)
    parm: dict[str, ArrayLike] = {
        "TimeUS": np.zeros(len(names), np.int64),
        "Name": names,
        "Value": [ap.params[k] for k in names],
    }
    if "Default" in layouts["PARM"].columns:
        parm["Default"] = parm["Value"]
    text_t = np.array([t for t, _ in ap.texts], float)
    batches = [
        DfBatch("PARM", parm, priority=-2),
        DfBatch("MSG", {"TimeUS": _us(text_t), "Message": [s for _, s in ap.texts]}, priority=-1),
    ]
    imu = ap.imu
    rate = (imu.t.size - 1) / (imu.t[-1] - imu.t[0]) if imu.t.size > 1 else 0.0
    batches.append(
        DfBatch(
            "IMU",
            {
                "TimeUS": _us(imu.t),
                "GyrX": imu.gyro_b[:, 0],
                "GyrY": imu.gyro_b[:, 1],
                "GyrZ": imu.gyro_b[:, 2],
                "AccX": imu.accel_b[:, 0],
                "AccY": imu.accel_b[:, 1],
                "AccZ": imu.accel_b[:, 2],
                "T": 45.0,
                "GH": 1,
                "AH": 1,
                "GHz": round(rate),
                "AHz": round(rate),
            }
            | _instance(layouts, "IMU"),
            priority=0,
        )
    )
    batches.extend(_gnss_batches(ap, layouts))
    b = ap.baro
    alt = b.altitude_m
    climb = np.gradient(alt, b.t) if b.t.size > 1 else np.zeros_like(alt)
    batches.append(
        DfBatch(
            "BARO",
            {
                "TimeUS": _us(b.t),
                "Alt": alt,
                "Press": b.pressure_pa,
                "Temp": ap.baro_temperature_c,
                "CRt": climb,
                "SMS": _us(b.t) // 1000,
                "Offset": 0.0,
                "GndTemp": ap.baro_temperature_c[0] if b.t.size else 0.0,
            }
            | ({"I": 0, "Health": 1} if "I" in layouts["BARO"].columns else {}),
            priority=1,
        )
    )
    if ap.mag is not None:
        mg = np.round(ap.mag.field_b / 1e-7)  # tesla -> milligauss (int16 on the wire)
        ofs = np.round(np.asarray(ap.mag_offsets_t) / 1e-7)
        names_m = (
            ("MOX", "MOY", "MOZ")
            if "MOX" in layouts["MAG"].columns
            else ("MOfsX", "MOfsY", "MOfsZ")
        )
        fields = {
            "TimeUS": _us(ap.mag.t),
            "MagX": mg[:, 0],
            "MagY": mg[:, 1],
            "MagZ": mg[:, 2],
            "OfsX": ofs[0],
            "OfsY": ofs[1],
            "OfsZ": ofs[2],
            names_m[0]: 0,
            names_m[1]: 0,
            names_m[2]: 0,
            "Health": 1,
            "S": _us(ap.mag.t),
        } | _instance(layouts, "MAG")
        batches.append(DfBatch("MAG", fields, priority=4))
    tr = ap.truth
    roll, pitch, yaw = euler_from_quat(tr.quat_nb)
    batches.append(
        DfBatch(
            "SIM",
            {
                "TimeUS": _us(tr.t),
                "Roll": np.degrees(roll),
                "Pitch": np.degrees(pitch),
                "Yaw": _yaw_deg(yaw),
                "Alt": tr.height_m,
                "Lat": np.degrees(tr.lat),
                "Lng": np.degrees(tr.lon),
                "Q1": tr.quat_nb[:, 0],
                "Q2": tr.quat_nb[:, 1],
                "Q3": tr.quat_nb[:, 2],
                "Q4": tr.quat_nb[:, 3],
            },
            priority=5,
        )
    )
    if "SIM2" in layouts:
        origin = (float(ap.origin[1]), float(ap.origin[2]), float(ap.origin[3]))
        pos = earth.geodetic_to_ned(tr.lat, tr.lon, tr.height_m, origin)  # MSL both: same datum
        batches.append(
            DfBatch(
                "SIM2",
                {
                    "TimeUS": _us(tr.t),
                    "PN": pos[:, 0],
                    "PE": pos[:, 1],
                    "PD": pos[:, 2],
                    "VN": tr.velocity_n[:, 0],
                    "VE": tr.velocity_n[:, 1],
                    "VD": tr.velocity_n[:, 2],
                },
                priority=5,
            )
        )
    batches.extend(_estimate_batches(ap, layouts))
    batches.append(
        DfBatch(
            "ORGN",
            {
                "TimeUS": _us([ap.origin[0]]),
                "Type": 0,
                "Lat": [np.degrees(ap.origin[1])],
                "Lng": [np.degrees(ap.origin[2])],
                "Alt": [ap.origin[3]],
            },
            priority=-1,
        )
    )
    return batches


def write_dataflash(
    path: str | os.PathLike[str], ap: AutopilotLog, layout: LayoutName = "4.x"
) -> int:
    """Write ``ap`` as an ArduPilot DataFlash log (temporary file, then rename).

    Parameters
    ----------
    path : path-like
    ap : AutopilotLog
    layout : {"4.x", "3.x"}
        ArduPilot 4.5's layouts, or 3.4 / 3.6's (EKF1 / EKF4 instead of XKF1 / XKF4, no POS,
        no SIM2, no instance columns).

    Returns
    -------
    int
        Number of messages written, header included.
    """
    if layout not in ("4.x", "3.x"):
        raise ValueError(f"layout must be '4.x' or '3.x', got {layout!r}")
    layouts = LAYOUTS_4X if layout == "4.x" else LAYOUTS_3X
    batches = autopilot_batches(ap, layout)
    data = encode_dataflash(batches, layouts)
    with atomic_output(path) as f:
        f.write(data)
    n_header = len(layouts) + len(UNITS) + len(MULTS) + len(layouts) - 1
    return n_header + sum(
        max(np.shape(v)[0] if np.ndim(v) else 1 for v in b.fields.values()) for b in batches
    )
