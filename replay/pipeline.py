"""Replay the integration schemes on one log and judge them against the best reference it holds.

``replay_log(log, config)`` is a pure function of a :class:`FlightLog` and a
:class:`ReplayConfig` (both picklable, no global state), so that campaigns can spread it over
processes or a Dask cluster. It

1. picks the reference: the simulation **truth** when the log has it, otherwise the
   **autopilot's own estimate** (EKF3 / EKF2 / ATTITUDE, as the reader selected it), otherwise the
   **GNSS fixes** (no attitude, and nothing to compare with in outages);
2. finds the initial state at the first GNSS fix (``replay.initial``: ``truth``, as a real
   system would start, on a log with truth; else ``reference``, else ``align``; ``exact`` only on
   request, for debugging), with an initial uncertainty that matches how it was found;
3. puts the baro and GNSS heights on one datum (``replay.heights``);
4. runs each requested scheme (the loosely coupled filter, optionally with its RTS smoother, and
   the separate scheme) and judges each on one 10 Hz grid (``JUDGING_RATE_HZ``,
   ``replay.metrics.grid_rows``): per-axis errors and their RMS and maximum. The solutions are
   kept on that grid too, unless ``full_rate`` (every scheme at every IMU sample: the
   separate scheme's INS, and the loose filter's INS corrected at each epoch).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from replay import earth, heights
from replay.cluster import second_thread
from replay.error_model import ATT, POS, SENSORS, VEL, position_error_n
from replay.errors import ReplayError
from replay.flightlog import FIX_3D, FlightLog, GnssStream, NavStream, usable_epochs
from replay.formats.common import lever_arm_from_params
from replay.gnss_noise import MODES as GNSS_ACCURACY_MODES
from replay.imu_health import (
    FAULT_ACCEL_SIGMA_MPS2,
    FAULT_GYRO_SIGMA_RADPS,
    STUCK_RESOLUTION,
    ImuHealth,
    imu_health,
)
from replay.initial import METHODS as INIT_METHODS
from replay.initial import InitReport, initial_state, start_from_truth, start_rng
from replay.loose import (
    CLIPPED_ACCEL_SIGMA_MPS2,
    Diagnostics,
    InitialUncertainty,
    LooseOptions,
    LooseResult,
    Shocks,
    run_loose,
)
from replay.magnetic import MODES as MAG_MODES
from replay.magnetic import MagInput, field_problem, mag_input
from replay.metrics import StateErrors, grid_rows, scalar_errors, state_errors
from replay.plausibility import despiked
from replay.reference_check import (
    PositionCheck,
    check_heading,
    check_position,
    without_attitude,
    without_spans,
)
from replay.separate import SeparateOptions, StartSigma, baro_sigma, receiver_filter, run_separate
from replay.solution import Solution
from replay.specs import PRESETS, SensorSpec, SpecSource, load_spec
from replay.strapdown import (
    FAST_RATE_RADPS,
    MAX_STEP_ANGLE_RAD,
    NavState,
    fast_steps,
)
from replay.timebase import inside_spans, merge_spans, shifted
from replay.verdict import Verdict, verdict_of
from replay.warmup import SEPARATE_KERNELS, await_ahead

FloatArray = NDArray[np.float64]
SCHEMES = ("loose", "separate")
JUDGING_RATE_HZ = 10.0  #: every scheme is judged on one grid at this rate
ACCURACY_KEYS = ("horizontal_m", "height_m", "velocity_mps", "attitude_deg")
#: floors of the initial uncertainty when starting from truth (a filter needs some P)
_FLOOR = InitialUncertainty(0.01, 0.01, 0.01, 1e-4, 1e-3)


@dataclass(frozen=True)
class ReplayConfig:
    """What to run on a log.

    Attributes
    ----------
    schemes : tuple of {"loose", "separate"}
    height_source : {"baro", "gnss"}
        Both schemes' height aiding.
    restart_hz : float
        The separate scheme's restart rate, Hz.
    receiver_kf : bool
        The separate scheme's Kalman filter in the receiver path.
    baro_during_outage : bool
        The separate scheme also restarts its height from the baro in GNSS outages (not the
        paper's; ``SeparateOptions.baro_during_outage``).
    smooth : bool
        Also run the RTS smoother after the loose filter.
    init : {"truth", "exact", "reference", "align"} or None
        None: truth if the log has it (a start as a real system's, ``replay.initial``), else
        the autopilot's estimate, else align. ``exact`` (the true state) is for debugging.
    spec : SensorSpec
        The sensor models the schemes believe (Q and R).
    gate_probability, coloured_noise, update_interval_s, lever_arm_b
        The loose filter's options (``replay.loose.LooseOptions``).
    imu_noise : {"spec", "log"}
        The IMU white noise the filter believes: the spec's, or raised to what the log's samples
        show (``replay.imu_noise``; for logged flight-controller IMUs with vibration).
    gnss_accuracy : {"spec", "log", "max"}
        How the receiver's reported accuracy and the spec's sigma combine
        (``replay.gnss_noise``).
    lever_arm_source : str
        Where ``lever_arm_b`` came from (the log's parameters, or the user), for the notes.
    reference : {"truth", "autopilot", "gnss", "none"} or None
        What the schemes are judged against (None: the best the log has).
    mag : {"auto", "on", "off"}
        The loose filter's magnetometer update (``replay.magnetic``); auto: when the log has a
        magnetometer.
    full_rate : bool
        Keep the solutions at every IMU sample (default: the judging grid): the separate
        scheme's, and the loose filter's INS between its epochs (its sigmas held from the last
        epoch). The smoother's stays at the filter's epochs.
    parallel : bool
        Run the separate scheme in a second thread beside the loose filter, and the smoother
        there beside the judging of the filter, its gains a block ahead in a third
        (``replay.smoother.backward_pass``), where two CPUs are free (the results are the
        same either way).
    """

    schemes: tuple[str, ...] = SCHEMES
    height_source: str = "baro"
    restart_hz: float = 10.0
    receiver_kf: bool = False
    baro_during_outage: bool = False
    smooth: bool = False
    init: str | None = None
    spec: SensorSpec = field(default_factory=lambda: load_spec("vn100"))
    gate_probability: float = 0.999
    coloured_noise: str = "inflate"
    update_interval_s: float = 0.1
    lever_arm_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_noise: str = "spec"
    gnss_accuracy: str = "max"
    lever_arm_source: str = ""
    mag: str = "auto"
    reference: str | None = None
    full_rate: bool = False
    parallel: bool = True

    def loose_options(self) -> LooseOptions:
        """The loose filter's options this configuration makes."""
        return LooseOptions(
            height_source=self.height_source,
            coloured_noise=self.coloured_noise,
            gate_probability=self.gate_probability,
            update_interval_s=self.update_interval_s,
            lever_arm_b=self.lever_arm_b,
            gnss_accuracy=self.gnss_accuracy,
        )

    @classmethod
    def for_log(
        cls, log: FlightLog, spec: SpecSource | SensorSpec | None = None, **overrides: object
    ) -> ReplayConfig:
        """Every default the ``insreplay`` command uses, for this log, with ``overrides``.

        - ``spec``: the one the log names (a synthesized log), else ``mems`` (a flight
          controller's); a name, a TOML path or a SensorSpec;
        - ``imu_noise``: ``spec`` when the log names its spec, else ``log`` (the measured noise);
        - ``height_source``: ``baro`` when the log has a barometer, else ``gnss``;
        - ``lever_arm_b``: the log's ``GPS_POS1_* - INS_POS1_*`` when it sets them, else none.

        Overrides given as None are left at the default.
        """
        given = {k: v for k, v in overrides.items() if v is not None}
        named = str(log.metadata.get("spec", ""))
        if spec is None:
            spec = named if named in PRESETS else "mems"
        given.setdefault("imu_noise", "spec" if named in PRESETS else "log")
        given.setdefault("height_source", "baro" if log.baro is not None else "gnss")
        if "lever_arm_b" in given:
            given.setdefault("lever_arm_source", "given")
        else:
            arm, how = lever_arm_from_params(log.metadata.get("params") or {})
            if arm is not None:
                given["lever_arm_b"], given["lever_arm_source"] = arm, f"the log's {how}"
        return cls(spec=spec if isinstance(spec, SensorSpec) else load_spec(spec), **given)

    def __post_init__(self) -> None:
        unknown = [s for s in self.schemes if s not in SCHEMES]
        if unknown or not self.schemes:
            raise ValueError(f"schemes must be among {SCHEMES}, got {self.schemes}")
        if self.height_source not in ("baro", "gnss"):
            raise ValueError("height_source must be 'baro' or 'gnss'")
        if self.init is not None and self.init not in INIT_METHODS:
            raise ValueError(f"init must be one of {INIT_METHODS}")
        if not self.restart_hz > 0:
            raise ValueError("restart_hz must be positive")
        if self.imu_noise not in ("spec", "log"):
            raise ValueError("imu_noise must be 'spec' or 'log'")
        if self.mag not in MAG_MODES:
            raise ValueError(f"mag must be one of {MAG_MODES}")
        if self.gnss_accuracy not in GNSS_ACCURACY_MODES:
            raise ValueError(f"gnss_accuracy must be one of {GNSS_ACCURACY_MODES}")


@dataclass(frozen=True)
class Reference:
    """What the schemes are judged against: ``kind`` is "truth", "autopilot" or "gnss".

    ``at_own_times``: judged only at the reference's own sample times (the solution's row
    nearest each, carried to it by the solution's velocity), never interpolated between them:
    held-back GNSS fixes.
    """

    kind: str
    label: str
    nav: NavStream
    at_own_times: bool = False


#: against a GNSS reference the schemes lose GNSS for the last HOLD_BACK_S of every
#: HOLD_BACK_PERIOD_S (an artificial outage) and are judged on the fixes they did not see
HOLD_BACK_S, HOLD_BACK_PERIOD_S = 1.0, 10.0


def fixes_as_nav(g: GnssStream, index: NDArray[np.int64]) -> NavStream:
    """The fixes ``index`` of a GNSS stream as a NavStream without attitude."""
    return NavStream(
        t=g.t[index],
        lat=g.lat[index],
        lon=g.lon[index],
        height_m=g.height_m[index],
        velocity_n=g.velocity_n[index],
        quat_nb=np.full((index.size, 4), np.nan),
        height_datum=g.height_datum,
    )


def hold_back_fixes(
    log: FlightLog, hold_s: float = HOLD_BACK_S, period_s: float = HOLD_BACK_PERIOD_S
) -> tuple[FlightLog, Reference]:
    """The log with the usable fixes of the last ``hold_s`` of every ``period_s`` taken from
    the schemes (fix type set to no fix), and those fixes as the reference, judged at their
    own times.

    Why blocks, not single fixes: a receiver's error is correlated from fix to fix (tens of
    seconds), so a scheme restarted on the fix 0.1 s before a held-back one would look as good
    as the receiver is smooth. Over a held-back block the schemes coast on their INS; the
    errors are then what they drift from the receiver's track in up to ``hold_s``, a figure of
    the schemes' own, not the receiver's accuracy (which a GNSS reference cannot give).
    """
    g = log.gnss
    usable = usable_epochs(g)
    t0 = g.t[usable][0] if usable.any() else 0.0
    phase = np.mod(g.t - t0, period_s)
    held_mask = usable & (phase >= period_s - hold_s - 1e-9)
    held = np.nonzero(held_mask)[0]
    fix = g.fix.copy()
    fix[held] = 0
    nav = fixes_as_nav(g, held)
    label = (
        f"GNSS fixes held back from the schemes: the last {hold_s:g} s of every {period_s:g} s "
        f"({held.size} of {int(usable.sum())} fixes); errors are drift from the receiver's "
        "track while coasting, not the receiver's accuracy; no attitude"
    )
    schemes_log = dataclasses.replace(log, gnss=dataclasses.replace(g, fix=fix))
    return schemes_log, Reference("gnss", label, nav, at_own_times=True)


@dataclass(frozen=True)
class Accuracy:
    """RMS and maximum of ``ACCURACY_KEYS`` (m, m, m/s, deg) over the samples with a reference
    value (NaN when there is none, e.g. attitude against GNSS)."""

    rms: dict[str, float]
    max: dict[str, float]
    samples: int


@dataclass(frozen=True)
class SchemeResult:
    """One scheme's solution and how good it is.

    Attributes
    ----------
    key : str
        A path-safe name: ``loose``, ``loose_smoothed``, ``separate``.
    name : str
        The scheme with its options, e.g. ``loose/baro``, ``separate/baro/10Hz``.
    solution : Solution
    sigma_attitude_n : (n, 3) float64 or None
        1-sigma of the misalignment, rad (the loose filter and smoother).
    sensor_errors, sigma_sensor_errors : (n, 13) float64 or None
        Estimated accel bias, accel drift (m/s^2), gyro bias, gyro drift (rad/s), baro error (m)
        and their 1-sigma.
    diagnostics : Diagnostics or None
        The loose filter's innovations, NIS, gating and per-epoch sigmas.
    errors : StateErrors
        Against the reference, on the solution's times.
    accuracy : Accuracy
        On the judging grid's rows.
    judged : (n,) bool
        The solution's rows on the judging grid (all of them unless ``full_rate``).
    verdict : Verdict or None
        ``consistent``, ``overconfident``, ``underconfident``, ``diverged`` or ``unjudged``,
        from the scheme's own statistics (``replay.verdict``).
    """

    key: str
    name: str
    solution: Solution
    sigma_attitude_n: FloatArray | None
    sensor_errors: FloatArray | None
    sigma_sensor_errors: FloatArray | None
    diagnostics: Diagnostics | None
    errors: StateErrors
    accuracy: Accuracy
    judged: NDArray[np.bool_]
    verdict: Verdict | None = None


@dataclass(frozen=True)
class ReplayResult:
    """Everything one replay of one log produced."""

    log: str
    reference: Reference
    init: InitReport
    start_t: float
    schemes: dict[str, SchemeResult]
    gnss_gaps: list[tuple[float, float]]
    notes: dict[str, str]
    baro_offset_m: float | None = None
    gnss_height_offset_m: float = 0.0
    #: spans (s) where the reference's attitude is not used: its heading leaves the log's gyros
    #: (``replay.reference_check``)
    reference_unused: list[tuple[float, float]] = field(default_factory=list)
    #: spans (s) where the reference is not used at all: its position leaves the receiver's
    #: track (``replay.reference_check.check_position``)
    reference_unusable: list[tuple[float, float]] = field(default_factory=list)


REFERENCE_KINDS = ("truth", "autopilot", "gnss", "none")


def _autopilot_reference(log: FlightLog) -> Reference | None:
    """The autopilot's estimate as the reader left it (blank before its alignment / GNSS use,
    the AHRS trim put back), with heights withheld on a datum not tied to the INS's; None when
    it has no valid attitude."""
    ref = log.reference
    if ref is None or not ref.t.size or not np.isfinite(ref.quat_nb).all(axis=1).any():
        return None
    meta = log.metadata
    selected = meta.get("selected", {})
    source = selected.get("reference", "") if isinstance(selected, dict) else ""
    label = "autopilot estimate" + (f" ({source})" if source else "")
    if meta.get("reference_height_datum") in ("relative", "unknown"):
        ref = dataclasses.replace(ref, height_m=np.full(ref.t.size, np.nan))
        label += "; heights not compared: " + str(meta.get("reference_height_note", "untied"))
    if not np.isfinite(ref.lat).any():
        label += "; attitude only (no valid position)"
    return Reference("autopilot", label, ref)


def _gnss_reference(log: FlightLog) -> Reference:
    nav = fixes_as_nav(log.gnss, np.nonzero(usable_epochs(log.gnss))[0])
    return Reference("gnss", "GNSS fixes (no attitude; outages not compared)", nav)


def choose_reference(log: FlightLog, requested: str | None = None) -> Reference:
    """Truth, else the autopilot's estimate (where it is valid: attitude alone is enough),
    else the GNSS fixes; or the ``requested`` kind (``REFERENCE_KINDS``; ``none``: nothing
    is judged).

    Raises
    ------
    ReplayError
        The requested reference is not in the log, or there is none at all.
    """
    if requested not in (None, *REFERENCE_KINDS):
        raise ReplayError(f"reference must be one of {', '.join(REFERENCE_KINDS)}")
    if requested == "none":
        empty = NavStream(*(np.zeros((0, k)) if k else np.zeros(0) for k in (0, 0, 0, 0, 3, 4)))
        return Reference("none", "none (nothing judged, as asked)", empty)
    has_truth = log.truth is not None and log.truth.t.size > 0
    if requested in (None, "truth") and has_truth:
        return Reference("truth", "simulation truth", log.truth)
    if requested == "truth":
        raise ReplayError("--reference truth: the log has no truth")
    if requested in (None, "autopilot"):
        ref = _autopilot_reference(log)
        if ref is not None:
            return ref
        if requested == "autopilot":
            raise ReplayError("--reference autopilot: the log has no valid autopilot estimate")
    if log.gnss is None or not usable_epochs(log.gnss).any():
        raise ReplayError("no reference at all: no truth, no autopilot estimate and no GNSS")
    return _gnss_reference(log)


def choose_init(log: FlightLog, requested: str | None) -> str:
    """The initialisation method: the requested one, or the best the log allows."""
    if requested is not None:
        return requested
    if log.truth is not None and log.truth.t.size:
        return "truth"
    ref = log.reference
    if (
        ref is not None
        and np.isfinite(ref.quat_nb).all(axis=1).any()
        and np.isfinite(ref.lat).any()
        and np.isfinite(ref.velocity_n).all(axis=1).any()
    ):
        return "reference"
    return "align"


def gnss_gaps(log: FlightLog, min_gap_s: float = 1.0) -> list[tuple[float, float]]:
    """Spans without a usable GNSS fix longer than ``min_gap_s`` (outages and no-fix periods),
    including one before the first fix, as (start, end) seconds."""
    g = log.gnss
    if g is None:
        return []
    t_fix = g.t[g.fix >= FIX_3D]
    if t_fix.size == 0:
        return [(float(g.t[0]), float(g.t[-1]))] if g.t.size else []
    nominal = float(np.median(np.diff(t_fix))) if t_fix.size > 2 else 1.0
    limit = max(min_gap_s, 3.0 * nominal)
    k = np.nonzero(np.diff(t_fix) > limit)[0]
    gaps = [(float(t_fix[i]), float(t_fix[i + 1])) for i in k]
    t_start = min(float(g.t[0]), float(log.imu.t[0]) if log.imu is not None else np.inf)
    if t_fix[0] - t_start > limit:
        gaps.insert(0, (t_start, float(t_fix[0])))
    return gaps


def imu_segments(log: FlightLog, min_gap_s: float = 1.0) -> list[tuple[float, float]]:
    """Stretches of continuous IMU data, split where samples stop for longer than
    ``max(min_gap_s, 20 x the median interval)`` (e.g. logging paused while disarmed)."""
    t = log.imu.t
    if t.size < 2:
        return []
    limit = max(min_gap_s, 20.0 * float(np.median(np.diff(t))))
    cuts = np.nonzero(np.diff(t) > limit)[0]
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [t.size - 1]])
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=True)]


