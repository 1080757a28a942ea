"""Truth of a resolved scenario: geodetic position, NED velocity, attitude, and ideal IMU outputs.

Kinematics come from the scenario's smooth channels (speed V, climb rate w, turn rate r)::

    v_h = sqrt(V^2 - w^2),  gamma = asin(w / V),  yaw = yaw0 + int r dt
    velocity_n = [v_h cos(yaw), v_h sin(yaw), -w]
    roll = atan(v_h r / g0)  (coordinated),  pitch = gamma + angle_of_attack

all with exact derivatives.

A multirotor (:class:`~synth.scenario.MultirotorKinematics`) flies on its NED velocity profiles
``v_n`` (acceleration ``a_n``, jerk ``j_n``: exact derivatives) and a commanded yaw. Its thrust
axis, body -Z, is along the specific force it needs (``z_n = [0, 0, 1]``)::

    d_n = -f_n = g z_n - a_n - 2 w_ie_n x v_n   (w_ie, g: at the start latitude, g at the height)
    [X, Y, Z] = Rz(yaw)' d_n
    pitch = atan2(X, Z),  roll = atan2(-Y, sqrt(X^2 + Z^2))

so that ``mat_nb z_n`` is along ``d_n``; the Euler rates follow exactly from
``d/dt d_n = dg/dt z_n - j_n - 2 w_ie_n x a_n``. The transport rate and the latitude change are
left out of the thrust direction (below 1e-5 rad at survey speeds; the IMU's specific force is
the full one). In a hover the attitude is exactly level.

Latitude and longitude integrate ``velocity_n`` over the WGS-84 radii by Gauss-Legendre
collocation (4 nodes per IMU interval, order 8, fixed-point iterations: the dependence on
latitude is weak, so three sweeps reach machine precision).

The ideal IMU output of interval ``(t_{k-1}, t_k]`` is the interval average of the true body rates::

    gyro_b[k]  = (1/dt) int omega_ib_b dt,  omega_ib_b = omega_nb_b + mat_bn (w_ie_n + w_en_n)
    accel_b[k] = (1/dt) int f_b dt,         f_n = dv_n/dt + (2 w_ie_n + w_en_n) x v_n - g_n

evaluated by the same 4-node Gauss-Legendre rule (exact for polynomials of degree 7), i.e.
``delta_theta / dt`` and ``delta_v / dt`` -- not the rotation vector between two attitudes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.rotation import mat_from_euler, quat_from_euler
from synth.scenario import G0, AnyKinematics, Kinematics, MultirotorKinematics

FloatArray = NDArray[np.float64]

_N_NODES = 4
_N_SWEEPS = 3
_CHUNK = 100_000  # IMU intervals per chunk: bounds memory for hour-long flights


def _gauss_legendre_rule(n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Nodes ``c`` and weights ``w`` on [0, 1], and ``S[j, m] = int_0^{c_j} L_m(u) du``."""
    x, w = np.polynomial.legendre.leggauss(n)
    c, w = 0.5 * (x + 1.0), 0.5 * w
    s = np.empty((n, n))
    for m in range(n):
        basis = np.polynomial.Polynomial.fit(
            c, np.eye(n)[m], n - 1, domain=[0.0, 1.0], window=[0.0, 1.0]
        )
        integ = basis.integ()
        s[:, m] = integ(c) - integ(0.0)
    return c, w, s


NODES, WEIGHTS, PARTIAL = _gauss_legendre_rule(_N_NODES)


@dataclass(frozen=True)
class Motion:
    """Kinematic quantities at a set of times (shapes ``(...)`` or ``(..., 3)``)."""

    height_msl: FloatArray
    velocity_n: FloatArray
    accel_n: FloatArray
    roll: FloatArray
    pitch: FloatArray
    yaw: FloatArray
    euler_rates: FloatArray  # d(roll, pitch, yaw)/dt


def motion(kin: AnyKinematics, t: FloatArray) -> Motion:
    """Evaluate the kinematics at times ``t`` (any shape), exactly."""
    if isinstance(kin, MultirotorKinematics):
        return _multirotor_motion(kin, t)
    return _fixed_wing_motion(kin, t)


