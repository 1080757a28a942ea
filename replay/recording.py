"""The rerun recording of one replay: ``write_recording(result, log, path, recording_id)``.

Everything goes in with ``send_columns`` (one call per series, not one per sample) on one
timeline, ``time`` (the log's clock, seconds as a duration). No wall clock is written and the
recording id is given by the caller (derived from the log), so two recordings of the same replay
hold the same content. The blueprint is in the same file, so ``rerun out.rrd`` opens on the
layout.

Rates. By default no series is written faster than the judging grid (``JUDGING_RATE_HZ``,
10 Hz): the schemes' solutions are already on it (``replay.pipeline``), and the errors are
written at every one of its rows; the innovations at their own epochs (the GNSS's 10 Hz whole).
A faster stream (the baro's heights and innovations, the truth) keeps the minimum and the
maximum of each 0.2 s (``MinMax``, so a noisy line keeps its spread), plus every epoch the gate
rejected. What only changes slowly is then written where it bends: the ±3σ bands (within
``BAND_TOLERANCE`` of their size), the sensor error estimates (within ``ESTIMATE_TOLERANCE`` of
their 3σ, the true ones as their estimates), heights (``HEIGHT_TOLERANCE_M``), and the steps of
the gate thresholds and of the fix type (exactly): a row is left out only where the line
through the rows kept passes that close to it. The samples either side of an outage's edges
are always kept. With ``full_rate`` (``--full-rate``) every series is written at every sample
it has. ``/notes`` lists each series with its source rate, its rows and how they were chosen.
Scalars are float64 in rerun; the 3D tracks and positions are float32 local NED metres, the
map's latitudes and longitudes float64.

A line series is broken where its own samples stop (more than ``max(1 s, 5 x`` its median
interval), or around a GNSS or IMU gap): the recording holds an empty row there, which the
viewer draws as a break, so no line is drawn across an outage. Entity paths:

``/map/gnss``, ``/map/<scheme>``, ``/map/reference``
    GNSS fixes and tracks, latitude/longitude (the map view).
``/world/...``
    The same tracks in local NED metres about the first fix (the 3D view; the viewer is told
    the axes are forward-right-down, i.e. x north, y east, z down). Point and line sizes are
    scaled to the track's extent.
``/height/<source>``
    Heights (m) from baro, GNSS, the reference and each scheme; the views and the series names
    say on which datum (ellipsoid, MSL, relative).
``/<scheme>/error/{north,east,down,height,horizontal}``, ``/<scheme>/error/velocity/{n,e,d}``,
``/<scheme>/error/attitude/{n,e,d}``
    Errors against the reference (m, m/s, deg); each with ``.../plus3sigma`` and
    ``.../minus3sigma`` children from the scheme's own sigma where it has one.
``/outages/gnss``, ``/outages/imu``
    The GNSS gaps and IMU gaps as a wide band along zero, drawn on every error plot.
``/<scheme>/sensor/{accel_bias,accel_drift,gyro_bias,gyro_drift}/{x,y,z}``, ``.../baro_error``
    The loose filter's sensor error estimates (m/s^2, deg/h, m) with +-3 sigma, beside
    ``/truth/sensor/...`` when the log has the true values (the paper's Fig. 5).
``/loose/innovation/<kind>/<axis>``
    Innovations, with ``.../gate_plus3sigma`` / ``.../gate_minus3sigma`` from the S the gate
    uses (its R is the receiver's per-fix noise, not inflated) and ``.../plus3sigma`` /
    ``.../minus3sigma`` from the update's S (R inflated for the coloured GNSS noise).
``/loose/nis/<kind>``, ``/loose/nis/<kind>/threshold``, ``/loose/rejected/<kind>``
    NIS per measurement kind (one colour per kind), the gate's chi-square threshold for the
    rows offered, and the epochs the gate rejected (as points on the NIS).
``/events``
    A text log: the start, GNSS gaps, IMU gaps and segments, the loose filter's resets, bursts
    of gate rejections, and each scheme's verdict; ``/gnss/fix`` the receiver's fix type.
``/verdicts``
    Each scheme's verdict and its reasons (a markdown document), when the result has them.
``/notes``
    Each series' rate in the recording (a markdown document).
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import hashlib
import itertools
import os
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from replay import chi_square, earth, heights
from replay.error_model import SE_ACC_BIAS, SE_ACC_DRIFT, SE_BARO, SE_GYRO_BIAS, SE_GYRO_DRIFT
from replay.flightlog import FIX_3D, FlightLog, NavStream
from replay.formats.atomic import atomic_output
from replay.jit import njit
from replay.pipeline import (
    JUDGING_RATE_HZ,
    ReplayConfig,
    ReplayResult,
    SchemeResult,
    imu_segments,
    replay_span,
)
from replay.timebase import shifted, true_runs

FloatArray = NDArray[np.float64]
APP_ID = "insreplay"
TIMELINE = "time"
DEG_PER_H = 180.0 / np.pi * 3600.0
COLORS = {
    "loose": (31, 119, 220),
    "loose_smoothed": (20, 170, 90),
    "separate": (240, 130, 20),
    "reference": (40, 40, 40),
    "truth": (40, 40, 40),
    "gnss": (220, 40, 60),
    "baro": (150, 80, 200),
    "autopilot": (120, 120, 120),
}
AXIS_COLORS = ((220, 50, 50), (40, 160, 60), (50, 80, 220))
#: a legend is drawn in a corner holding at most this share of a plot's samples, else hidden
LEGEND_MAX_COVER = 0.01
#: one colour per measurement kind (NIS, rejections, bursts)
KIND_COLORS = {
    "baro": (150, 80, 200),
    "gnss_position": (220, 40, 60),
    "gnss_velocity": (230, 150, 0),
    "mag": (0, 150, 160),
}
GATE_BAND_COLOR = (90, 90, 90)
UPDATE_BAND_COLOR = (170, 200, 235)
OUTAGE_COLOR = (220, 40, 60, 70)  #: translucent: the band lies under the data
IMU_GAP_COLOR = (120, 60, 200, 70)
#: no series is written faster than this by default (the judging grid); None with full_rate
MAX_PLOT_HZ = JUDGING_RATE_HZ
#: a faster stream keeps the min and the max of each bin this many grid steps long
MINMAX_BIN_STEPS = 2
#: a ±3σ band is drawn within this share of its own size of every row it leaves out
BAND_TOLERANCE = 0.005
#: a sensor error estimate within this share of its 3σ
ESTIMATE_TOLERANCE = 0.01
HEIGHT_TOLERANCE_M = 0.01  #: a height within this of every row it leaves out
#: a true sensor error with no estimate to be drawn with: within this share of its range
TRUTH_TOLERANCE = 0.005
GAP_MIN_S = 1.0  #: a line breaks where its samples stop for longer than this ...
GAP_MEDIAN_FACTOR = 5.0  #: ... and than this many times its median interval
BURST_MIN = 3  #: consecutive rejections of one kind reported as a burst in /events
HEIGHT_DATUM_NAMES = {"ellipsoid": "ellipsoid", "msl": "MSL", "relative": "relative"}
GATE_BAND = "gate S ±3σ"
UPDATE_BAND = "update S (inflated for coloured noise) ±3σ"
#: the recording id reads this much of the log's start and of its end
ID_READ_BYTES = 1 << 20


def recording_id(log_path: str | os.PathLike[str], settings: str) -> str:
    """A recording id derived from the log file and the replay settings (a UUID string): the
    same file replayed the same way gives the same id.

    The file is named by its absolute path, size, modification time (ns) and its first and
    last ``ID_READ_BYTES`` (1 MiB), so a log of gigabytes is not read a second time.
    """
    path = Path(log_path).resolve()
    st = path.stat()
    h = hashlib.sha256()
    for part in (str(path), str(st.st_size), str(st.st_mtime_ns), settings):
        h.update(part.encode())
        h.update(b"\0")
    with open(path, "rb") as f:
        h.update(f.read(ID_READ_BYTES))
        if st.st_size > ID_READ_BYTES:
            f.seek(max(ID_READ_BYTES, st.st_size - ID_READ_BYTES))
            h.update(f.read(ID_READ_BYTES))
    return str(uuid.UUID(h.hexdigest()[:32]))


class _Times:
    """A ``rerun.TimeColumnLike``: times (s) on ``TIMELINE`` as durations, rounded to the ns
    (a float conversion would truncate), built from the buffer (``rr.TimeColumn`` converts
    timedelta64 through pandas, a 0.3 s import on first use)."""

    def __init__(self, t: FloatArray) -> None:
        import pyarrow as pa

        ns = np.round(np.asarray(t, float) * 1e9).astype(np.int64)
        self._array = pa.Array.from_buffers(pa.duration("ns"), ns.size, [None, pa.py_buffer(ns)])

    def timeline_name(self) -> str:
        return TIMELINE

    def as_arrow_array(self) -> Any:  # pyarrow.Array
        return self._array


def _breaks(t: FloatArray, gaps: FloatArray | None) -> tuple[NDArray[np.int64], float]:
    """:func:`line_breaks` of ``t`` and its median interval (s; inf for under two samples)."""
    if t.size < 2:
        return np.zeros(0, np.int64), np.inf
    dt = np.diff(t)
    median = float(np.median(dt))
    cut = dt > max(GAP_MIN_S, GAP_MEDIAN_FACTOR * median)
    if gaps is not None and len(gaps):
        gaps = np.asarray(gaps, float).reshape(-1, 2)
        i = np.searchsorted(t, gaps[:, 0], side="right") - 1  # the last sample at or before
        inside = (i >= 0) & (i < t.size - 1)
        inside[inside] &= t[i[inside] + 1] >= gaps[inside, 1]
        cut[i[inside]] = True
    return np.nonzero(cut)[0].astype(np.int64), median


def line_breaks(t: FloatArray, gaps: FloatArray | None = None) -> NDArray[np.int64]:
    """Where a line through samples at times ``t`` must break.

    Parameters
    ----------
    t : (n,) float64
        Increasing sample times, s.
    gaps : (k, 2) float64, optional
        Known gaps (start, end), s: a line breaks between two samples that lie either side
        of one.

    Returns
    -------
    (m,) int64
        Indices ``i`` such that the line must not join ``t[i]`` and ``t[i + 1]``: they are
        more than ``max(GAP_MIN_S, GAP_MEDIAN_FACTOR x the median interval)`` apart, or a
        known gap lies between them.
    """
    return _breaks(np.asarray(t, float), gaps)[0]


@njit(cache=True)
def _minmax_rows(t, v, fixed, bins_per_s):  # pragma: no cover - numba
    """Rows kept by MinMax decimation: in each bin ``floor(t * bins_per_s)``, the first of its
    minima and of its maxima, and every ``fixed`` row, (n,) bool."""
    n = t.size
    keep = fixed.copy()
    i = 0
    while i < n:
        b = np.floor(t[i] * bins_per_s)
        lo = i
        hi = i
        j = i + 1
        while j < n and np.floor(t[j] * bins_per_s) == b:
            if v[j] < v[lo]:
                lo = j
            if v[j] > v[hi]:
                hi = j
            j += 1
        keep[lo] = True
        keep[hi] = True
        i = j
    return keep


@njit(cache=True)
def _simplified_rows(t, v, tol, relative, fixed):  # pragma: no cover - numba
    """Rows kept by a simplification of the line through ``(t, v)``, (n,) bool.

    From each row kept, the next one kept is the furthest such that the straight line between
    them passes within its tolerance of every row between: row ``i``'s is ``|tol[i]|`` (or
    ``|tol[0]|`` when ``tol`` holds one value; a NaN counts as 0) plus ``relative * |v[i]|``,
    in ``v``'s units. A tolerance of 0 keeps every bend, so a step is written as its two ends.
    The first, the last and every ``fixed`` row are kept.
    """
    n = t.size
    keep = np.zeros(n, np.bool_)
    if n == 0:
        return keep
    one = tol.size == 1
    keep[0] = True
    keep[n - 1] = True
    a = 0
    while a < n - 1:
        lo = -np.inf  # the slopes from row a that pass every row between within its tolerance
        hi = np.inf
        end = a + 1
        i = a + 1
        while i < n:
            dt = t[i] - t[a]
            if dt <= 0.0:
                end = i
                break
            per_s = 1.0 / dt
            slope = (v[i] - v[a]) * per_s
            if lo <= slope <= hi:
                end = i
            if fixed[i]:
                break
            ti = abs(tol[0] if one else tol[i])
            if ti != ti:
                ti = 0.0
            ti += relative * abs(v[i])
            lo = max(lo, (v[i] - ti - v[a]) * per_s)
            hi = min(hi, (v[i] + ti - v[a]) * per_s)
            if lo > hi:
                break
            i += 1
        keep[end] = True
        a = end
    return keep


def _split_rows(rows: FloatArray, t: FloatArray, gaps: FloatArray | None) -> list[FloatArray]:
    """``rows`` (n, d) cut into the runs between :func:`line_breaks` (each of 2 rows or more)."""
    cuts = line_breaks(t, gaps) + 1
    return [r for r in np.split(rows, cuts) if len(r) >= 2]


def _matches(pattern: str, path: str) -> bool:
    """Whether a blueprint content expression (``/a/b`` or ``/a/b/**``) includes ``path``."""
    if pattern.endswith("/**"):
        root = pattern[:-3]
        return path == root or path.startswith(root + "/")
    return path == pattern


@dataclasses.dataclass(frozen=True)
class _Rows:
    """The rows one series is written at.

    ``index`` selects them among the series' finite samples (None: all of them, ``count``);
    ``times`` holds them and the break rows between its runs, ``offsets`` (int32, one more
    than ``times``) how many scalars each row holds (0 at a break); ``source_hz`` is the
    samples' rate, ``how`` how they were chosen.
    """

    index: NDArray[np.int64] | None
    count: int
    times: _Times
    offsets: NDArray[np.int32]
    source_hz: float
    how: str

    def take(self, v: FloatArray) -> FloatArray:
        """The values written of the finite samples ``v``."""
        return v if self.index is None else v[self.index]


class _Writer:
    """send_columns helpers bound to one recording.

    Parameters
    ----------
    rec : rerun.RecordingStream
    gaps : (k, 2) float64
        The GNSS and IMU gaps (start, end), s: no line is drawn across one.
    full_rate : bool
        Write every sample of every series (default: at most ``MAX_PLOT_HZ``, slow series
        simplified; see the module's docstring).
    """

    def __init__(self, rec: Any, gaps: FloatArray | None = None, full_rate: bool = False) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.gaps = np.zeros((0, 2)) if gaps is None else np.asarray(gaps, float).reshape(-1, 2)
        self.max_hz = None if full_rate else MAX_PLOT_HZ
        self.simplify = not full_rate
        self.paths: list[str] = []
        #: per series path: its display name and a thinned copy of (t, values), to place legends
        self.series: dict[str, tuple[str, FloatArray, FloatArray]] = {}
        #: per series path: (source rate Hz, rows written, how they were chosen), for /notes
        self.rates: dict[str, tuple[float, int, str]] = {}
        self._cache: dict[tuple, tuple[Any, _Rows]] = {}
        self._breaks: dict[int, tuple[FloatArray, NDArray[np.int64], float, NDArray[np.int64]]] = {}
        self._bases: dict[int, tuple[Any, FloatArray]] = {}
        self._styles: dict[tuple, Any] = {}
        self._scalars = rr.Scalars.descriptor_scalars()

    def _gap_edges(self, t: FloatArray) -> NDArray[np.int64]:
        """The samples either side of each edge of each known gap (kept by every decimation
        and simplification: a series sampled through an outage is seen to be)."""
        if not len(self.gaps) or t.size == 0:
            return np.zeros(0, np.int64)
        after = np.searchsorted(t, self.gaps.reshape(-1), side="right")
        return np.unique(np.clip(np.concatenate([after - 1, after]), 0, t.size - 1))

    def _rows(
        self,
        t: FloatArray,
        v: FloatArray,
        tolerance: float | FloatArray | None,
        relative: float,
        keep: NDArray[np.bool_] | None,
        breaks: bool,
        decimate: bool,
    ) -> _Rows:
        """The rows of the finite samples ``(t, v)`` to write (see :class:`_Rows`).

        Parameters
        ----------
        t, v : (n,) float64
            The series' finite samples.
        tolerance : float or (n,) float64, optional
            Simplify the line within this, plus ``relative`` times the value (see
            :func:`_simplified_rows`); None with ``relative`` 0: do not.
        keep : (n,) bool, optional
            Rows always written (e.g. the epochs the gate rejected).
        breaks : bool
            Break the line at :func:`line_breaks`.
        decimate : bool
            MinMax-decimate to ``max_hz`` where the samples are faster.
        """
        n = t.size
        # one layout for the compiled row pickers (a column of a 2-D array is strided, and
        # each layout is a compilation of its own on a first run)
        v = np.ascontiguousarray(v)
        hit = self._breaks.get(id(t))
        if hit is None or hit[0] is not t:  # the series on one time base share its breaks
            hit = (t, *_breaks(t, self.gaps), self._gap_edges(t))
            self._breaks[id(t)] = hit
        _, cuts, median, edges = hit
        if not breaks:
            cuts = np.zeros(0, np.int64)
        source_hz = 1.0 / median if median > 0 else np.inf
        fixed = np.zeros(n, bool)
        fixed[[0, -1]] = True
        fixed[cuts] = True
        fixed[cuts + 1] = True
        fixed[edges] = True
        if keep is not None:
            fixed |= keep
        index = None
        how = "every sample"
        if decimate and self.max_hz is not None and source_hz > 1.01 * self.max_hz and n > 2:
            bin_s = MINMAX_BIN_STEPS / self.max_hz
            index = np.flatnonzero(_minmax_rows(t, v, fixed, 1.0 / bin_s))
            how = f"min and max of each {bin_s:g} s"
        if (tolerance is not None or relative > 0) and self.simplify and n > 2:
            tol = np.ascontiguousarray(0.0 if tolerance is None else tolerance, float).reshape(-1)
            if index is None:
                index = np.flatnonzero(_simplified_rows(t, v, tol, relative, fixed))
            else:
                part = tol if tol.size == 1 else tol[index]
                index = index[_simplified_rows(t[index], v[index], part, relative, fixed[index])]
            steps = tolerance is not None and tol.size == 1 and tol[0] == 0.0 and not relative
            what = "its steps" if steps else "simplified"
            how = what if how == "every sample" else f"{how}; {what}"
        kept = t if index is None else t[index]
        if not cuts.size:
            offsets = np.arange(kept.size + 1, dtype=np.int32)
            return _Rows(index, kept.size, _Times(kept), offsets, source_hz, how)
        # the break rows: mid-way between the samples either side (both written), no scalar
        at = (cuts if index is None else np.searchsorted(index, cuts)) + 1
        times = np.insert(kept, at, 0.5 * (t[cuts] + t[cuts + 1]))
        lengths = np.ones(times.size, np.int32)
        lengths[at + np.arange(cuts.size)] = 0
        offsets = np.zeros(times.size + 1, np.int32)
        np.cumsum(lengths, out=offsets[1:])
        return _Rows(index, kept.size, _Times(times), offsets, source_hz, how)

    def _style(self, name: str, color: tuple[int, ...], width: float, points: bool) -> Any:
        key = (name, color, width, points)
        if key not in self._styles:
            rr = self.rr
            self._styles[key] = (
                rr.SeriesPoints(colors=[color], names=name, markers="circle", marker_sizes=3.0)
                if points
                # MinMax: where a pixel holds many samples it spans them all; the default
                # average of min and max would draw noise about a third of its size against
                # its bands
                else rr.SeriesLines(
                    colors=[color], names=name, widths=width, aggregation_policy="MinMax"
                )
            )
        return self._styles[key]

    def _send(self, path: str, rows: _Rows, values: FloatArray, style: Any) -> None:
        """One series' static style and its rows (``values``: one per row written)."""
        rr = self.rr
        self.rec.log(path, style, static=True)
        column = rr.ComponentColumn(
            self._scalars, rr.components.ScalarBatch(values), offsets=rows.offsets
        )
        self.rec.send_columns(path, indexes=[rows.times], columns=[column])
        self.paths.append(path)
        self.rates[path] = (rows.source_hz, rows.count, rows.how)

    def _prepare(
        self,
        t: FloatArray,
        values: FloatArray,
        tolerance: float | FloatArray | None,
        relative: float,
        keep: NDArray[np.bool_] | None,
        breaks: bool,
        decimate: bool,
    ) -> tuple[FloatArray, FloatArray, _Rows] | None:
        """The finite samples of a series and their rows (None: none is finite); the rows of
        fully finite series on the same times, written whole, are worked out once."""
        t = self._time_base(t)
        values = np.asarray(values, float)
        ok = np.isfinite(values)
        every = bool(ok.all())
        if not every and not ok.any():
            return None
        key = None
        if every and tolerance is None and not relative:
            key = (id(t), id(keep), breaks, decimate)
            hit = self._cache.get(key)
            if hit is not None and hit[0][0] is t and hit[0][1] is keep:
                return t, values, hit[1]
        t_ok, v_ok = (t, values) if every else (t[ok], values[ok])
        if not every and tolerance is not None and np.ndim(tolerance):
            tolerance = np.asarray(tolerance, float)[ok]
        keep_ok = None if keep is None else np.asarray(keep, bool)[ok]
        rows = self._rows(t_ok, v_ok, tolerance, relative, keep_ok, breaks, decimate)
        if key is not None and rows.index is None:  # (decimated rows depend on the values)
            self._cache[key] = ((t, keep), rows)
        return t_ok, v_ok, rows

    def _time_base(self, t: FloatArray) -> FloatArray:
        """``t`` as float64, the same array for the same ``t`` (the caches go by identity)."""
        hit = self._bases.get(id(t))
        if hit is None or hit[0] is not t:
            hit = (t, np.asarray(t, float))
            self._bases[id(t)] = hit
        return hit[1]

    def _remember(self, path: str, name: str, t: FloatArray, v: FloatArray, sign: float) -> None:
        thin = max(1, t.size // 1000)
        self.series[path] = (name, t[::thin], v[::thin] if sign == 1.0 else sign * v[::thin])

    def scalar(
        self,
        path: str,
        t: FloatArray,
        values: FloatArray,
        name: str,
        color: tuple[int, ...],
        width: float = 1.5,
        points: bool = False,
        breaks: bool = True,
        tolerance: float | FloatArray | None = None,
        keep: NDArray[np.bool_] | None = None,
        decimate: bool = True,
    ) -> None:
        """One scalar series (non-finite samples left out) with its static style.

        A line gets an empty row (a break for the viewer) between samples that
        :func:`line_breaks` separates; ``breaks=False`` joins all samples. It is written at
        most at ``max_hz`` (MinMax) unless ``decimate=False``, and simplified within
        ``tolerance`` (a float or one per sample) where given; ``keep`` rows always.
        """
        found = self._prepare(t, values, tolerance, 0.0, keep, breaks and not points, decimate)
        if found is None:
            return
        t_ok, v_ok, rows = found
        self._send(path, rows, rows.take(v_ok), self._style(name, color, width, points))
        self._remember(path, name, t_ok, v_ok, 1.0)

    def band(
        self,
        paths: tuple[str, str],
        t: FloatArray,
        three_sigma: FloatArray,
        name: str,
        color: tuple[int, ...],
        width: float = 1.0,
        keep: NDArray[np.bool_] | None = None,
    ) -> None:
        """A ±3σ band: ``+three_sigma`` at ``paths[0]``, ``-three_sigma`` at ``paths[1]``, on
        the same rows, simplified within ``BAND_TOLERANCE`` of its size."""
        found = self._prepare(t, three_sigma, None, BAND_TOLERANCE, keep, True, True)
        if found is None:
            return
        t_ok, v_ok, rows = found
        style = self._style(name, color, width, False)
        written = rows.take(v_ok)
        for path, sign in zip(paths, (1.0, -1.0), strict=True):
            self._send(path, rows, sign * written, style)
            self._remember(path, name, t_ok, v_ok, sign)

    def bounded(
        self,
        path: str,
        t: FloatArray,
        values: FloatArray,
        sigma: FloatArray | None,
        name: str,
        color: tuple[int, int, int],
        band: str | None = None,
        tolerance: float | FloatArray | None = None,
    ) -> None:
        """A series (simplified within ``tolerance`` where given) and, given a sigma, its
        +-3 sigma bounds as children (both named ``band``, default ``"<name> ±3σ"``: one
        legend entry)."""
        self.scalar(path, t, values, name, color, tolerance=tolerance)
        if sigma is not None:
            light = tuple(int(c + 0.55 * (255 - c)) for c in color)
            label = band or f"{name} ±3σ"
            self.band(
                (f"{path}/plus3sigma", f"{path}/minus3sigma"), t, 3.0 * sigma, label, light, 1.0
            )

    def _found(self, contents: list[str]) -> list[tuple[str, FloatArray, FloatArray]]:
        """The series (name, thinned t, thinned values) that ``contents`` include (as
        :func:`_matches` says)."""
        exact = {c for c in contents if not c.endswith("/**")}
        roots = {c[:-3] for c in contents if c.endswith("/**")}
        prefixes = tuple(r + "/" for r in roots)
        exact |= roots
        return [v for p, v in self.series.items() if p in exact or p.startswith(prefixes)]

    def legend_corner(self, contents: list[str]) -> Any:  # rerun.blueprint.Corner2D or None
        """The corner of a plot of ``contents`` with the fewest samples under it (the first
        of equals: right top, left top, right bottom, left bottom); None when the plot would
        name one series only, or when every corner holds more than ``LEGEND_MAX_COVER`` of
        the samples."""
        import rerun.blueprint as rrb

        found = self._found(contents)
        names = {name for name, _, _ in found}
        if len(names) <= 1:
            return None
        t = np.concatenate([s[1] for s in found])
        v = np.concatenate([s[2] for s in found])
        t0, t1, v0, v1 = t.min(), t.max(), v.min(), v.max()
        # the legend's box: a third of the width, more of the height the more names it lists
        tw = 0.35 * max(t1 - t0, 1e-9)
        vh = min(0.8, 0.3 + 0.05 * len(names)) * max(v1 - v0, 1e-9)
        left, top = t <= t0 + tw, v >= v1 - vh
        right, bottom = t >= t1 - tw, v <= v0 + vh
        corners = (
            (rrb.Corner2D.RightTop, right & top),
            (rrb.Corner2D.LeftTop, left & top),
            (rrb.Corner2D.RightBottom, right & bottom),
            (rrb.Corner2D.LeftBottom, left & bottom),
        )
        corner, under = min(corners, key=lambda c: int(c[1].sum()))
        if under.mean() > LEGEND_MAX_COVER:
            return None  # every corner holds data: the series are named on hover instead
        return corner

    def value_range(self, contents: list[str]) -> tuple[float, float] | None:
        """The range of the values of ``contents``' series, padded by 5 % (None without any):
        a plot of heights 584-587 m is drawn over those 3 m, not from 0."""
        found = self._found(contents)
        if not found:
            return None
        v = np.concatenate([s[2] for s in found])
        lo, hi = float(np.min(v)), float(np.max(v))
        pad = 0.05 * max(hi - lo, 1e-3)
        return lo - pad, hi + pad

    def legend(self, contents: list[str]) -> Any:  # rerun.blueprint.PlotLegend
        """A legend for a view of ``contents``: in :meth:`legend_corner`, or hidden where the
        view's title names the only series or every corner holds data."""
        import rerun.blueprint as rrb

        corner = self.legend_corner(contents)
        if corner is None:
            return rrb.PlotLegend(visible=False)
        return rrb.PlotLegend(corner=corner, visible=True)


def _finite(a: FloatArray | None) -> bool:
    """Whether ``a`` holds any finite value."""
    return a is not None and bool(np.isfinite(a).any())


def _finite_rows(a: FloatArray) -> NDArray[np.bool_]:
    """Rows of ``a`` (n, 3) with every column finite (by column: a reduction along the rows
    of a C-ordered array is ten times slower)."""
    return np.isfinite(a[:, 0]) & np.isfinite(a[:, 1]) & np.isfinite(a[:, 2])


def _local_ned(
    nav: NavStream, origin: tuple[float, float, float], rows: Any = slice(None)
) -> FloatArray:
    """Positions (n, 3) in metres north, east, down of ``origin`` (lat, lon rad, height m), of
    ``nav``'s ``rows`` (default: all)."""
    return earth.geodetic_to_ned(nav.lat[rows], nav.lon[rows], nav.height_m[rows], origin)


def _tracks(w: _Writer, result: ReplayResult, log: FlightLog) -> None:
    rr, rec = w.rr, w.rec
    g = log.gnss
    fix = (g.fix >= FIX_3D) & np.isfinite(g.lat) & np.isfinite(g.lon)
    first = int(np.argmax(fix))
    g_height = g.height_m + result.gnss_height_offset_m
    origin = (float(g.lat[first]), float(g.lon[first]), float(g_height[first]))
    rec.log("/world", rr.ViewCoordinates.FRD, static=True)  # x north, y east, z down
    latlon = np.degrees(np.column_stack([g.lat[fix], g.lon[fix]]))
    rec.log(
        "/map/gnss",
        rr.GeoPoints(lat_lon=latlon, radii=rr.Radius.ui_points(2.5), colors=[COLORS["gnss"]]),
        static=True,
    )
    gnss_ned = earth.geodetic_to_ned(g.lat[fix], g.lon[fix], g_height[fix], origin)
    navs = {"reference": result.reference.nav}
    navs |= {key: s.solution.nav for key, s in result.schemes.items()}
    tracks = {}
    for key, nav in navs.items():
        ok = np.isfinite(nav.lat) & np.isfinite(nav.lon)
        if ok.sum() < 2:
            continue
        step = max(1, int(ok.sum()) // 20000)  # a track line needs no more points than that
        # a scheme's every row (its position in time too), the reference's on the track
        rows = np.flatnonzero(ok)[:: 1 if key in result.schemes else step]
        ned = _local_ned(nav, origin, rows)
        on_track = ned[::step] if key in result.schemes else ned
        finite = _finite_rows(on_track)
        t = nav.t[ok][::step][finite]
        tracks[key] = (t, on_track[finite], nav, ok, step, nav.t[rows], ned)
    # sizes from the flight's extent: 1/1000 of it for a line, so a 50 m hover and a 20 km
    # survey both show their tracks, not spheres the size of the flight
    every = [gnss_ned[_finite_rows(gnss_ned)]] + [v[1] for v in tracks.values()]
    every = np.concatenate(every) if every else np.zeros((0, 3))
    extent = max(float(np.ptp(every[:, i])) for i in range(3)) if len(every) > 1 else 0.0
    size = max(extent, 1.0) / 1000.0
    rec.log(
        "/world/gnss",
        rr.Points3D(gnss_ned, colors=[COLORS["gnss"]], radii=1.5 * size),
        static=True,
    )
    for key, (t, ned, nav, ok, step, t_rows, ned_rows) in tracks.items():
        color = COLORS.get(key, COLORS["reference"])
        latlon = np.degrees(np.column_stack([nav.lat[ok], nav.lon[ok]]))[::step]
        rec.log(
            f"/map/{key}",
            rr.GeoLineStrings(
                lat_lon=_split_rows(latlon, nav.t[ok][::step], w.gaps),
                radii=rr.Radius.ui_points(1.5),
                colors=[color],
            ),
            static=True,
        )
        rec.log(
            f"/world/{key}",
            rr.LineStrips3D(_split_rows(ned, t, w.gaps), colors=[color], radii=0.6 * size),
            static=True,
        )
        if key in result.schemes:
            _position(w, f"/world/{key}/position", t_rows, ned_rows, 4.0 * size)


def _position(w: _Writer, path: str, t: FloatArray, ned: FloatArray, radius: float) -> None:
    """A scheme's position in the 3D view (local NED, float32 in rerun) at its rows, at most
    at ``w.max_hz`` (on that grid, ``replay.metrics.grid_rows``); its size is static."""
    from replay.metrics import grid_rows

    rr = w.rr
    rows = np.ones(t.size, bool) if w.max_hz is None else grid_rows(t, w.max_hz)
    rows &= _finite_rows(ned)
    w.rec.log(path, rr.Points3D.from_fields(radii=[radius]), static=True)
    w.rec.send_columns(
        path,
        indexes=[_Times(t[rows])],
        columns=rr.Points3D.columns(positions=ned[rows].astype(np.float32)),
    )
    hz = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else np.inf
    w.rates[path] = (hz, int(rows.sum()), "every sample" if rows.all() else "the grid's rows")


def _datum(name: str | None) -> str:
    """A height datum as the recording names it."""
    return HEIGHT_DATUM_NAMES.get(str(name), str(name))


def height_datum(result: ReplayResult) -> str:
    """The datum of the schemes' heights (the solutions' ``nav.height_datum``), e.g.
    ``"ellipsoid"``; schemes on different datums are named together (``"ellipsoid / MSL"``)."""
    datums = [_datum(s.solution.nav.height_datum) for s in result.schemes.values()]
    if not datums:
        note = result.notes.get("height datum", "")
        datums = ["ellipsoid" if note.startswith("ellipsoid") else "MSL" if note else "unknown"]
    return " / ".join(dict.fromkeys(datums))


def _heights(w: _Writer, result: ReplayResult, log: FlightLog) -> None:
    g = log.gnss
    fix = g.fix >= FIX_3D
    main = height_datum(result)
    w.scalar(
        "/height/gnss",
        g.t[fix],
        g.height_m[fix] + result.gnss_height_offset_m,
        "GNSS",
        COLORS["gnss"],
        points=True,
    )
    if log.baro is not None and result.baro_offset_m is not None:
        h, _ = heights.baro_altitudes(log.baro)
        w.scalar(
            "/height/baro",
            log.baro.t,
            h + result.baro_offset_m,
            "baro",
            COLORS["baro"],
            1.0,
            tolerance=HEIGHT_TOLERANCE_M,
        )
    ref = result.reference.nav
    ref_datum = _datum(ref.height_datum)
    label = result.reference.kind + ("" if ref_datum == main else f" ({ref_datum})")
    w.scalar(
        "/height/reference",
        ref.t,
        ref.height_m,
        label,
        COLORS["truth"],
        tolerance=HEIGHT_TOLERANCE_M,
    )
    for key, s in result.schemes.items():
        nav = s.solution.nav
        datum = _datum(nav.height_datum)
        name = s.name + ("" if datum == main else f" ({datum})")
        w.scalar(
            f"/height/{key}",
            nav.t,
            nav.height_m,
            name,
            COLORS.get(key, (0, 0, 0)),
            tolerance=HEIGHT_TOLERANCE_M,
        )


def _outages(w: _Writer, result: ReplayResult, imu_gaps: list[tuple[float, float]]) -> None:
    """The GNSS and IMU gaps as wide translucent bands along zero (one line per gap)."""
    imu = np.asarray(imu_gaps, float).reshape(-1, 2)
    for path, gaps, name, color in (
        (
            "/outages/gnss",
            np.asarray(result.gnss_gaps, float).reshape(-1, 2),
            "GNSS outage",
            OUTAGE_COLOR,
        ),
        ("/outages/imu", imu, "IMU gap", IMU_GAP_COLOR),
    ):
        if not len(gaps):
            continue
        rr = w.rr
        times = gaps.reshape(-1)  # start, end, start, end ...
        w.rec.log(path, rr.SeriesLines(colors=[color], names=name, widths=10.0), static=True)
        # a break row between one gap's end and the next one's start
        between = 0.5 * (gaps[1:, 0] + gaps[:-1, 1])
        all_t = np.concatenate([times, between])
        lengths = np.concatenate([np.ones(times.size, np.int32), np.zeros(between.size, np.int32)])
        order = np.argsort(all_t, kind="stable")
        offsets = np.concatenate([[0], np.cumsum(lengths[order])]).astype(np.int32)
        w.rec.send_columns(
            path,
            indexes=[_Times(all_t[order])],
            columns=[
                rr.ComponentColumn(
                    w._scalars, rr.components.ScalarBatch(np.zeros(times.size)), offsets=offsets
                )
            ],
        )
        w.paths.append(path)
        w.rates[path] = (0.0, int(times.size), "each gap's start and end")


def _errors(w: _Writer, key: str, s: SchemeResult) -> None:
    t, e = s.errors.t, s.errors
    color = COLORS.get(key, (0, 0, 0))
    sp, sv = s.solution.sigma_position_n, s.solution.sigma_velocity_n
    for i, axis in enumerate(("north", "east", "down")):
        w.bounded(
            f"/{key}/error/{axis}", t, e.position_n[:, i], sp[:, i], f"{axis} m", AXIS_COLORS[i]
        )
    w.bounded(f"/{key}/error/height", t, -e.position_n[:, 2], sp[:, 2], f"{s.name} height", color)
    w.scalar(
        f"/{key}/error/horizontal",
        t,
        np.hypot(e.position_n[:, 0], e.position_n[:, 1]),
        s.name,
        color,
    )
    for i, axis in enumerate("ned"):
        w.bounded(
            f"/{key}/error/velocity/{axis}",
            t,
            e.velocity_n[:, i],
            sv[:, i],
            f"v{axis} m/s",
            AXIS_COLORS[i],
        )
        sa = np.degrees(s.sigma_attitude_n[:, i]) if s.sigma_attitude_n is not None else None
        w.bounded(
            f"/{key}/error/attitude/{axis}",
            t,
            np.degrees(e.misalignment_n[:, i]),
            sa,
            f"misalignment {axis} deg",
            AXIS_COLORS[i],
        )


#: (group, slice into the sensor error columns, scale to the plotted unit, unit)
_SENSOR_GROUPS = (
    ("accel_bias", SE_ACC_BIAS, 1.0, "m/s²"),
    ("accel_drift", SE_ACC_DRIFT, 1.0, "m/s²"),
    ("gyro_bias", SE_GYRO_BIAS, DEG_PER_H, "deg/h"),
    ("gyro_drift", SE_GYRO_DRIFT, DEG_PER_H, "deg/h"),
)


def _sensor_scale() -> FloatArray:
    """Per sensor error column, its scale to the plotted unit (``_SENSOR_GROUPS``), (13,)."""
    scale = np.ones(SE_BARO + 1)
    for _, cols, factor, _ in _SENSOR_GROUPS:
        scale[cols] = factor
    return scale


def _sensors(w: _Writer, key: str, s: SchemeResult) -> None:
    """The sensor error estimates with ±3σ, each within ``ESTIMATE_TOLERANCE`` of its 3σ."""
    if s.sensor_errors is None:
        return
    t = s.solution.nav.t
    scale = _sensor_scale()
    estimate = s.sensor_errors * scale  # every column in the plotted units, in one pass
    sigma = s.sigma_sensor_errors * scale
    tolerance = ESTIMATE_TOLERANCE * 3.0 * sigma
    for group, cols, _, unit in _SENSOR_GROUPS:
        for i, axis in enumerate("xyz"):
            c = cols.start + i
            w.bounded(
                f"/{key}/sensor/{group}/{axis}",
                t,
                estimate[:, c],
                sigma[:, c],
                f"{group} {axis} {unit}",
                AXIS_COLORS[i],
                tolerance=tolerance[:, c],
            )
    w.bounded(
        f"/{key}/sensor/baro_error",
        t,
        estimate[:, SE_BARO],
        sigma[:, SE_BARO],
        "baro error m",
        COLORS["baro"],
        tolerance=tolerance[:, SE_BARO],
    )


def _sensor_truth(w: _Writer, log: FlightLog, result: ReplayResult) -> None:
    """The true sensor errors, drawn with the main scheme's estimates: each within
    ``ESTIMATE_TOLERANCE`` of the median 3σ of that estimate (as the estimate is), else
    within ``TRUTH_TOLERANCE`` of its range."""
    se = log.sensor_errors
    if se is None:
        return
    scale = _sensor_scale()
    main = result.schemes.get("loose")
    if main is None or main.sigma_sensor_errors is None:
        main = next((s for s in result.schemes.values() if s.sigma_sensor_errors is not None), None)
    three_sigma = np.full(scale.size, np.nan)
    if main is not None:
        sigma = main.sigma_sensor_errors * scale
        finite = np.isfinite(sigma).any(axis=0)
        three_sigma[finite] = 3.0 * np.nanmedian(sigma[:, finite], axis=0)

    def truth(path: str, column: int, values: FloatArray, name: str, width: float) -> None:
        tolerance = ESTIMATE_TOLERANCE * three_sigma[column]
        if not np.isfinite(tolerance):
            finite = values[np.isfinite(values)]
            tolerance = TRUTH_TOLERANCE * (float(np.ptp(finite)) if finite.size else 0.0)
        w.scalar(path, se.t, values, name, (0, 0, 0), width, tolerance=float(tolerance))

    for group, cols, factor, unit in _SENSOR_GROUPS:
        values = factor * getattr(se, f"{group}_b")
        for i, axis in enumerate("xyz"):
            name = f"true {group} {axis} {unit}"
            truth(f"/truth/sensor/{group}/{axis}", cols.start + i, values[:, i], name, 1.0)
    truth("/truth/sensor/baro_error", SE_BARO, se.baro_dynamic_error_m, "true baro error m", 1.5)


_INNOVATION_AXES = {
    "baro": ("height",),
    "gnss_position": ("north", "east", "down"),
    "gnss_velocity": ("north", "east", "down"),
    "mag": ("x_uT", "y_uT", "z_uT"),  # body axes, shown in microtesla
}
_INNOVATION_UNITS = {"baro": "m", "gnss_position": "m", "gnss_velocity": "m/s", "mag": "µT"}
#: what a kind's innovations are multiplied by in the recording (the magnetometer's T to uT)
_INNOVATION_SCALE = {"mag": 1e6}


def _shifted(log: FlightLog) -> FlightLog:
    """The log with the GNSS fixes at the times they were valid (the receiver's latency
    taken out), as ``replay.pipeline.replay_log`` replays it."""
    g = log.gnss
    if g is None or not g.latency_s:
        return log
    gnss = dataclasses.replace(g, t=shifted(g.t, g.latency_s), latency_s=0.0)
    return dataclasses.replace(log, gnss=gnss)


def _replayed_spans(log: FlightLog) -> list[tuple[float, float]]:
    """The IMU stretches the replay ran: ``replay.pipeline.replay_segments`` where the
    pipeline replays each segment from a start of its own, else ``replay_span``'s one."""
    from replay import pipeline

    shifted = _shifted(log)
    segments = getattr(pipeline, "replay_segments", None)
    if segments is not None and len(spans := segments(shifted)) > 1:
        return spans
    t0, t1, _ = replay_span(shifted)
    return [(t0, t1)]


def _loose_options(result: ReplayResult, config: ReplayConfig | None) -> Any:
    """The loose filter's options (``replay.loose.LooseOptions``): from the config when given,
    else read back from the solution's ``options`` note (its repr); None if neither works."""
    from replay.loose import LooseOptions

    if config is not None:
        return config.loose_options()
    loose = result.schemes.get("loose")
    text = loose.solution.notes.get("options", "") if loose is not None else ""
    try:
        call = ast.parse(text, mode="eval").body
        if not (isinstance(call, ast.Call) and getattr(call.func, "id", "") == "LooseOptions"):
            return None
        return LooseOptions(**{k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg})
    except (SyntaxError, ValueError, TypeError):
        return None


def gate_variances(result: ReplayResult) -> dict[str, FloatArray]:
    """Per measurement kind, the diagonal of the S the loose filter's gate used, (k, m): the
    update's S with the update's R swapped for the gate's, as the filter kept them per row
    (``replay.loose.Innovations.s_gate_diag``)."""
    loose = result.schemes.get("loose")
    d = loose.diagnostics if loose is not None else None
    if d is None:
        return {}
    return {kind: inn.s_gate_diag for kind, inn in d.innovations.items()}


def gate_threshold(innovation: FloatArray, probability: float) -> FloatArray:
    """Per epoch, the chi-square quantile at ``probability`` for the rows offered (the
    finite components of the innovation), (k,) float64."""
    innovation = np.asarray(innovation, float)
    rows = np.isfinite(innovation).sum(axis=1)
    # one quantile per number of rows (0 rows: none)
    quantile = np.concatenate(
        [[np.nan], chi_square.quantile(probability, np.arange(1, innovation.shape[1] + 1))]
    )
    return quantile[rows]


def _innovations(
    w: _Writer, key: str, s: SchemeResult, gate_s: dict[str, FloatArray], probability: float
) -> None:
    """Per kind, at its own epochs: the innovations with the update's and the gate's ±3σ,
    the NIS with the gate's threshold, and the rejections (every rejected epoch is written
    in each of them)."""
    d = s.diagnostics
    if d is None:
        return
    for kind, inn in d.innovations.items():
        scale = _INNOVATION_SCALE.get(kind, 1.0)
        unit = _INNOVATION_UNITS.get(kind, "")
        gate = gate_s.get(kind)
        rejected = ~np.asarray(inn.accepted, bool)
        innovation = scale * inn.innovation  # every axis in one pass
        update_band = 3.0 * scale * np.sqrt(inn.s_diag)
        gate_band = None if gate is None else 3.0 * scale * np.sqrt(gate)
        for i in range(innovation.shape[1]):
            axis = _INNOVATION_AXES[kind][i]
            path = f"/{key}/innovation/{kind}/{axis}"
            w.scalar(
                path,
                inn.t,
                innovation[:, i],
                f"{axis.split('_')[0]} {unit}",
                AXIS_COLORS[i % 3],
                keep=rejected,
            )
            w.band(
                (f"{path}/plus3sigma", f"{path}/minus3sigma"),
                inn.t,
                update_band[:, i],
                UPDATE_BAND,
                UPDATE_BAND_COLOR,
                1.5,
                keep=rejected,
            )
            if gate_band is not None:
                w.band(
                    (f"{path}/gate_plus3sigma", f"{path}/gate_minus3sigma"),
                    inn.t,
                    gate_band[:, i],
                    GATE_BAND,
                    GATE_BAND_COLOR,
                    1.0,
                    keep=rejected,
                )
        color = KIND_COLORS.get(kind, COLORS.get(key, (0, 0, 0)))
        w.scalar(f"/{key}/nis/{kind}", inn.t, inn.nis, f"NIS {kind}", color, keep=rejected)
        threshold = gate_threshold(inn.innovation, probability)
        w.scalar(
            f"/{key}/nis/{kind}/threshold",
            inn.t,
            threshold,
            f"gate {kind} (χ² {probability:g})",
            tuple(int(c * 0.6) for c in color),
            1.0,
            tolerance=0.0,
        )
        if rejected.any():
            w.scalar(
                f"/{key}/rejected/{kind}",
                inn.t[rejected],
                inn.nis[rejected],
                f"rejected {kind}",
                color,
                points=True,
                decimate=False,
            )


def _imu_gaps(segments: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The spans with no IMU samples between ``replay.pipeline.imu_segments``."""
    return [(a[1], b[0]) for a, b in itertools.pairwise(segments)]


def rejection_bursts(
    t: FloatArray, accepted: NDArray[np.bool_], min_run: int = BURST_MIN
) -> list[tuple[float, float, int]]:
    """Runs of at least ``min_run`` consecutive rejections among one kind's offered epochs:
    (first rejected time, last rejected time, count)."""
    rejected = ~np.asarray(accepted, bool)
    if not rejected.any():
        return []
    starts, ends = true_runs(rejected)
    return [
        (float(t[a]), float(t[b - 1]), int(b - a))
        for a, b in zip(starts, ends, strict=True)
        if b - a >= min_run
    ]


def _events(
    w: _Writer, result: ReplayResult, log: FlightLog, segments: list[tuple[float, float]]
) -> None:
    """/events, and the fix type; ``segments`` are the log's ``imu_segments``."""
    rr = w.rr
    times, texts, levels = [result.start_t], [f"start ({result.init.method})"], ["INFO"]

    def add(t: float, text: str, level: str) -> None:
        times.append(float(t))
        texts.append(text)
        levels.append(level)

    for a, b in result.gnss_gaps:
        add(a, f"GNSS gap begins ({b - a:.1f} s without a fix)", "WARN")
        add(b, "GNSS fix again", "INFO")
    for a, b in result.reference_unused:
        add(a, "reference attitude not used: its heading leaves the log's gyros", "WARN")
        add(b, "reference attitude used again", "INFO")
    for a, b in result.reference_unusable:
        add(a, "reference not usable: its position leaves the GNSS fixes", "WARN")
        add(b, "reference usable again", "INFO")
    if len(segments) > 1:
        replayed_spans = _replayed_spans(log)
        for i, (a, b) in enumerate(segments):
            replayed = any(a <= t0 + 1e-9 and b >= t1 - 1e-9 for t0, t1 in replayed_spans)
            add(
                a,
                f"IMU segment {i + 1} of {len(segments)}: {a:.1f}-{b:.1f} s"
                + (" (replayed)" if replayed else " (not replayed)"),
                "INFO",
            )
        for a, b in _imu_gaps(segments):
            add(a, f"IMU gap begins ({b - a:.1f} s without IMU samples)", "WARN")
            add(b, "IMU samples again", "INFO")
    for s in result.schemes.values():
        d = s.diagnostics
        if d is not None:
            for t in d.reset_t:
                add(
                    t,
                    f"{s.name}: reset to the receiver (a measurement gated out too long)",
                    "WARN",
                )
            for kind, inn in d.innovations.items():
                for a, b, n in rejection_bursts(inn.t, inn.accepted):
                    add(
                        a,
                        f"{s.name}: {kind} rejected {n} times in a row ({a:.1f}-{b:.1f} s)",
                        "WARN",
                    )
        verdict, reason_list = _verdict_of(s)
        if verdict:
            reasons = "; ".join(reason_list)
            add(
                result.start_t,
                f"{s.name}: {verdict}" + (f" ({reasons})" if reasons else ""),
                "INFO" if verdict == "consistent" else "WARN",
            )
    order = np.argsort(times, kind="stable")
    w.rec.send_columns(
        "/events",
        indexes=[_Times(np.asarray(times)[order])],
        columns=rr.TextLog.columns(
            text=[texts[i] for i in order], level=[levels[i] for i in order]
        ),
    )
    g = log.gnss
    w.scalar(
        "/gnss/fix",
        g.t,
        g.fix.astype(float),
        "fix type",
        COLORS["gnss"],
        1.0,
        breaks=False,
        tolerance=0.0,
    )


def _verdict_of(s) -> tuple[str | None, tuple[str, ...]]:
    """(value, reasons) of a scheme's ``replay.verdict.Verdict`` (or of a plain string)."""
    v = getattr(s, "verdict", None)
    if v is None:
        return None, ()
    if isinstance(v, str):
        return v, tuple(getattr(s, "verdict_reasons", ()) or ())
    return v.value, tuple(v.reasons)


def verdict_markdown(result: ReplayResult) -> str | None:
    """Each scheme's verdict and reasons as markdown, or None when the result has none."""
    parts = []
    for s in result.schemes.values():
        verdict, reasons = _verdict_of(s)
        if not verdict:
            continue
        parts.append(f"### {s.name}: **{verdict}**")
        parts += [f"- {reason}" for reason in reasons]
        parts.append("")
    return "\n".join(parts).strip() + "\n" if parts else None


def _verdicts(w: _Writer, result: ReplayResult) -> None:
    text = verdict_markdown(result)
    if text is not None:
        w.rec.log("/verdicts", w.rr.TextDocument(text, media_type="text/markdown"), static=True)


def _map_zoom(result: ReplayResult) -> float:
    """A web-map zoom level that frames the reference track in about 200 px (256-px tiles)."""
    nav = result.reference.nav
    ok = np.isfinite(nav.lat) & np.isfinite(nav.lon)
    if ok.sum() < 2:
        return 16.0
    lat = nav.lat[ok]
    span_m = max(
        float(np.ptp(lat)) * earth.A,
        float(np.ptp(nav.lon[ok])) * earth.A * float(np.cos(np.mean(lat))),
        50.0,
    )
    metres_per_px_at_zoom0 = 2 * np.pi * earth.A * float(np.cos(np.mean(lat))) / 256.0
    return float(np.clip(np.log2(metres_per_px_at_zoom0 * 200.0 / span_m), 1.0, 19.0))


def blueprint(result: ReplayResult, writer: _Writer | None = None) -> Any:
    """The layout: an overview (map, heights, errors), per-scheme error grids, the sensor
    estimates, the innovations, and the 3D tracks.

    With the ``writer`` that wrote the series, each plot's legend is placed in the corner its
    data leaves free (or hidden where the title names the only series).
    """
    import rerun as rr
    import rerun.blueprint as rrb

    full = rrb.TimeAxis(
        view_range=rr.TimeRange(
            start=rr.TimeRangeBoundary.infinite(), end=rr.TimeRangeBoundary.infinite()
        )
    )
    keys = list(result.schemes)
    outages = ["/outages/**"]

    def series(name: str, contents: list[str], fit: bool = False) -> rrb.TimeSeriesView:
        legend = writer.legend(contents) if writer is not None else None
        span = writer.value_range(contents) if fit and writer is not None else None
        axis_y = rrb.ScalarAxis(range=span, zoom_lock=False) if span is not None else None
        return rrb.TimeSeriesView(
            origin="/",
            contents=contents,
            name=name,
            axis_x=full,
            axis_y=axis_y,
            plot_legend=legend,
        )

    main = "loose" if "loose" in keys else keys[0]
    # the overview's height error: the filter (and smoother) with its bounds; the separate
    # scheme's metre-level noise would hide them (it has its own tab, and is in the table)
    filtered = [k for k in keys if k.startswith("loose")] or [main]
    overview_views = [
        rrb.MapView(origin="/map", name="Map: GNSS fixes and tracks", zoom=_map_zoom(result)),
        series(f"Height (m, {height_datum(result)})", ["/height/**"], fit=True),
        series(
            f"Height error (m): {' and '.join(filtered)}, ±3σ",
            [f"/{k}/error/height" for k in filtered] + [f"/{main}/error/height/**"] + outages,
        ),
        series("Horizontal error (m)", [f"/{k}/error/horizontal" for k in keys] + outages),
        rrb.TextLogView(origin="/events", name="Events"),
        series("GNSS fix type", ["/gnss/fix"]),
    ]
    if verdict_markdown(result) is not None:
        overview_views.append(rrb.TextDocumentView(origin="/verdicts", name="Verdicts"))
    overview = rrb.Grid(*overview_views, grid_columns=2, name="Overview")
    tabs = [overview]
    for k in keys:
        s = result.schemes[k]
        bands = {  # "±3σ" in a title only where the scheme has that sigma
            "position": _finite(s.solution.sigma_position_n),
            "velocity": _finite(s.solution.sigma_velocity_n),
            "attitude": _finite(s.sigma_attitude_n),
        }

        def title(what: str, unit: str, kind: str, k: str = k, bands: dict = bands) -> str:
            return f"{k}: {what} ({unit})" + (", ±3σ" if bands[kind] else "")

        views = [
            series(title(f"{a} error", "m", "position"), [f"/{k}/error/{a}/**", *outages])
            for a in ("north", "east", "down")
        ]
        views += [
            series(
                title(f"velocity {a} error", "m/s", "velocity"),
                [f"/{k}/error/velocity/{a}/**", *outages],
            )
            for a in "ned"
        ]
        views += [
            series(
                title(f"misalignment {a}", "deg", "attitude"),
                [f"/{k}/error/attitude/{a}/**", *outages],
            )
            for a in "ned"
        ]
        tabs.append(rrb.Grid(*views, grid_columns=3, name=f"Errors: {k}"))
    scheme = result.schemes.get(main)
    if scheme is not None and scheme.sensor_errors is not None:
        views = []
        for group, _, _, unit in _SENSOR_GROUPS:
            for axis in "xyz":
                views.append(
                    series(
                        f"{group} {axis} ({unit})",
                        [f"/{main}/sensor/{group}/{axis}/**", f"/truth/sensor/{group}/{axis}"],
                    )
                )
        views.append(
            series("baro error (m)", [f"/{main}/sensor/baro_error/**", "/truth/sensor/baro_error"])
        )
        tabs.append(rrb.Grid(*views, grid_columns=3, name="Sensor errors"))
    if scheme is not None and scheme.diagnostics is not None:
        # per kind: its innovations with both bands, and its NIS with the gate's threshold
        views = []
        for kind in scheme.diagnostics.innovations:
            unit = _INNOVATION_UNITS.get(kind, "")
            views.append(
                series(
                    f"{kind} innovation ({unit}): gate S and update S, ±3σ",
                    [f"/{main}/innovation/{kind}/**", *outages],
                )
            )
            views.append(
                series(
                    f"{kind} NIS, gate threshold, rejections",
                    [f"/{main}/nis/{kind}/**", f"/{main}/rejected/{kind}", *outages],
                )
            )
        tabs.append(rrb.Grid(*views, grid_columns=2, name="Innovations"))
    tabs.append(
        rrb.Spatial3DView(
            origin="/world",
            name="3D tracks (NED)",
            time_ranges=rr.VisibleTimeRange(
                TIMELINE,
                start=rr.TimeRangeBoundary.infinite(),
                end=rr.TimeRangeBoundary.cursor_relative(),
            ),
        )
    )
    if writer is not None and writer.rates:
        tabs.append(rrb.TextDocumentView(origin="/notes", name="Notes: series and rates"))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _full_rate(result: ReplayResult, config: ReplayConfig | None) -> bool:
    """Whether the result holds the solutions at full rate: ``config.full_rate`` when given,
    else what the result's ``judged on`` note says."""
    if config is not None:
        return bool(config.full_rate)
    return "full rate" in result.notes.get("judged on", "")


def notes_markdown(w: _Writer) -> str:
    """What ``/notes`` says: each series' source rate, rows written and how they were chosen."""

    def rate(hz: float) -> str:
        return f"{hz:.4g}" if np.isfinite(hz) and hz > 0 else "-"

    if w.max_hz is None:
        policy = "Full rate (`--full-rate`): every series at every sample it has."
    else:
        policy = (
            f"At most {w.max_hz:g} Hz (the judging grid): faster streams keep the min and the "
            f"max of each {MINMAX_BIN_STEPS / w.max_hz:g} s and every epoch the gate rejected; "
            f"slow series are written where they bend (±3σ bands within "
            f"{100 * BAND_TOLERANCE:g} % of their size, sensor estimates within "
            f"{100 * ESTIMATE_TOLERANCE:g} % of their 3σ, heights within "
            f"{100 * HEIGHT_TOLERANCE_M:g} cm, true sensor errors as their estimates, else "
            f"within {100 * TRUTH_TOLERANCE:g} % of their range, steps exactly). "
            "`--full-rate` writes every sample."
        )
    lines = [
        "### Series and their rates",
        "",
        policy,
        "",
        "| series | source (Hz) | rows | written |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| `{path}` | {rate(hz)} | {rows} | {how} |"
        for path, (hz, rows, how) in sorted(w.rates.items())
    ]
    return "\n".join(lines) + "\n"


def _notes(w: _Writer) -> None:
    w.rec.log(
        "/notes", w.rr.TextDocument(notes_markdown(w), media_type="text/markdown"), static=True
    )


def write_recording(
    result: ReplayResult,
    log: FlightLog,
    path: str | os.PathLike[str],
    recording_id: str,
    config: ReplayConfig | None = None,
) -> list[str]:
    """Write the recording of ``result`` to ``path`` (atomically); returns the entity paths of
    the time series written.

    Parameters
    ----------
    result : ReplayResult
    log : FlightLog
        The log as read (before the replay's latency shift and cut).
    path : path-like
    recording_id : str
        :func:`recording_id` of the log and the settings.
    config : ReplayConfig, optional
        The replay's configuration, for the gate's probability (the gate thresholds drawn
        with the NIS) and ``full_rate`` (every sample of every series; default: at most
        ``MAX_PLOT_HZ``, see the module's docstring). Without it, both are read back from
        the result's notes, else ``ReplayConfig``'s defaults.

    Raises
    ------
    OSError
        The file could not be written (a full disk: ``ENOSPC``); nothing is left at ``path``
        in place of what was there.
    """
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    segments = imu_segments(log) if log.imu is not None else []
    imu_gaps = _imu_gaps(segments)
    gaps = list(result.gnss_gaps) + imu_gaps
    w = _Writer(rec, np.asarray(gaps, float).reshape(-1, 2), _full_rate(result, config))
    options = _loose_options(result, config)
    probability = options.gate_probability if options is not None else ReplayConfig.gate_probability
    with _encoded_into(rec, path):
        rec.send_recording_name(Path(result.log).name or "insreplay")
        _tracks(w, result, log)
        _heights(w, result, log)
        _outages(w, result, imu_gaps)
        gate_s = gate_variances(result)
        for key, s in result.schemes.items():
            _errors(w, key, s)
            _sensors(w, key, s)
            _innovations(w, key, s, gate_s if key == "loose" else {}, probability)
        _sensor_truth(w, log, result)
        _events(w, result, log, segments)
        _verdicts(w, result)
        _notes(w)
        rec.send_blueprint(blueprint(result, w), make_active=True, make_default=True)
    return w.paths


#: how long the encoder may take to finish the stream, s (an hour's recording: well under 5 s)
FLUSH_TIMEOUT_S = 300.0

#: where this process reaches its own file descriptors by path (Linux), for rerun's file sink
_OWN_FDS = Path("/proc/self/fd")
#: the pipe between rerun's encoder and the file, bytes (1 MiB: Linux's limit for any user)
_PIPE_BYTES = 1 << 20


@contextlib.contextmanager
def _encoded_into(rec: Any, path: str | os.PathLike[str]) -> Iterator[None]:
    """Send to ``rec`` inside the block; the recording is then in ``path``, whole (atomically).

    rerun's own file sink encodes in a thread of its own as the chunks are sent, beside this
    one's Python (0.3 s of an hour's 0.8 s, measured), but it hangs for ever (in its flush, and
    when the stream is dropped) once a write fails, e.g. on a full disk. So it writes into a
    pipe (opened by its path under ``/proc/self/fd``), and a thread of ours writes what comes
    out into our own temporary file (:func:`atomic_output`), whose write raises the
    ``OSError``; after a failure the thread reads the pipe to its end, so that the encoder
    never waits on it. Where there is no such path to a pipe (or rerun cannot open it), the
    recording is encoded into memory (an hour's: about 60 MB) and written at the end.

    Raises
    ------
    OSError
        The file could not be written; nothing is left at ``path`` in place of what was
        there.
    """
    out = _pipe_sink(rec) if _OWN_FDS.is_dir() else None
    if out is None:
        stream = rec.binary_stream()
        try:
            yield
        finally:
            rec.disconnect()  # the encoder finishes the stream (its footer)
            # read once: reads part-way give streams that do not join
            data = stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
        with atomic_output(path) as f:
            f.write(data)
        return
    started = False
    try:
        with atomic_output(path) as f:
            failed: list[BaseException] = []
            writer = threading.Thread(
                target=_drain, args=(out, f, failed), name="recording_writer", daemon=True
            )
            writer.start()
            started = True
            try:
                yield
            finally:
                rec.disconnect()  # the encoder finishes the stream (its footer) and closes it
                writer.join(FLUSH_TIMEOUT_S)
            if writer.is_alive():  # rerun never closed its end of the pipe
                raise TimeoutError(f"rerun's encoder did not finish in {FLUSH_TIMEOUT_S:g} s")
            if failed:
                raise failed[0]
    finally:
        if not started:  # no reader: rerun's stream (its header only) ends, then the pipe
            rec.disconnect()
            os.close(out)


def _pipe_sink(rec: Any) -> int | None:
    """rerun's file sink of ``rec`` on a new pipe: the pipe's read end, or None (nothing left
    open) where rerun cannot open the pipe by its path."""
    import fcntl

    out, into = os.pipe()
    with contextlib.suppress(OSError, AttributeError):  # a smaller pipe only wakes more
        fcntl.fcntl(into, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
    try:
        rec.save(str(_OWN_FDS / str(into)))  # rerun opens a descriptor of its own
    except Exception:  # rerun's own error types: encode into memory instead
        os.close(out)
        return None
    finally:
        os.close(into)  # the pipe ends where rerun closes its descriptor
    return out


def _drain(out: int, f: BinaryIO, failed: list[BaseException]) -> None:
    """Write what comes out of the pipe ``out`` into ``f`` until the pipe ends; the first
    failure goes into ``failed``, and what comes after it is read and dropped."""
    try:
        while chunk := os.read(out, _PIPE_BYTES):
            if not failed:
                try:
                    f.write(chunk)
                except BaseException as exc:  # raised in the caller's thread
                    failed.append(exc)
    finally:
        os.close(out)
