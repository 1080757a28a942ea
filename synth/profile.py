"""Smooth scalar profiles: piecewise quintic-smoothstep transitions between knots.

A profile holds knots ``(t_i, v_i)``; between two knots it moves from ``v_i`` to ``v_{i+1}`` along
``s(u) = 10u^3 - 15u^4 + 6u^5`` (``u`` the fraction of the piece), so the value and its first two
derivatives are continuous everywhere (the third steps at the knots). Before the first knot and
after the last one it holds. Value, first and second derivative and integral are exact
polynomials: no numerical differentiation anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: peak of ds/du; a transition of size dv over T has peak slope 1.875 dv / T
SMOOTHSTEP_PEAK_SLOPE = 1.875


@dataclass(frozen=True)
class SmoothProfile:
    """Knots of a smooth profile.

    Attributes
    ----------
    t : (m,) float64
        Knot times, s, non-decreasing.
    v : (m,) float64
        Values at the knots.
    """

    t: FloatArray
    v: FloatArray

    def __post_init__(self) -> None:
        if self.t.shape != self.v.shape or self.t.ndim != 1 or self.t.size == 0:
            raise ValueError("profile knots must be two equal, non-empty 1-D arrays")
        if np.any(np.diff(self.t) < 0.0):
            raise ValueError("profile knot times must be non-decreasing")

    def _locate(self, t: ArrayLike) -> tuple[NDArray[np.intp], FloatArray, FloatArray]:
        """Piece index, fraction u in [0, 1] and piece duration for each time."""
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, max(self.t.size - 2, 0))
        if self.t.size == 1:
            return i, np.zeros_like(t), np.ones_like(t)
        span = self.t[i + 1] - self.t[i]
        safe = np.where(span > 0.0, span, 1.0)
        u = np.clip((t - self.t[i]) / safe, 0.0, 1.0)
        return i, np.where(span > 0.0, u, 1.0), safe

    def value(self, t: ArrayLike) -> FloatArray:
        """Profile value at times ``t``."""
        i, u, _ = self._locate(t)
        if self.t.size == 1:
            return np.full(np.shape(t), self.v[0])
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
        return self.v[i] + (self.v[i + 1] - self.v[i]) * s

    def derivative(self, t: ArrayLike) -> FloatArray:
        """First time derivative at ``t`` (zero outside the knot span)."""
        if self.t.size == 1:
            return np.zeros(np.shape(t))
        i, u, span = self._locate(t)
        ds = 30.0 * u**2 * (1.0 - u) ** 2
        return (self.v[i + 1] - self.v[i]) * ds / span

    def second_derivative(self, t: ArrayLike) -> FloatArray:
        """Second time derivative at ``t``: continuous, zero at the knots and outside them."""
        if self.t.size == 1:
            return np.zeros(np.shape(t))
        i, u, span = self._locate(t)
        dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
        return (self.v[i + 1] - self.v[i]) * dds / span**2

    def integral(self, t: ArrayLike) -> FloatArray:
        """``integral from t_0 to t of value``, exact (holding before ``t_0`` and after ``t_m``)."""
        t = np.asarray(t, dtype=float)
        if self.t.size == 1:
            return self.v[0] * (t - self.t[0])
        span = np.diff(self.t)
        # integral of s over a whole piece is 1/2
        piece = span * (self.v[:-1] + 0.5 * np.diff(self.v))
        cumulative = np.concatenate([[0.0], np.cumsum(piece)])
        i, u, safe = self._locate(t)
        big_s = u**4 * (2.5 - 3.0 * u + u**2)  # integral of s from 0 to u
        inside = self.v[i] * u * safe + (self.v[i + 1] - self.v[i]) * safe * big_s
        inside = np.where(span[i] > 0.0, inside, 0.0)
        before = np.minimum(t - self.t[0], 0.0) * self.v[0]
        after = np.maximum(t - self.t[-1], 0.0) * self.v[-1]
        return cumulative[i] + inside + before + after


class ProfileBuilder:
    """Accumulates knots for one channel; transitions are appended in time order."""

    def __init__(self, t0: float, v0: float) -> None:
        self.times = [t0]
        self.values = [v0]

    @property
    def last(self) -> float:
        """The value the channel holds now."""
        return self.values[-1]

    def move(self, t_start: float, t_end: float, value: float) -> None:
        """Hold until ``t_start``, then move smoothly to ``value`` by ``t_end``."""
        if t_start < self.times[-1] or t_end < t_start:
            raise ValueError("transitions must be appended in time order")
        if t_start > self.times[-1]:
            self.times.append(t_start)
            self.values.append(self.values[-1])
        self.times.append(t_end)
        self.values.append(value)

    def build(self) -> SmoothProfile:
        """The finished profile."""
        return SmoothProfile(np.array(self.times), np.array(self.values))
