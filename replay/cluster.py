"""Spreading independent tasks: in-process, on a local Dask cluster, or on an existing one.

A task is a pure function ``fn(shared, item)`` of picklable parameters: ``shared`` is sent to
each worker once, ``item`` is one task's own (a seed and an experiment, a log's path). The
results come back in the order of the items, each with the task's own compute time and, where
it failed, the error instead of a value: one failed task never loses the others.

- ``workers=1`` (and no scheduler): a plain loop in this process, no Dask imported.
- ``scheduler="tcp://HOST:8786"``: that cluster's workers.
- otherwise: a ``LocalCluster`` of ``workers`` (default: the CPUs free to this process)
  single-threaded worker processes, torn down afterwards. Dask's workers start with one BLAS
  thread each (``distributed.nanny.pre-spawn-environ``), so each task uses one core.

The numba kernels are compiled once per worker process from the on-disk cache, not per task.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any


def free_cpus() -> int:
    """The CPUs this process may run on (``sched_getaffinity`` where the platform has it, else
    the CPU count)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


@contextlib.contextmanager
def second_thread(wanted: bool, name: str) -> Iterator[Any]:
    """A pool of one thread (named after ``name``) for work beside this thread's, where
    ``wanted`` and two CPUs are free to this process (the work is a kernel that releases the
    GIL); None otherwise, for the caller to do the work in turn."""
    if not wanted or free_cpus() < 2:
        yield None
        return
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=name) as pool:
        yield pool


@dataclass(frozen=True)
class Outcome:
    """One task's result.

    Attributes
    ----------
    index : int
        The item's position in the list given.
    value : Any
        What the task returned; None where it failed.
    error : str or None
        ``"ExceptionType: message"`` where the task raised, else None.
    seconds : float
        The task's compute time on its worker, s (wall time inside the call).
    worker : str
        Where it ran: ``"local"`` in-process, else the Dask worker's address.
    started : float
        When the call began, s since the epoch (``time.time()`` on the worker).
    """

    index: int
    value: Any
    error: str | None
    seconds: float
    worker: str = "local"
    started: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.error is None


def _guarded(index: int, item: Any, fn: Callable[[Any, Any], Any], shared: Any) -> Outcome:
    """Run one task, catching what it raises (a task's failure is a result, not a crash)."""
    where = "local"
    if "distributed" in sys.modules:  # on a Dask worker (never imported for it in-process)
        with contextlib.suppress(Exception):
            where = sys.modules["distributed"].get_worker().address
    started, t0 = time.time(), time.perf_counter()
    try:
        value = fn(shared, item)
    except Exception as exc:  # reported per task: the others are kept
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        at = f" (at {last[0].filename}:{last[0].lineno})" if last else ""
        error = f"{type(exc).__name__}: {exc}{at}"
        return Outcome(index, None, error, time.perf_counter() - t0, where, started)
    return Outcome(index, value, None, time.perf_counter() - t0, where, started)


#: quieter workers: no statistical profiler sampling the task's thread every 10 ms, and the
#: event loop's periodic callbacks at 1-5 s instead of 20-500 ms. On 2 cores the workers'
#: own threads compete with the tasks (a paper-flight task: 0.75 s with these and fixed malloc
#: thresholds, 0.80 s without, 0.67-0.71 s alone; benchmarks/bench_campaign.py).
_LOCAL_WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}


def _worker_environ() -> dict[str, object]:
    """The environment Dask gives worker processes before they start, with glibc's malloc
    thresholds fixed instead of Dask's ``MALLOC_TRIM_THRESHOLD_=65536``.

    That setting also turns off glibc's adaptive mmap threshold: every array over 128 kB is
    then a fresh mmap whose pages fault in anew, and a paper-flight task took 1.18 s instead
    of 0.76 s with two workers here. Arrays up to 32 MiB come from the heap instead, and up to
    256 MiB of freed heap is kept for the next ones.
    """
    import dask

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    environ.update({"MALLOC_MMAP_THRESHOLD_": 32 << 20, "MALLOC_TRIM_THRESHOLD_": 256 << 20})
    return environ


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: on ``scheduler`` if given, else on a ``LocalCluster`` of
    ``workers`` single-threaded processes (default :func:`free_cpus`), closed on exit."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        with Client(scheduler) as client:
            yield client
        return
    with (
        dask.config.set(_LOCAL_WORKER_CONFIG),
        dask.config.set({"distributed.nanny.pre-spawn-environ": _worker_environ()}),
        LocalCluster(
            n_workers=workers or free_cpus(),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def run_tasks(
    fn: Callable[[Any, Any], Any],
    items: Sequence[Any],
    shared: Any = None,
    *,
    workers: int | None = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    in_process: bool | None = None,
) -> list[Outcome]:
    """``fn(shared, item)`` for every item, in this process or on a Dask cluster.

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function of ``(shared, item)``.
    items : sequence
        One task's parameters each.
    shared : any
        Parameters every task shares, sent to each worker once.
    workers : int or None
        1: in this process, serially (the default). None: a local cluster sized to the machine;
        K: a local cluster of K worker processes. Ignored with ``scheduler``.
    scheduler : str, optional
        The address of a running Dask scheduler to use instead.
    progress : callable, optional
        Called with (tasks done, tasks in all) as each finishes.
    in_process : bool, optional
        Run in this process (True) or on a cluster (False, e.g. a one-worker LocalCluster);
        default: in this process when ``workers == 1`` and there is no scheduler.

    Returns
    -------
    list of Outcome
        In the order of ``items``.
    """
    n = len(items)
    if in_process is None:
        in_process = scheduler is None and workers == 1
    if in_process:
        out = []
        for i, item in enumerate(items):
            out.append(_guarded(i, item, fn, shared))
            if progress is not None:
                progress(i + 1, n)
        return out
    from distributed import as_completed

    results: list[Outcome | None] = [None] * n
    with dask_client(workers, scheduler) as client:
        shared_f = client.scatter(shared, broadcast=True) if shared is not None else None
        futures = client.map(
            _guarded, range(n), items, fn=fn, shared=shared_f, pure=False, batch_size=None
        )
        order = {f.key: i for i, f in enumerate(futures)}
        try:
            for done, future in enumerate(as_completed(futures), start=1):
                i = order[future.key]
                if future.status == "error":  # the worker died, or the result did not unpickle
                    exc = future.exception()
                    results[i] = Outcome(i, None, f"{type(exc).__name__}: {exc}", float("nan"), "")
                else:
                    results[i] = future.result()
                if progress is not None:
                    progress(done, n)
        except BaseException:
            client.cancel(futures)
            raise
    return [r for r in results if r is not None]
