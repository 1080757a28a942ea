"""The magnetometer as the loose filter uses it: the body field, and the Earth's field it should
read there, turned to the declination the log states.

- **The Earth's field** (``replay.geomag``, WMM2025) at the GNSS positions, interpolated to the
  magnetometer's sample times (the field changes by nanotesla per kilometre: a fix's position is
  more than good enough).
- **The declination**: the log's (``COMPASS_DEC``, or ``compass_dec_deg`` in a synthesized log's
  metadata) when it states one, else the model's. The model's horizontal field is turned about
  the down axis to it; its intensity and inclination are kept. ``COMPASS_DEC = 0`` is read as
  unset (ArduPilot's default before it learns one).
- **The date**: the log's ``flight_date`` when it has one, else today's (a log without a date
  costs about 0.1 deg of declination a year).
- **Offsets**: ArduPilot's DataFlash MAG and its MAVLink IMU messages carry the field with the
  compass offsets (``COMPASS_OFS_*``) already applied: on the logs here the field's magnitude
  varies by 0.8 uT (plane 4.0) and 3 uT (copter 3.6) over the flight, by 3-12 uT with the
  offsets added or removed once more. What is left of the calibration is the filter's hard iron.
- **R** per axis: the spec's noise per sample and the model's own error (:data:`MODEL_SIGMA_T`).
- **A field the Earth does not have** (:func:`field_problem`): before the filter uses it, the
  measured field is checked against the model in the two figures no attitude is needed for,
  its intensity and its component along gravity (the accelerometer's down, where the body is
  not accelerating). A compass calibrated badly, mounted upside down or reading another
  vehicle's field (a simulator's sign error) is off by tens of microtesla in one of them, far
  beyond what a hard iron the filter could learn explains.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import geomag
from replay.flightlog import FlightLog, usable_epochs
from replay.rows import rows_norm
from replay.specs import MagSpec

FloatArray = NDArray[np.float64]

MODES = ("auto", "on", "off")
#: 1-sigma per axis of the model field against the real one, T: WMM's stated main-field error
#: is about 0.15 uT per component; local crustal fields add as much again
MODEL_SIGMA_T = 0.3e-6
#: the model field is evaluated at one fix per this many seconds and interpolated between: a
#: second of flight (< 100 m) changes the main field by a few nT, against the model's own
#: MODEL_SIGMA_T (300 nT); the model at every 10 Hz fix took 0.38 s an hour
FIELD_STEP_S = 1.0
#: the hard iron's 1-sigma when the spec gives none (a calibrated compass), T
DEFAULT_HARD_IRON_SIGMA_T = 1.0e-6


@dataclass(frozen=True)
class MagInput:
    """What the filter's magnetometer update takes.

    Attributes
    ----------
    t : (m,) float64
        Sample times, s.
    field_b : (m, 3) float64
        The measured body field (FRD), T.
    earth_n : (m, 3) float64
        The Earth's field there, NED, T, turned to ``declination_rad``.
    declination_rad : float
    r : float
        The update's variance per axis, T^2.
    hard_iron_sigma : float
        The hard iron's initial 1-sigma per axis, T.
    note : str
        Where the declination and the date came from.
    """

    t: FloatArray
    field_b: FloatArray
    earth_n: FloatArray
    declination_rad: float
    r: float
    hard_iron_sigma: float
    note: str


def flight_year(log: FlightLog) -> tuple[float, str]:
    """The decimal year the field model is evaluated at, and where it came from: the flight's
    date, held to the model's validity (``geomag.VALID_FROM`` to ``VALID_UNTIL``; the field
    changes by about 0.1 deg and 0.1 uT a year, which the note states), else today's."""
    date = str(log.metadata.get("flight_date", ""))
    if date:
        try:
            year = geomag.decimal_year(dt.date.fromisoformat(date))
        except ValueError:
            year = None
        if year is not None:
            held = min(max(year, geomag.VALID_FROM), geomag.VALID_UNTIL - 1e-6)
            if held == year:
                return year, f"the flight date {date}"
            return held, (
                f"{held:.2f}, the nearest date of the model's validity (the flight date {date} "
                f"is {abs(held - year):.1f} years outside it: about 0.1 deg of declination and "
                "0.1 uT a year)"
            )
    today = dt.date.today()
    return geomag.decimal_year(today), f"today's date, {today.isoformat()} (the log has none)"


def declination(
    log: FlightLog, lat: float, lon: float, height_m: float, year: float
) -> tuple[float, str]:
    """The declination the log states (rad), else the model's at that point; and its source."""
    meta = log.metadata
    if meta.get("compass_dec_deg", "") != "":
        return math.radians(float(meta["compass_dec_deg"])), "the log's compass_dec_deg"
    params = meta.get("params") or {}
    if params.get("COMPASS_DEC", 0.0) != 0.0:
        return float(params["COMPASS_DEC"]), "the log's COMPASS_DEC"
    d = float(geomag.declination_rad(lat, lon, height_m, year)[0])
    return d, "the model's (the log states none)"


