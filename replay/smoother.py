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
The backward pass is compiled, in blocks of nodes (:func:`backward_pass`): per node the gain
C_k from the filter's nodes alone (``_gains``), then the recursion (``_recursion``), so that
where two CPUs are free one block's gains are computed while the recursion runs through the
block after it. The filter keeps P+, Phi and Qd per node, not P-:
``P-_{k+1} = Phi_{k+1} P+_k Phi_{k+1}' + Qd_{k+1}`` (plus the shocks added at the node) is
rebuilt here with the filter's own arithmetic (``replay.kalman.predict_into``'s, term by term),
so it is the filter's P- to the bit (``tests/test_loose.py``), for a third less memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import kalman
from replay.cluster import second_thread
from replay.error_model import (
    ATT,
    N_NAV,
    NAMES,
    POS0,
    SENSORS,
    VEL,
    noise_unpack_into,
    remove_position_error,
)
from replay.flightlog import NavStream
from replay.jit import njit
from replay.loose import LooseResult, SmootherNodes, distinct_times
from replay.loose_kernel import add_shock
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


@njit(cache=True, no_cpython_wrapper=True)
def _cholesky_solve_into(a, b, x, lo):  # pragma: no cover - compiled
    """``x = a^-1 b`` for a symmetric positive definite ``a`` (n, n), ``b`` (n, m), by the
    Cholesky factor of ``a`` (lower), written into ``lo``'s lower triangle (``a`` is left as it
    is). Returns False where ``a`` is not positive definite (``x`` then undefined)."""
    n, m = b.shape
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= lo[j, k] * lo[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        lo[j, j] = d
        for i in range(j + 1, n):
            acc = a[i, j]
            for k in range(j):
                acc -= lo[i, k] * lo[j, k]
            lo[i, j] = acc / d
    # L y = b, row by row (each row an axpy over the m columns), then L' x = y
    for i in range(n):
        for c in range(m):
            x[i, c] = b[i, c]
        for k in range(i):
            f = lo[i, k]
            for c in range(m):
                x[i, c] -= f * x[k, c]
        inv = 1.0 / lo[i, i]
        for c in range(m):
            x[i, c] *= inv
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            f = lo[k, i]
            for c in range(m):
                x[i, c] -= f * x[k, c]
        inv = 1.0 / lo[i, i]
        for c in range(m):
            x[i, c] *= inv
    return True


@njit(cache=True, no_cpython_wrapper=True)
def _phi_p_into(f, pp, n_dense, a):  # pragma: no cover - compiled
    """``a = Phi P`` for ``f`` packed as ``replay.loose_kernel._pack_transition`` packs Phi
    (its first ``n_dense`` rows, then its diagonal) and ``pp`` (n, n): the dense rows summed
    as ``replay.kalman.predict_into`` sums them, skipping Phi's zeros."""
    n_x = pp.shape[0]
    for i in range(n_dense):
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


@njit(cache=True, no_cpython_wrapper=True)
def _predicted_into(a, pp, f, n_dense, q, pm):  # pragma: no cover - compiled
    """``pm = Phi P Phi' + Q`` from ``a = Phi P`` (``_phi_p_into``), ``pp`` = P, the packed
    ``f`` and ``q`` (n, n): ``replay.kalman.predict_into``'s terms in its order, so that the
    filter's P- comes back to the bit."""
    n_x = pp.shape[0]
    diag = n_dense * n_x
    for i in range(n_dense):
        for j in range(i, n_dense):  # two dense rows
            acc = 0.0
            for m in range(n_x):
                acc += a[i, m] * f[j * n_x + m]
            v = acc + 0.5 * (q[i, j] + q[j, i])
            pm[i, j] = v
            pm[j, i] = v
        for j in range(n_dense, n_x):  # a dense row against a decaying one
            v = a[i, j] * f[diag + j] + 0.5 * (q[i, j] + q[j, i])
            pm[i, j] = v
            pm[j, i] = v
    for i in range(n_dense, n_x):  # both decaying
        for j in range(i, n_x):
            v = f[diag + i] * pp[i, j] * f[diag + j] + 0.5 * (q[i, j] + q[j, i])
            pm[i, j] = v
            pm[j, i] = v


@njit(cache=True, no_cpython_wrapper=True)
def _shocks_at(node, shock_epoch, end):  # pragma: no cover - compiled
    """The shocks added at ``node``, ``lo..hi``, among the first ``end``: the epochs of the
    shocks added do not decrease, and those never added (-1) come after them."""
    hi = end
    while hi > 0 and (shock_epoch[hi - 1] > node or shock_epoch[hi - 1] < 0):
        hi -= 1
    lo = hi
    while lo > 0 and shock_epoch[lo - 1] == node:
        lo -= 1
    return lo, hi


@njit(cache=True, no_cpython_wrapper=True)
def _rebuild_into(node, pp, f, qd_node, n_dense, shocks, end, a, q, pm):  # pragma: no cover
    """The filter's P- at ``node`` into ``pm``, from the previous node's P+ (``pp``, full),
    this node's packed Phi ``f`` and Qd ``qd_node``, and the shocks ``(epoch, age, var)``
    added there among the first ``end``; ``a`` (n, n) and ``q`` (n, n, zero but for Qd's
    entries) are workspaces, ``a`` = Phi P+ on return. Returns the ``end`` for the node
    before (the first shock of this one)."""
    shock_epoch, shock_age, shock_var = shocks
    _phi_p_into(f, pp, n_dense, a)
    noise_unpack_into(qd_node, q)
    _predicted_into(a, pp, f, n_dense, q, pm)
    lo, hi = _shocks_at(node, shock_epoch, end)
    for j in range(lo, hi):  # in the order the filter added them
        add_shock(pm, shock_age[j], shock_var[j, 0], shock_var[j, 1])
    return lo


#: nodes per block of the backward pass (two blocks' gains and P- in flight: 5 MB)
BLOCK = 256


@njit(cache=True, nogil=True)
def _gains(
    p_plus, qd, phi, reset, n_dense, shock_epoch, shock_age, shock_var, lo, hi, end, ct, pm
):  # pragma: no cover - compiled
    """The backward pass's gains over nodes ``hi - 1`` down to ``lo``: per node k (but where
    node k + 1 is a reset), P-_{k+1} rebuilt into ``pm[k - lo]`` and ``C_k'``, solved from
    ``P-_{k+1} C_k' = Phi_{k+1} P+_k`` by Cholesky, into ``ct[k - lo]``. ``end`` is the number
    of shocks added at nodes up to ``hi`` (``_shocks_at``'s start). Returns the highest k whose
    P-_{k+1} is not positive definite (the pass stops there), else -1.

    None of this reads the recursion's results, so one block's gains are computed while the
    recursion (``_recursion``) runs through the block after it.
    """
    n_x = ct.shape[1]
    pp = np.empty((n_x, n_x))
    a = np.empty((n_x, n_x))  # Phi P+
    q = np.zeros((n_x, n_x))  # Qd: noise_unpack_into writes the same entries at every node
    shocks = (shock_epoch, shock_age, shock_var)
    for k in range(hi - 1, lo - 1, -1):
        if reset[k + 1]:
            continue
        kalman.unpack_upper_into(p_plus[k], pp)
        o = k - lo
        pm_k = pm[o]
        end = _rebuild_into(k + 1, pp, phi[k + 1], qd[k + 1], n_dense, shocks, end, a, q, pm_k)
        # P+ has served: its place takes the factor of P-, which the recursion reads as it is
        if not _cholesky_solve_into(pm_k, a, ct[o], pp):
            return k
    return -1


@njit(cache=True, nogil=True)
def _recursion(x_plus, p_plus, reset, lo, hi, ct, pm, s, var, ps):  # pragma: no cover
    """The RTS recursion over nodes ``hi - 1`` down to ``lo`` with ``_gains``'s ``ct`` and
    ``pm`` of the block: ``s_k = C_k (s_{k+1} + x+_{k+1})`` into ``s[k]``, ``Ps_k = P+_k +
    C_k (Ps_{k+1} - P-_{k+1}) C_k'`` carried in ``ps`` (Ps_hi on entry), its diagonal into
    ``var[k]``. At a reset at node k + 1 the pass restarts from the filter's estimate (s_k = 0,
    Ps_k = P+_k)."""
    n_x = ps.shape[0]
    pp = np.empty((n_x, n_x))
    e = np.empty((n_x, n_x))  # Ps - P-
    w = np.empty((n_x, n_x))  # (Ps - P-) C'
    v = np.empty(n_x)
    for k in range(hi - 1, lo - 1, -1):
        kalman.unpack_upper_into(p_plus[k], pp)
        if reset[k + 1]:
            for i in range(n_x):
                for j in range(n_x):
                    ps[i, j] = pp[i, j]
                var[k, i] = ps[i, i]
            continue  # s[k] = 0: the filtered state
        o = k - lo
        ct_k, pm_k = ct[o], pm[o]
        for i in range(n_x):
            for j in range(n_x):
                e[i, j] = ps[i, j] - pm_k[i, j]
        for i in range(n_x):
            v[i] = s[k + 1, i] + x_plus[k + 1, i]
        for j in range(n_x):  # s_k = C v = ct' v
            vj = v[j]
            for i in range(n_x):
                s[k, i] += ct_k[j, i] * vj
        # Ps = P+ + ct' (Ps - P-) ct: first w = (Ps - P-) ct, row by row, then ct' w
        for i in range(n_x):
            for j in range(n_x):
                w[i, j] = 0.0
            for m in range(n_x):
                c = e[i, m]
                for j in range(n_x):
                    w[i, j] += c * ct_k[m, j]
        for i in range(n_x):
            for j in range(n_x):
                ps[i, j] = pp[i, j]
        for m in range(n_x):
            for i in range(n_x):
                c = ct_k[m, i]
                if c != 0.0:
                    for j in range(n_x):
                        ps[i, j] += c * w[m, j]
        for i in range(n_x):  # symmetric, as the exact product is
            for j in range(i + 1, n_x):
                h = 0.5 * (ps[i, j] + ps[j, i])
                ps[i, j] = h
                ps[j, i] = h
            var[k, i] = ps[i, i]


def backward_pass(
    nodes: SmootherNodes, parallel: bool = False
) -> tuple[FloatArray, FloatArray, bool]:
    """The RTS backward pass over the nodes: the smoothed errors s (n, n_x) and their
    variances (n, n_x), and False where a P- was not positive definite (the pass stops there).

    The nodes go in blocks of ``BLOCK`` from the end: ``_gains`` (P- and the gain, which need
    only the filter's nodes) and then ``_recursion``. With ``parallel`` and two CPUs free, the
    next block's gains are computed in a second thread while this one runs the recursion (both
    kernels release the GIL); the arithmetic is the same either way, to the bit.
    """
    x_plus, p_plus, qd, phi, reset, n_dense, shock_epoch, shock_age, shock_var = _node_arrays(nodes)
    n, n_x = x_plus.shape
    s = np.zeros((n, n_x))
    var = np.empty((n, n_x))
    ps = kalman.unpack_upper(p_plus[n - 1], n_x)
    var[n - 1] = np.diag(ps)
    # the blocks from the end; per block the shocks added up to its top node
    bounds = [(max(0, hi - BLOCK), hi) for hi in range(n - 1, 0, -BLOCK)]
    added = int(np.count_nonzero(shock_epoch >= 0))  # added first, in epoch order
    ends = np.searchsorted(shock_epoch[:added], [hi for _, hi in bounds], side="right")
    rows = min(BLOCK, max(n - 1, 1))
    buffers = [(np.empty((rows, n_x, n_x)), np.empty((rows, n_x, n_x))) for _ in range(2)]

    def gains(b: int) -> int:
        lo, hi = bounds[b]
        ct, pm = buffers[b % 2]
        args = (p_plus, qd, phi, reset, n_dense, shock_epoch, shock_age, shock_var)
        return _gains(*args, lo, hi, int(ends[b]), ct, pm)

    with second_thread(parallel and len(bounds) > 1, "smoother_gains") as pool:
        ahead = pool.submit(gains, 0) if pool is not None else None
        for b, (lo, hi) in enumerate(bounds):
            bad = ahead.result() if ahead is not None else gains(b)
            if pool is not None and b + 1 < len(bounds):
                ahead = pool.submit(gains, b + 1)  # into the other buffers
            ct, pm = buffers[b % 2]
            if bad >= 0:  # the recursion reaches no further down than that node
                rest = bad + 1 - lo  # the block's rows from that node's successor on
                _recursion(x_plus, p_plus, reset, bad + 1, hi, ct[rest:], pm[rest:], s, var, ps)
                return s, var, False
            _recursion(x_plus, p_plus, reset, lo, hi, ct, pm, s, var, ps)
    return s, var, True


def _node_arrays(nodes: SmootherNodes) -> tuple:
    """The backward pass's arrays from the nodes: x+, P+, Qd, Phi, the resets, Phi's dense rows
    and the shocks' epoch, age and variances."""
    return (
        nodes.x_plus,
        nodes.p_plus,
        nodes.qd,
        nodes.phi,
        nodes.reset,
        N_NAV,
        nodes.shock_epoch,
        nodes.shock_age,
        np.ascontiguousarray(nodes.shock_var, dtype=float).reshape(-1, 2),
    )


def predicted_covariances(nodes: SmootherNodes) -> FloatArray:
    """The filter's P- at every node as the backward pass rebuilds it, (n, n_x, n_x); the
    first node's is NaN (it follows the initial covariance, which the nodes do not hold)."""
    n, n_x = nodes.x_plus.shape
    out = np.full((n, n_x, n_x), np.nan)
    if n < 2:
        return out
    _predicted_all(*_node_arrays(nodes), out)
    return out


@njit(cache=True)
def _predicted_all(
    x_plus, p_plus, qd, phi, reset, n_dense, shock_epoch, shock_age, shock_var, out
):  # pragma: no cover - compiled
    """``out[k]`` = P-_k for k >= 1, as ``_gains`` rebuilds it."""
    n, n_x = x_plus.shape
    pp = np.empty((n_x, n_x))
    a = np.empty((n_x, n_x))
    q = np.zeros((n_x, n_x))
    shocks = (shock_epoch, shock_age, shock_var)
    end = shock_epoch.shape[0]
    for k in range(n - 2, -1, -1):
        kalman.unpack_upper_into(p_plus[k], pp)
        end = _rebuild_into(
            k + 1, pp, phi[k + 1], qd[k + 1], n_dense, shocks, end, a, q, out[k + 1]
        )


def smooth(result: LooseResult, parallel: bool = False) -> Smoothed:
    """Backward RTS pass over a filter run made with ``store_smoother=True`` (``parallel``:
    :func:`backward_pass`'s, the same result)."""
    nodes = result.diagnostics.smoother
    if nodes is None or nodes.x_plus.shape[0] == 0:
        raise ValueError("the filter run holds no smoother nodes: run it with store_smoother=True")
    if not nodes.structured.all():
        raise ValueError("a transition's sensor rows are not diagonal: the nodes cannot hold it")
    s, var, ok = backward_pass(nodes, parallel)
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
