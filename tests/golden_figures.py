"""Golden accuracy figures: what ``insreplay LOG --smooth --json`` reports on fixed flights.

Each case is a bundled sample log, or a short flight synthesized here from a stated seed (the
paper flight's first 60 s with the ``mems`` spec and its IMU at 50 Hz, as an ArduPilot log
would hold it, written as a tlog). For each scheme the golden file keeps the RMS and maximum of
every accuracy figure, the sample count and the position NEES; ``tests/test_golden.py`` holds
today's figures to them at ``RELATIVE`` (2 %).

Regenerate after a change that moves a figure on purpose, and say why in the commit::

    python tests/golden_figures.py          # rewrite tests/golden/*.json
    python tests/golden_figures.py --diff   # print what would change, write nothing
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
SAMPLE_LOGS = ROOT / "sample_logs"
RELATIVE = 0.02  #: relative tolerance of a golden figure
ABSOLUTE = {"m": 2e-3, "mps": 2e-4, "deg": 2e-3, "nees": 2e-2}  #: floors, by unit

#: the synthesized ArduPilot-like case: paper flight, experiment 1, first 60 s, mems at 50 Hz
ARDUPILOT_LIKE = {"seed": 7, "duration_s": 60.0, "imu_rate_hz": 50.0, "spec": "mems"}
CASES = ("paper_exp1.mcap", "paper_exp2.mcap", "paper_exp2.tlog", "ardupilot_like_60s.tlog")


def _synthesize(path: Path) -> None:
    """Write the ArduPilot-like flight (``ARDUPILOT_LIKE``) to ``path``."""
    from replay.formats.tlog import write_tlog
    from replay.specs import load_spec, with_imu_rate
    from synth.scenario import load_scenario
    from synth.simulate import SimulationConfig, simulate

    c = ARDUPILOT_LIKE
    spec = with_imu_rate(load_spec(c["spec"]), c["imu_rate_hz"])
    flight = simulate(
        load_scenario("paper"),
        spec,
        SimulationConfig(seed=c["seed"], duration_s=c["duration_s"], truth_rate_hz=10.0),
    )
    write_tlog(path, flight)


def case_path(case: str, workdir: Path) -> Path:
    """The log of one case: a sample log, or the synthesized flight written into ``workdir``."""
    if case.startswith("ardupilot_like"):
        path = workdir / case
        if not path.exists():
            _synthesize(path)
        return path
    return SAMPLE_LOGS / case


def figures(path: Path, extra: tuple[str, ...] = ()) -> dict:
    """What the CLI reports for one log, reduced to the figures the goldens hold."""
    from replay.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([str(path), "--smooth", "--json", *extra])
    if code != 0:
        raise RuntimeError(f"insreplay exited {code} on {path}: {out.getvalue()}")
    report = json.loads(out.getvalue())
    schemes = {}
    for key, s in report["schemes"].items():
        entry = {"label": s["label"], "samples": s["samples"], "rms": s["rms"], "max": s["max"]}
        c = s.get("consistency")
        entry["position_nees"] = c["position_nees"] if c else None
        schemes[key] = entry
    return {
        "reference_kind": report["reference_kind"],
        "init": report["init"]["method"],
        "schemes": schemes,
    }


def _unit(name: str) -> str:
    if name.endswith("_deg"):
        return "deg"
    if name.endswith("_mps"):
        return "mps"
    return "nees" if name == "position_nees" else "m"


def compare(golden: dict, now: dict) -> list[str]:
    """Every figure that moved by more than the tolerance, as readable lines (empty: equal)."""
    problems = []
    for key in ("reference_kind", "init"):
        if golden[key] != now[key]:
            problems.append(f"{key}: {golden[key]!r} -> {now[key]!r}")
    if set(golden["schemes"]) != set(now["schemes"]):
        problems.append(f"schemes: {sorted(golden['schemes'])} -> {sorted(now['schemes'])}")
    for scheme, g in golden["schemes"].items():
        n = now["schemes"].get(scheme)
        if n is None:
            continue
        pairs = [("samples", g["samples"], n["samples"]), ("label", g["label"], n["label"])]
        pairs += [(f"rms.{k}", v, n["rms"].get(k)) for k, v in g["rms"].items()]
        pairs += [(f"max.{k}", v, n["max"].get(k)) for k, v in g["max"].items()]
        pairs.append(("position_nees", g["position_nees"], n["position_nees"]))
        for name, a, b in pairs:
            if isinstance(a, str) or name == "samples":
                if a != b:
                    problems.append(f"{scheme} {name}: {a!r} -> {b!r}")
                continue
            if a is None or b is None:
                if a is not b:
                    problems.append(f"{scheme} {name}: {a} -> {b}")
                continue
            limit = max(RELATIVE * abs(a), ABSOLUTE[_unit(name.split(".")[-1])])
            if not math.isfinite(b) or abs(a - b) > limit:
                problems.append(f"{scheme} {name}: {a:.6g} -> {b:.6g} (limit +-{limit:.3g})")
    return problems


def golden_file(case: str) -> Path:
    return GOLDEN / (case.replace(".", "_") + ".json")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--diff", action="store_true", help="print the changes, write nothing")
    args = parser.parse_args(argv)
    GOLDEN.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for case in CASES:
            now = figures(case_path(case, Path(tmp)))
            target = golden_file(case)
            if args.diff:
                old = json.loads(target.read_text()) if target.exists() else None
                lines = compare(old, now) if old else ["(new)"]
                print(f"{case}: " + ("unchanged" if not lines else "\n  ".join(["", *lines])))
                continue
            now = {"case": case, **now}
            if case.startswith("ardupilot_like"):
                now["synthesized"] = ARDUPILOT_LIKE
            target.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
            print(f"wrote {target.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
