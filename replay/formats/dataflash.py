"""ArduPilot DataFlash logs (``.bin``), ArduPilot 3.1 through 4.x: streams of a FlightLog.

Layouts come from the log's own FMT messages (:mod:`replay.formats.dataflash_bulk`); this module
only knows which message and column carries what:

==============  ==============================================================================
stream          messages (instance / core chosen by :class:`ReadOptions`)
==============  ==============================================================================
imu             IMU (4.x: field ``I``; 3.x: IMU, IMU2, IMU3); GyrX.. rad/s, AccX.. m/s^2, FRD
baro            BARO (``I`` / BAR2, BAR3): Press Pa, Alt m relative to the ground at arming;
                3.1 logs without BARO: CTUN.BarAlt
gnss            GPS (``I`` / GPS2) + GPA accuracies; Lat/Lng, Alt m MSL; velocity from
                Spd, GCrs and VZ (down); 3.1: the time is ``T`` (ms since boot), ``TimeMS``
                being the GPS time of week
mag             MAG (``I`` / MAG2): MagX.. milligauss -> tesla
reference       the estimate the autopilot flew on (AHRS_EKF_TYPE): XKF1 (core ``C``; 3.x
                XKF1/XKF6), NKF1 (NKF1/NKF6), legacy EKF1: attitude and NED velocity, position
                from POS; ATT + POS for DCM (type 0), without an EKF, or with type 10 (SITL:
                that is the truth). When its heights sit over 10 m from the GNSS MSL heights
                (a home-relative altitude), ``metadata["reference_height_note"]`` says by how
                much
truth           SIM (attitude, position, MSL altitude) + SIM2 velocity (SITL)
==============  ==============================================================================

Time is ``TimeUS`` (µs since boot) or, in old logs, ``TimeMS`` (ms since boot). The receiver latency
is reported when the parameters state it (GPS_DELAY_MS > 0, else EK3_GPS_DELAY / EK2_GPS_DELAY).

A message type whose FMT is garbled (corrupted bytes in its names: the scan drops it, or it lacks
a column read here, or its FMTU marks another instance column) is left out as if absent, its
messages counted in ``metadata["skipped"]["file"]`` under ``"<name> messages of a garbled FMT
(<why>)"``; the streams it would give are absent, except the IMU, which nothing stands in for:
then the read fails with a :class:`LogFormatError` naming the file and the message.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.flightlog import (
    FIX_3D,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    MagStream,
    NavStream,
)
from replay.formats import reference
from replay.formats.common import (
    LogFormatError,
    ReadOptions,
    Skipped,
    clean_columns,
    flight_date_from_gps_week,
    gnss_latency_from_params,
    metadata_base,
    nav_from_sources,
    nav_params,
    satellite_summary,
)
from replay.formats.dataflash_bulk import DataflashScan, scan_dataflash
from replay.formats.reference import Validity
from replay.rotation import quat_from_euler

FloatArray = NDArray[np.float64]
_MGAUSS_T = 1e-7
_NAMES = (
    "IMU",
    "IMU2",
    "IMU3",
    "BARO",
    "BAR2",
    "BAR3",
    "CTUN",
    "GPS",
    "GPS2",
    "GPA",
    "GPA2",
    "MAG",
    "MAG2",
    "MAG3",
    "XKF1",
    "XKF4",
    "XKF6",
    "XKF9",
    "NKF1",
    "NKF4",
    "NKF6",
    "NKF9",
    "EKF1",
    "EKF4",
    "ATT",
    "POS",
    "AHR2",
    "SIM",
    "SIM2",
    "ORGN",
    "PARM",
    "MSG",
    "VER",
)
_GYRO_ACCEL = ("GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ")
_BARO_COLS = ("Press", "Alt")
_GPS_COLS = ("Status", "Lat", "Lng", "Alt", "Spd", "GCrs", "VZ")
_GPA_COLS = ("HAcc", "VAcc", "SAcc")
_MAG_COLS = ("MagX", "MagY", "MagZ")
_EKF_COLS = ("Roll", "Pitch", "Yaw", "VN", "VE", "VD", "PN", "PE", "PD")
_TIME = "(time)"
#: the columns read from each message type (``_TIME``: TimeUS or TimeMS, for GPS also T); a
#: type whose FMT lacks one (its column names garbled) is left out, counted in the skipped
#: summary. Columns read only when present (VER.FWS, CTUN.BarAlt, SIM.Q1..Q4) are not listed.
_READ_COLUMNS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        **dict.fromkeys(("IMU", "IMU2", "IMU3"), (_TIME, *_GYRO_ACCEL)),
        **dict.fromkeys(("BARO", "BAR2", "BAR3"), (_TIME, *_BARO_COLS)),
        "CTUN": (_TIME,),
        **dict.fromkeys(("GPS", "GPS2"), (_TIME, *_GPS_COLS)),
        **dict.fromkeys(("GPA", "GPA2"), (_TIME, *_GPA_COLS)),
        **dict.fromkeys(("MAG", "MAG2", "MAG3"), (_TIME, *_MAG_COLS)),
        **dict.fromkeys(("XKF1", "XKF6", "NKF1", "NKF6", "EKF1"), (_TIME, *_EKF_COLS)),
        **dict.fromkeys(("XKF4", "XKF9", "NKF4", "NKF9", "EKF4"), (_TIME, "SS")),
        "ATT": (_TIME, "Roll", "Pitch", "Yaw"),
        "POS": (_TIME, "Lat", "Lng", "Alt"),
        "SIM": (_TIME, "Roll", "Pitch", "Yaw", "Lat", "Lng", "Alt"),
        "SIM2": (_TIME, "VN", "VE", "VD"),
        "ORGN": (_TIME, "Lat", "Lng", "Alt"),
        "PARM": ("Name", "Value"),
        "MSG": ("Message",),
    }
)
#: the instance column (FMTU ``#``) each base type is filtered on; an FMTU that marks another
#: column (a garbled name) would mix the instances, so such a type is left out too
_INSTANCE_COLUMN: Mapping[str, str] = MappingProxyType(
    {
        **dict.fromkeys(("IMU", "BARO", "GPS", "GPA", "MAG"), "I"),
        **dict.fromkeys(("XKF1", "XKF4", "XKF6", "XKF9", "NKF1", "NKF4", "NKF6", "NKF9"), "C"),
        "ORGN": "Type",
    }
)
_EKF_BY_TYPE = {3: "XKF1", 2: "NKF1", 1: "EKF1"}
_SECOND_CORE = {"XKF1": "XKF6", "NKF1": "NKF6"}
#: the solution-status message of each EKF output message (4.0: XKF6..XKF10 are core 1's)
_STATUS_OF = {"XKF1": "XKF4", "XKF6": "XKF9", "NKF1": "NKF4", "NKF6": "NKF9", "EKF1": "EKF4"}
#: the EKF's name in its text messages
_EKF_TEXT = {"XKF": "EKF3", "NKF": "EKF2", "EKF": "EKF"}
_VEHICLES = {
    "ArduCopter": "copter",
    "ArduPlane": "plane",
    "ArduRover": "rover",
    "ArduSub": "sub",
    "APM:Copter": "copter",
    "APM:Plane": "plane",
    "APMrover2": "rover",
    "Blimp": "blimp",
    "AntennaTracker": "tracker",
}


def _time_s(m: np.ndarray, name: str) -> FloatArray:
    """Time since boot, s: TimeUS, or TimeMS (GPS in 3.1 logs: ``T``)."""
    fields = m.dtype.names or ()
    if "TimeUS" in fields:
        return m["TimeUS"].astype(np.int64) / 1e6
    if name.startswith("GPS") and "T" in fields:
        return m["T"].astype(np.int64) / 1e3
    if "TimeMS" in fields:
        return m["TimeMS"].astype(np.int64) / 1e3
    raise KeyError(f"{name} has no time column")


def _unreadable(name: str, columns: tuple[str, ...], instance_column: str | None) -> str:
    """Why the messages ``name`` cannot be read with these decoded columns and FMTU instance
    column (e.g. ``"no column GyrX"``), or ``""`` when they can."""
    have = set(columns)
    times = ("TimeUS", "TimeMS", "T") if name.startswith("GPS") else ("TimeUS", "TimeMS")
    for col in _READ_COLUMNS.get(name, ()):
        if col == _TIME and not have.intersection(times):
            return "no time column"
        if col != _TIME and col not in have:
            return f"no column {col}"
    if name.startswith("GPS") and "TimeUS" not in have and "Week" in have and "T" not in have:
        return "no column T"  # 3.1: TimeMS is the GPS time of week, not the boot clock
    expected = _INSTANCE_COLUMN.get(name)
    if expected is not None and instance_column not in (None, expected):
        return f"instance column {instance_column!r}, not {expected!r}"
    return ""


def _readable(
    scan: DataflashScan, skipped: Skipped
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The messages with the columns this reader reads, and why each other type is left out.

    A message type whose FMT lacks a column read from it (corrupted bytes in its column names)
    is left out as if absent, its messages counted in ``skipped["file"]`` as
    ``"<name> messages of a garbled FMT (<why>)"``; so are the messages that the scan dropped
    with an FMT whose names are not identifiers (``DataflashScan.garbled_formats``).
    """
    msgs: dict[str, np.ndarray] = {}
    unusable: dict[str, str] = {}
    for name, n_dropped in scan.garbled_formats.items():
        if n_dropped:
            why = "names that are not identifiers"
            unusable.setdefault(name, why)
            skipped.add("file", f"{name} messages of a garbled FMT ({why})", n_dropped)
    for name, m in scan.messages.items():
        if not m.size:
            continue
        why = _unreadable(name, m.dtype.names[1:], scan.formats[name].instance_column)
        if why:
            unusable[name] = why
            skipped.add("file", f"{name} messages of a garbled FMT ({why})", m.size)
        else:
            msgs[name] = m
    return msgs, unusable


