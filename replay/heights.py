"""Height datums: putting baro altitudes on the INS's height datum.

The INS carries heights above the ellipsoid when the GNSS heights are ellipsoidal or the geoid
undulation is known, else above MSL (the GNSS's datum; the 20-50 m difference is below the
resolution of the gravity model's height term). A barometer gives either ISA altitudes from
pressure (MSL, up to the weather) or an autopilot's altitude relative to where it was armed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from replay import atmosphere
from replay.flightlog import FIX_3D, BaroStream, FlightLog

FloatArray = NDArray[np.float64]
CALIBRATION_S = 10.0  #: span of fixes the baro offset is taken over, s


def baro_altitudes(baro: BaroStream) -> tuple[FloatArray, str]:
    """The baro's altitudes (m) and their datum: ISA from pressure, or the logged altitude."""
    if baro.pressure_pa is not None:
        return atmosphere.altitude_from_pressure(baro.pressure_pa), "isa_msl"
    return baro.altitude_m.astype(float), baro.altitude_datum


def gnss_undulation(log: FlightLog) -> float | None:
    """The geoid undulation (m) the log states (a simulated log does), else None."""
    value = log.metadata.get("geoid_undulation_m")
    try:
        return float(value) if value not in (None, "") else None
    except (TypeError, ValueError):
        return None


def baro_offset(
    log: FlightLog,
    altitudes_m: FloatArray,
    datum: str,
    undulation_m: float | None,
    gnss_height_m: FloatArray,
    target_datum: str,
) -> tuple[float, str]:
    """The offset (m) that puts ``altitudes_m`` (the log's baro samples) on ``target_datum``
    ("ellipsoid" or "msl"), the datum of ``gnss_height_m`` (the GNSS heights as the INS carries
    them), and how it was found.

    ISA altitudes in a log that states its undulation (a simulation, without weather): the
    undulation onto the ellipsoid, nothing onto MSL. Otherwise the median of GNSS height minus
    baro altitude over the first ``CALIBRATION_S`` of fixes (the baro's own zero, e.g.
    ArduPilot's arming altitude, or the day's sea-level pressure, is not known).
    """
    gnss = log.gnss
    if datum == "isa_msl" and undulation_m is not None:
        if target_datum == "ellipsoid":
            return float(undulation_m), f"ISA altitude + geoid undulation {undulation_m:g} m"
        return 0.0, "ISA altitude as MSL"
    fix = (gnss.fix >= FIX_3D) & np.isfinite(gnss_height_m)
    if not fix.any():
        raise ValueError("no GNSS fix with a height to put the baro altitudes on a datum")
    sel = fix & (gnss.t <= gnss.t[fix][0] + CALIBRATION_S)
    offset = float(np.median(gnss_height_m[sel] - np.interp(gnss.t[sel], log.baro.t, altitudes_m)))
    return offset, (
        f"baro altitude ({datum}) + {offset:.2f} m (median offset to GNSS over "
        f"{CALIBRATION_S:g} s of fix)"
    )
