"""The verdict per scheme: its NIS expectation, its rules on seeded draws, and small seeded
versions of the campaign that fixed its thresholds (synth.verdict_campaign)."""

from __future__ import annotations

import numpy as np
import pytest

from replay.loose import Diagnostics, Innovations
from replay.specs import load_spec
from replay.verdict import (
    expected_nis,
    kind_statistics,
    verdict,
)
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate
from synth.verdict_campaign import run_case

SPEC = load_spec("vn100")
R_U, R_G = 2000.0, 100.0  # an inflated update R and the gate's, m^2


def test_expected_nis_between_its_bounds():
    # no H P H': the rows count; H P H' = R_g: half of it; the update's R does not enter
    s = np.array([[R_U, R_U], [R_U + R_G, R_U + R_G]])
    e = expected_nis(s, np.full((2, 2), R_U), np.full((2, 2), R_G))
    np.testing.assert_allclose(e, [2.0, 1.0])
    # a missing row (a receiver without it) counts for nothing
    e = expected_nis(np.array([[R_U, np.nan]]), np.full((1, 2), R_U), np.full((1, 2), R_G))
    np.testing.assert_allclose(e, [1.0])


def _diagnostics(rng, scale=1.0, hph=10.0, n=1500, resets=0, rejected_from=None):
    """Position innovations of 2 rows with covariance scale^2 R_g (S_true = R_g when scale 1),
    NIS with the gate's S, s_diag with the update's."""
    y = rng.normal(0.0, scale * np.sqrt(R_G), (n, 2))
    nis = np.sum(y**2, axis=1) / (hph + R_G)
    accepted = nis < 13.8
    if rejected_from is not None:
        accepted[rejected_from:] = False
    inn = Innovations(
        np.arange(n) * 0.1,
        y,
        np.full((n, 2), hph + R_U),
        nis,
        accepted,
        np.full((n, 2), R_U),
        np.full((n, 2), R_G),
    )
    return Diagnostics(
        t=inn.t,
        sigma=np.zeros((n, 22)),
        sensor_errors=np.zeros((n, 13)),
        innovations={"gnss_position": inn},
        rejected={"gnss_position": int((~accepted).sum())},
        resets=resets,
        solution_rows=np.ones(n, bool),
    )


def test_drawn_innovations_as_the_model_says_are_consistent():
    rng = np.random.default_rng(12)
    for _ in range(20):
        diag = _diagnostics(rng)
        (k,) = kind_statistics(diag)
        assert k.expected_nis == pytest.approx(2 * R_G / (R_G + 10.0))
        assert k.ratio == pytest.approx(1.0, abs=0.12)  # 1500 chi-square(2) draws: 2.6 % sigma
        assert verdict(diag, 3.0).value == "consistent"


@pytest.mark.parametrize(
    ("scale", "nees", "value"),
    [(3.0, None, "overconfident"), (1 / 3, None, "underconfident"), (1.0, 30.0, "overconfident")],
)
def test_scaled_innovations_or_nees(scale, nees, value):
    rng = np.random.default_rng(7)
    v = verdict(_diagnostics(rng, scale), nees)
    assert v.value == value
    assert any("NIS of gnss_position" in r or "NEES" in r for r in v.reasons)


def test_resets_and_rejections():
    rng = np.random.default_rng(3)
    v = verdict(_diagnostics(rng, resets=25), None)
    assert v.value == "diverged" and "25 resets" in v.reasons[0]
    v = verdict(_diagnostics(rng, resets=2), None)
    assert v.value == "overconfident" and v.reasons == ("2 resets to the receiver",)
    v = verdict(_diagnostics(rng, rejected_from=1200), None)
    assert v.value == "overconfident" and any("gnss_position gated out" in r for r in v.reasons)


def test_divergence_on_the_median_nees():
    rng = np.random.default_rng(5)
    diag = _diagnostics(rng)
    assert verdict(diag, 30.0, nees_median=9.0).value == "overconfident"
    v = verdict(diag, 800.0, nees_median=600.0)
    assert v.value == "diverged" and v.reasons[0].startswith("median position NEES 600")


def test_no_statistics():
    v = verdict(None, None)
    assert v.value == "unjudged" and v.reasons[0].startswith("no statistics")
    assert verdict(None, 3.1).value == "consistent"
    assert verdict(None, 3.1).reasons == ("position NEES 3.1 against 3 expected",)


@pytest.fixture(scope="module")
def flights():
    return {
        (seed, exp): simulate(
            load_scenario("paper"),
            SPEC,
            SimulationConfig(seed=seed, outages=EXPERIMENTS[exp], experiment=exp),
        )
        for seed, exp in ((101, 1), (102, 2))
    }


@pytest.mark.parametrize(
    ("case", "height", "value"),
    [
        ("matched", "baro", "consistent"),
        ("matched", "gnss", "consistent"),
        ("over", "baro", "overconfident"),
        ("over_spec", "gnss", "overconfident"),
        ("under", "baro", "underconfident"),
        ("gyro", "baro", "diverged"),
        ("step", "gnss", "diverged"),
    ],
)
def test_paper_flight_cases(flights, case, height, value):
    # the step only diverges in experiment 1: in experiment 2 the outages after it hold the
    # sigma wide, and it is overconfident only (the campaign's figures, replay.verdict.CAMPAIGN)
    for (_, exp), flight in flights.items():
        if case == "step" and exp == 2:
            continue
        v = run_case(flight, SPEC, case, height)["loose"]
        assert v.value == value, v.reasons
        names = ("NIS of", "NEES", "resets", "gated out")
        assert v.reasons and all(any(n in r for n in names) for r in v.reasons)
