"""Campaigns: simulated flights over many seeds, every configuration run on each, summarised.

A campaign is a frozen :class:`Campaign` (the scenario, the spec the data is made with, the spec
the filters are told, the experiments and the configurations) and a list of tasks. A task is
one (variant, seed, experiment): it simulates that flight once, in memory, and runs every
configuration on it as ``insreplay`` does (``replay.pipeline.replay_log`` with the command's
defaults: the start at the first fix, the baro datum, the 10 Hz judging grid). It returns a
:class:`TaskResult` of arrays: per configuration the sums of squared errors, the NEES and the
3-sigma counts, and the errors on the campaign's time grid for the plots.

Tasks ship parameters, not arrays, and every draw is seeded by (seed, experiment), so the
results are the same bit for bit whatever runs them (``replay.cluster.run_tasks``: in this
process, or on a Dask cluster). ``synth.campaign_cli`` is the command, ``synth.campaign_report``
writes the files.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.error_model import ACC_BIAS
from replay.flightlog import FlightLog
from replay.metrics import QUANTITIES, Summary, scalar_errors, summarise
from replay.pipeline import JUDGING_RATE_HZ, ReplayConfig, SchemeResult, replay_log
from replay.specs import SensorSpec
from synth.scenario import Scenario, load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, scenario_truth, simulate
from synth.trajectory import Truth

FloatArray = NDArray[np.float64]

_BZ = 2  # the body-z accelerometer bias in ``Diagnostics.sensor_errors`` (bias 0-2, drift 3-5)

#: the paper's Table 1: height error RMS, m, per configuration key
PAPER_HEIGHT_RMS = {
    "separate/gnss/10Hz": 0.73,
    "separate/gnss/0.2Hz": 2.9,
    "separate/baro/10Hz": 1.67,
    "separate/baro/0.2Hz": 2.59,
    "loose/gnss": 0.6,
    "loose/baro": 0.57,
}
#: the paper's vertical accelerometer bias convergence, s (experiment 1)
PAPER_BZ_CONVERGENCE_S = {"baro": 50.0, "gnss": 110.0}


@dataclass(frozen=True)
class Configuration:
    """One way of running a flight: a scheme and its options.

    ``key`` names it as the replay labels its scheme (``separate/gnss/0.2Hz/kf``,
    ``loose/baro``, ``loose/baro/smoothed``).
    """

    scheme: str  # "separate" or "loose"
    height_source: str
    restart_hz: float = 10.0
    receiver_kf: bool = False
    smoothed: bool = False

    @property
    def key(self) -> str:
        if self.scheme == "loose":
            return f"loose/{self.height_source}" + ("/smoothed" if self.smoothed else "")
        return f"separate/{self.height_source}/{self.restart_hz:g}Hz" + (
            "/kf" if self.receiver_kf else ""
        )


def table1_configurations() -> tuple[Configuration, ...]:
    """Table 1's configurations: the separate scheme with GNSS or baro height, restarted at
    10 or 0.2 Hz, without and with the receiver filter (8); the loose filter with GNSS or baro
    height, and its smoother (4)."""
    separate = tuple(
        Configuration("separate", h, hz, kf)
        for h in ("gnss", "baro")
        for hz in (10.0, 0.2)
        for kf in (False, True)
    )
    loose = tuple(
        Configuration("loose", h, smoothed=s) for h in ("gnss", "baro") for s in (False, True)
    )
    return separate + loose


@dataclass(frozen=True)
class Variant:
    """The sensors of one campaign row group: what makes the data and what the filters are
    told (the same spec unless a study says otherwise); ``label`` is the sweep's value."""

    label: str
    data_spec: SensorSpec
    filter_spec: SensorSpec


