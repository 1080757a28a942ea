"""Sensor models (paper eqs. 1-5): IMU, barometer, GNSS and magnetometer outputs from truth.

Each error source has its own random stream, spawned in a fixed order from the run's seed, so a
seed fixes every error whatever the outages, the duration cut or the output format.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import atmosphere, earth
from replay.flightlog import FIX_3D, FIX_NONE, BaroStream, GnssStream, ImuStream, MagStream
from replay.specs import BaroSpec, GnssSpec, ImuSpec, MagSpec
from synth.noise import constant, gauss_markov, white

FloatArray = NDArray[np.float64]

#: names of the random streams, in spawn order (appending is safe; reordering changes every run)
STREAMS = (
    "accel_bias",
    "accel_drift",
    "accel_noise",
    "gyro_bias",
    "gyro_drift",
    "gyro_noise",
    "baro_dynamic",
    "baro_noise",
    "gnss_sv",
    "gnss_position_gm",
    "gnss_velocity_sys",
    "gnss_velocity_gm",
    "mag_hard_iron",
    "mag_hard_iron_drift",
    "mag_noise",
)


def random_streams(seed: int) -> dict[str, np.random.Generator]:
    """One independent generator per error source, from one seed."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {
        name: np.random.default_rng(child) for name, child in zip(STREAMS, children, strict=True)
    }


@dataclass(frozen=True)
class ImuErrors:
    """True IMU error states at the IMU samples (body FRD)."""

    accel_bias_b: FloatArray  # (3,)
    accel_drift_b: FloatArray  # (n, 3)
    gyro_bias_b: FloatArray  # (3,)
    gyro_drift_b: FloatArray  # (n, 3)


def imu_measurements(
    rng: dict[str, np.random.Generator],
    t: FloatArray,
    gyro_true_b: FloatArray,
    accel_true_b: FloatArray,
    spec: ImuSpec,
) -> tuple[ImuStream, ImuErrors]:
    """Add bias, Gauss-Markov drift and white noise to ideal interval-average IMU samples,
    clipped at the spec's full scale.

    Parameters
    ----------
    rng : dict of Generator
        From :func:`random_streams`.
    t : (n,) float64
        Sample stamps (interval ends), s.
    gyro_true_b, accel_true_b : (n, 3) float64
        Ideal outputs, rad/s and m/s^2.
    spec : ImuSpec
    """
    n = t.size
    rate = spec.rate_hz
    accel_bias = constant(rng["accel_bias"], spec.accel.bias_sigma, spec.bias_mode)
    gyro_bias = constant(rng["gyro_bias"], spec.gyro.bias_sigma, spec.bias_mode)
    accel_drift = gauss_markov(rng["accel_drift"], t, spec.accel.drift, 3)
    gyro_drift = gauss_markov(rng["gyro_drift"], t, spec.gyro.drift, 3)
    accel = (
        accel_true_b
        + accel_bias
        + accel_drift
        + white(rng["accel_noise"], n, spec.accel.noise_sigma(rate), 3)
    )
    gyro = (
        gyro_true_b
        + gyro_bias
        + gyro_drift
        + white(rng["gyro_noise"], n, spec.gyro.noise_sigma(rate), 3)
    )
    # a sensor reads no more than its full scale
    accel = np.clip(accel, -spec.accel.range, spec.accel.range)
    gyro = np.clip(gyro, -spec.gyro.range, spec.gyro.range)
    stream = ImuStream(t=t, gyro_b=gyro, accel_b=accel, sample_kind="interval_average")
    return stream, ImuErrors(accel_bias, accel_drift, gyro_bias, gyro_drift)


def baro_measurements(
    rng: dict[str, np.random.Generator], t: FloatArray, height_msl_true: FloatArray, spec: BaroSpec
) -> tuple[BaroStream, FloatArray]:
    """Static pressure from the ISA at the true altitude plus the dynamic error and white noise.

    ``pressure = ISA(H_true + dH_dyn + white)``, so that ``ISA^-1(pressure)`` is the paper's
    ``H_baro`` (eq. 4). Returns the stream and the true dynamic error ``dH_dyn`` (m) per sample.
    """
    dynamic = gauss_markov(rng["baro_dynamic"], t, spec.dynamic_error)[:, 0]
    noise = white(rng["baro_noise"], t.size, spec.noise_sigma_m)[:, 0]
    pressure = atmosphere.pressure_from_altitude(height_msl_true + dynamic + noise)
    return BaroStream(t=t, pressure_pa=pressure, altitude_datum="isa_msl"), dynamic


