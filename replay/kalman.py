"""The Kalman filter core: it knows nothing of navigation.

The compiled functions (``predict_into``, ``gated_update``) are what the filter loops call; the
Python functions ``predict`` and ``update`` wrap them for tests and for any other use.

Measurement rows are sparse: row i of H is ``nnz[i]`` index/value pairs ``(idx[i, j],
val[i, j])``, so that a measurement that sees three of 22 states costs O(n^2), not O(n^3).

- Gate: the normalised innovation squared ``y' (H P H' + R_gate)^-1 y`` of the whole vector
  against a chi-square quantile, with the gate's own R (the sensor's per-sample noise: it keeps
  its meaning when the update's R is inflated for coloured noise).
- Update: sequential scalar updates (R diagonal), each in the product form of Joseph's update,
  ``P = (I - k h') P (I - k h')' + r k k'``. The product form is kept because it stays symmetric
  and positive semi-definite under rounding whatever the gain (the short form ``(I - k h') P``
  does not), and with a sparse h it costs O(n^2) like the short form. A UD or square-root
  filter would guard better still against ill-conditioning, but the 22-state filter in float64
  with an epoch every 0.1 s is far from that limit; ``check_covariance`` watches for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.jit import njit

FloatArray = NDArray[np.float64]
MAX_ROWS = 3  #: rows of one measurement vector
MAX_NNZ = 6  #: non-zeros of one measurement row
WORK = MAX_ROWS * (MAX_ROWS + 1)  #: the smallest workspace ``gated_update`` takes

#: check_covariance's verdicts
COV_OK, COV_NOT_FINITE, COV_NOT_POSITIVE = 0, 1, 2


@njit(cache=True)
def predict_into(p, phi, qd, n_dense, out, m):  # pragma: no cover - compiled
    """``out = Phi P Phi' + Qd``, symmetrised (P, Phi, Qd, out: (n, n)); ``m`` (>= n_dense, n)
    is workspace (the filter predicts at every epoch, and allocates nothing there).

    Rows ``n_dense`` and after of Phi must be diagonal (states that only decay, as Gauss-Markov
    states do): only the first ``n_dense`` rows are multiplied out in full. ``n_dense = n``
    makes no assumption. ``Phi P Phi'`` is symmetric, so only its upper triangle is computed.
    """
    n = p.shape[0]
    for i in range(n_dense):  # m: the dense rows of Phi P, row by row along the rows of P
        for j in range(n):
            m[i, j] = 0.0
    for i in range(n_dense):
        for k in range(n):
            f = phi[i, k]
            if f != 0.0:
                for j in range(n):
                    m[i, j] += f * p[k, j]
    for i in range(n):
        for j in range(i, n):
            if j < n_dense:  # i <= j < n_dense: (Phi P)_i . Phi_j
                acc = 0.0
                for k in range(n):
                    acc += m[i, k] * phi[j, k]
            elif i < n_dense:  # a dense row against a decaying one
                acc = m[i, j] * phi[j, j]
            else:  # both decaying
                acc = phi[i, i] * p[i, j] * phi[j, j]
            a = acc + 0.5 * (qd[i, j] + qd[j, i])
            out[i, j] = a
            out[j, i] = a


@njit(cache=True, no_cpython_wrapper=True)
def discretize_into(f, dt, phi):  # pragma: no cover - compiled
    """``phi = I + F dt + (F dt)^2 / 2``, the transition over ``dt`` s of ``dx/dt = F x`` to
    second order (F, phi: (n, n)); the zeros of F are skipped (an error model's F is sparse)."""
    n = f.shape[0]
    half = 0.5 * dt * dt
    for i in range(n):
        for j in range(n):
            phi[i, j] = f[i, j] * dt
        phi[i, i] += 1.0
    for i in range(n):
        for k in range(n):
            a = f[i, k]
            if a != 0.0:
                a *= half
                for j in range(n):
                    phi[i, j] += a * f[k, j]


@njit(cache=True)
def pack_upper_into(p, out):  # pragma: no cover - compiled
    """The upper triangle of the symmetric ``p`` (n, n), row by row, into ``out``
    (n (n + 1) / 2,): half the memory of a stored covariance."""
    n = p.shape[0]
    o = 0
    for i in range(n):
        for j in range(i, n):
            out[o] = p[i, j]
            o += 1


@njit(cache=True, no_cpython_wrapper=True)
def unpack_upper_into(packed, p):  # pragma: no cover - compiled
    """``pack_upper_into``'s inverse: the symmetric (n, n) ``p`` from its packed triangle."""
    n = p.shape[0]
    o = 0
    for i in range(n):
        for j in range(i, n):
            p[i, j] = packed[o]
            p[j, i] = packed[o]
            o += 1


def unpack_upper(packed: FloatArray, n: int) -> FloatArray:
    """Packed triangles (..., n (n + 1) / 2) as full symmetric matrices (..., n, n)."""
    packed = np.asarray(packed, dtype=float)
    iu = np.triu_indices(n)
    out = np.empty((*packed.shape[:-1], n, n))
    out[..., iu[0], iu[1]] = packed
    out[..., iu[1], iu[0]] = packed
    return out


@njit(cache=True)
def diagonal_below(phi, n_dense):  # pragma: no cover - compiled
    """True when rows ``n_dense`` and after of ``phi`` are diagonal (``predict_into``'s need)."""
    n = phi.shape[0]
    for i in range(n_dense, n):
        for j in range(n):
            if j != i and phi[i, j] != 0.0:
                return False
    return True


@njit(cache=True, no_cpython_wrapper=True)
def _row_dot(idx, val, nnz, v):  # pragma: no cover - compiled
    """``h . v`` for one sparse row."""
    acc = 0.0
    for j in range(nnz):
        acc += val[j] * v[idx[j]]
    return acc


@njit(cache=True, no_cpython_wrapper=True)
def scalar_update(x, p, idx, val, nnz, z, r, u):  # pragma: no cover - compiled
    """One scalar measurement ``z = h' x + v``, ``v ~ N(0, r)``, in place (Joseph product form).

    ``u`` (2 n,) is workspace. Returns the innovation ``z - h' x`` and its variance ``h' P h + r``.
    """
    n = x.shape[0]
    for i in range(n):  # u = P h
        acc = 0.0
        for j in range(nnz):
            acc += p[i, idx[j]] * val[j]
        u[i] = acc
    hu = _row_dot(idx, val, nnz, u)
    s = hu + r
    inv_s = 1.0 / s
    y = z - _row_dot(idx, val, nnz, x)
    for i in range(n):  # x = x + k y, k = P h / s
        x[i] += u[i] * inv_s * y
    # (I - k h') P (I - k h')' + r k k' = P - k u' - u k' + (h'u + r) k k', u = P h. Each
    # element is computed as P_ij - (k_i u_j + u_i k_j) + (k_i k_j) s: swapping i and j swaps
    # only the operands of a product or of a sum, so P stays exactly symmetric with every row
    # computed whole (contiguous, vectorised: twice as fast as half of it and its mirror);
    # k is formed once, in u's workspace after u
    for i in range(n):
        u[n + i] = u[i] * inv_s
    for i in range(n):
        k_i, u_i = u[n + i], u[i]
        for j in range(n):
            k_j = u[n + j]
            p[i, j] = p[i, j] - (k_i * u[j] + u_i * k_j) + (k_i * k_j) * s
    return y, s


@njit(cache=True)
def gated_update(x, p, idx, val, nnz, m, z, r, r_gate, gate, y_out, s_out, u):  # pragma: no cover
    """A measurement vector of ``m`` rows: the chi-square gate, then sequential scalar updates.

    Parameters
    ----------
    x, p : (n,), (n, n)
        State and covariance, updated in place when the gate accepts.
    idx, val, nnz : (MAX_ROWS, MAX_NNZ) int64, (MAX_ROWS, MAX_NNZ) float64, (MAX_ROWS,) int64
        The sparse rows of H.
    z, r, r_gate : (MAX_ROWS,)
        Measurements, the update's noise variances and the gate's.
    gate : float
        Chi-square quantile for ``m`` degrees of freedom (``inf``: no gate).
    y_out, s_out : (MAX_ROWS,)
        Out: the innovation ``z - H x`` before the update and the diagonal of ``H P H' + R``.
    u : (max(2 n, WORK),)
        Workspace.

    Returns
    -------
    nis : float
        ``y' (H P H' + R_gate)^-1 y``.
    accepted : bool
    """
    if m == 1:  # a scalar: no matrices
        y0 = z[0] - _row_dot(idx[0], val[0], nnz[0], x)
        hph = 0.0
        for ja in range(nnz[0]):
            for jb in range(nnz[0]):
                hph += val[0, ja] * p[idx[0, ja], idx[0, jb]] * val[0, jb]
        y_out[0], s_out[0] = y0, hph + r[0]
        nis = y0 * y0 / (hph + r_gate[0])
        if nis > gate:
            return nis, False
        scalar_update(x, p, idx[0], val[0], nnz[0], z[0], r[0], u)
        return nis, True
    for i in range(m):
        y_out[i] = z[i] - _row_dot(idx[i], val[i], nnz[i], x)
    # S_gate = H P H' + R_gate (lower triangle) and its Cholesky factor L, in place in u: S
    # row-major in u[:m*m], then NIS = |L^-1 y|^2 by forward substitution (w in u[m*m:])
    for a in range(m):
        for b in range(a + 1):
            acc = 0.0
            for ja in range(nnz[a]):
                for jb in range(nnz[b]):
                    acc += val[a, ja] * p[idx[a, ja], idx[b, jb]] * val[b, jb]
            u[a * m + b] = acc
        s_out[a] = u[a * m + a] + r[a]
        u[a * m + a] += r_gate[a]
    nis = 0.0
    for a in range(m):
        for b in range(a + 1):
            acc = u[a * m + b]
            for k in range(b):
                acc -= u[a * m + k] * u[b * m + k]
            if a == b:
                if not acc > 0.0:  # not positive definite: nothing to trust, reject
                    return np.inf, False
                u[a * m + a] = np.sqrt(acc)
            else:
                u[a * m + b] = acc / u[b * m + b]
        w = y_out[a]
        for k in range(a):
            w -= u[a * m + k] * u[m * m + k]
        w /= u[a * m + a]
        u[m * m + a] = w
        nis += w * w
    if nis > gate:
        return nis, False
    for i in range(m):
        scalar_update(x, p, idx[i], val[i], nnz[i], z[i], r[i], u)
    return nis, True


@njit(cache=True)
def check_covariance(p):  # pragma: no cover - compiled
    """(verdict, state): ``COV_OK``, or the first state whose variance is not positive
    (``COV_NOT_POSITIVE``) or whose row holds a value that is not finite (``COV_NOT_FINITE``).

    The fast path is one sum over P (a NaN or infinity anywhere makes it non-finite) and a
    look at the diagonal; the rows are searched only when that fails.
    """
    n = p.shape[0]
    total = 0.0
    for i in range(n):
        for j in range(n):
            total += p[i, j]
    finite = np.isfinite(total)
    for i in range(n):
        d = p[i, i]
        if not np.isfinite(d):
            return COV_NOT_FINITE, i
        if d <= 0.0:
            return COV_NOT_POSITIVE, i
    if not finite:
        for i in range(n):
            for j in range(n):
                if not np.isfinite(p[i, j]):
                    return COV_NOT_FINITE, i
    return COV_OK, -1


def predict(
    x: FloatArray, p: FloatArray, phi: FloatArray, qd: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``x = Phi x``, ``P = Phi P Phi' + Qd`` (symmetrised); (n,), (n, n)."""
    out = np.empty_like(p, dtype=float)
    predict_into(
        np.ascontiguousarray(p, float),
        np.ascontiguousarray(phi, float),
        np.ascontiguousarray(qd, float),
        p.shape[0],
        out,
        np.empty_like(out),
    )
    return phi @ x, out


@dataclass(frozen=True)
class UpdateResult:
    """What one measurement did.

    Attributes
    ----------
    innovation : (m,) float64
        ``z - H x`` before the update.
    s_diag : (m,) float64
        Diagonal of ``H P H' + R`` (with the filter's R).
    nis : float
        ``y' S^-1 y`` with the gating R (the sensor's own per-sample noise).
    accepted : bool
        False when the gate rejected the measurement (state and covariance unchanged).
    """

    innovation: FloatArray
    s_diag: FloatArray
    nis: float
    accepted: bool


def sparse_rows(h: FloatArray) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int64]]:
    """A dense H (m, n) as ``gated_update``'s (idx, val, nnz) rows, at least
    (MAX_ROWS, MAX_NNZ) wide."""
    m = h.shape[0]
    width = max(MAX_NNZ, int(np.count_nonzero(h, axis=1).max(initial=0)))
    idx = np.zeros((max(m, MAX_ROWS), width), np.int64)
    val = np.zeros((max(m, MAX_ROWS), width))
    nnz = np.zeros(max(m, MAX_ROWS), np.int64)
    for i in range(m):
        cols = np.nonzero(h[i])[0]
        idx[i, : cols.size], val[i, : cols.size], nnz[i] = cols, h[i, cols], cols.size
    return idx, val, nnz


