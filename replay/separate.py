"""The separate integration scheme (SPEC.md): the INS runs alone and is restarted.

At every restart epoch (``restart_hz``) with a GNSS fix, the INS position (horizontal) and
velocity are replaced by the receiver's, and its height by the barometer's or the receiver's
(``height_source``); the attitude is never reset (the scheme has no means to). Between restarts
and through GNSS outages the INS integrates freely. Each of the paper's refinements is an option:

- ``imu_lowpass_hz``: first-order low-pass filter on the gyro and accelerometer samples;
- ``accel_bias_b`` / ``gyro_bias_b``: zero-offset compensation with given values (calibration,
  a fixed-bias spec) or ``bias_from_still=True`` to estimate them over a still period at the
  start (the gyro fully, the accelerometer only along the vertical: while levelling, a horizontal
  accelerometer bias cannot be told from tilt);
- ``receiver_kf``: a Kalman filter inside the receiver path smoothing position and velocity per
  NED axis with the GNSS error model (position and velocity Gauss-Markov errors as states,
  white satellite-segment error, constant-acceleration-noise vehicle model);
- ``baro_lowpass_hz``: first-order low-pass filter on the barometric height;
- ``baro_during_outage``: whether baro height still resets the vertical channel without a fix.

The baro altitude (ISA, MSL) is put on the INS's ellipsoidal datum with the geoid undulation when
the log states it, else by its median offset to the GNSS height over the first 10 s of fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.signal import lfilter

from replay import earth, heights
from replay.flightlog import FIX_3D, FlightLog, GnssStream, ImuStream
from replay.solution import Solution
from replay.specs import GnssSpec, SensorSpec
from replay.strapdown import (
    RESET_HEIGHT,
    RESET_HORIZONTAL,
    RESET_VELOCITY,
    NavState,
    Resets,
    increments,
    mechanize,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SeparateOptions:
    """Configuration of the separate scheme (module docstring)."""

    height_source: str = "baro"
    restart_hz: float = 10.0
    imu_lowpass_hz: float | None = None
    accel_bias_b: tuple[float, float, float] | None = None
    gyro_bias_b: tuple[float, float, float] | None = None
    bias_from_still: bool = False
    receiver_kf: bool = False
    receiver_accel_psd: float = 1.0  # (m/s^2)^2/Hz: how fast the vehicle can change velocity
    baro_lowpass_hz: float | None = 0.3
    baro_during_outage: bool = True

    def label(self) -> str:
        """A short name: ``separate/baro/10Hz/kf``."""
        parts = ["separate", self.height_source, f"{self.restart_hz:g}Hz"]
        if self.receiver_kf:
            parts.append("kf")
        return "/".join(parts)


def lowpass(x: FloatArray, rate_hz: float, cutoff_hz: float) -> FloatArray:
    """First-order low-pass along axis 0, started at the first sample (no start transient)."""
    alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)
    zi = (1.0 - alpha) * np.atleast_1d(x[0])
    y, _ = lfilter(
        [alpha], [1.0, -(1.0 - alpha)], x, axis=0, zi=zi[None, ...] if x.ndim > 1 else zi
    )
    return y


@njit(cache=True)
def _receiver_kf(t, ok, z_p, z_v, x0, p0, r, h, i0, tau_p, sigma_p, tau_v, sigma_v, psd):
    """The per-axis receiver Kalman filter recursion (see :func:`receiver_filter`)."""
    n = t.shape[0]
    out_p = np.full((n, 3), np.nan)
    out_v = np.full((n, 3), np.nan)
    sig_p = np.full((n, 3), np.nan)
    sig_v = np.full((n, 3), np.nan)
    x = x0.copy()
    p = np.empty((3, 4, 4))
    for axis in range(3):
        p[axis] = p0
    f = np.eye(4)
    q = np.zeros((4, 4))
    eye = np.eye(4)
    for k in range(i0, n):
        if k > i0:
            dt = t[k] - t[k - 1]
            fp, fv = np.exp(-dt / tau_p), np.exp(-dt / tau_v)
            f[0, 1], f[2, 2], f[3, 3] = dt, fp, fv
            q[0, 0], q[0, 1], q[1, 0], q[1, 1] = (
                psd * dt**3 / 3,
                psd * dt**2 / 2,
                psd * dt**2 / 2,
                psd * dt,
            )
            q[2, 2] = sigma_p**2 * (1 - fp**2)
            q[3, 3] = sigma_v**2 * (1 - fv**2)
            for axis in range(3):
                x[axis] = f @ x[axis]  # x = F x
                p[axis] = f @ p[axis] @ f.T + q  # P = F P F' + Q
        if ok[k]:
            for axis in range(3):
                y = np.array([z_p[k, axis], z_v[k, axis]]) - h @ x[axis]
                s = h @ p[axis] @ h.T + r
                gain = p[axis] @ h.T @ np.linalg.inv(s)
                x[axis] = x[axis] + gain @ y
                i_kh = eye - gain @ h
                p[axis] = i_kh @ p[axis] @ i_kh.T + gain @ r @ gain.T  # Joseph form
        for axis in range(3):
            out_p[k, axis], out_v[k, axis] = x[axis, 0], x[axis, 1]
            sig_p[k, axis] = np.sqrt(p[axis, 0, 0])
            sig_v[k, axis] = np.sqrt(p[axis, 1, 1])
    return out_p, out_v, sig_p, sig_v


def receiver_filter(
    gnss: GnssStream, spec: GnssSpec, accel_psd: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Smooth GNSS position and velocity per NED axis with a Kalman filter.

    State per axis: ``[p, v, e_p, e_v]``, position, velocity and their Gauss-Markov errors;
    measurements ``z_p = p + e_p + n_sv`` (n_sv white, the satellite-segment error) and
    ``z_v = v + e_v + n_sys`` (the per-run systematic error, treated as white). Transition and
    process noise are exact for each step; epochs without a fix are predicted only.

    Returns
    -------
    position_n, velocity_n, sigma_position, sigma_velocity : (n, 3)
        Smoothed NED position offsets from the first fix (m) and velocity (m/s), and their
        1-sigma, at every epoch (NaN before the first fix).
    """
    fix = gnss.fix >= FIX_3D
    i0 = int(np.argmax(fix))
    origin = (gnss.lat[i0], gnss.lon[i0], gnss.height_m[i0])
    r_m, r_n = earth.radii(origin[0])
    z_p = np.column_stack(
        [
            (gnss.lat - origin[0]) * (r_m + origin[2]),
            (gnss.lon - origin[1]) * (r_n + origin[2]) * math.cos(origin[0]),
            -(gnss.height_m - origin[2]),
        ]
    )
    z_v = gnss.velocity_n
    gp, gv = spec.position_gm, spec.velocity_gm
    r = np.diag(
        [max(spec.position_sv_sigma_m, 1e-3) ** 2, max(spec.velocity_sys_sigma_mps, 1e-3) ** 2]
    )
    h = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]])
    x = np.zeros((3, 4))
    x[:, 0], x[:, 1] = z_p[i0], np.nan_to_num(z_v[i0])
    # the first fix is truth plus all its error: p and e_p start fully correlated
    p = np.zeros((4, 4))
    p[0, 0] = spec.position_sigma_m**2
    p[1, 1] = spec.velocity_sigma_mps**2
    p[2, 2], p[3, 3] = gp.sigma**2, gv.sigma**2
    p[0, 2] = p[2, 0] = -(gp.sigma**2)
    p[1, 3] = p[3, 1] = -(gv.sigma**2)
    ok = fix & np.all(np.isfinite(z_v), axis=1)
    out_p, out_v, sig_p, sig_v = _receiver_kf(
        gnss.t,
        ok,
        np.ascontiguousarray(z_p),
        np.nan_to_num(z_v),
        x,
        p,
        r,
        h,
        i0,
        gp.tau_s,
        gp.sigma,
        gv.tau_s,
        gv.sigma,
        float(accel_psd),
    )
    # back to geodetic offsets in place of the raw fixes
    lat = origin[0] + out_p[:, 0] / (r_m + origin[2])
    lon = origin[1] + out_p[:, 1] / ((r_n + origin[2]) * math.cos(origin[0]))
    height = origin[2] - out_p[:, 2]
    return np.column_stack([lat, lon, height]), out_v, sig_p, sig_v


