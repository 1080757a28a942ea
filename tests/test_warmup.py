"""The first run's kernels compiled ahead (replay.warmup): the signatures are the calls', the
child fills the cache it is given, and it stays out of the way where it cannot help."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numba
import pytest
from numba.core import compiler, ir, typed_passes
from numba.core.registry import cpu_target

import replay.loose
import replay.recording
import replay.rotation
import replay.separate
import replay.smoother
import replay.strapdown
import replay.timebase
from replay import loose_kernel, warmup
from replay.cli import main as insreplay

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
PYTHON_CALLED = {  # kernel: (module whose global the replay calls, that global's name)
    ("replay.rotation", "_rows_multiply"): (replay.rotation, "_rows_multiply"),
    ("replay.rotation", "_rows_from_rotvec"): (replay.rotation, "_rows_from_rotvec"),
    ("replay.loose_kernel", "node_flags"): (replay.loose, "node_flags"),
    ("replay.separate", "_first_order"): (replay.separate, "_first_order"),
    ("replay.strapdown", "_mechanize"): (replay.strapdown, "_mechanize"),
    ("replay.smoother", "_gains"): (replay.smoother, "_gains"),
    ("replay.smoother", "_recursion"): (replay.smoother, "_recursion"),
    ("replay.recording", "_minmax_rows"): (replay.recording, "_minmax_rows"),
    ("replay.recording", "_simplified_rows"): (replay.recording, "_simplified_rows"),
}


def _spy(monkeypatch, module, name, seen):
    inner = getattr(module, name)

    def called(*args):
        seen.setdefault((module.__name__, name), set()).add(tuple(numba.typeof(a) for a in args))
        return inner(*args)

    monkeypatch.setattr(module, name, called)


def _measure_call_types(run_args):
    """The argument types of ``_measure`` as numba types ``loose_kernel.run`` for ``run_args``
    (type inference only, nothing compiled for ``run``)."""
    func_ir = compiler.run_frontend(loose_kernel.run.py_func)
    typing, target = cpu_target.typing_context, cpu_target.target_context
    typing.refresh()
    target.refresh()
    typed = typed_passes.type_inference_stage(typing, target, func_ir, run_args, None)
    found = set()
    for inst, sig in typed.calltypes.items():
        if isinstance(inst, ir.Expr) and inst.op == "call":
            fn = typed.typemap[inst.func.name]
            if isinstance(fn, numba.types.Dispatcher) and fn.dispatcher is loose_kernel._measure:
                found.add(tuple(sig.args))
    return found


@pytest.mark.parametrize("log", ["paper_exp1.mcap", "paper_exp2.tlog"])
def test_the_signatures_are_those_of_the_calls(log, monkeypatch, tmp_path):
    seen: dict[tuple[str, str], set] = {}
    for module, name in PYTHON_CALLED.values():
        _spy(monkeypatch, module, name, seen)
    _spy(monkeypatch, replay.loose, "run", seen)
    compiled = replay.timebase.compiled  # _clean is compiled where first called

    def spy_compiled(fn):
        kernel = compiled(fn)
        if fn is not replay.timebase._clean:
            return kernel

        def called(*args):
            seen.setdefault(("replay.timebase", "_clean"), set()).add(
                tuple(numba.typeof(a) for a in args)
            )
            return kernel(*args)

        return called

    monkeypatch.setattr(replay.timebase, "compiled", spy_compiled)
    monkeypatch.setattr(warmup, "start", lambda: None)  # no child here: the calls are what counts
    rrd = tmp_path / "out.rrd"
    assert insreplay([str(SAMPLES / log), "--smooth", "-o", str(rrd), "--json"]) == 0
    sigs = warmup.signatures()
    assert set(sigs) == set(warmup.KERNELS)
    for kernel, (module, name) in PYTHON_CALLED.items():
        assert seen[(module.__name__, name)] == {sigs[kernel]}, kernel
    assert seen[("replay.timebase", "_clean")] == {sigs[("replay.timebase", "_clean")]}
    (run_args,) = seen[("replay.loose", "run")]
    assert _measure_call_types(run_args) == {sigs[("replay.loose_kernel", "_measure")]}


def _child_env(cache: Path) -> dict[str, str]:
    return dict(os.environ, NUMBA_CACHE_DIR=str(cache))


def test_the_child_fills_the_cache_it_is_given(tmp_path):
    kernel = "replay.recording:_minmax_rows"
    probe = (
        "from replay import warmup; "
        "print(len(warmup.uncached((('replay.recording', '_minmax_rows'),))))"
    )
    env = _child_env(tmp_path / "numba")
    before = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert before.stdout.strip() == "1"  # an empty cache
    child = subprocess.run([sys.executable, "-m", "replay.warmup", kernel], env=env)
    assert child.returncode == 0
    after = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert after.stdout.strip() == "0"


def test_a_second_child_leaves_the_compiling_to_the_first(monkeypatch):
    compiled = []
    monkeypatch.setattr(warmup, "compile_ahead", compiled.append)
    with warmup._only_child() as mine:
        assert mine
        assert warmup.main(["replay.smoother:_gains"]) == 0  # the lock is held: nothing compiled
    assert compiled == []
    assert warmup.main(["replay.smoother:_gains", "os:system"]) == 0  # unknown names are ignored
    assert compiled == [[("replay.smoother", "_gains")]]


def test_no_child_on_one_cpu_or_a_warm_cache(monkeypatch):
    started = []
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: started.append(a))
    monkeypatch.setattr("replay.cluster.free_cpus", lambda: 1)
    assert warmup.start() is None
    monkeypatch.setattr("replay.cluster.free_cpus", lambda: 2)
    monkeypatch.setattr(warmup, "uncached", lambda kernels=warmup.KERNELS: [])
    assert warmup.start() is None
    assert started == []
    monkeypatch.setattr(warmup, "uncached", lambda kernels=warmup.KERNELS: list(kernels))
    warmup.start()
    (argv,) = started[0]
    assert argv[1:3] == ["-m", "replay.warmup"]
    assert argv[3:] == [f"{m}:{n}" for m, n in warmup.KERNELS]