#: left out of the figures on each side of a sample too fast to integrate (strapdown.too_fast), s
FAST_MARGIN_S = 0.5


def fast_rotation(imu) -> tuple[list[tuple[float, float]], float] | None:
    """The spans where the body turns too fast for the log's IMU (``strapdown.too_fast``)
    (widened by ``FAST_MARGIN_S``, merged) and the largest rotation in one sample (deg); None if
    none."""
    fast, angle = fast_steps(imu.t, imu.gyro_b)
    if not fast.any():
        return None
    per_sample = float(np.degrees(np.max(angle[fast])))
    t = imu.t[fast]
    return merge_spans(t - FAST_MARGIN_S, t + FAST_MARGIN_S), per_sample


#: verdicts from best to worst (a merged result takes its worst segment's)
VERDICT_ORDER = ("unjudged", "consistent", "underconfident", "overconfident", "diverged")
#: the shortest IMU stretch replayed as a segment of its own, s
MIN_SEGMENT_S = 10.0


def replay_segments(log: FlightLog) -> list[tuple[float, float]]:
    """The IMU stretches to replay each from a start of its own: those between gaps too long
    to bridge (``imu_segments``; shorter gaps the filter propagates through, its covariance
    growing) with at least ``MIN_SEGMENT_S`` under GNSS fix."""
    g = log.gnss
    t_fix = g.t[usable_epochs(g)] if g is not None else np.zeros(0)

    def covered(a: float, b: float) -> float:  # time under fix inside the stretch
        inside = t_fix[(t_fix >= a) & (t_fix <= b)]
        return float(inside[-1] - inside[0]) if inside.size > 1 else 0.0

    return [(a, b) for a, b in imu_segments(log) if covered(a, b) >= MIN_SEGMENT_S]


