"""The loosely coupled filter's one loop, compiled with numba (see ``replay.loose``).

Everything per IMU sample and per epoch runs inside ``run`` on preallocated arrays: the
mechanization sample by sample (``replay.strapdown.step_into``, the one strapdown step, on one
running state corrected at the epochs), the covariance step (F and Qd rebuilt every
``f_refresh`` s, Phi by ``replay.kalman.discretize_into``, ``replay.kalman.predict_into``),
the epoch's measurements (``replay.measurements.model``) through
``replay.kalman.gated_update``, the GLITCH_RAD-style resets, and the closed-loop feedback. It is
checked against independent anchors (``tests/test_loose.py``): a noise-free flight against its
truth, the Kalman core against batch least squares, the Monte Carlo NEES.
"""

from __future__ import annotations

import numpy as np

from replay import earth, kalman, rotation
from replay.error_model import (
    ACC_BIAS0,
    ACC_DRIFT0,
    ATT0,
    GYRO_BIAS0,
    GYRO_DRIFT0,
    MAG0,
    N_NAV,
    N_QD,
    N_STATES,
    POS0,
    SE_BARO,
    TRANSITION_WORK,
    VEL0,
    noise_into,
    noise_pack_into,
    transition_into,
)
from replay.jit import njit
from replay.measurements import (
    BARO_HEIGHT,
    GNSS_POSITION,
    GNSS_VELOCITY,
    MAG_FIELD,
    MEAS_R,
    MEAS_R_GATE,
    MEAS_SIZE,
    MEAS_VALUE,
    NAV_FIELD,
    NAV_H,
    NAV_LAT,
    NAV_LON,
    NAV_M_PER_RAD_LAT,
    NAV_M_PER_RAD_LON,
    NAV_SIZE,
    NAV_V,
    NAV_W,
    antenna_offset_into,
    antenna_velocity_into,
    baro_into,
    gnss_position_into,
    gnss_velocity_into,
    mag_into,
)
from replay.strapdown import M_H, M_LAT, M_LON, M_Q, M_V, M_V_PREV, MECH_SIZE, state_into, step_into

N = N_STATES
#: the process and reset parameters ``run`` takes as one array, in this order
PROCESS_FIELDS = (
    "glitch_s",
    "tau_a",
    "tau_g",
    "tau_b",
    "n_a",
    "n_g",
    "s_a",
    "s_g",
    "s_b",
    "f_refresh",
)
P_GLITCH, P_TAU_A, P_TAU_G, P_TAU_B, P_N_A, P_N_G, P_S_A, P_S_G, P_S_B, P_F_REFRESH = range(10)
#: ``run``'s status: (code, time s, state index)
OK = kalman.COV_OK  # the status code is check_covariance's verdict
# the sensor-error offsets in the compensation vector ``comp`` (= x[N_NAV:] fed back)
_AB, _AD = ACC_BIAS0 - N_NAV, ACC_DRIFT0 - N_NAV
_GB, _GD = GYRO_BIAS0 - N_NAV, GYRO_DRIFT0 - N_NAV
_MB = MAG0 - N_NAV  # the magnetometer's hard iron, when the filter has it
#: the oldest magnetometer sample an epoch uses, s
MAG_MAX_AGE_S = 0.1


@njit(cache=True)
def node_flags(events, ev_gnss, g_ok, t0, interval):  # pragma: no cover - compiled
    """Which events are filter epochs: every usable GNSS epoch, and otherwise the first event
    at least ``interval`` s after the previous epoch (0: every event), and the last event."""
    m = events.shape[0]
    flags = np.zeros(m, np.bool_)
    last = t0
    for e in range(m):
        gi = ev_gnss[e]
        if (gi >= 0 and g_ok[gi]) or events[e] - last >= interval - 1e-6 or e == m - 1:
            flags[e] = True
            last = events[e]
    return flags


@njit(cache=True, no_cpython_wrapper=True)
def _count_to(t, x):  # pragma: no cover - compiled
    """How many of the increasing ``t`` are <= ``x``: ``np.searchsorted(t, x, side="right")``
    by bisection (numba's searchsorted is a second of compiling on a first run)."""
    lo, hi = 0, t.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if t[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, no_cpython_wrapper=True)
