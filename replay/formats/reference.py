"""The autopilot's estimate as a reference: where it is valid, its trim, its height datum.

What the readers of ArduPilot logs (:mod:`replay.formats.dataflash`, :mod:`replay.formats.tlog`)
share about the estimate they turn into ``FlightLog.reference``:

* **Validity.** An EKF's output before it has aligned (ArduPilot logs yaw 0 and roll and pitch
  frozen at their first values, the plane's trim taken out) or, for position and velocity,
  before it uses GNSS (constant-position mode, the origin's zeros) is no reference. The evidence,
  in order: the EKF's solution status (DataFlash XKF4 / NKF4 / EKF4 ``SS``, MAVLink
  EKF_STATUS_REPORT ``flags``, both ``nav_filter_status`` bits), else its text messages
  ("EKF3 IMU0 tilt alignment complete", "EKF3 IMU0 is using GPS"), else for attitude the first
  sample that moves off the initial values. :func:`blank` makes the samples before NaN.
* **Trim.** EKF2 / EKF3 (and the legacy EKF, and DCM) log roll and pitch with ``AHRS_TRIM_X`` /
  ``AHRS_TRIM_Y`` taken out of their Euler angles (``euler - trim``): :func:`untrim` puts them
  back, so that the reference is the attitude of the IMU's body frame, the one the schemes
  estimate.
* **Height datum.** :func:`height_datum` tells MSL from a home- or origin-relative height by the
  GNSS MSL heights, and :func:`to_msl` converts a relative height when the datum's MSL height is
  known.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import FIX_3D, GnssStream, NavStream

FloatArray = NDArray[np.float64]

#: ``nav_filter_status`` bits (AP_Nav_Common.h; the same in EKF_STATUS_FLAGS of MAVLink)
STATUS_ATTITUDE = 1 << 0
STATUS_HORIZ_POS_ABS = 1 << 4
STATUS_CONST_POS_MODE = 1 << 7
#: EKF_STATUS_FLAGS only: EKF_UNINITIALIZED
STATUS_UNINITIALIZED = 1 << 10
#: how far roll, pitch or yaw must move off their first values to count as aligned, rad
#: (DataFlash logs them in centidegrees: 0.01 deg is one count)
FROZEN_TOLERANCE_RAD = math.radians(0.005)
#: a median offset of the reference heights to the GNSS MSL heights above this is no MSL, m
MSL_TOLERANCE_M = 10.0


@dataclass(frozen=True)
class Validity:
    """Where the reference is valid, on the log's clock.

    Attributes
    ----------
    attitude_from_s, position_from_s : float
        First valid time of the attitude and of position and velocity, s (NaN: never).
    how : str
        The evidence, in words.
    """

    attitude_from_s: float
    position_from_s: float
    how: str

    def as_dict(self) -> dict[str, float | str]:
        """``{"attitude_from_s", "position_from_s", "how"}`` for ``metadata["reference_valid"]``."""
        return {
            "attitude_from_s": float(self.attitude_from_s),
            "position_from_s": float(self.position_from_s),
            "how": self.how,
        }


def _first(t: FloatArray, ok: NDArray[np.bool_]) -> float:
    return float(t[np.argmax(ok)]) if ok.any() else math.nan


def _fmt(t: float) -> str:
    return "never" if math.isnan(t) else f"{t:.2f} s"


def from_status(t: FloatArray, flags: np.ndarray, source: str) -> Validity:
    """Validity from ``nav_filter_status`` flags (XKF4.SS, EKF_STATUS_REPORT.flags ...).

    Attitude from the first sample with the attitude bit (and not EKF_UNINITIALIZED); position
    from the first with ``horiz_pos_abs`` and not ``const_pos_mode``.

    Parameters
    ----------
    t : (n,) float64
        Times of the status samples, s.
    flags : (n,) int
    source : str
        Which message and field, for ``how``.
    """
    f = np.asarray(flags).astype(np.int64)
    att = ((f & STATUS_ATTITUDE) != 0) & ((f & STATUS_UNINITIALIZED) == 0)
    pos = att & ((f & STATUS_HORIZ_POS_ABS) != 0) & ((f & STATUS_CONST_POS_MODE) == 0)
    t_att, t_pos = _first(t, att), _first(t, pos)
    how = f"{source}: attitude bit from {_fmt(t_att)}, absolute position from {_fmt(t_pos)}"
    if not math.isnan(t_pos):
        lost = (t > t_pos) & ~pos
        if lost.any():
            how += f" (lost again in {int(lost.sum())} of the later samples, kept)"
    elif (att & ((f & STATUS_CONST_POS_MODE) != 0)).any():
        how += " (constant-position mode: the EKF never used GNSS)"
    return Validity(t_att, t_pos, how)


def from_texts(texts: Iterable[tuple[float, str]], ekf: str, core: int) -> Validity | None:
    """Validity from the EKF's text messages, None when it wrote none of them.

    Attitude: "<ekf> IMU<core> tilt alignment complete"; position: "<ekf> IMU<core> is using
    GPS", else (a weaker sign) "<ekf> IMU<core> origin set".
    """
    head = f"{ekf} IMU{core} "
    first: dict[str, float] = {}
    for t, text in texts:
        for key in ("tilt alignment complete", "is using GPS", "origin set"):
            if text.startswith(head) and key in text and key not in first:
                first[key] = float(t)
    if "tilt alignment complete" not in first:
        return None
    t_att = first["tilt alignment complete"]
    key = "is using GPS" if "is using GPS" in first else "origin set"
    t_pos = max(first.get(key, math.nan), t_att)
    how = f'text "{head}tilt alignment complete" at {_fmt(t_att)}'
    how += f', "{head}{key}" at {_fmt(t_pos)}' if key in first else f', no "{head}is using GPS"'
    return Validity(t_att, t_pos, how)


def frozen_until(t: FloatArray, euler: FloatArray) -> float:
    """The first time roll, pitch or yaw has moved off its first value, s (NaN: never).

    An EKF that has not aligned logs yaw 0 and roll and pitch frozen (Plane 4.0: 12-15 s).

    Parameters
    ----------
    t : (n,) float64
    euler : (n, 3) float64
        Roll, pitch, yaw, rad.
    """
    if t.size == 0:
        return math.nan
    d = np.abs(np.angle(np.exp(1j * (euler - euler[:1]))))
    moved = (d > FROZEN_TOLERANCE_RAD).any(axis=1)
    if not moved.any():
        return math.nan
    k = int(np.argmax(moved))
    return float(t[0] if k <= 1 else t[k])


def combine(
    status: Validity | None,
    texts: Validity | None,
    t: FloatArray,
    euler: FloatArray,
    position_from_s: float,
    position_how: str,
) -> Validity:
    """The validity of an EKF's output from the best evidence there is.

    Status bits, else text messages, else: attitude once it moves off its initial values
    (:func:`frozen_until`) and position from ``position_from_s`` (said by ``position_how``),
    but not before the attitude.
    """
    if status is not None:
        return status
    if texts is not None:
        return texts
    t_att = frozen_until(t, euler)
    t_pos = max(position_from_s, t_att)
    how = f"no EKF status or alignment messages: attitude from {_fmt(t_att)} where roll, pitch "
    how += f"or yaw first move off their initial values; position from {_fmt(t_pos)} "
    how += f"({position_how})"
    return Validity(t_att, t_pos, how)


def blank(nav: NavStream, validity: Validity) -> NavStream:
    """``nav`` with NaN attitude before ``attitude_from_s`` and NaN position and velocity
    before ``position_from_s`` (everything, where that is NaN)."""
    t_att, t_pos = validity.attitude_from_s, validity.position_from_s
    no_att = np.ones(nav.t.shape, bool) if math.isnan(t_att) else nav.t < t_att
    no_pos = np.ones(nav.t.shape, bool) if math.isnan(t_pos) else nav.t < t_pos
    return replace(
        nav,
        quat_nb=np.where(no_att[:, None], np.nan, nav.quat_nb),
        lat=np.where(no_pos, np.nan, nav.lat),
        lon=np.where(no_pos, np.nan, nav.lon),
        height_m=np.where(no_pos, np.nan, nav.height_m),
        velocity_n=np.where(no_pos[:, None], np.nan, nav.velocity_n),
    )


def trim_rad(params: Mapping[str, float]) -> tuple[float, float]:
    """``(AHRS_TRIM_X, AHRS_TRIM_Y)``, rad (0 where not stated)."""
    return float(params.get("AHRS_TRIM_X", 0.0)), float(params.get("AHRS_TRIM_Y", 0.0))


def untrim(euler: FloatArray, trim: tuple[float, float]) -> FloatArray:
    """Roll, pitch, yaw (n, 3) rad of the IMU's body: the logged ones with the trim put back
    (``roll + AHRS_TRIM_X``, ``pitch + AHRS_TRIM_Y``; ArduPilot's EKFs log ``euler - trim``)."""
    out = np.array(euler, dtype=float, copy=True)
    out[:, 0] += trim[0]
    out[:, 1] += trim[1]
    return out


def trim_metadata(trim: tuple[float, float], source: str) -> dict[str, float | str]:
    """``metadata["reference_trim_deg"]``: the trim put back, degrees, and how."""
    return {
        "roll_deg": math.degrees(trim[0]),
        "pitch_deg": math.degrees(trim[1]),
        "how": f"{source} roll + AHRS_TRIM_X, pitch + AHRS_TRIM_Y: the IMU body's attitude",
    }


@dataclass(frozen=True)
class Datum:
    """The height datum of a reference.

    Attributes
    ----------
    datum : {"msl", "ellipsoid", "relative", "unknown"}
    note : str
    offset_m : float
        Median of GNSS MSL height less the reference height over the fixes, m (NaN: unknown).
    """

    datum: str
    note: str
    offset_m: float = math.nan


def height_datum(ref: NavStream, gnss: GnssStream | None, stated: str = "msl") -> Datum:
    """Tell the datum of the reference heights by the GNSS heights at the same times.

    Within :data:`MSL_TOLERANCE_M` (median) of the GNSS heights: the GNSS's datum (``stated``
    when the GNSS has none to say). Off by more, with the reference starting within that of 0:
    ``"relative"`` (to home or the EKF origin). Off by more otherwise, or no overlap:
    ``"unknown"``.
    """
    from replay.timebase import interp_columns

    h = ref.height_m
    if not np.isfinite(h).any():
        return Datum("unknown", "the reference has no heights")
    if gnss is None:
        return Datum(stated, f"taken as {stated}: no GNSS heights to check it against")
    fix = (gnss.fix >= FIX_3D) & np.isfinite(gnss.height_m)
    h_ref = interp_columns(gnss.t[fix], ref.t[np.isfinite(h)], h[np.isfinite(h)], 1.0)
    diff = gnss.height_m[fix] - h_ref
    if not np.isfinite(diff).any():
        return Datum(stated, f"taken as {stated}: no GNSS fix while the reference has heights")
    offset = float(np.nanmedian(diff))
    gnss_datum = gnss.height_datum
    if abs(offset) <= MSL_TOLERANCE_M:
        return Datum(
            gnss_datum,
            f"{gnss_datum}: within {offset:+.1f} m (median) of the GNSS {gnss_datum} heights",
            offset,
        )
    h0 = float(h[np.isfinite(h)][0])
    text = f"the reference heights are {offset:+.1f} m (median) off the GNSS {gnss_datum} heights"
    if abs(h0) <= MSL_TOLERANCE_M:
        return Datum(
            "relative", f"{text} and start at {h0:+.1f} m: relative to home or origin", offset
        )
    return Datum("unknown", f"{text}: their datum is unknown", offset)


def to_msl(nav: NavStream, datum_msl_m: float) -> NavStream:
    """Relative heights made MSL by the MSL height of their datum (home or origin), m."""
    return replace(nav, height_m=nav.height_m + datum_msl_m, height_datum="msl")
