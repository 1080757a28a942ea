"""Strapdown mechanization in the local-level NED frame on WGS-84.

Per IMU interval ``(t_{k-1}, t_k]`` with increments ``dtheta = gyro dt`` and ``dv = accel dt``
(interval averages as they are; point samples by the trapezoid between neighbours):

- attitude: body rotation vector ``phi = dtheta_k + dtheta_{k-1} x dtheta_k / 12`` (two-sample
  coning), then the navigation frame's rotation ``zeta = (w_ie + w_en) dt`` at mid-interval:
  ``q_nb <- q(-zeta) * q_nb * q(phi)``, renormalised;
- velocity: ``dv_b + dtheta x dv / 2 + (dtheta_{k-1} x dv_k + dv_{k-1} x dtheta_k) / 12`` (rotation
  and two-sample sculling), rotated to n with ``(I - [zeta x] / 2) mat_nb``, plus normal gravity
  and Coriolis ``-(2 w_ie + w_en) x v`` at the extrapolated mid-interval state;
- position: latitude, longitude and ellipsoidal height by the trapezoid of the NED velocity over
  the radii at mid-interval.

The two-sample terms are used only when the two intervals are equal within 10 % (a dropped or
jittered sample falls back to the one-sample rotation term), so any rate and irregular intervals
work. The recursion runs in numba on preallocated arrays; a schedule of *resets* (position,
height, velocity replaced after a given sample) lets the separate scheme restart the INS without
leaving the compiled loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.flightlog import ImuStream, NavStream
from replay.jit import njit
from replay.rotation import mat_from_quat_into, quat_from_rotvec_into, quat_multiply_into
from replay.rows import rows_norm

FloatArray = NDArray[np.float64]

#: reset flags (bits), per reset
RESET_HORIZONTAL, RESET_HEIGHT, RESET_VELOCITY_NE, RESET_VELOCITY_DOWN = 1, 2, 4, 8
RESET_VELOCITY = RESET_VELOCITY_NE | RESET_VELOCITY_DOWN
#: where a logged IMU turns faster than FAST_RATE_RADPS and more than MAX_STEP_ANGLE_RAD in one
#: sample (a 50 Hz IMU at 200 deg/s), its strapdown integration is not judged: the coning of a
#: sample is more than its terms follow and a point sample misses the motion between samples.
#: A 400 Hz IMU at 220 deg/s turns 0.55 deg a sample and is judged.
FAST_RATE_RADPS = math.radians(200.0)
MAX_STEP_ANGLE_RAD = math.radians(4.0)


def fast_steps(t: FloatArray, gyro_b: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
    """The samples whose rotation strapdown integration of the log is not judged on
    (:data:`FAST_RATE_RADPS` and :data:`MAX_STEP_ANGLE_RAD` both exceeded), and the rotation in
    each sample, ``|w| dt`` (rad; the first sample's interval taken as the second's), (n,)
    each: one norm of the rates for both (an hour's 1.44 M rows).

    Parameters
    ----------
    t : (n,) float64
        Sample times, s.
    gyro_b : (n, 3) float64
        Body rates, rad/s.
    """
    rate = rows_norm(gyro_b)
    angle = rate * np.diff(t, prepend=t[0] - (t[1] - t[0]) if t.size > 1 else t[0])
    return (rate > FAST_RATE_RADPS) & (angle > MAX_STEP_ANGLE_RAD), angle


def too_fast(t: FloatArray, gyro_b: FloatArray) -> NDArray[np.bool_]:
    """:func:`fast_steps`' samples alone, (n,)."""
    return fast_steps(t, gyro_b)[0]


_REGULAR = 0.1  # relative interval mismatch up to which the two-sample corrections apply

_W = earth.RATE


@dataclass(frozen=True)
class NavState:
    """A navigation state: time (s), geodetic position (rad, rad, m above the ellipsoid), NED
    velocity (m/s), attitude ``quat_nb``."""

    t: float
    lat: float
    lon: float
    height_m: float
    velocity_n: FloatArray
    quat_nb: FloatArray


@dataclass(frozen=True)
class Resets:
    """States to impose after given IMU samples (the separate scheme's restarts).

    Attributes
    ----------
    index : (m,) int64
        Sample index after whose integration the reset applies, increasing.
    values : (m, 6) float64
        ``lat, lon, height_m, vN, vE, vD`` (rad, rad, m, m/s).
    flags : (m,) int64
        Bitwise OR of :data:`RESET_HORIZONTAL`, :data:`RESET_HEIGHT`,
        :data:`RESET_VELOCITY_NE`, :data:`RESET_VELOCITY_DOWN` (both: :data:`RESET_VELOCITY`).
    """

    index: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    values: FloatArray = field(default_factory=lambda: np.zeros((0, 6)))
    flags: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))


