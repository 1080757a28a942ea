"""The project's ``njit``: numba caches that know what a kernel calls (``replay/jit.py``)."""

from __future__ import annotations

import ast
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


@pytest.mark.parametrize(
    ("given", "expected"), [(None, "NOPColorScheme"), ("", "HighlightColorScheme")]
)
def test_numba_words_its_errors_plainly_unless_told_otherwise(given, expected):
    """Importing ``replay.jit`` switches numba's error highlighting off (numba reads the switch
    when it is imported), and leaves a value the user set."""
    key = "NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING"
    unset = f"os.environ.pop({key!r}, None); " if given is None else ""  # as a fresh shell's
    code = (
        f"import os; {unset}import replay.jit, numba.core.errors as e; "
        f"print(type(e.termcolor()).__name__, repr(os.environ[{key!r}]))"
    )
    out = run_python(code, **({} if given is None else {key: given}))
    assert out.returncode == 0, out.stderr
    name, value = out.stdout.split()
    assert name == expected
    assert value == repr("1" if given is None else given)


ROOT = Path(__file__).resolve().parents[1]
#: where Python code that could call a kernel lives
SOURCES = ("replay", "synth", "tests", "benchmarks")


def _name(node: ast.expr) -> str | None:
    """The last name of ``f`` or ``module.f`` (None for anything else)."""
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", None)


def _is_njit(decorator: ast.expr) -> tuple[bool, bool]:
    """(is it ``njit``/``njit(...)``, does it give ``no_cpython_wrapper=True``)."""
    call = decorator if isinstance(decorator, ast.Call) else None
    if _name(call.func if call else decorator) != "njit":
        return False, False
    inner = any(
        k.arg == "no_cpython_wrapper" and isinstance(k.value, ast.Constant) and k.value.value
        for k in (call.keywords if call else ())
    )
    return True, inner


def _trees() -> dict[Path, ast.Module]:
    return {
        path: ast.parse(path.read_text(), str(path))
        for folder in SOURCES
        for path in sorted((ROOT / folder).rglob("*.py"))
    }


def _python_calls_of(names: set[str], tree: ast.Module) -> list[tuple[int, str]]:
    """(line, name) of each call of ``names`` from code numba does not compile: module level
    or a function that is neither ``njit``-decorated nor handed to ``compiled``."""
    handed = {
        a.id
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "compiled"
        for a in node.args
        if isinstance(a, ast.Name)
    }
    found = []

    def visit(node: ast.AST, compiled_here: bool) -> None:
        for child in ast.iter_child_nodes(node):
            here = compiled_here
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                here = child.name in handed or any(_is_njit(d)[0] for d in child.decorator_list)
            if isinstance(child, ast.Call) and not compiled_here and _name(child.func) in names:
                found.append((child.lineno, _name(child.func)))
            visit(child, here)

    visit(tree, False)
    return found


def test_kernels_without_a_python_wrapper_are_called_only_from_kernels():
    """A kernel compiled with ``no_cpython_wrapper=True`` (a callee of other kernels: its
    Python entry is not compiled, 0.05-0.3 s each on a first run) crashes the interpreter
    when Python calls it instead of raising. So no Python code of the project or its tests
    may call one by name; they are called from compiled code only (and that path runs in
    the loose filter's and the smoother's tests)."""
    trees = _trees()
    inner = {
        node.name
        for tree in trees.values()
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef) and any(_is_njit(d)[1] for d in node.decorator_list)
    }
    assert {"_pack_transition", "scalar_update", "_header_end"} <= inner  # the scan sees them
    calls = [
        f"{path.relative_to(ROOT)}:{line} calls {name}"
        for path, tree in trees.items()
        for line, name in _python_calls_of(inner, tree)
    ]
    assert not calls, calls


def test_the_scan_finds_a_python_call_of_an_inner_kernel():
    """The scan above can fail: a call from a plain function is found, calls from compiled
    code (decorated, or handed to ``compiled``) are not."""
    tree = ast.parse(
        textwrap.dedent(
            """
            @njit(cache=True, no_cpython_wrapper=True)
            def k(x):
                return x

            @njit(cache=True)
            def caller(x):
                return k(x)

            def handed(x):
                return mod.k(x)

            def plain(x):
                return mod.k(x) + caller(x)

            fast = compiled(handed)
            """
        )
    )
    assert _python_calls_of({"k"}, tree) == [(14, "k")]
