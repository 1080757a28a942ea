"""Physical plausibility limits of the logged streams: values no sensor or small UAV can give.

A corrupted log (bad bytes in flash, a torn write) holds records that decode to finite but
impossible numbers: an accelerometer sample of 2e5 m/s², a fix 18 km up climbing at 2e37 m/s, a
17 G magnetometer sample. They are not noise for a filter to weigh: one of them puts 1e96 m into
the navigation solution. :func:`replay.formats.common.clean_columns` drops such samples and counts
each under its reason; this module states the limits and finds the samples that break them.

The limits (:class:`Limits`, SI; the defaults are :data:`DEFAULT_LIMITS`) and why:

- *accelerometer beyond 16 g*, per axis. ±16 g is the usual flight-controller full scale
  (ICM-20602/-42688, BMI088 as ArduPilot sets them up) and the VN-100's (its datasheet); the
  sensor specs (``replay.specs``) state no range. A sensor cannot report beyond its full scale;
  the allowance of 1.2 is for calibration scale factors (ArduPilot accepts INS_ACCSCAL
  0.8..1.2), so the test is at 19.2 g.
- *gyro beyond 2000 deg/s*, per axis: the same sensors' full scale, with the same allowance.
- *height outside -500..20000 m*: GNSS, reference and truth heights. The Dead Sea shore is at
  -430 m, and no small UAV flies at 20 km.
- *speed above 150 m/s*: GNSS, reference and truth velocities (the norm of the components
  there are). Small UAVs fly slower: fast fixed-wing ones cruise at 30-60 m/s.
- *position jump faster than 150 m/s*: an isolated position (GNSS, reference, truth) more than
  150 m/s x dt + 50 m from both its neighbours while they agree with each other. The 50 m allow
  for a receiver's noise and a first fix settling. A lasting step (a glitch that stays, an EKF
  reset) is kept: which side of it is right the samples alone cannot tell, and the filter's
  gate sees it.
- *attitude jump beyond 90 deg*: an isolated attitude (reference, truth) that the vehicle would
  have to turn away to and back from: the rotations to it from its neighbours sum to more than
  90° beyond the rotation between the neighbours. A smooth turn makes no such detour at any
  rate (770 °/s logged at 10 Hz with its axis turning by 90° in between detours by ~50°), and
  a step (an EKF yaw reset) makes none; a corrupted quaternion (one SIM.Q4 of 3.8e4 reads as a
  yaw of 180°) does. The rate limit of the gyro says nothing here: at 10 Hz, 2000 °/s allows
  any attitude.
- *latitude outside -90..90 deg*, *longitude outside -180..180 deg*.
- *magnetic field beyond 10 G*: the norm, 1e-3 T. The Earth's field is 0.22-0.67 G and a
  magnetometer's range 2-16 G (the VN-100's 2.5 G).
- *pressure outside 5..120 kPa*: 5 kPa is the standard atmosphere's at 20.6 km, above the
  height limit; 120 kPa is well above any sea-level pressure recorded (108.4 kPa).
- *baro altitude beyond 20500 m*: a baro altitude about arming (BARO.Alt, CTUN.BarAlt), no more
  than the span of the height limits.
- *time going backwards* and the other time faults: :func:`replay.timebase.clean_times`.

The limits are found by column name (:data:`COLUMN_QUANTITY`, the names the readers give their
columns), so a reader needs to pass nothing for them.

Corrupted bytes can also decode to a *signalling* NaN, which raises a floating-point "invalid"
exception (numpy's "invalid value encountered in cast") at its first cast or arithmetic;
:func:`quiet_nans` makes the NaNs of a decoded record array quiet, as a decoder's last step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from replay.earth import A
from replay.rows import as_rows, rows_any, rows_norm
from replay.specs import G0

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: column name (as the readers name them) -> the quantity it holds
COLUMN_QUANTITY: Mapping[str, str] = MappingProxyType(
    {
        "accel_b": "accel",  # (n, 3) m/s²
        "gyro_b": "gyro",  # (n, 3) rad/s
        "lat": "lat",  # (n,) rad
        "lon": "lon",  # (n,) rad
        "height_m": "height",  # (n,) m
        "h": "height",
        "velocity_n": "velocity",  # (n, 3) m/s, NaN for a component not measured
        "v": "velocity",
        "geo": "geo",  # (n, 3) lat rad, lon rad, height m
        "field_b": "field",  # (n, 3) T
        "pressure_pa": "pressure",  # (n,) Pa
        "altitude_m": "baro_altitude",  # (n,) m about arming
    }
)


@dataclass(frozen=True)
class Limits:
    """Plausibility limits of logged values, SI (the module docstring gives the reasons).

    Attributes
    ----------
    accel_full_scale_g : float
        Accelerometer full scale per axis, g (9.80665 m/s²).
    gyro_full_scale_dps : float
        Gyro full scale per axis, °/s.
    calibration_allowance : float
        Factor on both full scales for calibration scale factors.
    height_min_m, height_max_m : float
        Heights (GNSS, reference, truth), m.
    speed_max_mps : float
        Velocity norm, and the speed a position may not jump faster than, m/s.
    jump_allowance_m : float
        Distance a position may move beyond ``speed_max_mps * dt``, m.
    field_max_t : float
        Magnetic field norm, T.
    pressure_min_pa, pressure_max_pa : float
        Static pressure, Pa.
    baro_altitude_max_m : float
        Magnitude of a baro altitude about arming, m.
    attitude_detour_deg : float
        Turn away and back an isolated attitude sample may make beyond its neighbours', °.
    """

    accel_full_scale_g: float = 16.0
    gyro_full_scale_dps: float = 2000.0
    calibration_allowance: float = 1.2
    height_min_m: float = -500.0
    height_max_m: float = 20_000.0
    speed_max_mps: float = 150.0
    jump_allowance_m: float = 50.0
    field_max_t: float = 1e-3
    pressure_min_pa: float = 5e3
    pressure_max_pa: float = 1.2e5
    baro_altitude_max_m: float = 20_500.0
    attitude_detour_deg: float = 90.0

    @property
    def accel_max_mps2(self) -> float:
        """Largest plausible specific force per axis, m/s²."""
        return self.accel_full_scale_g * G0 * self.calibration_allowance

    @property
    def gyro_max_rps(self) -> float:
        """Largest plausible rate per axis, rad/s."""
        return math.radians(self.gyro_full_scale_dps) * self.calibration_allowance

    def reason(self, quantity: str) -> str:
        """The readable reason a sample of ``quantity`` (or ``"jump"``) is dropped for."""
        return {
            "accel": f"accelerometer beyond {self.accel_full_scale_g:g} g",
            "gyro": f"gyro beyond {self.gyro_full_scale_dps:g} deg/s",
            "lat": "latitude outside -90..90 deg",
            "lon": "longitude outside -180..180 deg",
            "height": f"height outside {self.height_min_m:g}..{self.height_max_m:g} m",
            "velocity": f"speed above {self.speed_max_mps:g} m/s",
            "field": f"magnetic field beyond {self.field_max_t * 1e4:g} G",
            "pressure": (
                f"pressure outside {self.pressure_min_pa / 1e3:g}..{self.pressure_max_pa / 1e3:g}"
                " kPa"
            ),
            "baro_altitude": f"baro altitude beyond {self.baro_altitude_max_m:g} m",
            "jump": f"position jump faster than {self.speed_max_mps:g} m/s",
            "attitude": f"attitude jump beyond {self.attitude_detour_deg:g} deg",
        }[quantity]


#: the limits every reader applies
DEFAULT_LIMITS = Limits()


def _beyond_per_axis(x: np.ndarray, limit: float) -> BoolArray:
    """(n,) True where any component's magnitude exceeds ``limit`` (NaN passes)."""
    return rows_any(np.abs(np.asarray(x, dtype=np.float64)) > limit)