def _zero_state(x, p, i, variance):  # pragma: no cover - compiled
    """A reset of state ``i``: no error left, its covariance row and column cleared."""
    x[i] = 0.0
    for j in range(p.shape[0]):
        p[i, j] = 0.0
        p[j, i] = 0.0
    p[i, i] = variance


@njit(cache=True, no_cpython_wrapper=True)
def add_shock(p, age, var_v, var_tilt):  # pragma: no cover - compiled
    """Add to ``p`` a velocity step of variance ``var_v`` per NED axis made ``age`` s ago
    (the position carries it since: variance age^2 var_v, covariance age var_v) and a tilt
    step of variance ``var_tilt`` (the filter's, and the smoother's where it rebuilds P-)."""
    for a in range(3):
        p[VEL0 + a, VEL0 + a] += var_v
        p[POS0 + a, POS0 + a] += age * age * var_v
        p[POS0 + a, VEL0 + a] += age * var_v
        p[VEL0 + a, POS0 + a] += age * var_v
        p[ATT0 + a, ATT0 + a] += var_tilt


@njit(cache=True, no_cpython_wrapper=True)
def _pack_transition(phi, out):  # pragma: no cover - compiled
    """Phi's first ``N_NAV`` rows, then its diagonal, into ``out`` (N_NAV n + n,): all of a
    transition whose later rows are diagonal (the sensor states only decay)."""
    n = phi.shape[0]
    for i in range(N_NAV):
        for j in range(n):
            out[i * n + j] = phi[i, j]
    for i in range(n):
        out[N_NAV * n + i] = phi[i, i]


@njit(cache=True, no_cpython_wrapper=True)
def _full_row(geo, vel, quat, row, lat, lon, h, v, q):  # pragma: no cover - compiled
    """Row ``row`` of a solution's position, velocity and attitude (the epochs' or the
    full-rate INS's): (lat, lon, h), ``v`` (3,) and ``q`` (4,), element by element (a row
    assignment would make numba compile its shape-mismatch message)."""
    geo[row, 0], geo[row, 1], geo[row, 2] = lat, lon, h
    for i in range(3):
        vel[row, i] = v[i]
    for i in range(4):
        quat[row, i] = q[i]


