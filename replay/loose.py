"""The loosely coupled INS/GNSS/baro filter: a 22-state error-state Kalman filter, closed loop.

Between filter epochs the INS (``replay.strapdown``) integrates the IMU samples corrected by
the current sensor-error estimates. The epochs are the GNSS epochs, and during GNSS outages one
per ``update_interval_s`` (0.1 s). Each baro sample's innovation is taken against the INS at its
own time; the samples wait for the next epoch and update it one by one after its covariance
step (sequential scalar updates, O(n^2) each, with the sample's age on the down-velocity error,
and each with its own gate). So the 22x22 covariance step runs at 10 Hz, not per baro sample,
as in PX4 EKF2 and ArduPilot EKF3. ``update_interval_s=0`` makes every baro sample an epoch.
At each epoch the covariance is propagated over the elapsed interval (``Phi = I + F dt +
(F dt)^2 / 2`` with F from ``replay.error_model`` at the current state, ``Qd`` exact per
SPEC.md) and the measurements of that epoch update it:

- baro height: ``y = h_ins - (h_baro - dH_est)``, H = -1 on the down-position error and -1 on
  the baro state (SPEC.md's row, in NED);
- GNSS position (north, east, and down when the height source is GNSS) and velocity, INS minus
  receiver, H = I on the position / velocity errors.

The INS is propagated to the measurement time (position extrapolated by the velocity from the
last IMU sample). After each update the navigation errors are fed back into the INS and the
sensor errors into the IMU compensation (the drift and baro parts decaying with their
correlation times between epochs), and the error state is reset to zero.

Coloured GNSS noise: SPEC.md's GNSS errors are Gauss-Markov with tau = 1 s sampled at 10 Hz; the
default ``coloured_noise="inflate"`` multiplies the Gauss-Markov part of R by
``(1 + rho) / (1 - rho)``, ``rho = exp(-dt / tau)`` (the variance of the mean of correlated
samples: the filter then takes in no more information than the independent samples hold), and
gates with the uninflated R so that the gate keeps its meaning. ``"white"`` treats them as white
(inconsistent: for comparison).

Gating: a chi-square test on each GNSS measurement vector and on each baro sample
(``gate_probability``); GNSS position (or velocity) rejected for longer than ``glitch_reset_s``
resets the INS position (velocity) to the receiver's and its covariance to the receiver's
noise, each on its own timer, as ArduPilot's GLITCH_RAD does; baro rejected that long resets
the INS height to the baro's (ArduPilot's height timeout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from replay import earth, heights, kalman
from replay.error_model import (
    ACC_BIAS,
    ACC_DRIFT,
    ATT,
    BARO,
    GYRO_BIAS,
    GYRO_DRIFT,
    N_STATES,
    POS,
    VEL,
    noise_into,
    transition_into,
)
from replay.flightlog import FIX_3D, FlightLog, GnssStream, ImuStream, NavStream
from replay.loose_kernel import node_flags
from replay.rotation import (
    mat_from_quat,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    skew,
)
from replay.solution import Solution
from replay.specs import SensorSpec
from replay.strapdown import NavState, mechanize

FloatArray = NDArray[np.float64]
F_REFRESH_S = 0.1  # how often F and Qd are rebuilt, s


@dataclass(frozen=True)
class LooseOptions:
    """Configuration of the loosely coupled filter (module docstring)."""

    height_source: str = "baro"
    coloured_noise: str = "inflate"
    gate_probability: float = 0.999
    glitch_reset_s: float = 5.0
    lever_arm_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    update_interval_s: float = 0.1

    def label(self) -> str:
        return f"loose/{self.height_source}"


@dataclass(frozen=True)
class InitialUncertainty:
    """1-sigma of the initial state errors."""

    position_ne_m: float
    height_m: float
    velocity_mps: float
    tilt_rad: float
    heading_rad: float


@dataclass(frozen=True)
class Innovations:
    """One measurement kind at the epochs it was offered to the filter.

    Attributes
    ----------
    t : (k,) float64
        Epoch times, s.
    innovation, s_diag : (k, m) float64
        INS-minus-sensor innovation and the diagonal of its covariance ``H P H' + R`` (the
        filter's R), in the measurement's units (m, m/s).
    nis : (k,) float64
        Normalised innovation squared with the gating R.
    accepted : (k,) bool
        The gate's decision.
    """

    t: FloatArray
    innovation: FloatArray
    s_diag: FloatArray
    nis: FloatArray
    accepted: NDArray[np.bool_]


@dataclass(frozen=True)
class SmootherNodes:
    """What :func:`replay.smoother.smooth` needs, per filter epoch (``store_smoother=True``).

    ``x_plus`` (n, 22) is the update's correction, ``p_plus`` / ``p_minus`` (n, 22, 22) the
    covariance after / before the update, ``phi`` (n, 22, 22) the transition that led to
    ``p_minus``, ``reset`` (n,) whether a GLITCH_RAD-style reset happened at the epoch (not a
    Kalman update: the backward pass restarts there); ``t``, ``geo`` (lat rad, lon rad,
    height m), ``velocity_n``, ``quat_nb`` and ``sensor_errors`` (n, 13) the filter's state
    after the epoch, one row per epoch.
    """

    x_plus: FloatArray
    p_plus: FloatArray
    p_minus: FloatArray
    phi: FloatArray
    reset: NDArray[np.bool_]
    t: FloatArray
    geo: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    sensor_errors: FloatArray
    height_datum: str

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.x_plus, self.p_plus, self.p_minus, self.phi))


@dataclass(frozen=True)
class Diagnostics:
    """Per filter epoch and per measurement: what the filter did (columnar arrays).

    Attributes
    ----------
    t : (n,) float64
        Epoch times, s.
    sigma : (n, 22) float64
        sqrt(diag P) after each epoch, in the states' units (error_model's slices).
    sensor_errors : (n, 13) float64
        The IMU and baro compensation after each epoch: accel bias, accel drift (m/s^2), gyro
        bias, gyro drift (rad/s), baro error (m); body FRD.
    innovations : dict
        ``"baro"``, ``"gnss_position"``, ``"gnss_velocity"`` -> :class:`Innovations`.
    rejected : dict
        Gated-out measurements per kind.
    resets : int
        GLITCH_RAD-style resets to the receiver.
    solution_rows : (n,) bool
        The epochs that are rows of the solution (all but the earlier of two epochs with no IMU
        sample between them): ``sigma[solution_rows]`` lines up with ``solution.nav``.
    smoother : SmootherNodes or None
        With ``store_smoother=True``.
    """

    t: FloatArray
    sigma: FloatArray
    sensor_errors: FloatArray
    innovations: dict[str, Innovations]
    rejected: dict[str, int]
    resets: int
    solution_rows: NDArray[np.bool_]
    smoother: SmootherNodes | None = None

    def arrays(
        self, kind: str
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """(t, innovation, S diagonal, NIS, accepted) of one measurement kind."""
        inn = self.innovations.get(kind)
        if inn is None:
            empty = np.zeros(0)
            return empty, empty, empty, empty, np.zeros(0, bool)
        return inn.t, inn.innovation, inn.s_diag, inn.nis, inn.accepted


@dataclass(frozen=True)
class LooseResult:
    """The solution at the IMU times and the filter's diagnostics."""

    solution: Solution
    diagnostics: Diagnostics


