"""WGS-84 model against published constants and an independent library (pymap3d)."""

import numpy as np
import pymap3d
import pytest

from replay import earth


def test_normal_gravity_at_equator_and_pole():
    # WGS-84 normal gravity on the ellipsoid (NIMA TR8350.2, table 3.4)
    assert earth.gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert earth.gravity(np.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)


def test_gravity_decreases_with_height_at_free_air_gradient():
    lat = np.radians(45.0)
    gradient = (earth.gravity(lat, 100.0) - earth.gravity(lat, 0.0)) / 100.0
    assert gradient == pytest.approx(-3.086e-6, rel=2e-3)  # the free-air gradient, 1/s^2


def test_radii_at_equator_and_pole():
    r_m, r_n = earth.radii(0.0)
    assert r_n == pytest.approx(earth.A)
    assert r_m == pytest.approx(earth.A * (1 - earth.E2))
    r_m, r_n = earth.radii(np.pi / 2)
    assert r_m == pytest.approx(r_n)  # both a^2 / b at the pole
    assert r_n == pytest.approx(earth.A**2 / earth.B)


def test_geodetic_ecef_against_pymap3d_and_round_trip():
    rng = np.random.default_rng(1)
    lat = np.radians(rng.uniform(-89, 89, 200))
    lon = np.radians(rng.uniform(-180, 180, 200))
    h = rng.uniform(-500, 20000, 200)
    r = earth.geodetic_to_ecef(lat, lon, h)
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h, deg=False)
    np.testing.assert_allclose(r, np.column_stack([x, y, z]), atol=1e-6)
    lat2, lon2, h2 = earth.ecef_to_geodetic(r)
    np.testing.assert_allclose(lat2, lat, atol=1e-12)
    np.testing.assert_allclose(lon2, lon, atol=1e-12)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def test_ned_against_pymap3d_and_round_trip():
    origin = (np.radians(59.88), np.radians(29.90), 40.0)
    rng = np.random.default_rng(2)
    ned = rng.uniform(-5000, 5000, (100, 3))
    lat, lon, h = earth.ned_to_geodetic(ned, origin)
    n, e, d = pymap3d.geodetic2ned(lat, lon, h, *origin, deg=False)
    np.testing.assert_allclose(np.column_stack([n, e, d]), ned, atol=1e-6)
    np.testing.assert_allclose(earth.geodetic_to_ned(lat, lon, h, origin), ned, atol=1e-6)


def test_geodetic_rates_match_ned_displacement():
    lat0, lon0, h0 = np.radians(59.88), np.radians(29.90), 40.0
    v = np.array([12.0, -7.0, 1.5])
    dt = 0.01
    d = earth.geodetic_rates(lat0, h0, v) * dt
    ned = earth.geodetic_to_ned(lat0 + d[0], lon0 + d[1], h0 + d[2], (lat0, lon0, h0))
    np.testing.assert_allclose(ned, v * dt, atol=1e-8)


def test_earth_and_transport_rate():
    lat = np.radians(30.0)
    w = earth.earth_rate_n(lat)
    assert np.linalg.norm(w) == pytest.approx(earth.RATE)
    assert w[2] < 0.0  # the Earth's rotation axis points up (negative down) in the north
    _, r_n = earth.radii(lat)
    w_en = earth.transport_rate_n(lat, 0.0, np.array([0.0, 10.0, 0.0]))  # flying east
    np.testing.assert_allclose(w_en, [10 / r_n, 0.0, -10 * np.tan(lat) / r_n])
