"""The bundled sample logs are what their manifest says: regenerate each and compare values."""

from __future__ import annotations

import numpy as np
import pytest

from replay.formats.mcap_log import read_mcap
from replay.formats.tlog import read_tlog
from synth.samples import MANIFEST, manifest, regenerate

READERS = {".mcap": read_mcap, ".tlog": read_tlog}
STREAMS = {
    "imu": ("t", "gyro_b", "accel_b"),
    "baro": ("t", "pressure_pa"),
    "gnss": ("t", "lat", "lon", "height_m", "velocity_n", "fix"),
    "truth": ("t", "lat", "lon", "height_m", "velocity_n", "quat_nb"),
    "sensor_errors": (
        "t",
        "accel_bias_b",
        "accel_drift_b",
        "gyro_bias_b",
        "gyro_drift_b",
        "baro_dynamic_error_m",
    ),
}


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    return regenerate(tmp_path_factory.mktemp("samples"))


@pytest.mark.parametrize("name", [name for name, _ in manifest()])
def test_sample_log_matches_its_regeneration(name, regenerated):
    committed = MANIFEST.parent / name
    assert committed.exists(), f"{committed} missing: run python -m synth.samples"
    fresh = next(p for p in regenerated if p.name == name)
    read = READERS[committed.suffix]
    a, b = read(committed), read(fresh)
    for stream, columns in STREAMS.items():
        sa, sb = getattr(a, stream), getattr(b, stream)
        assert sa is not None and sb is not None, stream
        for col in columns:
            va, vb = np.asarray(getattr(sa, col)), np.asarray(getattr(sb, col))
            assert va.shape == vb.shape, (stream, col)
            np.testing.assert_array_equal(np.isnan(va.astype(float)), np.isnan(vb.astype(float)))
            # values, not bytes: library versions may change headers, chunking and compression,
            # and libm may move a last bit
            np.testing.assert_allclose(
                np.nan_to_num(va.astype(float)),
                np.nan_to_num(vb.astype(float)),
                rtol=1e-9,
                atol=1e-9,
                err_msg=f"{name}: {stream}.{col}",
            )
    for key in ("scenario", "seed", "spec", "outages_s", "imu_sample_kind"):
        assert a.metadata[key] == b.metadata[key]