def _instance(
    msgs: Mapping[str, np.ndarray], base: str, k: int, key: str = "I"
) -> tuple[str, np.ndarray] | None:
    """Messages of instance k: the ``I`` field (4.x) or the numbered name (3.x: IMU2, BAR2)."""
    m = msgs.get(base)
    if m is not None and m.size and key in (m.dtype.names or ()):
        sel = m[m[key] == k]
        return (f"{base} {key}={k}", sel) if sel.size else None
    if k == 0:
        return (base, m) if m is not None and m.size else None
    numbered = {"BARO": "BAR", "GPA": "GPA", "MAG": "MAG", "IMU": "IMU", "GPS": "GPS"}[base]
    name = f"{numbered}{k + 1}"
    m = msgs.get(name)
    return (name, m) if m is not None and m.size else None


def _cols(m: np.ndarray, *names: str) -> FloatArray:
    return np.column_stack([m[n] for n in names]).astype(float)


def _params(msgs: Mapping[str, np.ndarray]) -> dict[str, float]:
    m = msgs.get("PARM")
    if m is None or not m.size:
        return {}
    return {
        raw.split(b"\0", 1)[0].decode("ascii", "replace"): float(v)
        for raw, v in zip(m["Name"], m["Value"], strict=True)
    }


def _firmware(msgs: Mapping[str, np.ndarray]) -> tuple[str, str]:
    """(vehicle, firmware) from VER.FWS or the MSG text lines."""
    texts = []
    ver = msgs.get("VER")
    if ver is not None and ver.size and "FWS" in (ver.dtype.names or ()):
        texts.append(ver["FWS"][0].split(b"\0", 1)[0].decode("ascii", "replace"))
    m = msgs.get("MSG")
    if m is not None and m.size:
        texts.extend(raw.split(b"\0", 1)[0].decode("ascii", "replace") for raw in m["Message"])
    for text in texts:
        for prefix, vehicle in _VEHICLES.items():
            if text.startswith(prefix):
                return vehicle, text.strip()
    return "", ""


