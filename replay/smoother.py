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

from replay.error_model import (
    ATT,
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
def _rts(x_plus, p_plus, p_minus, phi, reset):  # pragma: no cover - compiled
    """The backward pass: smoothed errors s (n, 22) and their variances (n, 22). At an epoch
    with a reset (not a Kalman update) the pass restarts from the filter's estimate before it."""
    n, n_x = x_plus.shape
    s = np.zeros((n, n_x))
    var = np.empty((n, n_x))
    ps = p_plus[n - 1].copy()
    for i in range(n_x):
        var[n - 1, i] = ps[i, i]
    for k in range(n - 2, -1, -1):
        if reset[k + 1]:
            ps = p_plus[k].copy()
            for i in range(n_x):
                var[k, i] = ps[i, i]
            continue  # s[k] = 0: the filtered state
        # C' = (P-_{k+1})^-1 Phi_{k+1} P+_k (P- symmetric)
        ct = np.linalg.solve(p_minus[k + 1], phi[k + 1] @ p_plus[k])
        c = np.ascontiguousarray(ct.T)
        s[k] = c @ (s[k + 1] + x_plus[k + 1])
        ps = p_plus[k] + c @ (ps - p_minus[k + 1]) @ ct
        ps = 0.5 * (ps + ps.T)
        for i in range(n_x):
            var[k, i] = ps[i, i]
    return s, var


def smooth(result: LooseResult) -> Smoothed:
    """Backward RTS pass over a filter run made with ``store_smoother=True``."""
    nodes = result.diagnostics.smoother
    if nodes is None or nodes.x_plus.shape[0] == 0:
        raise ValueError("the filter run holds no smoother nodes: run it with store_smoother=True")
    s, var = _rts(nodes.x_plus, nodes.p_plus, nodes.p_minus, nodes.phi, nodes.reset)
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