def baro_row(age_s: float = 0.0) -> FloatArray:
    """H of the baro height innovation ``h_ins - h_baro``: -1 on the down error, -1 on dH.

    For a sample taken ``age_s`` seconds before the epoch it updates, the down error then was
    ``e_down - age_s e_vdown``: +age_s on the down-velocity error.
    """
    h = np.zeros((1, N_STATES))
    h[0, POS.start + 2], h[0, BARO.start] = -1.0, -1.0
    h[0, VEL.start + 2] = age_s
    return h


def position_rows(n: int, arm_n: FloatArray | None = None) -> FloatArray:
    """H of the GNSS position innovation (north, east[, down]), INS minus receiver.

    With a lever arm (``arm_n = mat_nb @ imu_to_antenna_b``, m) the predicted antenna position
    ``p + mat_nb l`` also moves with the misalignment: ``d(mat_nb l) = [(mat_nb l) x] phi``.
    """
    h = np.zeros((n, N_STATES))
    h[:, POS.start : POS.start + n] = np.eye(n)
    if arm_n is not None:
        h[:, ATT] = skew(np.asarray(arm_n, float))[:n]
    return h


def velocity_rows(arm_v_n: FloatArray | None = None) -> FloatArray:
    """H of the GNSS velocity innovation, INS minus receiver.

    With a lever arm the antenna moves at ``v + mat_nb (omega_b x l)`` (``arm_v_n``, m/s; the
    earth and transport rates, 1e-4 of it, are left out), which moves with the misalignment as
    ``[arm_v_n x] phi``.
    """
    h = np.zeros((3, N_STATES))
    h[:, VEL] = np.eye(3)
    if arm_v_n is not None:
        h[:, ATT] = skew(np.asarray(arm_v_n, float))
    return h


