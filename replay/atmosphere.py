"""International Standard Atmosphere troposphere: pressure <-> altitude (paper eq. 4).

``P = P0 (1 - L H / T0) ** (g0 / (R L))`` and its inverse, with H the altitude above mean sea level
that a barometric altimeter indicates (the paper's H_baro before its error terms).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

P0 = 101325.0  #: sea-level standard pressure, Pa
T0 = 288.15  #: sea-level standard temperature, K
LAPSE = 0.0065  #: temperature lapse rate tau_T, K/m
R_AIR = 287.05  #: specific gas constant of dry air, J/(kg K) (the paper's 29.27 kgf m/(kg K))
G0 = 9.80665  #: standard gravity, m/s^2
_EXPONENT = G0 / (R_AIR * LAPSE)


def pressure_from_altitude(altitude_msl: ArrayLike) -> NDArray[np.float64]:
    """Standard-atmosphere static pressure, Pa, at altitudes above mean sea level (m)."""
    return P0 * (1.0 - LAPSE * np.asarray(altitude_msl, dtype=float) / T0) ** _EXPONENT


def altitude_from_pressure(pressure: ArrayLike) -> NDArray[np.float64]:
    """Standard-atmosphere pressure altitude, m above mean sea level, from static pressure (Pa)."""
    return T0 / LAPSE * (1.0 - (np.asarray(pressure, dtype=float) / P0) ** (1.0 / _EXPONENT))


def altitude_per_pascal(altitude_msl: ArrayLike) -> NDArray[np.float64]:
    """``-dH/dP`` at an altitude, m/Pa (about 0.083 m/Pa near sea level); converts sigmas."""
    h = np.asarray(altitude_msl, dtype=float)
    p = pressure_from_altitude(h)
    return T0 / (LAPSE * _EXPONENT * P0) * (p / P0) ** (1.0 / _EXPONENT - 1.0)