def baro_height(
    log: FlightLog,
    undulation_m: float | None,
    gnss_height_ell: FloatArray,
    options: SeparateOptions,
) -> tuple[FloatArray, FloatArray, str]:
    """Baro heights on the INS's ellipsoidal datum: times, heights (m), how the datum was set."""
    baro = log.baro
    h, datum = heights.baro_altitudes(baro)
    if options.baro_lowpass_hz:
        rate = (baro.t.size - 1) / (baro.t[-1] - baro.t[0])
        h = lowpass(h, rate, options.baro_lowpass_hz)
    if datum == "isa_msl" and undulation_m is not None:
        return baro.t, h + undulation_m, f"ISA altitude + geoid undulation {undulation_m:g} m"
    offset, note = heights.baro_offset(log, h, datum, None, gnss_height_ell, "ellipsoid")
    return baro.t, h + offset, note


def baro_sigma(sensors: SensorSpec, options: SeparateOptions) -> float:
    """1-sigma of the (filtered) baro height, m: the dynamic error plus the white noise through
    the low-pass (noise bandwidth pi/2 f_c of a first-order filter)."""
    b = sensors.baro
    white = b.noise_sigma_m
    if options.baro_lowpass_hz:
        white *= math.sqrt(min(1.0, math.pi * options.baro_lowpass_hz / b.rate_hz))
    return math.hypot(b.dynamic_error.sigma, white)


