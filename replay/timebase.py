"""Time alignment, in one place: cleaning time stamps, unwrapping, boot segments, clock offsets,
resampling onto another stream's times.

Every reader puts its streams on one clock, the vehicle's time since boot (float64 s), with these
functions; nothing else in the project fixes time stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay.jit import compiled

FloatArray = NDArray[np.float64]

#: a forward jump longer than this is a corrupted stamp unless the next sample confirms it, s
DEFAULT_MAX_JUMP_S = 60.0


@dataclass(frozen=True)
class TimeCleaning:
    """What :func:`clean_times` kept and why it dropped the rest.

    Attributes
    ----------
    keep : (n,) bool
        Samples to keep; the kept times are strictly increasing.
    non_finite, duplicate, backwards, jump : int
        Dropped samples by reason: NaN/inf stamps, a repeat of the previous stamp, a stamp
        before the previous kept one, an isolated jump forward (a corrupted stamp).
    """

    keep: NDArray[np.bool_]
    non_finite: int
    duplicate: int
    backwards: int
    jump: int

    def counts(self) -> dict[str, int]:
        """Non-zero drop counts by reason."""
        out = {
            "non-finite time": self.non_finite,
            "duplicate time": self.duplicate,
            "time going backwards": self.backwards,
            "time jump": self.jump,
        }
        return {k: v for k, v in out.items() if v}


def _clean(t, max_jump):  # pragma: no cover - compiled (replay.jit, on first use)
    n = t.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    counts = np.zeros(4, dtype=np.int64)  # non-finite, duplicate, backwards, jump
    last = -np.inf
    have = False
    for i in range(n):
        ti = t[i]
        if not np.isfinite(ti):
            counts[0] += 1
            continue
        if have and ti == last:
            counts[1] += 1
            continue
        if have and ti < last:
            counts[2] += 1
            continue
        if have and ti - last > max_jump:
            # a real gap goes on from the new time; a corrupted stamp returns to the old timeline
            j = i + 1
            while j < n and not np.isfinite(t[j]):
                j += 1
            if j < n and not (ti <= t[j] <= ti + max_jump):
                counts[3] += 1
                continue
        keep[i] = True
        last = ti
        have = True
    return keep, counts


def clean_times(t: FloatArray, max_jump_s: float = DEFAULT_MAX_JUMP_S) -> TimeCleaning:
    """Select samples with usable, strictly increasing time stamps.

    Parameters
    ----------
    t : (n,) float64
        Time stamps in file order, s.
    max_jump_s : float
        A forward jump above this is kept only when the next sample continues from it.

    Returns
    -------
    TimeCleaning
    """
    keep, counts = compiled(_clean)(np.ascontiguousarray(t, dtype=np.float64), float(max_jump_s))
    return TimeCleaning(keep, int(counts[0]), int(counts[1]), int(counts[2]), int(counts[3]))


#: times shifted by a stated offset are rounded to this (s): a fix stamped 110 ms after its
#: validity, on a microsecond clock, lands on its IMU sample exactly, not 1e-15 s beside it
SHIFT_RESOLUTION_DECIMALS = 9


def shifted(t: FloatArray, offset_s: float) -> FloatArray:
    """``t - offset_s`` (s), rounded to the nanosecond, so that a stream whose stamps were
    ``offset_s`` late falls on the clock's own instants (a ULog's microseconds)."""
    return np.round(np.asarray(t, float) - offset_s, SHIFT_RESOLUTION_DECIMALS)


def merge_spans(start: ArrayLike, end: ArrayLike, gap_s: float = 0.0) -> list[tuple[float, float]]:
    """Intervals (s, sorted by start) joined where one starts no later than ``gap_s`` after
    the ones before it end: ``[(start, end), ...]`` of the merged spans."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    if not a.size:
        return []
    reach = np.maximum.accumulate(b)
    new = np.concatenate([[True], a[1:] > reach[:-1] + gap_s])
    first = np.nonzero(new)[0]
    return [
        (float(x), float(y)) for x, y in zip(a[first], np.maximum.reduceat(b, first), strict=True)
    ]