def _multirotor_motion(kin: MultirotorKinematics, t: FloatArray) -> Motion:
    """A multirotor's motion (module docstring): thrust along the specific force, yaw commanded."""
    st = kin.start
    velocity_n = np.stack([p.value(t) for p in kin.velocity_n], axis=-1)
    accel_n = np.stack([p.derivative(t) for p in kin.velocity_n], axis=-1)
    jerk_n = np.stack([p.second_derivative(t) for p in kin.velocity_n], axis=-1)
    height = st.height_msl_m - kin.velocity_n[2].integral(t)
    yaw = math.radians(st.heading_deg) + kin.yaw_rate.integral(t)
    yaw_rate = kin.yaw_rate.value(t)
    lat0 = math.radians(st.lat_deg)
    w_ie = earth.earth_rate_n(lat0)
    h_ell = height + st.geoid_undulation_m
    g = earth.gravity(lat0, h_ell)
    # normal gravity is quadratic in height: the central difference is its exact slope
    g_rate = 0.5 * (earth.gravity(lat0, h_ell + 1.0) - earth.gravity(lat0, h_ell - 1.0))
    g_rate = g_rate * -velocity_n[..., 2]
    d = -accel_n - 2.0 * np.cross(w_ie, velocity_n)  # -f_n, the thrust axis (body +Z) direction
    d[..., 2] += g
    d_rate = -jerk_n - 2.0 * np.cross(w_ie, accel_n)
    d_rate[..., 2] += g_rate
    cy, sy = np.cos(yaw), np.sin(yaw)
    x = cy * d[..., 0] + sy * d[..., 1]  # d in the yawed (heading) frame
    y = -sy * d[..., 0] + cy * d[..., 1]
    z = d[..., 2]
    xd = cy * d_rate[..., 0] + sy * d_rate[..., 1] + yaw_rate * y
    yd = -sy * d_rate[..., 0] + cy * d_rate[..., 1] - yaw_rate * x
    zd = d_rate[..., 2]
    xz = np.hypot(x, z)
    xz_rate = (x * xd + z * zd) / xz
    pitch = np.arctan2(x, z)
    pitch_rate = (z * xd - x * zd) / xz**2
    roll = np.arctan2(-y, xz)
    roll_rate = (y * xz_rate - xz * yd) / (xz**2 + y**2)
    return Motion(
        height_msl=height,
        velocity_n=velocity_n,
        accel_n=accel_n,
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        euler_rates=np.stack([roll_rate, pitch_rate, yaw_rate], axis=-1),
    )


def _fixed_wing_motion(kin: Kinematics, t: FloatArray) -> Motion:
    """A coordinated fixed-wing's motion (module docstring)."""
    st = kin.start
    v, vd = kin.speed.value(t), kin.speed.derivative(t)
    w, wd = kin.climb_rate.value(t), kin.climb_rate.derivative(t)
    r, rd = kin.turn_rate.value(t), kin.turn_rate.derivative(t)
    yaw = math.radians(st.heading_deg) + kin.turn_rate.integral(t)
    height = st.height_msl_m + kin.climb_rate.integral(t)
    vh = np.sqrt(v**2 - w**2)
    vhd = (v * vd - w * wd) / vh
    gamma = np.arcsin(w / v)
    gammad = (wd * v - w * vd) / (v * vh)
    cy, sy = np.cos(yaw), np.sin(yaw)
    velocity_n = np.stack([vh * cy, vh * sy, -w], axis=-1)
    accel_n = np.stack([vhd * cy - vh * r * sy, vhd * sy + vh * r * cy, -wd], axis=-1)
    a = vh * r / G0
    roll = np.arctan(a)
    rolld = (vhd * r + vh * rd) / G0 / (1.0 + a**2)
    pitch = gamma + math.radians(st.angle_of_attack_deg)
    return Motion(
        height_msl=height,
        velocity_n=velocity_n,
        accel_n=accel_n,
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        euler_rates=np.stack([rolld, gammad, r], axis=-1),
    )


def body_rates(m: Motion) -> FloatArray:
    """``omega_nb_b`` from Euler angles and their rates (ZYX), shape ``(..., 3)``, rad/s."""
    sr, cr = np.sin(m.roll), np.cos(m.roll)
    sp, cp = np.sin(m.pitch), np.cos(m.pitch)
    rd, pd, yd = np.moveaxis(m.euler_rates, -1, 0)
    return np.stack([rd - yd * sp, pd * cr + yd * sr * cp, -pd * sr + yd * cr * cp], axis=-1)