def _cat(parts: list) -> FloatArray | None:
    return None if any(p is None for p in parts) else np.concatenate(parts)


def _merge_diagnostics(parts: list[Diagnostics | None]) -> Diagnostics | None:
    """One scheme's diagnostics over several segments, end to end (no smoother nodes)."""
    if any(d is None for d in parts):
        return None
    kinds = {k for d in parts for k in d.innovations}
    innovations = {}
    for kind in sorted(kinds):
        got = [d.innovations[kind] for d in parts if kind in d.innovations]
        innovations[kind] = type(got[0])(
            *(np.concatenate([getattr(i, f) for i in got]) for f in got[0].__dataclass_fields__)
        )
    rejected: dict[str, int] = {}
    for d in parts:
        for k, v in d.rejected.items():
            rejected[k] = rejected.get(k, 0) + v
    width = max(d.sigma.shape[1] for d in parts)
    sigma = np.concatenate(
        [
            np.pad(d.sigma, ((0, 0), (0, width - d.sigma.shape[1])), constant_values=np.nan)
            for d in parts
        ]
    )
    iron = [d.mag_hard_iron for d in parts]
    return Diagnostics(
        np.concatenate([d.t for d in parts]),
        sigma,
        np.concatenate([d.sensor_errors for d in parts]),
        innovations,
        rejected,
        sum(d.resets for d in parts),
        np.concatenate([d.solution_rows for d in parts]),
        None,
        None if any(i is None for i in iron) else np.concatenate(iron),
        np.concatenate([d.reset_t for d in parts]),
    )


