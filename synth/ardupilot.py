"""The ArduPilot view of a simulated flight: what an ArduPilot vehicle would log and stream.

:func:`autopilot_view` turns a :class:`~replay.flightlog.FlightLog` of
:func:`synth.simulate.simulate` into a :class:`~replay.formats.dataflash_write.AutopilotLog`,
which :func:`~replay.formats.dataflash_write.write_dataflash` writes as a ``.bin`` and
:func:`~replay.formats.tlog.write_tlog_ardupilot` as telemetry. What it assumes and states:

* **IMU.** The simulator's samples are interval averages of the rate and specific force over
  ``((k-1)/f, k/f]``; they are taken as the sensor's rate samples at ``k / f`` (half a sample,
  1.25 ms at 400 Hz, earlier than their centre). ArduPilot runs a two-pole low-pass
  (``LowPassFilter2p``, INS_GYRO_FILTER / INS_ACCEL_FILTER = 20 Hz) at the sensor rate and logs
  the latest filtered value: :func:`lowpass2p` at the native rate ``f``, then every
  ``f / imu_rate_hz``-th sample (point samples, not averages). ``f`` must be a multiple of the
  log rate, and the filter starts in its steady state on the first sample.
* **GNSS.** Fixes are valid at their stamps; they are logged ``GPS_DELAY_MS`` later (the delay
  ArduPilot takes out again). A lever arm ``GPS_POS1_*`` moves the fixes to the antenna.
* **Baro.** ``Alt`` is the ISA altitude of the pressure less that of the first sample (the ground
  at arming); the temperature is the ISA's at that altitude.
* **Magnetometer.** ``flight.mag`` (when present) is the field after calibration: the Earth's,
  the residual hard iron the calibration left (the spec's, drawn per run) and noise. The raw
  sensor read that plus the vehicle's iron (:attr:`ArdupilotConfig.hard_iron_b_t`); ArduPilot
  takes it out with COMPASS_OFS = minus it and logs the corrected field, which is therefore the
  simulated one (as on real logs, where MAG has the offsets applied).
* **The estimate** (XKF1, POS, ATTITUDE, GLOBAL_POSITION_INT) is the truth plus a stated constant
  error (:attr:`ArdupilotConfig.attitude_error_deg` ...), with the AHRS trim taken out of roll and
  pitch as ArduPilot's EKF does (``euler - trim``). Before ``align_s`` it is unaligned: yaw 0,
  roll and pitch frozen at their first values, velocity 0, no position, and the EKF origin
  is set at ``align_s`` (ORGN, "origin set").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter, lfilter_zi

from replay import atmosphere, earth
from replay.flightlog import (
    FIX_3D,
    BaroStream,
    FlightLog,
    GnssStream,
    ImuStream,
    MagStream,
    NavStream,
)
from replay.formats.dataflash_write import AutopilotLog
from replay.rotation import euler_from_quat, mat_from_quat, quat_from_euler

FloatArray = NDArray[np.float64]
MAV_TYPE_FIXED_WING, MAV_TYPE_QUADROTOR = 1, 2
IMU_RATE_RANGE_HZ = (25.0, 400.0)
FIRMWARE = {
    "copter": "ArduCopter V4.5.0 (insreplay synth)",
    "plane": "ArduPlane V4.5.0 (insreplay synth)",
}
FIRMWARE_3X = {
    "copter": "APM:Copter V3.6.0 (insreplay synth)",
    "plane": "APM:Plane V3.9.0 (insreplay synth)",
}


@dataclass(frozen=True)
class ArdupilotConfig:
    """How the autopilot sees the flight (defaults are stated, not fitted to a vehicle).

    Attributes
    ----------
    imu_rate_hz : float or None
        IMU log rate, Hz (25 to 400; a divisor of the simulated rate). None: the simulated rate.
    filter_hz : float
        INS_GYRO_FILTER / INS_ACCEL_FILTER, Hz.
    trim_rad : (float, float)
        AHRS_TRIM_X, AHRS_TRIM_Y, rad: board roll / pitch that the autopilot calls level.
    gps_delay_ms : float
        GPS_DELAY_MS: fixes are logged this long after their time of validity.
    gps_lever_arm_b_m : (float, float, float)
        GPS_POS1_X/Y/Z: antenna position in body FRD from the IMU, m.
    align_s : float
        Time of the EKF's tilt alignment and origin, s.
    attitude_error_deg, position_error_m, velocity_error_mps : (3,) floats
        The estimate's constant error: roll, pitch, yaw (deg); N, E, D (m); N, E, D (m/s).
    hard_iron_b_t : (3,) floats or None
        The vehicle's raw hard iron that the compass calibration took out before logging
        (COMPASS_OFS_* = minus it, in mGauss), tesla; None: ``RAW_HARD_IRON_B_T``. The logged
        field keeps the simulated residual (the spec's hard iron, drawn per run).
    layout : {"4.x", "3.x"}
        Which ArduPilot generation's messages (EKF3 / XKF1 or EKF1; firmware text).
    vehicle : {"copter", "plane"}
    """

    imu_rate_hz: float | None = None
    filter_hz: float = 20.0
    trim_rad: tuple[float, float] = (0.01, -0.015)
    gps_delay_ms: float = 0.0
    gps_lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    align_s: float = 10.0
    attitude_error_deg: tuple[float, float, float] = (0.3, -0.2, 1.5)
    position_error_m: tuple[float, float, float] = (0.5, -0.4, 0.3)
    velocity_error_mps: tuple[float, float, float] = (0.03, -0.02, 0.02)
    hard_iron_b_t: tuple[float, float, float] | None = None
    layout: Literal["4.x", "3.x"] = "4.x"
    vehicle: Literal["copter", "plane"] = "copter"


def lowpass2p_coefficients(sample_hz: float, cutoff_hz: float) -> tuple[FloatArray, FloatArray]:
    """``(b, a)`` of ArduPilot's ``LowPassFilter2p`` (a Butterworth biquad, bilinear transform).

    ``ohm = tan(pi fc / fs)``, ``c = 1 + 2 cos(pi/4) ohm + ohm^2``; ``b = (ohm^2, 2 ohm^2,
    ohm^2) / c``, ``a = (1, 2 (ohm^2 - 1) / c, (1 - 2 cos(pi/4) ohm + ohm^2) / c)``.
    """
    if not 0.0 < cutoff_hz < sample_hz / 2.0:
        raise ValueError(f"cutoff {cutoff_hz} Hz must be inside (0, {sample_hz / 2:g}) Hz")
    ohm = math.tan(math.pi * cutoff_hz / sample_hz)
    k = 2.0 * math.cos(math.pi / 4.0)
    c = 1.0 + k * ohm + ohm * ohm
    b0 = ohm * ohm / c
    b = np.array([b0, 2.0 * b0, b0])
    a = np.array([1.0, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - k * ohm + ohm * ohm) / c])
    return b, a


def lowpass2p(x: FloatArray, sample_hz: float, cutoff_hz: float) -> FloatArray:
    """Filter the columns of ``x`` (n, k) with :func:`lowpass2p_coefficients`, started in the
    steady state of the first row (as ArduPilot's filter resets to its first sample)."""
    b, a = lowpass2p_coefficients(sample_hz, cutoff_hz)
    x = np.asarray(x, dtype=float)
    zi = lfilter_zi(b, a)[:, None] * x[:1]
    y, _ = lfilter(b, a, x, axis=0, zi=zi)
    return y


def _rate_hz(t: FloatArray) -> float:
    """The sample rate of a grid, Hz (to 1e-6 Hz: grids are k / rate)."""
    return round(float(1.0 / np.median(np.diff(t))), 6)


#: the vehicle's raw hard iron that a compass calibration removes (COMPASS_OFS = minus it), T
RAW_HARD_IRON_B_T = (15e-6, -10e-6, 25e-6)


def _calibrated_iron(config: ArdupilotConfig) -> FloatArray:
    """The raw hard iron the autopilot's offsets take out before it logs the field."""
    return np.asarray(
        RAW_HARD_IRON_B_T if config.hard_iron_b_t is None else config.hard_iron_b_t, float
    )


def compass_declination_rad(metadata: dict) -> float:
    """COMPASS_DEC: ``compass_dec_deg``, else ``declination_deg_model``, else 0 (rad)."""
    for key in ("compass_dec_deg", "declination_deg_model"):
        value = metadata.get(key)
        if value not in (None, ""):
            return math.radians(float(value))
    return 0.0


def filtered_imu(flight: FlightLog, imu_rate_hz: float | None, filter_hz: float) -> ImuStream:
    """The IMU as ArduPilot logs it: low-passed at the native rate, point samples at the
    log rate."""
    imu = flight.imu
    if imu is None or imu.t.size < 2:
        raise ValueError("the flight has no IMU")
    native = _rate_hz(imu.t)
    rate = native if imu_rate_hz is None else float(imu_rate_hz)
    lo, hi = IMU_RATE_RANGE_HZ
    if not lo <= rate <= hi:
        raise ValueError(f"IMU log rate {rate:g} Hz must be within {lo:g} to {hi:g} Hz")
    step = native / rate
    if abs(step - round(step)) > 1e-6 or round(step) < 1:
        raise ValueError(f"IMU log rate {rate:g} Hz must divide the simulated {native:g} Hz")
    step = round(step)
    gyro = lowpass2p(imu.gyro_b, native, filter_hz)
    accel = lowpass2p(imu.accel_b, native, filter_hz)
    keep = np.arange(step - 1, imu.t.size, step)
    return ImuStream(t=imu.t[keep], gyro_b=gyro[keep], accel_b=accel[keep], sample_kind="point")


def _nearest(t_src: FloatArray, t: FloatArray) -> NDArray[np.int64]:
    k = np.clip(np.searchsorted(t_src, t), 1, t_src.size - 1)
    return np.where(np.abs(t_src[k - 1] - t) <= np.abs(t_src[k] - t), k - 1, k)


def _gnss(
    flight: FlightLog, config: ArdupilotConfig, imu: ImuStream, undulation: float
) -> GnssStream:
    g = flight.gnss
    if g is None:
        raise ValueError("the flight has no GNSS")
    h_msl = g.height_m - undulation if g.height_datum == "ellipsoid" else g.height_m
    lat, lon, vel = g.lat, g.lon, g.velocity_n
    arm = np.asarray(config.gps_lever_arm_b_m, float)
    if np.any(arm) and flight.truth is not None:
        tr = flight.truth
        mat_nb = mat_from_quat(tr.quat_nb[_nearest(tr.t, g.t)])
        d_n = mat_nb @ arm
        d_geo = earth.offset_ned_to_geodetic(lat, g.height_m, d_n)
        lat, lon, h_msl = lat + d_geo[:, 0], lon + d_geo[:, 1], h_msl + d_geo[:, 2]
        omega = imu.gyro_b[_nearest(imu.t, g.t)]
        vel = vel + np.einsum("nij,nj->ni", mat_nb, np.cross(omega, arm))
    return replace(
        g,
        t=g.t + config.gps_delay_ms / 1e3,
        lat=lat,
        lon=lon,
        height_m=h_msl,
        velocity_n=vel,
        height_datum="msl",
        latency_s=config.gps_delay_ms / 1e3,
    )


def _estimate(
    truth: NavStream, config: ArdupilotConfig
) -> tuple[NavStream, FloatArray, FloatArray]:
    """The autopilot's estimate: truth + the stated error, trim out, unaligned before align_s."""
    roll, pitch, yaw = euler_from_quat(truth.quat_nb)
    err = np.radians(config.attitude_error_deg)
    roll = roll + err[0] - config.trim_rad[0]
    pitch = pitch + err[1] - config.trim_rad[1]
    yaw = yaw + err[2]
    d_geo = earth.offset_ned_to_geodetic(
        truth.lat, truth.height_m, np.broadcast_to(config.position_error_m, (truth.t.size, 3))
    )
    lat, lon, h = truth.lat + d_geo[:, 0], truth.lon + d_geo[:, 1], truth.height_m + d_geo[:, 2]
    vel = truth.velocity_n + np.asarray(config.velocity_error_mps)
    aligned = truth.t >= config.align_s
    if not aligned.any():
        raise ValueError(f"the flight ends before the EKF aligns at {config.align_s:g} s")
    k0 = int(np.argmax(aligned))
    origin = np.array([truth.t[k0], lat[k0], lon[k0], h[k0]])
    ned = earth.geodetic_to_ned(lat, lon, h, (lat[k0], lon[k0], h[k0]))
    roll = np.where(aligned, roll, roll[0])
    pitch = np.where(aligned, pitch, pitch[0])
    yaw = np.where(aligned, yaw, 0.0)
    vel = np.where(aligned[:, None], vel, 0.0)
    nan = np.where(aligned, 1.0, np.nan)
    ned = np.where(aligned[:, None], ned, 0.0)
    est = NavStream(
        t=truth.t,
        lat=lat * nan,
        lon=lon * nan,
        height_m=h * nan,
        velocity_n=vel,
        quat_nb=quat_from_euler(roll, pitch, yaw),
        height_datum="msl",
    )
    return est, ned, origin


def autopilot_view(flight: FlightLog, config: ArdupilotConfig | None = None) -> AutopilotLog:
    """What an ArduPilot vehicle would log of ``flight`` (module docstring for what is assumed).

    Parameters
    ----------
    flight : FlightLog
        From :func:`synth.simulate.simulate`: interval-average IMU at its native rate (400 Hz or
        more is best: the 20 Hz filter runs there), baro with pressure, GNSS, truth, metadata.
    config : ArdupilotConfig, optional

    Returns
    -------
    AutopilotLog
    """
    config = config or ArdupilotConfig()
    if flight.truth is None or flight.baro is None or flight.baro.pressure_pa is None:
        raise ValueError("the flight needs truth and baro pressure")
    undulation = float(flight.metadata.get("geoid_undulation_m", 0.0))
    imu = filtered_imu(flight, config.imu_rate_hz, config.filter_hz)
    native = _rate_hz(flight.imu.t)
    gnss = _gnss(flight, config, imu, undulation)

    b = flight.baro
    h_isa = atmosphere.altitude_from_pressure(b.pressure_pa)
    baro = BaroStream(
        t=b.t, pressure_pa=b.pressure_pa, altitude_m=h_isa - h_isa[0], altitude_datum="arming"
    )
    temp_c = atmosphere.T0 - atmosphere.LAPSE * h_isa - 273.15

    tr = flight.truth
    truth = replace(
        tr,
        height_m=tr.height_m - undulation if tr.height_datum == "ellipsoid" else tr.height_m,
        height_datum="msl",
    )
    estimate, ned, origin = _estimate(truth, config)

    mag, offsets = None, np.zeros(3)
    if flight.mag is not None:
        # the raw sensor read the field plus the vehicle's iron; the offsets took that out, so
        # the log holds the simulated field: the Earth's, the residual the calibration left
        # (the spec's hard iron, drawn per run) and noise
        offsets = -_calibrated_iron(config)
        mag = MagStream(t=flight.mag.t, field_b=flight.mag.field_b.copy())

    ekf = "EKF3" if config.layout == "4.x" else "EKF2"
    firmware = (FIRMWARE if config.layout == "4.x" else FIRMWARE_3X)[config.vehicle]
    t_align = float(origin[0])
    yaw_text = (
        f"{ekf} IMU0 MAG0 initial yaw alignment complete" if mag else f"{ekf} IMU0 yaw aligned"
    )
    texts = (
        (0.0, firmware),
        (0.0, "Frame: QUAD/X" if config.vehicle == "copter" else "Frame: PLANE"),
        (t_align, f"{ekf} IMU0 tilt alignment complete"),
        (t_align, yaw_text),
        (t_align, f"{ekf} IMU0 origin set"),
    )
    gnss_rate = _rate_hz(flight.gnss.t)
    params = {
        "AHRS_EKF_TYPE": 3.0 if config.layout == "4.x" else 2.0,
        "AHRS_TRIM_X": config.trim_rad[0],
        "AHRS_TRIM_Y": config.trim_rad[1],
        "AHRS_TRIM_Z": 0.0,
        "COMPASS_DEC": compass_declination_rad(flight.metadata),
        "COMPASS_USE": 1.0 if mag is not None else 0.0,
        # ArduPilot states compass offsets in milligauss
        "COMPASS_OFS_X": offsets[0] / 1e-7,
        "COMPASS_OFS_Y": offsets[1] / 1e-7,
        "COMPASS_OFS_Z": offsets[2] / 1e-7,
        "GPS_TYPE": 1.0,
        "GPS_DELAY_MS": float(config.gps_delay_ms),
        "GPS_RATE_MS": round(1e3 / gnss_rate),
        "GPS_POS1_X": config.gps_lever_arm_b_m[0],
        "GPS_POS1_Y": config.gps_lever_arm_b_m[1],
        "GPS_POS1_Z": config.gps_lever_arm_b_m[2],
        "INS_GYRO_FILTER": config.filter_hz,
        "INS_ACCEL_FILTER": config.filter_hz,
        # the rate the IMU is sampled and filtered at, and the rate it is logged at
        "SCHED_LOOP_RATE": round(native),
        "INS_GYRO_RATE": 0.0,
        "LOG_BITMASK": 176126.0,
        "LOG_FILE_RATEMAX": round(_rate_hz(imu.t)),
        "INS_LOG_BAT_MASK": 0.0,
    }
    return AutopilotLog(
        params=params,
        imu=imu,
        gnss=gnss,
        gnss_validity_s=flight.gnss.t.copy(),
        baro=baro,
        baro_temperature_c=temp_c,
        truth=truth,
        estimate=estimate,
        estimate_ned_m=ned,
        origin=origin,
        aligned_s=t_align,
        texts=texts,
        mag=mag,
        mag_offsets_t=offsets,
        undulation_m=undulation,
        mav_type=MAV_TYPE_QUADROTOR if config.vehicle == "copter" else MAV_TYPE_FIXED_WING,
    )


def usable_fix(g: GnssStream) -> NDArray[np.bool_]:
    """Epochs with a 3-D fix and a finite position."""
    return (g.fix >= FIX_3D) & np.isfinite(g.lat)
