"""A campaign's outputs: the text table beside the paper, why figures differ, JSON, Parquet, a
markdown report with plots.

Everything here reads the :class:`synth.campaign.TaskResult` arrays and the summary rows; nothing
runs a flight. matplotlib is imported only where a plot is drawn (Agg, no screen).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from replay.chi_square import quantile as chi2_quantile
from replay.formats.atomic import atomic_path
from replay.metrics import QUANTITIES
from replay.specs import SensorSpec
from synth.campaign import PAPER_BZ_CONVERGENCE_S, Campaign, Row, TaskResult

_LABELS = {
    "horizontal_m": "horizontal m",
    "height_m": "height m",
    "velocity_mps": "velocity m/s",
    "attitude_deg": "attitude deg",
}


def note_for(key: str, notes: dict[str, str]) -> str | None:
    """The note (a key of :func:`why_not_the_paper`) that explains a configuration's figure,
    if any: the longest note key the configuration's key starts with."""
    found = [k for k in notes if key.startswith(k)]
    return max(found, key=len) if found else None


def format_table(
    rows: Sequence[Row], sweep: str | None = None, notes: dict[str, str] | None = None
) -> str:
    """The campaign as a text table: per row the paper's height figure, then for each quantity
    the ensemble RMS and the median per-run RMS with its 5-95 % range; the position NEES and the
    fraction within 3 sigma (N E D) for the loose filter and its smoother; and, where a note
    explains why the paper's figure cannot be matched, the note's name."""
    key_w = max([24] + [len(r.key) for r in rows])
    var_w = max([len(sweep or "")] + [len(r.variant) for r in rows]) if sweep else 0
    head = (f"{sweep:{var_w}s}  " if sweep else "") + f"exp  {'configuration':{key_w}s} paper h"
    for q in QUANTITIES:
        head += f" | {_LABELS[q] + ': ens  med [5-95 %]':31s}"
    head += " | pos NEES | in 3σ N E D      | why not the paper"
    lines = [head]
    for r in rows:
        line = (
            f"{r.variant:{var_w}s}  " if sweep else ""
        ) + f"{r.experiment:3d}  {r.key:{key_w}s} "
        line += f"{r.paper_height_m:7.2f}" if r.paper_height_m is not None else "      -"
        for q in QUANTITIES:
            s = r.summary[q]
            line += (
                f" | {s.ensemble_rms:7.3f} {s.median_rms:7.3f} [{s.p05_rms:6.3f}-{s.p95_rms:6.3f}]"
            )
        if r.key.startswith("loose"):
            n, e, d = r.within_3sigma
            line += f" | {r.nees:8.2f} | {n:.3f} {e:.3f} {d:.3f}"
        else:
            line += " |        - |     -            "
        why = note_for(r.key, notes or {}) if r.paper_height_m is not None else None
        line += f" | {why}" if why else " |"
        lines.append(line)
    return "\n".join(lines)


def format_convergence(rows: Sequence[Row], paper_flight: bool = True) -> str:
    """The loose filter's vertical accelerometer bias convergence per row, beside the paper's
    (on the paper's flight)."""
    lines = []
    for r in rows:
        if not r.key.startswith("loose") or r.key.endswith("smoothed"):
            continue
        paper = PAPER_BZ_CONVERGENCE_S.get(r.key.split("/")[1]) if paper_flight else None
        lines.append(
            f"exp {r.experiment} {r.key} ({r.variant}): a_z sigma halved after "
            f"{r.bz_converged_s:.1f} s (median of {r.bz_converged_runs}/{r.runs} runs), the "
            f"estimate within 0.5 sigma0 for good after {r.bz_settled_s:.1f} s "
            f"({r.bz_settled_runs}/{r.runs} runs)"
            + (f"; paper: about {paper:g} s" if paper is not None else "")
        )
    return "\n".join(lines)


