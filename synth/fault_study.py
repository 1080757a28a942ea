"""What each sensor fault does to each scheme: ``python -m synth.fault_study`` (README, "Faults").

For every fault of :data:`CASES` the same flight (the paper's scenario, one seed) is simulated
with and without it, written as MCAP and read back (so that the reader's cleaning takes part, as
for a user), and replayed with both schemes. The fault's effect is the paired difference of the
two runs' errors against the truth, which takes out everything the fault did not do:

* **growth**: the largest rise of the horizontal and of the height error over the clean run's,
  from the fault to the end, m;
* **recovered after**: from the fault's end to the last time either rise exceeds
  :data:`RECOVERED_M`, s (0: never exceeded; "no" when it still does at the end, as after a step
  in the receiver's position, which the filter follows once it takes the receiver back);
* **follows the step after**: for a GNSS step, from the step until the horizontal error has
  risen by 90 % of it (the reset policy taking the receiver back), s;
* the loose filter's rejections by kind and resets, and what the reader dropped (its
  plausibility limits, duplicated and backward stamps), beyond the clean run's; each scheme's
  verdict (and, for the IMU's saturated and stuck axes, what the verdict names).

A clock jump moves the faulty run's later stamps; they are mapped back before the difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import FlightLog
from replay.formats.mcap_log import write_mcap
from replay.logs import read_log
from replay.pipeline import ReplayConfig, ReplayResult, SchemeResult, replay_log
from replay.specs import load_spec
from synth.faults import Fault, apply_faults, parse_fault
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

FloatArray = NDArray[np.float64]

#: the faults of the table, at 60 s into a 120 s paper flight
CASES = (
    "gnss-spike@60:50",
    "gnss-spike@60:100",
    "gnss-spike@60:500",
    "gnss-step@60:20",
    "gnss-step@60:100",
    "gnss-velocity@60:5",
    "gnss-velocity@60:20:1",
    "gnss-multipath@60:15:10",
    "baro-spike@60:50",
    "baro-step@60:10",
    "imu-dropout@60::0.05",
    "imu-dropout@60::0.5",
    "imu-duplicate@60:10",
    "imu-reorder@60:10",
    "accel-saturation@60:z:0.5",
    "gyro-saturation@60:z:0.5",
    "accel-stuck@60:z:2",
    "gyro-stuck@60:x:2",
    "clock-jump@60:5",
    "clock-jump@60:-2",
)
DURATION_S = 120.0
SEED = 4
#: a rise of the error below this counts as recovered, m
RECOVERED_M = 1.0
SCHEMES = ("loose", "separate")


@dataclass(frozen=True)
class Effect:
    """One fault's effect on one scheme (module docstring)."""

    fault: str
    scheme: str
    horizontal_growth_m: float
    height_growth_m: float
    recovered_after_s: float | None
    follows_step_after_s: float | None
    rejected: dict[str, int]
    dropped: dict[str, int]
    resets: int
    verdict: str
    reasons: tuple[str, ...]

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def flight(seed: int = SEED, duration_s: float = DURATION_S, spec: str = "vn100") -> FlightLog:
    """The study's flight: the paper's scenario on the vn100 spec (or another)."""
    return simulate(
        load_scenario("paper"),
        load_spec(spec),
        SimulationConfig(seed=seed, duration_s=duration_s),
    )


@dataclass(frozen=True)
class Run:
    """A replay and what its reader dropped (``{stream: {reason: count}}``)."""

    result: ReplayResult
    skipped: dict[str, dict[str, int]]


def replay_as_user(log: FlightLog, folder: Path, name: str) -> Run:
    """``log`` written as MCAP, read back and replayed with both schemes (the defaults
    ``insreplay`` takes for it)."""
    path = folder / f"{name}.mcap"
    write_mcap(path, log)
    read = read_log(path)
    with warnings.catch_warnings():  # the fast-rotation warning of a gyro fault: in the notes
        warnings.simplefilter("ignore", UserWarning)
        result = replay_log(read, ReplayConfig.for_log(read), name=str(path))
    return Run(result, read.metadata.get("skipped") or {})


def _extra(counts: dict[str, int], base: dict[str, int]) -> dict[str, int]:
    """The counts beyond the clean run's, where there are any."""
    return {k: n - base.get(k, 0) for k, n in counts.items() if n - base.get(k, 0)}


def _dropped(clean: Run, faulty: Run) -> dict[str, int]:
    """What the faulty run's reader dropped beyond the clean run's, ``"stream: reason"``."""

    def flat(run: Run) -> dict[str, int]:
        return {f"{s}: {r}": n for s, reasons in run.skipped.items() for r, n in reasons.items()}

    return _extra(flat(faulty), flat(clean))


def _clean_time(t: FloatArray, faults: Sequence[Fault]) -> FloatArray:
    """The faulty run's times on the clean run's clock (clock jumps undone)."""
    out = np.asarray(t, float).copy()
    for f in reversed(faults):
        if f.kind == "clock-jump":
            shift = float(f.size)
            later = out >= f.t_s + max(shift, 0.0)
            out[later] -= shift
    return out


def scheme_result(result: ReplayResult, scheme: str) -> SchemeResult:
    """The replay's result of ``scheme`` (``"loose"``, ``"separate"``: the first key it
    starts)."""
    return result.schemes[next(k for k in result.schemes if k.startswith(scheme))]