def _merge_scheme(parts: list[SchemeResult]) -> SchemeResult:
    """One scheme's results over several segments, end to end, judged over all of them."""
    sols = [p.solution for p in parts]
    navs = [s.nav for s in sols]
    nav = NavStream(
        t=np.concatenate([n.t for n in navs]),
        lat=np.concatenate([n.lat for n in navs]),
        lon=np.concatenate([n.lon for n in navs]),
        height_m=np.concatenate([n.height_m for n in navs]),
        velocity_n=np.concatenate([n.velocity_n for n in navs]),
        quat_nb=np.concatenate([n.quat_nb for n in navs]),
        height_datum=navs[0].height_datum,
    )
    solution = Solution(
        sols[0].scheme,
        nav,
        np.concatenate([s.sigma_position_n for s in sols]),
        np.concatenate([s.sigma_velocity_n for s in sols]),
        dict(sols[0].notes),
    )
    errs = [p.errors for p in parts]
    errors = StateErrors(
        *(np.concatenate([getattr(e, f) for e in errs]) for f in StateErrors.__dataclass_fields__)
    )
    judged = np.concatenate([p.judged for p in parts])
    verdicts = [p.verdict for p in parts if p.verdict is not None]
    worst = None
    if verdicts:  # the worst segment's, with each segment's reasons
        worst_v = max(verdicts, key=lambda v: VERDICT_ORDER.index(v.value))
        reasons = tuple(
            f"segment {i + 1}: {v.value}" + (f" ({'; '.join(v.reasons)})" if v.reasons else "")
            for i, v in enumerate(verdicts)
        )
        if all((v.value, v.reasons) == (worst_v.value, worst_v.reasons) for v in verdicts):
            reasons = worst_v.reasons  # the same in every segment: said once
        worst = dataclasses.replace(worst_v, reasons=reasons)
    return SchemeResult(
        parts[0].key,
        parts[0].name,
        solution,
        _cat([p.sigma_attitude_n for p in parts]),
        _cat([p.sensor_errors for p in parts]),
        _cat([p.sigma_sensor_errors for p in parts]),
        _merge_diagnostics([p.diagnostics for p in parts]),
        errors,
        accuracy(errors, judged),
        judged,
        worst,
    )


def merge_segments(results: list[ReplayResult], failed: list[str]) -> ReplayResult:
    """Replays of consecutive IMU segments as one result: the schemes end to end, judged over
    all segments, the first segment's start and reference; the notes list the segments."""
    # judged against one kind of reference: the one of the segment with the most samples
    longest = max(
        results, key=lambda r: max((s.accuracy.samples for s in r.schemes.values()), default=0)
    )
    failed = failed + [
        f"{r.start_t:.1f} s on (its reference is {r.reference.kind}, the others' "
        f"{longest.reference.kind})"
        for r in results
        if r.reference.kind != longest.reference.kind
    ]
    results = [r for r in results if r.reference.kind == longest.reference.kind]
    first = results[0]
    keys = [k for k in first.schemes if all(k in r.schemes for r in results)]
    schemes = {k: _merge_scheme([r.schemes[k] for r in results]) for k in keys}
    notes = dict(first.notes)
    spans = [
        f"{r.schemes[keys[0]].solution.nav.t[0]:.1f}-{r.schemes[keys[0]].solution.nav.t[-1]:.1f} s"
        f" (start: {r.init.method})"
        for r in results
        if keys
    ]
    notes["segments"] = (
        f"{len(results)} IMU segments, each replayed from a start of its own (IMU gaps too long "
        f"to bridge): " + ", ".join(spans)
    )
    if failed:
        notes["segments not replayed"] = "; ".join(failed)
    for r in results[1:]:
        for k, v in r.notes.items():
            if k not in notes:
                notes[k] = v
    return dataclasses.replace(
        first,
        reference=longest.reference,
        schemes=schemes,
        notes=notes,
        gnss_gaps=[g for r in results for g in r.gnss_gaps],
        reference_unused=[u for r in results for u in r.reference_unused],
        reference_unusable=[u for r in results for u in r.reference_unusable],
    )


def replay_span(log: FlightLog) -> tuple[float, float, str]:
    """The IMU stretch to replay: the whole log, or at IMU gaps the stretch with the most time
    under GNSS fix (strapdown integration cannot bridge a gap in the IMU data)."""
    segments = imu_segments(log)
    if len(segments) <= 1:
        return (*segments[0], "") if segments else (0.0, 0.0, "")
    g = log.gnss
    t_fix = g.t[g.fix >= FIX_3D] if g is not None else np.zeros(0)

    def fixed_time(span: tuple[float, float]) -> float:
        inside = t_fix[(t_fix >= span[0]) & (t_fix <= span[1])]
        return float(inside[-1] - inside[0]) if inside.size > 1 else 0.0

    best = max(segments, key=fixed_time)
    gaps = ", ".join(f"{a[1]:.1f}-{b[0]:.1f} s" for a, b in itertools.pairwise(segments))
    return (
        best[0],
        best[1],
        f"IMU data stops at {gaps}: replayed {best[0]:.1f}-{best[1]:.1f} s, the longest stretch "
        "under GNSS fix",
    )


def accuracy(err: StateErrors, rows: NDArray[np.bool_] | None = None) -> Accuracy:
    """RMS and maximum of horizontal position, height, velocity and attitude errors (over
    ``rows``, default all)."""
    e = scalar_errors(err)
    values = {key: np.abs(getattr(e, key)) for key in ACCURACY_KEYS}
    if rows is not None:
        values = {key: x[rows] for key, x in values.items()}
    rms, mx = {}, {}
    for key, x in values.items():
        x = x[np.isfinite(x)]
        rms[key] = float(np.sqrt(np.mean(x**2))) if x.size else math.nan
        mx[key] = float(np.max(x)) if x.size else math.nan
    return Accuracy(rms, mx, int(np.isfinite(values["horizontal_m"]).sum()))


def _on_datum(nav: NavStream, datum: str, undulation_m: float | None) -> NavStream | None:
    """``nav`` with heights on ``datum`` (None when the undulation to convert is unknown)."""
    if nav.height_datum == datum:
        return nav
    if undulation_m is None:
        return None
    sign = 1.0 if datum == "ellipsoid" else -1.0  # MSL -> ellipsoid adds the undulation
    return NavStream(
        t=nav.t,
        lat=nav.lat,
        lon=nav.lon,
        height_m=nav.height_m + sign * undulation_m,
        velocity_n=nav.velocity_n,
        quat_nb=nav.quat_nb,
        height_datum=datum,
    )


def _errors(nav: NavStream, reference: Reference, undulation_m: float | None) -> StateErrors:
    """Errors against the reference; heights NaN when the datums cannot be reconciled."""
    if reference.at_own_times:
        return _errors_at_reference_times(nav, reference, undulation_m)
    ref = _on_datum(reference.nav, nav.height_datum, undulation_m)
    if ref is None:
        ref = NavStream(
            t=reference.nav.t,
            lat=reference.nav.lat,
            lon=reference.nav.lon,
            height_m=np.full(reference.nav.t.size, np.nan),
            velocity_n=reference.nav.velocity_n,
            quat_nb=reference.nav.quat_nb,
            height_datum=nav.height_datum,
        )
    return state_errors(nav, ref)


def _errors_at_reference_times(
    nav: NavStream, reference: Reference, undulation_m: float | None
) -> StateErrors:
    """Errors at the solution rows nearest each reference sample (within 0.5 s), the solution
    carried to the sample's time by its own velocity; NaN at every other row."""
    ref = _on_datum(reference.nav, nav.height_datum, undulation_m)
    n = nav.t.size
    nan3 = np.full((n, 3), np.nan)
    position, velocity = nan3.copy(), nan3.copy()
    if ref is None or n == 0 or reference.nav.t.size == 0:
        return StateErrors(nav.t, position, velocity, nan3.copy())
    k = np.clip(np.searchsorted(nav.t, ref.t), 1, n - 1)
    k = np.where(np.abs(nav.t[k - 1] - ref.t) < np.abs(nav.t[k] - ref.t), k - 1, k)
    near = np.abs(nav.t[k] - ref.t) <= 0.5
    k, rt = k[near], ref.rows(near)
    dt = rt.t - nav.t[k]
    moved = nav.rows(k)
    r_m, r_n = earth.radii(moved.lat)
    v = moved.velocity_n
    lat = moved.lat + v[:, 0] * dt / (r_m + moved.height_m)
    lon = moved.lon + v[:, 1] * dt / ((r_n + moved.height_m) * np.cos(moved.lat))
    h = moved.height_m - v[:, 2] * dt
    position[k] = position_error_n(lat, lon, h, rt.lat, rt.lon, rt.height_m)
    velocity[k] = v - rt.velocity_n
    return StateErrors(nav.t, position, velocity, nan3.copy())


