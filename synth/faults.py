"""Sensor faults put into a simulated flight: ``inssynth --fault KIND@TIME[:SIZE[:DURATION]]``.

Each fault changes the sensor streams of a :class:`~replay.flightlog.FlightLog` (never its
truth, except a clock jump, which moves every stamp the logger writes), after the simulation
and before the log is written, so that a replay meets it as it would meet it in a real log.
Directions and draws come from the flight's seed and the fault's place in the list: the same
command gives the same log. TIME is on the flight's clock (s from its start).

===================  =====================================  ========  =========================
KIND                 what                                   SIZE      DURATION
===================  =====================================  ========  =========================
gnss-spike           the fix nearest TIME off by SIZE       m (100)   (one epoch)
                     horizontally, in a drawn direction
gnss-step            fixes from TIME off by SIZE            m (20)    s (to the end)
                     horizontally (a jump that persists)
gnss-velocity        the velocity of the fixes in the span  m/s (5)   s (one epoch)
                     off by SIZE horizontally
gnss-multipath       every fix in the span off by a         m (15)    s (10)
                     Gauss-Markov error (sigma SIZE per
                     axis, tau 2 s; the vertical x 1.5)
baro-spike           the baro sample nearest TIME off by    m (50)    (one sample)
                     SIZE (its pressure as the ISA says)
baro-step            baro from TIME off by SIZE             m (10)    s (to the end)
imu-dropout          IMU samples in the span removed        (none)    s (0.5)
imu-duplicate        SIZE samples from TIME each written    count     (none)
                     twice (same stamp, same values)        (10)
imu-reorder          SIZE pairs of samples from TIME        count     (none)
                     swapped (out of order)                 (10)
accel-saturation     one accelerometer axis reads its full  axis x,   s (0.5)
gyro-saturation      scale (the spec's range, with the      y or z
                     sign of the true reading) in the span  (z)
accel-stuck          one axis repeats its reading at TIME   axis (z)  s (2)
gyro-stuck           through the span
clock-jump           every stamp from TIME on moved by      s (5)     (none)
                     SIZE (negative: back)
===================  =====================================  ========  =========================
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.atmosphere import altitude_from_pressure, pressure_from_altitude
from replay.flightlog import FlightLog, GnssStream, ImuStream
from replay.specs import ImuSpec

FloatArray = NDArray[np.float64]

#: kind -> (default SIZE, default DURATION); None: not taken
DEFAULTS: dict[str, tuple[float | str | None, float | None]] = {
    "gnss-spike": (100.0, None),
    "gnss-step": (20.0, math.inf),
    "gnss-velocity": (5.0, 0.0),
    "gnss-multipath": (15.0, 10.0),
    "baro-spike": (50.0, None),
    "baro-step": (10.0, math.inf),
    "imu-dropout": (None, 0.5),
    "imu-duplicate": (10.0, None),
    "imu-reorder": (10.0, None),
    "accel-saturation": ("z", 0.5),
    "gyro-saturation": ("z", 0.5),
    "accel-stuck": ("z", 2.0),
    "gyro-stuck": ("z", 2.0),
    "clock-jump": (5.0, None),
}
KINDS = tuple(DEFAULTS)
#: the multipath-like error's correlation time, s
MULTIPATH_TAU_S = 2.0
_AXES = {"x": 0, "y": 1, "z": 2}


class FaultError(ValueError):
    """A ``--fault`` that cannot be parsed or applied (says which and why)."""


@dataclass(frozen=True)
class Fault:
    """One fault: kind, time (s), size (its unit, or an axis letter) and duration (s)."""

    kind: str
    t_s: float
    size: float | str | None
    duration_s: float | None

    def text(self) -> str:
        """The fault as ``--fault`` takes it."""
        size = (
            ""
            if self.size is None
            else f"{self.size:g}"
            if isinstance(self.size, float)
            else str(self.size)
        )
        d = self.duration_s
        duration = "" if d is None or math.isinf(d) or d == 0 else f":{d:g}"
        return f"{self.kind}@{self.t_s:g}" + (f":{size}{duration}" if size or duration else "")


def parse_fault(text: str) -> Fault:
    """``KIND@TIME[:SIZE[:DURATION]]`` (module docstring) -> :class:`Fault`, defaults filled.

    Raises
    ------
    FaultError
        An unknown kind, a number that is not one, a size or duration the kind does not take.
    """
    kind, at, rest = text.partition("@")
    kind = kind.strip()
    if kind not in DEFAULTS:
        raise FaultError(f"--fault {text!r}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
    if not at:
        raise FaultError(f"--fault {text!r}: give KIND@TIME[:SIZE[:DURATION]]")
    parts = rest.split(":")
    if len(parts) > 3:
        raise FaultError(f"--fault {text!r}: at most TIME:SIZE:DURATION")
    size_default, duration_default = DEFAULTS[kind]
    t_s = _number(text, "TIME", parts[0])
    if not t_s >= 0:
        raise FaultError(f"--fault {text!r}: TIME must be >= 0 s")
    size: float | str | None = size_default
    if len(parts) > 1 and parts[1] != "":
        if size_default is None:
            raise FaultError(f"--fault {text!r}: {kind} takes no SIZE")
        if isinstance(size_default, str):
            if parts[1] not in _AXES:
                raise FaultError(f"--fault {text!r}: SIZE of {kind} is the axis x, y or z")
            size = parts[1]
        else:
            size = _number(text, "SIZE", parts[1])
            if kind in ("imu-duplicate", "imu-reorder") and not (size >= 1 and size == int(size)):
                raise FaultError(f"--fault {text!r}: SIZE of {kind} is a count >= 1")
    duration = duration_default
    if len(parts) > 2 and parts[2] != "":
        if duration_default is None:
            raise FaultError(f"--fault {text!r}: {kind} takes no DURATION")
        duration = _number(text, "DURATION", parts[2])
        if not duration >= 0:
            raise FaultError(f"--fault {text!r}: DURATION must be >= 0 s")
    return Fault(kind, t_s, size, duration)


def _number(text: str, what: str, value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise FaultError(f"--fault {text!r}: {what} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise FaultError(f"--fault {text!r}: {what} must be finite")
    return x


# --- applying -----------------------------------------------------------------------------


def apply_faults(
    flight: FlightLog, faults: Sequence[Fault], seed: int, imu_spec: ImuSpec
) -> FlightLog:
    """``flight`` with each fault applied in turn (module docstring).

    Parameters
    ----------
    flight : FlightLog
        From :func:`synth.simulate.simulate`.
    faults : sequence of Fault
    seed : int
        The flight's seed: fault k draws from ``default_rng([seed, 0xFA, k])``.
    imu_spec : ImuSpec
        Its ``range`` is what a saturated axis reads.

    Raises
    ------
    FaultError
        A fault outside the flight, or on a stream the flight lacks.
    """
    for k, fault in enumerate(faults):
        rng = np.random.default_rng([seed, 0xFA, k])
        flight = _APPLY[fault.kind](flight, fault, rng, imu_spec)
    return flight


def _window(t: FloatArray, fault: Fault) -> NDArray[np.bool_]:
    """Samples in ``[t_s, t_s + duration)`` (none for a duration of 0 or None)."""
    return (t >= fault.t_s) & (t < fault.t_s + (fault.duration_s or 0.0))


def _nearest(t: FloatArray, fault: Fault) -> NDArray[np.bool_]:
    """The sample nearest ``t_s``."""
    mask = np.zeros(t.size, bool)
    if t.size:
        mask[int(np.argmin(np.abs(t - fault.t_s)))] = True
    return mask


def _span(t: FloatArray, fault: Fault) -> NDArray[np.bool_]:
    """:func:`_window`, or the sample nearest ``t_s`` when the duration is 0 (or None)."""
    return _window(t, fault) if (fault.duration_s or 0.0) > 0 else _nearest(t, fault)


def _check_inside(flight: FlightLog, fault: Fault, t: FloatArray, stream: str) -> None:
    if not t.size or not t[0] <= fault.t_s <= t[-1]:
        where = f"{t[0]:.1f}-{t[-1]:.1f} s" if t.size else "no samples"
        raise FaultError(f"--fault {fault.text()}: TIME is outside the {stream} ({where})")


def _gnss(flight: FlightLog, fault: Fault) -> GnssStream:
    if flight.gnss is None:
        raise FaultError(f"--fault {fault.text()}: the flight has no GNSS")
    _check_inside(flight, fault, flight.gnss.t, "GNSS")
    return flight.gnss


def _horizontal(rng: np.random.Generator, size: float) -> FloatArray:
    """A horizontal NED offset of length ``size`` in a drawn direction, m."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([size * math.cos(a), size * math.sin(a), 0.0])


