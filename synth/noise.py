"""Random processes of the sensor models: first-order Gauss-Markov and white noise.

Gauss-Markov (paper eq. 2), ``dx/dt = -x/tau + sqrt(2/tau) sigma w``, discretised exactly for any
step: ``x[k+1] = phi x[k] + sigma sqrt(1 - phi^2) n[k]`` with ``phi = exp(-dt/tau)``, started from
its stationary distribution ``x[0] ~ N(0, sigma^2)``. The recursion runs in C through
``scipy.signal.lfilter``; steps may be irregular.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from replay.specs import GaussMarkovSpec

FloatArray = NDArray[np.float64]


def gauss_markov(
    rng: np.random.Generator, t: FloatArray, spec: GaussMarkovSpec, axes: int = 1
) -> FloatArray:
    """Sample a stationary Gauss-Markov process at times ``t``.

    Parameters
    ----------
    rng : numpy.random.Generator
    t : (n,) float64
        Sample times, s, increasing.
    spec : GaussMarkovSpec
        ``sigma`` (process units) and ``tau_s`` (s).
    axes : int
        Independent components.

    Returns
    -------
    (n, axes) float64
    """
    t = np.asarray(t, dtype=float)
    n = t.size
    drive = rng.standard_normal((n, axes))
    if n == 0 or spec.sigma == 0.0:
        return np.zeros((n, axes))
    dt = np.diff(t)
    if np.allclose(dt, dt[0] if dt.size else 0.0, rtol=1e-9, atol=0.0):
        phi = np.exp(-(dt[0] if dt.size else 0.0) / spec.tau_s)
        drive[1:] *= spec.sigma * np.sqrt(1.0 - phi**2)
        drive[0] *= spec.sigma
        return lfilter([1.0], [1.0, -phi], drive, axis=0)
    phis = np.exp(-dt / spec.tau_s)
    out = np.empty((n, axes))
    out[0] = spec.sigma * drive[0]
    q = spec.sigma * np.sqrt(1.0 - phis**2)
    for k in range(1, n):  # irregular steps: rare, and n is a sensor stream, not the IMU grid
        out[k] = phis[k - 1] * out[k - 1] + q[k - 1] * drive[k]
    return out


def white(rng: np.random.Generator, n: int, sigma: float, axes: int = 1) -> FloatArray:
    """Independent N(0, sigma^2) samples, shape ``(n, axes)``."""
    return sigma * rng.standard_normal((n, axes))


def constant(
    rng: np.random.Generator, sigma: float, mode: str = "random", axes: int = 3
) -> FloatArray:
    """A per-run constant per axis: drawn from ``N(0, sigma^2)`` (``"random"``) or ``+sigma``."""
    draw = rng.standard_normal(axes)
    return sigma * draw if mode == "random" else np.full(axes, sigma)
