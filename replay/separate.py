"""The separate integration scheme (docs/paper.md): the INS runs alone and is restarted.

At every restart epoch (``restart_hz``, :func:`restart_schedule`) with a GNSS fix, the INS
position (horizontal) and velocity are replaced by the receiver's, and its height by the
barometer's or the receiver's (``height_source``); the attitude is never reset (the scheme has
no means to). Between restarts and through GNSS outages the INS integrates freely. Each of the
paper's refinements is an option:

- ``imu_lowpass_hz``: first-order low-pass filter on the gyro and accelerometer samples;
- ``accel_bias_b`` / ``gyro_bias_b``: zero-offset compensation with given values (calibration,
  a fixed-bias spec) or ``bias_from_still=True`` to estimate them over a still period at the
  start (the gyro fully, the accelerometer only along the vertical: while levelling, a horizontal
  accelerometer bias cannot be told from tilt);
- ``receiver_kf``: a Kalman filter inside the receiver path smoothing position and velocity per
  NED axis with the GNSS error model (position and velocity Gauss-Markov errors as states,
  white satellite-segment error, constant-acceleration-noise vehicle model);
- ``baro_lowpass_hz``: first-order low-pass filter on the barometric height;
- ``baro_during_outage``: whether baro height still resets the vertical channel without a fix
  (default off: the paper restarts nothing while GNSS is out; the label names it when on).

The scheme's 1-sigma (:func:`free_ins_sigma`) is that of a free INS since its last restart,
derived from the sensor spec: at a restart the position and velocity sigmas are the receiver's
and the height's the baro's (:func:`baro_height_sigma`) or the receiver's; they grow with the
accelerometer's errors and, through the tilt that the restarts never correct, the gyro's.

The baro altitude (ISA, MSL) is put on the INS's ellipsoidal datum with the geoid undulation when
the log states it, else by its median offset to the GNSS height over the first 10 s of fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from replay import earth, heights, kalman
from replay.flightlog import FIX_3D, FlightLog, GnssStream, ImuStream, NavStream, usable_epochs
from replay.gnss_noise import gnss_noise
from replay.jit import njit
from replay.loose import Innovations
from replay.metrics import grid_rows
from replay.rows import as_rows
from replay.solution import Solution
from replay.specs import GnssSpec, ImuSpec, InertialSensorSpec, SensorSpec
from replay.strapdown import (
    RESET_HEIGHT,
    RESET_HORIZONTAL,
    RESET_VELOCITY_DOWN,
    RESET_VELOCITY_NE,
    NavState,
    Resets,
    first_after,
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
    baro_during_outage: bool = False
    gnss_accuracy: str = "max"  # the restart's sigma per fix (replay.gnss_noise)

    def label(self) -> str:
        """A short name: ``separate/baro/10Hz``, ``separate/gnss/0.2Hz/kf``,
        ``separate/baro/10Hz/baro-in-outages`` (baro height restarts in GNSS outages, off by
        default as in the paper; it has no effect with GNSS height and is then not named)."""
        parts = ["separate", self.height_source, f"{self.restart_hz:g}Hz"]
        if self.receiver_kf:
            parts.append("kf")
        if self.baro_during_outage and self.height_source == "baro":
            parts.append("baro-in-outages")
        return "/".join(parts)


def lowpass(x: FloatArray, rate_hz: float, cutoff_hz: float) -> FloatArray:
    """First-order low-pass along axis 0, started at the first sample (no start transient).

    Parameters
    ----------
    x : (n,) or (n, k) float array
        Samples at ``rate_hz``.
    rate_hz, cutoff_hz : float
        Sample rate and the -3 dB cut-off, Hz.

    Returns
    -------
    (n,) or (n, k) float array
        ``y[i] = alpha x[i] + (1 - alpha) y[i - 1]`` with ``y[-1] = x[0]`` and
        ``alpha = 1 - exp(-2 pi cutoff / rate)`` (the recursion of ``scipy.signal.lfilter``
        with ``b = [alpha]``, ``a = [1, alpha - 1]``; scipy.signal takes about 1 s to import,
        which a thread beside the loose filter would spend holding the GIL).
    """
    alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)
    x = np.asarray(x, float)
    return _first_order(np.ascontiguousarray(as_rows(x)), alpha).reshape(x.shape)


@njit(cache=True, nogil=True)
def _first_order(x, alpha):  # pragma: no cover - numba
    """The recursion of :func:`lowpass` down each column of ``x`` (n, k)."""
    out = np.empty_like(x)
    keep = 1.0 - alpha
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            before = x[0, j] if i == 0 else out[i - 1, j]
            out[i, j] = alpha * x[i, j] + keep * before
    return out


@njit(cache=True, nogil=True)
def _receiver_kf(t, ok, z_p, z_v, x0, p0, r, i0, tau_p, sigma_p, tau_v, sigma_v, psd):
    """The per-axis receiver Kalman filter recursion (see :func:`receiver_filter`): per fix
    and axis, the position and the velocity (where finite) as scalar updates of
    ``replay.kalman``; ``r`` (2,) their variances."""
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
    # the rows z_p = p + e_p and z_v = v + e_v, as the Kalman core's sparse rows
    idx = np.array([[0, 2], [1, 3]], np.int64)
    val = np.ones((2, 2))
    u = np.empty(8)  # scalar_update: 2 n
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
                if not np.isnan(z_p[k, axis]):
                    kalman.scalar_update(x[axis], p[axis], idx[0], val[0], 2, z_p[k, axis], r[0], u)
                if not np.isnan(z_v[k, axis]):
                    kalman.scalar_update(x[axis], p[axis], idx[1], val[1], 2, z_v[k, axis], r[1], u)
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
    r = np.array(
        [max(spec.position_sv_sigma_m, 1e-3) ** 2, max(spec.velocity_sys_sigma_mps, 1e-3) ** 2]
    )
    x = np.zeros((3, 4))
    x[:, 0], x[:, 1] = z_p[i0], np.nan_to_num(z_v[i0])
    # the first fix is truth plus all its error: p and e_p start fully correlated
    p = np.zeros((4, 4))
    p[0, 0] = spec.position_sigma_m**2
    p[1, 1] = spec.velocity_sigma_mps**2
    p[2, 2], p[3, 3] = gp.sigma**2, gv.sigma**2
    p[0, 2] = p[2, 0] = -(gp.sigma**2)
    p[1, 3] = p[3, 1] = -(gv.sigma**2)
    ok = fix & np.all(np.isfinite(z_p[:, :2]), axis=1)  # the height and velocity where finite
    out_p, out_v, sig_p, sig_v = _receiver_kf(
        gnss.t,
        ok,
        np.ascontiguousarray(z_p),
        np.ascontiguousarray(z_v, dtype=float),
        x,
        p,
        r,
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
    baro_offset_m: float | None = None,
) -> tuple[FloatArray, FloatArray, str]:
    """Baro heights on the INS's ellipsoidal datum: times, heights (m), how the datum was set
    (``baro_offset_m`` when given: the replay's one datum for both schemes)."""
    baro = log.baro
    h, datum = heights.baro_altitudes(baro)
    if options.baro_lowpass_hz:
        rate = (baro.t.size - 1) / (baro.t[-1] - baro.t[0])
        h = lowpass(h, rate, options.baro_lowpass_hz)
    if baro_offset_m is not None:
        return baro.t, h + baro_offset_m, f"the replay's baro datum, {baro_offset_m:+.3f} m"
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


def baro_height_sigma(
    t: FloatArray,
    velocity_down: FloatArray,
    t_baro0: float,
    sensors: SensorSpec,
    options: SeparateOptions,
) -> FloatArray:
    """1-sigma of the scheme's baro height at the times ``t``, m, (n,).

    Three terms in quadrature:

    - :func:`baro_sigma`, the filtered baro's steady-state sigma;
    - the low-pass's start: :func:`lowpass` starts at the first sample, whose white noise
      ``sigma_w`` then decays as ``exp(-(t - t_baro0) / tau_f)``, ``tau_f = 1 / (2 pi f_c)``:
      variance ``(sigma_w^2 - sigma_w,filtered^2) exp(-2 (t - t_baro0) / tau_f)``;
    - the low-pass's lag: ``y' = (x - y) / tau_f`` leaves the error ``e = y - x`` with
      ``e' = -e / tau_f - x'``, so ``e = -tau_f LP(x')``: the low-passed climb rate times
      ``tau_f`` (0.53 s at 0.3 Hz: 1 m at a 2 m/s climb), the climb rate being ``-v_D`` of the
      restarted INS.

    Parameters
    ----------
    t : (n,) float64
        Times, s, increasing (the INS samples).
    velocity_down : (n,) float64
        The INS's down velocity there, m/s.
    t_baro0 : float
        Time of the first baro sample, where the low-pass starts, s.
    sensors : SensorSpec
    options : SeparateOptions
    """
    steady = baro_sigma(sensors, options)
    f_c = options.baro_lowpass_hz
    if not f_c or t.size < 2:
        return np.full(t.size, steady)
    tau_f = 1.0 / (2.0 * math.pi * f_c)
    white = sensors.baro.noise_sigma_m
    kept = min(1.0, math.pi * f_c / sensors.baro.rate_hz)  # of the white variance, as baro_sigma
    start = white**2 * (1.0 - kept) * np.exp(-2.0 * np.maximum(t - t_baro0, 0.0) / tau_f)
    rate = (t.size - 1) / (t[-1] - t[0])
    lag = tau_f * lowpass(np.asarray(velocity_down, float), rate, f_c)
    return np.sqrt(steady**2 + start + lag**2)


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


#: how far apart two times may be and still count as the same instant, s: well below any IMU
#: period (1 ms at 1 kHz) and far above the rounding of times on a float64 clock (1e-13 s at
#: 1000 s) or of nanosecond timestamps (5e-10 s)
TIME_TOL_S = 1e-6


@dataclass(frozen=True)
class RestartSchedule:
    """The separate scheme's restart epochs and the GNSS epoch each one uses.

    Attributes
    ----------
    t : (m,) float64
        Restart epochs, s.
    imu_row : (m,) int64
        Row in the IMU samples after the start at or after each epoch (within ``TIME_TOL_S``).
    fix : (m,) int64
        The GNSS epoch used: the last at or before the restart epoch (within ``TIME_TOL_S``).
    fresh : (m,) bool
        That epoch is usable and less than 1.5 receiver periods old: the restart has a fix.
    """

    t: FloatArray
    imu_row: NDArray[np.int64]
    fix: NDArray[np.int64]
    fresh: NDArray[np.bool_]


def restart_schedule(
    t_imu: FloatArray,
    t_gnss: FloatArray,
    usable: NDArray[np.bool_],
    start_t: float,
    restart_hz: float,
    gnss_rate_hz: float,
) -> RestartSchedule:
    """The restart epochs ``start_t + j / restart_hz`` (j >= 1) up to the last IMU sample.

    The epochs run on the scheme's own clock, not on the fix times: that serves any restart
    rate, whether or not it divides the receiver's, and a receiver whose epochs are offset or
    jitter, the last fix being extrapolated to the restart's IMU sample by its velocity. When
    the epochs nominally fall on fix times (a start at a fix, a rate dividing the receiver's),
    ``start_t + j / restart_hz`` and the fix time differ only by rounding, either way: both
    comparisons (the IMU sample at or after the epoch, the fix at or before it) allow
    ``TIME_TOL_S``, so that such a restart uses the fix of its own time and not the one a
    receiver period older.

    Parameters
    ----------
    t_imu : (n,) float64
        The IMU samples after the start, s, increasing.
    t_gnss : (g,) float64
        The GNSS epochs, s, increasing.
    usable : (g,) bool
        Epochs with a usable fix (finite position and velocity).
    start_t : float
        The start, s.
    restart_hz : float
        Restart rate, Hz (> 0).
    gnss_rate_hz : float
        The receiver's nominal rate, Hz: a fix older than 1.5 periods is not fresh.
    """
    t_restart = start_t + np.arange(1, int((t_imu[-1] - start_t) * restart_hz) + 2) / restart_hz
    idx = np.searchsorted(t_imu, t_restart - TIME_TOL_S)
    keep = idx < t_imu.size
    t_restart, idx = t_restart[keep], idx[keep]
    if t_gnss.size == 0:
        none = np.zeros(idx.size, np.int64)
        return RestartSchedule(t_restart, idx.astype(np.int64), none, none.astype(bool))
    k = np.searchsorted(t_gnss, t_restart + TIME_TOL_S, side="right") - 1
    k = np.clip(k, 0, t_gnss.size - 1)
    age = t_restart - t_gnss[k]
    fresh = usable[k] & (age > -TIME_TOL_S) & (age < 1.5 / max(gnss_rate_hz, 1e-9))
    return RestartSchedule(t_restart, idx.astype(np.int64), k.astype(np.int64), fresh)


def run_separate(
    log: FlightLog,
    start: NavState,
    sensors: SensorSpec,
    options: SeparateOptions | None = None,
    undulation_m: float | None = None,
    start_sigma: StartSigma | None = None,
    baro_offset_m: float | None = None,
    thin_hz: float | None = None,
) -> Solution:
    """Run the separate scheme on a log from ``start``.

    Parameters
    ----------
    log : FlightLog
        Needs ``imu`` and ``gnss`` (and ``baro`` for baro height).
    start : NavState
        Initial state (ellipsoidal height), e.g. from :func:`replay.initial.initial_state`.
    sensors : SensorSpec
        Error models: the receiver filter's GNSS model, the sigmas at a restart and the IMU's
        errors that make them grow (:func:`free_ins_sigma`).
    options : SeparateOptions, optional
        Default ``SeparateOptions()``: baro height, 10 Hz, no height restart in GNSS outages.
    undulation_m : float, optional
        Geoid undulation of the site (MSL -> ellipsoid); None: calibrate against GNSS.
    start_sigma : StartSigma, optional
        1-sigma of ``start``'s errors; default ``StartSigma()``: position and velocity as a fix,
        the height as the height source, the attitude exact.
    baro_offset_m : float, optional
        Added to the baro altitudes to put them on the INS's datum (the replay computes it once
        for both schemes); None: from the undulation, else calibrated against GNSS here.

    thin_hz : float, optional
        Keep the solution only at the rows of the judging grid of this rate
        (:func:`replay.metrics.grid_rows`), its sigma computed there alone; None (the default):
        at every IMU sample. The restart innovations are the same either way.
    Returns
    -------
    Solution
        At the IMU samples after ``start.t``, with ``sigma_position_n`` and ``sigma_velocity_n``
        (n, 3) from :func:`free_ins_sigma`.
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
    fix = usable_epochs(gnss)
    # a restart is as good as its fix: the receiver's accuracy with the spec's (gnss_noise)
    chosen = gnss_noise(gnss, spec, options.gnss_accuracy).sigma
    sig_p_fix, sig_v_fix = chosen[:, :3].copy(), chosen[:, 3:].copy()
    if options.receiver_kf:
        g_geo, g_vel, sig_p_fix, sig_v_fix = receiver_filter(gnss, spec, options.receiver_accel_psd)
        g_geo[:, 2] += und if gnss.height_datum == "msl" else 0.0
        notes["receiver"] = "Kalman filter per NED axis (GM position and velocity errors)"
    imu, imu_notes = _imu_prepared(log.imu, options, log)
    if imu_notes:
        notes["imu"] = imu_notes
    t_imu = imu.t[first_after(imu, start.t) :]  # the times of the increments mechanize takes
    # a fix restarts the horizontal position; the height, the horizontal and the vertical
    # velocity where the receiver gives them (GPS_RAW_INT has no vertical velocity)
    usable = fix & np.all(np.isfinite(g_geo[:, :2]), axis=1)
    schedule = restart_schedule(
        t_imu, gnss.t, usable, float(start.t), options.restart_hz, spec.rate_hz
    )
    t_restart, idx, k, fresh = schedule.t, schedule.imu_row, schedule.fix, schedule.fresh
    lead = t_imu[idx] - gnss.t[k]  # extrapolate the fix to the IMU sample by its velocity
    values = np.zeros((idx.size, 6))
    vel = np.nan_to_num(g_vel[k])
    rates = earth.geodetic_rates(g_geo[k, 0], g_geo[k, 2], vel)
    values[:, :3] = g_geo[k] + rates * lead[:, None]
    values[:, 3:] = vel
    has_ne = np.all(np.isfinite(g_vel[k, :2]), axis=1)
    has_down = np.isfinite(g_vel[k, 2])
    flags = np.where(fresh, RESET_HORIZONTAL, 0)
    flags |= np.where(fresh & has_ne, RESET_VELOCITY_NE, 0)
    flags |= np.where(fresh & has_down, RESET_VELOCITY_DOWN, 0)
    if options.height_source == "gnss":
        flags = np.where(fresh & np.isfinite(g_geo[k, 2]), flags | RESET_HEIGHT, flags)
    else:
        t_b, h_b, datum_note = baro_height(log, undulation_m, g_height, options, baro_offset_m)
        values[:, 2] = np.interp(t_imu[idx], t_b, h_b)
        use = fresh | options.baro_during_outage
        flags = np.where(use, flags | RESET_HEIGHT, flags)
        notes["baro datum"] = datum_note
    keep = flags > 0
    resets = Resets(
        index=idx[keep].astype(np.int64), values=values[keep], flags=flags[keep].astype(np.int64)
    )
    notes["restarts"] = f"{int(fresh.sum())} with GNSS of {t_restart.size} epochs"
    # restart epochs with a usable fix in the second before: the ones that could have used one
    last = np.searchsorted(gnss.t[usable], t_restart + TIME_TOL_S, side="right") - 1
    t_last = gnss.t[usable][np.clip(last, 0, None)] if usable.any() else t_restart
    near = int(np.sum((last >= 0) & (t_restart - t_last < 1.0)))
    if fresh.sum() < near / 2:
        notes["GNSS use"] = (
            f"{options.label()} restarted on {int(fresh.sum())} of {near} restart epochs with a "
            f"fix in the second before: a fix older than 1.5 periods of the spec's "
            f"{spec.rate_hz:g} Hz is not used (is the receiver slower than the spec says?)"
        )
    notes["baro during outages"] = str(options.baro_during_outage)
    nav = replace(mechanize(imu, start, resets), height_datum=datum)
    s0 = start_sigma or StartSigma()
    pv = (flags & RESET_HORIZONTAL) > 0
    hh = (flags & RESET_HEIGHT) > 0
    if options.height_source == "baro":
        assert log.baro is not None
        s_baro = baro_height_sigma(nav.t, nav.velocity_n[:, 2], log.baro.t[0], sensors, options)
        sigma_h0, sigma_h = float(s_baro[0]), s_baro[idx[hh]]
    else:
        sigma_h0, sigma_h = spec.position_sigma_m, sig_p_fix[k[hh], 2]
    p0 = np.full((1, 2), _or(s0.position_m, spec.position_sigma_m))
    v0 = np.full((1, 3), _or(s0.velocity_mps, spec.velocity_sigma_mps))
    # the rows kept, and the samples just before the horizontal restarts (restart_innovations)
    before = np.maximum(idx[pv] - 1, 0)
    kept = None if thin_hz is None else np.flatnonzero(grid_rows(nav.t, thin_hz))
    at = None if kept is None else np.union1d(kept, before)
    sigma = free_ins_sigma(
        nav,
        sensors.imu,
        float(start.t),
        np.asarray(start.velocity_n, float),
        np.concatenate([[start.t], t_imu[idx[pv]]]),
        np.vstack([p0, sig_p_fix[k[pv], :2]]),
        np.vstack([v0, sig_v_fix[k[pv]]]),
        np.concatenate([[start.t], t_imu[idx[hh]]]),
        np.concatenate([[_or(s0.height_m, sigma_h0)], sigma_h]),
        s0.tilt_rad,
        s0.heading_rad,
        at=at,
    )
    if at is None:
        sigma_before = sigma.position_n[before, :2]
    else:
        sigma_before = sigma.position_n[np.searchsorted(at, before), :2]
        sigma = _sigma_rows(sigma, np.searchsorted(at, kept))
    notes["sigma"] = (
        "free INS since the last restart, from the spec's IMU errors (replay.separate."
        f"free_ins_sigma); start attitude 1-sigma tilt {math.degrees(s0.tilt_rad):g} deg, "
        f"heading {math.degrees(s0.heading_rad):g} deg"
        + (" (taken as exact)" if s0.tilt_rad == 0.0 and s0.heading_rad == 0.0 else "")
    )
    innovations = restart_innovations(
        nav, sigma_before, idx[pv], k[pv], values[pv], sig_p_fix, spec, gnss.t
    )
    return Solution(
        scheme=options.label(),
        nav=nav if kept is None else nav.rows(kept),
        sigma_position_n=sigma.position_n,
        sigma_velocity_n=sigma.velocity_n,
        notes=notes,
        innovations={"gnss_position": innovations} if innovations is not None else {},
    )


def _velocity_integral(
    t0: float, v0: FloatArray, t: FloatArray, velocity_n: FloatArray
) -> FloatArray:
    """The trapezoid integral of the velocity from ``t0`` (start velocity ``v0``) to each of
    the times ``t`` (n,), NED m, (n, 3): the displacement since the start.

    One (n, 3) array (the increments, summed in place) and the steps (n,): an hour's 400 Hz
    solution is 1.44 M rows, and the sum with the start prepended to copies of the velocity
    and time took six full-rate arrays (about 0.2 GB).
    """
    out = np.empty_like(velocity_n, dtype=float)
    if not t.size:
        return out
    np.add(velocity_n[1:], velocity_n[:-1], out=out[1:])
    out[0] = v0 + velocity_n[0]
    steps = np.empty(t.size)
    steps[0] = t[0] - t0
    np.subtract(t[1:], t[:-1], out=steps[1:])
    steps *= 0.5
    out *= steps[:, None]
    return np.cumsum(out, axis=0, out=out)


def _sigma_rows(sigma: FreeInsSigma, rows: NDArray[np.int64]) -> FreeInsSigma:
    return FreeInsSigma(
        sigma.position_n[rows], sigma.velocity_n[rows], sigma.tilt[rows], sigma.heading[rows]
    )


def restart_innovations(
    nav: NavStream,
    sigma_before: FloatArray,
    rows: NDArray[np.int64],
    fixes: NDArray[np.int64],
    values: FloatArray,
    sigma_fix: FloatArray,
    receiver: GnssSpec,
    t_fix: FloatArray,
) -> Innovations | None:
    """The fixes against the free INS just before each horizontal restart, north and east.

    At restart ``j`` the INS has run free since restart ``j-1``; its position just before the
    restart (the sample before, carried on by its velocity) minus the fix it restarts on is
    ``y_j = e_{j-1} + d_j - e_j``: the previous fix's error, the INS drift since, and this
    fix's error. Its variance per axis is the scheme's own sigma there (``e_{j-1}`` and the
    drift: :func:`free_ins_sigma`) plus this fix's, less twice their covariance: the receiver's
    Gauss-Markov part decorrelates over its ``tau`` (``2 rho sigma_gm^2``, ``rho =
    exp(-dt / tau)``), a satellite-segment error held for the run is shared whole, and a
    restart on the fix the previous one used shares all of it (variance: the drift alone).
    NIS is ``sum y^2 / var``, 2 expected. None with fewer than two restarts.

    Parameters
    ----------
    nav : NavStream
        The restarted INS, one row per IMU sample.
    sigma_before : (m, 2) float64
        Its own 1-sigma north and east (m) at the sample before each of ``rows`` (row 0 at
        ``rows == 0``, left out).
    rows : (m,) int64
        The IMU rows of the horizontal restarts (the state after each reset).
    fixes : (m,) int64
        The GNSS epoch each restarts on.
    values : (m, 6) float64
        The restart state (lat, lon, height, velocity): the fix carried to the sample.
    sigma_fix : (n_fix, 3) float64
        Each fix's 1-sigma per NED axis, m.
    receiver : GnssSpec
        The receiver's error model: its correlated parts.
    t_fix : (n_fix,) float64
        Fix times, s.
    """
    keep = rows > 0
    rows, fixes, values = rows[keep], fixes[keep], values[keep]
    sigma_before = sigma_before[keep]
    if rows.size < 2:
        return None
    before = rows - 1
    dt = nav.t[rows] - nav.t[before]
    lat, lon, h = nav.lat[before], nav.lon[before], nav.height_m[before]
    r_m, r_n = earth.radii(lat)
    v = nav.velocity_n[before]
    lat_pre = lat + v[:, 0] * dt / (r_m + h)
    lon_pre = lon + v[:, 1] * dt / ((r_n + h) * np.cos(lat))
    y = np.column_stack(
        [(lat_pre - values[:, 0]) * (r_m + h), (lon_pre - values[:, 1]) * (r_n + h) * np.cos(lat)]
    )
    own = sigma_before**2  # the previous fix's error and the drift since
    this = sigma_fix[fixes, :2] ** 2
    same = np.concatenate([[False], fixes[1:] == fixes[:-1]])
    gap = np.concatenate([[np.inf], t_fix[fixes[1:]] - t_fix[fixes[:-1]]])
    gm = receiver.position_gm
    rho = np.exp(-gap / gm.tau_s) if gm.tau_s > 0 else np.zeros(gap.size)
    shared = rho * gm.sigma**2
    if receiver.position_sv_mode == "run":  # drawn once: the same in every fix
        shared = shared + np.where(np.isfinite(gap), receiver.position_sv_sigma_m**2, 0.0)
    var = own + this - 2.0 * shared[:, None]
    var = np.where(same[:, None], own - this, var)  # the same fix: the drift alone
    var = np.maximum(var, 1e-6)
    nis = np.sum(y**2 / var, axis=1)
    t = nav.t[rows]
    return Innovations(t, y, var, nis, np.ones(t.size, bool), var, var)


def _or(value: float | None, default: float) -> float:
    return default if value is None else float(value)


# --- the scheme's sigma: a free INS since its last restart ------------------------------------


@dataclass(frozen=True)
class StartSigma:
    """1-sigma per axis of the start state's errors: the sigma model before the first restart.

    Attributes
    ----------
    position_m, velocity_mps : float, optional
        Horizontal position (m) and velocity (m/s) per axis; None: the receiver's
        (``spec.gnss.position_sigma_m``, ``velocity_sigma_mps``).
    height_m : float, optional
        m; None: the baro's (:func:`baro_sigma`, baro height) or the receiver's (GNSS height).
    tilt_rad, heading_rad : float
        Attitude error per horizontal axis and about the vertical, rad. 0 (the default): the
        start attitude is taken as exact, e.g. a start from truth. The attitude is never reset,
        so this sigma is carried through the whole flight.
    """

    position_m: float | None = None
    height_m: float | None = None
    velocity_mps: float | None = None
    tilt_rad: float = 0.0
    heading_rad: float = 0.0


@dataclass(frozen=True)
class FreeInsSigma:
    """The separate scheme's 1-sigma at its samples (:func:`free_ins_sigma`).

    Attributes
    ----------
    position_n, velocity_n : (n, 3) float64
        NED, m and m/s.
    tilt, heading : (n,) float64
        Attitude error per horizontal axis and about the vertical, rad.
    """

    position_n: FloatArray
    velocity_n: FloatArray
    tilt: FloatArray
    heading: FloatArray


def gm_integral_variance(tau: FloatArray, sigma: float, tau_c: float, order: int) -> FloatArray:
    """Variance of a stationary Gauss-Markov process integrated ``order`` (1 or 2) times.

    With ``x = tau / tau_c`` and the process ``sigma`` (unit u), exactly::

        order 1: Var int_0^tau d     = 2 sigma^2 tau_c^2 (x - 1 + e^-x)                 (u s)^2
        order 2: Var int_0^tau int d = sigma^2 tau_c^4 (2x^3/3 - x^2 + 2 - 2(1+x) e^-x)  (u s^2)^2

    which tend to ``(sigma tau)^2`` and ``(sigma tau^2 / 2)^2``, a random constant, for
    ``tau << tau_c``. For ``x < 1e-2`` the order-2 form is summed as its series (the closed form
    cancels there).

    Parameters
    ----------
    tau : (n,) float64
        Integration time, s (>= 0).
    sigma, tau_c : float
        The process's stationary sigma and correlation time (s).
    order : {1, 2}
    """
    x = np.asarray(tau, dtype=float) / tau_c
    if order == 1:
        return 2.0 * sigma**2 * tau_c**2 * (x + np.expm1(-x))
    if order != 2:
        raise ValueError("order must be 1 or 2")
    with np.errstate(over="ignore"):
        closed = 2 * x**3 / 3 - x**2 + 2 - 2 * (1 + x) * np.exp(-x)
    series = x**4 / 4 - x**5 / 15 + x**6 / 72 - x**7 / 420
    return sigma**2 * tau_c**4 * np.where(x < 1e-2, series, closed)


def gyro_attitude_variance(t: FloatArray, gyro: InertialSensorSpec) -> FloatArray:
    """Variance of the attitude error per axis after ``t`` s of free integration, rad^2, (n,).

    ``(b_g t)^2 + 2 s_g^2 c_g^2 (t / c_g - 1 + e^(-t / c_g)) + N_g^2 t``: the gyro's bias
    ``b_g``, its Gauss-Markov drift ``(s_g, c_g)`` integrated (:func:`gm_integral_variance`) and
    its angle random walk ``N_g`` (rad/s/sqrt(Hz)). Each body axis alike, so the same on every
    navigation axis whatever the attitude (bias held in the navigation frame: an upper bound
    when the vehicle turns).

    Parameters
    ----------
    t : (n,) float64
        Time since the attitude was last known, s.
    gyro : InertialSensorSpec
    """
    t = np.asarray(t, dtype=float)
    return (
        (gyro.bias_sigma * t) ** 2
        + gm_integral_variance(t, gyro.drift.sigma, gyro.drift.tau_s, 1)
        + gyro.noise_density**2 * t
    )


def free_ins_sigma(
    nav: NavStream,
    imu: ImuSpec,
    t0: float,
    v0: FloatArray,
    t_pv: FloatArray,
    sigma_ne: FloatArray,
    sigma_v: FloatArray,
    t_h: FloatArray,
    sigma_h: FloatArray,
    tilt0: float = 0.0,
    heading0: float = 0.0,
    at: NDArray[np.int64] | None = None,
) -> FreeInsSigma:
    """1-sigma of a free inertial solution restarted at given times, from the IMU's spec.

    The error growth is the free INS's over the flight's minutes (Schuler and Earth-rate
    coupling, about 84 min and 24 h, left out), per axis with ``T`` the time since the start
    and ``tau`` the time since the channel's last restart at ``T_r = T - tau``:

    *Attitude* (never reset) integrates the gyro errors from the start: bias ``b_g``, Gauss-
    Markov drift ``(s_g, c_g)`` and angle random walk ``N_g``::

        V_psi(T) = psi0^2 + (b_g T)^2 + 2 s_g^2 c_g^2 (T/c_g - 1 + e^(-T/c_g)) + N_g^2 T

    (``psi0`` = ``tilt0`` for the tilt, ``heading0`` for the heading). Over a restart window
    the tilt is ``psi(T_r) + w tau'`` with the rate ``w`` = bias + drift at ``T_r``, of variance
    ``V_w = b_g^2 + s_g^2`` and covariance ``C(T_r) = b_g^2 T_r + s_g^2 c_g (1 - e^(-T_r/c_g))``
    with ``psi(T_r)``, plus the random walk since ``T_r``. The drift is held at its value at the
    restart through the window (it decorrelates over ``c_g``, 100 s on the VN-100): that bounds
    its effect from above.

    *Horizontal velocity* restarts at the receiver's ``sigma_v0`` and adds the accelerometer
    bias ``b_a``, its drift ``(s_a, c_a)``, its velocity random walk ``N_a`` and gravity acting
    through the tilt::

        sigma_v^2 = sigma_v0^2 + (b_a tau)^2 + G1_a(tau) + N_a^2 tau
                    + g^2 [V_psi(T_r) tau^2 + C(T_r) tau^3 + V_w tau^4 / 4 + N_g^2 tau^3 / 3]
                    + V_head(T) dv_perp^2

    ``G1_a``: :func:`gm_integral_variance` of order 1. The last term is the heading error
    acting on the horizontal specific force, whose integral since the restart is the velocity
    change ``dv`` (for north, ``dv_east``; for east, ``dv_north``), with the heading held at its
    sigma at ``T``.

    *Horizontal position* restarts at the receiver's ``sigma_p0`` and is the integral::

        sigma_p^2 = sigma_p0^2 + (sigma_v0 tau)^2 + (b_a tau^2 / 2)^2 + G2_a(tau) + N_a^2 tau^3 / 3
                    + g^2 [V_psi(T_r) tau^4 / 4 + C(T_r) tau^5 / 6 + V_w tau^6 / 36
                           + N_g^2 tau^5 / 20]
                    + V_head(T) dp_perp^2,    dp = int_{T_r}^{T} (v - v(T_r)) dt

    *Vertical*: the velocity as the horizontal one without the gravity term, the tilt acting on
    the horizontal specific force instead (``V_psi(T) |dv_horizontal|^2``); the height, when it
    restarted with the velocity, as the horizontal position without the gravity term (with
    ``V_psi(T) |dp_horizontal|^2``). When the height restarts alone (baro height in GNSS
    outages), ``sigma_h^2 = sigma_h0^2 + (sigma_vD(T) tau_h)^2``: the integral of a velocity
    error whose sigma grows, bounded by its sigma now.

    Each triad's axes are alike, so a body-axis error has the same variance on every NED
    axis whatever the attitude. A bias is held constant in the navigation frame: turns that
    rotate it there make the true growth smaller, never larger.

    Parameters
    ----------
    nav : NavStream
        The restarted INS, (n,) samples after ``t0``.
    imu : ImuSpec
        The IMU's error model.
    t0 : float
        Start time of the integration, s.
    v0 : (3,) float64
        Start velocity, NED m/s.
    t_pv : (m,) float64
        Restarts of horizontal position and velocity, s, increasing; the first is ``t0``.
    sigma_ne, sigma_v : (m, 2), (m, 3) float64
        Their 1-sigma at each restart (m, m/s).
    t_h : (k,) float64
        Restarts of the height, s, increasing; the first is ``t0``. Each velocity restart is
        one of them.
    sigma_h : (k,) float64
        The height's 1-sigma at each, m.
    tilt0, heading0 : float
        The start attitude's 1-sigma, rad.
    at : (k,) int64, optional
        Only these rows of ``nav`` (the sigma is pointwise: the rows a caller keeps); all rows
        by default.

    Returns
    -------
    FreeInsSigma
        At ``nav``'s rows, or at ``at``.
    """
    rows = slice(None) if at is None else np.asarray(at, np.int64)
    t = nav.t[rows]
    acc, gyr = imu.accel, imu.gyro
    g = earth.gravity(nav.lat[rows], nav.height_m[rows])[:, None]
    # the INS velocity and its integral from t0 at the rows and at the restarts
    velocity_n = nav.velocity_n[rows]
    integral = _velocity_integral(t0, np.asarray(v0, float), nav.t, nav.velocity_n)
    c_now = integral[rows]

    def accel_terms(tau: FloatArray) -> tuple[FloatArray, FloatArray]:  # velocity, position
        d = acc.drift
        var_v = (
            (acc.bias_sigma * tau) ** 2
            + gm_integral_variance(tau, d.sigma, d.tau_s, 1)
            + acc.noise_density**2 * tau
        )
        var_p = (
            (0.5 * acc.bias_sigma * tau**2) ** 2
            + gm_integral_variance(tau, d.sigma, d.tau_s, 2)
            + acc.noise_density**2 * tau**3 / 3
        )
        return var_v, var_p

    big_t = t - t0
    v_gyro = gyro_attitude_variance(big_t, gyr)
    v_tilt, v_head = tilt0**2 + v_gyro, heading0**2 + v_gyro
    # horizontal position and velocity, and the vertical velocity, since their restart
    i = np.searchsorted(t_pv, t, side="right") - 1
    r = np.searchsorted(nav.t, t_pv[i])  # the restart's row (or the first row after t0)
    at_start = t_pv[i] <= t0  # before the first row: the start state
    v_r = np.where(at_start[:, None], np.asarray(v0, float), nav.velocity_n[r])
    c_r = np.where(at_start[:, None], 0.0, integral[r])
    tau = t - t_pv[i]
    t_r = t_pv[i] - t0
    dv = velocity_n - v_r
    dp = c_now - c_r - v_r * tau[:, None]
    acc_v, acc_p = accel_terms(tau)
    d = gyr.drift
    v_rate = gyr.bias_sigma**2 + d.sigma**2
    cov = gyr.bias_sigma**2 * t_r - d.sigma**2 * d.tau_s * np.expm1(-t_r / d.tau_s)
    v_r = tilt0**2 + gyro_attitude_variance(t_r, gyr)
    n_g2 = gyr.noise_density**2
    tilt_v = v_r * tau**2 + cov * tau**3 + v_rate * tau**4 / 4 + n_g2 * tau**3 / 3
    tilt_p = v_r * tau**4 / 4 + cov * tau**5 / 6 + v_rate * tau**6 / 36 + n_g2 * tau**5 / 20
    s0v = sigma_v[i]
    var_v = s0v**2 + acc_v[:, None]
    var_v[:, :2] += g**2 * tilt_v[:, None] + v_head[:, None] * dv[:, 1::-1] ** 2
    var_v[:, 2] += v_tilt * (dv[:, 0] ** 2 + dv[:, 1] ** 2)
    var_p = np.empty((t.size, 3))
    var_p[:, :2] = (
        sigma_ne[i] ** 2
        + (s0v[:, :2] * tau[:, None]) ** 2
        + acc_p[:, None]
        + g**2 * tilt_p[:, None]
        + v_head[:, None] * dp[:, 1::-1] ** 2
    )
    # height: with the velocity (exact as above), or alone since (bounded)
    j = np.searchsorted(t_h, t, side="right") - 1
    tau_h = t - t_h[j]
    with_v = t_h[j] == t_pv[i]
    together = (
        sigma_h[j] ** 2 + (s0v[:, 2] * tau) ** 2 + acc_p + v_tilt * (dp[:, 0] ** 2 + dp[:, 1] ** 2)
    )
    alone = sigma_h[j] ** 2 + var_v[:, 2] * tau_h**2
    var_p[:, 2] = np.where(with_v, together, alone)
    return FreeInsSigma(
        position_n=np.sqrt(var_p),
        velocity_n=np.sqrt(var_v),
        tilt=np.sqrt(v_tilt),
        heading=np.sqrt(v_head),
    )
