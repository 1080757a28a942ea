"""The loosely coupled INS/GNSS/baro filter: a 22-state error-state Kalman filter, closed loop.

Between filter epochs the INS (``replay.strapdown``) integrates the IMU samples corrected by
the current sensor-error estimates. The epochs are the GNSS epochs, and during GNSS outages one
per ``update_interval_s`` (0.1 s). Each baro sample's innovation is taken against the INS at its
own time; the samples wait for the next epoch and update it one by one after its covariance
step (sequential scalar updates, O(n^2) each, with the sample's age on the down-velocity error,
and each with its own gate). So the 22x22 covariance step runs at 10 Hz, not per baro sample,
as in PX4 EKF2 and ArduPilot EKF3. ``update_interval_s=0`` makes every baro sample an epoch.
At each epoch the covariance is propagated over the elapsed interval (``Phi = I + F dt +
(F dt)^2 / 2`` with F from ``replay.error_model`` at the current state, ``Qd`` exact per
docs/paper.md) and the measurements of that epoch update it:

- baro height: ``y = h_ins - (h_baro - dH_est)``, H = -1 on the down-position error and -1 on
  the baro state (docs/paper.md's row, in NED);
- GNSS position (north, east, and down when the height source is GNSS) and velocity, INS minus
  receiver, H = I on the position / velocity errors.

The INS is propagated to the measurement time (position extrapolated by the velocity from the
last IMU sample). After each update the navigation errors are fed back into the INS and the
sensor errors into the IMU compensation (the drift and baro parts decaying with their
correlation times between epochs), and the error state is reset to zero.

Coloured GNSS noise: the paper's GNSS errors (docs/paper.md) are Gauss-Markov with tau = 1 s
sampled at 10 Hz; the default ``coloured_noise="inflate"`` multiplies the Gauss-Markov part of R by
``(1 + rho) / (1 - rho)``, ``rho = exp(-dt / tau)`` (the variance of the mean of correlated
samples: the filter then takes in no more information than the independent samples hold), and
gates with the uninflated R so that the gate keeps its meaning. ``"white"`` treats them as white
(inconsistent: for comparison).

Gating: a chi-square test on each GNSS measurement vector and on each baro sample
(``gate_probability``); GNSS position (or velocity) rejected for longer than ``glitch_reset_s``
resets the INS position (velocity) to the receiver's and its covariance to the receiver's
noise, each on its own timer, as ArduPilot's GLITCH_RAD does; baro rejected that long resets
the INS height to the baro's (ArduPilot's height timeout).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from replay import chi_square, heights, kalman
from replay.error_model import (
    ACC_BIAS,
    ACC_DRIFT,
    ATT0,
    BARO,
    GYRO_BIAS,
    GYRO_DRIFT,
    MAG,
    N_NAV,
    N_STATES,
    NAMES,
    POS,
    POS0,
    VEL,
    VEL0,
)
from replay.errors import ReplayError
from replay.flightlog import FlightLog, GnssStream, NavStream, usable_epochs
from replay.gnss_noise import RULES, GnssNoise, gnss_noise
from replay.loose_kernel import OK, PROCESS_FIELDS, node_flags, run
from replay.magnetic import MagInput
from replay.measurements import BARO_HEIGHT, GNSS_POSITION, GNSS_VELOCITY, MAG_FIELD, N_KINDS
from replay.rows import rows_norm
from replay.solution import Solution
from replay.specs import GnssSpec, SensorSpec
from replay.strapdown import NavState, first_after

FloatArray = NDArray[np.float64]
F_REFRESH_S = 0.1  # how often F and Qd are rebuilt, s
#: a clipping accelerometer's noise, 1-sigma per axis per sample, m/s^2: PX4 EKF2's
#: BADACC_BIAS_PNOISE, the figure it switches to while its accelerometer clips
CLIPPED_ACCEL_SIGMA_MPS2 = 4.9
#: and keeps it this long after the last clipped sample, s
CLIPPED_HOLD_S = 1.0
#: a sample's unobserved velocity change (``Shocks.from_coverage``) below this is not added, m/s
COVERAGE_MIN_SIGMA_MPS = 1e-3


@dataclass(frozen=True)
class LooseOptions:
    """Configuration of the loosely coupled filter (module docstring)."""

    height_source: str = "baro"
    coloured_noise: str = "inflate"
    gate_probability: float = 0.999
    glitch_reset_s: float = 5.0
    lever_arm_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    update_interval_s: float = 0.1
    gnss_accuracy: str = "max"

    def label(self) -> str:
        return f"loose/{self.height_source}"


@dataclass(frozen=True)
class Shocks:
    """Motion the IMU log did not resolve: the filter's covariance grows by it.

    A point-sampled IMU that caught a shock shorter than its period in one sample (a
    touchdown, a knock) has had that sample replaced (``replay.plausibility.despiked``). The
    velocity and attitude change the shock really made lie somewhere between none and the
    spike integrated over the whole period; the filter takes it as a step of that size
    (1-sigma), so that the next fixes correct the INS at once instead of being outweighed.

    Attributes
    ----------
    t : (k,) float64
        Times of the shocks, s.
    var_velocity : (k,) float64
        Variance of the velocity step per NED axis, m^2/s^2.
    var_tilt : (k,) float64
        Variance of the attitude step per NED axis, rad^2.
    """

    t: FloatArray
    var_velocity: FloatArray
    var_tilt: FloatArray

    @classmethod
    def from_despiked(
        cls,
        t: FloatArray,
        accel_b: FloatArray,
        gyro_b: FloatArray,
        accel_kept: FloatArray,
        gyro_kept: FloatArray,
        rows: NDArray[np.int64],
    ) -> Shocks:
        """The shocks of the replaced ``rows`` of a point-sampled stream.

        Parameters
        ----------
        t : (n,) float64
            Sample times, s.
        accel_b, gyro_b : (n, 3) float64
            The logged samples (m/s^2, rad/s).
        accel_kept, gyro_kept : (n, 3) float64
            The same with the spikes replaced.
        rows : (k,) int64
            The replaced rows (none at either end).
        """
        period = 0.5 * (t[rows + 1] - t[rows - 1])
        dv = rows_norm(accel_b[rows] - accel_kept[rows]) * period
        dtheta = rows_norm(gyro_b[rows] - gyro_kept[rows]) * period
        return cls(np.asarray(t[rows], float), dv**2, dtheta**2)

    @classmethod
    def from_clipping(cls, t: FloatArray, clipped: NDArray[np.bool_]) -> Shocks:
        """The samples whose accelerometer clipped, and those up to ``CLIPPED_HOLD_S`` after:
        their velocity increment is uncertain by ``CLIPPED_ACCEL_SIGMA_MPS2`` times the sample
        period (1-sigma per axis), as PX4's EKF2 takes a clipping accelerometer's noise.

        Parameters
        ----------
        t : (n,) float64
            Sample times, s.
        clipped : (n,) bool
            ``ImuStream.clipped``.
        """
        # each clipped sample and those up to CLIPPED_HOLD_S after it (PX4's EKF2 keeps its
        # clipping noise while its clip counter runs down)
        hold = np.zeros(t.size, bool)
        last = t[clipped]
        k = np.searchsorted(last, t, side="right") - 1
        hold[k >= 0] = t[k >= 0] - last[np.maximum(k, 0)][k >= 0] <= CLIPPED_HOLD_S
        rows = np.nonzero(hold)[0]
        rows = rows[rows > 0]
        dt = t[rows] - t[rows - 1]
        var = (CLIPPED_ACCEL_SIGMA_MPS2 * dt) ** 2
        return cls(np.asarray(t[rows], float), var, np.zeros(rows.size))

    @classmethod
    def from_coverage(
        cls, t: FloatArray, accel_b: FloatArray, covered_s: FloatArray
    ) -> Shocks | None:
        """Interval averages that cover only part of their interval (a decimating logger): the
        velocity change over the part not covered is unknown; its 1-sigma is taken as the
        change of the specific force from the sample before over that part, ``|f_k -
        f_(k-1)| (dt - covered)``: nothing for smooth motion, the missing share of a
        touchdown's impulse for a shock.

        Parameters
        ----------
        t : (n,) float64
            Sample times (interval ends), s.
        accel_b : (n, 3) float64
            Specific force, interval averages, m/s^2.
        covered_s : (n,) float64
            The part of each interval the average covers, s.
        """
        dt = np.diff(t)
        gap = np.clip(dt - covered_s[1:], 0.0, None)
        change = rows_norm(np.diff(accel_b, axis=0))
        sd = change * gap
        rows = np.nonzero(sd > COVERAGE_MIN_SIGMA_MPS)[0]
        if not rows.size:
            return None
        return cls(np.asarray(t[rows + 1], float), sd[rows] ** 2, np.zeros(rows.size))

    @classmethod
    def merged(cls, *parts: Shocks | None) -> Shocks | None:
        """Several sets of shocks as one, in time order (None when there are none)."""
        got = [p for p in parts if p is not None and p.t.size]
        if not got:
            return None
        t = np.concatenate([p.t for p in got])
        order = np.argsort(t, kind="stable")
        return cls(
            t[order],
            np.concatenate([p.var_velocity for p in got])[order],
            np.concatenate([p.var_tilt for p in got])[order],
        )


@dataclass(frozen=True)
class InitialUncertainty:
    """1-sigma of the initial state errors."""

    position_ne_m: float
    height_m: float
    velocity_mps: float
    tilt_rad: float
    heading_rad: float
    velocity_down_mps: float | None = None  #: when it differs (no vertical velocity measured)


@dataclass(frozen=True)
class Innovations:
    """One measurement kind at the epochs it was offered to the filter.

    Attributes
    ----------
    t : (k,) float64
        Epoch times, s.
    innovation, s_diag : (k, m) float64
        INS-minus-sensor innovation and the diagonal of its covariance ``H P H' + R`` (the
        filter's R), in the measurement's units (m, m/s).
    nis : (k,) float64
        Normalised innovation squared with the gating R.
    accepted : (k,) bool
        The gate's decision.
    r_update, r_gate : (k, m) float64
        The update's R (inflated for coloured noise, ``replay.gnss_noise``) and the gate's, per
        row; the gate's S is ``s_diag - r_update + r_gate``.
    """

    t: FloatArray
    innovation: FloatArray
    s_diag: FloatArray
    nis: FloatArray
    accepted: NDArray[np.bool_]
    r_update: FloatArray
    r_gate: FloatArray

    @property
    def s_gate_diag(self) -> FloatArray:
        """The diagonal of the gate's ``H P H' + R_gate``, (k, m)."""
        return self.s_diag - self.r_update + self.r_gate


@dataclass(frozen=True)
class SmootherNodes:
    """What :func:`replay.smoother.smooth` needs, per filter epoch (``store_smoother=True``).

    ``x_plus`` (n, 22) is the update's correction, ``p_plus`` (n, 253) the covariance after
    the update as a packed upper triangle (``replay.kalman.unpack_upper``), ``qd`` (n, 25) the
    process noise of the step into the epoch (``replay.error_model.noise_pack_into``), ``phi``
    (n, 9 x 22 + 22) its transition: the first ``N_NAV`` rows, then the diagonal (its later
    rows are diagonal: the sensor states only decay; ``structured`` (n,) says so per epoch),
    ``reset`` (n,) whether a GLITCH_RAD-style reset happened at the epoch (not a Kalman
    update: the backward pass restarts there); ``t``, ``geo`` (lat rad, lon rad, height m),
    ``velocity_n``, ``quat_nb`` and ``sensor_errors`` (n, 13) the filter's state after the
    epoch, one row per epoch. ``shock_epoch`` (k,), ``shock_age`` (k,) and ``shock_var`` (k,
    2) are the shocks added to P (``Shocks``): the epoch each was added at (-1: none), its age
    then (s), its velocity and tilt variance.

    The covariance before each update is not kept (a third less memory):
    ``replay.smoother`` rebuilds it as the filter made it, from the previous epoch's P+, Phi,
    Qd and the shocks.
    """

    x_plus: FloatArray
    p_plus: FloatArray
    qd: FloatArray
    phi: FloatArray
    reset: NDArray[np.bool_]
    structured: NDArray[np.bool_]
    t: FloatArray
    geo: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    sensor_errors: FloatArray
    height_datum: str
    shock_epoch: NDArray[np.int64]
    shock_age: FloatArray
    shock_var: FloatArray

    @property
    def nbytes(self) -> int:
        """The bytes of what the backward pass reads."""
        arrays = (self.x_plus, self.p_plus, self.qd, self.phi, self.shock_epoch, self.shock_age)
        return sum(a.nbytes for a in arrays) + self.shock_var.nbytes

    def matrices(self) -> tuple[FloatArray, FloatArray]:
        """P+ and Phi as full matrices, (n, n_x, n_x) each (for checks); P- is
        ``replay.smoother.predicted_covariances``."""
        n, n_x = self.x_plus.shape
        phi = np.zeros((n, n_x, n_x))
        phi[:, :N_NAV, :] = self.phi[:, : N_NAV * n_x].reshape(n, N_NAV, n_x)
        i = np.arange(N_NAV, n_x)
        phi[:, i, i] = self.phi[:, N_NAV * n_x + i]
        return kalman.unpack_upper(self.p_plus, n_x), phi


@dataclass(frozen=True)
class Diagnostics:
    """Per filter epoch and per measurement: what the filter did (columnar arrays).

    Attributes
    ----------
    t : (n,) float64
        Epoch times, s.
    sigma : (n, 22) or (n, 25) float64
        sqrt(diag P) after each epoch, in the states' units (error_model's slices; 25 with a
        magnetometer).
    sensor_errors : (n, 13) float64
        The IMU and baro compensation after each epoch: accel bias, accel drift (m/s^2), gyro
        bias, gyro drift (rad/s), baro error (m); body FRD.
    innovations : dict
        ``"baro"``, ``"gnss_position"``, ``"gnss_velocity"`` -> :class:`Innovations`.
    rejected : dict
        Gated-out measurements per kind.
    resets : int
        GLITCH_RAD-style resets to the receiver.
    solution_rows : (n,) bool
        The epochs that are rows of the solution (all but the earlier of two epochs with no IMU
        sample between them): ``sigma[solution_rows]`` lines up with ``solution.nav``.
    smoother : SmootherNodes or None
        With ``store_smoother=True``.
    mag_hard_iron : (n, 3) float64 or None
        With a magnetometer: the estimated hard iron after each epoch, body FRD, T (its sigma
        is ``sigma[:, MAG]``).
    reset_t : (r,) float64
        The epochs with a GLITCH-style reset, s.
    """

    t: FloatArray
    sigma: FloatArray
    sensor_errors: FloatArray
    innovations: dict[str, Innovations]
    rejected: dict[str, int]
    resets: int
    solution_rows: NDArray[np.bool_]
    smoother: SmootherNodes | None = None
    mag_hard_iron: FloatArray | None = None
    reset_t: FloatArray = field(default_factory=lambda: np.zeros(0))

    def arrays(
        self, kind: str
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """(t, innovation, S diagonal, NIS, accepted) of one measurement kind."""
        inn = self.innovations.get(kind)
        if inn is None:
            empty = np.zeros(0)
            return empty, empty, empty, empty, np.zeros(0, bool)
        return inn.t, inn.innovation, inn.s_diag, inn.nis, inn.accepted


@dataclass(frozen=True)
class FullRate:
    """The corrected INS at every IMU sample after the start (``full_rate=True``).

    Attributes
    ----------
    nav : NavStream
        The INS as the filter runs it: between epochs the mechanization from the last epoch's
        corrected state; at the sample of an epoch, that epoch's corrected state (the epoch's
        row of the solution).
    epoch : (n,) int64
        Per sample, the last epoch at or before it (a row of ``Diagnostics.t``), -1 before the
        first: its sigmas and sensor estimates are the ones in force there.
    sigma_start : (22,) float64
        sqrt(diag P) at the start, in force before the first epoch.
    """

    nav: NavStream
    epoch: NDArray[np.int64]
    sigma_start: FloatArray

    def held(self, per_epoch: FloatArray, start: FloatArray) -> FloatArray:
        """A per-epoch array (k, ...) held from each epoch to the next, at every sample; rows
        before the first epoch are ``start``."""
        return np.where(
            (self.epoch >= 0).reshape((-1,) + (1,) * (per_epoch.ndim - 1)),
            per_epoch[np.maximum(self.epoch, 0)],
            start,
        )


@dataclass(frozen=True)
class LooseResult:
    """The solution at the filter's epochs, the filter's diagnostics, and with
    ``full_rate`` the corrected INS at every IMU sample."""

    solution: Solution
    diagnostics: Diagnostics
    full_rate: FullRate | None = None


def _inflation(dt: float, tau: float, mode: str) -> float:
    if mode == "white":
        return 1.0
    if mode != "inflate":
        raise ValueError("coloured_noise must be 'inflate' or 'white'")
    rho = math.exp(-dt / tau)
    return (1.0 + rho) / (1.0 - rho)


def _initial_covariance(sensors: SensorSpec, init: InitialUncertainty) -> FloatArray:
    p = np.zeros(N_STATES)
    p[POS0 : POS0 + 2] = init.position_ne_m**2
    p[POS0 + 2] = init.height_m**2
    p[VEL] = init.velocity_mps**2
    if init.velocity_down_mps is not None:
        p[VEL0 + 2] = init.velocity_down_mps**2
    p[ATT0 : ATT0 + 2] = init.tilt_rad**2
    p[ATT0 + 2] = init.heading_rad**2
    imu = sensors.imu
    p[ACC_BIAS] = imu.accel.bias_sigma**2
    p[ACC_DRIFT] = imu.accel.drift.sigma**2
    p[GYRO_BIAS] = imu.gyro.bias_sigma**2
    p[GYRO_DRIFT] = imu.gyro.drift.sigma**2
    p[BARO] = sensors.baro.dynamic_error.sigma**2
    return np.diag(np.maximum(p, 1e-30))


def _baro_heights(log: FlightLog, offset_m: float) -> tuple[FloatArray, FloatArray]:
    h, _ = heights.baro_altitudes(log.baro)
    return log.baro.t, h + offset_m


def run_loose(
    log: FlightLog,
    start: NavState,
    sensors: SensorSpec,
    init: InitialUncertainty,
    options: LooseOptions | None = None,
    baro_offset_m: float = 0.0,
    gnss_height_offset_m: float = 0.0,
    store_smoother: bool = False,
    full_rate: bool = False,
    mag: MagInput | None = None,
    shocks: Shocks | None = None,
) -> LooseResult:
    """Run the loosely coupled filter on a log from ``start``.

    Parameters
    ----------
    sensors : SensorSpec
        The spec the filter believes (Q and R). It need not be the one that made the data:
        passing another one is a mis-tuning study.
    init : InitialUncertainty
        1-sigma of the initial errors (it should match how ``start`` was obtained).
    baro_offset_m, gnss_height_offset_m : float
        Added to baro altitudes and GNSS heights to put them on the INS's height datum (e.g. the
        geoid undulation for ISA altitudes and MSL GNSS heights).
    store_smoother : bool
        Keep what :func:`replay.smoother.smooth` needs at every filter epoch (three 22x22
        matrices, 11.6 kB an epoch: 0.42 GB per hour at 10 Hz epochs).
    mag : MagInput, optional
        The magnetometer (``replay.magnetic.mag_input``): with it the filter has three more
        states, the body field's hard iron, and a 3-axis field update at each epoch.
    full_rate : bool
        Also keep the corrected INS at every IMU sample (``LooseResult.full_rate``; 80 bytes a
        sample: 0.12 GB per hour at 400 Hz).
    shocks : Shocks, optional
        Shocks the IMU did not resolve: the covariance grows by each at the epoch after it.

    Raises
    ------
    ReplayError
        The covariance stopped being finite and positive (the time and the state are named).
    """
    options = options or LooseOptions()
    if log.imu is None or log.gnss is None:
        raise ValueError("the loose filter needs an IMU and GNSS")
    use_baro = options.height_source == "baro"
    if options.height_source not in ("baro", "gnss"):
        raise ValueError("height_source must be 'baro' or 'gnss'")
    if use_baro and log.baro is None:
        raise ValueError("height_source 'baro' needs a barometer")
    gnss = log.gnss
    fix = usable_epochs(gnss)
    n_pos = 3 if not use_baro else 2
    prm = FilterParameters.from_spec(sensors, options, fix_interval_s(gnss, fix, sensors), n_pos)
    # events: baro samples (baro mode) and GNSS epochs after the start; the filter epochs
    # among them: every usable GNSS epoch and at least one per update interval
    t_b, h_b = _baro_heights(log, baro_offset_m) if use_baro else (np.zeros(0), np.zeros(0))
    events = np.union1d(t_b[t_b > start.t], gnss.t[(gnss.t > start.t)])
    events = events[events <= log.imu.t[-1]]
    ev_baro, ev_gnss = _event_lookups(events, t_b, h_b, gnss.t)
    node = node_flags(events, ev_gnss, fix, float(start.t), float(options.update_interval_s))
    imu = log.imu
    p0 = _initial_covariance(sensors, init)
    if mag is not None:  # the hard-iron states after the 22
        p0 = np.pad(p0, ((0, 3), (0, 3)))
        p0[MAG, MAG] = np.eye(3) * mag.hard_iron_sigma**2
        m_t, m_field, m_earth = mag.t, mag.field_b, mag.earth_n
    else:
        m_t, m_field, m_earth = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    r_tab, r_gate_tab, gate_tab = prm.tables()
    if mag is not None:
        r_tab[MAG_FIELD] = r_gate_tab[MAG_FIELD] = mag.r
    noise = prm.gnss_noise(gnss, options.gnss_accuracy)
    g_val = np.column_stack(
        [gnss.lat, gnss.lon, gnss.height_m + gnss_height_offset_m, gnss.velocity_n]
    )
    if shocks is not None:
        after = shocks.t > start.t
        shock_t = np.ascontiguousarray(shocks.t[after])
        shock_var = np.column_stack([shocks.var_velocity[after], shocks.var_tilt[after]])
    else:
        shock_t, shock_var = np.zeros(0), np.zeros((0, 2))
    raw = _Raw(
        *run(
            imu.t,
            np.ascontiguousarray(imu.gyro_b),
            np.ascontiguousarray(imu.accel_b),
            imu.sample_kind == "point",
            events,
            node,
            ev_baro,
            ev_gnss,
            g_val,
            noise.r_update,
            noise.r_gate,
            fix,
            m_t,
            m_field,
            m_earth,
            r_tab,
            r_gate_tab,
            gate_tab,
            prm.process(),
            n_pos,
            use_baro,
            float(start.t),
            float(start.lat),
            float(start.lon),
            float(start.height_m),
            np.asarray(start.velocity_n, float).copy(),
            np.asarray(start.quat_nb, float).copy(),
            np.ascontiguousarray(p0),
            np.asarray(options.lever_arm_b, float),
            store_smoother,
            full_rate,
            shock_t,
            shock_var,
        )
    )
    if raw.status[0] != OK:
        what = "not finite" if raw.status[0] == kalman.COV_NOT_FINITE else "not positive"
        raise ReplayError(
            f"the loose filter lost its covariance at t = {raw.status[1]:.3f} s: the variance "
            f"of {NAMES[int(raw.status[2])]} is {what}"
        )
    result = _assemble(
        raw, events[node], n_pos, gnss, gnss_height_offset_m, options, prm, noise, fix, shock_var
    )
    if mag is not None:
        result.solution.notes["magnetometer"] = mag.note
    if not full_rate:
        return result
    first = first_after(imu, start.t)
    full = FullRate(
        NavStream(
            t=imu.t[first : first + raw.full_epoch.size],
            lat=raw.full_geo[:, 0],
            lon=raw.full_geo[:, 1],
            height_m=raw.full_geo[:, 2],
            velocity_n=raw.full_velocity_n,
            quat_nb=raw.full_quat_nb,
            height_datum=result.solution.nav.height_datum,
        ),
        raw.full_epoch,
        np.sqrt(np.diag(p0)),
    )
    return dataclasses.replace(result, full_rate=full)


def fix_interval_s(gnss: GnssStream, usable: NDArray[np.bool_], spec: SensorSpec) -> float:
    """The log's GNSS interval (median between usable fixes), s: the correlation between
    successive fixes depends on it, not on the spec's rate (the spec's when too few fixes)."""
    t_fix = gnss.t[usable]
    return float(np.median(np.diff(t_fix))) if t_fix.size > 2 else 1.0 / spec.gnss.rate_hz


#: the smallest measurement variances the filter uses, m^2 and (m/s)^2: a spec with zero noise
#: (``ideal``) makes data without noise, but a filter with R = 0 divides by nothing
R_FLOOR_M2 = 1e-6
R_FLOOR_MPS2 = 1e-6


@dataclass(frozen=True)
class FilterParameters:
    """The filter's noise variances (m^2, (m/s)^2), gates (chi-square quantiles) and model
    constants (s, SI noise densities), from the spec and the options once.

    ``r_*`` are the update's variances (the Gauss-Markov part inflated for coloured noise),
    ``r_*_gate`` the gate's (the sensor's per-sample noise). ``floored`` names the variances
    raised to ``R_FLOOR_*`` (a spec with zero noise).
    """

    r_pos: float
    r_pos_gate: float
    r_vel: float
    r_vel_gate: float
    r_baro: float
    gate_pos: float
    gate_vel: float
    gate_baro: float
    glitch_s: float
    tau_a: float
    tau_g: float
    tau_b: float
    n_a: float
    n_g: float
    s_a: float
    s_g: float
    s_b: float
    f_refresh: float
    inflation_pos: float
    inflation_vel: float
    gate_probability: float
    gnss_spec: GnssSpec
    floored: tuple[str, ...] = ()

    @classmethod
    def from_spec(
        cls, spec: SensorSpec, options: LooseOptions, fix_interval: float, n_pos: int
    ) -> FilterParameters:
        """The parameters for ``spec`` and ``options`` on a log whose fixes come every
        ``fix_interval`` s, with ``n_pos`` GNSS position rows."""
        gs = spec.gnss
        infl_p = _inflation(fix_interval, gs.position_gm.tau_s, options.coloured_noise)
        infl_v = _inflation(fix_interval, gs.velocity_gm.tau_s, options.coloured_noise)
        raw = {
            "r_pos": gs.position_sv_sigma_m**2 + gs.position_gm.sigma**2 * infl_p,
            "r_pos_gate": gs.position_sigma_m**2,
            "r_vel": gs.velocity_sys_sigma_mps**2 + gs.velocity_gm.sigma**2 * infl_v,
            "r_vel_gate": gs.velocity_sigma_mps**2,
            "r_baro": spec.baro.noise_sigma_m**2,
        }
        floors = {"r_vel": R_FLOOR_MPS2, "r_vel_gate": R_FLOOR_MPS2}
        r = {k: max(v, floors.get(k, R_FLOOR_M2)) for k, v in raw.items()}
        return cls(
            **r,
            gate_pos=float(chi_square.quantile(options.gate_probability, n_pos)),
            gate_vel=float(chi_square.quantile(options.gate_probability, 3)),
            gate_baro=float(chi_square.quantile(options.gate_probability, 1)),
            glitch_s=options.glitch_reset_s,
            tau_a=spec.imu.accel.drift.tau_s,
            tau_g=spec.imu.gyro.drift.tau_s,
            tau_b=spec.baro.dynamic_error.tau_s,
            n_a=spec.imu.accel.noise_density,
            n_g=spec.imu.gyro.noise_density,
            s_a=spec.imu.accel.drift.sigma,
            s_g=spec.imu.gyro.drift.sigma,
            s_b=spec.baro.dynamic_error.sigma,
            f_refresh=F_REFRESH_S,
            inflation_pos=infl_p,
            inflation_vel=infl_v,
            gate_probability=options.gate_probability,
            gnss_spec=gs,
            floored=tuple(k for k, v in raw.items() if v < r[k]),
        )

    def tables(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per measurement kind (``replay.measurements``): the update's R, the gate's R and the
        gate, as ``replay.loose_kernel.run`` takes them."""
        r, rg = np.zeros(N_KINDS), np.zeros(N_KINDS)
        r[BARO_HEIGHT] = rg[BARO_HEIGHT] = self.r_baro  # the baro's R is its own noise
        r[GNSS_POSITION], rg[GNSS_POSITION] = self.r_pos, self.r_pos_gate
        r[GNSS_VELOCITY], rg[GNSS_VELOCITY] = self.r_vel, self.r_vel_gate
        # the gate per kind and number of rows (a receiver without a vertical velocity gives 2)
        rows = np.arange(kalman.MAX_ROWS + 1)
        quantile = np.full(rows.size, np.inf)
        quantile[1:] = chi_square.quantile(self.gate_probability, rows[1:])
        gate = np.broadcast_to(quantile, (N_KINDS, rows.size)).copy()
        return r, rg, gate

    def gnss_noise(self, gnss: GnssStream, mode: str) -> GnssNoise:
        """Per fix and axis the update's and the gate's R (``replay.gnss_noise``, this
        filter's inflation), floored as the spec's are."""
        noise = gnss_noise(gnss, self.gnss_spec, mode, self.inflation_pos, self.inflation_vel)
        floor = np.array([R_FLOOR_M2] * 3 + [R_FLOOR_MPS2] * 3)
        return dataclasses.replace(
            noise,
            r_update=np.ascontiguousarray(np.fmax(noise.r_update, floor)),
            r_gate=np.ascontiguousarray(np.fmax(noise.r_gate, floor)),
        )

    def process(self) -> FloatArray:
        """``replay.loose_kernel.PROCESS_FIELDS`` as one array."""
        return np.array([getattr(self, name) for name in PROCESS_FIELDS], float)


