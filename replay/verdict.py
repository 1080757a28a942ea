"""A verdict per scheme from its own statistics: consistent, overconfident, underconfident,
diverged (or unjudged).

**The statistics.**

- Per measurement kind of the loose filter (``replay.loose.Diagnostics.innovations``): the
  mean NIS over the epochs the kind was offered, against its expectation (below), and the
  fraction the gate rejected;
- the filter's GLITCH_RAD-style resets;
- with a truth: the position NEES (``replay.metrics.consistency``: mean of
  ``sum_k (e_k / sigma_k)^2`` over the three NED axes on the judged rows; 3 when consistent).

The separate scheme: against a truth, its NEES alone. Without one, the NIS of its restart
innovations, the fixes against its free INS just before each restart
(``replay.separate.restart_innovations``; 2 expected, judged with the same thresholds); its
restarts are its design (every fix), not a sign of trouble, and do not enter.

**The NIS expectation under the coloured-noise R inflation.** ``Innovations.nis`` is
``y' S_g^-1 y`` with the gate's ``S_g = H P H' + R_g`` (``R_g``: the per-fix variance the
receiver's error has, ``replay.gnss_noise``); the update uses ``R_u = white + gm * (1 + rho) /
(1 - rho)`` (``replay.loose``), and ``Innovations.s_diag`` is ``diag(H P H' + R_u)``. Whatever
the covariance ``C`` of the innovation really is, ``E[NIS] = tr(S_g^-1 C)``. With
``y = e_ins - n``, ``C = H P_true H' + R_g - 2 H cov(e_ins, n)``. The filter's P is built with the
inflated R, so it is conservative: the INS error it really has is smaller than P says, and the
part that is left is largely the slow part of the receiver's coloured error that the INS has
followed, which the covariance term takes back out. So ``C ~ R_g``: on the paper flight the
innovation variance per axis is within 10 % of ``R_g`` (position 115 / 91 m^2 N / E against
104; velocity 0.0111 / 0.0107 / 0.0099 against 0.0101 (m/s)^2). Hence, per epoch and with the
diagonals the filter has (``H P H' = s_diag - R_u``),

    E[NIS] = sum_i R_g,i / (s_diag,i - R_u,i + R_g,i),

below the degrees of freedom by ``H P H' / S_g``: 1.90 of 2 for the position and 2.45 of 3 for
the velocity on the paper flight (measured 1.89 and 2.54), 1.00 of 1 for the baro (its R is
not inflated). The NIS with the update's S (``y_i^2 / s_diag_i``) would be smaller still, by
about the inflation (20 at 10 Hz with tau = 1 s: 0.11 of 2 for the position): that is the
"well below the degrees of freedom by design"; the gate's NIS is the one with a
dimensionless expectation that does not depend on the inflation. The filter keeps both R per
row (``Innovations.r_update``, ``r_gate``).
The magnetometer's R holds the field model's own error (``replay.magnetic.MODEL_SIGMA_T``), a
margin that a log's field may not need (a synthetic flight's has none: its NIS is 0.3 of its
expectation): a low magnetometer NIS is not judged, a high one is.

**The thresholds** (:class:`Thresholds`) were fixed on the Monte Carlo of the paper flight
(``synth.verdict_campaign``) before any real log was looked at; its figures are in
:data:`CAMPAIGN`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from replay.loose import Diagnostics

FloatArray = NDArray[np.float64]
VALUES = ("consistent", "overconfident", "underconfident", "diverged", "unjudged")
#: the kinds whose low NIS is not judged (their R holds a stated model margin)
LOW_NOT_JUDGED = ("mag",)
NEES_DOF = 3  #: the position NEES's degrees of freedom

#: what the campaign measured (``python -m synth.verdict_campaign``: seeds 0-29 of all cases,
#: then seeds 30-49 of matched, over, over_spec and step; both experiments and heights)
CAMPAIGN = """
Figures under the thresholds below (seeds 0-29: all cases; seeds 30-49: matched, over,
over_spec, step); per scheme 200 runs of a case, 120 for under and gyro.
matched: 200 / 200 loose and 200 / 200 separate runs consistent; NIS / expected per run
  baro 0.99-1.03, gnss_position 0.82-1.27, gnss_velocity 0.79-1.30 (mag 0.31, not judged
  low); loose mean NEES / 3 0.20-2.8, separate 0.54-1.5; no resets; at most 0.7 % gated out.