def _inflation(dt: float, tau: float, mode: str) -> float:
    if mode == "white":
        return 1.0
    if mode != "inflate":
        raise ValueError("coloured_noise must be 'inflate' or 'white'")
    rho = math.exp(-dt / tau)
    return (1.0 + rho) / (1.0 - rho)


def _initial_covariance(sensors: SensorSpec, init: InitialUncertainty) -> FloatArray:
    p = np.zeros(N_STATES)
    p[0:2] = init.position_ne_m**2
    p[2] = init.height_m**2
    p[VEL] = init.velocity_mps**2
    p[6:8] = init.tilt_rad**2
    p[8] = init.heading_rad**2
    imu = sensors.imu
    p[ACC_BIAS] = imu.accel.bias_sigma**2
    p[ACC_DRIFT] = imu.accel.drift.sigma**2
    p[GYRO_BIAS] = imu.gyro.bias_sigma**2
    p[GYRO_DRIFT] = imu.gyro.drift.sigma**2
    p[21] = sensors.baro.dynamic_error.sigma**2
    return np.diag(np.maximum(p, 1e-30))


def _baro_heights(log: FlightLog, offset_m: float) -> tuple[FloatArray, FloatArray]:
    h, _ = heights.baro_altitudes(log.baro)
    return log.baro.t, h + offset_m


