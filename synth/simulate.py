"""One simulated flight: scenario + sensor spec + seed + outages -> a :class:`FlightLog` with truth.

All sensors share the vehicle clock, starting at 0 s. The IMU grid is ``k / imu_rate``; sample k
averages the interval ``((k-1)/rate, k/rate]`` and is stamped at its end. Baro and GNSS sample at
``j / rate`` from 0 s, point samples of the truth (the GNSS position and velocity are valid at the
stamp: no latency). Truth is written at ``truth_rate_hz`` on the IMU grid from 0 s (the first
truth record is the initial state, before any IMU sample).

With a magnetometer in the spec, it samples at ``j / rate`` from 0 s too: the WMM2025 field
(:mod:`replay.geomag`) at the true position on the flight date (``SimulationConfig.flight_date``,
fixed so that a seed gives the same log on any day), seen in the true attitude, plus the spec's
hard iron and noise. ``SimulationConfig.compass_dec_deg`` makes the field's declination at the
start that value instead of the model's (the horizontal field turned about the down axis by the
difference, everywhere in the flight), and it is what the log states as its COMPASS_DEC.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from replay import __version__, earth, geomag
from replay.flightlog import FlightLog, MagStream, NavStream, SensorErrorStream
from replay.rotation import mat_from_euler
from replay.specs import SensorSpec
from synth.scenario import Kinematics, Scenario, resolve
from synth.sensors import (
    baro_measurements,
    gnss_measurements,
    imu_measurements,
    mag_measurements,
    random_streams,
)
from synth.trajectory import Truth, motion, truth_on_grid

FloatArray = NDArray[np.float64]

#: experiment number -> GNSS outage windows [start, end) in s (docs/paper.md, experiments 1 and 2)
EXPERIMENTS: dict[int, tuple[tuple[float, float], ...]] = {
    1: (),
    2: ((22.0, 55.0), (64.0, 95.0), (100.0, 120.0), (135.0, 145.0)),
}

#: the date every synthetic flight is flown on unless told otherwise (inside WMM2025's validity)
FLIGHT_DATE = dt.date(2026, 12, 15)


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that defines a run besides the scenario and the spec."""

    seed: int = 0
    outages: tuple[tuple[float, float], ...] = ()
    duration_s: float | None = None
    truth_rate_hz: float = 50.0
    experiment: int | None = None
    #: the date the flight is flown on: the magnetic field is the model's for it
    flight_date: dt.date = FLIGHT_DATE
    #: the declination the magnetometer's field has at the start, and the log states, deg
    #: (positive east); None: the model's
    compass_dec_deg: float | None = None


def _grid(duration: float, rate_hz: float) -> FloatArray:
    """``j / rate`` for j = 0 .. floor(duration * rate) (robust to rounding)."""
    n = math.floor(duration * rate_hz + 1e-6)
    return np.arange(n + 1) / rate_hz