@njit(cache=True)
def _measure(kind, x, p, nav, c, meas, lever, n_pos, tables, work):  # pragma: no cover
    """One scheduled measurement of ``kind`` through the one gated sequential update, in place.

    ``tables`` are ``model``'s (R, R_gate, gate) per kind; ``work`` the rows and outputs
    (idx, val, nnz, z, r, r_gate, y_out, s_out, u, axis). Returns (rows, NIS, accepted): (0,
    NaN, False) when nothing was measured.
    """
    r_tab, r_gate_tab, gate_tab = tables
    idx, val, nnz, z, r, r_gate, y_out, s_out, u, axis = work
    if kind == BARO_HEIGHT:
        k, gate = baro_into(
            nav,
            c,
            meas,
            lever,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    elif kind == GNSS_POSITION:
        k, gate = gnss_position_into(
            nav,
            c,
            meas,
            lever,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    elif kind == GNSS_VELOCITY:
        k, gate = gnss_velocity_into(
            nav,
            c,
            meas,
            lever,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    else:
        k, gate = mag_into(
            nav,
            c,
            meas,
            lever,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    if k == 0:
        return 0, np.nan, False
    nis, accepted = kalman.gated_update(x, p, idx, val, nnz, k, z, r, r_gate, gate, y_out, s_out, u)
    return k, nis, accepted


@njit(cache=True, nogil=True)
def run(
    imu_t,
    gyro,
    accel,
    point,
    events,
    node,
    ev_baro,
    ev_gnss,
    g_val,
    g_r,
    g_rg,
    g_ok,
    m_t,
    m_field,
    m_earth,
    r_tab,
    r_gate_tab,
    gate_tab,
    prm,
    n_pos,
    use_baro,
    t0,
    lat,
    lon,
    h,
    v0,
    q0,
    p0,
    lever,
    store,
    full,
    shock_t,
    shock_var,
):  # pragma: no cover
    """The loosely coupled filter over all events; see ``replay.loose.run_loose``.

    ``node`` marks the filter epochs (``node_flags``); the baro samples since the previous epoch
    update each epoch one by one, after its covariance step, then the GNSS position and velocity.
    ``g_val`` (n_gnss, 6) holds per fix lat, lon, height (rad, rad, m) and the NED velocity
    (m/s), NaN where the receiver gives none; ``g_r`` and ``g_rg`` (n_gnss, 6) the update's and
    the gate's variance per axis (``replay.gnss_noise``). ``r_tab``, ``r_gate_tab``,
    ``gate_tab`` are ``replay.measurements.model``'s per-kind tables, ``prm`` the
    ``PROCESS_FIELDS``. With ``store`` the smoother's nodes (x+, P+ as a packed triangle,
    ``kalman.pack_upper_into``, Phi as ``_pack_transition``'s dense rows and diagonal, Qd as
    ``noise_pack_into``'s 25 numbers, and whether Phi's later rows were diagonal, per epoch)
    are kept: P- is not, the smoother rebuilds it from them (``replay.smoother``); with
    ``full`` the corrected INS at every IMU sample. The 23rd output, ``status``
    (3,), is ``(OK, nan, -1)`` or a ``replay.kalman.check_covariance`` verdict with the epoch
    time and the state, at which the loop stopped. ``shock_t`` (n_shock,) are the times of
    shocks the IMU did not resolve (``replay.loose.Shocks``) and ``shock_var`` (n_shock, 2)
    their velocity (m^2/s^2) and tilt (rad^2) variance per NED axis, added to P at the epoch
    that follows each (its position by the time since the shock); the last two outputs say
    per shock the epoch it was added at (-1: after the last) and its age then (s).
    """
    glitch_s, tau_a, tau_g, tau_b = prm[P_GLITCH], prm[P_TAU_A], prm[P_TAU_G], prm[P_TAU_B]
    n = p0.shape[0]  # 22, or 25 with the magnetometer's hard iron
    use_mag = n > N and m_t.shape[0] > 0
    j_mag = 0  # the next magnetometer sample not yet looked at
    j_shock = 0  # the next shock not yet added to P
    m = events.shape[0]
    n_out = 0
    for e in range(m):
        if node[e]:
            n_out += 1
    n_st = n_out if store else 0
    out_t = np.empty(n_out)
    out_geo = np.empty((n_out, 3))
    out_v = np.empty((n_out, 3))
    out_q = np.empty((n_out, 4))
    out_sig = np.empty((n_out, n))
    out_comp = np.empty((n_out, n - N_NAV))
    # NaN-filled by assignment, not np.full: that is one more compilation per shape's type
    inn = np.empty((n_out, 9))  # gnss position y (3), gnss velocity y (3), mag y (3)
    inn[:] = np.nan
    inn_s = np.empty((n_out, 9))
    inn_s[:] = np.nan
    inn_r = np.empty((n_out, 9))  # the update's R and the gate's, per row
    inn_r[:] = np.nan
    inn_rg = np.empty((n_out, 9))
    inn_rg[:] = np.nan
    reset_at = np.zeros(n_out, np.bool_)  # a GLITCH reset at the epoch
    nis = np.empty((n_out, 3))  # position, velocity, mag
    nis[:] = np.nan
    ok = np.zeros((n_out, 3), np.bool_)
    n_bs = 0
    if use_baro:
        for e in range(m):
            if not np.isnan(ev_baro[e]):
                n_bs += 1
    b_t = np.empty(n_bs)  # per baro sample: time, innovation, S, NIS, accepted
    b_y = np.empty(n_bs)
    b_s = np.empty(n_bs)
    b_s[:] = np.nan
    b_nis = np.empty(n_bs)
    b_nis[:] = np.nan
    b_ok = np.zeros(n_bs, np.bool_)
    b_r = np.empty(n_bs)
    b_r[:] = np.nan
    b_rg = np.empty(n_bs)
    b_rg[:] = np.nan
    st_x = np.zeros((n_st, n))
    st_r = np.zeros(n_st, np.bool_)  # a reset at the epoch: the smoother must not cross it
    # the smoother's nodes: P+ as a packed triangle, Phi as its dense rows and diagonal
    n_tri = n * (n + 1) // 2
    st_pp = np.empty((n_st, n_tri))
    st_qd = np.empty((n_st, N_QD))  # Qd (noise_pack_into): with Phi and P+, P- is rebuilt
    n_shock = shock_t.shape[0]
    sh_epoch = np.empty(n_shock, np.int64)  # per shock: the epoch it was added at (-1: none)
    sh_epoch[:] = -1
    sh_age = np.zeros(n_shock)  # and its age then, s
    st_phi = np.empty((n_st, N_NAV * n + n))
    st_structured = np.zeros(n_st, np.bool_)
    status = np.array([OK, np.nan, -1.0])
    p = p0.copy()
    p_next = np.empty((n, n))
    u_work = np.empty(max(2 * n, kalman.WORK))
    comp = np.zeros(n - N_NAV)  # the IMU, baro (and mag) compensation: x[N_NAV:] fed back
    # the INS: one mechanization state, stepped sample by sample and corrected at the epochs
    mech = np.empty(MECH_SIZE)
    state_into(lat, lon, h, v0, q0, mech)
    v = mech[M_V : M_V + 3]  # views into it
    v_prev = mech[M_V_PREV : M_V_PREV + 3]
    q = mech[M_Q : M_Q + 4]
    c_work = np.empty((3, 3))
    q_work = np.empty((3, 4))
    d_theta = np.empty(3)
    d_vel = np.empty(3)
    g_comp = np.zeros(3)  # the gyro and accelerometer compensation now (bias + drift)
    a_comp = np.zeros(3)
    f_sum = np.zeros(3)  # the compensated specific force summed since the last epoch
    n_f = 0
    w_b = np.zeros(3)
    f_b = np.zeros(3)
    c = np.empty((3, 3))
    t_cur = t0
    t_cov = t0
    k_cur = _count_to(imu_t, t0)
    k0 = k_cur
    # the corrected INS at every IMU sample (``full``) and the epoch each row follows (-1: none)
    k_last = _count_to(imu_t, events[m - 1]) if m else k0
    n_full = k_last - k0 if full else 0
    fr_geo = np.empty((n_full, 3))
    fr_v = np.empty((n_full, 3))
    fr_q = np.empty((n_full, 4))
    fr_epoch = np.empty(n_full, np.int64)
    fr_epoch[:] = -1
    last_ok = np.empty(3)  # per kind: the last accepted measurement, s
    last_ok[:] = t0
    resets = 0
    have_f = False
    structured = False
    t_f, dt_f = 0.0, 0.0
    f = np.zeros((n, n))
    phi = np.eye(n)
    qd = np.zeros((n, n))
    # the workspaces of an epoch, made once: the loop allocates nothing per epoch or sample
    # (tests/test_loose.py counts its allocations)
    f_work = np.empty((TRANSITION_WORK, 3))
    phi_p = np.empty((n, n))
    x = np.zeros(n)
    qa = np.empty(4)
    qb = np.empty(4)
    nav = np.zeros(NAV_SIZE)
    meas = np.zeros(MEAS_SIZE)
    idx = np.zeros((kalman.MAX_ROWS, kalman.MAX_NNZ), np.int64)
    val = np.zeros((kalman.MAX_ROWS, kalman.MAX_NNZ))
    nnz = np.zeros(kalman.MAX_ROWS, np.int64)
    z = np.zeros(kalman.MAX_ROWS)
    r = np.zeros(kalman.MAX_ROWS)
    r_gate = np.zeros(kalman.MAX_ROWS)
    y_out = np.zeros(kalman.MAX_ROWS)
    s_out = np.zeros(kalman.MAX_ROWS)
    axis = np.zeros(kalman.MAX_ROWS, np.int64)
    tables = (r_tab, r_gate_tab, gate_tab)
    # the kinds as run-time integers, not literals: numba compiles one _measure for all four
    # (a literal kind compiled one per kind, 4 s more on a first run, for no speed measured)
    kind_baro, kind_pos = np.int64(BARO_HEIGHT), np.int64(GNSS_POSITION)
    kind_vel, kind_mag = np.int64(GNSS_VELOCITY), np.int64(MAG_FIELD)
    arm = np.zeros(3)  # the antenna about the IMU (NED, m) and its velocity (m/s), for resets
    arm_v = np.zeros(3)
    work = (idx, val, nnz, z, r, r_gate, y_out, s_out, u_work, axis)
    b_count, b_first = 0, 0
    o = 0
    for e in range(m):
        t_e = events[e]
        while k_cur < imu_t.shape[0] and imu_t[k_cur] <= t_e:
            # one IMU sample, compensated with the sensor errors estimated so far
            dt_j = imu_t[k_cur] - t_cur
            kp = k_cur - 1 if k_cur > 0 else 0
            for a in range(3):
                g_j = gyro[k_cur, a] - g_comp[a]
                a_j = accel[k_cur, a] - a_comp[a]
                if point:  # the trapezoid between neighbours
                    d_theta[a] = 0.5 * (g_j + gyro[kp, a] - g_comp[a]) * dt_j
                    d_vel[a] = 0.5 * (a_j + accel[kp, a] - a_comp[a]) * dt_j
                else:  # interval averages
                    d_theta[a] = g_j * dt_j
                    d_vel[a] = a_j * dt_j
                w_b[a] = g_j  # for the lever arm: the rate at the epoch
                f_sum[a] += a_j  # for F: the mean since the last epoch
            n_f += 1
            step_into(
                mech,
                dt_j,
                d_theta[0],
                d_theta[1],
                d_theta[2],
                d_vel[0],
                d_vel[1],
                d_vel[2],
                c_work,
                q_work,
            )
            if full:
                row = k_cur - k0
                _full_row(fr_geo, fr_v, fr_q, row, mech[M_LAT], mech[M_LON], mech[M_H], v, q)
                fr_epoch[row] = o - 1
            t_cur = imu_t[k_cur]
            k_cur += 1
        lat, lon, h = mech[M_LAT], mech[M_LON], mech[M_H]
        # the INS at the event time (position by the velocity from the last sample)
        lead = t_e - t_cur
        r_m, r_n = earth.radii_jit(lat)
        per_lat, per_lon = r_m + h, (r_n + h) * np.cos(lat)
        lat_e = lat + lead * v[0] / per_lat
        lon_e = lon + lead * v[1] / per_lon
        h_e = h - lead * v[2]
        if use_baro and not np.isnan(ev_baro[e]):
            # the baro sample's observation against the INS now, with the baro error estimate
            # decayed to now; the update waits for the next epoch
            b_t[b_count] = t_e
            b_y[b_count] = h_e - (ev_baro[e] - comp[SE_BARO] * np.exp(-(t_e - t_cov) / tau_b))
            b_count += 1
        if not node[e]:
            continue
        dt = t_e - t_cov
        t_cov = t_e
        rotation.mat_from_quat_into(q, c)
        if n_f:
            for a in range(3):
                f_b[a] = f_sum[a] / n_f
                f_sum[a] = 0.0
            n_f = 0
        else:  # no IMU sample since the last epoch: at rest in the body
            g_here = earth.gravity_jit(lat, h)
            for a in range(3):
                f_b[a] = -c[2, a] * g_here
        if (not have_f) or t_e - t_f >= prm[P_F_REFRESH] - 1e-9 or abs(dt - dt_f) > 0.01 * dt_f:
            transition_into(lat, h, v, c, f_b, tau_a, tau_g, tau_b, f, f_work)
            kalman.discretize_into(f, dt, phi)
            noise_into(
                c,
                dt,
                prm[P_N_A],
                prm[P_N_G],
                prm[P_S_A],
                tau_a,
                prm[P_S_G],
                tau_g,
                prm[P_S_B],
                tau_b,
                qd,
            )
            have_f, t_f, dt_f = True, t_e, dt
            structured = kalman.diagonal_below(phi, N_NAV)
        # P = Phi P Phi' + Qd
        kalman.predict_into(p, phi, qd, N_NAV if structured else n, p_next, phi_p)
        p, p_next = p_next, p
        while j_shock < n_shock and shock_t[j_shock] <= t_e:
            age = t_e - shock_t[j_shock]
            add_shock(p, age, shock_var[j_shock, 0], shock_var[j_shock, 1])
            sh_epoch[j_shock], sh_age[j_shock] = o, age
            j_shock += 1
        if store:
            noise_pack_into(qd, st_qd[o])
            _pack_transition(phi, st_phi[o])
            st_structured[o] = structured
        da, dg, db = np.exp(-dt / tau_a), np.exp(-dt / tau_g), np.exp(-dt / tau_b)
        for a in range(3):
            comp[_AD + a] *= da
            comp[_GD + a] *= dg
        comp[SE_BARO] *= db
        for i in range(n):
            x[i] = 0.0
        reset_here = False
        nav[NAV_LAT], nav[NAV_LON], nav[NAV_H] = lat_e, lon_e, h_e
        for a in range(3):
            nav[NAV_V + a] = v[a]
            nav[NAV_W + a] = w_b[a]
        nav[NAV_M_PER_RAD_LAT], nav[NAV_M_PER_RAD_LON] = per_lat, per_lon
        for j in range(b_first, b_count):  # the baro samples since the last epoch, in order
            meas[0], meas[1] = b_y[j], t_e - b_t[j]
            _, n_b, acc = _measure(kind_baro, x, p, nav, c, meas, lever, n_pos, tables, work)
            b_y[j], b_s[j], b_nis[j], b_ok[j] = y_out[0], s_out[0], n_b, acc
            b_r[j], b_rg[j] = r[0], r_gate[0]
            if acc:
                last_ok[BARO_HEIGHT] = b_t[j]
            elif b_t[j] - last_ok[BARO_HEIGHT] > glitch_s:
                # baro rejected for too long: the INS height is wrong, not the baro; reset it
                x_down = x[POS0 + 2] - y_out[0]  # the innovation of this sample becomes zero
                _zero_state(x, p, POS0 + 2, r_tab[BARO_HEIGHT])
                x[POS0 + 2] = x_down
                resets += 1
                reset_here = True
                last_ok[BARO_HEIGHT] = b_t[j]
        b_first = b_count
        gi = ev_gnss[e]
        if gi >= 0 and g_ok[gi]:
            for i in range(3):
                meas[MEAS_VALUE + i] = g_val[gi, i]
                meas[MEAS_R + i], meas[MEAS_R_GATE + i] = g_r[gi, i], g_rg[gi, i]
            k, n_p, acc_p = _measure(kind_pos, x, p, nav, c, meas, lever, n_pos, tables, work)
            for i in range(k):
                inn[o, axis[i]], inn_s[o, axis[i]] = y_out[i], s_out[i]
                inn_r[o, axis[i]], inn_rg[o, axis[i]] = r[i], r_gate[i]
            nis[o, 0], ok[o, 0] = n_p, acc_p
            for i in range(3):
                meas[MEAS_VALUE + i] = g_val[gi, 3 + i]
                meas[MEAS_R + i], meas[MEAS_R_GATE + i] = g_r[gi, 3 + i], g_rg[gi, 3 + i]
            k_v, n_v, acc_v = _measure(kind_vel, x, p, nav, c, meas, lever, n_pos, tables, work)
            for i in range(k_v):
                inn[o, 3 + axis[i]], inn_s[o, 3 + axis[i]] = y_out[i], s_out[i]
                inn_r[o, 3 + axis[i]], inn_rg[o, 3 + axis[i]] = r[i], r_gate[i]
            nis[o, 1], ok[o, 1] = n_v, acc_v
            # GLITCH_RAD-style: a kind rejected for longer than glitch_s is reset to the receiver
            if acc_p:
                last_ok[GNSS_POSITION] = t_e
            elif t_e - last_ok[GNSS_POSITION] > glitch_s:
                antenna_offset_into(c, lever, arm)
                lat_e = g_val[gi, 0] - arm[0] / per_lat  # the IMU, not the antenna
                lon_e = g_val[gi, 1] - arm[1] / per_lon
                down = not use_baro and not np.isnan(g_val[gi, 2])
                if down:
                    h_e = g_val[gi, 2] + arm[2]
                for i in range(3 if down else 2):
                    _zero_state(x, p, POS0 + i, g_rg[gi, i])
                resets += 1
                reset_here = True
                last_ok[GNSS_POSITION] = t_e
            if k_v == 0:
                pass  # no velocity from this receiver: nothing to reset to
            elif acc_v:
                last_ok[GNSS_VELOCITY] = t_e
            elif t_e - last_ok[GNSS_VELOCITY] > glitch_s:
                antenna_velocity_into(c, w_b, lever, arm_v)
                for i in range(3):
                    if np.isnan(g_val[gi, 3 + i]):
                        continue
                    v[i] = g_val[gi, 3 + i] - arm_v[i]
                    v_prev[i] = v[i]
                    _zero_state(x, p, VEL0 + i, g_rg[gi, 3 + i])
                resets += 1
                reset_here = True
                last_ok[GNSS_VELOCITY] = t_e
        if use_mag and j_mag < m_t.shape[0]:  # none left once the last one is used
            # the newest magnetometer sample since the last one used, if at most MAG_MAX_AGE_S
            # old: its field carried to the epoch by the body rate (d m_b/dt = -w_b x m_b)
            while j_mag + 1 < m_t.shape[0] and m_t[j_mag + 1] <= t_e:
                j_mag += 1
            age = t_e - m_t[j_mag]
            if 0.0 <= age <= MAG_MAX_AGE_S:
                mb = m_field[j_mag]
                wx = w_b[1] * mb[2] - w_b[2] * mb[1]
                wy = w_b[2] * mb[0] - w_b[0] * mb[2]
                wz = w_b[0] * mb[1] - w_b[1] * mb[0]
                meas[MEAS_VALUE] = mb[0] - age * wx - comp[_MB]
                meas[MEAS_VALUE + 1] = mb[1] - age * wy - comp[_MB + 1]
                meas[MEAS_VALUE + 2] = mb[2] - age * wz - comp[_MB + 2]
                for a in range(3):
                    nav[NAV_FIELD + a] = m_earth[j_mag, a]
                k_m, n_m, acc_m = _measure(kind_mag, x, p, nav, c, meas, lever, n_pos, tables, work)
                for i in range(k_m):
                    inn[o, 6 + axis[i]], inn_s[o, 6 + axis[i]] = y_out[i], s_out[i]
                    inn_r[o, 6 + axis[i]], inn_rg[o, 6 + axis[i]] = r[i], r_gate[i]
                nis[o, 2], ok[o, 2] = n_m, acc_m
                j_mag += 1  # used
        verdict, state = kalman.check_covariance(p)
        if verdict != kalman.COV_OK:
            status[0], status[1], status[2] = verdict, t_e, state
            break
        reset_at[o] = reset_here
        if store:
            for i in range(n):
                st_x[o, i] = x[i]
            st_r[o] = reset_here
            kalman.pack_upper_into(p, st_pp[o])
        # closed-loop feedback, then the error state is zero again
        if x[ATT0] != 0.0 or x[ATT0 + 1] != 0.0 or x[ATT0 + 2] != 0.0:
            rotation.quat_from_rotvec_into(x[ATT0], x[ATT0 + 1], x[ATT0 + 2], qa)
            rotation.quat_multiply_into(qa, q, qb)
            nq = np.sqrt(qb[0] ** 2 + qb[1] ** 2 + qb[2] ** 2 + qb[3] ** 2)
            sign = -1.0 if qb[0] < 0.0 else 1.0
            for i in range(4):
                q[i] = sign * qb[i] / nq
        anyx = False
        for i in range(n):
            if x[i] != 0.0:
                anyx = True
                break
        if anyx:
            lat_e -= x[POS0] / per_lat
            lon_e -= x[POS0 + 1] / per_lon
            h_e += x[POS0 + 2]
            for a in range(3):
                v[a] -= x[VEL0 + a]
                v_prev[a] -= x[VEL0 + a]  # the extrapolation keeps its slope
            for i in range(n - N_NAV):
                comp[i] += x[N_NAV + i]
        for a in range(3):
            g_comp[a] = comp[_GB + a] + comp[_GD + a]
            a_comp[a] = comp[_AB + a] + comp[_AD + a]
        # carry the corrected state back to the last IMU sample time
        lat = lat_e - lead * v[0] / per_lat
        lon = lon_e - lead * v[1] / ((r_n + h) * np.cos(lat))
        h = h_e + lead * v[2]
        mech[M_LAT], mech[M_LON], mech[M_H] = lat, lon, h
        if full and k_cur > k0:  # the sample at the epoch: corrected
            row = k_cur - 1 - k0
            _full_row(fr_geo, fr_v, fr_q, row, lat, lon, h, v, q)
            fr_epoch[row] = o
        out_t[o] = t_cur
        _full_row(out_geo, out_v, out_q, o, lat, lon, h, v, q)
        for i in range(n):
            out_sig[o, i] = np.sqrt(p[i, i])
        for i in range(n - N_NAV):
            out_comp[o, i] = comp[i]
        o += 1
    return (
        out_t,
        out_geo,
        out_v,
        out_q,
        out_sig,
        out_comp,
        inn,
        inn_s,
        nis,
        ok,
        resets,
        b_t,
        b_y,
        b_s,
        b_nis,
        b_ok,
        st_x,
        st_pp,
        st_qd,
        st_phi,
        st_r,
        st_structured,
        status,
        fr_geo,
        fr_v,
        fr_q,
        fr_epoch,
        inn_r,
        inn_rg,
        b_r,
        b_rg,
        reset_at,
        sh_epoch,
        sh_age,
    )