def run_loose(
    log: FlightLog,
    start: NavState,
    sensors: SensorSpec,
    init: InitialUncertainty,
    options: LooseOptions | None = None,
    baro_offset_m: float = 0.0,
    gnss_height_offset_m: float = 0.0,
    store_smoother: bool = False,
    engine: str = "compiled",
) -> LooseResult:
    """Run the loosely coupled filter on a log from ``start``.

    Parameters
    ----------
    sensors : SensorSpec
        The spec the filter believes (Q and R). It need not be the one that made the data:
        passing another one is a mis-tuning study.
    init : InitialUncertainty
        1-sigma of the initial errors (it should match how ``start`` was obtained).
    baro_offset_m, gnss_height_offset_m : float
        Added to baro altitudes and GNSS heights to put them on the INS's height datum (e.g. the
        geoid undulation for ISA altitudes and MSL GNSS heights).
    store_smoother : bool
        Keep what :func:`replay.smoother.smooth` needs at every filter epoch (three 22x22
        matrices, 11.6 kB an epoch: 0.42 GB per hour at 10 Hz epochs).
    engine : {"compiled", "python"}
        The numba loop (``replay.loose_kernel``) or this module's readable loop; the same
        equations and, as a test holds, the same results.
    """
    options = options or LooseOptions()
    spec = sensors
    if log.imu is None or log.gnss is None:
        raise ValueError("the loose filter needs an IMU and GNSS")
    use_baro = options.height_source == "baro"
    if options.height_source not in ("baro", "gnss"):
        raise ValueError("height_source must be 'baro' or 'gnss'")
    if use_baro and log.baro is None:
        raise ValueError("height_source 'baro' needs a barometer")
    if engine not in ("compiled", "python"):
        raise ValueError("engine must be 'compiled' or 'python'")
    gnss = log.gnss
    fix = (gnss.fix >= FIX_3D) & np.all(np.isfinite(gnss.velocity_n), axis=1)
    # the correlation between successive fixes depends on the log's GNSS interval, not the spec's
    t_fix = gnss.t[fix]
    g_dt = float(np.median(np.diff(t_fix))) if t_fix.size > 2 else 1.0 / spec.gnss.rate_hz
    infl_p = _inflation(g_dt, spec.gnss.position_gm.tau_s, options.coloured_noise)
    infl_v = _inflation(g_dt, spec.gnss.velocity_gm.tau_s, options.coloured_noise)
    gs = spec.gnss
    n_pos = 3 if not use_baro else 2
    prm = FilterParameters(
        r_pos=gs.position_sv_sigma_m**2 + gs.position_gm.sigma**2 * infl_p,
        r_pos_gate=gs.position_sigma_m**2,
        r_vel=gs.velocity_sys_sigma_mps**2 + gs.velocity_gm.sigma**2 * infl_v,
        r_vel_gate=gs.velocity_sigma_mps**2,
        r_baro=max(spec.baro.noise_sigma_m, 1e-3) ** 2,
        gate_pos=float(chi2.ppf(options.gate_probability, n_pos)),
        gate_vel=float(chi2.ppf(options.gate_probability, 3)),
        gate_baro=float(chi2.ppf(options.gate_probability, 1)),
        glitch_s=options.glitch_reset_s,
        tau_a=spec.imu.accel.drift.tau_s,
        tau_g=spec.imu.gyro.drift.tau_s,
        tau_b=spec.baro.dynamic_error.tau_s,
        n_a=spec.imu.accel.noise_density,
        n_g=spec.imu.gyro.noise_density,
        s_a=spec.imu.accel.drift.sigma,
        s_g=spec.imu.gyro.drift.sigma,
        s_b=spec.baro.dynamic_error.sigma,
        f_refresh=F_REFRESH_S,
    )
    # events: baro samples (baro mode) and GNSS epochs after the start; the filter epochs
    # among them: every usable GNSS epoch and at least one per update interval
    t_b, h_b = _baro_heights(log, baro_offset_m) if use_baro else (np.zeros(0), np.zeros(0))
    events = np.union1d(t_b[t_b > start.t], gnss.t[(gnss.t > start.t)])
    events = events[events <= log.imu.t[-1]]
    ev_baro, ev_gnss = _event_lookups(events, t_b, h_b, gnss.t)
    node = node_flags(events, ev_gnss, fix, float(start.t), float(options.update_interval_s))
    g_h = np.nan_to_num(gnss.height_m + gnss_height_offset_m)
    loop = _run_compiled if engine == "compiled" else _run_python
    raw = loop(
        log.imu,
        gnss,
        fix,
        g_h,
        start,
        _initial_covariance(spec, init),
        prm,
        events,
        node,
        ev_baro,
        ev_gnss,
        n_pos,
        use_baro,
        np.asarray(options.lever_arm_b, float),
        store_smoother,
    )
    return _assemble(
        raw, events[node], n_pos, gnss, gnss_height_offset_m, options, infl_p, infl_v, engine
    )


@dataclass(frozen=True)
class FilterParameters:
    """The filter's noise variances (m^2, (m/s)^2), gates (chi-square) and model constants (s,
    SI noise densities), as both loops take them."""

    r_pos: float
    r_pos_gate: float
    r_vel: float
    r_vel_gate: float
    r_baro: float
    gate_pos: float
    gate_vel: float
    gate_baro: float
    glitch_s: float
    tau_a: float
    tau_g: float
    tau_b: float
    n_a: float
    n_g: float
    s_a: float
    s_g: float
    s_b: float
    f_refresh: float

    def array(self) -> FloatArray:
        """The parameters in declaration order (``replay.loose_kernel.run``'s ``prm``)."""
        return np.array([getattr(self, f.name) for f in fields(self)], float)