def outage_mask(t: FloatArray, outages: Sequence[tuple[float, float]]) -> NDArray[np.bool_]:
    """True where ``t`` lies in an outage window ``[start, end)``."""
    mask = np.zeros(t.shape, dtype=bool)
    for start, end in outages:
        mask |= (t >= start) & (t < end)
    return mask


def gnss_measurements(
    rng: dict[str, np.random.Generator],
    t: FloatArray,
    lat: FloatArray,
    lon: FloatArray,
    height_ell: FloatArray,
    velocity_n: FloatArray,
    spec: GnssSpec,
    outages: Sequence[tuple[float, float]] = (),
) -> tuple[GnssStream, FloatArray, FloatArray]:
    """GNSS fixes: truth plus satellite-segment and Gauss-Markov errors, per NED axis.

    During an outage the receiver keeps reporting at its rate with ``fix = FIX_NONE`` and NaN
    position and velocity. Returns the stream and the true position (m, NED) and velocity (m/s)
    errors per epoch, shapes ``(n, 3)``.
    """
    n = t.size
    sv_draw = white(rng["gnss_sv"], n, spec.position_sv_sigma_m, 3)
    sv = sv_draw if spec.position_sv_mode == "epoch" else np.broadcast_to(sv_draw[0], (n, 3))
    pos_err = sv + gauss_markov(rng["gnss_position_gm"], t, spec.position_gm, 3)
    vel_err = constant(rng["gnss_velocity_sys"], spec.velocity_sys_sigma_mps) + gauss_markov(
        rng["gnss_velocity_gm"], t, spec.velocity_gm, 3
    )
    d_geo = earth.offset_ned_to_geodetic(lat, height_ell, pos_err)
    lost = outage_mask(t, outages)
    nan_if_lost = np.where(lost, np.nan, 1.0)
    stream = GnssStream(
        t=t,
        lat=(lat + d_geo[:, 0]) * nan_if_lost,
        lon=(lon + d_geo[:, 1]) * nan_if_lost,
        height_m=(height_ell + d_geo[:, 2]) * nan_if_lost,
        velocity_n=(velocity_n + vel_err) * nan_if_lost[:, None],
        fix=np.where(lost, FIX_NONE, FIX_3D).astype(np.int8),
        h_acc_m=np.where(lost, np.nan, spec.position_sigma_m),
        v_acc_m=np.where(lost, np.nan, spec.position_sigma_m),
        speed_acc_mps=np.where(lost, np.nan, spec.velocity_sigma_mps),
        height_datum="ellipsoid",
        latency_s=0.0,
    )
    return stream, pos_err, vel_err


def mag_measurements(
    rng: dict[str, np.random.Generator],
    t: FloatArray,
    mat_nb: FloatArray,
    field_n: FloatArray,
    spec: MagSpec,
) -> tuple[MagStream, FloatArray, FloatArray]:
    """Magnetometer samples: the body field plus hard iron (drawn per run), its drift and noise.

    ``field_b = mat_nb' field_n + hard_iron_b + drift_b + white``. Each term has its own random
    stream (``mag_hard_iron``, ``mag_hard_iron_drift``, ``mag_noise``), so the magnetometer
    changes no other sensor's draws.

    Parameters
    ----------
    rng : dict of Generator
        From :func:`random_streams`.
    t : (n,) float64
        Sample times, s (point samples).
    mat_nb : (n, 3, 3) float64
        True attitude at ``t`` (body FRD to NED).
    field_n : (n, 3) float64
        Earth field at the true position, NED, T.
    spec : MagSpec

    Returns
    -------
    MagStream
        ``field_b`` in T.
    (3,) float64
        The hard iron drawn for the run, body FRD, T.
    (n, 3) float64
        The hard-iron drift per sample (zeros without one), body FRD, T.
    """
    n = t.size
    hard_iron = constant(rng["mag_hard_iron"], spec.hard_iron_sigma)
    drift = (
        np.zeros((n, 3))
        if spec.hard_iron_drift is None
        else gauss_markov(rng["mag_hard_iron_drift"], t, spec.hard_iron_drift, 3)
    )
    field_b = np.einsum("nji,nj->ni", mat_nb, field_n)  # mat_nb' @ field_n per sample
    noise = white(rng["mag_noise"], n, spec.noise_sigma, 3)
    return MagStream(t=t, field_b=field_b + hard_iron + drift + noise), hard_iron, drift
