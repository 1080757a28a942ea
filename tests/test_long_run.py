"""Numerical health of the loose filter over a long flight, shortened for CI: the 10 h run is
``python -m synth.long_run --hours 10`` (README, "Long runs")."""

from __future__ import annotations

import pytest

from replay.verdict import DEFAULT_THRESHOLDS, NEES_DOF
from synth.long_run import health, replay_long


@pytest.fixture(scope="module")
def stretches():
    flight, result = replay_long(1200.0 / 3600.0, seed=3)
    return health(flight, result, stretch_h=600.0 / 3600.0)


def test_every_posterior_covariance_is_positive_definite_and_everything_finite(stretches):
    assert len(stretches) == 2
    for s in stretches:
        assert s.epochs >= 5900, s
        assert s.positive_definite and s.eigen_min > 0, s
        assert s.finite, s


def test_the_nees_stays_in_the_verdicts_consistent_band(stretches):
    th = DEFAULT_THRESHOLDS
    for s in stretches:
        assert th.nees_low * NEES_DOF < s.nees < th.nees_high * NEES_DOF, s
        assert s.inside_3sigma > 0.97, s


def test_the_constant_biases_are_learned_not_lost(stretches):
    """Without process noise their sigmas only shrink; the correlation matrix stays well
    conditioned while they do."""
    first, second = stretches
    assert second.accel_bias_sigma_ug <= first.accel_bias_sigma_ug
    assert second.gyro_bias_sigma_degph <= first.gyro_bias_sigma_degph
    assert second.condition_max < 1e6, second  # a Cholesky in float64 keeps 10 of 16 digits