class _Raw(NamedTuple):
    """What both loops return, in ``replay.loose_kernel.run``'s order: per epoch the state
    after it (time, lat/lon/height, velocity, quaternion, sigmas, compensation), the GNSS
    innovations (position 3, velocity 3), their S, NIS and gate decisions, the GLITCH resets,
    per baro sample (time, innovation, S, NIS, accepted), and the smoother's nodes (empty
    unless stored)."""

    t: FloatArray
    geo: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    sigma: FloatArray
    sensor_errors: FloatArray
    innovation: FloatArray
    s_diag: FloatArray
    nis: FloatArray
    accepted: NDArray[np.bool_]
    resets: int
    baro_t: FloatArray
    baro_innovation: FloatArray
    baro_s: FloatArray
    baro_nis: FloatArray
    baro_accepted: NDArray[np.bool_]
    x_plus: FloatArray
    p_plus: FloatArray
    p_minus: FloatArray
    phi: FloatArray
    reset: NDArray[np.bool_]


def _run_compiled(
    imu,
    gnss,
    fix,
    g_h,
    start,
    p0,
    prm,
    events,
    node,
    ev_baro,
    ev_gnss,
    n_pos,
    use_baro,
    lever,
    store,
) -> _Raw:
    """``replay.loose_kernel.run`` on the prepared arrays."""
    from replay.loose_kernel import run

    raw = run(
        imu.t,
        np.ascontiguousarray(imu.gyro_b),
        np.ascontiguousarray(imu.accel_b),
        imu.sample_kind == "point",
        events,
        node,
        ev_baro,
        ev_gnss,
        np.nan_to_num(gnss.lat),
        np.nan_to_num(gnss.lon),
        g_h,
        np.ascontiguousarray(np.nan_to_num(gnss.velocity_n)),
        fix,
        prm.array(),
        n_pos,
        use_baro,
        float(start.t),
        float(start.lat),
        float(start.lon),
        float(start.height_m),
        np.asarray(start.velocity_n, float).copy(),
        np.asarray(start.quat_nb, float).copy(),
        np.ascontiguousarray(p0),
        lever,
        store,
    )
    return _Raw(*raw)