def _imu_prepared(
    imu: ImuStream, options: SeparateOptions, log: FlightLog
) -> tuple[ImuStream, str]:
    gyro, accel, notes = imu.gyro_b, imu.accel_b, []
    if options.bias_from_still:
        from replay.initial import still_period

        span = still_period(log)
        if span is None:
            raise ValueError("bias_from_still: the log has no still period at the start")
        sel = (imu.t >= span[0]) & (imu.t <= span[1])
        gyro_bias = gyro[sel].mean(axis=0)  # Earth rate (< 7.3e-5 rad/s) included: stated
        f = accel[sel].mean(axis=0)
        g = earth.gravity(log.gnss.lat[log.gnss.fix >= FIX_3D][0], 0.0)
        up = f / np.linalg.norm(f)
        accel_bias = (np.linalg.norm(f) - g) * up  # only along gravity is observable
        gyro, accel = gyro - gyro_bias, accel - accel_bias
        notes.append(
            f"biases from the still period {span[0]:.1f}-{span[1]:.1f} s "
            "(gyro incl. Earth rate; accelerometer along the vertical only)"
        )
    if options.gyro_bias_b is not None:
        gyro = gyro - np.asarray(options.gyro_bias_b)
        notes.append("gyro bias compensated")
    if options.accel_bias_b is not None:
        accel = accel - np.asarray(options.accel_bias_b)
        notes.append("accelerometer bias compensated")
    if options.imu_lowpass_hz:
        rate = (imu.t.size - 1) / (imu.t[-1] - imu.t[0])
        gyro = lowpass(gyro, rate, options.imu_lowpass_hz)
        accel = lowpass(accel, rate, options.imu_lowpass_hz)
        notes.append(f"IMU low-pass {options.imu_lowpass_hz:g} Hz")
    return ImuStream(t=imu.t, gyro_b=gyro, accel_b=accel, sample_kind=imu.sample_kind), "; ".join(
        notes
    )


def run_separate(
    log: FlightLog,
    start: NavState,
    sensors: SensorSpec,
    options: SeparateOptions | None = None,
    undulation_m: float | None = None,
) -> Solution:
    """Run the separate scheme on a log from ``start``.

    Parameters
    ----------
    log : FlightLog
        Needs ``imu`` and ``gnss`` (and ``baro`` for baro height).
    start : NavState
        Initial state (ellipsoidal height), e.g. from :func:`replay.initial.initial_state`.
    sensors : SensorSpec
        Error models: the receiver filter's GNSS model, the sigmas at a restart.
    undulation_m : float, optional
        Geoid undulation of the site (MSL -> ellipsoid); None: calibrate against GNSS.
    """
    options = options or SeparateOptions()
    spec = sensors.gnss
    if log.imu is None or log.gnss is None:
        raise ValueError("the separate scheme needs an IMU and GNSS")
    if options.height_source not in ("baro", "gnss"):
        raise ValueError("height_source must be 'baro' or 'gnss'")
    if options.height_source == "baro" and log.baro is None:
        raise ValueError("height_source 'baro' needs a barometer")
    gnss = log.gnss
    und = undulation_m if undulation_m is not None else 0.0
    g_height = gnss.height_m + (und if gnss.height_datum == "msl" else 0.0)
    notes: dict[str, str] = {"options": repr(options)}
    datum = "ellipsoid"
    if gnss.height_datum == "msl" and undulation_m is None:
        datum = "msl"
        notes["gnss datum"] = "MSL heights (undulation unknown): the solution's heights are MSL"
    g_geo = np.column_stack([gnss.lat, gnss.lon, g_height])
    g_vel = gnss.velocity_n
    fix = gnss.fix >= FIX_3D
    sig_p_fix = np.broadcast_to(spec.position_sigma_m, (gnss.t.size, 3)).copy()
    sig_v_fix = np.broadcast_to(spec.velocity_sigma_mps, (gnss.t.size, 3)).copy()
    if options.receiver_kf:
        g_geo, g_vel, sig_p_fix, sig_v_fix = receiver_filter(gnss, spec, options.receiver_accel_psd)
        g_geo[:, 2] += und if gnss.height_datum == "msl" else 0.0
        notes["receiver"] = "Kalman filter per NED axis (GM position and velocity errors)"
    imu, imu_notes = _imu_prepared(log.imu, options, log)
    if imu_notes:
        notes["imu"] = imu_notes
    t_imu, _, _, _ = increments(imu, start.t)
    # restart epochs, each at the first IMU sample at or after it
    t_restart = start.t + np.arange(1, int((t_imu[-1] - start.t) * options.restart_hz) + 1) / (
        options.restart_hz
    )
    idx = np.searchsorted(t_imu, t_restart - 1e-9)
    ok = idx < t_imu.size
    t_restart, idx = t_restart[ok], idx[ok]
    k = np.clip(np.searchsorted(gnss.t, t_restart, side="right") - 1, 0, gnss.t.size - 1)
    fresh = fix[k] & (t_restart - gnss.t[k] < 1.5 / max(spec.rate_hz, 1e-9))
    fresh &= np.all(np.isfinite(g_vel[k]), axis=1) & np.all(np.isfinite(g_geo[k]), axis=1)
    lead = t_imu[idx] - gnss.t[k]  # extrapolate the fix to the IMU sample by its velocity
    values = np.zeros((idx.size, 6))
    vel = np.nan_to_num(g_vel[k])
    rates = earth.geodetic_rates(g_geo[k, 0], g_geo[k, 2], vel)
    values[:, :3] = g_geo[k] + rates * lead[:, None]
    values[:, 3:] = vel
    flags = np.where(fresh, RESET_HORIZONTAL | RESET_VELOCITY, 0)
    if options.height_source == "gnss":
        flags = np.where(fresh, flags | RESET_HEIGHT, flags)
    else:
        t_b, h_b, datum_note = baro_height(log, undulation_m, g_height, options)
        values[:, 2] = np.interp(t_imu[idx], t_b, h_b)
        use = fresh | options.baro_during_outage
        flags = np.where(use, flags | RESET_HEIGHT, flags)
        notes["baro datum"] = datum_note
    keep = flags > 0
    resets = Resets(
        index=idx[keep].astype(np.int64), values=values[keep], flags=flags[keep].astype(np.int64)
    )
    notes["restarts"] = f"{int(fresh.sum())} with GNSS of {t_restart.size} epochs"
    notes["baro during outages"] = str(options.baro_during_outage)
    nav = replace(mechanize(imu, start, resets), height_datum=datum)
    sig_p, sig_v = _sigmas(
        nav.t, t_imu[idx[keep]], flags[keep], k[keep], sig_p_fix, sig_v_fix, options, log, sensors
    )
    return Solution(
        scheme=options.label(), nav=nav, sigma_position_n=sig_p, sigma_velocity_n=sig_v, notes=notes
    )