@dataclass(frozen=True)
class Campaign:
    """Everything a task needs besides its (variant, seed, experiment); picklable, shipped to
    each worker once.

    Attributes
    ----------
    scenario : str
        A bundled scenario's name or a scenario file's path.
    variants : tuple of Variant
    experiments : dict-like tuple
        ``(number, outages)`` pairs: experiment number (it seeds the draws with the seed) and
        its GNSS outage windows, s.
    configurations : tuple of Configuration
    grid_hz : float
        The time grid of the stored error series, Hz (the judging grid's).
    duration_s : float
        The flight's length, s (the grid spans 0 .. duration_s).
    """

    scenario: str
    variants: tuple[Variant, ...]
    experiments: tuple[tuple[int, tuple[tuple[float, float], ...]], ...]
    configurations: tuple[Configuration, ...]
    duration_s: float
    grid_hz: float = JUDGING_RATE_HZ

    @property
    def n_grid(self) -> int:
        return math.floor(self.duration_s * self.grid_hz + 1e-6) + 1

    def outages(self, experiment: int) -> tuple[tuple[float, float], ...]:
        return dict(self.experiments)[experiment]

    def tasks(self, seeds: Sequence[int]) -> list[tuple[int, int, int]]:
        """Every (variant index, seed, experiment), in a fixed order."""
        return [
            (v, s, e) for v in range(len(self.variants)) for s in seeds for e, _ in self.experiments
        ]


def paper_campaign(spec: SensorSpec, experiments: Sequence[int] = (1, 2)) -> Campaign:
    """The paper's campaign: its flight, both experiments, Table 1's configurations, one spec."""
    return Campaign(
        scenario="paper",
        variants=(Variant(spec.name, spec, spec),),
        experiments=tuple((e, EXPERIMENTS[e]) for e in experiments),
        configurations=table1_configurations(),
        duration_s=scenario_duration("paper"),
    )


def scenario_duration(scenario: str) -> float:
    """The flight's length of a scenario, s."""
    from synth.scenario import resolve

    return float(resolve(load_scenario(scenario)).duration_s)


@dataclass(frozen=True)
class TaskResult:
    """One flight's figures for every configuration (rows in ``Campaign.configurations``'
    order); the series are on the campaign's grid ``k / grid_hz`` (NaN where not judged).

    Attributes
    ----------
    variant, seed, experiment : int
    sq : (n_cfg, 4) float64
        Sum of squared errors per ``replay.metrics.QUANTITIES`` (m^2, m^2, m^2/s^2, deg^2).
    counts : (n_cfg, 4) int64
        The samples in each sum.
    nees : (n_cfg,) float64
        Sum over the judged rows of the position NEES (3 when the sigma is right).
    in3 : (n_cfg, 3) int64
        Rows with the N, E, D position error inside 3 sigma.
    n_normalised : (n_cfg,) int64
        Rows with a finite, positive sigma (the NEES's and ``in3``'s denominator).
    bz_converged_s, bz_settled_s : (n_cfg,) float64
        Loose filter only (NaN elsewhere): the time from the start until the vertical
        accelerometer bias's sigma first falls below half its initial value, and after which
        its estimate (bias + drift) stays within half that initial sigma of the truth.
    height, horizontal, nees_t : (n_cfg, n_grid) float32
        Signed height error (m, up), horizontal error (m), position NEES on the grid.
    bz_error, bz_sigma : (n_cfg, n_grid) float32
        Loose filter: the vertical accelerometer bias + drift estimate minus the truth, and its
        sigma, m/s^2.
    start_t : float
        The replay's start, s.
    """

    variant: int
    seed: int
    experiment: int
    sq: FloatArray
    counts: NDArray[np.int64]
    nees: FloatArray
    in3: NDArray[np.int64]
    n_normalised: NDArray[np.int64]
    bz_converged_s: FloatArray
    bz_settled_s: FloatArray
    height: NDArray[np.float32]
    horizontal: NDArray[np.float32]
    nees_t: NDArray[np.float32]
    bz_error: NDArray[np.float32]
    bz_sigma: NDArray[np.float32]
    start_t: float


@functools.lru_cache(maxsize=4)
def _truth(scenario: str, imu_rate_hz: float) -> tuple[Scenario, Truth]:
    """A scenario and its truth on the IMU grid, once per process (they depend on neither the
    seed nor the outages: a third of a paper flight's simulation)."""
    sc = load_scenario(scenario)
    return sc, scenario_truth(sc, imu_rate_hz)


def simulate_task(campaign: Campaign, variant: int, seed: int, experiment: int) -> FlightLog:
    """The task's flight, as ``inssynth --experiment E --seed S`` makes it, in memory."""
    spec = campaign.variants[variant].data_spec
    scenario, truth = _truth(campaign.scenario, spec.imu.rate_hz)
    return simulate(
        scenario,
        spec,
        SimulationConfig(seed=seed, outages=campaign.outages(experiment), experiment=experiment),
        truth=truth,
    )


