"""Per-axis state errors and the consistency statistics (NEES, 3-sigma fractions)."""

from __future__ import annotations

import math

import numpy as np

from replay import earth
from replay.flightlog import NavStream
from replay.metrics import consistency, state_errors
from replay.rotation import quat_from_euler, quat_from_rotvec, quat_multiply


def _reference(n=200):
    t = np.linspace(0.0, 20.0, n)
    lat = math.radians(55.0) + 1e-6 * t
    lon = 0.6 + 2e-6 * t
    h = 100.0 + 0.5 * t
    v = np.column_stack([10 + 0 * t, 5 + 0.1 * t, -0.5 + 0 * t])
    q = quat_from_euler(0.1 * np.sin(t), 0.05 + 0 * t, 0.2 * t)
    return NavStream(t=t, lat=lat, lon=lon, height_m=h, velocity_n=v, quat_nb=q)


def test_state_errors_recover_known_offsets():
    ref = _reference()
    d_ned, d_v, phi = (
        np.array([3.0, -2.0, 1.5]),
        np.array([0.1, -0.2, 0.3]),
        np.array([1e-3, -2e-3, 5e-3]),
    )
    r_m, r_n = earth.radii(ref.lat)
    sol = NavStream(
        t=ref.t,
        lat=ref.lat + d_ned[0] / (r_m + ref.height_m),
        lon=ref.lon + d_ned[1] / ((r_n + ref.height_m) * np.cos(ref.lat)),
        height_m=ref.height_m - d_ned[2],
        velocity_n=ref.velocity_n + d_v,
        quat_nb=quat_multiply(quat_from_rotvec(-phi), ref.quat_nb),  # q_ref = exp(phi) q_sol
    )
    e = state_errors(sol, ref)
    np.testing.assert_allclose(e.position_n, np.tile(d_ned, (ref.t.size, 1)), atol=1e-6)
    np.testing.assert_allclose(e.velocity_n, np.tile(d_v, (ref.t.size, 1)), atol=1e-12)
    np.testing.assert_allclose(e.misalignment_n, np.tile(phi, (ref.t.size, 1)), atol=1e-9)


def test_consistency_of_gaussian_errors():
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.5, 3.0, size=(200_000, 3))
    err = rng.normal(size=sigma.shape) * sigma
    c = consistency(err, sigma)
    assert abs(c.nees - 3.0) < 5 * math.sqrt(2 * 3 / err.shape[0])
    np.testing.assert_allclose(c.within_3sigma, 0.9973, atol=0.001)
    # a filter that claims half its real error is caught
    over = consistency(err, 0.5 * sigma)
    assert over.nees > 11.0 and np.all(over.within_3sigma < 0.94)


def test_the_judging_grid_takes_each_row_once():
    """On the grid: exactly its rows; 400 Hz: one row per 0.1 s; 5 Hz: every row once; a filter
    whose epochs land on a 25 Hz IMU's samples up to 40 ms before each 0.1 s (alternating
    80 / 120 ms apart): every epoch but the last (it used to be judged at one row in a
    thousand)."""
    from replay.metrics import grid_rows

    on_grid = np.arange(0, 101) * 0.1
    assert grid_rows(on_grid).all()
    fast = np.arange(0, 4001) * 0.0025
    assert grid_rows(fast).sum() == 101
    slow = np.arange(0, 51) * 0.2 + 0.03
    assert grid_rows(slow)[:-1].all()  # the last is after the last grid time of the span
    epochs = 16.814 + np.cumsum(np.tile([0.0, 0.12, 0.08], 500)[:1000])
    epochs = np.unique(np.round(epochs, 6))
    assert grid_rows(epochs).mean() > 0.99
