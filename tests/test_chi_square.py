"""replay.chi_square against scipy.stats.chi2 (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from replay import chi_square


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 6, 9, 12, 25])
@pytest.mark.parametrize("p", [1e-6, 0.01, 0.05, 0.5, 0.9, 0.95, 0.99, 0.997, 0.9999, 1 - 1e-9])
def test_quantiles_match_scipy(p, dof):
    ours = chi_square.quantile(p, dof)
    assert ours == pytest.approx(chi2.ppf(p, dof), rel=1e-11, abs=1e-12)
    assert chi_square.cdf(ours, dof) == pytest.approx(p, rel=1e-10, abs=1e-14)


def test_distribution_function_matches_scipy():
    rng = np.random.default_rng(7)
    for dof in (1, 2, 3, 7, 20):
        for x in rng.uniform(0.0, 60.0, 50):
            assert chi_square.cdf(x, dof) == pytest.approx(chi2.cdf(x, dof), rel=1e-11, abs=1e-14)


def test_array_of_degrees_of_freedom_and_edges():
    rows = np.array([[1, 2], [3, 2]])
    got = chi_square.quantile(0.999, rows)
    assert got.shape == (2, 2)
    np.testing.assert_allclose(got, chi2.ppf(0.999, rows), rtol=1e-11)
    assert chi_square.quantile(0.0, 3) == 0.0 and chi_square.quantile(1.0, 3) == np.inf
    with pytest.raises(ValueError):
        chi_square.quantile(1.5, 3)
    with pytest.raises(ValueError):
        chi_square.cdf(1.0, 0)