def _uncertainty(report: InitReport, config: ReplayConfig) -> InitialUncertainty:
    """The filter's initial 1-sigma, matching how the start was found (an aligned start takes
    its height from the GNSS fix: at least the spec's GNSS position sigma)."""
    sigma_h = report.sigma_position_m if report.sigma_height_m is None else report.sigma_height_m
    if report.method == "align":
        sigma_h = max(sigma_h, config.spec.gnss.position_sigma_m)
    return InitialUncertainty(
        max(report.sigma_position_m, _FLOOR.position_ne_m),
        max(sigma_h, _FLOOR.height_m),
        max(report.sigma_velocity_mps, _FLOOR.velocity_mps),
        max(report.sigma_tilt_rad, _FLOOR.tilt_rad),
        max(report.sigma_heading_rad, _FLOOR.heading_rad),
        None
        if report.sigma_velocity_down_mps is None
        else max(report.sigma_velocity_down_mps, _FLOOR.velocity_mps),
    )


def _start(
    log: FlightLog, config: ReplayConfig, undulation_m: float, baro_offset_m: float
) -> tuple[NavState, InitReport]:
    """(NavState, InitReport): the requested method, or by default the best that works here
    (truth, then the autopilot's estimate, then align: e.g. an estimate that starts late;
    ``exact`` is never a fallback)."""
    if config.init is not None:
        methods = [config.init]
    else:
        first = choose_init(log, None)
        methods = [m for m in INIT_METHODS[INIT_METHODS.index(first) :] if m != "exact"]
    failures = []
    for method in methods:
        try:
            if method == "truth":
                return start_from_truth(
                    log,
                    config.spec,
                    config.height_source,
                    start_rng(log),
                    undulation_m=undulation_m,
                    baro_offset_m=baro_offset_m,
                    gnss_accuracy=config.gnss_accuracy,
                )
            return initial_state(log, method, undulation_m=undulation_m)
        except ValueError as exc:
            failures.append(f"{method}: {exc}")
    raise ReplayError("no initial state: " + "; ".join(failures))


def replay_log(
    log: FlightLog,
    config: ReplayConfig | None = None,
    name: str = "",
    beside: Callable[[], object] | None = None,
) -> ReplayResult:
    """Run the configured schemes on ``log`` and judge them against its reference.

    ``beside``, where given, is called in the second thread once the separate scheme is done
    there, while the loose filter's kernel still runs (where two CPUs are free; else not at
    all); what it returns or raises is ignored. The command line imports the writers'
    libraries there.

    Raises
    ------
    ReplayError
        The log lacks what the configuration needs (a stream, a fix, a reference for the init).
    """
    config = config or ReplayConfig()
    if log.imu is None or log.gnss is None or not np.any(log.gnss.fix >= FIX_3D):
        raise ReplayError("replaying needs an IMU and at least one GNSS fix")
    notes: dict[str, str] = {}
    skipped = log.metadata.get("skipped") or {}
    if skipped:
        from replay.formats.common import describe_skipped

        notes["skipped records"] = describe_skipped(skipped)
    if repeats := log.metadata.get("gnss_repeats"):
        notes["gnss repeats"] = str(repeats)
    if config.imu_noise == "log":
        from replay.imu_noise import estimate_imu_noise, with_log_noise

        spec, notes["imu noise"] = with_log_noise(config.spec, estimate_imu_noise(log.imu))
        config = dataclasses.replace(config, spec=spec)
    health = imu_health(log.imu, config.spec.imu)  # on the samples as logged
    imu, shocks = health.repaired(log.imu)
    if health.unjudged:
        notes["imu stuck check"] = (
            f"not made on {', '.join(health.unjudged)}: their readings repeat by chance (most "
            "consecutive readings equal, or a typical step under "
            f"{STUCK_RESOLUTION:g} quanta: quantized about as coarsely as their noise)"
        )
    if health:
        log = dataclasses.replace(log, imu=imu)
        notes["imu faults"] = (
            f"{health.text()}, against the spec's full scale (+-{config.spec.imu.accel.range:.4g}"
            f" m/s^2, +-{math.degrees(config.spec.imu.gyro.range):.4g} deg/s) and its noise "
            "(replay.imu_health): saturated readings replaced by their neighbours' "
            "interpolation; the loose filter takes the faulty samples' increments as uncertain "
            "by the reading's difference from it, and at least "
            f"{FAULT_ACCEL_SIGMA_MPS2:g} m/s^2 (accelerometer) or "
            f"{math.degrees(FAULT_GYRO_SIGMA_RADPS):g} deg/s (gyro) a sample"
        )
    if log.imu.sample_kind == "point":  # shocks shorter than a sample, caught by one
        accel, gyro, rows = despiked(log.imu.accel_b, log.imu.gyro_b)
        if rows.size:
            spikes = Shocks.from_despiked(
                log.imu.t, log.imu.accel_b, log.imu.gyro_b, accel, gyro, rows
            )
            shocks = Shocks.merged(shocks, spikes)
            log = dataclasses.replace(
                log, imu=dataclasses.replace(log.imu, accel_b=accel, gyro_b=gyro)
            )
            when = ", ".join(f"{t:.2f}" for t in log.imu.t[rows[:5]])
            notes["imu spikes"] = (
                f"{rows.size} one-sample IMU spikes (beyond 3 g or 200 deg/s of both "
                "neighbours, or on a quiet stream 20x its typical deviation and at least 0.5 g "
                f"or 20 deg/s, at {when}{' ...' if rows.size > 5 else ''} s) replaced by their "
                "neighbours' mean: a shock shorter than the sample period; the loose filter "
                "takes the velocity and attitude change it may have made as uncertain (up to "
                f"{math.sqrt(spikes.var_velocity.max()):.2g} m/s, "
                f"{math.degrees(math.sqrt(spikes.var_tilt.max())):.2g} deg 1-sigma)"
            )
    clipped = log.imu.clipped
    if clipped is not None and clipped.any():  # the autopilot counted its accelerometer clip
        shocks = Shocks.merged(shocks, Shocks.from_clipping(log.imu.t, clipped))
        notes["imu clipping"] = (
            f"the accelerometer clipped in {int(clipped.sum())} samples "
            f"({_spans_text(log.imu.t, clipped)}): the loose filter takes their velocity "
            f"increments as uncertain by {CLIPPED_ACCEL_SIGMA_MPS2:g} m/s^2 a sample, as PX4's "
            "EKF2 does"
        )
    covered, share = log.imu.covered_s, 1.0
    if covered is not None:  # the share of the time the interval averages cover
        dt = np.diff(log.imu.t)
        share = float(np.sum(np.minimum(covered[1:], dt)) / np.sum(dt))
    part = Shocks.from_coverage(log.imu.t, log.imu.accel_b, covered) if share < 0.98 else None
    if part is not None:  # a decimating logger: the averages miss part of the time
        shocks = Shocks.merged(shocks, part)
        notes["imu coverage"] = (
            f"the IMU's interval averages cover {100 * share:.0f} % of the time (the logger keeps "
            f"one sensor average in several): the loose filter takes the velocity change over the "
            f"rest as uncertain by the change of the specific force over it ({part.t.size} "
            f"samples, up to {math.sqrt(part.var_velocity.max()):.2g} m/s)"
        )
    latency = log.gnss.latency_s
    if latency:  # the receiver's fixes are valid that long before they were logged
        log = dataclasses.replace(
            log, gnss=dataclasses.replace(log.gnss, t=shifted(log.gnss.t, latency), latency_s=0.0)
        )
        notes["gnss latency"] = f"fixes taken as valid {latency:g} s before they were logged"
    spans = replay_segments(log)
    if len(spans) > 1:  # IMU gaps too long to bridge: each stretch replayed from a new start
        results, failed = [], []
        for a, b in spans:
            try:
                results.append(
                    _replay_span(log.between(a, b), config, dict(notes), name, shocks, beside)
                )
            except ReplayError as exc:
                failed.append(f"{a:.1f}-{b:.1f} s ({exc})")
        if not results:
            raise ReplayError("no IMU segment could be replayed: " + "; ".join(failed))
        return _naming_faults(merge_segments(results, failed), health)
    t0, t1, span_note = replay_span(log)
    if span_note:
        notes["replayed span"] = span_note
    first_fix = log.gnss.t[log.gnss.fix >= FIX_3D][0]
    if span_note or first_fix < t0:  # nothing to integrate before the IMU starts
        log = log.between(t0, t1)
        if not np.any(log.gnss.fix >= FIX_3D):
            raise ReplayError(f"no GNSS fix in the replayed span {t0:.1f}-{t1:.1f} s")
    return _naming_faults(_replay_span(log, config, notes, name, shocks, beside), health)


