"""Rauch-Tung-Striebel smoothing of the closed-loop error-state filter.

After each update the filter feeds its error estimate ``x+_k`` back into the nominal trajectory
and resets the error to zero, so every epoch's filtered error about the post-update nominal is
zero and its predicted error about the next pre-update nominal is zero too. Writing ``s_k`` for
the smoothed error about the post-update nominal at epoch k, the RTS recursion becomes::

    C_k   = P+_k Phi_{k+1}' (P-_{k+1})^-1
    s_k   = C_k (s_{k+1} + x+_{k+1})                  (s_N = 0)
    Ps_k  = P+_k + C_k (Ps_{k+1} - P-_{k+1}) C_k'

and the smoothed state is the filtered (post-update) state corrected by ``s_k``. The nodes are
the filter's epochs (``run_loose(..., store_smoother=True)``): the GNSS epochs, and one per
``update_interval_s`` in outages, so that the baro samples between them are inside the epochs'
batched updates and the recursion is exact at 10 Hz rather than a 22x22 step per baro sample.
The backward pass is compiled (``_rts``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from replay import kalman
from replay.error_model import (
    ATT,
    N_NAV,
    NAMES,
    POS0,
    SENSORS,
    VEL,
    remove_position_error,
)
from replay.flightlog import NavStream
from replay.loose import LooseResult, distinct_times
from replay.rotation import quat_from_rotvec, quat_multiply, quat_normalize

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Smoothed:
    """The smoothed solution at the filter's epochs.

    Attributes
    ----------
    nav : NavStream
        Smoothed position, velocity and attitude.
    sigma : (n, 22) float64
        Smoothed 1-sigma of every state (error_model's slices and units).
    sensor_errors : (n, 13) float64
        Smoothed accel bias, accel drift (m/s^2), gyro bias, gyro drift (rad/s), baro error (m).
    negative_variances : str
        Empty, or where the backward pass gave negative variances (their sigma is NaN).
    """

    nav: NavStream
    sigma: FloatArray
    sensor_errors: FloatArray
    negative_variances: str = ""


@njit(cache=True)
def _cholesky_solve_into(a, b, x):  # pragma: no cover - compiled
    """``x = a^-1 b`` for a symmetric positive definite ``a`` (n, n), ``b`` (n, m); ``a`` is
    overwritten by its Cholesky factor (lower). Returns False where ``a`` is not positive
    definite (``x`` then undefined)."""
    n, m = b.shape
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= a[j, k] * a[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        a[j, j] = d
        for i in range(j + 1, n):
            acc = a[i, j]
            for k in range(j):
                acc -= a[i, k] * a[j, k]
            a[i, j] = acc / d
    # L y = b, row by row (each row an axpy over the m columns), then L' x = y
    for i in range(n):
        for c in range(m):
            x[i, c] = b[i, c]
        for k in range(i):
            f = a[i, k]
            for c in range(m):
                x[i, c] -= f * x[k, c]
        inv = 1.0 / a[i, i]
        for c in range(m):
            x[i, c] *= inv
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            f = a[k, i]
            for c in range(m):
                x[i, c] -= f * x[k, c]
        inv = 1.0 / a[i, i]
        for c in range(m):
            x[i, c] *= inv
    return True


@njit(cache=True, nogil=True)
def _rts(x_plus, p_plus, p_minus, phi, reset, n_dense):  # pragma: no cover - compiled
    """The backward pass: smoothed errors s (n, n_x) and their variances (n, n_x), and False
    where a P- was not positive definite (the pass stops there). At an epoch with a reset (not
    a Kalman update) the pass restarts from the filter's estimate before it.

    ``p_plus`` / ``p_minus`` are packed triangles, ``phi`` the first ``n_dense`` rows of each
    transition then its diagonal (``replay.loose.SmootherNodes``). Per node, with C' solved
    from ``P-_{k+1} C' = Phi_{k+1} P+_k`` by Cholesky: ``s_k = C (s_{k+1} + x+_{k+1})`` and
    ``Ps_k = P+_k + C (Ps_{k+1} - P-_{k+1}) C'``, everything on preallocated workspaces."""
    n, n_x = x_plus.shape
    s = np.zeros((n, n_x))
    var = np.empty((n, n_x))
    ps = np.empty((n_x, n_x))
    pp = np.empty((n_x, n_x))
    pm = np.empty((n_x, n_x))
    a = np.empty((n_x, n_x))  # Phi P+, then C' = P-^-1 Phi P+
    ct = np.empty((n_x, n_x))
    e = np.empty((n_x, n_x))  # C (Ps - P-)
    v = np.empty(n_x)
    kalman.unpack_upper_into(p_plus[n - 1], ps)
    for i in range(n_x):
        var[n - 1, i] = ps[i, i]
    for k in range(n - 2, -1, -1):
        kalman.unpack_upper_into(p_plus[k], pp)
        if reset[k + 1]:
            for i in range(n_x):
                for j in range(n_x):
                    ps[i, j] = pp[i, j]
                var[k, i] = ps[i, i]
            continue  # s[k] = 0: the filtered state
        kalman.unpack_upper_into(p_minus[k + 1], pm)
        f = phi[k + 1]
        for i in range(n_dense):  # Phi P+: dense rows, then the diagonal ones
            for j in range(n_x):
                a[i, j] = 0.0
            for m in range(n_x):
                c = f[i * n_x + m]
                if c != 0.0:
                    for j in range(n_x):
                        a[i, j] += c * pp[m, j]
        for i in range(n_dense, n_x):
            d = f[n_dense * n_x + i]
            for j in range(n_x):
                a[i, j] = d * pp[i, j]
        for i in range(n_x):  # Ps - P-, kept in pm's place after the factorisation uses pm
            for j in range(n_x):
                e[i, j] = ps[i, j] - pm[i, j]
        if not _cholesky_solve_into(pm, a, ct):
            return s, var, False
        for i in range(n_x):
            v[i] = s[k + 1, i] + x_plus[k + 1, i]
        for j in range(n_x):  # s_k = C v = ct' v
            vj = v[j]
            for i in range(n_x):
                s[k, i] += ct[j, i] * vj
        # Ps = P+ + ct' (Ps - P-) ct: first w = (Ps - P-) ct, row by row, then ct' w
        for i in range(n_x):
            for j in range(n_x):
                pm[i, j] = 0.0
            for m in range(n_x):
                c = e[i, m]
                for j in range(n_x):
                    pm[i, j] += c * ct[m, j]
        for i in range(n_x):
            for j in range(n_x):
                ps[i, j] = pp[i, j]
        for m in range(n_x):
            for i in range(n_x):
                c = ct[m, i]
                if c != 0.0:
                    for j in range(n_x):
                        ps[i, j] += c * pm[m, j]
        for i in range(n_x):  # symmetric, as the exact product is
            for j in range(i + 1, n_x):
                h = 0.5 * (ps[i, j] + ps[j, i])
                ps[i, j] = h
                ps[j, i] = h
            var[k, i] = ps[i, i]
    return s, var, True


def smooth(result: LooseResult) -> Smoothed:
    """Backward RTS pass over a filter run made with ``store_smoother=True``."""
    nodes = result.diagnostics.smoother
    if nodes is None or nodes.x_plus.shape[0] == 0:
        raise ValueError("the filter run holds no smoother nodes: run it with store_smoother=True")
    if not nodes.structured.all():
        raise ValueError("a transition's sensor rows are not diagonal: the nodes cannot hold it")
    s, var, ok = _rts(nodes.x_plus, nodes.p_plus, nodes.p_minus, nodes.phi, nodes.reset, N_NAV)
    if not ok:
        raise ValueError("a predicted covariance of the filter is not positive definite")
    lat, lon, h = remove_position_error(
        nodes.geo[:, 0], nodes.geo[:, 1], nodes.geo[:, 2], s[:, POS0 : POS0 + 3]
    )
    quat = quat_normalize(quat_multiply(quat_from_rotvec(s[:, ATT]), nodes.quat_nb))
    sensors = nodes.sensor_errors + s[:, SENSORS]
    keep = distinct_times(nodes.t)
    nav = NavStream(
        t=nodes.t[keep],
        lat=lat[keep],
        lon=lon[keep],
        height_m=h[keep],
        velocity_n=(nodes.velocity_n - s[:, VEL])[keep],
        quat_nb=quat[keep],
        height_datum=nodes.height_datum,
    )
    negative = var < 0.0
    note = ""
    if negative.any():  # the backward pass lost positive definiteness there: say so, clip nothing
        k, i = np.argwhere(negative)[0]
        note = (
            f"{int(negative.sum())} negative smoothed variances (sigma left NaN there), the "
            f"first of {NAMES[i]} at t = {nodes.t[k]:.3f} s ({var[k, i]:.3g})"
        )
    sigma = np.sqrt(np.where(negative, np.nan, var))
    return Smoothed(nav, sigma[keep], sensors[keep], note)
