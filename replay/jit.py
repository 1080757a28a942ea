"""numba compilation: the project's ``njit``, with caches that know what a kernel calls.

numba caches a compiled function under a stamp of its own source file only. A kernel that
calls kernels of other modules (the loose filter's loop calls the Kalman core, the strapdown,
the measurement models) has their compiled code inside its own, so after an edit to
``replay/kalman.py`` numba would go on loading the loop compiled with the old Kalman update.
``njit`` here is ``numba.njit`` with one difference: the caches of the functions it compiles
from this project's files (``ROOTS``) are stamped with their own file and with every kernel
file of the project (:func:`project_stamp`), so an edit to any of them compiles them anew. A
file is a kernel file when it holds ``njit`` or ``compiled(``; the stamp is of contents, as
numba's own is, so an edit undone does not recompile.

numba's first compilation or cache load imports its NumPy registries; one of them,
``numba.np.arraymath``, probes for BLAS by importing ``scipy.linalg`` (0.25-0.4 s measured here,
a third of numba's start), only to choose the inner loop of ``np.correlate`` and
``np.convolve``. No kernel here uses them, nor any other BLAS call, so :func:`njit` imports
that module first with the probe failing (:func:`_without_blas_probe`). A kernel that does
call BLAS (``np.dot``, ``np.linalg``) still imports it where it is compiled, as numba always
does.

Every kernel's compilation also builds two entries to it besides the one compiled code calls:
a C wrapper (for numba's first-class functions and ``cfunc`` callers) and a Python wrapper
(boxing and unboxing each argument and result). Nothing here uses the first, so :func:`njit`
leaves it out (``no_cfunc_wrapper``; 0.4-0.5 s of a 35-argument kernel's compilation). A
kernel that only other kernels call is declared ``@njit(cache=True, no_cpython_wrapper=True)``:
numba builds no Python entry for it (0.05-0.3 s each), and Python must never call it, since
numba then crashes the interpreter instead of raising; ``tests/test_jit.py`` scans the
project and its tests for such a call. Together they made the first run after install (cold
cache, the sample log) 3.7 s shorter: the median of 6 alternated pairs' differences.

numba's type inference tries a call's overloads in turn and words an error for each that does
not fit, its parts highlighted through colorama (15 000 times in the loose loop's typing),
which wraps ``sys.stdout`` and ``sys.stderr`` anew every time. Nothing here prints them, so
importing this module sets ``NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING`` (numba's own switch,
read when numba is imported; a value already set is left as it is): the loop's typing
2.48-2.59 s -> 2.31-2.38 s (3 alternated pairs, its callees cached). numba's error messages
are then plain text.

A module whose compiled forms only some runs need (the command line's start, ``--help``) keeps
plain functions and compiles them when first called with :func:`compiled`, so that importing it
does not import numba (0.3 s). Neither importing this module nor calling ``njit`` before a
kernel is compiled needs more than numba itself.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

# before numba is imported (see the module's docstring): plain error messages, worded faster
os.environ.setdefault("NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING", "1")

#: the folders whose functions' caches carry the project's stamp: the two packages
ROOTS: tuple[Path, ...] = (
    Path(__file__).resolve().parent,
    Path(__file__).resolve().parents[1] / "synth",
)


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit(*args, **kwargs)``, its cache stamped with the project's kernel files and
    without the C wrapper (``no_cfunc_wrapper=True`` unless given)."""
    import numba

    _without_blas_probe()
    _stamp_caches()
    kwargs.setdefault("no_cfunc_wrapper", True)
    return numba.njit(*args, **kwargs)


@functools.cache
def compiled(fn: Callable[..., Any]) -> Any:
    """``fn`` compiled with ``njit(cache=True)``, the same dispatcher at every call."""
    return njit(cache=True)(fn)


def project_stamp(roots: tuple[Path, ...] | None = None) -> str:
    """SHA-256 of the paths (relative to their root) and contents of the kernel files under
    ``roots`` (default ``ROOTS``): the ``.py`` files that hold ``njit`` or ``compiled(``."""
    digest = hashlib.sha256()
    for root in ROOTS if roots is None else roots:
        if not root.is_dir():
            continue
        for path in sorted(root.rglob("*.py")):
            text = path.read_bytes()
            if b"njit" in text or b"compiled(" in text:
                digest.update(os.fsencode(path.relative_to(root).as_posix()) + b"\0")
                digest.update(hashlib.sha256(text).digest())
    return digest.hexdigest()


@functools.cache
def _current_stamp() -> str:
    """:func:`project_stamp` of ``ROOTS``, once per process."""
    return project_stamp()


def _ours(py_file: str) -> bool:
    """Whether ``py_file`` lies under ``ROOTS``."""
    try:
        path = Path(py_file).resolve()
    except OSError:
        return False
    return any(path.is_relative_to(root) for root in ROOTS)


@contextlib.contextmanager
def import_failing(name: str) -> Iterator[bool]:
    """While inside, ``import name`` raises ImportError at once (a ``None`` in ``sys.modules``),
    unless ``name`` is imported already (then nothing is blocked: False). The entry is removed
    again on leaving, so that a later import of ``name`` is a real one."""
    if name in sys.modules:
        yield False
        return
    sys.modules[name] = None  # type: ignore[assignment]
    try:
        yield True
    finally:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


@functools.cache
def _without_blas_probe() -> bool:
    """Import ``numba.np.arraymath`` with its BLAS probe failing; True where this process did.

    The probe is ``import scipy.linalg.cython_blas``, made to fail by :func:`import_failing`,
    so that any later import of scipy's BLAS (numba's own, for a kernel that calls it) is a
    real one. Where the module is loaded already, or scipy's BLAS is, nothing is done.
    """
    if "numba.np.arraymath" in sys.modules:
        return False
    with import_failing("scipy.linalg.cython_blas") as blocked:
        if not blocked:
            return False
        import numba.np.arraymath  # noqa: F401
    return True


@functools.cache
def _stamp_caches() -> bool:
    """Put locators first in numba's list that stamp this project's functions with
    :func:`project_stamp`; False (numba's own caching) where numba's internals have moved."""
    try:
        from numba.core import caching

        bases = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator)
        impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl  # numba < 0.61
        classes = impl._locator_classes
    except (ImportError, AttributeError):
        return False

    class _Stamped:
        """A locator whose stamp is its file's and the project's kernel files'."""

        def get_source_stamp(self: Any) -> Any:
            return (super().get_source_stamp(), _current_stamp())  # type: ignore[misc]

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if not _ours(py_file):
                return None
            return super().from_function(py_func, py_file)  # type: ignore[misc]

    stamped = [type(f"Stamped{base.__name__}", (_Stamped, base), {}) for base in bases]
    if not any(getattr(c, "__name__", "").startswith("Stamped") for c in classes):
        classes[:0] = stamped
    return True