def _imu(msgs, options: ReadOptions, skipped: Skipped, meta: dict, unusable: Mapping[str, str]):
    """The IMU stream of instance ``options.imu``, or None when the log has none.

    Raises
    ------
    LogFormatError
        The log has the instance's messages, but they cannot be read (a garbled FMT): nothing
        stands in for the IMU.
    """
    found = _instance(msgs, "IMU", options.imu)
    if found is None:
        for name in ("IMU",) if options.imu == 0 else ("IMU", f"IMU{options.imu + 1}"):
            if name in unusable:
                raise LogFormatError(
                    f"the {name} messages cannot be read: their FMT is garbled ({unusable[name]})"
                )
        return None
    label, m = found
    t, cols = clean_columns(
        "imu",
        _time_s(m, "IMU"),
        {"gyro_b": _cols(m, "GyrX", "GyrY", "GyrZ"), "accel_b": _cols(m, "AccX", "AccY", "AccZ")},
        skipped,
    )
    meta["selected"]["imu"] = label
    return ImuStream(t=t, sample_kind="point", **cols)


def _baro(msgs, options: ReadOptions, skipped: Skipped, meta: dict):
    found = _instance(msgs, "BARO", options.baro)
    if found is not None:
        label, m = found
        t, cols = clean_columns(
            "baro",
            _time_s(m, "BARO"),
            {"pressure_pa": m["Press"].astype(float), "altitude_m": m["Alt"].astype(float)},
            skipped,
            positive=("pressure_pa",),
        )
        meta["selected"]["baro"] = label
        return BaroStream(t=t, altitude_datum="arming", **cols)
    ctun = msgs.get("CTUN")
    if options.baro == 0 and ctun is not None and ctun.size and "BarAlt" in ctun.dtype.names:
        t, cols = clean_columns(
            "baro", _time_s(ctun, "CTUN"), {"altitude_m": ctun["BarAlt"].astype(float)}, skipped
        )
        meta["selected"]["baro"] = "CTUN.BarAlt (no BARO messages)"
        return BaroStream(t=t, altitude_m=cols["altitude_m"], altitude_datum="arming")
    return None


