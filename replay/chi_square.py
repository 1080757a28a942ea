"""Chi-square distribution function and quantiles for the few degrees of freedom a filter's gates
need (1 to a few dozen), in plain ``math``.

``scipy.stats`` takes about 1.1 s to import on the machines this runs on, for three gate
constants a run; the regularised lower incomplete gamma function below (its power series,
and its continued fraction where the series converges slowly, as in Numerical Recipes
section 6.2) gives the same figures to 1e-12 (``tests/test_chi_square.py`` holds scipy as the
oracle).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

_EPS = 1e-15
_MAX_TERMS = 1000


def _gamma_series(a: float, x: float) -> float:
    """P(a, x) by its power series (x < a + 1)."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _gamma_fraction(a: float, x: float) -> float:
    """Q(a, x) = 1 - P(a, x) by its continued fraction, modified Lentz (x >= a + 1)."""
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return math.exp(-x + a * math.log(x) - math.lgamma(a)) * h


def _p_q(x: float, dof: int) -> tuple[float, float]:
    """(P, Q) = (P(chi2_dof <= x), P(chi2_dof > x)), each to full relative precision."""
    a, h = 0.5 * dof, 0.5 * x
    if h < a + 1.0:
        lower = _gamma_series(a, h)
        return lower, 1.0 - lower
    upper = _gamma_fraction(a, h)
    return 1.0 - upper, upper


def cdf(x: float, dof: int) -> float:
    """P(chi2_dof <= x).

    Parameters
    ----------
    x : float
        The value, >= 0.
    dof : int
        Degrees of freedom, >= 1.
    """
    if dof < 1:
        raise ValueError("dof must be at least 1")
    return 0.0 if x <= 0.0 else _p_q(x, dof)[0]


def _density(x: float, dof: int) -> float:
    a = 0.5 * dof
    return 0.5 * math.exp((a - 1.0) * math.log(0.5 * x) - 0.5 * x - math.lgamma(a))


def _quantile(p: float, dof: int) -> float:
    if not 0.0 <= p <= 1.0:
        raise ValueError("probability must be in [0, 1]")
    if p == 0.0:
        return 0.0
    if p == 1.0:
        return math.inf
    if dof < 1:
        raise ValueError("dof must be at least 1")
    # Newton on P - p (or on p's complement against Q in the upper tail, where 1 - P
    # would lose the digits), kept inside a bracket that bisection narrows
    upper = p > 0.5
    target = 1.0 - p if upper else p
    lo, hi = 0.0, max(1.0, float(dof))
    while (_p_q(hi, dof)[1] > target) if upper else (_p_q(hi, dof)[0] < target):
        lo, hi = hi, 2.0 * hi
    x = 0.5 * (lo + hi)
    for _ in range(200):
        pv, qv = _p_q(x, dof)
        f = (target - qv) if upper else (pv - target)  # increasing in x either way
        if f < 0.0:
            lo = x
        else:
            hi = x
        step = f / _density(x, dof)
        nxt = x - step
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - x) <= 4.0 * math.ulp(x) or hi - lo <= 4.0 * math.ulp(hi):
            return nxt
        x = nxt
    return x


def quantile(p: float, dof: ArrayLike) -> float | NDArray[np.float64]:
    """The ``p`` quantile of chi-square with ``dof`` degrees of freedom (``chi2.ppf(p, dof)``).

    Parameters
    ----------
    p : float
        Probability in [0, 1].
    dof : int or array of int
        Degrees of freedom (>= 1); an array gives an array of the same shape.
    """
    arr = np.asarray(dof)
    if arr.ndim == 0:
        return _quantile(float(p), int(arr))
    cache: dict[int, float] = {}
    flat = [cache.setdefault(int(k), _quantile(float(p), int(k))) for k in arr.ravel()]
    return np.asarray(flat, dtype=np.float64).reshape(arr.shape)
