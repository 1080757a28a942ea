"""What ``insreplay`` prints: the accuracy table per log, and the same as one JSON object."""

from __future__ import annotations

import math
from typing import Any

from replay.metrics import consistency
from replay.pipeline import ACCURACY_KEYS, ReplayResult

_HEADINGS = {
    "horizontal_m": "horizontal m",
    "height_m": "height m",
    "velocity_mps": "velocity m/s",
    "attitude_deg": "attitude deg",
}


def _finite(x: float) -> float | None:
    return x if isinstance(x, float | int) and math.isfinite(x) else None


def summary(result: ReplayResult) -> dict[str, Any]:
    """The run as a JSON-ready dict with stable keys.

    ``{"log", "reference_kind", "reference", "init": {"method", "note", "t_s"},
    "gnss_gaps_s", "reference_attitude_unused_s", "reference_unusable_s", "notes", "schemes":
    {key: {"label",
    "samples", "rms": {...}, "max": {...}, "rejected", "resets", "consistency"}}}``;
    RMS and max keys are ``horizontal_m``, ``height_m``, ``velocity_mps``, ``attitude_deg``;
    a value with nothing to compare is null.
    """
    schemes: dict[str, Any] = {}
    for key, s in result.schemes.items():
        entry: dict[str, Any] = {
            "label": s.name,
            "samples": s.accuracy.samples,
            "rms": {k: _finite(s.accuracy.rms[k]) for k in ACCURACY_KEYS},
            "max": {k: _finite(s.accuracy.max[k]) for k in ACCURACY_KEYS},
        }
        if s.verdict is not None:
            judged = s.verdict.as_dict()
            entry["verdict"], entry["reasons"] = judged["verdict"], judged["reasons"]
            entry["verdict_statistics"] = judged["statistics"]
        if s.diagnostics is not None:
            entry["rejected"] = dict(s.diagnostics.rejected)
            entry["resets"] = s.diagnostics.resets
        if result.reference.kind == "truth" and s.solution.sigma_position_n is not None:
            c = consistency(s.errors.position_n[s.judged], s.solution.sigma_position_n[s.judged])
            entry["consistency"] = {
                "position_nees": _finite(c.nees),
                "position_within_3sigma": [_finite(float(w)) for w in c.within_3sigma],
            }
        schemes[key] = entry
    return {
        "log": result.log,
        "reference_kind": result.reference.kind,
        "reference": result.reference.label,
        "init": {
            "method": result.init.method,
            "label": result.init.label,
            "note": result.init.note,
            "t_s": result.start_t,
        },
        "gnss_gaps_s": [[round(a, 3), round(b, 3)] for a, b in result.gnss_gaps],
        "reference_attitude_unused_s": [
            [round(a, 3), round(b, 3)] for a, b in result.reference_unused
        ],
        "reference_unusable_s": [[round(a, 3), round(b, 3)] for a, b in result.reference_unusable],
        "notes": dict(result.notes),
        "schemes": schemes,
    }


def _cell(x: float, digits: int) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def _name_parts(name: str) -> tuple[str, str]:
    """A scheme's name as the table's first column shows it, and what the line below the row
    adds: the name up to its first " (" or "; ", and the rest. The autopilot's row names its
    source there (over 130 characters on a PX4 log, which made every row of the table as
    wide); a scheme's own name (``loose/baro``, ``separate/gnss/0.2Hz/kf``) has neither.
    """
    cuts = [i for i in (name.find(" ("), name.find("; ")) if i > 0]
    if not cuts:
        return name, ""
    cut = min(cuts)
    return name[:cut], name[cut:].removeprefix(";").strip()


def format_table(result: ReplayResult) -> str:
    """The accuracy table of one log, for a terminal."""
    ref = result.reference
    lines = [
        f"{result.log}",
        f"  compared against: {ref.label}  [{ref.kind}]",
        f"  start: {result.start_t:.3f} s, {result.init.label}: {result.init.note}",
    ]
    if result.gnss_gaps:
        gaps = ", ".join(f"{a:.1f}-{b:.1f}" for a, b in result.gnss_gaps)
        lines.append(f"  GNSS gaps (s): {gaps}")
    names = {key: _name_parts(s.name) for key, s in result.schemes.items()}
    width = max([len(shown) for shown, _ in names.values()] + [6])
    head = f"  {'scheme':{width}s} {'verdict':14s} {'samples':>8s}"
    sub = f"  {'':{width}s} {'':14s} {'':>8s}"
    for k in ACCURACY_KEYS:
        head += f" | {_HEADINGS[k]:^15s}"
        sub += f" | {'rms':>7s} {'max':>7s}"
    lines += [head, sub]
    for key, s in result.schemes.items():
        verdict = s.verdict.value if s.verdict is not None else "-"
        shown, rest = names[key]
        row = f"  {shown:{width}s} {verdict.upper():14s} {s.accuracy.samples:8d}"
        for k in ACCURACY_KEYS:
            d = 3 if k in ("height_m", "velocity_mps", "attitude_deg") else 2
            row += f" | {_cell(s.accuracy.rms[k], d):>7s} {_cell(s.accuracy.max[k], d):>7s}"
        lines.append(row)
        if rest:
            lines.append(f"  {'':{width}s} {rest}")
        if s.verdict is not None and s.verdict.reasons:
            lines.append(f"  {'':{width}s} {'; '.join(s.verdict.reasons)}")
        if s.diagnostics is not None and (s.diagnostics.rejected or s.diagnostics.resets):
            lines.append(
                f"  {'':{width}s} gated out: {s.diagnostics.rejected}, "
                f"resets: {s.diagnostics.resets}"
            )
    for k, v in result.notes.items():
        lines.append(f"  {k}: {v}")
    return "\n".join(lines)
