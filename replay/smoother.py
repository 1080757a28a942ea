"""Rauch-Tung-Striebel smoothing of the closed-loop error-state filter.

After each update the filter feeds its error estimate ``x+_k`` back into the nominal trajectory
and resets the error to zero, so every epoch's filtered error about the post-update nominal is
zero and its predicted error about the next pre-update nominal is zero too. Writing ``s_k`` for
the smoothed error about the post-update nominal at epoch k, the RTS recursion becomes::

    C_k   = P+_k Phi_{k+1}' (P-_{k+1})^-1
    s_k   = C_k (s_{k+1} + x+_{k+1})                  (s_N = 0)
    Ps_k  = P+_k + C_k (Ps_{k+1} - P-_{k+1}) C_k'

and the smoothed state is the filtered (post-update) state corrected by ``s_k``. The nodes are
the filter's epochs (``run_loose(..., store_smoother=True)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import earth
from replay.error_model import ACC_BIAS, ACC_DRIFT, ATT, GYRO_BIAS, GYRO_DRIFT, VEL
from replay.flightlog import NavStream
from replay.loose import LooseResult
from replay.rotation import quat_from_rotvec, quat_multiply, quat_normalize

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Smoothed:
    """The smoothed solution at the filter's epochs."""

    nav: NavStream
    sigma: FloatArray  # (n, 22) smoothed 1-sigma of every state
    sensor_errors: FloatArray  # (n, 13) b_a, d_a, b_g, d_g, baro error, smoothed


def smooth(result: LooseResult) -> Smoothed:
    """Backward RTS pass over a filter run made with ``store_smoother=True``."""
    d = result.diagnostics
    n = len(d.p_plus)
    if n == 0 or len(d.p_minus) != n:
        raise ValueError("the filter run holds no smoother nodes: run it with store_smoother=True")
    nav = result.solution.nav
    if nav.t.size != n:
        raise ValueError("the solution and the smoother nodes differ in length")
    s = np.zeros((n, 22))
    ps = np.empty((n, 22, 22))
    ps[-1] = d.p_plus[-1]
    for k in range(n - 2, -1, -1):
        # C_k = P+_k Phi' (P-_{k+1})^-1
        c = np.linalg.solve(d.p_minus[k + 1].T, (d.p_plus[k] @ d.phi[k + 1].T).T).T
        s[k] = c @ (s[k + 1] + d.x_plus[k + 1])
        ps[k] = d.p_plus[k] + c @ (ps[k + 1] - d.p_minus[k + 1]) @ c.T
    r_m, r_n = earth.radii(nav.lat)
    lat = nav.lat - s[:, 0] / (r_m + nav.height_m)
    lon = nav.lon - s[:, 1] / ((r_n + nav.height_m) * np.cos(nav.lat))
    height = nav.height_m + s[:, 2]
    velocity = nav.velocity_n - s[:, VEL]
    quat = quat_normalize(quat_multiply(quat_from_rotvec(s[:, ATT]), nav.quat_nb))
    sensors = np.array(d.sensor_errors) + np.column_stack(
        [s[:, ACC_BIAS], s[:, ACC_DRIFT], s[:, GYRO_BIAS], s[:, GYRO_DRIFT], s[:, 21]]
    )
    sigma = np.sqrt(np.maximum(np.diagonal(ps, axis1=1, axis2=2), 0.0))
    return Smoothed(
        NavStream(
            t=nav.t,
            lat=lat,
            lon=lon,
            height_m=height,
            velocity_n=velocity,
            quat_nb=quat,
            height_datum=nav.height_datum,
        ),
        sigma,
        sensors,
    )