class _Raw(NamedTuple):
    """What ``replay.loose_kernel.run`` returns, in its order: per epoch the state after it
    (time, lat/lon/height, velocity, quaternion, sigmas, compensation), the GNSS innovations
    (position 3, velocity 3), their S, NIS and gate decisions, the GLITCH resets, per baro
    sample (time, innovation, S, NIS, accepted), the smoother's nodes (x+, P+, Qd, Phi, the
    resets and whether Phi was structured: empty unless stored),
    the status, per IMU sample the corrected INS and the epoch it follows (empty unless
    ``full_rate``), then the update's and the gate's R per GNSS / mag row and per baro sample,
    the epochs with a reset, and per shock the epoch it was added at and its age then."""

    t: FloatArray
    geo: FloatArray
    velocity_n: FloatArray
    quat_nb: FloatArray
    sigma: FloatArray
    sensor_errors: FloatArray
    innovation: FloatArray
    s_diag: FloatArray
    nis: FloatArray
    accepted: NDArray[np.bool_]
    resets: int
    baro_t: FloatArray
    baro_innovation: FloatArray
    baro_s: FloatArray
    baro_nis: FloatArray
    baro_accepted: NDArray[np.bool_]
    x_plus: FloatArray
    p_plus: FloatArray
    qd: FloatArray
    phi: FloatArray
    reset: NDArray[np.bool_]
    structured: NDArray[np.bool_]
    status: FloatArray
    full_geo: FloatArray
    full_velocity_n: FloatArray
    full_quat_nb: FloatArray
    full_epoch: NDArray[np.int64]
    r_update: FloatArray
    r_gate: FloatArray
    baro_r_update: FloatArray
    baro_r_gate: FloatArray
    reset_at: NDArray[np.bool_]
    shock_epoch: NDArray[np.int64]
    shock_age: FloatArray


