"""IMU axes that saturate or stick: found against the sensor's range and noise in the spec.

* **Saturated**: a sample whose axis reads at least :data:`SATURATION_FRACTION` of the spec's
  full scale (``InertialSensorSpec.range``). The true value is beyond it, by an unknown amount.
* **Stuck**: an axis that repeats exactly the same value for :data:`STUCK_MIN_S` or longer (and
  at least :data:`STUCK_MIN_SAMPLES` samples), where the spec's white noise per sample is not
  zero. With noise of sigma per sample the chance of two equal float readings in a row is
  nil unless the sensor (or its driver) no longer updates. Not checked (:func:`resolved`): a
  noise-free spec (``ideal``), an axis whose readings mostly repeat (a noise-free simulator
  such as ArduPilot's SITL), and one quantized about as coarsely as its noise (a telemetry
  stream in mg and mrad/s, where tens of equal readings in a row happen by chance); the notes
  name the axes not checked.

What the replay does with them (``replay.pipeline``, :meth:`ImuHealth.repaired`): a saturated
reading is replaced by the interpolation of its unsaturated neighbours, and the loose filter
takes the affected samples' increments as uncertain (``replay.loose.Shocks``): by the
difference of the reading and its replacement, and at least :data:`FAULT_ACCEL_SIGMA_MPS2` (the
clipping accelerometer noise PX4's EKF2 uses) or :data:`FAULT_GYRO_SIGMA_RADPS` a sample, 1-sigma
per axis. Both schemes integrate the repaired stream; the notes and every scheme's verdict name
the axes, samples and spans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import ImuStream
from replay.loose import CLIPPED_ACCEL_SIGMA_MPS2, Shocks
from replay.specs import ImuSpec
from replay.timebase import merge_spans, true_runs

FloatArray = NDArray[np.float64]

#: a reading at this fraction of the full scale or beyond counts as saturated
SATURATION_FRACTION = 0.999
#: an axis repeating one value this long (and this many samples) is stuck, s
STUCK_MIN_S = 0.1
STUCK_MIN_SAMPLES = 10
#: an axis is judged for sticking only where its typical step between readings is this many
#: quanta (its smallest step) or more: a stream quantized about as coarsely as its noise (a
#: telemetry RAW_IMU in mg and mrad/s) repeats readings by chance, for tens of samples
STUCK_RESOLUTION = 4.0
_SAMPLE = 100_000
#: the uncertainty the loose filter takes for a faulty sample, 1-sigma per axis
FAULT_ACCEL_SIGMA_MPS2 = CLIPPED_ACCEL_SIGMA_MPS2
FAULT_GYRO_SIGMA_RADPS = math.radians(30.0)
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class AxisFault:
    """One sensor axis's faulty samples.

    Attributes
    ----------
    sensor : {"accel", "gyro"}
    axis : {"x", "y", "z"}
    kind : {"saturated", "stuck"}
    rows : (k,) int64
        The samples, indices into the stream.
    spans : list of (float, float)
        Their times, merged where under 1 s apart, s.
    """

    sensor: str
    axis: str
    kind: str
    rows: NDArray[np.int64]
    spans: list[tuple[float, float]]

    def text(self) -> str:
        where = ", ".join(f"{a:.2f}-{b:.2f}" for a, b in self.spans[:4])
        more = " ..." if len(self.spans) > 4 else ""
        return (
            f"{self.sensor} {self.axis} {self.kind} in {self.rows.size} "
            f"sample{'' if self.rows.size == 1 else 's'} ({where}{more} s)"
        )


@dataclass(frozen=True)
class ImuHealth:
    """The faults found in one IMU stream (empty: none), and the axes not checked for
    sticking because their readings do not resolve their noise (:func:`resolved`)."""

    faults: tuple[AxisFault, ...]
    unjudged: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.faults)

    def text(self) -> str:
        """One line naming every faulty axis, its samples and spans."""
        return "; ".join(f.text() for f in self.faults)

    def counts(self) -> dict[str, int]:
        """Samples per ``"<sensor> <axis> <kind>"``."""
        return {f"{f.sensor} {f.axis} {f.kind}": int(f.rows.size) for f in self.faults}

    def repaired(self, imu: ImuStream) -> tuple[ImuStream, Shocks | None]:
        """The stream with its saturated readings replaced, and the uncertainty the loose
        filter takes for every faulty sample (module docstring).

        A saturated axis reads the interpolation between the nearest readings on either side
        that are not saturated (held at either end): the true value lies somewhere between
        that and the full-scale reading, so the sample's 1-sigma is the larger of their
        difference and the fault floor (:data:`FAULT_ACCEL_SIGMA_MPS2`,
        :data:`FAULT_GYRO_SIGMA_RADPS`), times the sample period, as a velocity (attitude)
        step. A stuck axis keeps its readings, with the floor.
        """
        if not self.faults:
            return imu, None
        t = imu.t
        n = t.size
        values = {"accel": imu.accel_b.copy(), "gyro": imu.gyro_b.copy()}
        var = {"accel": np.zeros(n), "gyro": np.zeros(n)}
        dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if n > 1 else 0.0))
        floor = {"accel": FAULT_ACCEL_SIGMA_MPS2, "gyro": FAULT_GYRO_SIGMA_RADPS}
        for f in self.faults:
            x = values[f.sensor][:, AXES.index(f.axis)]
            sigma = np.full(f.rows.size, floor[f.sensor])
            if f.kind == "saturated":
                good = np.ones(n, bool)
                good[f.rows] = False
                if good.any():
                    between = np.interp(t[f.rows], t[good], x[good])
                    sigma = np.maximum(sigma, np.abs(x[f.rows] - between))
                    x[f.rows] = between
            var[f.sensor][f.rows] += (sigma * dt[f.rows]) ** 2
        rows = np.flatnonzero((var["accel"] > 0) | (var["gyro"] > 0))
        fixed = replace(imu, accel_b=values["accel"], gyro_b=values["gyro"])
        return fixed, Shocks(np.asarray(t[rows], float), var["accel"][rows], var["gyro"][rows])


def _spans(t: FloatArray, rows: NDArray[np.int64]) -> list[tuple[float, float]]:
    return merge_spans(t[rows], t[rows], 1.0)


def resolved(x: FloatArray) -> bool:
    """Whether an axis's readings resolve its noise: most consecutive readings differ, and
    by a typical step (the median) of :data:`STUCK_RESOLUTION` quanta or more (the quantum:
    the smallest step). Estimated on up to :data:`_SAMPLE` steps spread over the stream."""
    d = np.abs(np.diff(x[:: max(1, x.size // _SAMPLE)]))
    moving = d[d > 0]
    if 2 * moving.size <= d.size:
        return False
    return bool(np.median(d) >= STUCK_RESOLUTION * moving.min())


def stuck_rows(t: FloatArray, x: FloatArray) -> NDArray[np.int64]:
    """Samples of one axis ``x`` (n,) inside runs of exactly repeated values lasting at least
    :data:`STUCK_MIN_S` and :data:`STUCK_MIN_SAMPLES` samples (on an axis :func:`resolved`)."""
    if x.size < STUCK_MIN_SAMPLES:
        return np.zeros(0, np.int64)
    same = x[1:] == x[:-1]  # sample k+1 repeats sample k
    if not np.any(same):
        return np.zeros(0, np.int64)
    starts, ends = true_runs(same)
    out = []
    for a, b in zip(starts, ends, strict=True):  # samples a .. b are equal
        if b - a + 1 >= STUCK_MIN_SAMPLES and t[b] - t[a] >= STUCK_MIN_S:
            out.append(np.arange(a, b + 1))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def imu_health(imu: ImuStream, spec: ImuSpec) -> ImuHealth:
    """Saturated and stuck axes of ``imu`` against ``spec`` (module docstring).

    Parameters
    ----------
    imu : ImuStream
    spec : ImuSpec
        Its ``accel`` / ``gyro`` ``range`` (full scale) and white noise.
    """
    faults, unjudged = [], []
    rate = spec.rate_hz
    for sensor, values, triad in (
        ("accel", imu.accel_b, spec.accel),
        ("gyro", imu.gyro_b, spec.gyro),
    ):
        for i, axis in enumerate(AXES):
            x = values[:, i]
            saturated = np.zeros(x.size, bool)
            if math.isfinite(triad.range):
                saturated = np.abs(x) >= SATURATION_FRACTION * triad.range
                if saturated.any():
                    rows = np.flatnonzero(saturated)
                    faults.append(AxisFault(sensor, axis, "saturated", rows, _spans(imu.t, rows)))
            if triad.noise_sigma(rate) > 0 and not resolved(x):
                unjudged.append(f"{sensor} {axis}")
            elif triad.noise_sigma(rate) > 0:
                rows = stuck_rows(imu.t, x)
                rows = rows[~saturated[rows]]  # a reading held at full scale is saturated
                if rows.size:
                    faults.append(AxisFault(sensor, axis, "stuck", rows, _spans(imu.t, rows)))
    return ImuHealth(tuple(faults), tuple(unjudged))
