"""The project's ``njit``: numba caches that know what a kernel calls (``replay/jit.py``)."""

from __future__ import annotations

import importlib
import pkgutil
import textwrap
from pathlib import Path

import pytest
from python_child import run_python

import replay
from replay import jit

CALLER = """
from CALLEE import g
from NJIT import njit

@njit(cache=True)
def f(x):
    return g(x) + 1
"""
CALLEE = """
from NJIT import njit

@njit(cache=True)
def g(x):
    return x * FACTOR
"""


def _dispatchers():
    """Every cached numba dispatcher of the replay package's modules: (name, dispatcher)."""
    names = [m.name for m in pkgutil.walk_packages(replay.__path__, "replay.")]
    for name in names:
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            cache = getattr(value, "_cache", None)
            if getattr(value, "py_func", None) is not None and hasattr(cache, "_impl"):
                if value.py_func.__module__ == name:
                    yield f"{name}.{attr}", value


def test_every_cached_kernel_carries_the_project_stamp():
    """numba's internals this relies on are where ``jit`` looks for them (a numba upgrade that
    moves them fails here rather than leaving stale kernels unnoticed)."""
    assert jit._stamp_caches()
    found = dict(_dispatchers())
    assert "replay.loose_kernel.run" in found and "replay.kalman.scalar_update" in found
    stamp = jit.project_stamp()
    for name, dispatcher in found.items():
        locator = dispatcher._cache._impl.locator
        assert type(locator).__name__.startswith("Stamped"), name
        assert locator.get_source_stamp()[1] == stamp, name


def test_the_stamp_follows_the_kernel_files_and_only_them(tmp_path):
    kernel, plain = tmp_path / "k.py", tmp_path / "sub" / "p.py"
    plain.parent.mkdir()
    kernel.write_text("from replay.jit import njit\n")
    plain.write_text("x = 1\n")
    before = jit.project_stamp((tmp_path,))
    plain.write_text("x = 2\n")
    assert jit.project_stamp((tmp_path,)) == before  # no kernel there: no recompiling
    kernel.write_text("from replay.jit import njit  # edited\n")
    edited = jit.project_stamp((tmp_path,))
    assert edited != before
    kernel.write_text("from replay.jit import njit\n")
    assert jit.project_stamp((tmp_path,)) == before  # of contents: an edit undone is no edit
    assert jit.project_stamp((tmp_path / "missing",)) == jit.project_stamp(())


@pytest.mark.parametrize("stamped", [True, False])
def test_an_edited_callee_recompiles_its_cached_caller(tmp_path, stamped):
    """``f`` (one file) calls ``g`` (another), both cached. After ``g``'s file changes, numba's
    own cache still loads ``f`` with the old ``g`` compiled in (the control: 3 where 4 is
    right); with the project's ``njit`` the caller is compiled again."""
    package = tmp_path / "pkg"
    package.mkdir()
    njit_from = "replay.jit" if stamped else "numba"
    caller = CALLER.replace("CALLEE", "callee").replace("NJIT", njit_from)
    (package / "caller.py").write_text(caller)

    def run(factor: int) -> str:
        callee = CALLEE.replace("NJIT", njit_from).replace("FACTOR", str(factor))
        (package / "callee.py").write_text(callee)
        code = textwrap.dedent(
            f"""
            import sys
            from pathlib import Path
            import replay.jit
            replay.jit.ROOTS = (Path({str(package)!r}),)
            sys.path.insert(0, {str(package)!r})
            import caller
            print(caller.f(1))
            """
        )
        out = run_python(code, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    assert run(2) == "3"
    assert run(3) == ("4" if stamped else "3")
    assert any(Path(tmp_path / "cache").rglob("*.nbi"))  # the caches were written


def test_kernels_run_without_scipy_and_blas_still_compiles(tmp_path):
    """numba's BLAS probe is skipped: a replay kernel runs with scipy.linalg never imported, no
    ``None`` is left in ``sys.modules``, and a kernel that calls BLAS (``np.dot``) still
    compiles and gives the product."""
    code = textwrap.dedent(
        """
        import sys
        import numpy as np
        from replay import kalman
        from replay.jit import njit
        p = np.eye(3)
        packed = np.empty(6)
        kalman.pack_upper_into(p, packed)
        print(packed.sum(), "scipy.linalg" in sys.modules,
              any(m is None for k, m in sys.modules.items() if k.startswith("scipy")))

        @njit
        def dot(a, b):
            return np.dot(a, b)

        print(dot(np.arange(3.0), np.arange(3.0)), "scipy.linalg" in sys.modules)
        """
    )
    out = run_python(code, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().splitlines()
    assert first == "3.0 False False"  # (numba imports scipy itself: its version, 20 ms)
    assert second == "5.0 True"  # 0 + 1 + 4, through scipy's BLAS, imported where needed