def _run_python(
    imu,
    gnss,
    fix,
    g_h,
    start,
    p0,
    prm,
    events,
    node,
    ev_baro,
    ev_gnss,
    n_pos,
    use_baro,
    lever,
    store,
) -> _Raw:
    """The readable loop: the same equations and outputs as ``replay.loose_kernel.run``."""
    n_out = int(node.sum())
    n_st = n_out if store else 0
    out_t, geo, out_v, out_q = (
        np.empty(n_out),
        np.empty((n_out, 3)),
        np.empty((n_out, 3)),
        np.empty((n_out, 4)),
    )
    out_sig, out_comp = np.empty((n_out, N_STATES)), np.empty((n_out, 13))
    inn, inn_s = np.full((n_out, 6), np.nan), np.full((n_out, 6), np.nan)  # GNSS pos, vel
    nis, ok = np.full((n_out, 2), np.nan), np.zeros((n_out, 2), bool)
    baro: list[tuple[float, float, float, float, bool]] = []  # per sample: t, y, S, NIS, ok
    pending: list[tuple[float, float]] = []  # baro samples (t, innovation) for the next epoch
    st_x, st_pp = np.zeros((n_st, N_STATES)), np.empty((n_st, N_STATES, N_STATES))
    st_pm, st_phi = np.empty_like(st_pp), np.empty_like(st_pp)
    st_r = np.zeros(n_st, bool)  # a reset at the epoch: the smoother must not cross it
    comp = np.zeros(13)  # b_a, d_a, b_g, d_g, baro error
    lat, lon, h = start.lat, start.lon, start.height_m
    v, q = np.array(start.velocity_n, float), np.array(start.quat_nb, float)
    w_b = np.zeros(3)
    t_cur = t_cov = start.t
    k_cur = int(np.searchsorted(imu.t, start.t, side="right"))
    p = p0.copy()
    last_pos_ok = last_vel_ok = last_baro_ok = start.t
    resets = 0
    f_cache: tuple[float, float, FloatArray, FloatArray] | None = None
    h_pos, h_vel = position_rows(n_pos), velocity_rows()
    o = 0
    for e, t_e in enumerate(events):
        k_end = int(np.searchsorted(imu.t, t_e, side="right"))
        if k_end > k_cur:
            seg = slice(k_cur, k_end)
            accel = imu.accel_b[seg] - (comp[0:3] + comp[3:6])
            gyro = imu.gyro_b[seg] - (comp[6:9] + comp[9:12])
            seg_imu = ImuStream(
                t=imu.t[seg], gyro_b=gyro, accel_b=accel, sample_kind=imu.sample_kind
            )
            traj = mechanize(seg_imu, NavState(t_cur, lat, lon, h, v, q))
            lat, lon, h = traj.lat[-1], traj.lon[-1], traj.height_m[-1]
            v, q = traj.velocity_n[-1].copy(), traj.quat_nb[-1].copy()
            f_b, w_b = accel.mean(axis=0), gyro.mean(axis=0)
            t_cur = float(traj.t[-1])
            k_cur = k_end
        else:
            f_b = None
        # the INS at the event time (position by the velocity from the last sample)
        lead = t_e - t_cur
        r_m, r_n = earth.radii(lat)
        lat_e = lat + lead * v[0] / (r_m + h)
        lon_e = lon + lead * v[1] / ((r_n + h) * math.cos(lat))
        h_e = h - lead * v[2]
        if use_baro and not np.isnan(ev_baro[e]):
            # the sample's innovation against the INS now, with the baro error estimate
            # decayed to now; the update waits for the next epoch
            y_i = h_e - (ev_baro[e] - comp[12] * math.exp(-(t_e - t_cov) / prm.tau_b))
            pending.append((t_e, y_i))
        if not node[e]:
            continue
        dt = t_e - t_cov  # the covariance runs from epoch to epoch, the INS sample to sample
        t_cov = t_e
        mat_nb = mat_from_quat(q)
        if f_b is None:
            f_b = mat_nb.T @ np.array([0.0, 0.0, -earth.gravity(lat, h)])
        # covariance over the interval: Phi = I + F dt + (F dt)^2 / 2; F and Qd are rebuilt
        # every F_REFRESH_S or when the step changes
        if (
            f_cache is None
            or t_e - f_cache[0] >= prm.f_refresh - 1e-9
            or abs(dt - f_cache[1]) > (0.01 * f_cache[1])
        ):
            f, qd = np.zeros((N_STATES, N_STATES)), np.zeros((N_STATES, N_STATES))
            transition_into(lat, h, v, mat_nb, f_b, prm.tau_a, prm.tau_g, prm.tau_b, f)
            fdt = f * dt
            phi = np.eye(N_STATES) + fdt + 0.5 * fdt @ fdt
            noise_into(
                mat_nb,
                dt,
                prm.n_a,
                prm.n_g,
                prm.s_a,
                prm.tau_a,
                prm.s_g,
                prm.tau_g,
                prm.s_b,
                prm.tau_b,
                qd,
            )
            f_cache = (t_e, dt, phi, qd)
        _, p = kalman.predict(np.zeros(N_STATES), p, f_cache[2], f_cache[3])
        if store:
            st_pm[o], st_phi[o] = p, f_cache[2]
        comp[3:6] *= math.exp(-dt / prm.tau_a)
        comp[9:12] *= math.exp(-dt / prm.tau_g)
        comp[12] *= math.exp(-dt / prm.tau_b)
        x = np.zeros(N_STATES)
        reset_here = False
        for t_i, y_i in pending:  # the baro samples since the last epoch, one by one
            x, p, res = kalman.update(
                x, p, baro_row(t_e - t_i), np.array([y_i]), np.array([prm.r_baro]), prm.gate_baro
            )
            baro.append((t_i, res.innovation[0], res.s_diag[0], res.nis, res.accepted))
            if res.accepted:
                last_baro_ok = t_i
            elif t_i - last_baro_ok > prm.glitch_s:
                # baro rejected for too long: the INS height is wrong, not the baro; reset it
                x[2] -= res.innovation[0]  # the innovation of this sample becomes zero
                p[2, :], p[:, 2] = 0.0, 0.0
                p[2, 2] = prm.r_baro
                resets += 1
                reset_here = True
                last_baro_ok = t_i
        pending.clear()
        i = int(ev_gnss[e])
        if i >= 0 and fix[i]:
            arm_n = mat_nb @ lever
            arm_v = mat_nb @ np.cross(w_b, lever)  # the antenna's velocity about the IMU
            dp = np.array(
                [
                    (lat_e - gnss.lat[i]) * (r_m + h),
                    (lon_e - gnss.lon[i]) * (r_n + h) * math.cos(lat),
                    -(h_e - g_h[i]),
                ]
            )
            dp += arm_n
            x, p, res_p = kalman.update(
                x,
                p,
                position_rows(n_pos, arm_n) if lever.any() else h_pos,
                dp[:n_pos],
                np.full(n_pos, prm.r_pos),
                prm.gate_pos,
                np.full(n_pos, prm.r_pos_gate),
            )
            inn[o, :n_pos], inn_s[o, :n_pos] = res_p.innovation, res_p.s_diag
            nis[o, 0], ok[o, 0] = res_p.nis, res_p.accepted
            dv = v + arm_v - gnss.velocity_n[i]
            x, p, res_v = kalman.update(
                x,
                p,
                velocity_rows(arm_v) if lever.any() else h_vel,
                dv,
                np.full(3, prm.r_vel),
                prm.gate_vel,
                np.full(3, prm.r_vel_gate),
            )
            inn[o, 3:6], inn_s[o, 3:6] = res_v.innovation, res_v.s_diag
            nis[o, 1], ok[o, 1] = res_v.nis, res_v.accepted
            # GLITCH_RAD-style: a kind rejected for longer than glitch_s is reset to the receiver
            if res_p.accepted:
                last_pos_ok = t_e
            elif t_e - last_pos_ok > prm.glitch_s:
                n_r = 2 if use_baro else 3
                lat_e = float(gnss.lat[i]) - arm_n[0] / (r_m + h)  # the IMU, not the antenna
                lon_e = float(gnss.lon[i]) - arm_n[1] / ((r_n + h) * math.cos(lat))
                if not use_baro:
                    h_e = float(g_h[i]) + arm_n[2]
                x[:n_r] = 0.0
                p[:n_r, :], p[:, :n_r] = 0.0, 0.0
                p[range(n_r), range(n_r)] = prm.r_pos_gate
                resets += 1
                reset_here = True
                last_pos_ok = t_e
            if res_v.accepted:
                last_vel_ok = t_e
            elif t_e - last_vel_ok > prm.glitch_s:
                v = gnss.velocity_n[i].astype(float) - arm_v
                x[VEL] = 0.0
                p[VEL, :], p[:, VEL] = 0.0, 0.0
                p[VEL, VEL] = np.eye(3) * prm.r_vel_gate
                resets += 1
                reset_here = True
                last_vel_ok = t_e
        if store:
            st_x[o], st_pp[o], st_r[o] = x, p, reset_here
        # closed-loop feedback, then the error state is zero again
        if np.any(x[ATT]):
            q = quat_normalize(quat_multiply(quat_from_rotvec(x[ATT]), q))
        if np.any(x):
            lat_e -= x[0] / (r_m + h)
            lon_e -= x[1] / ((r_n + h) * math.cos(lat))
            h_e += x[2]
            v = v - x[VEL]
            comp[0:3] += x[ACC_BIAS]
            comp[3:6] += x[ACC_DRIFT]
            comp[6:9] += x[GYRO_BIAS]
            comp[9:12] += x[GYRO_DRIFT]
            comp[12] += x[21]
        # carry the corrected state back to the last IMU sample time
        lat = lat_e - lead * v[0] / (r_m + h)
        lon = lon_e - lead * v[1] / ((r_n + h) * math.cos(lat))
        h = h_e + lead * v[2]
        out_t[o], geo[o] = t_cur, (lat, lon, h)
        out_v[o], out_q[o] = v, q
        out_sig[o], out_comp[o] = np.sqrt(np.diag(p)), comp
        o += 1
    return _Raw(
        out_t,
        geo,
        out_v,
        out_q,
        out_sig,
        out_comp,
        inn,
        inn_s,
        nis,
        ok,
        resets,
        *(np.array(c, dtype=bool if k == 4 else float) for k, c in enumerate(_columns(baro, 5))),
        st_x,
        st_pp,
        st_pm,
        st_phi,
        st_r,
    )


