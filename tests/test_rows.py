"""Row-wise reductions (replay.rows) are numpy's own (to the bit for short rows)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay.rows import rows_all, rows_any, rows_norm

SHAPES = [(500,), (500, 3), (500, 4), (500, 3, 3), (0, 3)]


@pytest.mark.parametrize("shape", SHAPES)
def test_any_and_all_are_numpys(shape):
    rng = np.random.default_rng(41)
    for p in (0.05, 0.5, 0.95):
        mask = rng.random(shape) < p
        flat = mask.reshape(shape[0], math.prod(shape[1:]))
        np.testing.assert_array_equal(rows_any(mask), flat.any(axis=1))
        np.testing.assert_array_equal(rows_all(mask), flat.all(axis=1))


@pytest.mark.parametrize("shape", SHAPES)
def test_the_norm_is_numpys_to_the_bit(shape):
    rng = np.random.default_rng(42)
    x = rng.normal(0.0, 10.0, shape) * rng.choice([1e-200, 1.0, 1e150], shape)
    if x.size:
        x.reshape(-1)[:3] = (np.nan, np.inf, -np.inf)
    flat = x.reshape(shape[0], math.prod(shape[1:]))
    with np.errstate(over="ignore", under="ignore"):
        expected = np.linalg.norm(flat, axis=1)
        if flat.shape[1] <= 8:  # numpy sums short rows in order too
            np.testing.assert_array_equal(rows_norm(x), expected)
        else:
            np.testing.assert_allclose(rows_norm(x), expected, rtol=4e-16)