def update(
    x: FloatArray,
    p: FloatArray,
    h: FloatArray,
    z: FloatArray,
    r_diag: FloatArray,
    gate: float | None = None,
    r_gate_diag: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, UpdateResult]:
    """Measurement update with diagonal R: gate, then sequential scalar Joseph-form updates.

    Parameters
    ----------
    x, p : (n,), (n, n)
    h : (m, n)
        Measurement matrix.
    z : (m,)
        Measurement (for an error-state filter: the observed INS-minus-sensor difference).
    r_diag : (m,)
        Measurement noise variances the update uses (possibly inflated for coloured noise).
    gate : float, optional
        Reject when the NIS exceeds this (chi-square quantile for m degrees of freedom).
    r_gate_diag : (m,), optional
        Noise variances for the gate (default ``r_diag``).

    Returns
    -------
    x, p : the updated copies (the inputs themselves when the gate rejects); and an
    :class:`UpdateResult`.
    """
    m = h.shape[0]
    idx, val, nnz = sparse_rows(np.asarray(h, float))
    pad = np.zeros(idx.shape[0])
    zz, rr, rg = pad.copy(), pad.copy(), pad.copy()
    zz[:m], rr[:m] = z, r_diag
    rg[:m] = r_diag if r_gate_diag is None else r_gate_diag
    x1, p1 = np.array(x, float), np.array(p, float)
    y, s = pad.copy(), pad.copy()
    g = np.inf if gate is None else gate
    work = np.empty(max(2 * x1.size, WORK))
    nis, ok = gated_update(x1, p1, idx, val, nnz, m, zz, rr, rg, g, y, s, work)
    result = UpdateResult(y[:m].copy(), s[:m].copy(), float(nis), bool(ok))
    return (x1, p1, result) if ok else (x, p, result)