def _event_lookups(
    events: FloatArray, t_b: FloatArray, h_b: FloatArray, t_gnss: FloatArray
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Per epoch: the baro height measured then (NaN if none) and the GNSS epoch index (-1)."""
    ev_baro = np.full(events.size, np.nan)
    if t_b.size:
        k = np.clip(np.searchsorted(t_b, events), 0, t_b.size - 1)
        hit = t_b[k] == events
        ev_baro[hit] = h_b[k[hit]]
    k = np.clip(np.searchsorted(t_gnss, events), 0, t_gnss.size - 1)
    return ev_baro, np.where(t_gnss[k] == events, k, -1).astype(np.int64)


def _columns(rows: list[tuple], k: int) -> list[list]:
    """The k columns of a list of k-tuples (k empty lists when there are none)."""
    return [list(c) for c in zip(*rows, strict=True)] if rows else [[] for _ in range(k)]


def _assemble(
    raw: _Raw,
    t_epochs: FloatArray,
    n_pos: int,
    gnss: GnssStream,
    gnss_height_offset_m: float,
    options: LooseOptions,
    infl_p: float,
    infl_v: float,
    engine: str,
) -> LooseResult:
    """The Solution and Diagnostics of one run from either loop's per-epoch arrays."""
    innovations, rejected = {}, {}
    if raw.baro_t.size:
        innovations["baro"] = Innovations(
            raw.baro_t,
            raw.baro_innovation[:, None],
            raw.baro_s[:, None],
            raw.baro_nis,
            raw.baro_accepted,
        )
        if n_rej := int((~raw.baro_accepted).sum()):
            rejected["baro"] = n_rej
    kinds = (("gnss_position", 0, slice(0, n_pos)), ("gnss_velocity", 1, slice(3, 6)))
    for kind, col, cols in kinds:
        rows = np.nonzero(np.isfinite(raw.nis[:, col]))[0]
        if rows.size:
            ok = raw.accepted[rows, col]
            innovations[kind] = Innovations(
                t_epochs[rows],
                raw.innovation[rows, cols],
                raw.s_diag[rows, cols],
                raw.nis[rows, col],
                ok,
            )
            if n_rej := int((~ok).sum()):
                rejected[kind] = n_rej
    datum = gnss.height_datum if gnss_height_offset_m == 0.0 else "ellipsoid"
    nodes = None
    if raw.x_plus.shape[0]:
        nodes = SmootherNodes(
            raw.x_plus,
            raw.p_plus,
            raw.p_minus,
            raw.phi,
            raw.reset,
            raw.t,
            raw.geo,
            raw.velocity_n,
            raw.quat_nb,
            raw.sensor_errors,
            datum,
        )
    keep = distinct_times(raw.t)
    diag = Diagnostics(
        t_epochs, raw.sigma, raw.sensor_errors, innovations, rejected, int(raw.resets), keep, nodes
    )
    nav = NavStream(
        t=raw.t[keep],
        lat=raw.geo[keep, 0],
        lon=raw.geo[keep, 1],
        height_m=raw.geo[keep, 2],
        velocity_n=raw.velocity_n[keep],
        quat_nb=raw.quat_nb[keep],
        height_datum=datum,
    )
    solution = Solution(
        scheme=options.label(),
        nav=nav,
        sigma_position_n=raw.sigma[keep][:, POS],
        sigma_velocity_n=raw.sigma[keep][:, VEL],
        notes={
            "options": repr(options),
            "coloured noise": options.coloured_noise,
            "R inflation (pos, vel)": f"{infl_p:.1f}, {infl_v:.1f}",
            "engine": engine,
        },
    )
    return LooseResult(solution=solution, diagnostics=diag)


def distinct_times(t: FloatArray) -> NDArray[np.bool_]:
    """Rows to keep so that times increase strictly (the last of equal times), (n,) bool."""
    return np.concatenate([np.diff(t) > 0, [True]]) if t.size else np.zeros(0, bool)
