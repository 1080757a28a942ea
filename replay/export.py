"""``--export``: the schemes' solution time series as one table (Parquet or CSV, with pandas).

One row per scheme and solution epoch (long format: a ``scheme`` column), columns named with
their frame and unit: ``time_s``, ``lat_deg``, ``lon_deg``, ``height_m``, ``velocity_n_mps`` /
``_e_`` / ``_d_``, ``roll_deg`` / ``pitch_deg`` / ``yaw_deg``, their 1-sigma
(``sigma_north_m`` ..., ``sigma_attitude_n_deg`` ... about the NED axes), the sensor error
estimates (``accel_bias_x_mps2`` ... body FRD, ``gyro_bias_x_radps`` ..., ``baro_error_m``) with
their sigmas, and the errors against the log's reference (``error_north_m`` ...,
``error_attitude_deg``); NaN where a scheme does not estimate a quantity.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from replay.error_model import N_SENSORS
from replay.formats.atomic import atomic_path
from replay.pipeline import ReplayResult, SchemeResult
from replay.rotation import euler_from_quat

FORMATS = {".parquet": "parquet", ".csv": "csv"}
_SENSORS = [
    *(f"accel_bias_{a}_mps2" for a in "xyz"),
    *(f"accel_drift_{a}_mps2" for a in "xyz"),
    *(f"gyro_bias_{a}_radps" for a in "xyz"),
    *(f"gyro_drift_{a}_radps" for a in "xyz"),
    "baro_error_m",
]


def scheme_frame(s: SchemeResult) -> pd.DataFrame:
    """One scheme's solution as a DataFrame (the module docstring's columns but ``scheme``)."""
    nav = s.solution.nav
    n = nav.t.size
    roll, pitch, yaw = euler_from_quat(nav.quat_nb)
    cols: dict[str, np.ndarray] = {
        "time_s": nav.t,
        "lat_deg": np.degrees(nav.lat),
        "lon_deg": np.degrees(nav.lon),
        "height_m": nav.height_m,
        "velocity_n_mps": nav.velocity_n[:, 0],
        "velocity_e_mps": nav.velocity_n[:, 1],
        "velocity_d_mps": nav.velocity_n[:, 2],
        "roll_deg": np.degrees(roll),
        "pitch_deg": np.degrees(pitch),
        "yaw_deg": np.degrees(yaw),
    }
    for i, axis in enumerate(("north", "east", "down")):
        cols[f"sigma_{axis}_m"] = s.solution.sigma_position_n[:, i]
    for i, axis in enumerate("ned"):
        cols[f"sigma_velocity_{axis}_mps"] = s.solution.sigma_velocity_n[:, i]
    nan3 = np.full((n, 3), np.nan)
    att = np.degrees(s.sigma_attitude_n) if s.sigma_attitude_n is not None else nan3
    for i, axis in enumerate("ned"):
        cols[f"sigma_attitude_{axis}_deg"] = att[:, i]
    est = s.sensor_errors if s.sensor_errors is not None else np.full((n, N_SENSORS), np.nan)
    sig = (
        s.sigma_sensor_errors
        if s.sigma_sensor_errors is not None
        else np.full((n, N_SENSORS), np.nan)
    )
    for i, name in enumerate(_SENSORS):
        cols[name] = est[:, i]
        cols[f"sigma_{name}"] = sig[:, i]
    e = s.errors
    for i, axis in enumerate(("north", "east", "down")):
        cols[f"error_{axis}_m"] = e.position_n[:, i]
    for i, axis in enumerate("ned"):
        cols[f"error_velocity_{axis}_mps"] = e.velocity_n[:, i]
    cols["error_attitude_deg"] = np.degrees(np.linalg.norm(e.misalignment_n, axis=1))
    return pd.DataFrame(cols)


def solution_frame(result: ReplayResult) -> pd.DataFrame:
    """All schemes of one replay, stacked, with a categorical ``scheme`` column first."""
    parts = [scheme_frame(s) for s in result.schemes.values()]
    names = [s.name for s in result.schemes.values()]
    codes = np.concatenate([np.full(len(f), i, np.int8) for i, f in enumerate(parts)])
    frame = pd.concat(parts, ignore_index=True)
    frame.insert(0, "scheme", pd.Categorical.from_codes(codes, categories=names))
    return frame


def export_format(path: str | os.PathLike[str]) -> str:
    """``"parquet"`` or ``"csv"`` from the file name; ValueError otherwise."""
    fmt = FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise ValueError(f"{path}: --export writes .parquet or .csv")
    return fmt


def write_export(result: ReplayResult, path: str | os.PathLike[str]) -> None:
    """Write the solution table to ``path`` (atomically: a failed write leaves no file)."""
    fmt = export_format(path)
    frame = solution_frame(result)
    with atomic_path(path) as tmp:
        if fmt == "parquet":
            frame.to_parquet(tmp, index=False)
        else:
            frame.to_csv(tmp, index=False, float_format="%.10g")