def _norm_beyond(x: np.ndarray, limit: float) -> BoolArray:
    """(n,) True where the norm of the finite components exceeds ``limit``, without overflow."""
    a = as_rows(np.abs(np.asarray(x, dtype=np.float64)))
    over = a > limit
    big = rows_any(over)  # also inf; the norm below then sees only values <= limit
    small = np.where(over | np.isnan(a), 0.0, a)
    return big | (rows_norm(small) > limit)


def _outside(x: np.ndarray, lo: float, hi: float) -> BoolArray:
    """(n,) True outside [lo, hi] (NaN passes)."""
    x = np.asarray(x, dtype=np.float64)
    return (x < lo) | (x > hi)


def implausible(
    columns: Mapping[str, np.ndarray], limits: Limits = DEFAULT_LIMITS
) -> list[tuple[str, BoolArray]]:
    """The samples of each column that break a limit, with the reason.

    Parameters
    ----------
    columns : mapping of (n, ...) arrays
        A stream's columns; those named in :data:`COLUMN_QUANTITY` are checked, in SI units.
        NaN passes (it is the caller's to judge).
    limits : Limits

    Returns
    -------
    list of (reason, (n,) bool)
        One entry per checked column, in column order; a sample may break several.
    """
    out: list[tuple[str, BoolArray]] = []
    for name, col in columns.items():
        quantity = COLUMN_QUANTITY.get(name)
        if quantity is None or np.asarray(col).dtype.kind != "f":
            continue
        col = np.asarray(col)
        if quantity == "geo":
            out.append((limits.reason("lat"), _outside(col[:, 0], -math.pi / 2, math.pi / 2)))
            out.append((limits.reason("lon"), _outside(col[:, 1], -math.pi, math.pi)))
            bad = _outside(col[:, 2], limits.height_min_m, limits.height_max_m)
            out.append((limits.reason("height"), bad))
            continue
        if quantity == "accel":
            bad = _beyond_per_axis(col, limits.accel_max_mps2)
        elif quantity == "gyro":
            bad = _beyond_per_axis(col, limits.gyro_max_rps)
        elif quantity == "lat":
            bad = _outside(col, -math.pi / 2, math.pi / 2)
        elif quantity == "lon":
            bad = _outside(col, -math.pi, math.pi)
        elif quantity == "height":
            bad = _outside(col, limits.height_min_m, limits.height_max_m)
        elif quantity == "velocity":
            bad = _norm_beyond(col, limits.speed_max_mps)
        elif quantity == "field":
            bad = _norm_beyond(col, limits.field_max_t)
        elif quantity == "pressure":
            bad = _outside(col, limits.pressure_min_pa, limits.pressure_max_pa)
        else:  # baro_altitude
            bad = _beyond_per_axis(col, limits.baro_altitude_max_m)
        out.append((limits.reason(quantity), bad))
    return out


