"""A first run's later kernels, compiled ahead in a second process.

On the first run after install numba's cache is empty, and one process compiles every kernel
in turn as it is first called: the reader's, a few small ones between the read and the loose
filter (the time stamps' cleaning, the start's rotations, the filter's epochs), the loose
filter's loop (most of it), then the separate scheme's low-pass and mechanization, the
smoother's backward pass and the recording's row pickers. All but the reader's and the loop's
own do not wait on the log or on the loose filter, and their arguments' types are known before
the log is read (:func:`signatures`). Where this process
has two CPUs and their cache is empty, :func:`start` compiles them in a child process
(``python -m replay.warmup``) into the same cache while this one reads the log and compiles the
loose loop; each is then loaded from the cache where it is first called. Two of them are the
loop's own callees, the strapdown step and the measurement step, which the loop's typing loads
from the cache if the child has written them by the time it reaches them: so the child takes
them right after the small ones, before the separate scheme's mechanization. In a first-run
timeline (17.7 s) the child had the measurement step cached 1.3 s before the loop reached it
(0.1-0.3 s with the mechanization first, where a slower child would have left this process to
compile it itself: 5-6 s).

Nothing depends on the child, and only the separate scheme's thread, which runs beside the
loose filter off the critical path, waits for it (:func:`await_ahead`, bounded). A kernel that
is not in the cache yet when it is called (a slow child, a failed one, a signature that does
not match the call) is compiled where it is called, as without this module; the cache's
writes are numba's own. One child at a time compiles (a lock file), so runs started together
do not compile the same kernels over and over. ``tests/test_warmup.py`` checks that the
signatures are the calls'.

:func:`import_writers` imports the libraries of the recording and the export ahead of them:
rerun (0.4-0.8 s), pyarrow, and pandas for an export (0.3-0.7 s; without an export,
pyarrow is kept from importing it: :func:`arrow_without_pandas`). The
command line has ``replay_log`` call it in its second thread once the separate scheme is done,
while the loose filter's kernel (which releases the GIL) still runs in this one. Started any
earlier, the imports only take the GIL from the reader and the filters' set-up (measured).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from replay.gc_policy import batch_thresholds

#: the kernels compiled ahead, in the order they are needed: (module, function). The first
#: five are small ones this process calls between the read and the loose loop (the time
#: stamps' cleaning, the start's rotations, the epochs, the separate scheme's low-pass)
KERNELS = (
    ("replay.timebase", "_clean"),
    ("replay.rotation", "_rows_multiply"),
    ("replay.rotation", "_rows_from_rotvec"),
    ("replay.loose_kernel", "node_flags"),
    ("replay.separate", "_first_order"),
    # the strapdown step, which the loose loop's typing reaches early (2-3 s into it), then the
    # loop's measurement step, which it reaches 6-7 s into it (5-6 s to compile); the separate
    # scheme's mechanization after them, its step cached by then, since only the separate
    # scheme's thread, off the critical path, waits for it
    ("replay.strapdown", "_step"),
    ("replay.loose_kernel", "_measure"),
    ("replay.strapdown", "_mechanize"),
    ("replay.smoother", "_gains"),
    ("replay.smoother", "_recursion"),
    ("replay.recording", "_minmax_rows"),
    ("replay.recording", "_simplified_rows"),
)


#: the kernels of the separate scheme (its baro low-pass and its mechanization): its thread
#: waits for the child's rather than compile them (:func:`await_ahead`)
SEPARATE_KERNELS = (("replay.separate", "_first_order"), ("replay.strapdown", "_mechanize"))
#: the longest :func:`await_ahead` waits for the child, s (its whole list takes 13-18 s)
AWAIT_TIMEOUT_S = 60.0


def signatures() -> dict[tuple[str, str], tuple[Any, ...]]:
    """Each kernel's argument types (numba types) as the replay calls it."""
    from numba import types

    f8, i8 = types.float64, types.int64
    vec, mat, flags, ints = (
        types.float64[::1],
        types.float64[:, ::1],
        types.boolean[::1],
        types.int64[::1],
    )
    blocks = types.float64[:, :, ::1]  # the smoother's per-node matrices of a block
    tables = types.Tuple((vec, vec, mat))  # R, R_gate, gate per kind
    work = types.Tuple((types.int64[:, ::1], mat, ints, vec, vec, vec, vec, vec, vec, ints))
    return {
        # t, max_jump
        ("replay.timebase", "_clean"): (vec, f8),
        # p, q, out; rv, out
        ("replay.rotation", "_rows_multiply"): (mat, mat, mat),
        ("replay.rotation", "_rows_from_rotvec"): (mat, mat),
        # events, ev_gnss, g_ok, t0, interval
        ("replay.loose_kernel", "node_flags"): (vec, ints, flags, f8, f8),
        # lat, lon, h, v0..2, previous v0..2, previous increments cx..cz, ex..ez, dt_last, q,
        # dt, ax, ay, az, bx, by, bz, c, qw
        ("replay.strapdown", "_step"): (*(f8,) * 16, vec, *(f8,) * 7, mat, mat),
        # kind, x, p, nav, c, meas, lever, n_pos, tables, work
        ("replay.loose_kernel", "_measure"): (i8, vec, mat, vec, mat, vec, vec, i8, tables, work),
        # x (n, k), alpha (the baro height's low-pass)
        ("replay.separate", "_first_order"): (mat, f8),
        # t0, t, gyro, accel, point, prev, lat, lon, h, v0, q0, r_idx, r_val, r_flag
        ("replay.strapdown", "_mechanize"): (
            f8,
            vec,
            mat,
            mat,
            types.boolean,
            vec,
            f8,
            f8,
            f8,
            vec,
            vec,
            ints,
            mat,
            ints,
        ),
        # p_plus, qd, phi, reset, n_dense, shock_epoch, shock_age, shock_var, lo, hi, end,
        # ct, pm
        ("replay.smoother", "_gains"): (
            mat,
            mat,
            mat,
            flags,
            i8,
            ints,
            vec,
            mat,
            i8,
            i8,
            i8,
            blocks,
            blocks,
        ),
        # x_plus, p_plus, reset, lo, hi, ct, pm, s, var, ps
        ("replay.smoother", "_recursion"): (mat, mat, flags, i8, i8, blocks, blocks, mat, mat, mat),
        # t, v, fixed, bins_per_s
        ("replay.recording", "_minmax_rows"): (vec, vec, flags, f8),
        # t, v, tol, relative, fixed
        ("replay.recording", "_simplified_rows"): (vec, vec, vec, f8, flags),
    }


