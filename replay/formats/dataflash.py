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
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import (
    FIX_3D,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    MagStream,
    NavStream,
)
from replay.formats.common import (
    LogFormatError,
    ReadOptions,
    Skipped,
    clean_columns,
    gnss_latency_from_params,
    metadata_base,
    nav_from_sources,
    nav_params,
)
from replay.formats.dataflash_bulk import scan_dataflash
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
    "XKF6",
    "NKF1",
    "NKF6",
    "EKF1",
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
_EKF_BY_TYPE = {3: "XKF1", 2: "NKF1", 1: "EKF1"}
_SECOND_CORE = {"XKF1": "XKF6", "NKF1": "NKF6"}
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


def _imu(msgs, options: ReadOptions, skipped: Skipped, meta: dict):
    found = _instance(msgs, "IMU", options.imu)
    if found is None:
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


def _ekf(msgs, core: int, order: tuple[str, ...]) -> tuple[str, np.ndarray] | None:
    """The EKF output message of ``core``: XKF1/NKF1 filtered on ``C``, or the core's own name."""
    for name in order:
        m = msgs.get(name)
        if m is None or not m.size:
            continue
        if "C" in m.dtype.names:
            sel = m[m["C"] == core]
            if sel.size:
                return f"{name} C={core}", sel
        elif core == 0:
            return name, m
        elif name in _SECOND_CORE and msgs.get(_SECOND_CORE[name]) is not None and core == 1:
            return _SECOND_CORE[name], msgs[_SECOND_CORE[name]]
    return None


def _reference(
    msgs, options: ReadOptions, skipped: Skipped, meta: dict, params: dict[str, float]
) -> NavStream | None:
    ekf_type = int(params.get("AHRS_EKF_TYPE", -1))
    order = ("XKF1", "NKF1", "EKF1")
    if ekf_type in _EKF_BY_TYPE:  # the EKF the autopilot flew on first
        order = (_EKF_BY_TYPE[ekf_type], *(n for n in order if n != _EKF_BY_TYPE[ekf_type]))
    found = None if ekf_type in (0, 10) else _ekf(msgs, options.ekf_core, order)
    position = _position(msgs)
    if found is not None:
        label, m = found
        q = quat_from_euler(*(np.radians(m[c].astype(float)) for c in ("Roll", "Pitch", "Yaw")))
        t, cols = clean_columns(
            "reference",
            _time_s(m, label.split()[0]),
            {"q": q, "v": _cols(m, "VN", "VE", "VD")},
            skipped,
        )
        meta["selected"]["reference"] = label + (" + POS" if position is not None else "")
        return nav_from_sources(t, cols["q"], position, (t, cols["v"]), "msl")
    att = msgs.get("ATT")
    if att is None or not att.size:
        return None
    q = quat_from_euler(*(np.radians(att[c].astype(float)) for c in ("Roll", "Pitch", "Yaw")))
    t, cols = clean_columns("reference", _time_s(att, "ATT"), {"q": q}, skipped)
    note = {10: " (AHRS_EKF_TYPE=10: the simulator's truth)", 0: " (AHRS_EKF_TYPE=0: DCM)"}.get(
        ekf_type, ""
    )
    meta["selected"]["reference"] = "ATT" + (" + POS" if position is not None else "") + note
    return nav_from_sources(t, cols["q"], position, None, "msl")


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
    msgs = {k: v for k, v in scan.messages.items() if v.size}
    if scan.n_messages == 0:
        raise LogFormatError(
            f"{path}: no DataFlash messages found in {len(data)} bytes "
            f"({scan.n_bad_bytes} unreadable)"
        )
    skipped = Skipped()
    skipped.add("file", "bytes of garbage", scan.n_bad_bytes)
    skipped.add("file", "messages of unknown type", scan.n_unknown_type)
    skipped.add("file", "truncated message at the end", scan.n_truncated)
    skipped.add("file", "inconsistent FMT definitions", scan.n_format_errors)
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
        log = FlightLog(
            imu=_imu(msgs, options, skipped, meta),
            baro=_baro(msgs, options, skipped, meta),
            gnss=_gnss(msgs, options, skipped, meta, params),
            mag=_mag(msgs, options, skipped, meta),
            reference=_reference(msgs, options, skipped, meta, params),
            truth=_truth(msgs, skipped, meta),
            metadata=meta,
        )
    except (KeyError, ValueError) as exc:  # a layout without the columns we need
        raise LogFormatError(f"{path}: unexpected message layout: {exc}") from None
    note = _height_datum_note(log)
    if note:
        meta["reference_height_note"] = note
    meta["skipped"] = skipped.as_dict()
    return log


def _height_datum_note(log: FlightLog) -> str:
    """Say so when the reference heights are evidently not MSL (median offset to GNSS > 10 m)."""
    from replay.timebase import interp_columns

    ref, gnss = log.reference, log.gnss
    if ref is None or gnss is None or not np.isfinite(ref.height_m).any():
        return ""
    fix = gnss.fix >= FIX_3D
    h_ref = interp_columns(gnss.t[fix], ref.t, ref.height_m, 1.0)
    diff = gnss.height_m[fix] - h_ref
    if not np.isfinite(diff).any():
        return ""
    offset = float(np.nanmedian(diff))
    if abs(offset) <= 10.0:
        return ""
    return (
        f"the reference heights are {offset:+.1f} m (median) off the GNSS MSL heights: "
        "their datum is not mean sea level (e.g. home-relative)"
    )