def _errors(res: SchemeResult) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t, horizontal, |height|) errors of a scheme on its judged rows."""
    e = res.errors.position_n[res.judged]
    t = res.errors.t[res.judged]
    return t, np.hypot(e[:, 0], e[:, 1]), np.abs(e[:, 2])


def effect(clean_run: Run, faulty_run: Run, faults: Sequence[Fault], scheme: str) -> Effect:
    """The paired effect of ``faults`` on ``scheme`` (module docstring)."""
    ref = scheme_result(clean_run.result, scheme)
    res = scheme_result(faulty_run.result, scheme)
    t0, h0, v0 = _errors(ref)
    t1, h1, v1 = _errors(res)
    t1c = _clean_time(t1, faults)
    start = min(f.t_s for f in faults)
    end = max(f.t_s + (f.duration_s if f.duration_s and math.isfinite(f.duration_s) else 0.0)
              for f in faults)  # fmt: skip
    after = (t1c >= start) & np.isfinite(h1) & np.isfinite(v1)
    rise_h = h1[after] - np.interp(t1c[after], t0, h0)
    rise_v = v1[after] - np.interp(t1c[after], t0, v0)
    tt = t1c[after]
    over = (np.abs(rise_h) > RECOVERED_M) | (np.abs(rise_v) > RECOVERED_M)
    recovered: float | None
    if not over.any():
        recovered = 0.0
    elif over[-1]:
        recovered = None
    else:
        recovered = max(0.0, float(tt[over][-1]) - end)
    follows = None
    steps = [f for f in faults if f.kind == "gnss-step"]
    if steps:
        reached = np.flatnonzero(rise_h >= 0.9 * float(steps[0].size))
        follows = float(tt[reached[0]] - steps[0].t_s) if reached.size else None
    rejected, resets = {}, 0
    if res.diagnostics is not None and scheme == "loose":
        base = ref.diagnostics.rejected if ref.diagnostics is not None else {}
        rejected = _extra(res.diagnostics.rejected, base)
        resets = res.diagnostics.resets - (ref.diagnostics.resets if ref.diagnostics else 0)
    v = res.verdict
    return Effect(
        fault=", ".join(f.text() for f in faults),
        scheme=res.name,
        horizontal_growth_m=float(np.max(rise_h, initial=0.0)),
        height_growth_m=float(np.max(rise_v, initial=0.0)),
        recovered_after_s=recovered,
        follows_step_after_s=follows,
        rejected=rejected,
        dropped=_dropped(clean_run, faulty_run),
        resets=int(resets),
        verdict=v.value if v is not None else "unjudged",
        reasons=tuple(v.reasons) if v is not None else (),
    )


def study(cases: Sequence[str] = CASES, seed: int = SEED, spec_name: str = "vn100") -> list[Effect]:
    """The effects of every case on both schemes."""
    base = flight(seed, spec=spec_name)
    spec = load_spec(spec_name)
    out = []
    with tempfile.TemporaryDirectory(prefix="insreplay-faults-") as d:
        folder = Path(d)
        clean = replay_as_user(base, folder, "clean")
        for k, text in enumerate(cases):
            faults = [parse_fault(part) for part in text.split(",")]
            faulty = replay_as_user(apply_faults(base, faults, seed, spec.imu), folder, f"f{k}")
            out += [effect(clean, faulty, faults, s) for s in SCHEMES]
    return out


def _fmt(x: float | None, none: str = "no") -> str:
    return none if x is None else f"{x:.1f}"


def format_table(effects: Sequence[Effect]) -> str:
    """The markdown table of :func:`study`."""
    lines = [
        "| fault | scheme | horizontal growth m | height growth m | recovered after s | "
        "follows the step after s | rejected by the filter | dropped by the reader | resets "
        "| verdict |",
        "|---|---|---:|---:|---:|---:|---|---|---:|---|",
    ]
    for e in effects:
        rejected = ", ".join(f"{k} {n:+d}" for k, n in e.rejected.items()) or "-"
        dropped = ", ".join(f"{k} {n:+d}" for k, n in e.dropped.items()) or "-"
        named = [r for r in e.reasons if r.startswith("IMU ")]
        verdict = e.verdict + (f" ({'; '.join(named)})" if named else "")
        lines.append(
            f"| `{e.fault}` | {e.scheme} | {e.horizontal_growth_m:.2f} | {e.height_growth_m:.2f} "
            f"| {_fmt(e.recovered_after_s)} | {_fmt(e.follows_step_after_s, '-')} | {rejected} "
            f"| {dropped} "
            f"| {e.resets if e.scheme.startswith('loose') else '-'} | {verdict} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m synth.fault_study", description=__doc__.splitlines()[0]
    )
    p.add_argument("--seed", type=int, default=SEED)
    p.add_argument("--spec", default="vn100", help="the sensors' spec (default: vn100)")
    p.add_argument("--fault", action="append", help="a case instead of the table's (repeatable)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = p.parse_args(argv)
    effects = study(tuple(args.fault) if args.fault else CASES, args.seed, args.spec)
    if args.json:
        import json

        print(json.dumps([e.as_dict() for e in effects], indent=1))
    else:
        print(
            f"paper flight, {args.spec}, seed {args.seed}, {DURATION_S:g} s; each fault against "
            "the same flight without it\n"
        )
        print(format_table(effects))
    return 0


if __name__ == "__main__":
    sys.exit(main())