def _naming_faults(result: ReplayResult, health: ImuHealth) -> ReplayResult:
    """Every scheme's verdict with the IMU's faulty axes among its reasons (not the
    autopilot's own row: its IMU data may be other than the log's)."""
    if not health:
        return result
    reason = f"IMU {health.text()}"
    schemes = {
        key: res
        if key == AUTOPILOT_KEY or res.verdict is None
        else dataclasses.replace(
            res, verdict=dataclasses.replace(res.verdict, reasons=(*res.verdict.reasons, reason))
        )
        for key, res in result.schemes.items()
    }
    return dataclasses.replace(result, schemes=schemes)


def _replay_span(
    log: FlightLog,
    config: ReplayConfig,
    notes: dict[str, str],
    name: str,
    shocks: Shocks | None = None,
    beside: Callable[[], object] | None = None,
) -> ReplayResult:
    """``replay_log`` on one stretch of continuous IMU data (``notes`` so far; ``shocks`` the
    IMU did not resolve, for the loose filter; ``beside`` as for ``replay_log``)."""
    height_source = config.height_source
    if height_source == "baro" and log.baro is None:
        raise ReplayError("--height baro: the log has no barometer (use --height gnss)")
    reference = choose_reference(log, config.reference)
    gaps = gnss_gaps(log)  # the log's own, not the held-back blocks
    if reference.kind == "autopilot":
        valid = log.metadata.get("reference_valid") or {}
        if valid.get("how"):
            notes["reference span"] = str(valid["how"])
        trim = log.metadata.get("reference_trim_deg") or {}
        if trim.get("how"):
            notes["reference trim"] = (
                f"{trim['how']}: roll {trim['roll_deg']:+.2f}, pitch {trim['pitch_deg']:+.2f} deg"
            )
    unused: list[tuple[float, float]] = []
    if reference.kind == "autopilot":  # does its heading follow the vehicle?
        check = check_heading(log.imu, reference.nav, config.spec.imu.gyro.bias_sigma, log.gnss)
        if check.spans:
            reference = dataclasses.replace(
                reference, nav=without_attitude(reference.nav, check.unused)
            )
            notes["reference heading"] = check.note()
            unused = check.unused
    unusable: list[tuple[float, float]] = []
    if reference.kind == "autopilot":  # does its position follow the receiver?
        off = check_position(reference.nav, log.gnss)
        if off.spans:
            unusable = off.spans
            reference = dataclasses.replace(
                reference,
                nav=without_spans(reference.nav, unusable),
                label=reference.label
                + "; NOT USABLE over "
                + ", ".join(f"{a:.1f}-{b:.1f}" for a, b in unusable)
                + " s (its position leaves the GNSS fixes)",
            )
            notes["reference position"] = off.note()
    if reference.kind == "gnss":  # never judge a scheme against the fixes it used
        log, reference = hold_back_fixes(log)
    undulation = heights.gnss_undulation(log)
    gnss = log.gnss
    # the INS's datum: ellipsoidal when the GNSS is, or when the undulation converts it
    ins_ellipsoid = gnss.height_datum == "ellipsoid" or undulation is not None
    gnss_offset = undulation if gnss.height_datum == "msl" and undulation is not None else 0.0
    baro_offset = None
    if log.baro is not None:
        h_baro, datum = heights.baro_altitudes(log.baro)
        g_height = gnss.height_m + gnss_offset
        baro_offset, notes["baro datum"] = heights.baro_offset(
            log, h_baro, datum, undulation, g_height, "ellipsoid" if ins_ellipsoid else "msl"
        )
    start, report = _start(
        log, config, undulation if ins_ellipsoid and undulation else 0.0, baro_offset or 0.0
    )

    def separate_scheme(beside_loose: bool = False) -> SchemeResult:
        if beside_loose:  # off the critical path: a first run's kernels are the child's to compile
            await_ahead(SEPARATE_KERNELS)
        options = SeparateOptions(
            height_source=height_source,
            restart_hz=config.restart_hz,
            receiver_kf=config.receiver_kf,
            baro_during_outage=config.baro_during_outage,
            gnss_accuracy=config.gnss_accuracy,
        )
        sol = run_separate(
            log,
            start,
            config.spec,
            options,
            undulation_m=undulation,
            start_sigma=StartSigma(
                position_m=report.sigma_position_m,
                height_m=report.sigma_height_m,
                velocity_mps=report.sigma_velocity_mps,
                tilt_rad=report.sigma_tilt_rad,
                heading_rad=report.sigma_heading_rad,
            ),
            baro_offset_m=baro_offset,
            thin_hz=None if config.full_rate else JUDGING_RATE_HZ,
        )
        separate = _judged(
            "separate",
            sol,
            None,
            None,
            None,
            restart_diagnostics(sol),
            reference,
            undulation,
            config.full_rate,
            on_grid=not config.full_rate,
        )
        return dataclasses.replace(separate, verdict=verdict_of(separate, reference.kind))

    schemes: dict[str, SchemeResult] = {}
    both = "loose" in config.schemes and "separate" in config.schemes
    side = both and config.parallel
    with second_thread(side or beside is not None, "separate") as pool:
        pending = pool.submit(separate_scheme, True) if pool is not None and side else None
        if pool is not None and beside is not None:
            pool.submit(beside)  # after the separate scheme: the one worker takes them in turn
        if "loose" in config.schemes:
            schemes.update(
                _run_loose(
                    log,
                    start,
                    report,
                    config,
                    reference,
                    undulation,
                    gnss_offset,
                    baro_offset,
                    shocks,
                )
            )
        if pending is not None:
            schemes["separate"] = pending.result()
        elif "separate" in config.schemes:
            schemes["separate"] = separate_scheme()
    if reference.kind == "truth" and schemes and (own := _autopilot_reference(log)) is not None:
        schemes[AUTOPILOT_KEY] = _autopilot_row(
            own, next(iter(schemes.values())), reference, undulation
        )
    if (fast := fast_rotation(log.imu)) is not None:  # not judged where it cannot follow
        spans, per_sample = fast
        for key, res in schemes.items():
            judged = res.judged & ~inside_spans(res.solution.nav.t, spans)
            schemes[key] = dataclasses.replace(
                res, judged=judged, accuracy=accuracy(res.errors, judged)
            )
        total = sum(b - a for a, b in spans)
        message = (
            f"the IMU turns up to {per_sample:.1f} deg a sample: faster than "
            f"{math.degrees(FAST_RATE_RADPS):g} deg/s and more than "
            f"{math.degrees(MAX_STEP_ANGLE_RAD):g} deg a sample for {total:.1f} s, where strapdown "
            f"integration cannot follow; the figures leave those spans out (+-{FAST_MARGIN_S:g} s)"
            "; the verdict is on the whole"
        )
        notes["fast rotation"] = message
        warnings.warn(message, stacklevel=2)
    if "loose" in schemes:  # what the loose filter made of the receiver and the magnetometer
        for key in ("GNSS accuracy", "magnetometer"):
            if key in schemes["loose"].solution.notes:
                notes[key] = schemes["loose"].solution.notes[key]
    elif config.mag == "on":
        notes["magnetometer"] = "used by the loose filter only"
    if any(config.lever_arm_b):
        arm = ", ".join(f"{a:g}" for a in config.lever_arm_b)
        notes["lever arm"] = f"({arm}) m body FRD, IMU to antenna" + (
            f", from {config.lever_arm_source}" if config.lever_arm_source else ""
        )
    usable = usable_epochs(gnss) & (gnss.t > start.t)
    for key, res in schemes.items():
        if message := gnss_use_warning(key, res, int(usable.sum())):
            notes[f"GNSS use ({key})"] = message
            warnings.warn(message, stacklevel=2)
    if unusable and "loose" in schemes:  # where the estimate fails, does our filter hold?
        notes["reference position"] += "; " + _holds_note(schemes["loose"], unusable, off)
    if reference.kind == "truth":
        missing = [
            name
            for name, col in (
                ("height", reference.nav.height_m),
                ("velocity", reference.nav.velocity_n),
            )
            if not np.isfinite(col).any()
        ]
        if missing:  # e.g. ArduPilot's SIMSTATE: attitude and latitude / longitude only
            notes["reference"] = f"the truth has no {' or '.join(missing)}: not compared"
    notes["judged on"] = (
        f"a {JUDGING_RATE_HZ:g} Hz grid: every scheme at its solution row at or just before "
        f"each {1 / JUDGING_RATE_HZ:g} s"
        + ("; solutions kept at full rate" if config.full_rate else "")
    )
    notes["height datum"] = "ellipsoid" if ins_ellipsoid else "MSL (the GNSS's; undulation unknown)"
    notes["spec"] = config.spec.name
    return ReplayResult(
        log=name or str(log.metadata.get("source", "")),
        reference=reference,
        init=report,
        start_t=float(start.t),
        schemes=schemes,
        gnss_gaps=gaps,
        notes=notes,
        baro_offset_m=baro_offset,
        gnss_height_offset_m=gnss_offset,
        reference_unused=unused,
        reference_unusable=unusable,
    )


