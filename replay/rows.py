"""Reductions along the rows of (n, k) arrays with a small k (vectors, quaternions, their
masks), as k element-wise operations on columns.

numpy reduces along a short last axis (``x.any(axis=1)``, ``np.linalg.norm(x, axis=1)`` on an
(n, 3) array) about 3-5x slower than the same done column by column: on 1.44 M rows (an hour
at 400 Hz) 33 ms against 6 ms for ``all``, 49 ms against 15 ms for the norm. The results are
numpy's to the bit for rows of up to 8 elements, where numpy too sums in order (x0 + x1 + x2);
to rounding beyond (numpy then sums 8 lanes at a time).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]


def as_rows(a: np.ndarray) -> np.ndarray:
    """``a`` (n, ...) as (n, k), k the product of the other axes (1 for an (n,) array)."""
    return a.reshape(a.shape[0], math.prod(a.shape[1:]))


def rows_any(mask: np.ndarray) -> BoolArray:
    """(n,) True where any element of each row of an (n, ...) bool array is."""
    m = as_rows(np.asarray(mask, dtype=bool))
    out = np.zeros(m.shape[0], dtype=bool)
    for j in range(m.shape[1]):
        out |= m[:, j]
    return out


def rows_all(mask: np.ndarray) -> BoolArray:
    """(n,) True where every element of each row of an (n, ...) bool array is."""
    m = as_rows(np.asarray(mask, dtype=bool))
    out = np.ones(m.shape[0], dtype=bool)
    for j in range(m.shape[1]):
        out &= m[:, j]
    return out


def rows_norm(x: np.ndarray) -> FloatArray:
    """(n,) Euclidean norm of each row of an (n, ...) float array (``np.linalg.norm(x,
    axis=1)`` for an (n, k) one)."""
    m = as_rows(np.asarray(x, dtype=np.float64))
    out = np.zeros(m.shape[0])
    for j in range(m.shape[1]):
        out += m[:, j] * m[:, j]
    return np.sqrt(out, out=out)