def _gnss(msgs, options: ReadOptions, skipped: Skipped, meta: dict, params: dict[str, float]):
    found = _instance(msgs, "GPS", options.gnss)
    if found is None:
        return None
    label, m = found
    fix = m["Status"].astype(np.int8)
    ok = fix >= FIX_3D
    nan = np.where(ok, 1.0, np.nan)
    course = np.radians(m["GCrs"].astype(float))
    speed = m["Spd"].astype(float)
    vel = (
        np.column_stack([speed * np.cos(course), speed * np.sin(course), m["VZ"].astype(float)])
        * nan[:, None]
    )
    n = m.size
    h_acc = v_acc = s_acc = np.full(n, np.nan)
    gpa = _instance(msgs, "GPA", options.gnss)
    t_gps = _time_s(m, "GPS")
    if gpa is not None and gpa[1].size:
        g = gpa[1]
        t_gpa = _time_s(g, "GPA")
        # GPA is logged with its GPS message: pair by the nearest stamp within 50 ms
        k = np.clip(np.searchsorted(t_gpa, t_gps), 1, max(t_gpa.size - 1, 1))
        k = np.where(
            np.abs(t_gpa[k - 1] - t_gps) < np.abs(t_gpa[np.minimum(k, t_gpa.size - 1)] - t_gps),
            k - 1,
            k,
        )
        k = np.minimum(k, t_gpa.size - 1)
        near = np.abs(t_gpa[k] - t_gps) < 0.05

        def pick(col: str) -> FloatArray:
            v = g[col].astype(float)[k]
            return np.where(near & (v > 0), v, np.nan)

        h_acc, v_acc, s_acc = pick("HAcc"), pick("VAcc"), pick("SAcc")
    t, cols = clean_columns(
        "gnss",
        t_gps,
        {
            "lat": np.radians(m["Lat"].astype(float)) * nan,
            "lon": np.radians(m["Lng"].astype(float)) * nan,
            "height_m": m["Alt"].astype(float) * nan,
            "velocity_n": vel,
            "fix": fix,
            "h_acc_m": h_acc * nan,
            "v_acc_m": v_acc * nan,
            "speed_acc_mps": s_acc * nan,
        },
        skipped,
        required=(),
    )
    latency, source = gnss_latency_from_params(params, options.gnss)
    if source:
        meta["gnss_latency_source"] = f"parameter {source}"
    meta["selected"]["gnss"] = label + (" + GPA" if gpa is not None else "")
    names = m.dtype.names or ()
    if "NSats" in names and (sats := satellite_summary(m["NSats"][ok])):
        meta["gnss_satellites"] = sats
    # the receiver's GPS week and time of week: GWk / GMS, in 3.1 Week / TimeMS
    week_cols = ("GWk", "GMS") if "GWk" in names else ("Week", "TimeMS")
    if set(week_cols) <= set(names) and "flight_date" not in meta:
        if date := flight_date_from_gps_week(m[week_cols[0]][ok], m[week_cols[1]][ok]):
            meta["flight_date"] = date
            meta["flight_date_source"] = f"{label} {' / '.join(week_cols)}"
    return GnssStream(t=t, height_datum="msl", latency_s=latency, **cols)