def replay_config(flight, config: Configuration, spec: SensorSpec) -> ReplayConfig:
    """The ``ReplayConfig`` ``insreplay FLIGHT --scheme S --height H [--restart-hz HZ]
    [--receiver-kf] [--smooth]`` uses on the flight (``ReplayConfig.for_log``); one scheme at a
    time, so a task uses one core."""
    return ReplayConfig.for_log(
        flight,
        spec=spec,
        schemes=(config.scheme,),
        height_source=config.height_source,
        restart_hz=config.restart_hz,
        receiver_kf=config.receiver_kf,
        smooth=config.smoothed,
        parallel=False,
    )


def run_task(campaign: Campaign, task: tuple[int, int, int]) -> TaskResult:
    """Simulate one (variant, seed, experiment) once and run every configuration on it."""
    variant, seed, experiment = task
    flight = simulate_task(campaign, variant, seed, experiment)
    spec = campaign.variants[variant].filter_spec
    cfgs = campaign.configurations
    n_cfg, n_grid = len(cfgs), campaign.n_grid
    out = {
        "sq": np.zeros((n_cfg, len(QUANTITIES))),
        "counts": np.zeros((n_cfg, len(QUANTITIES)), np.int64),
        "nees": np.zeros(n_cfg),
        "in3": np.zeros((n_cfg, 3), np.int64),
        "n_normalised": np.zeros(n_cfg, np.int64),
        "bz_converged_s": np.full(n_cfg, np.nan),
        "bz_settled_s": np.full(n_cfg, np.nan),
    }
    series = {
        k: np.full((n_cfg, n_grid), np.nan, np.float32)
        for k in ("height", "horizontal", "nees_t", "bz_error", "bz_sigma")
    }
    done: dict[tuple, object] = {}  # a loose replay serves its smoothed configuration too
    start_t = math.nan
    for i, cfg in enumerate(cfgs):
        base = dataclasses.replace(cfg, smoothed=True) if cfg.scheme == "loose" else cfg
        if base not in done:
            done[base] = replay_log(flight, replay_config(flight, base, spec))
        replayed = done[base]
        start_t = replayed.start_t
        key = "loose_smoothed" if cfg.smoothed else cfg.scheme
        scheme = replayed.schemes[key]
        _judge_into(scheme, campaign, i, out, series)
        if cfg.scheme == "loose" and not cfg.smoothed:
            _bias_into(scheme, flight, spec, replayed.start_t, campaign, i, out, series)
    return TaskResult(variant, seed, experiment, **out, **series, start_t=start_t)


def loose_start(flight: FlightLog, spec: SensorSpec, height_source: str, rng: np.random.Generator):
    """The start ``insreplay`` takes on a log with truth (``replay.initial.start_from_truth``),
    with a given draw stream; returns (start, ``replay.loose.InitialUncertainty``)."""
    from replay.initial import start_from_truth
    from replay.loose import InitialUncertainty

    undulation = float(flight.metadata["geoid_undulation_m"])
    start, report = start_from_truth(
        flight, spec, height_source, rng, undulation_m=0.0, baro_offset_m=undulation
    )
    init = InitialUncertainty(
        report.sigma_position_m,
        report.sigma_height_m,
        report.sigma_velocity_mps,
        report.sigma_tilt_rad,
        report.sigma_heading_rad,
    )
    return start, init


def _grid_index(t: FloatArray, campaign: Campaign) -> NDArray[np.int64]:
    return np.clip(np.rint(t * campaign.grid_hz).astype(np.int64), 0, campaign.n_grid - 1)


def _judge_into(scheme: SchemeResult, campaign: Campaign, i: int, out: dict, series: dict) -> None:
    """One configuration's sums and series from its judged rows (as the command's table)."""
    rows = scheme.judged
    err = scalar_errors(scheme.errors)
    for j, q in enumerate(QUANTITIES):
        x = getattr(err, q)[rows]
        x = x[np.isfinite(x)]
        out["sq"][i, j], out["counts"][i, j] = float(np.sum(x**2)), x.size
    e = scheme.errors.position_n[rows]
    sigma = scheme.solution.sigma_position_n[rows]
    ok = np.all(np.isfinite(e) & np.isfinite(sigma) & (sigma > 0), axis=1)
    z = e[ok] / sigma[ok]
    nees = np.sum(z**2, axis=1)
    out["nees"][i] = float(np.sum(nees))
    out["in3"][i] = np.sum(np.abs(z) < 3.0, axis=0)
    out["n_normalised"][i] = z.shape[0]
    g = _grid_index(err.t[rows], campaign)
    series["height"][i, g] = err.height_m[rows]
    series["horizontal"][i, g] = err.horizontal_m[rows]
    series["nees_t"][i, g[ok]] = nees


