"""The Earth's main magnetic field from the World Magnetic Model, in the navigation frame.

Model: **WMM2025** (NOAA NCEI and the British Geological Survey; epoch 2025.0, valid from
2024-11-13 to 2030-01-01), degree and order 12, evaluated by NOAA's own Python package
``wmm-calculator`` (module ``wmm``, pure Python and numpy, vectorised). The model gives the core
field only: crustal anomalies (typically 100-300 nT on the ground, up to degrees of declination
near ore bodies) and the external field are not in it, which NOAA's error model states as about
0.3-0.5 deg of declination and 130-150 nT per component (1 sigma).

Conventions as in the rest of ``replay``: geodetic latitude and longitude in radians, height
above the WGS-84 ellipsoid in m, time as a decimal year (:func:`decimal_year`), the field in tesla
in NED (``field_n[:, 0]`` north X, ``[:, 1]`` east Y, ``[:, 2]`` down Z). Declination is the
angle from true north to the horizontal field, positive east; inclination is the angle of the
field below the horizontal, positive down. Every function broadcasts its arguments against each
other and returns one row per broadcast element.
"""

from __future__ import annotations

import datetime as dt
import warnings

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

MODEL = "WMM2025"
#: reference epoch of the coefficients, decimal year
EPOCH = 2025.0
#: the model is valid for decimal years in [VALID_FROM, VALID_UNTIL)
VALID_UNTIL = 2030.0
NT = 1e-9  #: tesla per nanotesla (the model's unit)
_CHUNK = 20_000  # points per evaluation: the package holds ~5 kB per point


def decimal_year(day: dt.date | dt.datetime) -> float:
    """The decimal year of a date (or time) as the WMM software counts it.

    ``year + (day of year - 1 + fraction of the day) / days in that year``: 2025-01-01 is
    2025.0, 2026-07-02 is 2026.4986.
    """
    start = dt.datetime(day.year, 1, 1)
    length = (dt.datetime(day.year + 1, 1, 1) - start).total_seconds()
    moment = day if isinstance(day, dt.datetime) else dt.datetime(day.year, day.month, day.day)
    return day.year + (moment.replace(tzinfo=None) - start).total_seconds() / length


#: the first day of the model's validity (its release), as a decimal year
VALID_FROM = decimal_year(dt.date(2024, 11, 13))


def _flat(*args: ArrayLike) -> list[FloatArray]:
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in args))
    return [np.ravel(a) for a in arrays]


def _geoid_table_lazily() -> None:
    """Have geomaglib's geoid table load only where it is used.

    ``wmm`` imports ``geomaglib.util``, which imports ``geomaglib.geoid``: a 1441 x 721 grid
    written as 8 MB of Python source, 0.13 s to import (``python -X importtime``), for the
    conversion of heights above the geoid, which :func:`field_n` never asks for (its heights
    are ellipsoidal). A stand-in module takes its place in ``sys.modules``; its first
    attribute asked for (PEP 562's module ``__getattr__``) runs the real module and copies it
    in. (``importlib.util.LazyLoader`` does not serve: on Python 3.11 the import system's own
    look at ``__spec__``, when geomaglib.util imports the module, already loads it.) Nothing
    is done where it is imported already or not found.
    """
    import importlib.util
    import sys
    import types
    from pathlib import Path

    name = "geomaglib.geoid"
    if name in sys.modules:
        return
    package = importlib.util.find_spec("geomaglib")  # a top-level name: found, not imported
    if package is None or not package.submodule_search_locations:
        return
    path = Path(next(iter(package.submodule_search_locations))) / "geoid.py"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None or not path.is_file():
        return
    stand_in = types.ModuleType(name)
    stand_in.__spec__, stand_in.__file__ = spec, str(path)

    def load(attr: str) -> object:
        real = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(real)  # type: ignore[union-attr]
        vars(stand_in).update(vars(real))
        del vars(stand_in)["__getattr__"]
        sys.modules[name] = stand_in
        return getattr(stand_in, attr)

    stand_in.__getattr__ = load  # type: ignore[method-assign]
    sys.modules[name] = stand_in


def field_n(
    lat_rad: ArrayLike, lon_rad: ArrayLike, height_m: ArrayLike, decimal_year: ArrayLike
) -> FloatArray:
    """The main field in NED from WMM2025, tesla.

    Parameters
    ----------
    lat_rad, lon_rad : array_like
        Geodetic latitude and longitude, rad.
    height_m : array_like
        Height above the WGS-84 ellipsoid, m.
    decimal_year : array_like
        Time, decimal year in ``[VALID_FROM, VALID_UNTIL)`` (see :func:`decimal_year`).

    Returns
    -------
    (n, 3) float64
        North, east and down components, T, one row per element of the broadcast arguments.

    Raises
    ------
    ValueError
        A time outside the model's validity, or a latitude outside +-90 deg.
    """
    _geoid_table_lazily()
    from wmm import wmm_calc  # imported here: the package loads in ~0.3 s

    lat, lon, h, year = _flat(lat_rad, lon_rad, height_m, decimal_year)
    if np.any(~np.isfinite(year)) or np.any(year < VALID_FROM) or np.any(year >= VALID_UNTIL):
        raise ValueError(
            f"{MODEL} is valid for {VALID_FROM:.4f} <= decimal year < {VALID_UNTIL:g}, got"
            f" {year.min():.4f} to {year.max():.4f}"
        )
    lat_deg = np.degrees(lat)
    lon_deg = (np.degrees(lon) + 180.0) % 360.0 - 180.0
    out = np.empty((lat.size, 3))
    for k0 in range(0, lat.size, _CHUNK):
        part = slice(k0, k0 + _CHUNK)
        model = wmm_calc()  # one per chunk: the package caches its inputs between calls
        model.setup_time(dyear=year[part])
        with warnings.catch_warnings():
            # the package warns of heights outside -1..1900 km, where it is still evaluated
            warnings.filterwarnings("ignore", message=".*MilSpec at this altitude.*")
            model.setup_env(lat_deg[part], lon_deg[part], h[part], unit="m")
        x, y, z = model.forward_base()
        out[part] = np.column_stack([x, y, z]) * NT
    return out


def declination_rad(
    lat_rad: ArrayLike, lon_rad: ArrayLike, height_m: ArrayLike, decimal_year: ArrayLike
) -> FloatArray:
    """Magnetic declination (true north to the horizontal field, positive east), rad, shape (n,).

    Arguments as :func:`field_n`.
    """
    b = field_n(lat_rad, lon_rad, height_m, decimal_year)
    return np.arctan2(b[:, 1], b[:, 0])


def inclination_rad(
    lat_rad: ArrayLike, lon_rad: ArrayLike, height_m: ArrayLike, decimal_year: ArrayLike
) -> FloatArray:
    """Magnetic inclination (dip below the horizontal, positive down), rad, shape (n,).

    Arguments as :func:`field_n`.
    """
    b = field_n(lat_rad, lon_rad, height_m, decimal_year)
    return np.arctan2(b[:, 2], np.hypot(b[:, 0], b[:, 1]))