def _moved(g: GnssStream, rows: NDArray[np.bool_], offset_n: FloatArray) -> GnssStream:
    """``g`` with its fixes at ``rows`` moved by ``offset_n`` ((3,) or (k, 3) NED, m)."""
    d = earth.offset_ned_to_geodetic(g.lat[rows], g.height_m[rows], offset_n)
    lat, lon, h = g.lat.copy(), g.lon.copy(), g.height_m.copy()
    lat[rows] += d[..., 0]
    lon[rows] += d[..., 1]
    h[rows] += d[..., 2]
    return replace(g, lat=lat, lon=lon, height_m=h)


def _gnss_spike(flight, fault, rng, spec):
    g = _gnss(flight, fault)
    rows = _nearest(g.t, fault)
    return replace(flight, gnss=_moved(g, rows, _horizontal(rng, float(fault.size))))


def _gnss_step(flight, fault, rng, spec):
    g = _gnss(flight, fault)
    rows = _window(g.t, fault)
    return replace(flight, gnss=_moved(g, rows, _horizontal(rng, float(fault.size))))


def _gnss_velocity(flight, fault, rng, spec):
    g = _gnss(flight, fault)
    rows = _span(g.t, fault)
    v = g.velocity_n.copy()
    v[rows] += _horizontal(rng, float(fault.size))
    return replace(flight, gnss=replace(g, velocity_n=v))