#: how far the measured field's median intensity or down component may be from the model's, T:
#: a calibrated compass with the hard iron the filter learns (a few uT) and a local anomaly
FIELD_TOLERANCE_T = 10e-6
#: samples with the specific force within this fraction of g give the down direction
STILL_FRACTION = 0.1


def field_problem(mag: MagInput, imu_t: FloatArray, accel_b: FloatArray) -> str:
    """Why the measured field cannot be the Earth's, or ``""``.

    Parameters
    ----------
    mag : MagInput
        The samples and the model field at each.
    imu_t : (n,) float64
        IMU sample times, s.
    accel_b : (n, 3) float64
        Specific force, body FRD, m/s^2 (about -g on the down axis when level and still).
    """
    measured = rows_norm(mag.field_b)
    model = rows_norm(mag.earth_n)
    problems = []
    got, want = float(np.median(measured)), float(np.median(model))
    if abs(got - want) > FIELD_TOLERANCE_T:
        problems.append(f"its intensity is {got * 1e6:.1f} uT where the model has {want * 1e6:.1f}")
    if imu_t.size >= 2:
        f = np.column_stack([np.interp(mag.t, imu_t, accel_b[:, a]) for a in range(3)])
        norm = rows_norm(f)
        still = np.abs(norm - 9.80665) < STILL_FRACTION * 9.80665
        if still.sum() >= 10:
            down_b = -f[still] / norm[still, None]
            got_d = float(np.median(np.sum(mag.field_b[still] * down_b, axis=1)))
            want_d = float(np.median(mag.earth_n[still, 2]))
            if abs(got_d - want_d) > FIELD_TOLERANCE_T:
                problems.append(
                    f"its component along gravity is {got_d * 1e6:+.1f} uT where the model has "
                    f"{want_d * 1e6:+.1f}"
                )
    if not problems:
        return ""
    return (
        "the magnetometer does not read the Earth's field: "
        + "; ".join(problems)
        + f" (more than {FIELD_TOLERANCE_T * 1e6:.0f} uT off)"
    )


def _spaced(t: FloatArray, step_s: float) -> NDArray[np.int64]:
    """The indices of the first sample in each ``step_s`` of ``t`` (s, increasing) from its
    start, and of the last sample."""
    if t.size == 0:
        return np.zeros(0, np.int64)
    first = np.unique(np.floor((t - t[0]) / step_s), return_index=True)[1]
    return np.union1d(first, [t.size - 1]).astype(np.int64)


def mag_input(
    log: FlightLog, spec: MagSpec | None, t_start: float, undulation_m: float = 0.0
) -> MagInput | None:
    """The magnetometer samples after ``t_start`` with the Earth's field at each, or None when
    the log has no magnetometer or no fix to place the field.

    ``undulation_m`` turns MSL GNSS heights into ellipsoidal ones (the model's height).
    """
    mag, gnss = log.mag, log.gnss
    if mag is None or gnss is None:
        return None
    usable = usable_epochs(gnss)
    keep = mag.t > t_start
    if not usable.any() or not keep.any():
        return None
    t = mag.t[keep]
    at = np.flatnonzero(usable)
    at = at[_spaced(gnss.t[at], FIELD_STEP_S)]  # the model at one fix a second, interpolated
    lat, lon = gnss.lat[at], gnss.lon[at]
    h = np.nan_to_num(gnss.height_m[at]) + (undulation_m if gnss.height_datum == "msl" else 0)
    year, date_note = flight_year(log)
    field = geomag.field_n(lat, lon, h, np.full(lat.size, year))
    dec, dec_note = declination(log, float(lat[0]), float(lon[0]), float(h[0]), year)
    # the horizontal field turned about down to the stated declination (one for the flight, as
    # the autopilot has it); the model's intensity and inclination kept
    horizontal = np.hypot(field[:, 0], field[:, 1])
    field = np.column_stack([horizontal * math.cos(dec), horizontal * math.sin(dec), field[:, 2]])
    t_fix = gnss.t[at]
    earth = np.column_stack([np.interp(t, t_fix, field[:, a]) for a in range(3)])
    noise = spec.noise_sigma if spec is not None else 0.5e-6
    hard = spec.hard_iron_sigma if spec is not None else DEFAULT_HARD_IRON_SIGMA_T
    return MagInput(
        t=t,
        field_b=np.ascontiguousarray(mag.field_b[keep], dtype=float),
        earth_n=np.ascontiguousarray(earth),
        declination_rad=dec,
        r=noise * noise + MODEL_SIGMA_T**2,
        hard_iron_sigma=max(hard, 0.05e-6),
        note=(
            f"declination {math.degrees(dec):.2f} deg from {dec_note}; WMM2025 field for "
            f"{date_note}; R {math.sqrt(noise**2 + MODEL_SIGMA_T**2) * 1e6:.2f} uT per axis"
        ),
    )