over (all noise 1/3, --gnss-accuracy max): loose 185 / 200 overconfident (baro height: all,
  by the baro NIS, 9.1 of its expectation; GNSS height: 85 / 100, by the NEES alone, since
  the receiver's reported accuracy, the data's, sets the GNSS R; NEES / 3 1.3-18); 8 % of the
  runs reset 1-2 times. Separate: 199 / 200 consistent (its sigma is the receiver's).
over_spec (the same, --gnss-accuracy spec): loose 200 / 200 overconfident (GNSS NIS 8-21 of
  its expectation, 32-79 % gated out, 0-13 resets); separate 200 / 200 overconfident.
under (all noise 3x): loose 120 / 120 underconfident (every NIS 0.09-0.16 of its
  expectation); separate 117 / 120 (NEES / 3 0.06-0.17).
step (GNSS 100 m north from 60 s): loose, experiment 1 (seeds 30-49) 40 / 40 diverged
  (median NEES / 3 179-234, one reset); experiment 2 40 / 40 overconfident only (mean NEES / 3
  63-90, but the outages after the step hold the sigma wide: median NEES / 3 0.3-100).
  Separate: overconfident (mean NEES / 3 14-21).
gyro (1 deg/s unmodelled bias): loose 120 / 120 diverged (velocity NIS 4e4-1e5 of its
  expectation, 17-56 resets); separate diverged in experiment 2 (NEES / 3 1400-4000),
  consistent in experiment 1 (restarted at 10 Hz, it never shows).
separate, restart innovations (the fixes against the free INS before each restart; judged
  only without a truth), seeds 0-9, both experiments and heights, 40 runs a case: NIS /
  expected matched 0.93-1.08, over_spec 8.4-9.7 (overconfident 40 / 40), under 0.10-0.12
  (underconfident 40 / 40); over (--gnss-accuracy max) 0.14-0.17: underconfident, where the
  NEES is consistent, since the max rule takes the receiver's accuracy above the spec's as
  white from fix to fix.
"""


@dataclass(frozen=True)
class Thresholds:
    """Where the verdict changes (fixed on the Monte Carlo, module docstring).

    Attributes
    ----------
    nis_high, nis_low : float
        Mean NIS over its expectation above which a kind is overconfident, below which it is
        underconfident.
    nees_high, nees_low : float
        Position NEES over its 3 degrees of freedom, the same.
    nis_diverged : float
        Mean NIS over its expectation beyond which the scheme has lost the vehicle.
    nees_diverged : float
        Median per-sample position NEES over 3 beyond which it has (the typical sample
        ``sqrt(nees_diverged)`` sigma off; the median, since an overconfident filter's mean
        NEES has a heavy tail: up to 23 times 3 on the campaign's mis-tuned runs).
    rejected_high : float
        Fraction of a kind's measurements gated out beyond which the scheme is overconfident
        (at most ``1 - gate_probability``, 0.1 %, when consistent).
    resets_diverged : int
        Resets to the receiver (or baro) from which on the scheme has lost the vehicle; fewer
        are named among the reasons.
    min_epochs : int
        Fewer epochs of a kind than this: the kind is not judged.
    """

    nis_high: float = 2.0
    nis_low: float = 0.5
    nees_high: float = 3.0
    nees_low: float = 0.15
    nis_diverged: float = 100.0
    nees_diverged: float = 150.0
    rejected_high: float = 0.05
    resets_diverged: int = 20
    min_epochs: int = 20


DEFAULT_THRESHOLDS = Thresholds()


@dataclass(frozen=True)
class KindStatistics:
    """One measurement kind's NIS statistics.

    Attributes
    ----------
    kind : str
    epochs : int
        Epochs with a finite NIS.
    rows : float
        Mean number of rows per epoch (the NIS's degrees of freedom).
    mean_nis : float
        Mean of the gate's NIS.
    expected_nis : float
        Its expectation (module docstring), the mean of the per-epoch expectations.
    rejected : int
        Gated out.
    """

    kind: str
    epochs: int
    rows: float
    mean_nis: float
    expected_nis: float
    rejected: int

    @property
    def ratio(self) -> float:
        """Mean NIS over its expectation (1 when consistent)."""
        return self.mean_nis / self.expected_nis if self.expected_nis > 0 else math.nan

    @property
    def rejected_fraction(self) -> float:
        return self.rejected / self.epochs if self.epochs else math.nan


@dataclass(frozen=True)
class Verdict:
    """A scheme's verdict and what it was drawn from.

    Attributes
    ----------
    value : str
        One of :data:`VALUES`.
    reasons : tuple of str
        Short human-readable reasons, each naming its statistic.
    kinds : tuple of KindStatistics
        Per measurement kind (empty for the separate scheme).
    nees : float or None
        Position NEES against truth (None without one).
    resets : int or None
        The loose filter's resets (None for the separate scheme).
    nees_median : float or None
        Median of the per-sample position NEES (None without a truth).
    """

    value: str
    reasons: tuple[str, ...]
    kinds: tuple[KindStatistics, ...] = ()
    nees: float | None = None
    resets: int | None = None
    thresholds: Thresholds = field(default=DEFAULT_THRESHOLDS, repr=False)
    nees_median: float | None = None

    def as_dict(self) -> dict:
        """The JSON form: ``{"verdict", "reasons", "statistics"}``."""
        return {
            "verdict": self.value,
            "reasons": list(self.reasons),
            "statistics": {
                "nis": {
                    k.kind: {
                        "mean": _finite(k.mean_nis),
                        "expected": _finite(k.expected_nis),
                        "rows": k.rows,
                        "epochs": k.epochs,
                        "rejected_fraction": _finite(k.rejected_fraction),
                    }
                    for k in self.kinds
                },
                "position_nees": None if self.nees is None else _finite(self.nees),
                "position_nees_median": None
                if self.nees_median is None
                else _finite(self.nees_median),
                "resets": self.resets,
            },
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def expected_nis(s_diag: FloatArray, r_update: FloatArray, r_gate: FloatArray) -> FloatArray:
    """Per epoch, ``E[NIS] = sum_i R_g,i / (s_diag,i - R_u,i + R_g,i)`` over the rows with a
    finite ``s_diag`` (module docstring), (k,).

    Parameters
    ----------
    s_diag : (k, m) float64
        ``diag(H P H' + R_u)`` (``Innovations.s_diag``).
    r_update, r_gate : (k, m) float64
        The update's and the gate's R at those epochs.
    """
    s = np.atleast_2d(s_diag)
    hph = np.maximum(s - r_update, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        terms = r_gate / (hph + r_gate)
    return np.sum(np.where(np.isfinite(s) & np.isfinite(terms), terms, 0.0), axis=1)


def kind_statistics(diagnostics: Diagnostics) -> tuple[KindStatistics, ...]:
    """The NIS statistics of each measurement kind the filter was offered."""
    out = []
    for kind, inn in diagnostics.innovations.items():
        ok = np.isfinite(inn.nis)
        s = np.atleast_2d(inn.s_diag.reshape(inn.s_diag.shape[0], -1))[ok]
        rows = np.sum(np.isfinite(s), axis=1)
        if not ok.any():
            out.append(KindStatistics(kind, 0, 0.0, math.nan, math.nan, 0))
            continue
        m = s.shape[1]
        ru = np.atleast_2d(inn.r_update.reshape(inn.r_update.shape[0], -1))[ok][:, :m]
        rg = np.atleast_2d(inn.r_gate.reshape(inn.r_gate.shape[0], -1))[ok][:, :m]
        expected = expected_nis(s, ru, rg)
        out.append(
            KindStatistics(
                kind,
                int(ok.sum()),
                float(rows.mean()),
                float(np.mean(inn.nis[ok])),
                float(np.mean(expected)),
                int(np.sum(~inn.accepted[ok])),
            )
        )
    return tuple(out)


def verdict(
    diagnostics: Diagnostics | None,
    nees: float | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
    nees_median: float | None = None,
) -> Verdict:
    """The verdict of one scheme.

    Parameters
    ----------
    diagnostics : Diagnostics or None
        The loose filter's (None: a scheme without innovations, the separate one).
    nees : float or None
        Position NEES against truth (``replay.metrics.consistency(...).nees``), None without a
        truth (or not finite).
    thresholds : Thresholds
    nees_median : float or None
        The median of the per-sample position NEES, for divergence (default: ``nees``).
    """
    th = thresholds
    if nees is not None and not math.isfinite(nees):
        nees = None
    kinds = kind_statistics(diagnostics) if diagnostics is not None else ()
    resets = diagnostics.resets if diagnostics is not None else None
    judged = [k for k in kinds if k.epochs >= th.min_epochs and math.isfinite(k.ratio)]
    if not judged and nees is None:
        why = "no statistics: no innovations" + (
            " and no truth" if diagnostics is None else " with enough epochs and no truth"
        )
        return Verdict("unjudged", (why,), kinds, None, resets, th)
    diverged, over, under = [], [], []

    def nis_text(k: KindStatistics) -> str:
        return f"mean NIS of {k.kind} {k.mean_nis:.3g} against {k.expected_nis:.2g} expected"

    nees_text = f"position NEES {nees:.3g} against {NEES_DOF} expected" if nees is not None else ""
    if resets is not None and resets >= th.resets_diverged:
        diverged.append(f"{resets} resets to the receiver")
    for k in judged:
        if k.ratio > th.nis_diverged:
            diverged.append(nis_text(k))
        elif k.ratio > th.nis_high:
            over.append(nis_text(k))
        elif k.ratio < th.nis_low and k.kind not in LOW_NOT_JUDGED:
            under.append(nis_text(k))
        if k.rejected_fraction > th.rejected_high:
            over.append(f"{100 * k.rejected_fraction:.0f} % of {k.kind} gated out")
    if nees is not None:
        typical = nees if nees_median is None or not math.isfinite(nees_median) else nees_median
        if typical > th.nees_diverged * NEES_DOF:
            what = "median" if typical is nees_median else "mean"
            diverged.append(f"{what} position NEES {typical:.3g} against {NEES_DOF} expected")
        elif nees > th.nees_high * NEES_DOF:
            over.append(nees_text)
        elif nees < th.nees_low * NEES_DOF:
            under.append(nees_text)
    if resets and resets < th.resets_diverged:
        over.append(f"{resets} resets to the receiver")
    if diverged:
        return Verdict("diverged", tuple(diverged + over), kinds, nees, resets, th, nees_median)
    if over:
        return Verdict("overconfident", tuple(over + under), kinds, nees, resets, th, nees_median)
    if under:
        return Verdict("underconfident", tuple(under), kinds, nees, resets, th, nees_median)
    within = [f"mean NIS of {k.kind} {k.ratio:.2f} of its expectation" for k in judged]
    if nees is not None:
        within.append(nees_text)
    return Verdict("consistent", tuple(within), kinds, nees, resets, th, nees_median)


def verdict_of(
    result,
    reference_kind: str,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> Verdict:
    """The verdict of a ``replay.pipeline.SchemeResult``: its diagnostics, and its position
    NEES on the judged rows when ``reference_kind`` is ``"truth"``.

    The separate scheme's restart innovations (``replay.separate.restart_innovations``) judge
    it only where there is no truth: against a truth its NEES says directly what they say
    about its model of the receiver, which takes the receiver's reported accuracy above the
    spec's as white from fix to fix (``--gnss-accuracy max``); 0.1 s apart it is not, and
    their NIS reads underconfident in the campaign's ``over`` case, where the NEES is right.
    """
    from replay.metrics import consistency

    diagnostics = result.diagnostics
    if reference_kind == "truth" and result.key == "separate":
        diagnostics = None  # judged on the NEES, as the campaign fixed it
    nees = median = None
    if reference_kind == "truth" and result.solution.sigma_position_n is not None:
        rows = result.judged
        e, sigma = result.errors.position_n[rows], result.solution.sigma_position_n[rows]
        nees = consistency(e, sigma).nees
        ok = np.all(np.isfinite(e) & np.isfinite(sigma) & (sigma > 0), axis=1)
        if ok.any():
            median = float(np.median(np.sum((e[ok] / sigma[ok]) ** 2, axis=1)))
    return verdict(diagnostics, nees, thresholds, median)