def why_not_the_paper(
    spec: SensorSpec, baro_lowpass_hz: float, duration_s: float
) -> dict[str, str]:
    """Where our figures cannot match the paper's, and why, from the spec's own numbers.

    Keys are configuration keys or groups (``"separate/gnss"``, ``"loose/gnss"``,
    ``"separate/baro"``, ``"convergence"``); each value is one sentence with its arithmetic.
    """
    g, b = spec.gnss, spec.baro
    vertical = math.hypot(g.position_sv_sigma_m, g.position_gm.sigma)
    # the best a whole flight of fixes can tell about a constant height offset: white PSD of
    # the fixes, sv^2 / rate + 2 sigma_gm^2 tau, over the flight's length
    psd = g.position_sv_sigma_m**2 / g.rate_hz + 2.0 * g.position_gm.sigma**2 * g.position_gm.tau_s
    limit = math.sqrt(psd / duration_s)
    # a first-order low-pass at fc on white noise sampled at fs passes pi fc / fs of its variance
    baro_lp = math.sqrt(b.noise_sigma_m**2 * math.pi * baro_lowpass_hz / b.rate_hz)
    baro_alone = math.hypot(baro_lp, b.dynamic_error.sigma)
    fc_paper = (1.67**2 - b.dynamic_error.sigma**2) * b.rate_hz / (math.pi * b.noise_sigma_m**2)
    # a constant accelerometer bias seen only through height measurements of white PSD q over T
    # s, the start's height and climb rate unknown: var(b) = 720 q / T^5 (least squares of a
    # parabola); the baro's PSD at low frequency is its white part's and its Gauss-Markov
    # part's, sigma_w^2 / rate + 2 sigma_gm^2 tau
    sigma0 = spec.imu.accel.bias_sigma
    q_gm = 2.0 * b.dynamic_error.sigma**2 * b.dynamic_error.tau_s
    q_baro = b.noise_sigma_m**2 / b.rate_hz + q_gm
    t_half = bias_halving_s(q_baro, sigma0)
    q_paper = (0.5 * sigma0) ** 2 * 50.0**5 / 720.0
    return {
        "separate/gnss": (
            f"each restart takes the receiver's height, whose error is {vertical:.1f} m (1σ: "
            f"{g.position_sv_sigma_m:g} m satellite part, {g.position_gm.sigma:g} m Gauss-Markov"
            "); no restart from those fixes can give the paper's 0.73 m or 2.9 m"
        ),
        "loose/gnss": (
            f"with GNSS height only, even a flawless INS cannot know the height better than "
            f"{limit:.2f} m over {duration_s:g} s of {g.rate_hz:g} Hz fixes (their white PSD "
            f"{psd:.0f} m²·s: the {g.position_gm.sigma:g} m, {g.position_gm.tau_s:g} s "
            "Gauss-Markov part dominates); the paper's 0.6 m is below that information limit"
        ),
        "separate/baro": (
            f"the paper does not give its baro filter: our first-order {baro_lowpass_hz:g} Hz "
            f"low-pass leaves {baro_lp:.2f} m of the {b.noise_sigma_m:g} m per-sample noise "
            f"({baro_alone:.2f} m with the {b.dynamic_error.sigma:g} m dynamic error); the "
            f"paper's 1.67 m at 10 Hz is what a {fc_paper:.2f} Hz low-pass would leave"
        ),
        "convergence": (
            f"the vertical accelerometer bias is seen through the height: the baro's PSD is "
            f"{q_baro:.2f} m²·s ({b.noise_sigma_m:g} m per sample at {b.rate_hz:g} Hz, and "
            f"{q_gm:.2f} m²·s from its {b.dynamic_error.sigma:g} m, {b.dynamic_error.tau_s:g} s "
            f"dynamic error), so from the height alone the bias's sigma halves after about "
            f"{t_half:.0f} s (var = 720 q / T⁵), as the filter's does; the paper's 50 s needs a "
            f"PSD of {q_paper:.3f} m²·s, below what the baro's dynamic error alone allows: it "
            "cannot come from a sigma-halving rule with the paper's baro, only from a better "
            "baro or a looser reading of convergence"
        ),
    }


def bias_halving_s(q_height: float, sigma0: float) -> float:
    """The time, s, after which a constant accelerometer bias of prior sigma ``sigma0``
    (m/s^2) seen only through height measurements of white PSD ``q_height`` (m^2 s), with the
    start's height and climb rate unknown, has half its sigma: 720 q / T^5 = (sigma0 / 2)^2."""
    return (720.0 * q_height / (0.5 * sigma0) ** 2) ** 0.2


