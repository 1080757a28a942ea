"""The replay's own error: what the user is told in one line when a log cannot be replayed."""

from __future__ import annotations

import atexit
import os
import sys
import threading
from collections.abc import Callable, Sequence


class ReplayError(ValueError):
    """The log cannot be replayed as asked (one line: what is missing or wrong, and where)."""


#: the exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)
EXIT_INTERRUPTED = 130


def interruptible(prog: str, main: Callable[[Sequence[str] | None], int], argv) -> int:
    """``main(argv)``, with Ctrl-C (SIGINT) said in one line and exit code 130 instead of a
    traceback. Every output is written to a temporary file and renamed into place
    (``replay.formats.atomic``), so an interrupted run leaves no partial file behind."""
    import signal

    try:
        code = main(argv)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; no partial output was left", file=sys.stderr)
        if argv is None:  # the command: the outputs' temporary files are gone by now
            # a second interrupt still pending (one that came back from compiled code) would
            # turn the exit into death by SIGINT during the interpreter's shutdown: leave now
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_INTERRUPTED)
        return EXIT_INTERRUPTED
    # the work is done (or stopped): a Ctrl-C while the interpreter exits would only turn the
    # exit code into a signal, so the command (argv from sys.argv) ignores it from here on; a
    # caller in Python (argv given) keeps its own handler
    if argv is None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return leave(code)
    return code


def leave(code: int) -> int:
    """End the command now with exit code ``code``, without the interpreter's teardown.

    stdout and stderr are flushed and the atexit handlers run (rerun's shutdown, logging's),
    then the process exits: freeing every module and object one by one (rerun's, pandas',
    numba's and LLVM's) took 0.4-1 s after a replay (measured), for nothing a finished command
    needs. Where that cannot be done cleanly (a thread other than a daemon still runs, e.g. a
    Dask client's; stdout is a closed pipe; an interpreter without the handlers' runner) it
    returns ``code`` for the ordinary exit instead.
    """
    others = [t for t in threading.enumerate() if t is not threading.main_thread()]
    run_handlers = getattr(atexit, "_run_exitfuncs", None)  # CPython's own, used at its exit
    if run_handlers is None or any(t.is_alive() and not t.daemon for t in others):
        return code
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe or stream: Python's own exit reports it
        return code
    run_handlers()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def raised_by_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is a Ctrl-C in disguise: numba's compiled code returns with the
    KeyboardInterrupt the signal handler set, which Python reports as a SystemError caused by
    it."""
    return isinstance(exc, SystemError) and isinstance(exc.__cause__, KeyboardInterrupt)