def _event_lookups(
    events: FloatArray, t_b: FloatArray, h_b: FloatArray, t_gnss: FloatArray
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Per epoch: the baro height measured then (NaN if none) and the GNSS epoch index (-1)."""
    ev_baro = np.full(events.size, np.nan)
    if t_b.size:
        k = np.clip(np.searchsorted(t_b, events), 0, t_b.size - 1)
        hit = t_b[k] == events
        ev_baro[hit] = h_b[k[hit]]
    k = np.clip(np.searchsorted(t_gnss, events), 0, t_gnss.size - 1)
    return ev_baro, np.where(t_gnss[k] == events, k, -1).astype(np.int64)


def _assemble(
    raw: _Raw,
    t_epochs: FloatArray,
    n_pos: int,
    gnss: GnssStream,
    gnss_height_offset_m: float,
    options: LooseOptions,
    prm: FilterParameters,
    noise: GnssNoise,
    usable: NDArray[np.bool_],
    shock_var: FloatArray,
) -> LooseResult:
    """The Solution and Diagnostics of one run from the loop's per-epoch arrays
    (``shock_var`` (k, 2): the shocks' variances, as the loop took them)."""
    innovations, rejected = {}, {}
    if raw.baro_t.size:
        innovations["baro"] = Innovations(
            raw.baro_t,
            raw.baro_innovation[:, None],
            raw.baro_s[:, None],
            raw.baro_nis,
            raw.baro_accepted,
            raw.baro_r_update[:, None],
            raw.baro_r_gate[:, None],
        )
        if n_rej := int((~raw.baro_accepted).sum()):
            rejected["baro"] = n_rej
    kinds = (
        ("gnss_position", 0, slice(0, n_pos)),
        ("gnss_velocity", 1, slice(3, 6)),
        ("mag", 2, slice(6, 9)),
    )
    for kind, col, cols in kinds:
        rows = np.nonzero(np.isfinite(raw.nis[:, col]))[0]
        if rows.size:
            ok = raw.accepted[rows, col]
            innovations[kind] = Innovations(
                t_epochs[rows],
                raw.innovation[rows, cols],
                raw.s_diag[rows, cols],
                raw.nis[rows, col],
                ok,
                raw.r_update[rows, cols],
                raw.r_gate[rows, cols],
            )
            if n_rej := int((~ok).sum()):
                rejected[kind] = n_rej
    datum = gnss.height_datum if gnss_height_offset_m == 0.0 else "ellipsoid"
    nodes = None
    if raw.x_plus.shape[0]:
        nodes = SmootherNodes(
            raw.x_plus,
            raw.p_plus,
            raw.qd,
            raw.phi,
            raw.reset,
            raw.structured,
            raw.t,
            raw.geo,
            raw.velocity_n,
            raw.quat_nb,
            raw.sensor_errors[:, : N_STATES - N_NAV],
            datum,
            raw.shock_epoch,
            raw.shock_age,
            shock_var,
        )
    keep = distinct_times(raw.t)
    sensors = raw.sensor_errors[:, : N_STATES - N_NAV]
    hard_iron = raw.sensor_errors[:, N_STATES - N_NAV :] if raw.sigma.shape[1] > N_STATES else None
    diag = Diagnostics(
        t_epochs,
        raw.sigma,
        sensors,
        innovations,
        rejected,
        int(raw.resets),
        keep,
        nodes,
        hard_iron,
        t_epochs[raw.reset_at],
    )
    nav = NavStream(
        t=raw.t[keep],
        lat=raw.geo[keep, 0],
        lon=raw.geo[keep, 1],
        height_m=raw.geo[keep, 2],
        velocity_n=raw.velocity_n[keep],
        quat_nb=raw.quat_nb[keep],
        height_datum=datum,
    )
    solution = Solution(
        scheme=options.label(),
        nav=nav,
        sigma_position_n=raw.sigma[keep][:, POS],
        sigma_velocity_n=raw.sigma[keep][:, VEL],
        notes={
            "options": repr(options),
            "coloured noise": options.coloured_noise,
            "R inflation (pos, vel)": f"{prm.inflation_pos:.1f}, {prm.inflation_vel:.1f}",
            "GNSS accuracy": _accuracy_note(noise, usable, options.gnss_accuracy),
            **(
                {"R floored": ", ".join(prm.floored) + " (the spec has no noise there)"}
                if prm.floored
                else {}
            ),
        },
    )
    return LooseResult(solution=solution, diagnostics=diag)


def _accuracy_note(noise: GnssNoise, usable: NDArray[np.bool_], mode: str) -> str:
    """How the GNSS sigmas were chosen, and how often the receiver's set them."""
    text = f"{mode}: {RULES[mode]}"
    n = int(usable.sum())
    if n and mode != "spec":
        share = noise.from_log[usable].any(axis=1).mean()
        text += f"; the receiver's set it at {100 * share:.0f} % of {n} fixes"
    return text


def distinct_times(t: FloatArray) -> NDArray[np.bool_]:
    """Rows to keep so that times increase strictly (the last of equal times), (n,) bool."""
    return np.concatenate([np.diff(t) > 0, [True]]) if t.size else np.zeros(0, bool)
