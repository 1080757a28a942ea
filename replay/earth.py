"""WGS-84 Earth model: constants, radii of curvature, normal gravity, Earth and transport rates,
geodetic <-> ECEF <-> local NED conversions.

All functions take and return numpy arrays (broadcasting over leading dimensions); latitude and
longitude in radians, heights in metres above the ellipsoid (``height_ell``) unless the name says
otherwise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

# WGS-84 defining constants (NIMA TR8350.2)
A = 6378137.0  #: semi-major axis, m
F = 1.0 / 298.257223563  #: flattening
GM = 3.986004418e14  #: geocentric gravitational constant, m^3/s^2
RATE = 7.292115e-5  #: Earth rotation rate, rad/s
# derived
B = A * (1.0 - F)  #: semi-minor axis, m
E2 = F * (2.0 - F)  #: first eccentricity squared
GAMMA_E = 9.7803253359  #: normal gravity at the equator, m/s^2
GAMMA_K = 0.00193185265241  #: Somigliana constant
M_RATIO = RATE**2 * A**2 * B / GM  #: omega^2 a^2 b / GM

FloatArray = NDArray[np.float64]


def _radii(lat):
    """:func:`radii`'s formula, for numpy and, compiled, for numba code (``radii_jit``: a float
    or an array of latitudes, rad)."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - E2 * s2)
    return A * (1.0 - E2) / w**3, A / w


def radii(lat: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Meridian and prime-vertical radii of curvature.

    Parameters
    ----------
    lat : array_like
        Geodetic latitude, rad.

    Returns
    -------
    r_meridian, r_prime_vertical : ndarray
        ``R_M = a (1 - e^2) / (1 - e^2 sin^2 lat)^1.5`` and
        ``R_N = a / sqrt(1 - e^2 sin^2 lat)``, m.
    """
    return _radii(np.asarray(lat, dtype=float))


def _gravity(lat, height_ell):
    """:func:`gravity`'s formula, compiled as ``gravity_jit`` for numba code (floats or
    arrays)."""
    s2 = np.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + GAMMA_K * s2) / np.sqrt(1.0 - E2 * s2)
    h = height_ell
    return g0 * (1.0 - 2.0 / A * (1.0 + F + M_RATIO - 2.0 * F * s2) * h + 3.0 * h * h / (A * A))


def gravity(lat: ArrayLike, height_ell: ArrayLike) -> FloatArray:
    """Magnitude of WGS-84 normal gravity, with the second-order height correction.

    Parameters
    ----------
    lat : array_like
        Geodetic latitude, rad.
    height_ell : array_like
        Height above the ellipsoid, m.

    Returns
    -------
    ndarray
        Normal gravity, m/s^2, acting along the ellipsoid normal (down in NED). The tiny
        northward component of the normal field above the ellipsoid (< 1e-8 g at UAV heights)
        is neglected, here and in the mechanization alike.
    """
    return _gravity(np.asarray(lat, dtype=float), np.asarray(height_ell, dtype=float))


def gravity_n(lat: ArrayLike, height_ell: ArrayLike) -> FloatArray:
    """Normal gravity vector in NED, shape ``(..., 3)``, m/s^2 (``[0, 0, g]``)."""
    g = gravity(lat, height_ell)
    out = np.zeros((*np.shape(g), 3))
    out[..., 2] = g
    return out


def earth_rate_n(lat: ArrayLike) -> FloatArray:
    """Earth rotation rate in NED, ``[W cos lat, 0, -W sin lat]``, shape ``(..., 3)``, rad/s."""
    lat = np.asarray(lat, dtype=float)
    out = np.zeros((*lat.shape, 3))
    out[..., 0] = RATE * np.cos(lat)
    out[..., 2] = -RATE * np.sin(lat)
    return out


def transport_rate_n(lat: ArrayLike, height_ell: ArrayLike, velocity_n: ArrayLike) -> FloatArray:
    """Rotation rate of NED with respect to the Earth, shape ``(..., 3)``, rad/s.

    ``[vE / (R_N + h), -vN / (R_M + h), -vE tan(lat) / (R_N + h)]``.
    """
    v = np.asarray(velocity_n, dtype=float)
    r_m, r_n = radii(lat)
    h = np.asarray(height_ell, dtype=float)
    out = np.empty(np.broadcast_shapes(v.shape, (*np.shape(r_m), 3)))
    out[..., 0] = v[..., 1] / (r_n + h)
    out[..., 1] = -v[..., 0] / (r_m + h)
    out[..., 2] = -v[..., 1] * np.tan(lat) / (r_n + h)
    return out


def geodetic_rates(lat: ArrayLike, height_ell: ArrayLike, velocity_n: ArrayLike) -> FloatArray:
    """Time derivatives of ``(lat, lon, height_ell)`` for a NED velocity, shape ``(..., 3)``.

    Returns ``[vN / (R_M + h), vE / ((R_N + h) cos lat), -vD]`` in rad/s, rad/s, m/s.
    """
    v = np.asarray(velocity_n, dtype=float)
    r_m, r_n = radii(lat)
    h = np.asarray(height_ell, dtype=float)
    out = np.empty(np.broadcast_shapes(v.shape, (*np.shape(r_m), 3)))
    out[..., 0] = v[..., 0] / (r_m + h)
    out[..., 1] = v[..., 1] / ((r_n + h) * np.cos(lat))
    out[..., 2] = -v[..., 2]
    return out


def offset_ned_to_geodetic(
    lat: ArrayLike, height_ell: ArrayLike, offset_n: ArrayLike
) -> FloatArray:
    """Small NED displacement to a ``(dlat, dlon, dheight)`` change, shape ``(..., 3)``.

    First order in the displacement, exact enough for metre-level sensor errors (the second-order
    term is below 1e-6 m for 100 m offsets).
    """
    return geodetic_rates(lat, height_ell, offset_n)


def geodetic_to_ecef(lat: ArrayLike, lon: ArrayLike, height_ell: ArrayLike) -> FloatArray:
    """Geodetic coordinates (rad, rad, m) to ECEF, shape ``(..., 3)``, m."""
    _, r_n = radii(lat)
    h = np.asarray(height_ell, dtype=float)
    cl = np.cos(lat)
    out = np.empty((*np.broadcast_shapes(np.shape(lat), np.shape(lon), h.shape), 3))
    out[..., 0] = (r_n + h) * cl * np.cos(lon)
    out[..., 1] = (r_n + h) * cl * np.sin(lon)
    out[..., 2] = (r_n * (1.0 - E2) + h) * np.sin(lat)
    return out


def ecef_to_geodetic(r_e: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ECEF (m, shape ``(..., 3)``) to geodetic latitude, longitude (rad), ellipsoidal height (m).

    Bowring's initial value refined by two Newton-like iterations: sub-micrometre near the Earth's
    surface.
    """
    r = np.asarray(r_e, dtype=float)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    ep2 = E2 / (1.0 - E2)
    theta = np.arctan2(z * A, p * B)
    lat = np.arctan2(z + ep2 * B * np.sin(theta) ** 3, p - E2 * A * np.cos(theta) ** 3)
    for _ in range(2):
        _, r_n = radii(lat)
        h = p * np.cos(lat) + z * np.sin(lat) - A**2 / r_n
        lat = np.arctan2(z, p * (1.0 - E2 * r_n / (r_n + h)))
    _, r_n = radii(lat)
    h = p * np.cos(lat) + z * np.sin(lat) - A**2 / r_n
    return lat, lon, h


