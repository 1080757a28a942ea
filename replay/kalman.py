"""A Kalman filter core that knows nothing of navigation.

``predict`` propagates state and covariance; ``update`` applies a vector measurement with a
diagonal R as sequential scalar updates in Joseph form (O(n^2) each), after a chi-square gate on
the whole measurement. Every update returns its innovation, innovation covariance and normalised
innovation squared (NIS) for diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def predict(
    x: FloatArray, p: FloatArray, phi: FloatArray, qd: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``x = Phi x``, ``P = Phi P Phi' + Qd`` (symmetrised)."""
    x = phi @ x  # x = Phi x
    p = phi @ p @ phi.T + qd  # P = Phi P Phi' + G Q G'
    return x, 0.5 * (p + p.T)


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
        Noise variances for the gate (default ``r_diag``): gating on the sensor's own noise keeps
        it meaningful when R is inflated.
    """
    if h.shape[0] == 1:
        return _update_one(
            x,
            p,
            h[0],
            float(z[0]),
            float(r_diag[0]),
            gate,
            None if r_gate_diag is None else float(r_gate_diag[0]),
        )
    y = z - h @ x
    hp = h @ p
    s_full = hp @ h.T
    r_g = r_diag if r_gate_diag is None else r_gate_diag
    s_gate = s_full + np.diag(r_g)
    nis = float(y @ np.linalg.solve(s_gate, y))
    s_diag = np.diag(s_full) + r_diag
    if gate is not None and nis > gate:
        return x, p, UpdateResult(y, s_diag, nis, False)
    x, p = x.copy(), p.copy()
    for i in range(h.shape[0]):
        hi = h[i]
        u = p @ hi  # P h
        s = float(hi @ u) + r_diag[i]  # h' P h + r
        k = u / s  # K = P h / s
        x = x + k * (z[i] - hi @ x)
        # Joseph form, O(n^2): P = (I - K h') P (I - K h')' + r K K'
        p = p - np.outer(u, k) - np.outer(k, u) + s * np.outer(k, k)
        p = 0.5 * (p + p.T)
    return x, p, UpdateResult(y, s_diag, nis, True)


def _update_one(
    x: FloatArray,
    p: FloatArray,
    h: FloatArray,
    z: float,
    r: float,
    gate: float | None,
    r_gate: float | None,
) -> tuple[FloatArray, FloatArray, UpdateResult]:
    """A scalar measurement: the same update without matrix solves."""
    u = p @ h  # P h
    hu = float(h @ u)
    y = z - float(h @ x)
    s = hu + r
    nis = y * y / (hu + (r if r_gate is None else r_gate))
    result = UpdateResult(np.array([y]), np.array([s]), nis, gate is None or nis <= gate)
    if not result.accepted:
        return x, p, result
    k = u / s  # K = P h / s
    # Joseph form, O(n^2): P = (I - K h') P (I - K h')' + r K K'
    p = p - np.outer(u, k) - np.outer(k, u) + s * np.outer(k, k)
    return x + k * y, 0.5 * (p + p.T), result