def _gnss_multipath(flight, fault, rng, spec):
    g = _gnss(flight, fault)
    rows = np.flatnonzero(_span(g.t, fault))
    if not rows.size:
        return flight
    sigma = float(fault.size) * np.array([1.0, 1.0, 1.5])
    t = g.t[rows]
    e = np.zeros((rows.size, 3))
    e[0] = rng.normal(0.0, sigma)
    for i in range(1, rows.size):  # first-order Gauss-Markov at the fixes' spacing
        phi = math.exp(-(t[i] - t[i - 1]) / MULTIPATH_TAU_S)
        e[i] = phi * e[i - 1] + math.sqrt(1.0 - phi * phi) * rng.normal(0.0, sigma)
    mask = np.zeros(g.t.size, bool)
    mask[rows] = True
    return replace(flight, gnss=_moved(g, mask, e))


def _baro(flight, fault, rows_of):
    b = flight.baro
    if b is None:
        raise FaultError(f"--fault {fault.text()}: the flight has no barometer")
    _check_inside(flight, fault, b.t, "barometer")
    rows = rows_of(b.t)
    size = float(fault.size)
    out = {}
    if b.pressure_pa is not None:
        p = b.pressure_pa.copy()
        p[rows] = pressure_from_altitude(altitude_from_pressure(p[rows]) + size)
        out["pressure_pa"] = p
    if b.altitude_m is not None:
        h = b.altitude_m.copy()
        h[rows] += size
        out["altitude_m"] = h
    return replace(flight, baro=replace(b, **out))


def _baro_spike(flight, fault, rng, spec):
    return _baro(flight, fault, lambda t: _nearest(t, fault))


def _baro_step(flight, fault, rng, spec):
    return _baro(flight, fault, lambda t: _window(t, fault))


def _imu(flight: FlightLog, fault: Fault) -> ImuStream:
    if flight.imu is None:
        raise FaultError(f"--fault {fault.text()}: the flight has no IMU")
    _check_inside(flight, fault, flight.imu.t, "IMU")
    return flight.imu


