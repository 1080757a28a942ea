"""The loosely coupled filter's measurement models: one compiled function per kind (``baro_into``,
``gnss_position_into``, ``gnss_velocity_into``, ``mag_into``) and ``model`` over them.

A kind is an integer code (usable inside numba). ``model(kind, nav, mat_nb, meas, ...)`` writes
the observation ``z`` (INS minus sensor, so that the innovation is ``z - H x``), the rows of H as
index/value pairs (``replay.kalman``'s sparse rows), the update's and the gate's R, and returns
the number of rows and the gate's chi-square quantile. The filter loop runs each epoch's
scheduled measurements through ``replay.kalman.gated_update`` and knows no kind's rows: adding a
kind is a model here, its stream and a test.

Kinds (errors INS minus true, ``replay.error_model``'s states):

- ``BARO_HEIGHT``: ``z = h_ins - (h_baro - dH_est)``, taken against the INS at the sample's own
  time and applied at the next epoch, ``age`` seconds later; H = -1 on the down-position
  error, -1 on the baro error, and ``+age`` on the down-velocity error (the down error then was
  ``e_down - age e_vdown``). docs/paper.md's row, in NED.
- ``GNSS_POSITION``: north, east (and down when GNSS gives the height), INS antenna minus
  receiver. With a lever arm ``l`` the antenna is at ``p + mat_nb l``, which moves with the
  misalignment as ``[(mat_nb l) x] phi``.
- ``GNSS_VELOCITY``: NED, INS antenna minus receiver; the antenna moves at ``v + mat_nb (w_b x
  l)`` (the Earth and transport rates, 1e-4 of it, are left out), which moves with the
  misalignment as ``[(mat_nb (w_b x l)) x] phi``.
- ``MAG_FIELD``: the 3-axis body field, predicted ``mat_nb' h_n`` (the Earth's field in NED at
  the epoch, ``nav[NAV_FIELD]``) minus the measured field less the estimated hard iron. With the
  misalignment ``phi`` (``mat_nb,true = (I + [phi x]) mat_nb``) and the hard-iron error ``b``
  (true minus estimated): ``z = -mat_nb' [h_n x] phi - b``. A 3-axis update rather than a
  heading: a heading from a tilt-compensated compass carries the tilt error times
  tan(inclination) (3.5x at 74 deg), the 3-axis row weighs each axis by what it says; the
  hard-iron states take the residual calibration, observable as the vehicle turns.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from replay import kalman
from replay.error_model import ATT0, BARO0, MAG0, N_STATES, N_STATES_MAG, POS0, VEL0
from replay.jit import njit

FloatArray = NDArray[np.float64]

BARO_HEIGHT, GNSS_POSITION, GNSS_VELOCITY, MAG_FIELD = 0, 1, 2, 3
N_KINDS = 4
KIND_NAMES = ("baro", "gnss_position", "gnss_velocity", "mag")

# what a model sees of the INS at the epoch: ``nav`` (NAV_SIZE,)
NAV_LAT, NAV_LON, NAV_H = 0, 1, 2  #: rad, rad, m: the INS at the measurement time
NAV_V = 3  #: NED velocity, 3 values, m/s
NAV_W = 6  #: body rate (compensated, the last IMU sample's), 3 values, rad/s
NAV_M_PER_RAD_LAT = 9  #: (R_M + h), m per radian of latitude
NAV_M_PER_RAD_LON = 10  #: (R_N + h) cos lat, m per radian of longitude
NAV_FIELD = 11  #: the Earth's magnetic field in NED at the epoch, 3 values, tesla
NAV_SIZE = 14
# a measurement's values: ``meas`` (MEAS_SIZE,). Baro: (z, age). GNSS position: lat, lon,
# height (rad, rad, m), then per axis N, E, D the update's R and the gate's R (m^2); GNSS
# velocity: N, E, D (m/s), then the R and gate R per axis ((m/s)^2). A NaN value is an axis
# the receiver does not give (GPS_RAW_INT has no vertical velocity): it gets no row.
# Magnetometer: the body field less the estimated hard iron (T), then R and gate R (T^2).
MEAS_VALUE, MEAS_R, MEAS_R_GATE = 0, 3, 6
MEAS_SIZE = 9


# The measurement step runs at every epoch: its helpers pass 3-vectors as three floats, so that
# it allocates nothing (``tests/test_loose.py`` counts the loop's allocations).


@njit(cache=True, no_cpython_wrapper=True)
def _rotated(mat, x, y, z):  # pragma: no cover - compiled
    """``mat @ (x, y, z)`` for a 3x3 matrix, as three floats."""
    return (
        mat[0, 0] * x + mat[0, 1] * y + mat[0, 2] * z,
        mat[1, 0] * x + mat[1, 1] * y + mat[1, 2] * z,
        mat[2, 0] * x + mat[2, 1] * y + mat[2, 2] * z,
    )


@njit(cache=True, no_cpython_wrapper=True)
def _antenna_velocity(mat_nb, w_b, lever_b):  # pragma: no cover - compiled
    """The antenna's velocity about the IMU, ``mat_nb (w_b x lever_b)``, as three floats."""
    cx = w_b[1] * lever_b[2] - w_b[2] * lever_b[1]
    cy = w_b[2] * lever_b[0] - w_b[0] * lever_b[2]
    cz = w_b[0] * lever_b[1] - w_b[1] * lever_b[0]
    return _rotated(mat_nb, cx, cy, cz)


