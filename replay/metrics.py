"""Accuracy against a reference: error time series and the statistics of the paper's Table 1.

For one run: per-sample errors of horizontal position (m), height (m), velocity (m/s, norm of the
NED difference) and attitude (deg, angle of the rotation between the two attitudes), on the
solution's times, with the reference interpolated onto them. Over runs:

- ``ensemble_rms``: sqrt of the mean squared error over all runs and times;
- ``median_rms``: the median of the per-run RMS, with its 5-95 % range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.error_model import position_error_n
from replay.flightlog import NavStream
from replay.timebase import interp_columns, interp_quaternions

FloatArray = NDArray[np.float64]
QUANTITIES = ("horizontal_m", "height_m", "velocity_mps", "attitude_deg")


@dataclass(frozen=True)
class Errors:
    """Per-sample errors of a solution against a reference (NaN where the reference is absent)."""

    t: FloatArray
    horizontal_m: FloatArray
    height_m: FloatArray  # signed, solution minus reference (up positive)
    velocity_mps: FloatArray
    attitude_deg: FloatArray

    def rms(self, mask: NDArray[np.bool_] | None = None) -> dict[str, float]:
        """RMS of each quantity over the samples (where finite, and in ``mask``)."""
        out = {}
        for q in QUANTITIES:
            x = getattr(self, q)
            x = x if mask is None else x[mask]
            out[q] = float(np.sqrt(np.nanmean(x**2))) if np.isfinite(x).any() else float("nan")
        return out


def errors(solution: NavStream, reference: NavStream, max_gap_s: float = 1.0) -> Errors:
    """Errors of ``solution`` against ``reference`` (same height datum) on the solution's times."""
    return scalar_errors(state_errors(solution, reference, max_gap_s))


def scalar_errors(e: StateErrors) -> Errors:
    """The per-axis errors summed up: horizontal distance, height (up), speed of the velocity
    difference, and the attitude error's rotation angle (deg)."""
    return Errors(
        t=e.t,
        horizontal_m=np.hypot(e.position_n[:, 0], e.position_n[:, 1]),
        height_m=-e.position_n[:, 2],
        velocity_mps=np.linalg.norm(e.velocity_n, axis=1),
        attitude_deg=np.degrees(np.linalg.norm(e.misalignment_n, axis=1)),
    )


@dataclass(frozen=True)
class StateErrors:
    """Errors per axis of a solution against a reference, in the filter's error-state terms.

    Attributes
    ----------
    t : (n,) float64
    position_n : (n, 3) float64
        Solution minus reference, NED, m.
    velocity_n : (n, 3) float64
        Solution minus reference, NED, m/s.
    misalignment_n : (n, 3) float64
        Rotation vector phi about the NED axes with ``q_ref = exp(phi) q_solution``: the
        error state's attitude sign (``replay.error_model.ATT``), rad.
    """

    t: FloatArray
    position_n: FloatArray
    velocity_n: FloatArray
    misalignment_n: FloatArray


def state_errors(solution: NavStream, reference: NavStream, max_gap_s: float = 1.0) -> StateErrors:
    """Per-axis errors of ``solution`` against ``reference`` on the solution's times."""
    from replay.rotation import quat_conjugate, quat_multiply, rotvec_from_quat

    if solution.height_datum != reference.height_datum:
        raise ValueError(
            f"height datums differ: {solution.height_datum} vs {reference.height_datum}"
        )
    t = solution.t
    geo = interp_columns(
        t,
        reference.t,
        np.column_stack([reference.lat, reference.lon, reference.height_m]),
        max_gap_s,
    )
    position = position_error_n(
        solution.lat, solution.lon, solution.height_m, geo[:, 0], geo[:, 1], geo[:, 2]
    )
    velocity = solution.velocity_n - interp_columns(t, reference.t, reference.velocity_n, max_gap_s)
    q_ref = interp_quaternions(t, reference.t, reference.quat_nb, max_gap_s)
    phi = rotvec_from_quat(quat_multiply(q_ref, quat_conjugate(solution.quat_nb)))
    return StateErrors(t, position, velocity, phi)


