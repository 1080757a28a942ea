"""The loosely coupled filter's recursion compiled with numba (the same equations as
``replay.loose``, which stays the readable reference; a test holds the two to one result).

Everything per IMU sample and per epoch runs inside one compiled loop on preallocated arrays:
the mechanization of the samples up to each epoch (``replay.strapdown._mechanize``), the
covariance step (F and Qd rebuilt every 0.1 s), the gated sequential scalar updates and the
closed-loop feedback.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from replay import earth
from replay.error_model import N_STATES, _skew_into, noise_into, transition_into
from replay.strapdown import _gravity, _mechanize, _qmul, _qrv

_A, _E2, _W = earth.A, earth.E2, earth.RATE
N = N_STATES


@njit(cache=True)
def propagate(p, phi, qd, out):  # pragma: no cover - compiled
    """``out = Phi P Phi' + Qd`` using Phi's structure: rows 9..21 (biases, Gauss-Markov
    drifts, baro error) are diagonal, so only the 9 navigation rows are dense."""
    m = np.empty((N, N))  # Phi P
    for i in range(9):
        for j in range(N):
            acc = 0.0
            for k in range(N):
                acc += phi[i, k] * p[k, j]
            m[i, j] = acc
    for i in range(9, N):
        d = phi[i, i]
        for j in range(N):
            m[i, j] = d * p[i, j]
    for i in range(N):
        for j in range(9):
            acc = 0.0
            for k in range(N):
                acc += m[i, k] * phi[j, k]
            out[i, j] = acc
        for j in range(9, N):
            out[i, j] = m[i, j] * phi[j, j]
    for i in range(N):
        for j in range(i + 1, N):
            s = 0.5 * (out[i, j] + out[j, i]) + 0.5 * (qd[i, j] + qd[j, i])
            out[i, j] = s
            out[j, i] = s
        out[i, i] += qd[i, i]


@njit(cache=True)
def scalar_update(x, p, h, z, r):  # pragma: no cover - compiled
    """One scalar Joseph update in place; returns (innovation, s)."""
    u = p @ h
    s = h @ u + r
    y = z - h @ x
    k = u / s
    x += k * y
    for i in range(N):
        for j in range(N):
            p[i, j] += -u[i] * k[j] - k[i] * u[j] + s * k[i] * k[j]
    return y, s


@njit(cache=True)
def _baro_update(x, p, z, r, c_v, gate, u):  # pragma: no cover - compiled
    """One baro sample's row, gated, in place without temporaries.

    h = -e_down - e_baro + c_v e_vdown: a sample taken ``c_v`` seconds before the epoch saw the
    down error as it was then, ``e_down - c_v e_vdown``. Returns (innovation, s, nis, accepted).
    """
    for i in range(N):
        u[i] = -p[i, 2] - p[i, 21] + c_v * p[i, 5]  # P h
    hu = -u[2] - u[21] + c_v * u[5]
    y = z + x[2] + x[21] - c_v * x[5]  # z - h x
    s = hu + r
    nis = y * y / s
    if nis > gate:
        return y, s, nis, False
    for i in range(N):
        k_i = u[i] / s
        x[i] += k_i * y
    for i in range(N):
        k_i = u[i] / s
        for j in range(N):
            k_j = u[j] / s
            p[i, j] += -u[i] * k_j - k_i * u[j] + s * k_i * k_j  # Joseph, O(n^2)
    return y, s, nis, True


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


@njit(cache=True)
def _gated_update(x, p, hm, z, r_upd, r_gate, gate):  # pragma: no cover - compiled
    """Vector measurement: NIS with the gate's R, then sequential scalar updates (in place).

    Returns (nis, accepted, innovation (m,), s_diag (m,)).
    """
    m = hm.shape[0]
    y = z - hm @ x
    s_full = hm @ p @ hm.T
    s_gate = s_full.copy()
    s_diag = np.empty(m)
    for i in range(m):
        s_gate[i, i] += r_gate[i]
        s_diag[i] = s_full[i, i] + r_upd[i]
    if m == 1:  # a scalar: no linear solve
        nis = y[0] * y[0] / s_gate[0, 0]
    else:
        nis = y @ np.linalg.solve(s_gate, y)
    if nis > gate:
        return nis, False, y, s_diag
    for i in range(m):
        scalar_update(x, p, hm[i].copy(), z[i], r_upd[i])
    return nis, True, y, s_diag


@njit(cache=True)
def run(
    imu_t,
    gyro,
    accel,
    point,
    events,
    node,
    ev_baro,
    ev_gnss,
    g_lat,
    g_lon,
    g_h,
    g_vel,
    g_ok,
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
):  # pragma: no cover
    """The loosely coupled filter over all events; see ``replay.loose.run_loose``.

    ``node`` marks the filter epochs (``node_flags``); the baro samples since the previous epoch
    update each epoch one by one, after its covariance step.
    With ``store`` the smoother's nodes (x+, P+, P-, Phi per epoch) are kept.
    """
    (
        r_pos,
        r_pos_gate,
        r_vel,
        r_vel_gate,
        r_baro,
        gate_pos,
        gate_vel,
        gate_baro,
        glitch_s,
        tau_a,
        tau_g,
        tau_b,
        n_a,
        n_g,
        s_a,
        s_g,
        s_b,
        f_refresh,
    ) = (
        prm[0],
        prm[1],
        prm[2],
        prm[3],
        prm[4],
        prm[5],
        prm[6],
        prm[7],
        prm[8],
        prm[9],
        prm[10],
        prm[11],
        prm[12],
        prm[13],
        prm[14],
        prm[15],
        prm[16],
        prm[17],
    )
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
    out_sig = np.empty((n_out, N))
    out_comp = np.empty((n_out, 13))
    inn = np.full((n_out, 6), np.nan)  # gnss position y (3), gnss velocity y (3)
    inn_s = np.full((n_out, 6), np.nan)
    nis = np.full((n_out, 2), np.nan)  # position, velocity
    ok = np.zeros((n_out, 2), np.bool_)
    n_bs = 0
    if use_baro:
        for e in range(m):
            if not np.isnan(ev_baro[e]):
                n_bs += 1
    b_t = np.empty(n_bs)  # per baro sample: time, innovation, S, NIS, accepted
    b_y = np.empty(n_bs)
    b_s = np.full(n_bs, np.nan)
    b_nis = np.full(n_bs, np.nan)
    b_ok = np.zeros(n_bs, np.bool_)
    st_x = np.zeros((n_st, N))
    st_r = np.zeros(n_st, np.bool_)  # a reset at the epoch: the smoother must not cross it
    st_pp = np.empty((n_st, N, N))
    st_pm = np.empty((n_st, N, N))
    st_phi = np.empty((n_st, N, N))
    p = p0.copy()
    p_next = np.empty((N, N))
    u_work = np.empty(N)
    comp = np.zeros(13)
    v = v0.copy()
    q = q0.copy()
    w_b = np.zeros(3)
    t_cur = t0
    t_cov = t0
    k_cur = np.searchsorted(imu_t, t0, side="right")
    last_pos_ok = t0
    last_vel_ok = t0
    last_baro_ok = t0
    resets = 0
    have_f = False
    structured = False
    t_f, dt_f = 0.0, 0.0
    f = np.zeros((N, N))
    phi = np.eye(N)
    qd = np.zeros((N, N))
    eye = np.eye(N)
    no_idx = np.zeros(0, np.int64)
    no_val = np.zeros((0, 6))
    h_vel = np.zeros((3, N))
    for i in range(3):
        h_vel[i, 3 + i] = 1.0
    has_lever = lever[0] != 0.0 or lever[1] != 0.0 or lever[2] != 0.0
    qa = np.empty(4)
    qb = np.empty(4)
    b_count, b_first = 0, 0
    o = 0
    for e in range(m):
        t_e = events[e]
        k_end = np.searchsorted(imu_t, t_e, side="right")
        have_seg = k_end > k_cur
        f_b = np.zeros(3)
        if have_seg:
            ns = k_end - k_cur
            ts = imu_t[k_cur:k_end]
            a_c = accel[k_cur:k_end] - (comp[0:3] + comp[3:6])
            g_c = gyro[k_cur:k_end] - (comp[6:9] + comp[9:12])
            dth = np.empty((ns, 3))
            dvl = np.empty((ns, 3))
            prev_t = t_cur
            for j in range(ns):
                dt_j = ts[j] - prev_t
                jp = j - 1 if j > 0 else 0
                for a in range(3):
                    if point:
                        dth[j, a] = 0.5 * (g_c[j, a] + g_c[jp, a]) * dt_j
                        dvl[j, a] = 0.5 * (a_c[j, a] + a_c[jp, a]) * dt_j
                    else:
                        dth[j, a] = g_c[j, a] * dt_j
                        dvl[j, a] = a_c[j, a] * dt_j
                prev_t = ts[j]
            o_lat, o_lon, o_h, o_v, o_q = _mechanize(
                t_cur, ts, dth, dvl, lat, lon, h, v.copy(), q.copy(), no_idx, no_val, no_idx
            )
            lat, lon, h = o_lat[-1], o_lon[-1], o_h[-1]
            v = o_v[-1].copy()
            q = o_q[-1].copy()
            for a in range(3):
                f_b[a] = a_c[:, a].mean()
                w_b[a] = g_c[:, a].mean()
            t_cur = ts[-1]
            k_cur = k_end
        # the INS at the event time (position by the velocity from the last sample)
        lead = t_e - t_cur
        sl = np.sin(lat)
        wq = np.sqrt(1.0 - _E2 * sl * sl)
        r_m = _A * (1.0 - _E2) / wq**3
        r_n = _A / wq
        lat_e = lat + lead * v[0] / (r_m + h)
        lon_e = lon + lead * v[1] / ((r_n + h) * np.cos(lat))
        h_e = h - lead * v[2]
        if use_baro and not np.isnan(ev_baro[e]):
            # the baro sample's innovation against the INS now, with the baro error estimate
            # decayed to now; the update waits for the next epoch
            b_t[b_count] = t_e
            b_y[b_count] = h_e - (ev_baro[e] - comp[12] * np.exp(-(t_e - t_cov) / tau_b))
            b_count += 1
        if not node[e]:
            continue
        dt = t_e - t_cov
        t_cov = t_e
        w, x_, y_, z_ = q[0], q[1], q[2], q[3]
        c = np.array(
            [
                [1 - 2 * (y_ * y_ + z_ * z_), 2 * (x_ * y_ - w * z_), 2 * (x_ * z_ + w * y_)],
                [2 * (x_ * y_ + w * z_), 1 - 2 * (x_ * x_ + z_ * z_), 2 * (y_ * z_ - w * x_)],
                [2 * (x_ * z_ - w * y_), 2 * (y_ * z_ + w * x_), 1 - 2 * (x_ * x_ + y_ * y_)],
            ]
        )
        if not have_seg:
            g_here = _gravity(lat, h)
            for a in range(3):
                f_b[a] = -c[2, a] * g_here
        if (not have_f) or t_e - t_f >= f_refresh - 1e-9 or abs(dt - dt_f) > 0.01 * dt_f:
            transition_into(lat, h, v, c, f_b, tau_a, tau_g, tau_b, f)
            fdt = f * dt
            phi = eye + fdt + 0.5 * fdt @ fdt
            noise_into(c, dt, n_a, n_g, s_a, tau_a, s_g, tau_g, s_b, tau_b, qd)
            have_f, t_f, dt_f = True, t_e, dt
            structured = True  # the sensor-state rows of Phi are diagonal (checked)
            for i in range(9, N):
                for j in range(N):
                    if j != i and phi[i, j] != 0.0:
                        structured = False
        if structured:
            propagate(p, phi, qd, p_next)  # P = Phi P Phi' + Qd
            p, p_next = p_next, p
        else:
            p = phi @ p @ phi.T + qd  # P = Phi P Phi' + Qd
            p = 0.5 * (p + p.T)
        if store:
            st_pm[o] = p
            st_phi[o] = phi
        da, dg, db = np.exp(-dt / tau_a), np.exp(-dt / tau_g), np.exp(-dt / tau_b)
        for a in range(3):
            comp[3 + a] *= da
            comp[9 + a] *= dg
        comp[12] *= db
        x = np.zeros(N)
        reset_here = False
        for j in range(b_first, b_count):  # the baro samples since the last epoch, in order
            yb, sb, nb, acc = _baro_update(x, p, b_y[j], r_baro, t_e - b_t[j], gate_baro, u_work)
            b_y[j], b_s[j], b_nis[j], b_ok[j] = yb, sb, nb, acc
            if acc:
                last_baro_ok = b_t[j]
            elif b_t[j] - last_baro_ok > glitch_s:
                # baro rejected for too long: the INS height is wrong, not the baro; reset it
                x[2] -= yb  # the innovation of this sample becomes zero
                p[2, :] = 0.0
                p[:, 2] = 0.0
                p[2, 2] = r_baro
                resets += 1
                reset_here = True
                last_baro_ok = b_t[j]
        b_first = b_count
        gi = ev_gnss[e]
        if gi >= 0 and g_ok[gi]:
            arm = c @ lever
            dp = (
                np.array(
                    [
                        (lat_e - g_lat[gi]) * (r_m + h),
                        (lon_e - g_lon[gi]) * (r_n + h) * np.cos(lat),
                        -(h_e - g_h[gi]),
                    ]
                )
                + arm
            )
            h_pos = np.zeros((n_pos, N))
            for i in range(n_pos):
                h_pos[i, i] = 1.0
            arm_v = c @ np.cross(w_b, lever)  # the antenna's velocity about the IMU
            if has_lever:
                sk = np.zeros((3, 3))
                _skew_into(sk, 0, 0, arm[0], arm[1], arm[2], 1.0)
                h_pos[:, 6:9] = sk[:n_pos]
                _skew_into(sk, 0, 0, arm_v[0], arm_v[1], arm_v[2], 1.0)
                h_vel[:, 6:9] = sk
            n_p, acc_p, yp, sp = _gated_update(
                x, p, h_pos, dp[:n_pos], np.full(n_pos, r_pos), np.full(n_pos, r_pos_gate), gate_pos
            )
            for i in range(n_pos):
                inn[o, i], inn_s[o, i] = yp[i], sp[i]
            nis[o, 0], ok[o, 0] = n_p, acc_p
            dvv = v + arm_v - g_vel[gi]
            n_v, acc_v, yv, svv = _gated_update(
                x, p, h_vel, dvv, np.full(3, r_vel), np.full(3, r_vel_gate), gate_vel
            )
            for i in range(3):
                inn[o, 3 + i], inn_s[o, 3 + i] = yv[i], svv[i]
            nis[o, 1], ok[o, 1] = n_v, acc_v
            # GLITCH_RAD-style: a kind rejected for longer than glitch_s is reset to the receiver
            if acc_p:
                last_pos_ok = t_e
            elif t_e - last_pos_ok > glitch_s:
                n_r = 2 if use_baro else 3
                lat_e = g_lat[gi] - arm[0] / (r_m + h)  # the IMU, not the antenna
                lon_e = g_lon[gi] - arm[1] / ((r_n + h) * np.cos(lat))
                if not use_baro:
                    h_e = g_h[gi] + arm[2]
                for i in range(n_r):
                    x[i] = 0.0
                    p[i, :] = 0.0
                    p[:, i] = 0.0
                    p[i, i] = r_pos_gate
                resets += 1
                reset_here = True
                last_pos_ok = t_e
            if acc_v:
                last_vel_ok = t_e
            elif t_e - last_vel_ok > glitch_s:
                for i in range(3, 6):
                    v[i - 3] = g_vel[gi, i - 3] - arm_v[i - 3]
                    x[i] = 0.0
                    p[i, :] = 0.0
                    p[:, i] = 0.0
                    p[i, i] = r_vel_gate
                resets += 1
                reset_here = True
                last_vel_ok = t_e
        if store:
            st_x[o] = x
            st_r[o] = reset_here
            st_pp[o] = p
        if x[6] != 0.0 or x[7] != 0.0 or x[8] != 0.0:
            _qrv(x[6], x[7], x[8], qa)
            _qmul(qa, q, qb)
            nq = np.sqrt(qb[0] ** 2 + qb[1] ** 2 + qb[2] ** 2 + qb[3] ** 2)
            sign = -1.0 if qb[0] < 0.0 else 1.0
            for i in range(4):
                q[i] = sign * qb[i] / nq
        anyx = False
        for i in range(N):
            if x[i] != 0.0:
                anyx = True
                break
        if anyx:
            lat_e -= x[0] / (r_m + h)
            lon_e -= x[1] / ((r_n + h) * np.cos(lat))
            h_e += x[2]
            for a in range(3):
                v[a] -= x[3 + a]
                comp[a] += x[9 + a]
                comp[3 + a] += x[12 + a]
                comp[6 + a] += x[15 + a]
                comp[9 + a] += x[18 + a]
            comp[12] += x[21]
        lat = lat_e - lead * v[0] / (r_m + h)
        lon = lon_e - lead * v[1] / ((r_n + h) * np.cos(lat))
        h = h_e + lead * v[2]
        out_t[o] = t_cur
        out_geo[o, 0], out_geo[o, 1], out_geo[o, 2] = lat, lon, h
        out_v[o] = v
        out_q[o] = q
        for i in range(N):
            out_sig[o, i] = np.sqrt(p[i, i])
        out_comp[o] = comp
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
        st_pm,
        st_phi,
        st_r,
    )