def _bias_into(
    scheme: SchemeResult,
    flight,
    spec: SensorSpec,
    start_t: float,
    campaign: Campaign,
    i: int,
    out: dict,
    series: dict,
) -> None:
    """The loose filter's vertical accelerometer bias: its convergence times and series."""
    diag = scheme.diagnostics
    sigma0 = spec.imu.accel.bias_sigma
    sigma_bz = diag.sigma[:, ACC_BIAS][:, 2]
    below = np.nonzero(sigma_bz < 0.5 * sigma0)[0]
    out["bz_converged_s"][i] = diag.t[below[0]] - start_t if below.size else np.nan
    est = diag.sensor_errors[:, _BZ] + diag.sensor_errors[:, _BZ + 3]  # bias + drift, body z
    se = flight.sensor_errors
    truth = np.interp(diag.t, se.t, se.accel_bias_b[:, 2] + se.accel_drift_b[:, 2])
    miss = est - truth
    outside = np.nonzero(np.abs(miss) >= 0.5 * sigma0)[0]
    if outside.size == 0:
        out["bz_settled_s"][i] = 0.0
    elif outside[-1] + 1 < diag.t.size:
        out["bz_settled_s"][i] = diag.t[outside[-1] + 1] - start_t
    k = np.arange(campaign.n_grid)
    t_grid = k / campaign.grid_hz
    inside = (t_grid >= diag.t[0]) & (t_grid <= diag.t[-1])
    series["bz_error"][i, inside] = np.interp(t_grid[inside], diag.t, miss)
    series["bz_sigma"][i, inside] = np.interp(t_grid[inside], diag.t, sigma_bz)


# --- summaries ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One (variant, experiment, configuration) over the runs."""

    variant: str
    experiment: int
    key: str
    runs: int
    summary: dict[str, Summary]  # per QUANTITIES
    nees: float  # pooled position NEES per row (3 when right)
    within_3sigma: tuple[float, float, float]  # N, E, D
    bz_converged_s: float  # median over the runs where it converges (loose), else NaN
    bz_converged_runs: int
    bz_settled_s: float
    bz_settled_runs: int
    paper_height_m: float | None


def summarise_results(campaign: Campaign, results: Sequence[TaskResult]) -> list[Row]:
    """The table's rows: per variant, experiment and configuration, over the seeds (with the
    paper's figure only on the paper's flight)."""
    paper = campaign.scenario == "paper"
    rows = []
    for v, variant in enumerate(campaign.variants):
        for experiment, _ in campaign.experiments:
            runs = [r for r in results if r.variant == v and r.experiment == experiment]
            if not runs:
                continue
            for i, cfg in enumerate(campaign.configurations):
                sq = np.array([r.sq[i] for r in runs])
                cnt = np.array([r.counts[i] for r in runs])
                summary = {
                    q: summarise(sq[:, j], cnt[:, j]) if cnt[:, j].sum() else _empty(len(runs))
                    for j, q in enumerate(QUANTITIES)
                }
                n_norm = max(int(sum(r.n_normalised[i] for r in runs)), 1)
                in3 = np.sum([r.in3[i] for r in runs], axis=0) / n_norm
                conv = np.array([r.bz_converged_s[i] for r in runs])
                settled = np.array([r.bz_settled_s[i] for r in runs])
                rows.append(
                    Row(
                        variant=variant.label,
                        experiment=experiment,
                        key=cfg.key,
                        runs=len(runs),
                        summary=summary,
                        nees=float(sum(r.nees[i] for r in runs) / n_norm),
                        within_3sigma=(float(in3[0]), float(in3[1]), float(in3[2])),
                        bz_converged_s=_median_finite(conv),
                        bz_converged_runs=int(np.isfinite(conv).sum()),
                        bz_settled_s=_median_finite(settled),
                        bz_settled_runs=int(np.isfinite(settled).sum()),
                        paper_height_m=PAPER_HEIGHT_RMS.get(cfg.key) if paper else None,
                    )
                )
    return rows


def _empty(runs: int) -> Summary:
    nan = float("nan")
    return Summary(nan, nan, nan, nan, runs)


def _median_finite(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")