def _hermite_latlon(truth: Truth, kin: Kinematics, t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Latitude and longitude at arbitrary times by cubic Hermite interpolation on the IMU grid.

    The derivatives come from the exact velocity, so the error is O(dt^4): far below 1e-9 m at
    400 Hz. Times on the grid return the grid values exactly.
    """
    grid = truth.t
    rates = earth.geodetic_rates(truth.lat, truth.height_ell_m, truth.velocity_n)
    k = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, grid.size - 2)
    h = grid[k + 1] - grid[k]
    s = (t - grid[k]) / h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    out = []
    for values, col in ((truth.lat, 0), (truth.lon, 1)):
        d = rates[:, col]
        out.append(h00 * values[k] + h10 * h * d[k] + h01 * values[k + 1] + h11 * h * d[k + 1])
    return out[0], out[1]


def _hold(t_src: FloatArray, values: FloatArray, t: FloatArray) -> FloatArray:
    """Zero-order hold: the latest ``values`` sample at or before each ``t`` (first one before)."""
    i = np.clip(np.searchsorted(t_src, t + 1e-9, side="right") - 1, 0, t_src.size - 1)
    return values[i]


def simulate(
    scenario: Scenario,
    spec: SensorSpec,
    config: SimulationConfig,
    progress: Callable[[float], None] | None = None,
    truth: Truth | None = None,
) -> FlightLog:
    """Simulate the sensors of one flight.

    Parameters
    ----------
    scenario : Scenario
    spec : SensorSpec
        Sensors that make the data (rates and error models).
    config : SimulationConfig
        Seed, outage windows (s), duration override, truth rate.
    progress : callable, optional
        Called with the fraction of the truth computed (the long part of a long flight).
    truth : Truth, optional
        The scenario's truth on this flight's IMU grid (``scenario_truth``), where the caller
        has it: it depends on neither the seed nor the outages, so a campaign computes it once.

    Returns
    -------
    FlightLog
        ``imu``, ``baro``, ``gnss`` (ellipsoidal heights), ``truth`` (ellipsoidal heights, at
        ``truth_rate_hz``), ``sensor_errors`` (at the truth rate, on IMU sample times) and
        ``metadata``.
    """
    kin = resolve(scenario, config.duration_s)
    rng = random_streams(config.seed)
    grid = _grid(kin.duration_s, spec.imu.rate_hz)
    if truth is None:
        truth = truth_on_grid(kin, grid, progress)
    elif not np.array_equal(truth.t, grid):
        raise ValueError("the truth given is not on this flight's IMU grid")
    imu, imu_err = imu_measurements(rng, grid[1:], truth.gyro_b, truth.accel_b, spec.imu)

    t_baro = _grid(kin.duration_s, spec.baro.rate_hz)
    baro, baro_dynamic = baro_measurements(rng, t_baro, motion(kin, t_baro).height_msl, spec.baro)

    t_gnss = _grid(kin.duration_s, spec.gnss.rate_hz)
    lat_g, lon_g = _hermite_latlon(truth, kin, t_gnss)
    mo_g = motion(kin, t_gnss)
    h_ell_g = mo_g.height_msl + kin.start.geoid_undulation_m
    gnss, _, _ = gnss_measurements(
        rng, t_gnss, lat_g, lon_g, h_ell_g, mo_g.velocity_n, spec.gnss, config.outages
    )

    mag, mag_meta = (None, {}) if spec.mag is None else _magnetometer(rng, kin, truth, spec, config)

    step = max(1, round(spec.imu.rate_hz / config.truth_rate_hz))
    idx = np.arange(0, grid.size, step)
    nav_truth = NavStream(
        t=grid[idx],
        lat=truth.lat[idx],
        lon=truth.lon[idx],
        height_m=truth.height_ell_m[idx],
        velocity_n=truth.velocity_n[idx],
        quat_nb=truth.quat_nb[idx],
        height_datum="ellipsoid",
    )
    sample_idx = np.arange(step - 1, imu.t.size, step)  # IMU samples at truth-rate times > 0
    t_err = imu.t[sample_idx]
    errors = SensorErrorStream(
        t=t_err,
        accel_bias_b=np.broadcast_to(imu_err.accel_bias_b, (t_err.size, 3)).copy(),
        accel_drift_b=imu_err.accel_drift_b[sample_idx],
        gyro_bias_b=np.broadcast_to(imu_err.gyro_bias_b, (t_err.size, 3)).copy(),
        gyro_drift_b=imu_err.gyro_drift_b[sample_idx],
        baro_dynamic_error_m=_hold(t_baro, baro_dynamic, t_err),
    )
    metadata = {
        "generator": f"insreplay.synth {__version__}",
        "scenario": scenario.name,
        "seed": str(config.seed),
        "experiment": "" if config.experiment is None else str(config.experiment),
        "spec": spec.name,
        "duration_s": f"{kin.duration_s:.6f}",
        "outages_s": format_outages(config.outages),
        "imu_sample_kind": "interval_average",
        "imu_time_stamp": "end of the averaging interval",
        "geoid_undulation_m": f"{kin.start.geoid_undulation_m:.3f}",
        "gnss_latency_s": "0",
        "start_lat_deg": f"{kin.start.lat_deg:.9f}",
        "start_lon_deg": f"{kin.start.lon_deg:.9f}",
        "start_height_msl_m": f"{kin.start.height_msl_m:.3f}",
        "flight_date": config.flight_date.isoformat(),
        **mag_meta,
    }
    return FlightLog(
        imu=imu,
        baro=baro,
        gnss=gnss,
        mag=mag,
        truth=nav_truth,
        sensor_errors=errors,
        metadata=metadata,
    )


def scenario_truth(
    scenario: Scenario, imu_rate_hz: float, duration_s: float | None = None
) -> Truth:
    """The truth and ideal IMU outputs of a scenario on its IMU grid, for :func:`simulate`'s
    ``truth``: the same for every seed and outage."""
    kin = resolve(scenario, duration_s)
    return truth_on_grid(kin, _grid(kin.duration_s, imu_rate_hz))


def _magnetometer(
    rng: dict[str, np.random.Generator],
    kin: Kinematics,
    truth: Truth,
    spec: SensorSpec,
    config: SimulationConfig,
) -> tuple[MagStream, dict[str, str]]:
    """The magnetometer stream and its metadata (model, declinations, the drawn hard iron)."""
    assert spec.mag is not None
    t = _grid(kin.duration_s, spec.mag.rate_hz)
    lat, lon = _hermite_latlon(truth, kin, t)
    mo = motion(kin, t)
    height_ell = mo.height_msl + kin.start.geoid_undulation_m
    year = geomag.decimal_year(config.flight_date)
    field_n = geomag.field_n(lat, lon, height_ell, year)
    dec_model = math.atan2(field_n[0, 1], field_n[0, 0])  # t[0] = 0 s: the start point
    dec_log = dec_model if config.compass_dec_deg is None else math.radians(config.compass_dec_deg)
    turn = dec_log - dec_model  # about the down axis: the declination grows by turn everywhere
    c, s = math.cos(turn), math.sin(turn)
    field_n = np.column_stack(
        [
            c * field_n[:, 0] - s * field_n[:, 1],
            s * field_n[:, 0] + c * field_n[:, 1],
            field_n[:, 2],
        ]
    )
    mat_nb = mat_from_euler(mo.roll, mo.pitch, mo.yaw)
    stream, hard_iron_b, _ = mag_measurements(rng, t, mat_nb, field_n, spec.mag)
    meta = {
        "magnetic_model": f"{geomag.MODEL} at decimal year {year:.4f}",
        "declination_deg_model": f"{math.degrees(dec_model):.6f}",
        "compass_dec_deg": f"{math.degrees(dec_log):.6f}",
        "mag_hard_iron_b_ut": ",".join(f"{v * 1e6:.6f}" for v in hard_iron_b),
    }
    return stream, meta


def format_outages(outages: Sequence[tuple[float, float]]) -> str:
    """``((22, 55), (64, 95))`` -> ``"22-55,64-95"``."""
    return ",".join(f"{a:g}-{b:g}" for a, b in outages)


def parse_outages(text: str) -> tuple[tuple[float, float], ...]:
    """``"22-55,64-95"`` -> ``((22.0, 55.0), (64.0, 95.0))``; raises ValueError when malformed."""
    windows = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            start_s, end_s = (float(x) for x in part.split("-"))
        except ValueError:
            raise ValueError(f"outage {part!r} is not START-END in seconds") from None
        if not (0.0 <= start_s < end_s and math.isfinite(end_s)):
            raise ValueError(f"outage {part!r} needs 0 <= start < end")
        windows.append((start_s, end_s))
    return tuple(sorted(windows))