def mat_en(lat: ArrayLike, lon: ArrayLike) -> FloatArray:
    """Rotation NED -> ECEF at a geodetic position, shape ``(..., 3, 3)``."""
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    out = np.empty((*np.broadcast_shapes(np.shape(lat), np.shape(lon)), 3, 3))
    out[..., 0, 0] = -sl * co
    out[..., 0, 1] = -so
    out[..., 0, 2] = -cl * co
    out[..., 1, 0] = -sl * so
    out[..., 1, 1] = co
    out[..., 1, 2] = -cl * so
    out[..., 2, 0] = cl
    out[..., 2, 1] = 0.0
    out[..., 2, 2] = -sl
    return out


def geodetic_to_ned(
    lat: ArrayLike, lon: ArrayLike, height_ell: ArrayLike, origin: tuple[float, float, float]
) -> FloatArray:
    """Geodetic points to NED about ``origin = (lat0, lon0, h0)``, shape ``(..., 3)``, m."""
    d_e = geodetic_to_ecef(lat, lon, height_ell) - geodetic_to_ecef(*origin)
    return np.einsum("ji,...j->...i", mat_en(origin[0], origin[1]), d_e)


def ned_to_geodetic(
    r_n: ArrayLike, origin: tuple[float, float, float]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """NED coordinates about ``origin`` (m, shape ``(..., 3)``) to geodetic (rad, rad, m)."""
    r_e = geodetic_to_ecef(*origin) + np.einsum("ij,...j->...i", mat_en(origin[0], origin[1]), r_n)
    return ecef_to_geodetic(r_e)


#: the compiled forms numba code calls (``earth.radii_jit(lat)``), made on first use (PEP 562)
#: so that importing this module, and the command line's start, does not import numba
_COMPILED = {"radii_jit": _radii, "gravity_jit": _gravity}


def __getattr__(name: str):
    if name in _COMPILED:
        from replay.jit import compiled

        globals()[name] = kernel = compiled(_COMPILED[name])
        return kernel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
