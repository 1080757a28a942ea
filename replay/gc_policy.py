"""The cyclic garbage collector's thresholds for a batch run (the commands, the warm-up child).

CPython collects its youngest generation after every 700 net allocations of container objects,
the next after 10 of those and the oldest, every object there is, after 10 of the next (once a
quarter of it is new since the last time). A replay
allocates few containers once it runs (its data are arrays), but its imports and, on a first
run, numba's compiler build large graphs of them that live long enough to be promoted: every
full collection then walks all of them again, and none of it is garbage. Measured on this
project's VM (``gc.callbacks``), with the default thresholds:

- the first run on the sample log (numba's cache empty): 11 full collections, 1.6-2.3 s of the
  2.0-2.9 s the collector took in the command's process, which holds the GIL all that time;
- a warm hour's ``--smooth -o``: 2 full collections, 0.07-0.09 s of 0.15-0.16 s.

With ``BATCH_THRESHOLDS`` (20 000 / 20 / 20) neither run makes a full collection: 0.5-0.9 s and
0.05 s in all, for a peak resident set 12 MB larger on the first run and the same warm. The
cycles the collector exists for are still collected, by the young generations.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

#: the thresholds of a batch run: generation 0 after 20 000 net container allocations, 1
#: after 20 of those, 2 (a full collection) after 20 of generation 1's
BATCH_THRESHOLDS = (20_000, 20, 20)


@contextlib.contextmanager
def batch_thresholds(thresholds: tuple[int, int, int] = BATCH_THRESHOLDS) -> Iterator[None]:
    """``thresholds`` for the collector inside the block, the caller's again after it (also
    after an exception): a Python caller of a command's ``main`` keeps its own."""
    before = gc.get_threshold()
    gc.set_threshold(*thresholds)
    try:
        yield
    finally:
        gc.set_threshold(*before)