def _sigmas(
    t: FloatArray,
    t_reset: FloatArray,
    flags: NDArray[np.int64],
    k_fix: NDArray[np.int64],
    sig_p_fix: FloatArray,
    sig_v_fix: FloatArray,
    options: SeparateOptions,
    log: FlightLog,
    sensors: SensorSpec,
) -> tuple[FloatArray, FloatArray]:
    """First-order sigma of the free INS since the last restart.

    ``sigma_p(tau)^2 = sigma_p0^2 + (sigma_v0 tau)^2 + (b tau^2 / 2)^2`` with ``b`` = 0.01 m/s^2
    (tilt and accelerometer errors of a MEMS INS), and ``sigma_v(tau)^2 = sigma_v0^2 +
    (b tau)^2``. Before the first restart the GNSS sigma is used from the start.
    """
    b = 0.01
    horizontal = (flags & RESET_HORIZONTAL) > 0
    last = np.searchsorted(t_reset[horizontal], t, side="right") - 1
    t_h = t_reset[horizontal] if horizontal.any() else np.full(1, t[0])  # no restart: from t0
    tau = np.where(last >= 0, t - t_h[np.maximum(last, 0)], t - t[0])
    kk = k_fix[horizontal][np.maximum(last, 0)] if horizontal.any() else np.zeros(t.size, int)
    p0 = sig_p_fix[kk] if horizontal.any() else np.full((t.size, 3), 10.0)
    v0 = sig_v_fix[kk] if horizontal.any() else np.full((t.size, 3), 1.0)
    tau = tau[:, None]
    sig_p = np.sqrt(p0**2 + (v0 * tau) ** 2 + (0.5 * b * tau**2) ** 2)
    sig_v = np.sqrt(v0**2 + (b * tau) ** 2)
    if options.height_source == "baro" and log.baro is not None:
        vertical = (flags & RESET_HEIGHT) > 0
        last_v = np.searchsorted(t_reset[vertical], t, side="right") - 1
        t_v = t_reset[vertical] if vertical.any() else np.full(1, t[0])
        tau_v = np.where(last_v >= 0, t - t_v[np.maximum(last_v, 0)], 0.0)
        sigma_baro = baro_sigma(sensors, options)
        sig_p[:, 2] = np.sqrt(sigma_baro**2 + (0.5 * b * tau_v**2) ** 2)
    return sig_p, sig_v
