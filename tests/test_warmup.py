"""The first run's kernels compiled ahead (replay.warmup): the signatures are the calls', the
child fills the cache it is given, and it stays out of the way where it cannot help."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numba
import pytest
from numba.core import compiler, ir, typed_passes
from numba.core.registry import cpu_target
from python_child import run_python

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
MECHANIZE = replay.strapdown._mechanize  # the dispatcher (the test below spies on its global)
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


def _call_types(kernel, args, callee):
    """The argument types (numba types) with which ``kernel``, typed for ``args``, calls the
    dispatcher ``callee`` (type inference only, nothing compiled for ``kernel``)."""
    func_ir = compiler.run_frontend(kernel.py_func)
    typing, target = cpu_target.typing_context, cpu_target.target_context
    typing.refresh()
    target.refresh()
    typed = typed_passes.type_inference_stage(typing, target, func_ir, args, None)
    found = set()
    for inst, sig in typed.calltypes.items():
        if isinstance(inst, ir.Expr) and inst.op == "call":
            fn = typed.typemap[inst.func.name]
            if isinstance(fn, numba.types.Dispatcher) and fn.dispatcher is callee:
                found.add(tuple(sig.args))
    return found


def _step_call_types(kernel, args):
    """The types of ``strapdown._step``'s calls by ``kernel``: its own, and those through
    ``strapdown.step_into`` (inlined where ``kernel`` is compiled, a call here)."""
    strapdown = replay.strapdown
    return _call_types(kernel, args, strapdown._step) | {
        types
        for into in _call_types(kernel, args, strapdown.step_into)
        for types in _call_types(strapdown.step_into, into, strapdown._step)
    }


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
    assert _call_types(loose_kernel.run, run_args, loose_kernel._measure) == {
        sigs[("replay.loose_kernel", "_measure")]
    }
    # the strapdown step, compiled ahead for the loose loop (and the separate scheme's
    # mechanization, which calls it the same way)
    step = {sigs[("replay.strapdown", "_step")]}
    assert _step_call_types(loose_kernel.run, run_args) == step
    assert _step_call_types(MECHANIZE, sigs[("replay.strapdown", "_mechanize")]) == step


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


def test_await_ahead_returns_at_once_without_a_child(monkeypatch):
    """Every kernel cached: True; some missing and no child holding the lock: False at once
    (the caller compiles them itself, as without a child)."""
    monkeypatch.setattr(warmup, "uncached", lambda kernels=warmup.KERNELS: [])
    assert warmup.await_ahead(warmup.SEPARATE_KERNELS, timeout_s=5.0)
    monkeypatch.setattr(warmup, "uncached", lambda kernels=warmup.KERNELS: list(kernels))
    t0 = time.monotonic()
    assert not warmup.await_ahead(warmup.SEPARATE_KERNELS, timeout_s=5.0)
    assert time.monotonic() - t0 < 1.0


def test_await_ahead_waits_while_the_lock_is_held(monkeypatch):
    """While a child holds the lock: until the kernels are cached (True), or ``timeout_s``
    (False)."""
    checks = []

    def cached_on_the_fourth_look(kernels=warmup.KERNELS):
        checks.append(1)
        return [] if len(checks) >= 4 else list(kernels)

    monkeypatch.setattr(warmup, "uncached", cached_on_the_fourth_look)
    with warmup._only_child() as mine:  # this test plays the child
        assert mine
        assert warmup._child_compiling()  # the probe sees the lock held (another descriptor)
        assert warmup.await_ahead(warmup.SEPARATE_KERNELS, timeout_s=5.0, poll_s=0.01)
        assert len(checks) == 4
        monkeypatch.setattr(warmup, "uncached", lambda kernels=warmup.KERNELS: list(kernels))
        t0 = time.monotonic()
        assert not warmup.await_ahead(warmup.SEPARATE_KERNELS, timeout_s=0.3, poll_s=0.01)
        assert 0.3 <= time.monotonic() - t0 < 2.0
    assert not warmup._child_compiling()


def test_the_child_is_not_put_off_by_a_probe_of_the_lock(monkeypatch):
    """The lock held for a moment (as ``await_ahead``'s probe holds it) when the child starts:
    the child waits for it (``CHILD_PATIENCE_S``) and compiles its list."""
    compiled = []
    monkeypatch.setattr(warmup, "compile_ahead", compiled.append)
    held = threading.Event()

    def hold_briefly():
        with warmup._only_child() as mine:
            assert mine
            held.set()
            time.sleep(warmup.CHILD_PATIENCE_S / 3)

    holder = threading.Thread(target=hold_briefly)
    holder.start()
    held.wait(5.0)
    assert warmup.main(["replay.smoother:_gains"]) == 0
    holder.join()
    assert compiled == [[("replay.smoother", "_gains")]]


def test_await_ahead_gets_the_childs_kernel(tmp_path):
    """End to end, in a process of its own with an empty cache: a real child compiles the
    separate scheme's low-pass; ``await_ahead`` returns True once the child has cached it,
    and the process that waited compiled nothing itself."""
    code = textwrap.dedent(
        """
        import subprocess, sys, time
        from replay import warmup
        kernel = ("replay.separate", "_first_order")
        assert warmup.uncached((kernel,)) == [kernel]
        argv = [sys.executable, "-m", "replay.warmup", "replay.separate:_first_order"]
        child = subprocess.Popen(argv)
        t0 = time.monotonic()
        while not warmup._child_compiling() and child.poll() is None and time.monotonic() < t0 + 30:
            time.sleep(0.005)
        print(warmup.await_ahead((kernel,), timeout_s=60.0), warmup.uncached((kernel,)),
              len(warmup.dispatcher(kernel).overloads))
        child.wait()
        """
    )
    out = run_python(code, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "[]", "0"]


def test_the_separate_scheme_beside_the_loose_filter_waits_for_the_child(monkeypatch):
    """The pipeline's side thread asks for the separate scheme's kernels before it runs."""
    asked = []
    monkeypatch.setattr("replay.pipeline.await_ahead", lambda kernels: asked.append(kernels))
    assert insreplay([str(SAMPLES / "paper_exp2.mcap"), "--scheme", "loose"]) == 0
    assert asked == []  # no separate scheme
    monkeypatch.setattr("replay.cluster.free_cpus", lambda: 2)
    assert insreplay([str(SAMPLES / "paper_exp2.mcap")]) == 0
    assert asked == [warmup.SEPARATE_KERNELS]