@njit(cache=True, no_cpython_wrapper=True)
def antenna_velocity_into(mat_nb, w_b, lever_b, out):  # pragma: no cover - compiled
    """The antenna's velocity about the IMU, ``mat_nb (w_b x lever_b)``, into ``out`` (3,)."""
    out[0], out[1], out[2] = _antenna_velocity(mat_nb, w_b, lever_b)


@njit(cache=True, no_cpython_wrapper=True)
def antenna_offset_into(mat_nb, lever_b, out):  # pragma: no cover - compiled
    """The antenna's offset from the IMU in NED, ``mat_nb lever_b``, into ``out`` (3,)."""
    out[0], out[1], out[2] = _rotated(mat_nb, lever_b[0], lever_b[1], lever_b[2])


@njit(cache=True, no_cpython_wrapper=True)
def _skew_rows(idx, val, nnz, a0, a1, a2, axis, n_rows):  # pragma: no cover - compiled
    """Append ``[a x]`` on the misalignment states to the sparse rows 0..n_rows-1, row ``i``
    being the NED axis ``axis[i]``; a = (a0, a1, a2)."""
    for i in range(n_rows):
        ax = axis[i]
        for j in range(3):
            if ax == j:
                continue
            if ax == 0:
                v = -a2 if j == 1 else a1
            elif ax == 1:
                v = a2 if j == 0 else -a0
            else:
                v = -a1 if j == 0 else a0
            idx[i, nnz[i]] = ATT0 + j
            val[i, nnz[i]] = v
            nnz[i] += 1


@njit(cache=True, no_cpython_wrapper=True)
def _clear(nnz):  # pragma: no cover - compiled
    for i in range(nnz.shape[0]):
        nnz[i] = 0


@njit(cache=True, no_cpython_wrapper=True)
def baro_into(
    nav,
    mat_nb,
    meas,
    lever_b,
    n_pos,
    r_tab,
    r_gate_tab,
    gate_tab,
    idx,
    val,
    nnz,
    z,
    r,
    r_gate,
    axis,
):  # pragma: no cover - compiled
    """``model`` for ``BARO_HEIGHT`` (its arguments but the kind)."""
    _clear(nnz)
    idx[0, 0], val[0, 0] = POS0 + 2, -1.0
    idx[0, 1], val[0, 1] = BARO0, -1.0
    idx[0, 2], val[0, 2] = VEL0 + 2, meas[1]
    nnz[0] = 3
    z[0] = meas[0]
    r[0], r_gate[0], axis[0] = r_tab[BARO_HEIGHT], r_gate_tab[BARO_HEIGHT], 0
    return 1, gate_tab[BARO_HEIGHT, 1]


