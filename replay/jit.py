"""numba compilation on first use.

A module whose compiled forms only some runs need (the command line's start, ``--help``) keeps
plain functions and compiles them here when first called, so that importing it does not import
numba (0.3 s). ``compiled(fn)`` is ``numba.njit(cache=True)(fn)``, made once per function.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any


@functools.cache
def compiled(fn: Callable[..., Any]) -> Any:
    """``fn`` compiled with ``njit(cache=True)``, the same dispatcher at every call."""
    from numba import njit

    return njit(cache=True)(fn)