def first_after(imu: ImuStream, t0: float) -> int:
    """The index of the first sample integrated from ``t0`` s: the first with ``t > t0``."""
    return int(np.searchsorted(imu.t, t0, side="right"))


# The state one step carries, a (MECH_SIZE,) float64 array that ``step_into`` updates in place
# (a running loop, e.g. the loose filter's, keeps one and corrects it at its epochs).
M_LAT, M_LON, M_H = 0, 1, 2  #: rad, rad, m (ellipsoidal)
M_V = 3  #: NED velocity, 3 values, m/s
M_V_PREV = 6  #: the velocity one sample earlier (the mid-interval extrapolation), m/s
M_Q = 9  #: quat_nb, 4 values
M_DTH = 13  #: the previous interval's angle increment, 3 values, rad (two-sample terms)
M_DV = 16  #: the previous interval's velocity increment, 3 values, m/s
M_DT = 19  #: the previous interval, s (-1: none yet, no two-sample terms)
MECH_SIZE = 20


@njit(cache=True, no_cpython_wrapper=True)
def state_into(lat, lon, h, v, q, s):  # pragma: no cover - compiled
    """A mechanization state at rest in its history (no previous interval) into ``s``."""
    s[M_LAT], s[M_LON], s[M_H] = lat, lon, h
    for i in range(3):
        s[M_V + i] = v[i]
        s[M_V_PREV + i] = v[i]
        s[M_DTH + i] = 0.0
        s[M_DV + i] = 0.0
    for i in range(4):
        s[M_Q + i] = q[i]
    s[M_DT] = -1.0


@njit(cache=True, inline="always")
def step_into(s, dt, ax, ay, az, bx, by, bz, c, qw):  # pragma: no cover - compiled
    """One IMU interval of ``dt`` s with increments ``(ax, ay, az)`` rad and ``(bx, by, bz)``
    m/s (body FRD), applied to the state ``s`` (``M_*``) in place (module docstring).

    ``c`` (3, 3) and ``qw`` (3, 4) are workspace.
    """
    q = s[M_Q : M_Q + 4]
    lat, lon, h, vn, ve, vd = _step(
        s[M_LAT],
        s[M_LON],
        s[M_H],
        s[M_V],
        s[M_V + 1],
        s[M_V + 2],
        s[M_V_PREV],
        s[M_V_PREV + 1],
        s[M_V_PREV + 2],
        s[M_DTH],
        s[M_DTH + 1],
        s[M_DTH + 2],
        s[M_DV],
        s[M_DV + 1],
        s[M_DV + 2],
        s[M_DT],
        q,
        dt,
        ax,
        ay,
        az,
        bx,
        by,
        bz,
        c,
        qw,
    )
    s[M_V_PREV], s[M_V_PREV + 1], s[M_V_PREV + 2] = s[M_V], s[M_V + 1], s[M_V + 2]
    s[M_LAT], s[M_LON], s[M_H] = lat, lon, h
    s[M_V], s[M_V + 1], s[M_V + 2] = vn, ve, vd
    s[M_DTH], s[M_DTH + 1], s[M_DTH + 2] = ax, ay, az
    s[M_DV], s[M_DV + 1], s[M_DV + 2] = bx, by, bz
    s[M_DT] = dt