@njit(cache=True, no_cpython_wrapper=True)
def _gnss_tail(meas, lever_b, a0, a1, a2, idx, val, nnz, r, r_gate, axis, gates, m):
    """The GNSS kinds' common end: the lever arm's rows on the misalignment, the R per axis,
    and (rows, gate); ``gates`` is the kind's row of the gate table (the kind itself is not
    passed: a literal kind would make numba compile this once per kind)."""
    if lever_b[0] != 0.0 or lever_b[1] != 0.0 or lever_b[2] != 0.0:
        _skew_rows(idx, val, nnz, a0, a1, a2, axis, m)
    for i in range(m):
        r[i] = meas[MEAS_R + axis[i]]
        r_gate[i] = meas[MEAS_R_GATE + axis[i]]
    return m, gates[m]


@njit(cache=True, no_cpython_wrapper=True)
def gnss_position_into(
    nav,
    mat_nb,
    meas,
    lever_b,
    n_pos,
    r_tab,
    r_gate_tab,
    gate_tab,
    idx,
    val,
    nnz,
    z,
    r,
    r_gate,
    axis,
):  # pragma: no cover - compiled
    """``model`` for ``GNSS_POSITION`` (its arguments but the kind)."""
    _clear(nnz)
    a0, a1, a2 = 0.0, 0.0, 0.0  # the antenna about the IMU, NED, m
    if lever_b[0] != 0.0 or lever_b[1] != 0.0 or lever_b[2] != 0.0:
        a0, a1, a2 = _rotated(mat_nb, lever_b[0], lever_b[1], lever_b[2])
    m = np.int64(0)  # int64 from the start: a literal 0 has numba compile _gnss_tail twice
    for a in range(n_pos):
        if np.isnan(meas[MEAS_VALUE + a]):
            continue
        if a == 0:
            z[m] = (nav[NAV_LAT] - meas[0]) * nav[NAV_M_PER_RAD_LAT] + a0
        elif a == 1:
            z[m] = (nav[NAV_LON] - meas[1]) * nav[NAV_M_PER_RAD_LON] + a1
        else:
            z[m] = -(nav[NAV_H] - meas[2]) + a2
        idx[m, 0], val[m, 0], nnz[m], axis[m] = POS0 + a, 1.0, 1, a
        m += 1
    return _gnss_tail(
        meas, lever_b, a0, a1, a2, idx, val, nnz, r, r_gate, axis, gate_tab[GNSS_POSITION], m
    )


@njit(cache=True, no_cpython_wrapper=True)
def gnss_velocity_into(
    nav,
    mat_nb,
    meas,
    lever_b,
    n_pos,
    r_tab,
    r_gate_tab,
    gate_tab,
    idx,
    val,
    nnz,
    z,
    r,
    r_gate,
    axis,
):  # pragma: no cover - compiled
    """``model`` for ``GNSS_VELOCITY`` (its arguments but the kind)."""
    _clear(nnz)
    arm = (0.0, 0.0, 0.0)  # the antenna's velocity about the IMU, NED, m/s
    if lever_b[0] != 0.0 or lever_b[1] != 0.0 or lever_b[2] != 0.0:
        arm = _antenna_velocity(mat_nb, nav[NAV_W : NAV_W + 3], lever_b)
    m = np.int64(0)  # int64 from the start: a literal 0 has numba compile _gnss_tail twice
    for a in range(3):
        if np.isnan(meas[MEAS_VALUE + a]):
            continue
        z[m] = nav[NAV_V + a] + arm[a] - meas[MEAS_VALUE + a]
        idx[m, 0], val[m, 0], nnz[m], axis[m] = VEL0 + a, 1.0, 1, a
        m += 1
    return _gnss_tail(
        meas,
        lever_b,
        arm[0],
        arm[1],
        arm[2],
        idx,
        val,
        nnz,
        r,
        r_gate,
        axis,
        gate_tab[GNSS_VELOCITY],
        m,
    )


