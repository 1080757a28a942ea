"""Scenarios: smooth profiles, the paper flight of docs/paper.md, TOML errors, durations."""

import numpy as np
import pytest

from synth.profile import SmoothProfile
from synth.scenario import ScenarioError, load_scenario, resolve, scenario_from_toml
from synth.trajectory import motion


def test_profile_derivative_and_integral_are_exact():
    p = SmoothProfile(np.array([0.0, 2.0, 5.0, 7.5]), np.array([1.0, 3.0, 3.0, -2.0]))
    t = np.linspace(-1.0, 9.0, 400001)
    h = t[1] - t[0]
    v = p.value(t)
    np.testing.assert_allclose(np.gradient(v, h)[1:-1], p.derivative(t)[1:-1], atol=1e-6)
    trapezoid = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * h)])
    np.testing.assert_allclose(p.integral(t) - p.integral(t[0]), trapezoid, atol=1e-8)
    # value, slope and curvature continuous at the knots
    for knot in p.t:
        a, b = knot - 1e-7, knot + 1e-7
        assert abs(p.value(a) - p.value(b)) < 1e-6
        assert abs(p.derivative(a) - p.derivative(b)) < 1e-5


def test_profile_second_derivative_is_exact_and_continuous():
    p = SmoothProfile(np.array([0.0, 2.0, 2.0, 5.0, 7.5]), np.array([1.0, 3.0, 3.0, 3.0, -2.0]))
    t = np.linspace(-1.0, 9.0, 400001)
    h = t[1] - t[0]
    # central differences: O(h^2) inside a piece, O(h) at a knot where the third derivative steps
    np.testing.assert_allclose(
        np.gradient(p.derivative(t), h)[1:-1], p.second_derivative(t)[1:-1], atol=1e-3
    )
    # continuous at the knots (zero there), and nil outside them
    for knot in p.t:
        assert abs(p.second_derivative(knot - 1e-7) - p.second_derivative(knot + 1e-7)) < 1e-5
    assert np.all(p.second_derivative(np.array([-1.0, 8.0])) == 0.0)


@pytest.fixture(scope="module")
def paper():
    return resolve(load_scenario("paper"))


def test_paper_flight_at_each_outage_start(paper):
    m = motion(paper, np.array([22.0, 64.0, 100.0, 135.0]))
    h, climb = m.height_msl, -m.velocity_n[:, 2]
    assert paper.duration_s == 150.0
    # 22 s: climbing from 25 to 34 m
    assert 25.0 < h[0] < 34.0 and climb[0] > 0.5
    # 64 s: level at 30 m
    assert h[1] == pytest.approx(30.0, abs=1e-9) and abs(climb[1]) < 1e-12
    # 100 s: descending from 80 to 60 m
    assert 60.0 < h[2] < 80.0 and climb[2] < -0.5
    # 135 s: level at 10 m
    assert h[3] == pytest.approx(10.0, abs=1e-9) and abs(climb[3]) < 1e-12
    # the 30 -> 80 m climb within roughly 67-98 s
    t = np.arange(0.0, 150.0, 0.01)
    hh = motion(paper, t).height_msl
    above = t[(hh > 30.01) & (t > 60) & (t < 100)]
    assert 65.0 < above[0] < 72.0
    assert hh.max() == pytest.approx(80.0, abs=1e-9)


def test_paper_flight_speeds_rates_and_turns(paper):
    t = np.arange(0.0, 150.0, 0.005)
    m = motion(paper, t)
    speed = np.linalg.norm(m.velocity_n, axis=1)
    assert 15.0 <= speed.min() and speed.max() <= 20.0 + 1e-9
    heading_change = np.degrees(np.ptp(np.unwrap(m.yaw)))
    assert heading_change > 60.0  # several turns: heading and specific force vary
    assert np.degrees(np.abs(m.roll)).max() < 25.0
    # accelerations and body rates are continuous: their increments shrink with the step
    # (a jump would not), and jerk stays within what a small fixed-wing does
    for step in (0.005,):
        fine = motion(paper, np.arange(0.0, 150.0, step / 10))
        for coarse_q, fine_q in ((m.accel_n, fine.accel_n), (m.euler_rates, fine.euler_rates)):
            coarse_jump = np.max(np.abs(np.diff(coarse_q, axis=0)))
            fine_jump = np.max(np.abs(np.diff(fine_q, axis=0)))
            assert fine_jump < 0.11 * coarse_jump
    assert np.max(np.abs(np.diff(m.accel_n, axis=0))) / 0.005 < 5.0  # m/s^3


def test_cut_short_and_repeated(paper):
    short = resolve(load_scenario("paper"), duration_s=30.0)
    assert short.duration_s == 30.0
    t = np.linspace(0, 30, 301)
    np.testing.assert_allclose(motion(short, t).height_msl, motion(paper, t).height_msl)
    long = resolve(load_scenario("paper"), duration_s=3600.0)
    t = np.arange(0.0, 3600.0, 0.05)
    m = motion(long, t)
    assert long.duration_s == 3600.0
    # the pattern goes on flying: heights stay within the scenario's targets, turns keep coming
    assert 10.0 - 1e-6 <= m.height_msl.min() and m.height_msl.max() <= 80.0 + 1e-6
    assert np.sum(np.abs(m.euler_rates[t > 3000, 2]) > 0.05) > 100
    assert np.max(np.abs(np.diff(m.accel_n, axis=0))) / 0.05 < 5.0  # jerk, m/s^3


def test_bad_scenarios_are_refused_with_where():
    good_start = "[start]\nlat_deg=10\nlon_deg=20\nheight_msl_m=5\nheading_deg=0\nspeed_mps=15\n"
    cases = {
        "[[segment]]\nkind='straight'\nduration_s=1\n": "missing \\[start\\]",
        good_start: "at least one",
        good_start + "[[segment]]\nkind='loop'\n": "kind must be",
        good_start + "[[segment]]\nkind='turn'\nangle_deg=90\nbank_deg=80\n": "bank_deg",
        good_start + "[[segment]]\nkind='climb'\nto_height_m=50\nrate_mps=20\n": None,
        good_start + "[[segment]]\nkind='straight'\nspeed=3\n": "takes",
    }
    for text, message in cases.items():
        if message is None:
            with pytest.raises(ScenarioError, match="exceeds the speed"):
                resolve(scenario_from_toml(text, "s.toml"))
        else:
            with pytest.raises(ScenarioError, match=message):
                scenario_from_toml(text, "s.toml")
