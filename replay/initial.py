"""Initial navigation state: from truth, from the autopilot's estimate, or aligned from the data.

``truth`` (on a simulated or SITL log) starts as a real system would and as the Monte Carlo
does (``start_from_truth``): position and velocity from the first GNSS fix, height from the
baro (on the baro height source) or the fix, and the attitude from the truth perturbed by a draw
of the initial attitude uncertainty (``TILT_SIGMA_RAD``, ``HEADING_SIGMA_RAD``), with that
uncertainty. The draw comes from a stream seeded by the log's own seed (its metadata), else by a
hash of its content, so that the same log always starts the same. ``exact`` takes the true state
itself, with no uncertainty: for debugging only, since no receiver knows its start exactly.

``align`` levels from the accelerometers over a still period at the start (roll and pitch from
the mean specific force) and takes the heading from the reference, else the magnetometer
(no declination applied: stated), else the GNSS course once moving faster than 3 m/s (wings
level, no crab assumed). Without a still period the tilt comes from the accelerometers assuming
unaccelerated flight, and the report says so. Position and velocity come from the first GNSS fix.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from replay import atmosphere
from replay.flightlog import FIX_3D, FlightLog, NavStream, usable_epochs
from replay.gnss_noise import gnss_noise
from replay.rotation import euler_from_quat, quat_from_euler, quat_from_rotvec, quat_multiply
from replay.rows import rows_norm
from replay.specs import SensorSpec
from replay.strapdown import NavState
from replay.timebase import interp_columns, interp_quaternions

STILL_ACCEL_MPS2 = 0.25  # per sample | |f| - g | below this (10 sigma of VN-100 noise) ...
STILL_GYRO_RADPS = 0.02  # ... and |w| below this, for STILL_MIN_S: a still period
STILL_MIN_S = 2.0
STILL_SPEED_MPS = 0.5  # and the GNSS speed below this
COURSE_MIN_SPEED_MPS = 3.0
#: the attitude uncertainty of a start from truth (what an alignment on the ground achieves)
TILT_SIGMA_RAD = math.radians(0.1)
HEADING_SIGMA_RAD = math.radians(1.0)
METHODS = ("truth", "exact", "reference", "align")
#: 1-sigma of a vertical speed the receiver does not give, taken as 0: a small UAV climbs and
#: sinks at up to a few m/s
UNKNOWN_VERTICAL_SPEED_SIGMA_MPS = 2.0


def fix_velocity(velocity_n: np.ndarray) -> tuple[np.ndarray, bool]:
    """A fix's NED velocity (3,) with components the receiver does not give set to 0, and
    whether its vertical component was given."""
    v = np.asarray(velocity_n, float)
    return np.where(np.isfinite(v), v, 0.0), bool(np.isfinite(v[2]))


@dataclass(frozen=True)
class InitReport:
    """How the initial state was found and how well it is known (1-sigma)."""

    method: str
    note: str
    sigma_position_m: float
    sigma_velocity_mps: float
    sigma_tilt_rad: float
    sigma_heading_rad: float
    sigma_height_m: float | None = None  #: when it differs from the horizontal sigma
    #: when it differs from the horizontal velocity's (a receiver without a vertical velocity)
    sigma_velocity_down_mps: float | None = None

    @property
    def label(self) -> str:
        """The method as the table and the JSON show it."""
        return (
            "exact (debugging: the true start, which no real system has)"
            if (self.method == "exact")
            else self.method
        )


def ellipsoidal(nav: NavStream, undulation_m: float) -> np.ndarray:
    """Heights of a NavStream above the ellipsoid (m), converting from MSL when needed."""
    return nav.height_m + (undulation_m if nav.height_datum == "msl" else 0.0)


def _from_nav(nav: NavStream, t0: float, undulation_m: float) -> NavState:
    t = np.array([t0])
    geo = interp_columns(
        t, nav.t, np.column_stack([nav.lat, nav.lon, ellipsoidal(nav, undulation_m)])
    )[0]
    v = interp_columns(t, nav.t, nav.velocity_n)[0]
    q = interp_quaternions(t, nav.t, nav.quat_nb)[0]
    if not np.all(np.isfinite(np.concatenate([geo, v, q]))):
        raise ValueError(f"the estimate has no complete state at t = {t0:.3f} s")
    return NavState(t0, geo[0], geo[1], geo[2], v, q)


def still_period(log: FlightLog) -> tuple[float, float] | None:
    """The first still stretch of at least STILL_MIN_S from the start, as (t_start, t_end)."""
    imu = log.imu
    if imu is None or imu.t.size < 2:
        return None
    g = 9.80665
    still = (np.abs(rows_norm(imu.accel_b) - g) < STILL_ACCEL_MPS2) & (
        rows_norm(imu.gyro_b) < STILL_GYRO_RADPS
    )
    if not still[0]:
        return None
    end = int(np.argmin(still)) if not still.all() else imu.t.size
    span = (float(imu.t[0]), float(imu.t[end - 1]))
    if span[1] - span[0] < STILL_MIN_S:
        return None
    # unaccelerated straight flight reads like rest to an IMU: the GNSS must say "not moving"
    gnss = log.gnss
    if gnss is not None:
        sel = (gnss.t >= span[0]) & (gnss.t <= span[1]) & (gnss.fix >= FIX_3D)
        speed = np.linalg.norm(gnss.velocity_n[sel], axis=1)
        if not sel.any() or not np.all(speed < STILL_SPEED_MPS):
            return None
    return span


def initial_state(
    log: FlightLog, method: str = "exact", t0: float | None = None, undulation_m: float = 0.0
) -> tuple[NavState, InitReport]:
    """The state to start the INS from, at ``t0`` (default: the first GNSS fix).

    Parameters
    ----------
    method : {"exact", "reference", "align"}
        (``truth`` needs the spec and the height source: :func:`start_from_truth`.)
    undulation_m : float
        Geoid undulation to turn MSL heights into ellipsoidal ones.
    """
    if log.gnss is None or not np.any(log.gnss.fix >= FIX_3D):
        raise ValueError("no GNSS fix to start from")
    fix = log.gnss.fix >= FIX_3D
    t_fix = float(log.gnss.t[fix][0])
    t0 = t_fix if t0 is None else t0
    if method in ("exact", "reference"):
        nav = log.truth if method == "exact" else log.reference
        if nav is None:
            raise ValueError(f"the log has no {method} to start from")
        state = _from_nav(nav, t0, undulation_m)
        exact = method == "exact"
        report = InitReport(
            method,
            f"state of the log's {method} at {t0:.3f} s",
            0.0 if exact else 2.0,
            0.0 if exact else 0.2,
            0.0 if exact else math.radians(1.0),
            0.0 if exact else math.radians(3.0),
        )
        return state, report
    if method != "align":
        raise ValueError(f"unknown initialisation {method!r}: exact, reference or align")
    return _align(log, t0, undulation_m)


def _align(log: FlightLog, t0: float, undulation_m: float) -> tuple[NavState, InitReport]:
    imu, gnss = log.imu, log.gnss
    span = still_period(log)
    if span is not None:
        sel = (imu.t >= span[0]) & (imu.t <= span[1])
        tilt_note = f"levelled over the still period {span[0]:.1f}-{span[1]:.1f} s"
        sigma_tilt = math.radians(0.1)
    else:
        sel = (imu.t >= t0 - 1.0) & (imu.t <= t0 + 1.0)
        tilt_note = "no still period: tilt from the accelerometers assuming unaccelerated flight"
        sigma_tilt = math.radians(3.0)
    f = imu.accel_b[sel].mean(axis=0)
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    fix = gnss.fix >= FIX_3D
    k = int(np.searchsorted(gnss.t[fix], t0))
    k = min(k, int(fix.sum()) - 1)
    lat, lon, h = gnss.lat[fix][k], gnss.lon[fix][k], gnss.height_m[fix][k]
    h = h + (undulation_m if gnss.height_datum == "msl" else 0.0)
    v, has_down = fix_velocity(gnss.velocity_n[fix][k])
    speed = float(np.hypot(v[0], v[1]))
    q_ref = (
        interp_quaternions(np.array([t0]), log.reference.t, log.reference.quat_nb)[0]
        if log.reference is not None
        else np.full(4, np.nan)
    )
    if np.isfinite(q_ref).all():
        yaw = float(euler_from_quat(q_ref)[2])
        heading_note, sigma_heading = "heading from the reference", math.radians(3.0)
    elif speed > COURSE_MIN_SPEED_MPS:
        yaw = math.atan2(v[1], v[0])
        heading_note, sigma_heading = "heading from the GNSS course", math.radians(5.0)
    elif log.mag is not None:
        m = log.mag.field_b[np.searchsorted(log.mag.t, t0).clip(0, log.mag.t.size - 1)]
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        mx = m[0] * cp + m[1] * sr * sp + m[2] * cr * sp
        my = m[1] * cr - m[2] * sr
        from replay.magnetic import declination, flight_year

        dec, dec_note = declination(log, lat, lon, h, flight_year(log)[0])
        yaw = math.atan2(-my, mx) + dec
        heading_note, sigma_heading = (
            f"heading from the magnetometer, declination {math.degrees(dec):.1f} deg from "
            f"{dec_note}",
            math.radians(10.0),
        )
    else:
        raise ValueError("align: no reference, no GNSS course above 3 m/s and no magnetometer")
    state = NavState(t0, lat, lon, h, v, quat_from_euler(roll, pitch, yaw))
    acc = gnss.h_acc_m[fix][k]
    report = InitReport(
        "align",
        f"{tilt_note}; {heading_note}; position and velocity from the GNSS fix",
        float(acc) if np.isfinite(acc) else 5.0,
        0.3,
        sigma_tilt,
        sigma_heading,
        sigma_velocity_down_mps=None if has_down else UNKNOWN_VERTICAL_SPEED_SIGMA_MPS,
    )
    return state, report


def start_rng(log: FlightLog) -> np.random.Generator:
    """The stream of a start's random draw: seeded by the log's seed and experiment (its
    metadata, as the synthesizer writes them), else by a hash of its IMU and GNSS data."""
    meta = log.metadata
    if str(meta.get("seed", "")).lstrip("-").isdigit():
        experiment = str(meta.get("experiment", "0"))
        return np.random.default_rng(
            [int(meta["seed"]), int(experiment) if experiment.isdigit() else 0, 7]
        )
    digest = hashlib.sha256()
    for stream, names in ((log.imu, ("t", "gyro_b", "accel_b")), (log.gnss, ("t", "lat", "lon"))):
        if stream is not None:
            for name in names:
                digest.update(np.ascontiguousarray(getattr(stream, name)).tobytes())
    return np.random.default_rng(int.from_bytes(digest.digest()[:8], "little"))


def start_from_truth(
    log: FlightLog,
    spec: SensorSpec,
    height_source: str,
    rng: np.random.Generator,
    undulation_m: float = 0.0,
    baro_offset_m: float = 0.0,
    gnss_accuracy: str = "max",
) -> tuple[NavState, InitReport]:
    """The honest start on a log with truth (module docstring), at the first usable GNSS fix.
    Its sigmas are that fix's (``replay.gnss_noise``: the receiver's accuracy and the spec's,
    by ``gnss_accuracy``).

    Parameters
    ----------
    spec : SensorSpec
        The sensors the schemes believe: their GNSS and baro sigmas are the start's.
    height_source : {"baro", "gnss"}
    rng : numpy.random.Generator
        The attitude draw's stream (:func:`start_rng`).
    undulation_m : float
        Added to MSL GNSS heights (the INS's datum is the ellipsoid), m.
    baro_offset_m : float
        Added to the ISA baro altitude to put it on the INS's datum, m.
    gnss_accuracy : {"spec", "log", "max"}
    """
    if log.truth is None:
        raise ValueError("the log has no truth to start from")
    g = log.gnss
    # the first fix the truth covers (a simulator's truth topics can start after the receiver)
    usable = usable_epochs(g) & (g.t >= log.truth.t[0]) & (g.t <= log.truth.t[-1])
    if not usable.any():
        raise ValueError("no GNSS fix to start from while the truth runs")
    i = int(np.argmax(usable))
    t0 = float(g.t[i])
    fix_sigma = gnss_noise(g, spec.gnss, gnss_accuracy).sigma[i]  # N, E, D, vN, vE, vD
    # only the truth's attitude is used (a truth without height or velocity, as ArduPilot's
    # SIMSTATE, is enough)
    q_truth = interp_quaternions(np.array([t0]), log.truth.t, log.truth.quat_nb)[0]
    if not np.all(np.isfinite(q_truth)):
        raise ValueError(f"the truth has no attitude at t = {t0:.3f} s")
    if height_source == "baro":
        if log.baro is None:
            raise ValueError("height from the baro, but the log has no barometer")
        k = min(int(np.searchsorted(log.baro.t, t0)), log.baro.t.size - 1)
        h0 = float(atmosphere.altitude_from_pressure(log.baro.pressure_pa[k])) + baro_offset_m
        sigma_h = math.hypot(spec.baro.noise_sigma_m, spec.baro.dynamic_error.sigma)
        height_note = "height from the baro"
    else:
        h0 = float(g.height_m[i]) + (undulation_m if g.height_datum == "msl" else 0.0)
        sigma_h = float(fix_sigma[2])
        height_note = "height from the fix"
    phi = rng.normal(0.0, [TILT_SIGMA_RAD, TILT_SIGMA_RAD, HEADING_SIGMA_RAD])
    q0 = quat_multiply(quat_from_rotvec(phi), q_truth)
    v0, has_down = fix_velocity(g.velocity_n[i])
    state = NavState(t0, float(g.lat[i]), float(g.lon[i]), h0, v0, q0)
    down_note = "" if has_down else f" (no vertical: 0 +- {UNKNOWN_VERTICAL_SPEED_SIGMA_MPS:g})"
    report = InitReport(
        "truth",
        f"position and velocity{down_note} from the first fix at {t0:.3f} s, {height_note}; "
        f"attitude = truth + a draw of N(0, {math.degrees(TILT_SIGMA_RAD):g} deg tilt, "
        f"{math.degrees(HEADING_SIGMA_RAD):g} deg heading)",
        float(fix_sigma[0]),
        float(fix_sigma[3]),
        TILT_SIGMA_RAD,
        HEADING_SIGMA_RAD,
        sigma_h,
        None if has_down else UNKNOWN_VERTICAL_SPEED_SIGMA_MPS,
    )
    return state, report