@njit(cache=True)
def _step(
    lat,
    lon,
    h,
    v0,
    v1,
    v2,
    p0,
    p1,
    p2,
    cx,
    cy,
    cz,
    ex,
    ey,
    ez,
    dt_last,
    q,
    dt,
    ax,
    ay,
    az,
    bx,
    by,
    bz,
    c,
    qw,
):  # pragma: no cover - compiled
    """``step_into`` on scalars: the new (lat, lon, h, vN, vE, vD); ``q`` in place. ``p*`` is
    the previous velocity, ``c*`` / ``e*`` the previous increments, ``dt_last`` their interval."""
    # body increments: rotation term, then two-sample coning and sculling
    px, py, pz = ax, ay, az
    ux = bx + 0.5 * (ay * bz - az * by)
    uy = by + 0.5 * (az * bx - ax * bz)
    uz = bz + 0.5 * (ax * by - ay * bx)
    if dt_last > 0.0 and abs(dt - dt_last) <= _REGULAR * dt_last:
        px += (cy * az - cz * ay) / 12.0
        py += (cz * ax - cx * az) / 12.0
        pz += (cx * ay - cy * ax) / 12.0
        ux += ((cy * bz - cz * by) + (ey * az - ez * ay)) / 12.0
        uy += ((cz * bx - cx * bz) + (ez * ax - ex * az)) / 12.0
        uz += ((cx * by - cy * bx) + (ex * ay - ey * ax)) / 12.0
    # navigation-frame rates at mid-interval (extrapolated velocity)
    vmn = 1.5 * v0 - 0.5 * p0
    vme = 1.5 * v1 - 0.5 * p1
    vmd = 1.5 * v2 - 0.5 * p2
    rm, rn = earth.radii_jit(lat)
    lat_m = lat + 0.5 * dt * vmn / (rm + h)
    h_m = h - 0.5 * dt * vmd
    rm, rn = earth.radii_jit(lat_m)
    sl, cl = np.sin(lat_m), np.cos(lat_m)
    wie_n, wie_d = _W * cl, -_W * sl
    wen_n = vme / (rn + h_m)
    wen_e = -vmn / (rm + h_m)
    wen_d = -vme * sl / cl / (rn + h_m)
    zx, zy, zz = (wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt
    # specific-force increment in n: (I - [zeta x] / 2) mat_nb u
    mat_from_quat_into(q, c)
    fn = c[0, 0] * ux + c[0, 1] * uy + c[0, 2] * uz
    fe = c[1, 0] * ux + c[1, 1] * uy + c[1, 2] * uz
    fd = c[2, 0] * ux + c[2, 1] * uy + c[2, 2] * uz
    fn2 = fn - 0.5 * (zy * fd - zz * fe)
    fe2 = fe - 0.5 * (zz * fn - zx * fd)
    fd2 = fd - 0.5 * (zx * fe - zy * fn)
    # Coriolis and gravity at mid-interval
    cn, ce, cd = 2 * wie_n + wen_n, wen_e, 2 * wie_d + wen_d
    g = earth.gravity_jit(lat_m, h_m)
    vn = v0 + fn2 - (ce * vmd - cd * vme) * dt
    ve = v1 + fe2 - (cd * vmn - cn * vmd) * dt
    vd = v2 + fd2 - (cn * vme - ce * vmn) * dt + g * dt
    # position: trapezoid of the velocity
    an, ae, ad = 0.5 * (v0 + vn), 0.5 * (v1 + ve), 0.5 * (v2 + vd)
    lat_new = lat + dt * an / (rm + h_m)
    lon = lon + dt * ae / ((rn + h_m) * np.cos(0.5 * (lat + lat_new)))
    h = h - dt * ad
    # attitude
    q_a, q_b, q_tmp = qw[0], qw[1], qw[2]
    quat_from_rotvec_into(-zx, -zy, -zz, q_a)
    quat_from_rotvec_into(px, py, pz, q_b)
    quat_multiply_into(q_a, q, q_tmp)
    quat_multiply_into(q_tmp, q_b, q)
    norm = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    for i in range(4):
        q[i] /= norm
    return lat_new, lon, h, vn, ve, vd


@njit(cache=True, nogil=True)
def _mechanize(
    t0, t, gyro, accel, point, prev, lat, lon, h, v0, q0, r_idx, r_val, r_flag
):  # pragma: no cover - compiled
    """:func:`mechanize` on arrays: the rates and specific forces (m, 3) after ``t0`` made
    into increments sample by sample (``gyro dt``, ``accel dt``; for point samples the
    trapezoid with the previous sample, ``prev`` (6,) before the first: gyro, accel), so that
    no (m, 3) array of them is made."""
    n = t.shape[0]
    out_lat = np.empty(n)
    out_lon = np.empty(n)
    out_h = np.empty(n)
    out_v = np.empty((n, 3))
    out_q = np.empty((n, 4))
    vn, ve, vd = v0[0], v0[1], v0[2]
    pn, pe, pd = vn, ve, vd
    q = q0.copy()
    c = np.empty((3, 3))
    qw = np.empty((3, 4))
    t_prev = t0
    dt_last = -1.0
    cx = cy = cz = ex = ey = ez = 0.0
    j = 0
    g0, g1, g2, f0, f1, f2 = prev[0], prev[1], prev[2], prev[3], prev[4], prev[5]
    for k in range(n):
        dt = t[k] - t_prev
        if point:
            ax = 0.5 * (gyro[k, 0] + g0) * dt
            ay = 0.5 * (gyro[k, 1] + g1) * dt
            az = 0.5 * (gyro[k, 2] + g2) * dt
            bx = 0.5 * (accel[k, 0] + f0) * dt
            by = 0.5 * (accel[k, 1] + f1) * dt
            bz = 0.5 * (accel[k, 2] + f2) * dt
            g0, g1, g2, f0, f1, f2 = (
                gyro[k, 0],
                gyro[k, 1],
                gyro[k, 2],
                accel[k, 0],
                accel[k, 1],
                accel[k, 2],
            )
        else:
            ax, ay, az = gyro[k, 0] * dt, gyro[k, 1] * dt, gyro[k, 2] * dt
            bx, by, bz = accel[k, 0] * dt, accel[k, 1] * dt, accel[k, 2] * dt
        lat, lon, h, wn, we, wd = _step(
            lat,
            lon,
            h,
            vn,
            ve,
            vd,
            pn,
            pe,
            pd,
            cx,
            cy,
            cz,
            ex,
            ey,
            ez,
            dt_last,
            q,
            dt,
            ax,
            ay,
            az,
            bx,
            by,
            bz,
            c,
            qw,
        )
        pn, pe, pd, vn, ve, vd = vn, ve, vd, wn, we, wd
        cx, cy, cz, ex, ey, ez, dt_last = ax, ay, az, bx, by, bz, dt
        # restarts scheduled after this sample
        while j < r_idx.shape[0] and r_idx[j] == k:
            flag = r_flag[j]
            if flag & 1:
                lat, lon = r_val[j, 0], r_val[j, 1]
            if flag & 2:
                h = r_val[j, 2]
            if flag & 4:
                vn, ve = r_val[j, 3], r_val[j, 4]
                pn, pe = vn, ve
            if flag & 8:
                vd = r_val[j, 5]
                pd = vd
            j += 1
        out_lat[k], out_lon[k], out_h[k] = lat, lon, h
        out_v[k, 0], out_v[k, 1], out_v[k, 2] = vn, ve, vd
        for i in range(4):
            out_q[k, i] = q[i]
        t_prev = t[k]
    return out_lat, out_lon, out_h, out_v, out_q


def mechanize(imu: ImuStream, start: NavState, resets: Resets | None = None) -> NavStream:
    """Integrate the IMU samples after ``start.t`` from ``start``.

    Parameters
    ----------
    imu : ImuStream
        Body FRD rates (rad/s) and specific forces (m/s^2), interval averages or point samples.
    start : NavState
        Initial state; heights above the ellipsoid.
    resets : Resets, optional
        States imposed after given samples, indices into the samples *after* ``start.t``.

    Returns
    -------
    NavStream
        The state after each sample (after any reset at that sample).
    """
    first = first_after(imu, start.t)
    t = imu.t[first:]
    # the sample before the first interval's end, for point samples' trapezoid (the first
    # itself where there is none before it)
    before = max(first - 1, 0)
    prev = np.zeros(6)
    if imu.t.size:
        prev[:3], prev[3:] = imu.gyro_b[before], imu.accel_b[before]
    r = resets or Resets()
    lat, lon, h, v, q = _mechanize(
        float(start.t),
        t,
        np.ascontiguousarray(imu.gyro_b[first:], dtype=float),
        np.ascontiguousarray(imu.accel_b[first:], dtype=float),
        imu.sample_kind == "point",
        prev,
        float(start.lat),
        float(start.lon),
        float(start.height_m),
        np.asarray(start.velocity_n, dtype=float).copy(),
        np.asarray(start.quat_nb, dtype=float).copy(),
        np.asarray(r.index, np.int64),
        np.ascontiguousarray(r.values, dtype=float),
        np.asarray(r.flags, np.int64),
    )
    return NavStream(
        t=t, lat=lat, lon=lon, height_m=h, velocity_n=v, quat_nb=q, height_datum="ellipsoid"
    )  # a NavState's heights are ellipsoidal