@njit(cache=True, no_cpython_wrapper=True)
def mag_into(
    nav,
    mat_nb,
    meas,
    lever_b,
    n_pos,
    r_tab,
    r_gate_tab,
    gate_tab,
    idx,
    val,
    nnz,
    z,
    r,
    r_gate,
    axis,
):  # pragma: no cover - compiled
    """``model`` for ``MAG_FIELD`` (its arguments but the kind)."""
    _clear(nnz)
    h = nav[NAV_FIELD : NAV_FIELD + 3]
    for a in range(3):  # row a: mat_nb' h minus the field; -(mat_nb' [h x]) on phi, -1 on b
        z[a] = mat_nb[0, a] * h[0] + mat_nb[1, a] * h[1] + mat_nb[2, a] * h[2]
        z[a] -= meas[MEAS_VALUE + a]
        # row a of mat_nb' [h x] is (c x h)', c the column a of mat_nb: the row is (h x c)'
        c0, c1, c2 = mat_nb[0, a], mat_nb[1, a], mat_nb[2, a]
        idx[a, 0], val[a, 0] = ATT0, h[1] * c2 - h[2] * c1
        idx[a, 1], val[a, 1] = ATT0 + 1, h[2] * c0 - h[0] * c2
        idx[a, 2], val[a, 2] = ATT0 + 2, h[0] * c1 - h[1] * c0
        idx[a, 3], val[a, 3] = MAG0 + a, -1.0
        nnz[a], axis[a] = 4, a
        r[a], r_gate[a] = r_tab[MAG_FIELD], r_gate_tab[MAG_FIELD]
    return 3, gate_tab[MAG_FIELD, 3]