def positions(
    columns: Mapping[str, np.ndarray],
) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """(lat rad, lon rad, height m) of a stream's columns, or None when it has no position.

    Height is NaN when the stream has none.
    """
    if "geo" in columns:
        geo = np.asarray(columns["geo"], dtype=np.float64)
        return geo[:, 0], geo[:, 1], geo[:, 2]
    if "lat" not in columns or "lon" not in columns:
        return None
    lat = np.asarray(columns["lat"], dtype=np.float64)
    lon = np.asarray(columns["lon"], dtype=np.float64)
    for name in ("height_m", "h"):
        if name in columns:
            return lat, lon, np.asarray(columns[name], dtype=np.float64)
    return lat, lon, np.full(lat.shape, np.nan)


def position_jumps(
    t: FloatArray,
    lat: FloatArray,
    lon: FloatArray,
    height: FloatArray,
    limits: Limits = DEFAULT_LIMITS,
) -> BoolArray:
    """Isolated positions that jump away from both neighbours faster than the speed limit.

    Sample i is a jump when its distance to sample i-1 and to sample i+1 each exceed
    ``speed_max_mps * |dt| + jump_allowance_m`` while samples i-1 and i+1 are within that of
    each other (at the ends: the one neighbour, and that neighbour's next). Two bad samples in a
    row, or a lasting step, are not found.

    Parameters
    ----------
    t : (n,) float64
        Times, s, increasing.
    lat, lon : (n,) float64
        rad; samples with NaN there take no part (never a jump, nobody's neighbour).
    height : (n,) float64
        m; NaN counts as no height difference.
    limits : Limits

    Returns
    -------
    (n,) bool
    """
    n = t.shape[0]
    out = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(np.isfinite(lat) & np.isfinite(lon))
    if idx.size < 3:
        return out
    tt, la, lo, hh = t[idx], lat[idx], lon[idx], height[idx]

    def far(i: np.ndarray, j: np.ndarray) -> BoolArray:
        dn = (la[j] - la[i]) * A
        de = (np.mod(lo[j] - lo[i] + math.pi, 2 * math.pi) - math.pi) * A * np.cos(la[i])
        dh = np.nan_to_num(hh[j] - hh[i])
        dist = np.sqrt(dn * dn + de * de + dh * dh)
        return dist > limits.speed_max_mps * np.abs(tt[j] - tt[i]) + limits.jump_allowance_m

    k = np.arange(idx.size)
    step = far(k[:-1], k[1:])  # step[i]: between i and i + 1
    skip = far(k[:-2], k[2:])  # skip[i]: between i and i + 2
    jump = np.zeros(idx.size, dtype=bool)
    jump[1:-1] = step[:-1] & step[1:] & ~skip
    jump[0] = step[0] & ~step[1]
    jump[-1] = step[-1] & ~step[-2]
    out[idx[jump]] = True
    return out


