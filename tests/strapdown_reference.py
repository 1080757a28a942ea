"""An independent float64 strapdown integrator for the tests (deliberately not the project's).

Plain Python floats, written from the textbook equations (Savage, "Strapdown inertial navigation
integration algorithm design", two-sample coning and sculling for interval-average samples), with
its own WGS-84 constants, so that it shares no code with ``synth`` or ``replay``.
"""

from __future__ import annotations

import math

_A = 6378137.0
_E2 = 6.69437999014e-3
_W = 7.292115e-5
_GE, _GK, _F, _M = 9.7803253359, 0.00193185265241, 1.0 / 298.257223563, 0.00344978650684


def _gravity(lat: float, h: float) -> float:
    s2 = math.sin(lat) ** 2
    g0 = _GE * (1.0 + _GK * s2) / math.sqrt(1.0 - _E2 * s2)
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 * h * h / (_A * _A))


def _radii(lat: float) -> tuple[float, float]:
    w = math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
    return _A * (1.0 - _E2) / w**3, _A / w


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _qmul(p, q):
    return (
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    )


def _qrv(v):
    a = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    k = 0.5 - a * a / 48.0 if a < 1e-8 else math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), k * v[0], k * v[1], k * v[2])


def _rot(q, v):
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z)) * v[0] + 2 * (x * y - w * z) * v[1] + 2 * (x * z + w * y) * v[2],
        2 * (x * y + w * z) * v[0] + (1 - 2 * (x * x + z * z)) * v[1] + 2 * (y * z - w * x) * v[2],
        2 * (x * z - w * y) * v[0] + 2 * (y * z + w * x) * v[1] + (1 - 2 * (x * x + y * y)) * v[2],
    )


def _rates(lat, h, v):
    rm, rn = _radii(lat)
    w_ie = (_W * math.cos(lat), 0.0, -_W * math.sin(lat))
    w_en = (v[1] / (rn + h), -v[0] / (rm + h), -v[1] * math.tan(lat) / (rn + h))
    return w_ie, w_en, rm, rn


def integrate(t, gyro_b, accel_b, lat, lon, h, velocity_n, quat_nb):
    """Integrate interval-average samples from an initial state; returns final (lat, lon, h, v, q).

    ``t`` holds the start time then one time per sample (interval ends); gyro/accel are (n, 3).
    """
    v = tuple(float(x) for x in velocity_n)
    q = tuple(float(x) for x in quat_nb)
    lat, lon, h = float(lat), float(lon), float(h)
    v_prev = v
    dth_prev = dv_prev = None
    for k in range(len(gyro_b)):
        dt = float(t[k + 1] - t[k])
        dth = tuple(float(x) * dt for x in gyro_b[k])
        dv = tuple(float(x) * dt for x in accel_b[k])
        # body increments with two-sample coning and sculling corrections
        rot = _cross(dth, dv)
        dv_b = [dv[i] + 0.5 * rot[i] for i in range(3)]
        phi = list(dth)
        if dth_prev is not None:
            c = _cross(dth_prev, dth)
            s1, s2 = _cross(dth_prev, dv), _cross(dv_prev, dth)
            for i in range(3):
                phi[i] += c[i] / 12.0
                dv_b[i] += (s1[i] + s2[i]) / 12.0
        # navigation-frame rates at mid-interval, from an extrapolated velocity
        v_mid = tuple(1.5 * v[i] - 0.5 * v_prev[i] for i in range(3))
        rm, _ = _radii(lat)
        lat_mid = lat + 0.5 * dt * v_mid[0] / (rm + h)
        h_mid = h - 0.5 * dt * v_mid[2]
        w_ie, w_en, _, _ = _rates(lat_mid, h_mid, v_mid)
        zeta = tuple((w_ie[i] + w_en[i]) * dt for i in range(3))
        dv_n = _rot(q, dv_b)
        zx = _cross(zeta, dv_n)
        cor = _cross(tuple(2 * w_ie[i] + w_en[i] for i in range(3)), v_mid)
        g = _gravity(lat_mid, h_mid)
        v_new = tuple(
            v[i] + dv_n[i] - 0.5 * zx[i] - cor[i] * dt + (g * dt if i == 2 else 0.0)
            for i in range(3)
        )
        # position: trapezoid in velocity, radii at mid-interval
        v_avg = tuple(0.5 * (v[i] + v_new[i]) for i in range(3))
        rm, rn = _radii(lat_mid)
        lat_new = lat + dt * v_avg[0] / (rm + h_mid)
        lon += dt * v_avg[1] / ((rn + h_mid) * math.cos(0.5 * (lat + lat_new)))
        lat = lat_new
        h -= dt * v_avg[2]
        # attitude: body rotation then navigation-frame rotation
        q = _qmul(_qmul(_qrv(tuple(-z for z in zeta)), q), _qrv(phi))
        n = math.sqrt(sum(x * x for x in q))
        q = tuple(x / n for x in q)
        v_prev, v = v, v_new
        dth_prev, dv_prev = dth, dv
    return lat, lon, h, v, q