def rows_json(rows: Sequence[Row], notes: dict[str, str] | None = None) -> list[dict]:
    """The summary rows as JSON-ready dicts (NaN as None), each with the name of the note that
    explains why the paper's figure cannot be matched (``why_not_the_paper``), or None."""

    def num(x: float) -> float | None:
        return None if x is None or not math.isfinite(x) else float(x)

    out = []
    for r in rows:
        out.append(
            {
                "variant": r.variant,
                "experiment": r.experiment,
                "configuration": r.key,
                "runs": r.runs,
                "paper_height_m": r.paper_height_m,
                **{
                    q: {
                        "ensemble_rms": num(r.summary[q].ensemble_rms),
                        "median_rms": num(r.summary[q].median_rms),
                        "p05_rms": num(r.summary[q].p05_rms),
                        "p95_rms": num(r.summary[q].p95_rms),
                    }
                    for q in QUANTITIES
                },
                "position_nees": num(r.nees),
                "position_within_3sigma": list(r.within_3sigma),
                "bz_converged_s": num(r.bz_converged_s),
                "bz_settled_s": num(r.bz_settled_s),
                "why_not_the_paper": note_for(r.key, notes or {})
                if r.paper_height_m is not None
                else None,
            }
        )
    return out


def results_frame(campaign: Campaign, results: Sequence[TaskResult]):
    """One row per (variant, seed, experiment, configuration): the per-run RMS of each
    quantity, its samples, the position NEES and the fractions within 3 sigma, the bias
    convergence times (a pandas DataFrame)."""
    import pandas as pd

    cols: dict[str, list] = {
        k: []
        for k in (
            "variant",
            "seed",
            "experiment",
            "configuration",
            *[f"{q}_rms" for q in QUANTITIES],
            "samples",
            "position_nees",
            "within_3sigma_n",
            "within_3sigma_e",
            "within_3sigma_d",
            "bz_converged_s",
            "bz_settled_s",
            "start_t",
        )
    }
    for r in results:
        for i, cfg in enumerate(campaign.configurations):
            cols["variant"].append(campaign.variants[r.variant].label)
            cols["seed"].append(r.seed)
            cols["experiment"].append(r.experiment)
            cols["configuration"].append(cfg.key)
            for j, q in enumerate(QUANTITIES):
                n = r.counts[i, j]
                cols[f"{q}_rms"].append(math.sqrt(r.sq[i, j] / n) if n else math.nan)
            cols["samples"].append(int(r.counts[i, 1]))
            m = max(int(r.n_normalised[i]), 1)
            cols["position_nees"].append(r.nees[i] / m)
            for a, axis in enumerate("ned"):
                cols[f"within_3sigma_{axis}"].append(r.in3[i, a] / m)
            cols["bz_converged_s"].append(r.bz_converged_s[i])
            cols["bz_settled_s"].append(r.bz_settled_s[i])
            cols["start_t"].append(r.start_t)
    return pd.DataFrame(cols)