def _imu_rows(imu: ImuStream, index: NDArray[np.int64]) -> ImuStream:
    """The IMU's samples in the order ``index`` (rows may repeat or go missing)."""
    cols = {
        name: getattr(imu, name)[index]
        for name in ("t", "gyro_b", "accel_b", "clipped", "covered_s")
        if getattr(imu, name) is not None
    }
    return replace(imu, **cols)


def _imu_dropout(flight, fault, rng, spec):
    imu = _imu(flight, fault)
    keep = ~_window(imu.t, fault)
    return replace(flight, imu=_imu_rows(imu, np.flatnonzero(keep)))


def _first_rows(imu: ImuStream, fault: Fault, count: int) -> NDArray[np.int64]:
    k0 = int(np.searchsorted(imu.t, fault.t_s))
    return np.arange(k0, min(imu.t.size, k0 + count))


def _imu_duplicate(flight, fault, rng, spec):
    imu = _imu(flight, fault)
    rows = _first_rows(imu, fault, int(fault.size))
    index = np.sort(np.concatenate([np.arange(imu.t.size), rows]), kind="stable")
    return replace(flight, imu=_imu_rows(imu, index))


def _imu_reorder(flight, fault, rng, spec):
    imu = _imu(flight, fault)
    rows = _first_rows(imu, fault, 2 * int(fault.size))
    index = np.arange(imu.t.size)
    pairs = rows[: rows.size // 2 * 2].reshape(-1, 2)
    index[pairs[:, 0]], index[pairs[:, 1]] = pairs[:, 1], pairs[:, 0]
    return replace(flight, imu=_imu_rows(imu, index))


def _axis_fault(flight, fault, sensor: str, stuck: bool, spec: ImuSpec):
    imu = _imu(flight, fault)
    axis = _AXES[str(fault.size)]
    field = "accel_b" if sensor == "accel" else "gyro_b"
    values = getattr(imu, field).copy()
    rows = _window(imu.t, fault)
    if stuck:
        values[rows, axis] = values[int(np.searchsorted(imu.t, fault.t_s)), axis]
    else:
        full = (spec.accel if sensor == "accel" else spec.gyro).range
        if not math.isfinite(full):
            raise FaultError(f"--fault {fault.text()}: the spec gives no {sensor} range")
        values[rows, axis] = np.where(values[rows, axis] < 0, -full, full)
    return replace(flight, imu=replace(imu, **{field: values}))


def _accel_saturation(flight, fault, rng, spec):
    return _axis_fault(flight, fault, "accel", False, spec)


def _gyro_saturation(flight, fault, rng, spec):
    return _axis_fault(flight, fault, "gyro", False, spec)


def _accel_stuck(flight, fault, rng, spec):
    return _axis_fault(flight, fault, "accel", True, spec)


def _gyro_stuck(flight, fault, rng, spec):
    return _axis_fault(flight, fault, "gyro", True, spec)


def _clock_jump(flight, fault, rng, spec):
    shift = float(fault.size)
    moved = {}
    for name, stream in flight.streams().items():
        t = stream.t.copy()
        t[t >= fault.t_s] += shift
        moved[name] = replace(stream, t=t)
    return replace(flight, **moved)


_APPLY = {
    "gnss-spike": _gnss_spike,
    "gnss-step": _gnss_step,
    "gnss-velocity": _gnss_velocity,
    "gnss-multipath": _gnss_multipath,
    "baro-spike": _baro_spike,
    "baro-step": _baro_step,
    "imu-dropout": _imu_dropout,
    "imu-duplicate": _imu_duplicate,
    "imu-reorder": _imu_reorder,
    "accel-saturation": _accel_saturation,
    "gyro-saturation": _gyro_saturation,
    "accel-stuck": _accel_stuck,
    "gyro-stuck": _gyro_stuck,
    "clock-jump": _clock_jump,
}
assert set(_APPLY) == set(DEFAULTS)
