"""``--export``: the schemes' solution time series as one table (Parquet or CSV).

Parquet is written from the arrays as an Arrow table (pyarrow), with no DataFrame in between;
``solution_frame`` gives the same table as a pandas DataFrame, as a user reads it back.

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
from typing import TYPE_CHECKING

import numpy as np

from replay.error_model import N_SENSORS
from replay.formats.atomic import atomic_path
from replay.pipeline import ReplayResult, SchemeResult
from replay.rotation import euler_from_quat

if TYPE_CHECKING:
    import pandas as pd

FORMATS = {".parquet": "parquet", ".csv": "csv"}
_SENSORS = [
    *(f"accel_bias_{a}_mps2" for a in "xyz"),
    *(f"accel_drift_{a}_mps2" for a in "xyz"),
    *(f"gyro_bias_{a}_radps" for a in "xyz"),
    *(f"gyro_drift_{a}_radps" for a in "xyz"),
    "baro_error_m",
]


def scheme_columns(s: SchemeResult) -> dict[str, np.ndarray]:
    """One scheme's solution as named (n,) columns (the module docstring's but ``scheme``)."""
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
    return cols


def scheme_frame(s: SchemeResult) -> pd.DataFrame:
    """One scheme's solution as a DataFrame (:func:`scheme_columns`)."""
    import pandas as pd

    return pd.DataFrame(scheme_columns(s))


def solution_columns(result: ReplayResult) -> tuple[np.ndarray, list[str], dict[str, np.ndarray]]:
    """All schemes of one replay stacked: (scheme codes (n,) int8, scheme names, columns)."""
    parts = [scheme_columns(s) for s in result.schemes.values()]
    names = [s.name for s in result.schemes.values()]
    codes = np.concatenate([np.full(p["time_s"].size, i, np.int8) for i, p in enumerate(parts)])
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    return codes, names, columns


def solution_frame(result: ReplayResult) -> pd.DataFrame:
    """All schemes of one replay, stacked, with a categorical ``scheme`` column first."""
    import pandas as pd

    codes, names, columns = solution_columns(result)
    frame = pd.DataFrame(columns)
    frame.insert(0, "scheme", pd.Categorical.from_codes(codes, categories=names))
    return frame


def _arrow_table(result: ReplayResult):  # -> pyarrow.Table
    import pyarrow as pa

    codes, names, columns = solution_columns(result)
    scheme = pa.DictionaryArray.from_arrays(pa.array(codes), pa.array(names, pa.string()))
    return pa.table({"scheme": scheme, **{k: pa.array(v) for k, v in columns.items()}})


def export_format(path: str | os.PathLike[str]) -> str:
    """``"parquet"`` or ``"csv"`` from the file name; ValueError otherwise."""
    fmt = FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise ValueError(f"{path}: --export writes .parquet or .csv")
    return fmt


def write_export(result: ReplayResult, path: str | os.PathLike[str]) -> None:
    """Write the solution table to ``path`` (atomically: a failed write leaves no file)."""
    fmt = export_format(path)
    if fmt == "parquet":
        import pyarrow.parquet as pq

        table = _arrow_table(result)
        with atomic_path(path) as tmp:
            # dictionary encoding for the scheme names only: tried on 50 float columns it
            # found nothing and took three quarters of the write (0.17 s an hour, was 0.64)
            pq.write_table(table, tmp, use_dictionary=["scheme"])
        return
    frame = solution_frame(result)
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.10g")
