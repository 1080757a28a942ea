"""The navigation solution every scheme returns, so that schemes compare on equal terms."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import NavStream

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Solution:
    """A navigation solution of a scheme, comparable across schemes.

    Attributes
    ----------
    nav : NavStream
        At the scheme's own output times (the loose filter's epochs, the separate scheme's IMU
        samples; the pipeline keeps the judging grid's rows unless asked for the full rate);
        heights above the ellipsoid, or MSL when the log's GNSS heights are MSL and the geoid
        undulation is not known (``nav.height_datum`` says which).
    sigma_position_n, sigma_velocity_n : (n, 3) float64
        The scheme's own 1-sigma per NED axis (m, m/s).
    notes : dict
        How it was made (options, datum conversions, counts of restarts).
    innovations : dict
        Per measurement kind, what the scheme's aiding said against its own prediction
        (``replay.loose.Innovations``): the separate scheme's fixes against its free INS
        just before each restart. The loose filter keeps its own in its diagnostics.
    """

    scheme: str
    nav: NavStream
    sigma_position_n: FloatArray
    sigma_velocity_n: FloatArray
    notes: dict[str, str] = field(default_factory=dict)
    innovations: dict[str, Any] = field(default_factory=dict)

    def rows(self, index: NDArray[np.bool_] | NDArray[np.int64]) -> Solution:
        """The same solution at a subset of its rows."""
        return Solution(
            self.scheme,
            self.nav.rows(index),
            self.sigma_position_n[index],
            self.sigma_velocity_n[index],
            dict(self.notes),
            dict(self.innovations),
        )