@njit(cache=True)
def model(
    kind,
    nav,
    mat_nb,
    meas,
    lever_b,
    n_pos,
    r_tab,
    r_gate_tab,
    gate_tab,
    idx,
    val,
    nnz,
    z,
    r,
    r_gate,
    axis,
):  # pragma: no cover
    """One measurement of ``kind`` (module docstring) into the sparse rows and z, R, R_gate.

    Parameters
    ----------
    kind : int
        ``BARO_HEIGHT``, ``GNSS_POSITION`` or ``GNSS_VELOCITY``.
    nav : (NAV_SIZE,) float64
        The INS at the measurement time (``NAV_*``).
    mat_nb : (3, 3) float64
    meas : (MEAS_SIZE,) float64
        The measurement's values (``MEAS_SIZE``).
    lever_b : (3,) float64
        IMU-to-antenna lever arm, body FRD, m (zeros: none).
    n_pos : int
        GNSS position rows at most: 2 (north, east) or 3 (and down, where the height is finite).
    r_tab, r_gate_tab : (N_KINDS,) float64
        Per kind: the update's noise variance and the gate's (the baro's; the GNSS kinds carry
        theirs in ``meas``).
    gate_tab : (N_KINDS, MAX_ROWS + 1) float64
        The gate's chi-square quantile per kind and number of rows.
    idx, val, nnz, z, r, r_gate
        Out: the rows (``replay.kalman.gated_update``'s layout), the observation and the
        variances.
    axis : (MAX_ROWS,) int64
        Out: the axis (N, E, D: 0, 1, 2) of each row (0 for the baro).

    Returns
    -------
    int
        The number of rows (0: nothing measured).
    float
        The gate.
    """
    if kind == BARO_HEIGHT:
        return baro_into(
            nav,
            mat_nb,
            meas,
            lever_b,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    if kind == GNSS_POSITION:
        return gnss_position_into(
            nav,
            mat_nb,
            meas,
            lever_b,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    if kind == MAG_FIELD:
        return mag_into(
            nav,
            mat_nb,
            meas,
            lever_b,
            n_pos,
            r_tab,
            r_gate_tab,
            gate_tab,
            idx,
            val,
            nnz,
            z,
            r,
            r_gate,
            axis,
        )
    return gnss_velocity_into(
        nav,
        mat_nb,
        meas,
        lever_b,
        n_pos,
        r_tab,
        r_gate_tab,
        gate_tab,
        idx,
        val,
        nnz,
        z,
        r,
        r_gate,
        axis,
    )


def dense_rows(
    kind: int,
    meas: FloatArray | None = None,
    mat_nb: FloatArray | None = None,
    lever_b: FloatArray | None = None,
    w_b: FloatArray | None = None,
    n_pos: int = 3,
    field_n: FloatArray | None = None,
) -> FloatArray:
    """H of one measurement as a dense (m, 25) matrix (for tests and reports; the last three
    columns, the magnetometer's hard iron, exist only in a filter with a magnetometer).

    ``meas`` as ``model`` takes it (for the baro: ``(z, age)``; NaN drops a GNSS axis);
    ``mat_nb`` (identity),
    ``lever_b`` (none) and ``w_b`` (zero) as the INS has them.
    """
    nav = np.zeros(NAV_SIZE)
    nav[NAV_M_PER_RAD_LAT] = nav[NAV_M_PER_RAD_LON] = 1.0
    if w_b is not None:
        nav[NAV_W : NAV_W + 3] = w_b
    if field_n is not None:
        nav[NAV_FIELD : NAV_FIELD + 3] = field_n
    mv = np.zeros(MEAS_SIZE)
    mv[MEAS_R:] = 1.0
    if meas is not None:
        mv[: len(meas)] = meas
    idx = np.zeros((kalman.MAX_ROWS, kalman.MAX_NNZ), np.int64)
    val = np.zeros((kalman.MAX_ROWS, kalman.MAX_NNZ))
    nnz = np.zeros(kalman.MAX_ROWS, np.int64)
    z, r, rg = (np.zeros(kalman.MAX_ROWS) for _ in range(3))
    m, _ = model(
        kind,
        nav,
        np.eye(3) if mat_nb is None else np.ascontiguousarray(mat_nb, float),
        mv,
        np.zeros(3) if lever_b is None else np.asarray(lever_b, float),
        n_pos,
        np.ones(N_KINDS),
        np.ones(N_KINDS),
        np.full((N_KINDS, kalman.MAX_ROWS + 1), np.inf),
        idx,
        val,
        nnz,
        z,
        r,
        rg,
        np.zeros(kalman.MAX_ROWS, np.int64),
    )
    h = np.zeros((m, N_STATES_MAG if kind == MAG_FIELD else N_STATES))
    for i in range(m):
        for j in range(nnz[i]):
            h[i, idx[i, j]] += val[i, j]
    return h


def baro_row(age_s: float = 0.0) -> FloatArray:
    """H (1, 22) of a baro sample taken ``age_s`` seconds before the epoch it updates."""
    return dense_rows(BARO_HEIGHT, np.array([0.0, age_s]))


def position_rows(
    n: int, mat_nb: FloatArray | None = None, lever_b: FloatArray | None = None
) -> FloatArray:
    """H (n, 22) of the GNSS position (north, east[, down])."""
    return dense_rows(GNSS_POSITION, mat_nb=mat_nb, lever_b=lever_b, n_pos=n)


def velocity_rows(
    mat_nb: FloatArray | None = None,
    lever_b: FloatArray | None = None,
    w_b: FloatArray | None = None,
) -> FloatArray:
    """H (3, 22) of the GNSS velocity."""
    return dense_rows(GNSS_VELOCITY, mat_nb=mat_nb, lever_b=lever_b, w_b=w_b)


def mag_rows(mat_nb: FloatArray, field_n: FloatArray) -> FloatArray:
    """H (3, 25) of the magnetometer's body field, for an Earth field ``field_n`` (NED, T)."""
    return dense_rows(MAG_FIELD, mat_nb=mat_nb, field_n=field_n)