def _mag(msgs, options: ReadOptions, skipped: Skipped, meta: dict):
    found = _instance(msgs, "MAG", options.mag)
    if found is None:
        return None
    label, m = found
    t, cols = clean_columns(
        "mag", _time_s(m, "MAG"), {"field_b": _cols(m, "MagX", "MagY", "MagZ") * _MGAUSS_T}, skipped
    )
    meta["selected"]["mag"] = label
    return MagStream(t=t, **cols)


def _texts(msgs) -> list[tuple[float, str]]:
    """The MSG lines with their times, s (none when MSG has no time column, as in 3.1)."""
    m = msgs.get("MSG")
    if m is None or not m.size or not {"TimeUS", "TimeMS"} & set(m.dtype.names or ()):
        return []
    t = _time_s(m, "MSG")
    return [
        (float(ti), raw.split(b"\0", 1)[0].decode("ascii", "replace"))
        for ti, raw in zip(t, m["Message"], strict=True)
    ]


def _position(msgs) -> tuple[FloatArray, ...] | None:
    pos = msgs.get("POS")
    if pos is None or not pos.size:
        return None
    t, c = clean_columns(
        "reference",
        _time_s(pos, "POS"),
        {
            "lat": np.radians(pos["Lat"].astype(float)),
            "lon": np.radians(pos["Lng"].astype(float)),
            "h": pos["Alt"].astype(float),
        },
        Skipped(),
    )
    return t, c["lat"], c["lon"], c["h"]


def _ekf_cores(msgs, order: tuple[str, ...]) -> dict[str, list[int]]:
    """The EKF cores each output message of ``order`` holds (``C``, or XKF1 / XKF6 in 4.0)."""
    out: dict[str, list[int]] = {}
    for name in order:
        m = msgs.get(name)
        if m is None or not m.size:
            continue
        if "C" in m.dtype.names:
            out[name] = sorted(int(c) for c in np.unique(m["C"]))
        else:
            second = msgs.get(_SECOND_CORE.get(name, ""))
            out[name] = [0, 1] if second is not None and second.size else [0]
    return out


def _ekf(msgs, core: int, order: tuple[str, ...]) -> tuple[str, str, np.ndarray] | None:
    """The EKF output of ``core``: ``(label, message name, rows)`` of XKF1/NKF1 filtered on
    ``C``, or of the core's own name (4.0: XKF6 for core 1)."""
    for name in order:
        m = msgs.get(name)
        if m is None or not m.size:
            continue
        if "C" in m.dtype.names:
            sel = m[m["C"] == core]
            if sel.size:
                return f"{name} C={core}", name, sel
        elif core == 0:
            return name, name, m
        elif core == 1 and name in _SECOND_CORE:
            second = msgs.get(_SECOND_CORE[name])
            if second is not None and second.size:
                return _SECOND_CORE[name], _SECOND_CORE[name], second
    return None


def _ekf_validity(msgs, name: str, core: int, texts) -> tuple[Validity | None, Validity | None]:
    """(from the solution status, from the text messages) of the EKF output ``name``."""
    status = None
    sname = _STATUS_OF.get(name, "")
    m = msgs.get(sname)
    if m is not None and m.size and "SS" in m.dtype.names:
        label = f"{sname}.SS"
        if "C" in m.dtype.names:
            m, label = m[m["C"] == core], f"{sname}.SS C={core}"
        if m.size:
            status = reference.from_status(_time_s(m, sname), m["SS"], label)
    return status, reference.from_texts(texts, _EKF_TEXT[name[:3]], core)


def _origins(msgs) -> dict[int, np.ndarray]:
    """ORGN rows by Type (0: the EKF origin, 1: home), each (t, lat rad, lon rad, alt m MSL)."""
    m = msgs.get("ORGN")
    if m is None or not m.size:
        return {}
    kinds = m["Type"].astype(int) if "Type" in m.dtype.names else np.zeros(m.size, int)
    rows = np.column_stack(
        [_time_s(m, "ORGN"), np.radians(_cols(m, "Lat", "Lng")), m["Alt"].astype(float)]
    )
    return {int(k): rows[kinds == k] for k in np.unique(kinds)}