@dataclass(frozen=True)
class Consistency:
    """How errors compare with the filter's own sigmas.

    Attributes
    ----------
    nees : float
        Mean of sum_k (e_k / sigma_k)^2 over the samples (the diagonal NEES; about the number of
        channels when consistent).
    within_3sigma : (k,) float64
        Per channel, the fraction of samples with ``|e| < 3 sigma`` (0.9973 for Gaussian errors).
    """

    nees: float
    within_3sigma: FloatArray


def consistency(err: FloatArray, sigma: FloatArray) -> Consistency:
    """NEES and 3-sigma fractions of errors (n, k) against 1-sigma (n, k), over finite rows."""
    err, sigma = np.atleast_2d(err), np.atleast_2d(sigma)
    ok = np.all(np.isfinite(err) & np.isfinite(sigma) & (sigma > 0), axis=1)
    e, s = err[ok], sigma[ok]
    if not ok.any():
        return Consistency(float("nan"), np.full(err.shape[1], np.nan))
    return Consistency(
        float(np.mean(np.sum((e / s) ** 2, axis=1))), np.mean(np.abs(e) < 3.0 * s, axis=0)
    )


def euler_angle_errors(quat_est: FloatArray, quat_ref: FloatArray) -> FloatArray:
    """Roll, pitch and yaw errors (estimate minus reference, rad, yaw wrapped to +-pi), (n, 3).

    The filter carries a misalignment vector; reports in Euler angles are derived here.
    """
    from replay.rotation import euler_from_quat

    est = np.column_stack(euler_from_quat(quat_est))
    ref = np.column_stack(euler_from_quat(quat_ref))
    return np.angle(np.exp(1j * (est - ref)))


@dataclass(frozen=True)
class Summary:
    """Statistics of one quantity over runs."""

    ensemble_rms: float
    median_rms: float
    p05_rms: float
    p95_rms: float
    runs: int


def summarise(per_run_sq_sums: Sequence[float], per_run_counts: Sequence[int]) -> Summary:
    """Ensemble RMS and the per-run RMS distribution from each run's sum of squares and count."""
    s = np.asarray(per_run_sq_sums, dtype=float)
    n = np.asarray(per_run_counts, dtype=float)
    per_run = np.sqrt(s / n)
    return Summary(
        ensemble_rms=float(np.sqrt(s.sum() / n.sum())),
        median_rms=float(np.median(per_run)),
        p05_rms=float(np.percentile(per_run, 5)),
        p95_rms=float(np.percentile(per_run, 95)),
        runs=int(s.size),
    )


def grid_rows(t: FloatArray, rate_hz: float = 10.0) -> NDArray[np.bool_]:
    """The rows judged on the grid ``k / rate_hz``, (n,) bool.

    For each grid time inside the span of ``t`` (s, increasing), the last row at or before it
    (within 1 us), when that row is less than one grid step earlier. A solution sampled on
    the grid keeps exactly its grid rows; a faster one is thinned to one row per grid time; a
    slower or irregular one keeps all its rows (each judged once): a filter whose epochs fall
    on a 25 Hz IMU's samples, up to 40 ms before each 0.1 s, is judged at every epoch.
    """
    rows = np.zeros(t.size, bool)
    if t.size == 0:
        return rows
    tol = 1e-6
    k = np.arange(math.ceil(t[0] * rate_hz - tol), math.floor(t[-1] * rate_hz + tol) + 1)
    g = k / rate_hz
    i = np.searchsorted(t, g + tol, side="right") - 1
    ok = (i >= 0) & (g - t[np.maximum(i, 0)] < 1.0 / rate_hz)
    rows[i[ok]] = True
    return rows
