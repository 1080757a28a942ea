"""The world magnetic model against NOAA's published WMM2025 test values."""

from __future__ import annotations

import datetime as dt
import math
import textwrap

import numpy as np
import pytest
from python_child import run_python

from replay import geomag

#: NOAA NCEI, WMM2025 test values (``WMM2025_TestValues.txt``, shipped with the coefficients;
#: the same points as the model report's test table), rounded as published: decimal year,
#: height above the ellipsoid (km), geodetic lat, lon (deg), D, I (deg), X, Y, Z (nT).
PUBLISHED = [
    (2025.0, 28, 89, -121, -99.77, 88.47, -255, -1482, 56194),
    (2025.0, 48, 80, -96, -29.91, 87.77, 1876, -1079, 55623),
    (2025.0, 65, 43, 93, 0.50, 64.10, 24300, 211, 50038),
    (2025.0, 51, -33, 109, -5.49, -67.50, 21738, -2090, -52710),
    (2025.5, 69, 38, -144, 12.93, 56.97, 22511, 5168, 35526),
    (2025.5, 50, -70, -133, 57.21, -71.94, 9022, 14002, -51085),
    (2026.0, 69, 23, 63, 1.17, 35.92, 34559, 708, 25043),
    (2026.0, 82, -64, 87, -81.74, -75.40, 2007, -13829, -53664),
    (2026.5, 14, 0, 80, -3.10, -17.15, 39431, -2133, -12189),
    (2027.5, 0, -13, -59, -17.49, -15.26, 21366, -6733, -6112),
    (2028.5, 11, 34, 0, 1.57, 46.77, 29078, 798, 30946),
    (2029.5, 31, 13, -132, 9.04, 31.41, 27796, 4421, 17188),
]

pytestmark = pytest.mark.filterwarnings("ignore:.*blackout zone:UserWarning")


def _args(rows):
    a = np.array(rows, dtype=float)
    return np.radians(a[:, 2]), np.radians(a[:, 3]), a[:, 1] * 1e3, a[:, 0], a


def test_field_matches_the_published_test_values_vectorised():
    lat, lon, h, year, a = _args(PUBLISHED)
    b_nt = geomag.field_n(lat, lon, h, year) / geomag.NT
    assert b_nt.shape == (len(PUBLISHED), 3)
    np.testing.assert_allclose(b_nt, a[:, 6:9], rtol=0, atol=0.5 + 1e-6)  # published to 1 nT
    d = np.degrees(geomag.declination_rad(lat, lon, h, year))
    i = np.degrees(geomag.inclination_rad(lat, lon, h, year))
    np.testing.assert_allclose(d, a[:, 4], rtol=0, atol=0.005 + 1e-6)  # published to 0.01 deg
    np.testing.assert_allclose(i, a[:, 5], rtol=0, atol=0.005 + 1e-6)


def test_first_published_point_to_its_full_precision():
    # WMM2025_TestValues.txt row 1: 2025.0, 28 km, 89 N 121 W: X, Y, Z in nT to 1e-6
    b = geomag.field_n(math.radians(89), math.radians(-121), 28e3, 2025.0)[0] / geomag.NT
    np.testing.assert_allclose(b, [-255.388723, -1482.460628, 56194.288771], rtol=0, atol=1e-3)


def test_broadcasting_scalars_and_longitude_wrap():
    lat = np.radians([55.0, 55.5, 56.0])
    b = geomag.field_n(lat, math.radians(37.0), 200.0, 2026.95)
    assert b.shape == (3, 3)
    # one point at a time gives the same rows
    for k in range(3):
        np.testing.assert_array_equal(
            geomag.field_n(lat[k], math.radians(37.0), 200.0, 2026.95)[0], b[k]
        )
    # 37 deg E is -323 deg E
    np.testing.assert_allclose(
        geomag.field_n(lat, math.radians(37.0 - 360.0), 200.0, 2026.95), b, rtol=1e-12
    )
    # Moscow region: 50-55 uT total, about 71 deg dip, a few degrees east declination
    f = np.linalg.norm(b, axis=1)
    assert np.all((f > 50e-6) & (f < 56e-6))


def test_declination_and_inclination_are_the_fields_angles():
    lat, lon, h, year = np.radians(48.0), np.radians(-123.0), 1500.0, 2027.2
    b = geomag.field_n(lat, lon, h, year)[0]
    assert geomag.declination_rad(lat, lon, h, year)[0] == pytest.approx(math.atan2(b[1], b[0]))
    assert geomag.inclination_rad(lat, lon, h, year)[0] == pytest.approx(
        math.atan2(b[2], math.hypot(b[0], b[1]))
    )


def test_decimal_year_and_validity():
    assert geomag.decimal_year(dt.date(2025, 1, 1)) == 2025.0
    assert geomag.decimal_year(dt.date(2026, 7, 2)) == pytest.approx(2026 + 182 / 365)
    assert geomag.decimal_year(dt.datetime(2028, 1, 1, 12)) == pytest.approx(2028 + 0.5 / 366)
    with pytest.raises(ValueError, match="WMM2025 is valid"):
        geomag.field_n(0.0, 0.0, 0.0, 2030.0)
    with pytest.raises(ValueError, match="WMM2025 is valid"):
        geomag.field_n(0.0, 0.0, 0.0, 2024.5)


def test_the_geoid_table_loads_only_where_it_is_used():
    """A field from a fresh process leaves geomaglib's geoid table (0.13 s to import, not
    used for ellipsoidal heights) unexecuted, gives the published value, and the table still
    loads in full at its first use."""
    code = textwrap.dedent(
        """
        import math, sys
        from replay import geomag
        b = geomag.field_n(math.radians(89), math.radians(-121), 28e3, 2025.0)[0] / geomag.NT
        table = sys.modules["geomaglib.geoid"]
        print("geoid" in vars(table), round(b[2], 3))
        from geomaglib import util
        print(len(table.geoid["height_buffer"]), util.geoid.geoid["cols"], "geoid" in vars(table))
        """
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    before, after = out.stdout.strip().splitlines()
    assert before == "False 56194.289"
    assert after == f"{1441 * 721} 1441 True"