def _collocate_latlon(
    lat0: float, lon0: float, dt: FloatArray, h_ell: FloatArray, velocity_n: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Latitude and longitude at interval ends and nodes by Gauss-Legendre collocation.

    Parameters
    ----------
    lat0, lon0 : float
        At the start of the first interval, rad.
    dt : (m,) float64
        Interval lengths, s.
    h_ell, velocity_n : (m, q), (m, q, 3)
        Ellipsoidal height and NED velocity at the q nodes of each interval.

    Returns
    -------
    ends : (m, 2)
        ``(lat, lon)`` at the end of each interval.
    nodes : (m, q, 2)
        ``(lat, lon)`` at each node.
    """
    m = dt.shape[0]
    nodes = np.empty((m, _N_NODES, 2))
    nodes[..., 0], nodes[..., 1] = lat0, lon0
    for _ in range(_N_SWEEPS):
        rates = earth.geodetic_rates(nodes[..., 0], h_ell, velocity_n)[..., :2]  # (m, q, 2)
        ends = np.array([lat0, lon0]) + np.cumsum(
            dt[:, None] * np.einsum("q,mqc->mc", WEIGHTS, rates), axis=0
        )
        begin = np.vstack([[lat0, lon0], ends[:-1]])
        nodes = begin[:, None, :] + dt[:, None, None] * np.einsum("jq,mqc->mjc", PARTIAL, rates)
    return ends, nodes


def _specific_force_and_rate(
    m: Motion, lat: FloatArray, h_ell: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """True ``f_b`` (m/s^2) and ``omega_ib_b`` (rad/s) at the points of ``m``."""
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h_ell, m.velocity_n)
    f_n = m.accel_n + np.cross(2.0 * w_ie + w_en, m.velocity_n) - earth.gravity_n(lat, h_ell)
    mat_nb = mat_from_euler(m.roll, m.pitch, m.yaw)
    f_b = np.einsum("...ji,...j->...i", mat_nb, f_n)
    w_ib_b = body_rates(m) + np.einsum("...ji,...j->...i", mat_nb, w_ie + w_en)
    return f_b, w_ib_b


@dataclass(frozen=True)
class Truth:
    """Truth at the sample grid ``t`` (first entry: the start, before any IMU sample).

    Attributes
    ----------
    t : (n + 1,) float64
    lat, lon : (n + 1,) rad
    height_ell_m, height_msl_m : (n + 1,) m
    velocity_n : (n + 1, 3) m/s
    quat_nb : (n + 1, 4)
    roll, pitch, yaw : (n + 1,) rad
    gyro_b, accel_b : (n, 3)
        Ideal interval-average IMU outputs for the intervals ``(t[k-1], t[k]]``, k = 1..n.
    """

    t: FloatArray
    lat: FloatArray
    lon: FloatArray
    height_ell_m: FloatArray
    height_msl_m: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    roll: FloatArray
    pitch: FloatArray
    yaw: FloatArray
    gyro_b: FloatArray
    accel_b: FloatArray


def truth_on_grid(
    kin: AnyKinematics, t: FloatArray, progress: Callable[[float], None] | None = None
) -> Truth:
    """Truth and ideal IMU outputs on a strictly increasing time grid ``t`` (s), ``t[0]`` >= 0.

    Works in chunks of intervals so that an hour at 400 Hz stays within a few hundred MB;
    ``progress`` (optional) is called with the fraction done after each chunk.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0.0):
        raise ValueError("the sample grid must be a strictly increasing 1-D array of >= 2 times")
    n_undulation = kin.start.geoid_undulation_m
    lat = np.empty(t.size)
    lon = np.empty(t.size)
    lat[0], lon[0] = math.radians(kin.start.lat_deg), math.radians(kin.start.lon_deg)
    gyro_b = np.empty((t.size - 1, 3))
    accel_b = np.empty((t.size - 1, 3))
    for k0 in range(0, t.size - 1, _CHUNK):
        k1 = min(k0 + _CHUNK, t.size - 1)
        dt = t[k0 + 1 : k1 + 1] - t[k0:k1]
        tau = t[k0:k1, None] + dt[:, None] * NODES  # (m, q)
        mo = motion(kin, tau)
        h_ell = mo.height_msl + n_undulation
        ends, nodes = _collocate_latlon(lat[k0], lon[k0], dt, h_ell, mo.velocity_n)
        lat[k0 + 1 : k1 + 1], lon[k0 + 1 : k1 + 1] = ends[:, 0], ends[:, 1]
        f_b, w_b = _specific_force_and_rate(mo, nodes[..., 0], h_ell)
        accel_b[k0:k1] = np.einsum("q,mqc->mc", WEIGHTS, f_b)
        gyro_b[k0:k1] = np.einsum("q,mqc->mc", WEIGHTS, w_b)
        if progress is not None:
            progress(k1 / (t.size - 1))
    mo = motion(kin, t)
    return Truth(
        t=t,
        lat=lat,
        lon=lon,
        height_ell_m=mo.height_msl + n_undulation,
        height_msl_m=mo.height_msl,
        velocity_n=mo.velocity_n,
        quat_nb=quat_from_euler(mo.roll, mo.pitch, mo.yaw),
        roll=mo.roll,
        pitch=mo.pitch,
        yaw=np.angle(np.exp(1j * mo.yaw)),
        gyro_b=gyro_b,
        accel_b=accel_b,
    )
