"""``python -m fuzz``: the long fuzzing run of insreplay's readers (README, "Fuzzing").

Prints one row per reader (inputs, read, refused, crashes, hangs, time, peak memory), saves
every crash and hang as a minimised recipe in ``--save`` (JSON: seed log, operators, splices),
and exits 1 when there was any.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from fuzz.corpus import READERS, seeds
from fuzz.harness import Outcome, failing, run, summarise
from fuzz.mutate import Mutant, minimise


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fuzz", description=__doc__.splitlines()[0])
    p.add_argument("--reader", choices=(*READERS, "all"), default="all")
    p.add_argument("--inputs", type=int, default=10_000, help="inputs per reader")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    p.add_argument("--first", type=int, default=0, help="index of the first input")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timeout", type=float, default=10.0, help="a hang after this, s")
    p.add_argument("--save", type=Path, default=Path("fuzz/findings"))
    p.add_argument("--json", type=Path, help="write the summaries here")
    return p


def _save(folder: Path, reader: str, o: Outcome) -> Path:
    m = Mutant.from_json(o.mutant)
    if o.outcome == "crash" and "worker died" not in o.message:
        m = minimise(seeds(reader)[m.seed], m, failing(reader, o.message))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{reader}-{o.index}.json"
    record = {"reader": reader, "outcome": o.outcome, "message": o.message, **m.as_json()}
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    readers = READERS if args.reader == "all" else (args.reader,)
    head = (
        f"{'reader':<10} {'inputs':>7} {'read':>6} {'refused':>7} {'crashes':>7} {'hangs':>5} "
        f"{'median ms':>9} {'slowest s':>9} {'peak MiB':>8} {'peak/size':>9} {'wall s':>7}"
    )
    print(head)
    summaries, bad = [], 0
    for reader in readers:
        started = time.perf_counter()
        outcomes = []
        for o in run(reader, args.inputs, args.seed, args.workers, args.timeout, args.first):
            outcomes.append(o)
            if o.outcome in ("crash", "hang"):
                bad += 1
                where = _save(args.save, reader, o)
                print(f"  {reader} #{o.index} {o.outcome}: {o.message} -> {where}", flush=True)
        s = summarise(reader, outcomes, time.perf_counter() - started)
        summaries.append(s.as_dict())
        print(
            f"{reader:<10} {s.inputs:>7} {s.read:>6} {s.refused:>7} {s.crashes:>7} {s.hangs:>5} "
            f"{s.median_s * 1e3:>9.1f} {s.slowest_s:>9.2f} {s.peak_rise_max_mib:>8.1f} "
            f"{s.peak_rise_per_input_byte_max:>9.1f} {s.seconds:>7.0f}",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "readers": summaries}, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