def _run_loose(
    log: FlightLog,
    start: NavState,
    report: InitReport,
    config: ReplayConfig,
    reference: Reference,
    undulation: float | None,
    gnss_offset: float,
    baro_offset: float | None,
    shocks: Shocks | None = None,
) -> dict[str, SchemeResult]:
    """The loose filter (and its smoother): {key: SchemeResult}."""
    from replay.smoother import smooth

    options = config.loose_options()
    mag, mag_problem = _magnetometer(log, start, config, undulation)
    result = run_loose(
        log,
        start,
        config.spec,
        _uncertainty(report, config),
        options,
        baro_offset_m=baro_offset or 0.0,
        gnss_height_offset_m=gnss_offset,
        store_smoother=config.smooth,
        full_rate=config.full_rate,
        mag=mag,
        shocks=shocks,
    )
    if mag_problem:
        result.solution.notes["magnetometer"] = mag_problem + (
            ": not used (--mag on uses it anyway)" if mag is None else ": used (--mag on)"
        )
        warnings.warn(result.solution.notes["magnetometer"], stacklevel=2)
    # the magnetometer's samples with the model field at each (80 MB an hour from a 400 Hz
    # magnetometer) have served: gone before the smoother, at the run's peak of memory
    del mag
    sol, diag = result.solution, result.diagnostics
    rows = diag.solution_rows
    sigma, sensors = diag.sigma[rows], diag.sensor_errors[rows]
    if result.full_rate is not None:  # the corrected INS at every IMU sample
        sol, sigma, sensors = _full_rate_loose(result)
    with second_thread(config.smooth and config.parallel, "smoother") as pool:
        # the smoother's backward pass (kernels that release the GIL) beside the judging of
        # the filter, where two CPUs are free; else after it, in this thread
        smoothing = pool.submit(smooth, result, config.parallel) if pool is not None else None
        out = {
            "loose": _judged(
                "loose",
                sol,
                sigma[:, ATT],
                sensors,
                sigma[:, SENSORS],
                diag,
                reference,
                undulation,
                config.full_rate,
            )
        }
        if config.smooth:
            sm = smoothing.result() if smoothing is not None else smooth(result, config.parallel)
    if config.smooth:
        # the nodes (0.2 GB an hour) have served: nothing after the smoother reads them
        del result, smoothing
        diag = dataclasses.replace(diag, smoother=None)
        out["loose"] = dataclasses.replace(out["loose"], diagnostics=diag)
        ssol = Solution(
            scheme=sol.scheme + "/smoothed",
            nav=sm.nav,
            sigma_position_n=sm.sigma[:, POS],
            sigma_velocity_n=sm.sigma[:, VEL],
            notes=dict(
                sol.notes,
                smoother="RTS over the filter's epochs",
                **({"negative variances": sm.negative_variances} if sm.negative_variances else {}),
            ),
        )
        out["loose_smoothed"] = _judged(
            "loose_smoothed",
            ssol,
            sm.sigma[:, ATT],
            sm.sensor_errors,
            sm.sigma[:, SENSORS],
            None,
            reference,
            undulation,
            config.full_rate,
        )
    for key, res in out.items():  # the smoother has no innovations: judged on its NEES
        v = verdict_of(res, reference.kind)
        out[key] = dataclasses.replace(res, verdict=v)
    return out


def restart_diagnostics(sol: Solution) -> Diagnostics | None:
    """The separate scheme's restart innovations (``Solution.innovations``) as diagnostics the
    verdict and the recording read as they read the loose filter's: every fix is taken (a
    restart refuses none), no resets, no per-epoch sigmas."""
    if not sol.innovations:
        return None
    t = np.concatenate([inn.t for inn in sol.innovations.values()])
    return Diagnostics(
        t=np.unique(t),
        sigma=np.zeros((0, 0)),
        sensor_errors=np.zeros((0, 0)),
        innovations=dict(sol.innovations),
        rejected={},
        resets=0,
        solution_rows=np.zeros(0, bool),
    )


def _spans_text(t: FloatArray, mask: NDArray[np.bool_], gap_s: float = 1.0) -> str:
    """``"72.1-77.3, 94.0-99.2 s"``: the spans of ``t`` where ``mask`` holds, samples closer
    than ``gap_s`` joined; the first four."""
    x = t[mask]
    spans = [f"{a:.1f}-{b:.1f}" for a, b in merge_spans(x, x, gap_s)]
    return ", ".join(spans[:4]) + (" ..." if len(spans) > 4 else "") + " s"


def _holds_note(loose: SchemeResult, spans: list[tuple[float, float]], off: PositionCheck) -> str:
    """How closely the loose filter predicts the fixes where the reference fails: its GNSS
    position innovations (each fix against the INS before the update) inside ``spans``."""
    inn = loose.diagnostics.innovations.get("gnss_position") if loose.diagnostics else None
    if inn is None:
        return f"{loose.solution.scheme} has no GNSS position innovations there"
    inside = inside_spans(inn.t, spans)
    if not inside.any():
        return f"{loose.solution.scheme} was offered no fix there"
    hor = np.hypot(inn.innovation[inside, 0], inn.innovation[inside, 1])
    used = float(inn.accepted[inside].mean())
    return (
        f"there {loose.solution.scheme} predicts each fix within {np.sqrt(np.mean(hor**2)):.2f} m "
        f"RMS ({np.max(hor):.2f} m at most; its GNSS position innovations, {100 * used:.0f} % of "
        f"the fixes accepted), where the estimate is up to {off.worst[1]:.1f} m off them"
    )


