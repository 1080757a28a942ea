"""The GNSS noise a scheme believes: the sensor spec's model and the receiver's own accuracy.

A receiver reports, per fix, its estimate of its errors (``GnssStream.h_acc_m``, ``v_acc_m``,
``speed_acc_mps``; NaN where the log has none, a reported 0 is read as unknown). The spec
models the errors as a white part (``position_sv_sigma_m``, ``velocity_sys_sigma_mps``) plus a
Gauss-Markov part (``position_gm``, ``velocity_gm``) whose correlation the loose filter handles
by inflating the update's R (``replay.loose``).

**Which sigma** (``mode``, ``--gnss-accuracy``), per axis and epoch:

- ``spec``: the spec's total sigma, whatever the log says;
- ``log``: the receiver's where it reports one, else the spec's;
- ``max`` (default): the larger of the two. A receiver that reports 5 m is not believed to be
  at the spec's 2 m; one that reports 0.3 m with a spec of 2 m is not believed either, since
  receivers are often optimistic and the spec is the error of the receiver class.

The receiver's ``h_acc`` is taken as the sigma of each horizontal axis (as PX4's EKF2 takes
``eph``), ``v_acc`` as the down axis', ``speed_acc`` as each velocity axis'.

**How a sigma splits into white and Gauss-Markov parts.** One number says nothing of its
correlation. Up to the spec's total, both parts scale together (the spec's proportions). Above
it, the Gauss-Markov part stays the spec's and the excess is white: a receiver's reported
accuracy grows with what changes from fix to fix (geometry, multipath, fewer satellites).
Taking a 5 m sigma wholly as Gauss-Markov would multiply it by the coloured-noise inflation
(about 400 for a 20 s correlation time at 10 Hz): an R some 20 times too large in sigma.

- The update's R: ``white^2 + gm^2 * inflation``.
- The gate's R: ``white^2 + gm^2``, the per-fix variance the innovation really has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay.flightlog import GnssStream
from replay.specs import GnssSpec

FloatArray = NDArray[np.float64]

MODES = ("spec", "log", "max")
#: how each mode reads, for the notes of a result
RULES = {
    "spec": "the spec's sigma (the receiver's accuracy ignored)",
    "log": "the receiver's accuracy where the log has it, else the spec's",
    "max": "the larger of the receiver's accuracy and the spec's sigma",
}


@dataclass(frozen=True)
class GnssNoise:
    """Per fix and axis, the variances a scheme uses.

    Attributes
    ----------
    r_update, r_gate : (n, 6) float64
        Position N, E, D (m^2) and velocity N, E, D ((m/s)^2): the update's R (the
        Gauss-Markov part inflated) and the gate's R.
    sigma : (n, 6) float64
        The total 1-sigma chosen per axis (m, m/s).
    from_log : (n, 6) bool
        Where the receiver's accuracy set the sigma (it exceeded the spec's, or ``mode`` is
        ``log``).
    """

    r_update: FloatArray
    r_gate: FloatArray
    sigma: FloatArray
    from_log: NDArray[np.bool_]


def receiver_sigma(gnss: GnssStream) -> FloatArray:
    """The receiver's reported 1-sigma per axis (n, 6): h, h, v accuracy, then the speed
    accuracy three times; NaN where unknown (absent, 0 or not finite)."""
    cols = (gnss.h_acc_m, gnss.h_acc_m, gnss.v_acc_m, *(gnss.speed_acc_mps,) * 3)
    out = np.column_stack([np.asarray(c, float) for c in cols])
    with np.errstate(invalid="ignore"):
        out[~(out > 0.0)] = np.nan
    return out


def _split(
    sigma: FloatArray, white: float, gm: float, inflation: float
) -> tuple[FloatArray, FloatArray]:
    """(update R, gate R) of total sigmas ``sigma`` with the spec's ``white`` and ``gm`` parts
    (module docstring)."""
    total2 = white * white + gm * gm
    s2 = sigma * sigma
    below = s2 <= total2
    scale2 = np.where(below, s2 / total2 if total2 > 0 else 0.0, 1.0)
    gm2 = gm * gm * scale2
    white2 = np.where(below, white * white * scale2, s2 - gm * gm)
    return white2 + gm2 * inflation, white2 + gm2


def gnss_noise(
    gnss: GnssStream,
    spec: GnssSpec,
    mode: str = "max",
    inflation_position: float = 1.0,
    inflation_velocity: float = 1.0,
) -> GnssNoise:
    """The variances per fix and axis (module docstring).

    Parameters
    ----------
    gnss : GnssStream
    spec : GnssSpec
        The receiver model the scheme believes.
    mode : {"spec", "log", "max"}
    inflation_position, inflation_velocity : float
        The coloured-noise factors on the Gauss-Markov parts of the update's R (1: none).
    """
    if mode not in MODES:
        raise ValueError(f"GNSS accuracy mode must be one of {', '.join(MODES)}, not {mode!r}")
    n = gnss.t.size
    spec_sigma = np.array([spec.position_sigma_m] * 3 + [spec.velocity_sigma_mps] * 3)
    log = receiver_sigma(gnss)
    known = np.isfinite(log)
    if mode == "spec":
        sigma = np.broadcast_to(spec_sigma, (n, 6)).copy()
        from_log = np.zeros((n, 6), bool)
    elif mode == "log":
        sigma = np.where(known, log, spec_sigma)
        from_log = known
    else:
        sigma = np.where(known, np.fmax(log, spec_sigma), spec_sigma)
        from_log = known & (log > spec_sigma)
    r_update, r_gate = np.empty((n, 6)), np.empty((n, 6))
    r_update[:, :3], r_gate[:, :3] = _split(
        sigma[:, :3], spec.position_sv_sigma_m, spec.position_gm.sigma, inflation_position
    )
    r_update[:, 3:], r_gate[:, 3:] = _split(
        sigma[:, 3:], spec.velocity_sys_sigma_mps, spec.velocity_gm.sigma, inflation_velocity
    )
    return GnssNoise(r_update, r_gate, sigma, from_log)