def dispatcher(kernel: tuple[str, str]) -> Any:
    """The numba dispatcher of ``(module, function)``, one of ``KERNELS``."""
    from replay import loose_kernel, recording, rotation, separate, smoother, strapdown, timebase
    from replay.jit import compiled

    modules = {
        "replay.timebase": timebase,
        "replay.rotation": rotation,
        "replay.loose_kernel": loose_kernel,
        "replay.separate": separate,
        "replay.strapdown": strapdown,
        "replay.smoother": smoother,
        "replay.recording": recording,
    }
    module, name = kernel
    if kernel not in KERNELS:
        raise KeyError(f"{module}.{name} is not a kernel compiled ahead")
    fn = getattr(modules[module], name)
    # a plain function that its module compiles on first use (replay.jit.compiled): the same
    # dispatcher as that module's
    return fn if hasattr(fn, "py_func") else compiled(fn)


def uncached(kernels: tuple[tuple[str, str], ...] = KERNELS) -> list[tuple[str, str]]:
    """The kernels whose numba cache holds nothing for their current source."""
    out = []
    for kernel in kernels:
        try:  # numba's cache index: empty when missing, or made from another source
            index = dispatcher(kernel)._cache._cache_file._load_index()
        except Exception:  # an internal of numba's: where it has moved, compile nothing ahead
            continue
        if not index:
            out.append(kernel)
    return out


def start() -> subprocess.Popen[bytes] | None:
    """The child compiling the uncached kernels, or None (all cached, or one CPU only)."""
    from replay.cluster import free_cpus

    if free_cpus() < 2 or not sys.executable:  # one CPU: the child would only take it from us
        return None
    kernels = uncached()
    if not kernels:
        return None
    names = [f"{module}:{name}" for module, name in kernels]
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "replay.warmup", *names],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    except OSError:  # no process to spare: compile where called
        return None


def import_writers(recording: bool, export: bool = True) -> None:
    """Import rerun (where ``recording``), pyarrow, and pandas where ``export`` (else
    :func:`arrow_without_pandas`); a failure is left for the writer itself to report when it
    imports them."""
    with contextlib.suppress(Exception):
        if recording:
            import rerun  # noqa: F401
        if export:
            import pandas  # noqa: F401
        import pyarrow  # noqa: F401
    if not export:
        arrow_without_pandas()


