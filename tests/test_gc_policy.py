"""The collector's thresholds of a batch run (``replay.gc_policy``) and the commands using them."""

import contextlib
import gc

import pytest
from python_child import run_python

import replay.cli
import replay.warmup
import synth.campaign_cli
import synth.cli
from replay.gc_policy import BATCH_THRESHOLDS, batch_thresholds

#: in a fresh interpreter, as a command starts: what a first run's imports and numba's compiler
#: do to the collector (many containers that live on, cycles that die young), under the batch
#: thresholds and under CPython's defaults; printed: full collections, young ones, and whether
#: a cycle made first was freed, per setting
WORKLOAD = """
import gc, weakref
from replay.gc_policy import BATCH_THRESHOLDS, batch_thresholds

class Node:
    def __init__(self):
        self.me = self

def collections(thresholds):
    gc.collect()
    seen = []
    def callback(phase, info):
        if phase == "start":
            seen.append(info["generation"])
    gc.callbacks.append(callback)
    with batch_thresholds(thresholds):
        first = Node()
        ref = weakref.ref(first)
        del first
        kept = [[i] for i in range(300_000)]
        for _ in range(100_000):
            Node()
    gc.callbacks.remove(callback)
    del kept
    return seen.count(2), len(seen) - seen.count(2), ref() is None

for thresholds in (BATCH_THRESHOLDS, (700, 10, 10)):
    print(*collections(thresholds))
"""


def test_batch_thresholds_collect_young_cycles_without_a_full_collection():
    out = run_python(WORKLOAD)
    assert out.returncode == 0, out.stderr
    batch, default = (line.split() for line in out.stdout.strip().splitlines())
    full, young, freed = batch
    assert full == "0" and int(young) > 0 and freed == "True"  # cycles still collected
    assert int(default[0]) >= 2  # CPython's defaults walk everything again, more than once


def test_batch_thresholds_restore_the_callers_even_after_an_error():
    before = gc.get_threshold()
    with pytest.raises(RuntimeError), batch_thresholds((1234, 5, 6)):
        assert gc.get_threshold() == (1234, 5, 6)
        raise RuntimeError
    assert gc.get_threshold() == before


@pytest.mark.parametrize(
    ("module", "argv"),
    [(replay.cli, ["x.mcap"]), (synth.cli, ["x"]), (synth.campaign_cli, ["x"])],
)
def test_the_commands_run_under_the_batch_thresholds(monkeypatch, module, argv):
    during = []

    def fake_main(args):
        during.append(gc.get_threshold())
        return 0

    monkeypatch.setattr(module, "_main", fake_main)
    before = gc.get_threshold()
    assert module.main(argv) == 0
    assert during == [BATCH_THRESHOLDS]
    assert gc.get_threshold() == before


def test_the_warm_up_child_compiles_under_the_batch_thresholds(monkeypatch):
    during = []

    @contextlib.contextmanager
    def holder(patience_s=0.0):
        yield True

    monkeypatch.setattr(replay.warmup, "_only_child", holder)
    monkeypatch.setattr(replay.warmup, "compile_ahead", lambda k: during.append(gc.get_threshold()))
    assert replay.warmup.main(["replay.timebase:_clean"]) == 0
    assert during == [BATCH_THRESHOLDS]
