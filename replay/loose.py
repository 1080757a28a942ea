"""The loosely coupled INS/GNSS/baro filter: a 22-state error-state Kalman filter, closed loop.

Between measurement epochs the INS (``replay.strapdown``) integrates the IMU samples corrected by
the current sensor-error estimates; at each epoch the covariance is propagated over the elapsed
interval (``Phi = I + F dt + (F dt)^2 / 2`` with F from ``replay.error_model`` at the current
state, ``Qd`` exact per SPEC.md) and the measurements of that epoch update it:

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

Gating: a chi-square test on each measurement vector (``gate_probability``); GNSS rejected for
longer than ``glitch_reset_s`` resets the INS position and velocity to the receiver and their
covariance to its noise, as ArduPilot's GLITCH_RAD does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from replay import atmosphere, earth, kalman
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
    discrete_noise,
    transition_matrix,
)
from replay.flightlog import FIX_3D, FlightLog, ImuStream, NavStream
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


@dataclass
class Diagnostics:
    """Per epoch and per measurement: what the filter did."""

    t: list[float] = field(default_factory=list)
    sigma: list[FloatArray] = field(default_factory=list)  # sqrt(diag P) after the epoch, (22,)
    sensor_errors: list[FloatArray] = field(default_factory=list)  # compensation totals, (13,)
    innovations: dict[str, list[tuple[float, FloatArray, FloatArray, float, bool]]] = field(
        default_factory=dict
    )
    rejected: dict[str, int] = field(default_factory=dict)
    resets: int = 0
    #: for the smoother (``store_smoother=True``): per epoch the update's correction x+, P+
    #: after the update, P- before it and the Phi that led to it
    x_plus: list[FloatArray] = field(default_factory=list)
    p_plus: list[FloatArray] = field(default_factory=list)
    p_minus: list[FloatArray] = field(default_factory=list)
    phi: list[FloatArray] = field(default_factory=list)

    def arrays(
        self, kind: str
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """(t, innovation, S diagonal, NIS, accepted) of one measurement kind."""
        rows = self.innovations.get(kind, [])
        if not rows:
            empty = np.zeros(0)
            return empty, empty, empty, empty, np.zeros(0, bool)
        t, y, s, nis, ok = zip(*rows, strict=True)
        return np.array(t), np.array(y), np.array(s), np.array(nis), np.array(ok)


@dataclass(frozen=True)
class LooseResult:
    """The solution at the IMU times and the filter's diagnostics."""

    solution: Solution
    diagnostics: Diagnostics


def baro_row() -> FloatArray:
    """H of the baro height innovation ``h_ins - h_baro``: -1 on the down error, -1 on dH."""
    h = np.zeros((1, N_STATES))
    h[0, POS.start + 2], h[0, BARO.start] = -1.0, -1.0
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