#: column names of attitude quaternions (scalar first, any norm), as the readers name them
QUATERNION_COLUMNS = ("q", "quat_nb")


def attitude_jumps(q: FloatArray, limits: Limits = DEFAULT_LIMITS) -> BoolArray:
    """Isolated attitudes the vehicle would have to turn away to and back from.

    Sample i is a jump when angle(i-1, i) + angle(i, i+1) - angle(i-1, i+1) exceeds
    ``attitude_detour_deg`` (at the ends: when the turn to the one neighbour exceeds that
    neighbour's turn to its next by as much).

    Parameters
    ----------
    q : (n, 4) float64
        Quaternions, scalar first, normalised here; rows with NaN or zero norm take no part.
    limits : Limits

    Returns
    -------
    (n,) bool
    """
    q = np.asarray(q, dtype=np.float64)
    out = np.zeros(q.shape[0], dtype=bool)
    norm = rows_norm(q)
    idx = np.flatnonzero(np.isfinite(norm) & (norm > 0.0))
    if idx.size < 3:
        return out
    u = q[idx] / norm[idx, None]

    def angle(i: slice, j: slice) -> FloatArray:
        dot = np.abs(np.einsum("ij,ij->i", u[i], u[j]))
        return 2.0 * np.arccos(np.minimum(dot, 1.0))

    step = angle(slice(None, -1), slice(1, None))  # i to i + 1
    skip = angle(slice(None, -2), slice(2, None))  # i to i + 2
    limit = math.radians(limits.attitude_detour_deg)
    jump = np.zeros(idx.size, dtype=bool)
    jump[1:-1] = step[:-1] + step[1:] - skip > limit
    jump[0] = step[0] - step[1] > limit
    jump[-1] = step[-1] - step[-2] > limit
    out[idx[jump]] = True
    return out


_QUIET = {
    4: (np.uint32, 0x7F800000, 0x007FFFFF, 0x00400000),
    8: (np.uint64, 0x7FF << 52, (1 << 52) - 1, 1 << 51),
}