def _magnetometer(
    log: FlightLog, start: NavState, config: ReplayConfig, undulation: float | None
) -> tuple[MagInput | None, str]:
    """The loose filter's magnetometer input or None (``config.mag``), and why a field that is
    not the Earth's was left out (``--mag auto``) or used (``--mag on``), or ``""``."""
    if config.mag == "off":
        return None, ""
    mag = mag_input(log, config.spec.mag, float(start.t), undulation or 0.0)
    if mag is None and config.mag == "on":
        raise ReplayError("--mag on: the log has no magnetometer samples after the start")
    problem = field_problem(mag, log.imu.t, log.imu.accel_b) if mag is not None else ""
    if problem and config.mag == "auto":
        return None, problem
    return mag, problem


def replay_without_ins(
    log: FlightLog, config: ReplayConfig, reason: str, name: str = ""
) -> ReplayResult:
    """What a log whose IMU cannot be integrated still says: the receiver filter's position and
    velocity (``replay.separate.receiver_filter``, no INS) with the height from the baro (the
    separate scheme's height channel) or the fix, at the GNSS epochs, judged against the log's
    reference and labelled as what it is (``reason``: why there is no INS). No attitude.
    """
    if log.gnss is None or not np.any(usable_epochs(log.gnss)):
        raise ReplayError("no usable GNSS fix: nothing to replay without an INS either")
    reference = choose_reference(log, config.reference)
    if reference.kind == "gnss":  # as for the schemes: judged on fixes it did not filter
        log, reference = hold_back_fixes(log)
    gnss = log.gnss
    undulation = heights.gnss_undulation(log)
    ellipsoid = gnss.height_datum == "ellipsoid" or undulation is not None
    g_offset = undulation if gnss.height_datum == "msl" and undulation is not None else 0.0
    geo, vel, sig_p, sig_v = receiver_filter(gnss, config.spec.gnss, 1.0)
    fix = np.all(np.isfinite(geo[:, :2]), axis=1)  # every epoch the filter has a state at
    height = geo[:, 2] + g_offset
    notes = {"no INS": reason}
    sigma_h = sig_p[:, 2]
    if log.baro is not None and config.height_source == "baro":
        h_baro, datum = heights.baro_altitudes(log.baro)
        offset, notes["baro datum"] = heights.baro_offset(
            log,
            h_baro,
            datum,
            undulation,
            gnss.height_m + g_offset,
            "ellipsoid" if ellipsoid else "msl",
        )
        height = np.interp(gnss.t, log.baro.t, h_baro + offset)
        sigma_h = np.full(gnss.t.size, baro_sigma(config.spec, SeparateOptions()))
    nav = NavStream(
        t=gnss.t[fix],
        lat=geo[fix, 0],
        lon=geo[fix, 1],
        height_m=height[fix],
        velocity_n=vel[fix],
        quat_nb=np.full((int(fix.sum()), 4), np.nan),
        height_datum="ellipsoid" if ellipsoid else "msl",
    )
    sigma_p = np.column_stack([sig_p[fix, :2], sigma_h[fix]])
    baro_height = log.baro is not None and config.height_source == "baro"
    label = f"gnss+{'baro' if baro_height else 'gnss'}/no-INS"
    sol = Solution(label, nav, sigma_p, sig_v[fix], {"scheme": "receiver filter, no INS"})
    result = _judged("gnss_only", sol, None, None, None, None, reference, undulation, True)
    result = dataclasses.replace(result, verdict=verdict_of(result, reference.kind))
    notes["judged on"] = "the GNSS epochs (no INS between them)"
    init = InitReport("none", "no INS to start", math.nan, math.nan, math.nan, math.nan)
    return ReplayResult(
        log=name or str(log.metadata.get("source", "")),
        reference=reference,
        init=init,
        start_t=float(nav.t[0]),
        schemes={"gnss_only": result},
        gnss_gaps=gnss_gaps(log),
        notes=notes,
    )


#: the autopilot's own estimate, judged beside the schemes where the log has a truth
AUTOPILOT_KEY = "autopilot"


def _autopilot_row(
    own: Reference, grid_from: SchemeResult, truth: Reference, undulation: float | None
) -> SchemeResult:
    """The autopilot's estimate judged against the truth as a scheme is: at its own samples
    (the truth interpolated to them, never the estimate) on the judging grid, over the span
    ``grid_from`` is judged on; NaN where it is not valid."""
    t = grid_from.solution.nav.t[grid_from.judged]
    nav = own.nav
    inside = (nav.t >= t[0] - 1e-9) & (nav.t <= t[-1] + 1e-9) if t.size else nav.t < -np.inf
    nav = nav.rows(inside)
    nan3 = np.full((nav.t.size, 3), np.nan)
    sol = Solution(scheme=own.label, nav=nav, sigma_position_n=nan3, sigma_velocity_n=nan3)
    row = _judged(AUTOPILOT_KEY, sol, None, None, None, None, truth, undulation, False)
    why = "the autopilot's own estimate, judged at its own samples over the same span"
    return dataclasses.replace(row, verdict=Verdict("unjudged", (why,)))


def gnss_use_warning(key: str, result: SchemeResult, n_fixes: int) -> str:
    """A warning when a scheme used fewer than half of the ``n_fixes`` usable fix epochs after
    the start, saying why; '' otherwise."""
    if n_fixes == 0 or key in ("loose_smoothed", AUTOPILOT_KEY):
        return ""
    diag = result.diagnostics
    if diag is not None and key == "loose":  # every fix is offered; the gate decides
        inn = diag.innovations.get("gnss_position")
        used = int(inn.accepted.sum()) if inn is not None else 0
        if used >= n_fixes / 2:
            return ""
        return (
            f"{result.name} used {used} of {n_fixes} fixes: the gate refused "
            f"{diag.rejected.get('gnss_position', 0)} (innovations beyond the receiver's and "
            f"the INS's sigmas), {diag.resets} resets to the receiver"
        )
    return result.solution.notes.get("GNSS use", "")  # the separate scheme says it itself


def _full_rate_loose(result: LooseResult) -> tuple[Solution, FloatArray, FloatArray]:
    """The loose solution at every IMU sample, with each epoch's sigmas (n, 22) and sensor
    estimates (n, 13) held to the next epoch (the start's sigmas and zero estimates before the
    first)."""
    full, diag = result.full_rate, result.diagnostics
    sigma = full.held(diag.sigma, full.sigma_start)
    sensors = full.held(diag.sensor_errors, np.zeros(diag.sensor_errors.shape[1]))
    sol = dataclasses.replace(
        result.solution,
        nav=full.nav,
        sigma_position_n=sigma[:, POS],
        sigma_velocity_n=sigma[:, VEL],
        notes=dict(
            result.solution.notes,
            **{"full rate": "the corrected INS at every IMU sample; sigmas held from the epochs"},
        ),
    )
    return sol, sigma, sensors


def _judged(
    key: str,
    sol: Solution,
    sigma_attitude: FloatArray | None,
    sensors: FloatArray | None,
    sigma_sensors: FloatArray | None,
    diag: Diagnostics | None,
    reference: Reference,
    undulation: float | None,
    full_rate: bool,
    on_grid: bool = False,
) -> SchemeResult:
    """One scheme's result judged on the grid (``JUDGING_RATE_HZ``); its rows are the grid's
    unless ``full_rate``. ``on_grid``: ``sol`` holds the grid's rows already (the separate
    scheme thins itself), every one judged."""
    if on_grid:
        rows = np.ones(sol.nav.t.size, bool)
    else:
        rows = grid_rows(sol.nav.t, JUDGING_RATE_HZ)
    if not full_rate and not on_grid:
        sol = sol.rows(rows)
        sigma_attitude, sensors, sigma_sensors = (
            None if a is None else a[rows] for a in (sigma_attitude, sensors, sigma_sensors)
        )
        rows = np.ones(sol.nav.t.size, bool)
    err = _errors(sol.nav, reference, undulation)
    return SchemeResult(
        key,
        sol.scheme,
        sol,
        sigma_attitude,
        sensors,
        sigma_sensors,
        diag,
        err,
        accuracy(err, rows),
        rows,
    )