def _ned_position(
    ned: FloatArray, t: FloatArray, msgs, gnss: GnssStream | None, t_valid: float, meta: dict
) -> tuple[FloatArray, ...] | None:
    """Lat, lon, MSL height from the EKF's PN/PE/PD about its origin (for logs without POS):
    the ORGN of Type 0, else the GNSS fix nearest the first valid sample less the EKF's NED
    there. ``metadata["reference_origin"]`` says which."""
    orgn = _origins(msgs).get(0)
    if orgn is not None and orgn.size:
        _, lat0, lon0, h0 = orgn[0]
        how = f"ORGN (Type 0, the EKF origin) at {orgn[0, 0]:.2f} s"
        if orgn.shape[0] > 1 and np.ptp(orgn[:, 1:3], axis=0).max() * 6.4e6 > 1.0:
            how += "; later ORGN lines move it by over 1 m, the first is used"
    else:
        if gnss is None or not np.isfinite(t_valid):
            return None
        fix = np.nonzero((gnss.fix >= FIX_3D) & np.isfinite(gnss.lat) & (gnss.t >= t_valid))[0]
        if not fix.size:
            return None
        g = int(fix[0])
        k = int(np.clip(np.searchsorted(t, gnss.t[g]), 0, t.size - 1))
        lat0, lon0, h0 = earth.ned_to_geodetic(
            -ned[k], (gnss.lat[g], gnss.lon[g], gnss.height_m[g])
        )
        how = (
            f"no ORGN: the first GNSS fix once the EKF uses GNSS ({gnss.t[g]:.2f} s) less the "
            "EKF's PN/PE/PD there"
        )
    lat0, lon0, h0 = float(lat0), float(lon0), float(h0)
    meta["reference_origin"] = {
        "lat_deg": math.degrees(lat0),
        "lon_deg": math.degrees(lon0),
        "alt_msl_m": h0,
        "how": how,
    }
    lat, lon, h = earth.ned_to_geodetic(ned, (lat0, lon0, h0))
    return t, lat, lon, h


def _euler(m: np.ndarray) -> FloatArray:
    return np.radians(_cols(m, "Roll", "Pitch", "Yaw"))


def _same_attitude(t_a: FloatArray, e_a: FloatArray, t_b: FloatArray, e_b: FloatArray) -> bool:
    """Whether two logged roll/pitch series are one (median difference under 0.05 deg)."""
    from replay.timebase import interp_columns

    if t_a.size < 10 or t_b.size < 10:
        return False
    e = interp_columns(t_a, t_b, e_b[:, :2], 1.0)
    d = np.abs(e - e_a[:, :2])
    return bool(np.isfinite(d).any() and np.nanmedian(d) < math.radians(0.05))


def _first_fix_s(gnss: GnssStream | None) -> float:
    if gnss is None:
        return math.nan
    ok = (gnss.fix >= FIX_3D) & np.isfinite(gnss.lat)
    return float(gnss.t[np.argmax(ok)]) if ok.any() else math.nan