def write_atomically(path: Path, write) -> None:
    """``write(tmp_path)`` then rename over ``path`` (``replay.formats.atomic.atomic_path``):
    never a half-written file in its place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        write(tmp)


# --- plots -----------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> None:
    """Lay the figure out, write it as PNG in place of ``path`` at once, close it."""
    fig.tight_layout()
    write_atomically(path, lambda p: fig.savefig(p, format="png", dpi=110))
    plt.close(fig)


def _runs_on_grid(
    campaign: Campaign, results: Sequence[TaskResult], experiment: int
) -> tuple[list[TaskResult], np.ndarray]:
    """The first variant's runs of one experiment, and the campaign's grid times (s)."""
    runs = [r for r in results if r.experiment == experiment and r.variant == 0]
    return runs, np.arange(campaign.n_grid) / campaign.grid_hz


def _nan_mean(x: np.ndarray) -> np.ndarray:
    """Mean over runs (axis 0) per grid time of the finite values, NaN where there are none."""
    x = np.asarray(x, np.float64)
    n = np.sum(np.isfinite(x), axis=0)
    s = np.nansum(x, axis=0)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _ensemble_rms(x: np.ndarray) -> np.ndarray:
    """RMS over runs (axis 0) per grid time, NaN where no run has a value."""
    return np.sqrt(_nan_mean(np.asarray(x, np.float64) ** 2))


def plot_rms_vs_paper(rows: Sequence[Row], path: Path) -> None:
    """Height RMS per configuration (ensemble, and the 5-95 % range of the per-run RMS) beside
    the paper's Table 1."""
    plt = _pyplot()
    exps = sorted({r.experiment for r in rows})
    keys = list(dict.fromkeys(r.key for r in rows))
    fig, ax = plt.subplots(figsize=(10, 4.8))
    width = 0.8 / (len(exps) + 1)
    x = np.arange(len(keys))
    for k, e in enumerate(exps):
        by = {r.key: r for r in rows if r.experiment == e}
        ens = [by[key].summary["height_m"].ensemble_rms for key in keys]
        lo = [by[key].summary["height_m"].p05_rms for key in keys]
        hi = [by[key].summary["height_m"].p95_rms for key in keys]
        err = np.array([np.subtract(ens, lo), np.subtract(hi, ens)])
        ax.bar(
            x + k * width,
            ens,
            width,
            yerr=np.clip(err, 0, None),
            capsize=2,
            label=f"experiment {e}",
        )
    paper = [next((r.paper_height_m for r in rows if r.key == key), None) for key in keys]
    if any(p is not None for p in paper):
        ax.bar(
            x + len(exps) * width,
            [p if p is not None else 0.0 for p in paper],
            width,
            color="k",
            label="paper (single run)",
        )
    ax.set_xticks(x + width * len(exps) / 2, keys, rotation=35, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("height error RMS, m (bars: 5-95 % of runs)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", axis="y", alpha=0.3)
    _save(plt, fig, path)


def plot_outages(
    campaign: Campaign, results: Sequence[TaskResult], experiment: int, path: Path
) -> None:
    """Height error RMS over the runs against time, per configuration, with the outages shaded."""
    plt = _pyplot()
    runs, t = _runs_on_grid(campaign, results, experiment)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for i, cfg in enumerate(campaign.configurations):
        if cfg.receiver_kf:
            continue
        ax = axes[0] if cfg.scheme == "separate" else axes[1]
        ax.plot(t, _ensemble_rms(np.array([r.height[i] for r in runs])), lw=1, label=cfg.key)
    for ax, title in zip(axes, ("separate scheme", "loose filter and smoother"), strict=True):
        for a, b in campaign.outages(experiment):
            ax.axvspan(a, b, color="0.85")
        ax.set_yscale("log")
        ax.set_ylabel("height error RMS, m")
        ax.set_title(
            f"{title}: experiment {experiment}, {len(runs)} runs (grey: GNSS out)", fontsize=9
        )
        ax.legend(fontsize=7, ncol=2)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].set_xlabel("time, s")
    _save(plt, fig, path)


