"""The fuzzing harness (``fuzz/``): its mutations, a short run of every reader, the crashing
inputs the long runs found (as recipes over our own synthetic logs), and no code run from input.

The long run's time and memory limits are not asserted here (README, "Fuzzing"): only that
nothing but the tool's own one-line error escapes a reader.
"""

from __future__ import annotations

import ast
import itertools
import json
import math
import os
import signal
import struct
from pathlib import Path

import numpy as np
import pytest

from fuzz import mutate
from fuzz.corpus import READERS, SEEDS, seed_path, seeds
from fuzz.harness import SUFFIX, check, run, summarise
from fuzz.mutate import Mutant, apply, minimise, mutant, records

ROOT = Path(__file__).resolve().parent.parent
CASES = sorted((Path(__file__).parent / "fuzz_cases").glob("*.json"))
#: inputs per reader in CI (the long run takes 10 000)
SHORT_RUN = 60


@pytest.fixture(scope="module", params=READERS)
def reader(request):
    return request.param


def _check_bytes(tmp_path: Path, reader: str, blob: bytes) -> tuple[str, str]:
    path = tmp_path / f"input{SUFFIX[reader]}"
    path.write_bytes(blob)
    outcome, message, _, _ = check(path)
    return outcome, message


def test_a_short_run_of_each_reader_raises_nothing_but_its_own_error(tmp_path, reader):
    data = seeds(reader)
    bad = []
    for index in range(SHORT_RUN):
        m = mutant(data, reader, 20261220, index)
        outcome, message = _check_bytes(tmp_path, reader, apply(data[m.seed], m.splices))
        assert outcome in ("read", "refused", "crash")
        if outcome == "crash":
            bad.append(f"#{index} {m.operators}: {message}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("case", CASES, ids=[c.stem for c in CASES])
def test_the_inputs_that_once_crashed_are_read_or_refused(tmp_path, case):
    record = json.loads(case.read_text())
    m = Mutant.from_json(record)
    blob = apply(seeds(record["reader"])[m.seed], m.splices)
    outcome, message = _check_bytes(tmp_path, record["reader"], blob)
    assert outcome in ("read", "refused"), f"{case.name} (was: {record['message']}): {message}"


def test_the_clean_seeds_read(tmp_path, reader):
    for name, blob in seeds(reader).items():
        assert _check_bytes(tmp_path, reader, blob) == ("read", ""), name


def test_a_mutant_is_the_same_from_its_seed_and_index_and_from_its_recipe(reader):
    data = seeds(reader)
    for index in range(10):
        a, b = mutant(data, reader, 7, index), mutant(data, reader, 7, index)
        assert a == b
        again = Mutant.from_json(json.loads(json.dumps(a.as_json())))
        assert apply(data[again.seed], again.splices) == apply(data[a.seed], a.splices)
    assert mutant(data, reader, 7, 0) != mutant(data, reader, 8, 0)


def test_the_record_scanners_walk_the_whole_seed(reader):
    for name, blob in seeds(reader).items():
        recs = records(blob, reader)
        assert len(recs) > 30, name
        trailer = len(mutate.MCAP_MAGIC) if reader == "mcap" else 0
        assert recs[-1].end == len(blob) - trailer, name
        assert all(a.end == b.start for a, b in itertools.pairwise(recs)), name


def test_each_operator_changes_the_bytes_of_its_format():
    rng = np.random.default_rng(3)
    for reader in READERS:
        data = seeds(reader)[SEEDS[reader][0]]
        for name in mutate.FORMAT_OPERATORS[reader]:
            changed = any(
                apply(data, mutate.OPERATORS[name](data, rng, reader)) != data for _ in range(5)
            )
            assert changed, (reader, name)


def test_tlog_values_are_set_with_a_good_crc():
    """The NaN written into a MAVLink 2 frame reaches pymavlink's parser, CRC accepted."""
    from pymavlink.dialects.v20 import ardupilotmega

    data = seeds("tlog")["insreplay.tlog"]
    rng = np.random.default_rng(5)
    splices = mutate.op_tlog_values(data, rng, "tlog")
    (pos, n, frame) = splices[0]
    assert frame != data[pos : pos + n]
    parser = ardupilotmega.MAVLink(None)
    parser.robust_parsing = False
    msg = parser.parse_char(frame)
    assert msg is not None and msg.get_type() != "BAD_DATA"
    floats = np.frombuffer(frame[10:-2][: (len(frame) - 12) // 4 * 4], "<f4")
    special = [struct.pack("<f", float(v)) in mutate.FLOATS32 for v in floats]
    assert any(special) or any(not math.isfinite(float(v)) for v in floats)


def test_minimise_keeps_only_the_splices_that_matter():
    data = bytes(1000)
    splices = ((10, 1, b"\x01"), (500, 0, b"\xde\xad\xbe\xef"), (900, 1, b"\x02"))
    m = Mutant("s", ("flip",) * 3, splices)
    small = minimise(data, m, lambda b: b"\xde" in b)
    assert small.splices == ((500, 0, b"\xde"),)


def test_the_harness_reports_slow_inputs_as_hangs_and_goes_on():
    """With a limit far below a read's time, every input after a worker's first (which
    includes its start) is a hang, and every input is accounted for."""
    outcomes = sorted(run("tlog", 3, run_seed=1, workers=1, timeout_s=1e-4), key=lambda o: o.index)
    assert [o.index for o in outcomes] == [0, 1, 2]
    assert outcomes[0].outcome in ("read", "refused")
    assert [o.outcome for o in outcomes[1:]] == ["hang", "hang"], outcomes
    s = summarise("tlog", outcomes, 1.0)
    assert s.inputs == 3 and s.hangs == 2 and s.crashes == 0


def _children() -> list[int]:
    """This process's child processes that run multiprocessing's spawned workers."""
    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        pids += [int(p) for p in (task / "children").read_text().split()]
    return [p for p in pids if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_a_worker_that_stops_answering_is_killed_and_replaced():
    """A worker frozen (SIGSTOP) mid-run: its input is a hang after the limit, a new worker
    takes the rest."""
    outcomes = []
    for o in run("tlog", 4, run_seed=2, workers=1, timeout_s=2.0):
        outcomes.append(o)
        if len(outcomes) == 1:
            (pid,) = _children()
            os.kill(pid, signal.SIGSTOP)
    by = sorted(outcomes, key=lambda o: o.index)
    assert [o.index for o in by] == [0, 1, 2, 3]
    hangs = [o for o in by if o.outcome == "hang"]
    assert len(hangs) == 1 and hangs[0].index == 1 and hangs[0].seconds >= 2.0, by
    assert hangs[0].message == "no answer within the time limit"
    assert all(o.outcome in ("read", "refused") for o in by if o is not hangs[0])


# --- no code from input --------------------------------------------------------------------

#: calls that run code or build objects from data
FORBIDDEN_CALLS = {
    "eval",
    "exec",
    "compile",
    "__import__",
    "pickle.load",
    "pickle.loads",
    "marshal.load",
    "marshal.loads",
    "shelve.open",
    "yaml.load",
    "importlib.import_module",
    "dill.load",
    "dill.loads",
}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def test_nothing_in_the_tool_runs_code_from_what_it_reads():
    """No eval / exec / pickle / marshal / yaml.load / dynamic import anywhere in replay/ or
    synth/, and numpy's loaders never with allow_pickle (TOML through tomllib only)."""
    found = []
    for path in sorted([*ROOT.glob("replay/**/*.py"), *ROOT.glob("synth/**/*.py")]):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                name = _dotted(node.func)
                if name in FORBIDDEN_CALLS:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}")
                pickled = [k for k in node.keywords if k.arg == "allow_pickle"]
                if any(not (isinstance(k.value, ast.Constant) and k.value.value is False)
                       for k in pickled):  # fmt: skip
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} allow_pickle")
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", "") or ""]
                if {"pickle", "marshal", "shelve", "dill", "yaml"} & set(names):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {names}")
    assert not found, found


def test_a_spec_named_inside_a_log_is_taken_only_as_a_preset(tmp_path):
    """A log's metadata may name the spec it was made with; a path there is never opened."""
    from replay.logs import read_log
    from replay.pipeline import ReplayConfig

    trap = tmp_path / "trap.toml"
    trap.write_text('name = "trap"\n')
    log = read_log(seed_path(SEEDS["tlog"][0]))
    log.metadata["spec"] = str(trap)
    assert ReplayConfig.for_log(log).spec.name == "mems"
    log.metadata["spec"] = "vn100"
    assert ReplayConfig.for_log(log).spec.name == "vn100"


def test_a_ulog_format_larger_than_a_message_is_corrupt_and_not_expanded():
    """``float[65535]`` in a 150-byte definition: no 'D' message can hold it, so its
    subscription is corrupt (pyulog would expand it into 65 535 fields); the other topics
    read as in the clean file."""
    from replay.formats.ulog_bulk import decode_ulog

    data = seeds("ulog")["px4_115.ulg"]
    (r,) = [
        r
        for r in records(data, "ulog")
        if r.kind == ord("F") and data[r.start + 3 :].startswith(b"vehicle_attitude:")
    ]
    text = data[r.start + 3 : r.end].replace(b"float[4] q;", b"float[65535] q;")
    blob = data[: r.start] + struct.pack("<HB", len(text), ord("F")) + text + data[r.end :]
    clean, bad = decode_ulog(data, None), decode_ulog(blob, None)
    names = {d.name for d in clean.datasets}
    assert "vehicle_attitude" in names
    assert {d.name for d in bad.datasets} == names - {"vehicle_attitude"}
    for a, b in zip(
        (d for d in clean.datasets if d.name != "vehicle_attitude"), bad.datasets, strict=True
    ):
        assert a.name == b.name and a.records.tobytes() == b.records.tobytes()