def _reference(
    msgs,
    options: ReadOptions,
    skipped: Skipped,
    meta: dict,
    params: dict[str, float],
    gnss: GnssStream | None = None,
) -> NavStream | None:
    """The autopilot's estimate, valid where it is used (:mod:`replay.formats.reference`).

    The EKF the autopilot flew on (AHRS_EKF_TYPE), or ATT + POS; the trim put back; the samples
    before alignment (attitude) or before the EKF uses GNSS (position, velocity) NaN;
    ``metadata["reference_valid"]``, ``["reference_trim_deg"]``, ``["reference_height_datum"]``
    and ``["reference_height_note"]`` say so.

    Raises
    ------
    LogFormatError
        ``options.ekf_core`` (when given) is not in the log.
    """
    ekf_type = int(params.get("AHRS_EKF_TYPE", -1))
    order = ("XKF1", "NKF1", "EKF1")
    if ekf_type in _EKF_BY_TYPE:  # the EKF the autopilot flew on first
        order = (_EKF_BY_TYPE[ekf_type], *(n for n in order if n != _EKF_BY_TYPE[ekf_type]))
    core = 0 if options.ekf_core is None else options.ekf_core
    found = _ekf(msgs, core, order)
    if found is None and options.ekf_core is not None:
        cores = _ekf_cores(msgs, order)
        have = "; ".join(f"{n} cores {', '.join(map(str, c))}" for n, c in cores.items())
        raise LogFormatError(
            f"EKF core {options.ekf_core} is not in the log ("
            + (f"it has {have}" if have else "it has no EKF output")
            + ")"
        )
    if ekf_type in (0, 10) and options.ekf_core is None:
        found = None  # DCM or the simulator's truth flew: ATT + POS is what it flew on
    texts = _texts(msgs)
    trim = reference.trim_rad(params)
    position = _position(msgs)
    first_fix = _first_fix_s(gnss)
    if found is not None:
        label, name, m = found
        t_raw = _time_s(m, name)
        euler = _euler(m)
        status, by_text = _ekf_validity(msgs, name, core, texts)
        q = quat_from_euler(*reference.untrim(euler, trim).T)
        cols_in = {"q": q, "v": _cols(m, "VN", "VE", "VD"), "e": euler}
        cols_in["ned"] = _cols(m, "PN", "PE", "PD")
        t, cols = clean_columns("reference", t_raw, cols_in, skipped)
        validity = reference.combine(
            status, by_text, t, cols["e"], first_fix, "the first 3-D GNSS fix"
        )
        # POS is what the autopilot flew on: its primary core's, not another core's, and not
        # an EKF's at all when DCM or the simulator's truth flew
        if core != 0 or ekf_type in (0, 10):
            position = None
        source = label + (" + POS" if position is not None else "")
        if position is None:
            position = _ned_position(cols["ned"], t, msgs, gnss, validity.position_from_s, meta)
            source = label + (" PN/PE/PD about the origin" if position is not None else "")
        nav = nav_from_sources(t, cols["q"], position, (t, cols["v"]), "msl")
        trim_source = label
    else:
        att = msgs.get("ATT")
        if att is None or not att.size:
            return None
        euler_raw = _euler(att)
        q = quat_from_euler(*reference.untrim(euler_raw, trim).T)
        t, cols = clean_columns("reference", _time_s(att, "ATT"), {"q": q, "e": euler_raw}, skipped)
        note = {10: " (AHRS_EKF_TYPE=10: the simulator's truth)", 0: " (AHRS_EKF_TYPE=0: DCM)"}
        source = "ATT" + (" + POS" if position is not None else "") + note.get(ekf_type, "")
        nav = nav_from_sources(t, cols["q"], position, None, "msl")
        t_pos = (
            float(position[0][np.argmax(position[0] >= first_fix)])
            if position is not None and np.isfinite(first_fix) and (position[0] >= first_fix).any()
            else math.nan
        )
        ekf = _ekf(msgs, 0, order)
        pos_how = "the first POS at a 3-D GNSS fix" if position is not None else "no POS in the log"
        if ekf_type == 10:
            validity = Validity(
                float(t[0]) if t.size else math.nan,
                float(position[0][0]) if position is not None and position[0].size else math.nan,
                "AHRS_EKF_TYPE=10: ATT and POS are the simulator's state, valid throughout",
            )
        elif ekf is not None and _same_attitude(
            t, cols["e"], _time_s(ekf[2], ekf[1]), _euler(ekf[2])
        ):
            status, by_text = _ekf_validity(msgs, ekf[1], 0, texts)
            inner = reference.combine(status, by_text, t, cols["e"], t_pos, pos_how)
            validity = Validity(
                inner.attitude_from_s,
                inner.position_from_s,
                f"ATT equals {ekf[0]} (the vehicle flies on its EKF whatever AHRS_EKF_TYPE "
                f"says): {inner.how}",
            )
        else:
            validity = reference.combine(None, None, t, cols["e"], t_pos, pos_how)
        trim_source = "ATT"
    meta["selected"]["reference"] = source
    meta["reference_trim_deg"] = reference.trim_metadata(trim, trim_source)
    return _on_datum(nav, validity, msgs, gnss, meta)


def _on_datum(
    nav: NavStream, validity: Validity, msgs, gnss: GnssStream | None, meta: dict
) -> NavStream:
    """Blank ``nav`` outside its validity, and state (or convert) its height datum."""
    valid = reference.blank(nav, validity)
    judged = valid if np.isfinite(valid.height_m).any() else nav
    datum = reference.height_datum(judged, gnss)
    note = datum.note
    if datum.datum == "relative":
        orgn = _origins(msgs)
        home = orgn.get(1) if orgn.get(1) is not None else orgn.get(0)
        if home is not None and home.size:
            converted = reference.to_msl(valid, float(home[0, 3]))
            check = reference.height_datum(converted, gnss)
            if check.datum == "msl":
                valid = converted
                kind = "home (ORGN Type 1)" if orgn.get(1) is not None else "the EKF origin"
                note += f"; made MSL with the {kind} altitude {home[0, 3]:.2f} m: {check.note}"
                datum = check
    meta["reference_valid"] = validity.as_dict()
    meta["reference_height_datum"] = datum.datum
    meta["reference_height_note"] = note
    return valid