def quiet_nans(records: np.ndarray) -> None:
    """Make the signalling NaNs of a decoded array quiet, in place, without a float operation.

    A signalling NaN (exponent all ones, quiet bit clear, mantissa not zero) raises the
    floating-point "invalid" exception at its first cast or arithmetic, which numpy reports as
    "invalid value encountered in ...". Setting its quiet bit leaves a NaN that does not.

    Parameters
    ----------
    records : numpy.ndarray
        A structured array (its float32 / float64 fields, also subarray fields) or a float one,
        writeable. float16 fields are left alone (their cast does not signal).
    """
    if records.dtype.names is None:
        fields = [records] if records.dtype.kind == "f" else []
    else:
        fields = [
            records[name] for name in records.dtype.names if records.dtype[name].base.kind == "f"
        ]
    for values in fields:
        spec = _QUIET.get(values.dtype.base.itemsize)
        if spec is None or not values.size:
            continue
        uint, exponent, mantissa, quiet = spec
        bits = values.view(np.dtype(uint).newbyteorder(values.dtype.base.byteorder))
        snan = ((bits & exponent) == exponent) & ((bits & mantissa) != 0) & ((bits & quiet) == 0)
        if snan.any():
            bits[snan] |= uint(quiet)


#: a point sample further than this from the mean of its two neighbours, while they agree, is
#: a shock shorter than the sample period (m/s^2, rad/s)
SPIKE_ACCEL_MPS2 = 3.0 * 9.80665
SPIKE_GYRO_RADPS = np.radians(200.0)


#: on a quiet stream a spike is smaller: beyond SPIKE_NOISE_MULTIPLE times the median deviation
#: of a sample from its neighbours' mean, but never below the floors (m/s^2, rad/s)
SPIKE_NOISE_MULTIPLE = 20.0
SPIKE_FLOOR_ACCEL_MPS2 = 0.5 * 9.80665
SPIKE_FLOOR_GYRO_RADPS = np.radians(20.0)


def isolated_spikes(
    x: FloatArray, threshold: float, floor: float | None = None
) -> NDArray[np.int64]:
    """Rows of ``x`` (n, 3) further from the mean of their neighbours than the threshold, whose
    own difference is less than half that: a one-sample spike, not a step or a manoeuvre.

    The threshold is ``threshold``, or with ``floor`` the smaller of it and
    ``max(floor, SPIKE_NOISE_MULTIPLE * median deviation)``: on a stream whose samples follow
    their neighbours to millimetres per second squared (a simulator's, a still vehicle's), a
    corrupted sample reading 0 where its neighbours read -g is a spike, though under 3 g.
    """
    if x.shape[0] < 3:
        return np.zeros(0, np.int64)
    mean = 0.5 * (x[:-2] + x[2:])
    dev = np.linalg.norm(x[1:-1] - mean, axis=1)
    spread = np.linalg.norm(x[:-2] - x[2:], axis=1)
    if floor is not None:
        typical = float(np.median(dev[np.isfinite(dev)])) if np.isfinite(dev).any() else 0.0
        threshold = min(threshold, max(floor, SPIKE_NOISE_MULTIPLE * typical))
    return np.nonzero((dev > threshold) & (spread < 0.5 * dev))[0] + 1


def despiked(
    accel: FloatArray, gyro: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """Point samples of a decimated IMU stream with one-sample spikes replaced by the mean of
    their neighbours, and the rows replaced.

    A logged point sample holds the sensor's value at one instant; a shock shorter than the
    sample period (a touchdown, a knock) that one sample caught would be integrated as if it
    lasted the whole period: one 25 Hz sample of 5.5 g is a 1.5 m/s velocity error no other
    sensor shows. Its true integral is unknowable from the log; the neighbours' mean is the
    smooth motion around it.
    """
    rows = np.union1d(
        isolated_spikes(accel, SPIKE_ACCEL_MPS2, SPIKE_FLOOR_ACCEL_MPS2),
        isolated_spikes(gyro, SPIKE_GYRO_RADPS, SPIKE_FLOOR_GYRO_RADPS),
    )
    if not rows.size:
        return accel, gyro, rows
    accel, gyro = accel.copy(), gyro.copy()
    for x in (accel, gyro):
        x[rows] = 0.5 * (x[rows - 1] + x[rows + 1])
    return accel, gyro, rows