def true_runs(mask: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Starts and ends (exclusive) of the runs of True in ``mask`` (n,)."""
    edges = np.diff(np.concatenate([[0], np.asarray(mask, bool).astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def inside_spans(t: ArrayLike, spans: list[tuple[float, float]]) -> NDArray[np.bool_]:
    """Whether each time of ``t`` (s) lies in one of ``spans`` (ends included)."""
    t = np.asarray(t, float)
    inside = np.zeros(t.size, bool)
    for a, b in spans:
        inside |= (t >= a) & (t <= b)
    return inside


def unwrap_counter(ticks: NDArray[np.integer], bits: int) -> NDArray[np.int64]:
    """Unwrap an unsigned counter of ``bits`` bits that rolls over (e.g. ``time_boot_ms``)."""
    x = np.asarray(ticks, dtype=np.int64)
    if x.size < 2:
        return x
    period = np.int64(1) << bits
    step = np.diff(x)
    wraps = np.cumsum((step < -(period // 2)).astype(np.int64))
    return x + np.concatenate([[0], wraps]) * period


def boot_segments(
    record_us: NDArray[np.int64], boot_us: NDArray[np.int64], tolerance_s: float = 5.0
) -> NDArray[np.int64]:
    """Label samples by vehicle boot, from their (record time, boot time) pairs.

    Within one boot, ``record - boot`` (the logger-clock offset) stays nearly constant (telemetry
    latency varies by well under ``tolerance_s``); a reboot restarts the boot clock, so the offset
    jumps. Samples are taken in record order.

    Returns
    -------
    (n,) int64
        Segment number of each sample, 0 for the first boot.
    """
    offset = (np.asarray(record_us, np.int64) - np.asarray(boot_us, np.int64)) / 1e6
    if offset.size == 0:
        return np.zeros(0, dtype=np.int64)
    # a reboot between samples i and i+1 moves the offset for good: away from sample i and from
    # sample i-1 (so that coming back from an isolated corrupted stamp is not a reboot), and
    # sample i+2 stays with i+1
    step = np.abs(np.diff(offset)) > tolerance_s
    from_before = step.copy()
    from_before[1:] &= np.abs(offset[2:] - offset[:-2]) > tolerance_s
    stays = np.ones_like(step)
    stays[:-1] = np.abs(offset[2:] - offset[1:-1]) <= tolerance_s
    reboot = step & from_before & stays
    return np.concatenate([[0], np.cumsum(reboot)]).astype(np.int64)


def fit_offset_us(record_us: NDArray[np.int64], boot_us: NDArray[np.int64]) -> int:
    """Logger-clock minus vehicle-clock offset (µs), robust: the median over the samples."""
    if len(record_us) == 0:
        raise ValueError("no time-stamped samples to fit the clock offset on")
    return int(np.median(np.asarray(record_us, np.int64) - np.asarray(boot_us, np.int64)))


def interp_columns(
    t_new: FloatArray, t: FloatArray, values: FloatArray, max_gap_s: float = np.inf
) -> FloatArray:
    """Linear interpolation of each column of ``values`` (n,) or (n, k) onto ``t_new``.

    Outside ``t`` or inside a gap longer than ``max_gap_s`` the result is NaN.
    """
    values = np.asarray(values, dtype=float)
    flat = values.reshape(values.shape[0], -1)
    out = np.full((t_new.size, flat.shape[1]), np.nan)
    if t.size == 0:
        return out.reshape((t_new.size, *values.shape[1:]))
    inside = (t_new >= t[0]) & (t_new <= t[-1])
    if np.isfinite(max_gap_s) and t.size > 1:
        k = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, t.size - 2)
        inside &= (t[k + 1] - t[k]) <= max_gap_s
    for c in range(flat.shape[1]):
        out[inside, c] = np.interp(t_new[inside], t, flat[:, c])
    return out.reshape((t_new.size, *values.shape[1:]))


def interp_quaternions(
    t_new: FloatArray, t: FloatArray, quat: FloatArray, max_gap_s: float = np.inf
) -> FloatArray:
    """Quaternions (scalar first) onto ``t_new``: sign-aligned linear interpolation, renormalised.

    For the small rotations between neighbouring samples this equals slerp to second order.
    """
    q = np.array(quat, dtype=float, copy=True)
    if q.shape[0] > 1:
        flips = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0.0, -1.0, 1.0))
        q[1:] *= flips[:, None]
    out = interp_columns(t_new, t, q, max_gap_s)
    return out / np.linalg.norm(out, axis=1, keepdims=True)