def arrow_without_pandas() -> bool:
    """Settle pyarrow on "no pandas" for this process, unless pandas is imported already;
    True where this call did.

    pyarrow imports pandas (0.5 s here) at its first conversion of a Python sequence, to check
    whether it is a pandas object, and keeps what it found for the rest of the process; rerun
    converts its components that way, so a recording alone would import pandas for nothing.
    The command line calls this where it writes no export (which does need pandas): the first
    conversion runs with ``None`` in ``sys.modules["pandas"]``, which fails that import at
    once (``replay.jit.import_failing``), and the entry is removed again, so a later
    ``import pandas`` is a real one (pyarrow itself keeps to its verdict).
    ``tests/test_cli_replay.py`` checks that the recording is written and pandas never
    imported.
    """
    from replay.jit import import_failing

    try:
        import pyarrow as pa
    except ImportError:
        return False
    with import_failing("pandas") as blocked:
        if not blocked:  # imported already: pyarrow will find it
            return False
        try:
            pa.array([0], type=pa.uint8())
        except Exception:  # pyarrow's own failure: its writers report it where they meet it
            return False
    return True


def _lock_path() -> Path:
    """The warm-up lock of this process's numba cache (in the cache's folder)."""
    try:
        folder = Path(dispatcher(KERNELS[0])._cache._cache_path)  # numba's internal, as above
        folder.mkdir(parents=True, exist_ok=True)
    except Exception:
        folder = Path(tempfile.gettempdir())
    return folder / f"insreplay-warmup-{os.getuid()}.lock"


@contextlib.contextmanager
def _only_child(patience_s: float = 0.0) -> Iterator[bool]:
    """True while this process holds the warm-up lock of its numba cache (another child
    compiling into the same cache: False). Runs with caches of their own (``NUMBA_CACHE_DIR``)
    do not wait on each other. ``patience_s``: how long to keep trying for the lock (the
    child's, so that :func:`await_ahead`'s probe of the lock, held for a moment, cannot make
    it give its list up)."""
    import fcntl

    deadline = time.monotonic() + patience_s
    with open(_lock_path(), "a") as f:
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() >= deadline:
                    yield False
                    return
                time.sleep(0.01)
        try:
            yield True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


#: how long the child keeps trying for the warm-up lock, s
CHILD_PATIENCE_S = 0.25


def _child_compiling() -> bool:
    """Whether a child holds the warm-up lock of this process's numba cache now."""
    with _only_child() as free:
        return not free


def await_ahead(
    kernels: tuple[tuple[str, str], ...],
    timeout_s: float = AWAIT_TIMEOUT_S,
    poll_s: float = 0.02,
) -> bool:
    """Wait while a child compiles ahead some of ``kernels`` (of ``KERNELS``) that are not
    in the cache yet; True when all of them are cached at return.

    For work off the critical path: the separate scheme's thread, which would otherwise
    compile its mechanization itself where the child has not finished it, holding numba's
    one compiler lock while this process's main thread waits to compile the loose loop
    (0.6-0.9 s of a first run). It returns at once where every kernel is cached (every
    later run) or no child holds the lock; after ``timeout_s`` (a child that hangs) the
    caller compiles what is missing itself, as without this module.
    """
    deadline = time.monotonic() + timeout_s
    while uncached(kernels):
        if time.monotonic() >= deadline or not _child_compiling():
            return False
        time.sleep(poll_s)
    return True


def compile_ahead(kernels: list[tuple[str, str]]) -> None:
    """Compile ``kernels`` for their ``signatures()`` into numba's cache."""
    sigs = signatures()
    for kernel in kernels:
        if kernel in uncached((kernel,)):  # another run may have compiled it meanwhile
            dispatcher(kernel).compile(sigs[kernel])


def main(argv: list[str] | None = None) -> int:
    """``python -m replay.warmup module:function ...``: compile those kernels (the lock's
    holder only); exit 0 either way."""
    kernels = [tuple(a.split(":", 1)) for a in (sys.argv[1:] if argv is None else argv)]
    known = [k for k in kernels if k in KERNELS]
    with _only_child(CHILD_PATIENCE_S) as mine, batch_thresholds():
        if mine:
            compile_ahead(known)  # type: ignore[arg-type]
    return 0


if __name__ == "__main__":
    sys.exit(main())