def velocity_rows() -> FloatArray:
    """H of the GNSS velocity innovation, INS minus receiver."""
    h = np.zeros((3, N_STATES))
    h[:, VEL] = np.eye(3)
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
    baro = log.baro
    h = (
        atmosphere.altitude_from_pressure(baro.pressure_pa)
        if baro.pressure_pa is not None
        else baro.altitude_m.astype(float)
    )
    return baro.t, h + offset_m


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
    engine : {"compiled", "python"}
        The numba loop (``replay.loose_kernel``) or this module's readable loop; the same
        equations and, as a test holds, the same results. The smoother's storage runs the
        Python loop.
    store_smoother : bool
        Keep what :func:`replay.smoother.smooth` needs at every epoch (22x22 matrices: about
        12 kB an epoch).
    """
    options = options or LooseOptions()
    spec = sensors
    if log.imu is None or log.gnss is None:
        raise ValueError("the loose filter needs an IMU and GNSS")
    use_baro = options.height_source == "baro"
    if use_baro and log.baro is None:
        raise ValueError("height_source 'baro' needs a barometer")
    gnss = log.gnss
    fix = (gnss.fix >= FIX_3D) & np.all(np.isfinite(gnss.velocity_n), axis=1)
    g_dt = 1.0 / spec.gnss.rate_hz
    infl_p = _inflation(g_dt, spec.gnss.position_gm.tau_s, options.coloured_noise)
    infl_v = _inflation(g_dt, spec.gnss.velocity_gm.tau_s, options.coloured_noise)
    gs = spec.gnss
    r_pos = gs.position_sv_sigma_m**2 + gs.position_gm.sigma**2 * infl_p
    r_pos_gate = gs.position_sigma_m**2
    r_vel = gs.velocity_sys_sigma_mps**2 + gs.velocity_gm.sigma**2 * infl_v
    r_vel_gate = gs.velocity_sigma_mps**2
    r_baro = max(spec.baro.noise_sigma_m, 1e-3) ** 2
    n_pos = 3 if not use_baro else 2
    gate_pos = chi2.ppf(options.gate_probability, n_pos)
    gate_vel = chi2.ppf(options.gate_probability, 3)
    gate_baro = chi2.ppf(options.gate_probability, 1)
    # event times: baro samples (baro mode) and GNSS epochs after the start
    t_b, h_b = _baro_heights(log, baro_offset_m) if use_baro else (np.zeros(0), np.zeros(0))
    events = np.union1d(t_b[t_b > start.t], gnss.t[(gnss.t > start.t)])
    events = events[events <= log.imu.t[-1]]
    ev_baro, ev_gnss = _event_lookups(events, t_b, h_b, gnss.t)
    imu = log.imu
    tau_a, tau_g = spec.imu.accel.drift.tau_s, spec.imu.gyro.drift.tau_s
    tau_b = spec.baro.dynamic_error.tau_s
    p = _initial_covariance(spec, init)
    if engine not in ("compiled", "python"):
        raise ValueError("engine must be 'compiled' or 'python'")
    if engine == "compiled" and not store_smoother:
        prm = np.array(
            [
                r_pos,
                r_pos_gate,
                r_vel,
                r_vel_gate,
                r_baro,
                gate_pos,
                gate_vel,
                gate_baro,
                options.glitch_reset_s,
                tau_a,
                tau_g,
                tau_b,
                spec.imu.accel.noise_density,
                spec.imu.gyro.noise_density,
                spec.imu.accel.drift.sigma,
                spec.imu.gyro.drift.sigma,
                spec.baro.dynamic_error.sigma,
                F_REFRESH_S,
            ]
        )
        return _run_compiled(
            log,
            start,
            p,
            prm,
            events,
            ev_baro,
            ev_gnss,
            n_pos,
            use_baro,
            fix,
            gnss_height_offset_m,
            options,
            infl_p,
            infl_v,
        )
    comp = np.zeros(13)  # b_a, d_a, b_g, d_g, baro error
    lat, lon, h = start.lat, start.lon, start.height_m
    v, q = np.array(start.velocity_n, float), np.array(start.quat_nb, float)
    t_cur = t_cov = start.t
    k_cur = int(np.searchsorted(imu.t, start.t, side="right"))
    diag = Diagnostics()
    out_t, out_lat, out_lon, out_h, out_v, out_q, out_sig_p, out_sig_v = ([] for _ in range(8))
    last_gnss_ok = start.t
    f_cache: tuple[float, float, FloatArray, FloatArray] | None = None
    h_baro, h_pos, h_vel = baro_row(), position_rows(n_pos), velocity_rows()
    lever = np.asarray(options.lever_arm_b, float)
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
            f_b = accel.mean(axis=0)
            t_cur = float(traj.t[-1])
            k_cur = k_end
        else:
            f_b = None
        dt = t_e - t_cov  # the covariance runs from epoch to epoch, the INS sample to sample
        t_cov = t_e
        mat_nb = mat_from_quat(q)
        if f_b is None:
            f_b = mat_nb.T @ np.array([0.0, 0.0, -earth.gravity(lat, h)])
        # covariance over the interval: Phi = I + F dt + (F dt)^2 / 2; F and Qd are rebuilt
        # every F_REFRESH_S (they change little in that time: a turn moves the attitude by
        # ~0.015 rad) or when the step changes
        if (
            f_cache is None
            or t_e - f_cache[0] >= F_REFRESH_S - 1e-9
            or abs(dt - f_cache[1]) > (0.01 * f_cache[1])
        ):
            f = transition_matrix(lat, h, v, mat_nb, f_b, spec.imu, tau_b)
            fdt = f * dt
            phi = np.eye(N_STATES) + fdt + 0.5 * fdt @ fdt
            f_cache = (t_e, dt, phi, discrete_noise(spec, mat_nb, dt))
        _, p = kalman.predict(np.zeros(N_STATES), p, f_cache[2], f_cache[3])
        if store_smoother:
            diag.p_minus.append(p.copy())
            diag.phi.append(f_cache[2])
        comp[3:6] *= math.exp(-dt / tau_a)
        comp[9:12] *= math.exp(-dt / tau_g)
        comp[12] *= math.exp(-dt / tau_b)
        # the INS at the measurement time (position by the velocity from the last sample)
        lead = t_e - t_cur
        r_m, r_n = earth.radii(lat)
        lat_e = lat + lead * v[0] / (r_m + h)
        lon_e = lon + lead * v[1] / ((r_n + h) * math.cos(lat))
        h_e = h - lead * v[2]
        x = np.zeros(N_STATES)
        if not np.isnan(ev_baro[e]):
            z = np.array([h_e - (ev_baro[e] - comp[12])])
            x, p, res = kalman.update(x, p, h_baro, z, np.array([r_baro]), gate_baro)
            _record(diag, "baro", t_e, res)
        i = int(ev_gnss[e])
        if i >= 0 and fix[i]:
            arm_n = mat_nb @ lever
            dp = np.array(
                [
                    (lat_e - gnss.lat[i]) * (r_m + h),
                    (lon_e - gnss.lon[i]) * (r_n + h) * math.cos(lat),
                    -(h_e - (gnss.height_m[i] + gnss_height_offset_m)),
                ]
            )
            dp += arm_n
            x, p, res_p = kalman.update(
                x,
                p,
                position_rows(n_pos, arm_n) if lever.any() else h_pos,
                dp[:n_pos],
                np.full(n_pos, r_pos),
                gate_pos,
                np.full(n_pos, r_pos_gate),
            )
            _record(diag, "gnss_position", t_e, res_p)
            dv = v - gnss.velocity_n[i]
            x, p, res_v = kalman.update(
                x, p, h_vel, dv, np.full(3, r_vel), gate_vel, np.full(3, r_vel_gate)
            )
            _record(diag, "gnss_velocity", t_e, res_v)
            if res_p.accepted or res_v.accepted:
                last_gnss_ok = t_e
            elif t_e - last_gnss_ok > options.glitch_reset_s:
                lat, lon = float(gnss.lat[i]), float(gnss.lon[i])
                if not use_baro:
                    h = float(gnss.height_m[i] + gnss_height_offset_m)
                v = gnss.velocity_n[i].astype(float).copy()
                lat_e, lon_e, h_e = lat, lon, h
                p[POS, :], p[:, POS] = 0.0, 0.0
                p[VEL, :], p[:, VEL] = 0.0, 0.0
                p[POS, POS] = np.eye(3) * r_pos_gate
                p[VEL, VEL] = np.eye(3) * r_vel_gate
                diag.resets += 1
                last_gnss_ok = t_e
        if store_smoother:
            diag.x_plus.append(x.copy())
            diag.p_plus.append(p.copy())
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
        sigma = np.sqrt(np.diag(p))
        diag.t.append(float(t_e))
        diag.sigma.append(sigma)
        diag.sensor_errors.append(comp.copy())
        out_t.append(t_cur)
        out_lat.append(lat)
        out_lon.append(lon)
        out_h.append(h)
        out_v.append(v.copy())
        out_q.append(q.copy())
        out_sig_p.append(sigma[POS])
        out_sig_v.append(sigma[VEL])
    solution = _package(
        np.array(out_t),
        np.column_stack([out_lat, out_lon, out_h]),
        np.array(out_v),
        np.array(out_q),
        np.array(out_sig_p),
        np.array(out_sig_v),
        log.gnss.height_datum,
        gnss_height_offset_m,
        options,
        infl_p,
        infl_v,
        "python",
    )
    return LooseResult(solution=solution, diagnostics=diag)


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


def _package(
    t: FloatArray,
    geo: FloatArray,
    velocity_n: FloatArray,
    quat_nb: FloatArray,
    sigma_p: FloatArray,
    sigma_v: FloatArray,
    gnss_datum: str,
    gnss_height_offset_m: float,
    options: LooseOptions,
    infl_p: float,
    infl_v: float,
    engine: str,
) -> Solution:
    """The Solution of one run from the per-epoch outputs (one row per distinct time)."""
    keep = np.concatenate([np.diff(t) > 0, [True]]) if t.size else np.zeros(0, bool)
    datum = gnss_datum if gnss_height_offset_m == 0.0 else "ellipsoid"
    nav = NavStream(
        t=t[keep],
        lat=geo[keep, 0],
        lon=geo[keep, 1],
        height_m=geo[keep, 2],
        velocity_n=velocity_n[keep],
        quat_nb=quat_nb[keep],
        height_datum=datum,
    )
    return Solution(
        scheme=options.label(),
        nav=nav,
        sigma_position_n=sigma_p[keep],
        sigma_velocity_n=sigma_v[keep],
        notes={
            "options": repr(options),
            "coloured noise": options.coloured_noise,
            "R inflation (pos, vel)": f"{infl_p:.1f}, {infl_v:.1f}",
            "engine": engine,
        },
    )


def _run_compiled(
    log: FlightLog,
    start: NavState,
    p0: FloatArray,
    prm: FloatArray,
    events: FloatArray,
    ev_baro: FloatArray,
    ev_gnss: NDArray[np.int64],
    n_pos: int,
    use_baro: bool,
    fix: NDArray[np.bool_],
    gnss_height_offset_m: float,
    options: LooseOptions,
    infl_p: float,
    infl_v: float,
) -> LooseResult:
    """Prepare the arrays, run ``replay.loose_kernel.run``, and package its outputs."""
    from replay.loose_kernel import run

    gnss, imu = log.gnss, log.imu
    g_vel = np.ascontiguousarray(np.nan_to_num(gnss.velocity_n))
    g_h = np.nan_to_num(gnss.height_m + gnss_height_offset_m)
    (out_t, geo, vel, quat, sig, comp, inn, inn_s, nis, ok, resets) = run(
        imu.t,
        np.ascontiguousarray(imu.gyro_b),
        np.ascontiguousarray(imu.accel_b),
        imu.sample_kind == "point",
        events,
        ev_baro,
        ev_gnss,
        np.nan_to_num(gnss.lat),
        np.nan_to_num(gnss.lon),
        g_h,
        g_vel,
        fix,
        prm,
        n_pos,
        use_baro,
        float(start.t),
        float(start.lat),
        float(start.lon),
        float(start.height_m),
        np.asarray(start.velocity_n, float).copy(),
        np.asarray(start.quat_nb, float).copy(),
        np.ascontiguousarray(p0),
        np.asarray(options.lever_arm_b, float),
    )
    diag = Diagnostics(
        t=events.tolist(), sigma=list(sig), sensor_errors=list(comp), resets=int(resets)
    )
    kinds = (
        ("baro", 0, slice(0, 1)),
        ("gnss_position", 1, slice(1, 1 + n_pos)),
        ("gnss_velocity", 2, slice(4, 7)),
    )
    for kind, col, cols in kinds:
        rows = np.nonzero(np.isfinite(nis[:, col]))[0]
        if rows.size:
            diag.innovations[kind] = [
                (
                    float(events[r]),
                    inn[r, cols],
                    inn_s[r, cols],
                    float(nis[r, col]),
                    bool(ok[r, col]),
                )
                for r in rows
            ]
            rejected = int((~ok[rows, col]).sum())
            if rejected:
                diag.rejected[kind] = rejected
    solution = _package(
        out_t,
        geo,
        vel,
        quat,
        sig[:, POS],
        sig[:, VEL],
        gnss.height_datum,
        gnss_height_offset_m,
        options,
        infl_p,
        infl_v,
        "compiled",
    )
    return LooseResult(solution=solution, diagnostics=diag)


def _record(diag: Diagnostics, kind: str, t: float, res: kalman.UpdateResult) -> None:
    diag.innovations.setdefault(kind, []).append(
        (t, res.innovation, res.s_diag, res.nis, res.accepted)
    )
    if not res.accepted:
        diag.rejected[kind] = diag.rejected.get(kind, 0) + 1
