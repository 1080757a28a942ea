"""The collector's thresholds of a batch run (``replay.gc_policy``) and the commands using them."""

import contextlib
import gc
import weakref

import pytest

import replay.cli
import replay.warmup
import synth.campaign_cli
import synth.cli
from replay.gc_policy import BATCH_THRESHOLDS, batch_thresholds


class _Node:
    def __init__(self) -> None:
        self.me = self  # a cycle: only the collector frees it


def _collections(work, thresholds):
    """The generations collected while ``work()`` runs under ``thresholds``."""
    gc.collect()
    seen = []

    def callback(phase, info):
        if phase == "start":
            seen.append(info["generation"])

    gc.callbacks.append(callback)
    try:
        with batch_thresholds(thresholds):
            work()
    finally:
        gc.callbacks.remove(callback)
    return seen


def _compiler_like():
    """What a first run's imports and numba's compiler do to the collector: many containers
    that live on, and cycles that die young. Returns a reference to one of the first cycles."""
    first = _Node()
    ref = weakref.ref(first)
    del first
    kept = [[i] for i in range(300_000)]
    for _ in range(100_000):
        _Node()
    return ref, kept


def test_batch_thresholds_collect_young_cycles_without_a_full_collection():
    out = {}

    def work():
        out["ref"], out["kept"] = _compiler_like()

    seen = _collections(work, BATCH_THRESHOLDS)
    assert seen and 2 not in seen
    assert out["ref"]() is None  # the cycle was collected by a young generation
    # the same work under CPython's defaults walks everything again, more than once
    assert _collections(work, (700, 10, 10)).count(2) >= 2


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
