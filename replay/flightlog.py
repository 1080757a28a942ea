"""One model of a flight: typed, columnar streams on one clock.

Every stream is a frozen dataclass of numpy arrays sharing a time column ``t`` (float64 seconds of
vehicle time since boot, increasing). Readers build these from files; the synthesizer builds them
from a scenario; the filters see nothing else. There is no Python object per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

SampleKind = Literal["interval_average", "point"]
HeightDatum = Literal["ellipsoid", "msl"]

#: GNSS fix types, as MAVLink GPS_FIX_TYPE numbers them
FIX_NONE, FIX_2D, FIX_3D = 1, 2, 3


def _check(name: str, t: FloatArray, columns: dict[str, tuple[np.ndarray, int]]) -> None:
    """Validate a stream: 1-D float64 time, every column ``(n,)`` or ``(n, width)``."""
    if t.ndim != 1 or t.dtype != np.float64:
        raise ValueError(f"{name}.t must be a 1-D float64 array, got {t.dtype} {t.shape}")
    for col, (arr, width) in columns.items():
        want = (t.shape[0],) if width == 0 else (t.shape[0], width)
        if arr.shape != want:
            raise ValueError(f"{name}.{col} has shape {arr.shape}, expected {want}")


@dataclass(frozen=True)
class ImuStream:
    """Strapdown IMU samples in body FRD.

    Attributes
    ----------
    t : (n,) float64
        Sample time stamps, s. For interval averages, the end of the interval.
    gyro_b : (n, 3) float64
        Angular rate of the body with respect to inertial space, rad/s.
    accel_b : (n, 3) float64
        Specific force, m/s^2 (reads about -g on the down axis when level and still).
    sample_kind : {"interval_average", "point"}
        Whether a sample is ``delta / dt`` over the preceding interval or a point sample.
    clipped : (n,) bool or None
        The accelerometer clipped in the sample's interval, as the autopilot counted it (PX4's
        ``accelerometer_clipping``); None where the log does not say.
    covered_s : (n,) float64 or None
        For interval averages, the part of the interval the average covers, s (PX4's
        ``accelerometer_integral_dt``: a logger that keeps one sample in k of the sensor's
        averages only the last one); None where it is the whole interval.
    """

    t: FloatArray
    gyro_b: FloatArray
    accel_b: FloatArray
    sample_kind: SampleKind = "point"
    clipped: NDArray[np.bool_] | None = None
    covered_s: FloatArray | None = None

    def __post_init__(self) -> None:
        _check("imu", self.t, {"gyro_b": (self.gyro_b, 3), "accel_b": (self.accel_b, 3)})


@dataclass(frozen=True)
class BaroStream:
    """Barometer: static pressure and/or an altitude with its datum.

    Attributes
    ----------
    t : (n,) float64
    pressure_pa : (n,) float64 or None
        Static pressure, Pa.
    altitude_m : (n,) float64 or None
        Altitude, m, relative to ``altitude_datum``.
    altitude_datum : str
        ``"isa_msl"`` (standard-atmosphere pressure altitude) or ``"arming"`` (relative to the
        ground at arming, as DataFlash ``BARO.Alt``).
    """

    t: FloatArray
    pressure_pa: FloatArray | None = None
    altitude_m: FloatArray | None = None
    altitude_datum: str = "isa_msl"

    def __post_init__(self) -> None:
        cols = {}
        if self.pressure_pa is not None:
            cols["pressure_pa"] = (self.pressure_pa, 0)
        if self.altitude_m is not None:
            cols["altitude_m"] = (self.altitude_m, 0)
        if not cols:
            raise ValueError("baro needs pressure_pa or altitude_m")
        _check("baro", self.t, cols)


@dataclass(frozen=True)
class GnssStream:
    """GNSS receiver solutions. Position and velocity are NaN where ``fix < FIX_3D`` says so.

    Attributes
    ----------
    t : (n,) float64
        Time of validity on the vehicle clock, s.
    lat, lon : (n,) float64
        Geodetic latitude and longitude, rad.
    height_m : (n,) float64
        Height, m, above ``height_datum`` (``"ellipsoid"`` or ``"msl"``).
    velocity_n : (n, 3) float64
        NED velocity, m/s (NaN where the log has none).
    fix : (n,) int8
        Fix type, numbered as MAVLink ``GPS_FIX_TYPE`` (1 no fix, 2 2D, 3 3D).
    h_acc_m, v_acc_m, speed_acc_mps : (n,) float64
        Reported 1-sigma accuracies (NaN where not reported).
    latency_s : float or None
        Receiver latency stated by the log, s.
    """

    t: FloatArray
    lat: FloatArray
    lon: FloatArray
    height_m: FloatArray
    velocity_n: FloatArray
    fix: NDArray[np.int8]
    h_acc_m: FloatArray
    v_acc_m: FloatArray
    speed_acc_mps: FloatArray
    height_datum: HeightDatum = "ellipsoid"
    latency_s: float | None = None

    def __post_init__(self) -> None:
        cols = {
            name: (getattr(self, name), 0)
            for name in ("lat", "lon", "height_m", "fix", "h_acc_m", "v_acc_m", "speed_acc_mps")
        }
        cols["velocity_n"] = (self.velocity_n, 3)
        _check("gnss", self.t, cols)


@dataclass(frozen=True)
class NavStream:
    """A navigation solution or truth: geodetic position, NED velocity, attitude ``quat_nb``.

    Attributes
    ----------
    t : (n,) float64
    lat, lon : (n,) float64
        rad.
    height_m : (n,) float64
        m above ``height_datum``.
    velocity_n : (n, 3) float64
        m/s.
    quat_nb : (n, 4) float64
        Body FRD -> NED, scalar first.
    """

    t: FloatArray
    lat: FloatArray
    lon: FloatArray
    height_m: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    height_datum: HeightDatum = "ellipsoid"

    def __post_init__(self) -> None:
        cols = {name: (getattr(self, name), 0) for name in ("lat", "lon", "height_m")}
        cols |= {"velocity_n": (self.velocity_n, 3), "quat_nb": (self.quat_nb, 4)}
        _check("nav", self.t, cols)

    def rows(self, index: NDArray[np.bool_] | NDArray[np.int64]) -> NavStream:
        """The rows selected by a boolean mask or an index array, as a NavStream."""
        return NavStream(
            t=self.t[index],
            lat=self.lat[index],
            lon=self.lon[index],
            height_m=self.height_m[index],
            velocity_n=self.velocity_n[index],
            quat_nb=self.quat_nb[index],
            height_datum=self.height_datum,
        )


@dataclass(frozen=True)
class SensorErrorStream:
    """True sensor error states of a simulated flight, in body FRD (m/s^2, rad/s, m)."""

    t: FloatArray
    accel_bias_b: FloatArray
    accel_drift_b: FloatArray
    gyro_bias_b: FloatArray
    gyro_drift_b: FloatArray
    baro_dynamic_error_m: FloatArray

    def __post_init__(self) -> None:
        cols = {f.name: (getattr(self, f.name), 3) for f in fields(self) if f.name.endswith("_b")}
        cols["baro_dynamic_error_m"] = (self.baro_dynamic_error_m, 0)
        _check("sensor_errors", self.t, cols)


@dataclass(frozen=True)
class MagStream:
    """Magnetometer: field in body FRD, tesla."""

    t: FloatArray
    field_b: FloatArray

    def __post_init__(self) -> None:
        _check("mag", self.t, {"field_b": (self.field_b, 3)})


#: stream names of a FlightLog, in the order they are reported
STREAM_NAMES = ("imu", "baro", "gnss", "mag", "reference", "truth", "sensor_errors")


@dataclass(frozen=True)
class FlightLog:
    """All streams of one flight; absent streams are None.

    ``metadata`` holds what is known about the source: ``source`` (file), ``format``,
    ``vehicle``, ``firmware``, ``generator`` / ``seed`` / ``scenario`` for synthetic logs,
    ``geoid_undulation_m``, ``outages_s``, ``clock`` (how times were put on the vehicle clock),
    ``selected`` (which instance or topic each stream came from) and ``skipped``
    (``{stream: {reason: count}}`` of records dropped while reading).
    """

    imu: ImuStream | None = None
    baro: BaroStream | None = None
    gnss: GnssStream | None = None
    truth: NavStream | None = None
    sensor_errors: SensorErrorStream | None = None
    reference: NavStream | None = None
    mag: MagStream | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def streams(self) -> dict[str, Any]:
        """The streams present, by name, in :data:`STREAM_NAMES` order."""
        return {n: getattr(self, n) for n in STREAM_NAMES if getattr(self, n) is not None}

    def between(self, t0: float, t1: float) -> FlightLog:
        """The log cut to ``t0 <= t <= t1`` s (every stream; metadata kept). A stream in time
        order is cut as views into its arrays (no copy), any other by a mask."""
        cut: dict[str, Any] = {}
        for name, stream in self.streams().items():
            keep: slice | NDArray[np.bool_]
            if stream.t.size < 2 or bool(np.all(stream.t[1:] >= stream.t[:-1])):
                i0 = int(np.searchsorted(stream.t, t0, side="left"))
                keep = slice(i0, int(np.searchsorted(stream.t, t1, side="right")))
            else:
                keep = (stream.t >= t0) & (stream.t <= t1)
            columns = {
                f.name: getattr(stream, f.name)[keep]
                for f in fields(stream)
                if isinstance(getattr(stream, f.name), np.ndarray)
                and getattr(stream, f.name).shape[:1] == stream.t.shape
            }
            cut[name] = replace(stream, **columns)
        return replace(self, **cut)


def usable_epochs(gnss: GnssStream | None) -> NDArray[np.bool_]:
    """The GNSS epochs the schemes may use, (n,) bool: a 3-D fix with a finite latitude and
    longitude. The height and each velocity component are used where they are finite (a
    GPS_RAW_INT has no vertical velocity, some receivers no velocity at all). The one
    definition: the usability check, the start, both schemes and the GNSS reference all take it
    from here."""
    if gnss is None:
        return np.zeros(0, bool)
    return (gnss.fix >= FIX_3D) & np.isfinite(gnss.lat) & np.isfinite(gnss.lon)
