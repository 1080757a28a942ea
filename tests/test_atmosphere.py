"""Standard atmosphere (paper eq. 4)."""

import numpy as np
import pytest

from replay import atmosphere


def test_isa_published_values():
    # ISA troposphere: 1000 m -> 89874.6 Pa, 5000 m -> 54019.9 Pa
    assert atmosphere.pressure_from_altitude(1000.0) == pytest.approx(89874.6, abs=0.5)
    assert atmosphere.pressure_from_altitude(5000.0) == pytest.approx(54019.9, abs=1.0)
    assert atmosphere.pressure_from_altitude(0.0) == atmosphere.P0


def test_pressure_altitude_round_trip_below_a_millimetre():
    h = np.linspace(-400.0, 11000.0, 10001)
    back = atmosphere.altitude_from_pressure(atmosphere.pressure_from_altitude(h))
    assert np.max(np.abs(back - h)) < 1e-3


def test_altitude_per_pascal_is_the_derivative():
    h = np.array([0.0, 100.0, 3000.0])
    p = atmosphere.pressure_from_altitude(h)
    numeric = atmosphere.altitude_from_pressure(p - 0.5) - atmosphere.altitude_from_pressure(
        p + 0.5
    )
    np.testing.assert_allclose(atmosphere.altitude_per_pascal(h), numeric, rtol=1e-6)
