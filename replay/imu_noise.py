"""The IMU's white noise as the log shows it, for replaying logs whose datasheet says too little.

A flight controller's logged IMU is not its datasheet's: it is filtered and decimated to 25-50
Hz, and the airframe's vibration aliases into it. The spread of successive-sample differences
measures that noise: with ``d_k = x_k - x_{k-1}``, white noise of per-sample sigma ``s`` gives
``std(d) = s sqrt(2)``, while the vehicle's own motion changes little from one sample to the
next. A robust spread (1.4826 x the median absolute deviation) keeps manoeuvres and spikes
from counting. The density follows the specs' convention ``sigma = density sqrt(rate)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import ImuStream
from replay.specs import SensorSpec

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ImuNoise:
    """White-noise densities per body axis: accel (m/s^2/sqrt(Hz)), gyro (rad/s/sqrt(Hz))."""

    accel_density: FloatArray
    gyro_density: FloatArray


def _density(x: FloatArray, rate_hz: float) -> FloatArray:
    d = np.diff(x, axis=0)
    spread = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return spread / math.sqrt(2.0) / math.sqrt(rate_hz)


def estimate_imu_noise(imu: ImuStream) -> ImuNoise:
    """The white-noise densities the log's IMU samples show (module docstring)."""
    if imu.t.size < 10:
        raise ValueError("too few IMU samples to measure their noise")
    rate = 1.0 / float(np.median(np.diff(imu.t)))
    return ImuNoise(_density(imu.accel_b, rate), _density(imu.gyro_b, rate))


def with_log_noise(spec: SensorSpec, noise: ImuNoise) -> tuple[SensorSpec, str]:
    """``spec`` with its IMU noise densities raised to what the log shows (worst axis), and a
    note of what was changed; a spec already noisier than the log is kept."""
    imu = spec.imu
    accel = max(imu.accel.noise_density, float(noise.accel_density.max()))
    gyro = max(imu.gyro.noise_density, float(noise.gyro_density.max()))
    note = (
        f"IMU noise measured in the log: accel {noise.accel_density.max() / 9.80665e-6:.0f} "
        f"ug/rtHz, gyro {math.degrees(noise.gyro_density.max()):.3g} deg/s/rtHz (spec "
        f"{imu.accel.noise_density / 9.80665e-6:.0f} ug/rtHz, "
        f"{math.degrees(imu.gyro.noise_density):.3g} deg/s/rtHz); the filter uses the larger"
    )
    new_imu = replace(
        imu,
        accel=replace(imu.accel, noise_density=accel),
        gyro=replace(imu.gyro, noise_density=gyro),
    )
    return replace(spec, imu=new_imu), note