def plot_bias(
    campaign: Campaign, results: Sequence[TaskResult], experiment: int, path: Path
) -> None:
    """The loose filter's vertical accelerometer bias: the estimate's RMS error over the runs and
    the filter's mean sigma, against time, for each height source."""
    plt = _pyplot()
    runs, t = _runs_on_grid(campaign, results, experiment)
    fig, ax = plt.subplots(figsize=(10, 4.2))
    for i, cfg in enumerate(campaign.configurations):
        if cfg.scheme != "loose" or cfg.smoothed:
            continue
        err = _ensemble_rms(np.array([r.bz_error[i] for r in runs]))
        sig = _ensemble_rms(np.array([r.bz_sigma[i] for r in runs]))
        (line,) = ax.plot(t, err, lw=1.2, label=f"{cfg.key}: RMS error of the estimate")
        ax.plot(t, sig, lw=1, ls="--", color=line.get_color(), label=f"{cfg.key}: filter's sigma")
    spec = campaign.variants[0].filter_spec
    ax.axhline(
        0.5 * spec.imu.accel.bias_sigma, color="k", lw=0.8, ls=":", label="half the initial sigma"
    )
    for src, t_paper in PAPER_BZ_CONVERGENCE_S.items() if campaign.scenario == "paper" else ():
        ax.axvline(t_paper, color="0.5", lw=0.8, ls="-.")
        ax.text(t_paper, ax.get_ylim()[1], f" paper, {src}", fontsize=7, va="top")
    ax.set_xlabel("time, s")
    ax.set_ylabel("vertical accelerometer bias, m/s²")
    ax.set_title(f"experiment {experiment}, {len(runs)} runs", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    _save(plt, fig, path)


def nees_band(runs: int, dof: int = 3, probability: float = 0.95) -> tuple[float, float]:
    """The two-sided band of the mean NEES over ``runs`` independent runs (chi-square with
    ``runs * dof`` degrees of freedom, divided by ``runs``)."""
    a = (1.0 - probability) / 2.0
    k = runs * dof
    return chi2_quantile(a, k) / runs, chi2_quantile(1.0 - a, k) / runs


def plot_nees(
    campaign: Campaign, results: Sequence[TaskResult], experiment: int, path: Path
) -> None:
    """The loose filter's position NEES averaged over the runs against time, with the 95 % band
    for that many runs."""
    plt = _pyplot()
    runs, t = _runs_on_grid(campaign, results, experiment)
    fig, ax = plt.subplots(figsize=(10, 4.2))
    lo, hi = nees_band(len(runs))
    ax.axhspan(lo, hi, color="0.88", label=f"95 % band for {len(runs)} runs")
    ax.axhline(3.0, color="k", lw=0.8)
    for i, cfg in enumerate(campaign.configurations):
        if cfg.scheme != "loose":
            continue
        ax.plot(t, _nan_mean(np.array([r.nees_t[i] for r in runs])), lw=0.8, label=cfg.key)
    for k, (a, b) in enumerate(campaign.outages(experiment)):
        ax.axvspan(a, b, color="tab:orange", alpha=0.08, label="GNSS out" if k == 0 else None)
    ax.set_yscale("log")
    ax.set_xlabel("time, s")
    ax.set_ylabel("position NEES, mean over runs")
    ax.set_title(f"experiment {experiment}: 3 when the sigma is right", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    _save(plt, fig, path)


def write_outputs(
    out_dir: Path,
    campaign: Campaign,
    results: Sequence[TaskResult],
    rows: Sequence[Row],
    header: str,
    notes: dict[str, str],
    failed: Sequence[str],
    sweep: str | None = None,
    footer: str = "",
) -> list[Path]:
    """``runs.parquet``, ``report.md`` and its PNGs in ``out_dir``; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    frame = results_frame(campaign, results)
    parquet = out_dir / "runs.parquet"
    write_atomically(parquet, lambda p: frame.to_parquet(p, index=False))
    written.append(parquet)
    figures = []
    if sweep is None:
        figures.append(("rms_vs_paper.png", "Height error RMS per configuration, beside the paper"))
        plot_rms_vs_paper(rows, out_dir / figures[-1][0])
    for e, outages in campaign.experiments:
        if outages and sweep is None:
            figures.append(
                (f"outages_exp{e}.png", f"Height error through the outages of experiment {e}")
            )
            plot_outages(campaign, results, e, out_dir / figures[-1][0])
        if sweep is None:
            figures.append(
                (f"bias_exp{e}.png", f"Vertical accelerometer bias convergence, experiment {e}")
            )
            plot_bias(campaign, results, e, out_dir / figures[-1][0])
            figures.append(
                (f"nees_exp{e}.png", f"Loose filter position NEES over time, experiment {e}")
            )
            plot_nees(campaign, results, e, out_dir / figures[-1][0])
    written += [out_dir / f for f, _ in figures]
    lines = [
        "# Campaign report",
        "",
        header,
        "",
        "## Accuracy",
        "",
        "Ensemble RMS (all runs and grid times), then the median per-run RMS and its 5-95 % range;",
        "the loose rows add the position NEES (3 when the sigma is right) and the fractions inside",
        "±3σ per NED axis.",
        "",
        "```",
        format_table(rows, sweep, notes),
        "```",
        "",
        "## Accelerometer bias convergence",
        "",
        "```",
        format_convergence(rows, campaign.scenario == "paper"),
        "```",
        "",
    ]
    if notes:
        lines += [
            "## Where the paper's figures cannot be matched",
            "",
            *[f"- **{k}**: {v}." for k, v in notes.items()],
            "",
        ]
    if footer:
        lines += [footer, ""]
    if failed:
        lines += ["## Failed tasks", "", *[f"- {f}" for f in failed], ""]
    for name, title in figures:
        lines += [f"## {title}", "", f"![{title}]({name})", ""]
    report = out_dir / "report.md"
    write_atomically(report, lambda p: p.write_text("\n".join(lines)))
    written.append(report)
    return written
