"""Does the autopilot's heading follow the vehicle? A check of the reference against the gyros.

An autopilot's EKF is a good reference for tilt once aligned, but its heading can wander: a
disturbed compass, a learned gyro bias that swings by degrees per second, a yaw reset. Its
heading is then judged against ours as if it were right. The log's own gyros tell: over any
window, the heading change they integrate (projected on the vertical with the reference's own
roll and pitch) differs from the true change by at most the gyro bias times the window, plus
the scale-factor error on the turn. Where the reference's heading change leaves that bound, the
reference is not following the vehicle, whatever our filter did. Either side of such a window
its heading differs by that much from the gyros' account, and only one side can be right: its
attitude is used only over the longest stretch between such windows (an EKF that follows the
gyros longest is the likeliest to have converged), and nowhere else.

The bound is the spec's: ``3 bias_sigma T + 2 % |turn| + 3 deg``, with ``T`` the window; at rest
(GNSS speed under ``REST_SPEED_MPS`` throughout and the gyros turning less than the bound), the
vehicle's heading does not change, and the bound is the gyros' own turn plus 3 deg.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import GnssStream, ImuStream, NavStream
from replay.rotation import euler_from_quat
from replay.strapdown import too_fast
from replay.timebase import inside_spans, merge_spans

FloatArray = NDArray[np.float64]

WINDOW_S = 10.0  #: the comparison window, s (stepped by half of it)
SCALE_FACTOR = 0.02  #: the gyros' scale-factor and misalignment error on a turn, fraction
FLOOR_RAD = math.radians(3.0)  #: what the bound always allows, rad
REST_SPEED_MPS = 0.5  #: GNSS speed under which (throughout a window) the vehicle is at rest


@dataclass(frozen=True)
class HeadingCheck:
    """The windows where the reference's heading leaves the gyros' bound.

    Attributes
    ----------
    spans : list of (float, float)
        Merged windows (s) where the reference's heading leaves the gyros' bound.
    kept : tuple of float
        ``(t0, t1)``, s: the longest stretch between those windows, where the reference's
        attitude is used; empty when no window left the bound.
    unused : list of (float, float)
        Where the reference's attitude is not used (s): everything outside ``kept``.
    worst : tuple of float
        ``(t0, t1, difference_rad, bound_rad)`` of the window furthest beyond its bound, or empty.
    windows : int
        How many windows were compared.
    """

    spans: list[tuple[float, float]]
    kept: tuple[float, ...]
    unused: list[tuple[float, float]]
    worst: tuple[float, ...]
    windows: int

    def note(self) -> str:
        """One line for the notes, or empty when the reference follows the gyros."""
        if not self.spans:
            return ""
        t0, t1, diff, bound = self.worst
        total = sum(b - a for a, b in self.spans)
        return (
            f"the reference's heading leaves the log's gyros over {total:.0f} s "
            f"({', '.join(f'{a:.0f}-{b:.0f}' for a, b in self.spans[:4])}"
            f"{' ...' if len(self.spans) > 4 else ''} s): up to {math.degrees(diff):.0f} deg in "
            f"{t1 - t0:.0f} s at {t0:.0f}-{t1:.0f} s where the gyros allow "
            f"{math.degrees(bound):.0f} deg; its attitude is used only over "
            f"{self.kept[0]:.0f}-{self.kept[1]:.0f} s, the longest stretch where it follows them"
        )


def _heading_rate(w: FloatArray, roll: FloatArray, pitch: FloatArray) -> FloatArray:
    """d(yaw)/dt (rad/s) from the body rates ``w`` (n, 3) rad/s, with the reference's roll and
    pitch (n,) rad."""
    cos_p = np.maximum(np.cos(pitch), 0.1)  # near the vertical the heading rate is undefined
    return (w[:, 1] * np.sin(roll) + w[:, 2] * np.cos(roll)) / cos_p


def check_heading(
    imu: ImuStream,
    reference: NavStream,
    gyro_bias_sigma_radps: float,
    gnss: GnssStream | None = None,
    window_s: float = WINDOW_S,
) -> HeadingCheck:
    """Compare the reference's heading change with the gyros' over sliding windows.

    Parameters
    ----------
    imu : ImuStream
        The log's IMU (gyro rates, rad/s, body FRD).
    reference : NavStream
        The reference; rows with a NaN quaternion are not compared.
    gyro_bias_sigma_radps : float
        The spec's gyro bias, 1-sigma per axis (rad/s).
    gnss : GnssStream, optional
        For telling rest (speed under ``REST_SPEED_MPS``).
    window_s : float
        Window length, s.
    """
    have = np.all(np.isfinite(reference.quat_nb), axis=1)
    empty = HeadingCheck([], (), [], (), 0)
    if have.sum() < 2 or imu.t.size < 2:
        return empty
    t_ref = reference.t[have]
    roll, pitch, yaw = euler_from_quat(reference.quat_nb[have])
    yaw = np.unwrap(yaw)
    inside = (imu.t >= t_ref[0]) & (imu.t <= t_ref[-1])
    t_imu = imu.t[inside]
    if t_imu.size < 2:
        return empty
    rate = _heading_rate(
        imu.gyro_b[inside], np.interp(t_imu, t_ref, roll), np.interp(t_imu, t_ref, pitch)
    )
    fast = t_imu[too_fast(t_imu, imu.gyro_b[inside])]  # not integrable: not compared
    turned = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t_imu))])
    speed = None
    if gnss is not None and gnss.t.size:
        speed = np.linalg.norm(gnss.velocity_n[:, :2], axis=1)
    starts = np.arange(t_ref[0], t_ref[-1] - window_s + 1e-9, 0.5 * window_s)
    flagged: list[tuple[float, float]] = []
    worst: tuple[float, ...] = ()
    excess_worst = 0.0
    for a in starts:
        b = a + window_s
        # a window with a hole in the reference (blanked rows) is not compared
        k0, k1 = np.searchsorted(t_ref, [a, b])
        if k1 - k0 < 2 or np.max(np.diff(t_ref[k0:k1]), initial=0.0) > 0.25 * window_s:
            continue
        if np.any((fast >= a) & (fast <= b)):
            continue
        d_ref = float(np.interp(b, t_ref, yaw) - np.interp(a, t_ref, yaw))
        d_gyro = float(np.interp(b, t_imu, turned) - np.interp(a, t_imu, turned))
        bound = 3.0 * gyro_bias_sigma_radps * window_s + SCALE_FACTOR * abs(d_gyro) + FLOOR_RAD
        diff = abs(d_ref - d_gyro)
        if speed is not None and abs(d_gyro) < bound:
            m = (gnss.t >= a) & (gnss.t <= b)
            if m.sum() >= 2 and np.all(speed[m] < REST_SPEED_MPS):  # at rest: no true turn
                bound, diff = abs(d_gyro) + FLOOR_RAD, abs(d_ref)
        if diff > bound:
            flagged.append((float(a), float(b)))
            if diff - bound > excess_worst:
                excess_worst, worst = diff - bound, (float(a), float(b), diff, bound)
    spans = merge_spans(*np.asarray(flagged, float).reshape(-1, 2).T)
    if not spans:
        return HeadingCheck([], (), [], (), int(starts.size))
    edges = [float(t_ref[0])] + [x for ab in spans for x in ab] + [float(t_ref[-1])]
    between = [(edges[i], edges[i + 1]) for i in range(0, len(edges), 2)]
    kept = max(between, key=lambda ab: ab[1] - ab[0])
    unused = [(float(t_ref[0]), kept[0]), (kept[1], float(t_ref[-1]))]
    unused = [(a, b) for a, b in unused if b > a]
    return HeadingCheck(spans, kept, unused, worst, int(starts.size))


def without_attitude(reference: NavStream, spans: list[tuple[float, float]]) -> NavStream:
    """The reference with its attitude blanked (NaN) inside ``spans`` (s)."""
    return without_spans(reference, spans, ("quat_nb",))


#: a reference position further from a GNSS fix than the larger of this and
#: POSITION_SIGMAS times the fix's reported accuracy is off the receiver's track, m
POSITION_FLOOR_M = 3.0
POSITION_SIGMAS = 5.0
#: plus the distance flown in this long: a receiver's unstated latency (a simulator's GPS lags
#: 0.1-0.2 s) and the time between fix and reference sample, s
POSITION_LAG_S = 0.25
#: off-track fixes closer together than this are one span; shorter spans are not reported, s
POSITION_MERGE_S = 2.0
POSITION_MIN_SPAN_S = 1.0


@dataclass(frozen=True)
class PositionCheck:
    """Where the reference's position leaves the receiver's track.

    Attributes
    ----------
    spans : list of (float, float)
        Where the reference is not used (s).
    worst : tuple of float
        ``(t, distance_m, bound_m)`` of the fix furthest beyond its bound, or empty.
    fixes : int
        How many fixes were compared.
    """

    spans: list[tuple[float, float]]
    worst: tuple[float, ...]
    fixes: int

    def note(self) -> str:
        """One line for the notes, or empty when the reference follows the receiver."""
        if not self.spans:
            return ""
        t, distance, bound = self.worst
        total = sum(b - a for a, b in self.spans)
        return (
            f"the reference is not usable over {total:.0f} s "
            f"({', '.join(f'{a:.1f}-{b:.1f}' for a, b in self.spans[:4])}"
            f"{' ...' if len(self.spans) > 4 else ''} s): its position leaves the GNSS fixes, "
            f"up to {distance:.1f} m at {t:.1f} s where the fix's accuracy and speed allow "
            f"{bound:.1f} m; it is not compared there"
        )


def check_position(reference: NavStream, gnss: GnssStream) -> PositionCheck:
    """Compare the reference's horizontal position with each usable GNSS fix.

    A fix is off the reference when their distance exceeds ``max(POSITION_FLOOR_M,
    POSITION_SIGMAS * h_acc) + POSITION_LAG_S * speed`` (the receiver's horizontal accuracy,
    the floor alone where it reports none; its horizontal speed). Off fixes within
    ``POSITION_MERGE_S`` of each other form a span; spans of at least ``POSITION_MIN_SPAN_S``
    are returned. A good EKF stays within a metre or two of its receiver; one that has lost
    its position, or fuses a glitch the receiver does not have, does not.

    Parameters
    ----------
    reference : NavStream
        The reference; rows with NaN latitude are not compared.
    gnss : GnssStream
        The fixes (times as the reference's clock has them: latency already taken out).
    """
    from replay.earth import radii
    from replay.flightlog import usable_epochs

    have = np.isfinite(reference.lat) & np.isfinite(reference.lon)
    ok = usable_epochs(gnss)
    if have.sum() < 2 or not ok.any():
        return PositionCheck([], (), 0)
    t_ref = reference.t[have]
    inside = ok & (gnss.t >= t_ref[0]) & (gnss.t <= t_ref[-1])
    t = gnss.t[inside]
    if not t.size:
        return PositionCheck([], (), 0)
    lat = np.interp(t, t_ref, reference.lat[have])
    lon = np.interp(t, t_ref, reference.lon[have])
    r_m, r_n = radii(gnss.lat[inside])
    d_n = (lat - gnss.lat[inside]) * r_m
    d_e = (lon - gnss.lon[inside]) * r_n * np.cos(gnss.lat[inside])
    distance = np.hypot(d_n, d_e)
    acc = np.nan_to_num(gnss.h_acc_m[inside], nan=0.0)
    speed = np.nan_to_num(np.hypot(gnss.velocity_n[inside, 0], gnss.velocity_n[inside, 1]))
    bound = np.maximum(POSITION_FLOOR_M, POSITION_SIGMAS * acc) + POSITION_LAG_S * speed
    off = distance > bound
    if not off.any():
        return PositionCheck([], (), int(t.size))
    k = int(np.argmax(np.where(off, distance - bound, -np.inf)))
    spans = merge_spans(t[off], t[off], POSITION_MERGE_S)
    spans = [(a, b) for a, b in spans if b - a >= POSITION_MIN_SPAN_S]
    if not spans:
        return PositionCheck([], (), int(t.size))
    return PositionCheck(spans, (float(t[k]), float(distance[k]), float(bound[k])), int(t.size))


def without_spans(
    reference: NavStream,
    spans: list[tuple[float, float]],
    names: tuple[str, ...] = ("lat", "lon", "height_m", "velocity_n", "quat_nb"),
) -> NavStream:
    """The reference with the fields ``names`` (default: all) blanked (NaN) inside ``spans``
    (s)."""
    if not spans:
        return reference
    out = inside_spans(reference.t, spans)
    fields = {
        name: np.where(out.reshape((-1,) + (1,) * (col.ndim - 1)), np.nan, col)
        for name in names
        if (col := getattr(reference, name)) is not None
    }
    return dataclasses.replace(reference, **fields)