def _truth(msgs, skipped: Skipped, meta: dict) -> NavStream | None:
    sim = msgs.get("SIM")
    if sim is None or not sim.size:
        return None
    fields = sim.dtype.names
    if {"Q1", "Q2", "Q3", "Q4"} <= set(fields) and np.any(sim["Q1"]):
        q = _cols(sim, "Q1", "Q2", "Q3", "Q4")
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    else:
        q = quat_from_euler(*(np.radians(sim[c].astype(float)) for c in ("Roll", "Pitch", "Yaw")))
    t, cols = clean_columns(
        "truth",
        _time_s(sim, "SIM"),
        {
            "q": q,
            "lat": np.radians(sim["Lat"].astype(float)),
            "lon": np.radians(sim["Lng"].astype(float)),
            "h": sim["Alt"].astype(float),
        },
        skipped,
    )
    if t.size == 0:  # every SIM record dropped (e.g. one record made of corrupted bytes)
        return None
    velocity = None
    sim2 = msgs.get("SIM2")
    if sim2 is not None and sim2.size:
        t2, c2 = clean_columns(
            "truth", _time_s(sim2, "SIM2"), {"v": _cols(sim2, "VN", "VE", "VD")}, skipped
        )
        velocity = (t2, c2["v"])
    meta["selected"]["truth"] = "SIM" + (" + SIM2" if velocity is not None else "")
    return nav_from_sources(
        t, cols["q"], (t, cols["lat"], cols["lon"], cols["h"]), velocity, "msl", max_gap_s=1.0
    )


def read_dataflash(path: str | os.PathLike[str], options: ReadOptions | None = None) -> FlightLog:
    """Read a DataFlash ``.bin`` log into a :class:`FlightLog` (module docstring for sources).

    Raises
    ------
    LogFormatError
        Unreadable, or no DataFlash messages at all.
    """
    options = options or ReadOptions()
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror}") from None
    scan = scan_dataflash(data, _NAMES)
    if scan.n_messages == 0:
        raise LogFormatError(
            f"{path}: no DataFlash messages found in {len(data)} bytes "
            f"({scan.n_bad_bytes} unreadable)"
        )
    skipped = Skipped()
    skipped.add("file", "bytes of garbage", scan.n_bad_bytes)
    n_garbled = sum(scan.garbled_formats.values())
    skipped.add("file", "messages of unknown type", scan.n_unknown_type - n_garbled)
    skipped.add("file", "truncated message at the end", scan.n_truncated)
    skipped.add("file", "inconsistent FMT definitions", scan.n_format_errors)
    skipped.add("file", "garbled FMT definitions", scan.n_garbled_formats)
    msgs, unusable = _readable(scan, skipped)
    meta: dict[str, Any] = metadata_base(path, "dataflash")
    meta["vehicle"], meta["firmware"] = _firmware(msgs)
    meta["clock"] = "TimeUS / TimeMS: time since boot (GPS.T in 3.1 logs)"
    meta["selected"] = {}
    params = _params(msgs)
    if kept := nav_params(params):
        meta["params"] = kept
    if "AHRS_EKF_TYPE" in params:
        meta["ahrs_ekf_type"] = str(int(params["AHRS_EKF_TYPE"]))
    try:
        gnss = _gnss(msgs, options, skipped, meta, params)
        log = FlightLog(
            imu=_imu(msgs, options, skipped, meta, unusable),
            baro=_baro(msgs, options, skipped, meta),
            gnss=gnss,
            mag=_mag(msgs, options, skipped, meta),
            reference=_reference(msgs, options, skipped, meta, params, gnss),
            truth=_truth(msgs, skipped, meta),
            metadata=meta,
        )
    except LogFormatError as exc:  # a choice the log cannot meet
        raise LogFormatError(f"{path}: {exc}") from None
    except (KeyError, ValueError) as exc:  # a layout without the columns we need
        raise LogFormatError(f"{path}: unexpected message layout: {exc}") from None
    meta["skipped"] = skipped.as_dict()
    return log
