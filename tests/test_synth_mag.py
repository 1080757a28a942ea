"""The synthesized magnetometer: the model's field in the true attitude, hard iron and noise."""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import numpy as np
import pytest

from replay import geomag
from replay.rotation import mat_from_quat
from replay.specs import GaussMarkovSpec, load_spec
from synth.scenario import load_scenario
from synth.sensors import STREAMS, mag_measurements, random_streams
from synth.simulate import EXPERIMENTS, FLIGHT_DATE, SimulationConfig, simulate

DURATION_S = 20.0


def _flight(spec_name: str, **config):
    config = {"seed": 5, "duration_s": DURATION_S, "outages": EXPERIMENTS[2], **config}
    return simulate(load_scenario("paper"), load_spec(spec_name), SimulationConfig(**config))


def _model_at_truth(log):
    """The model's NED field at the truth rows of the magnetometer's times (both at 50 Hz)."""
    tr = log.truth
    np.testing.assert_allclose(tr.t, log.mag.t, rtol=0, atol=1e-12)
    year = geomag.decimal_year(dt.date.fromisoformat(log.metadata["flight_date"]))
    return geomag.field_n(tr.lat, tr.lon, tr.height_m, year), mat_from_quat(tr.quat_nb)


def _hard_iron_t(log):
    return np.array([float(v) for v in log.metadata["mag_hard_iron_b_ut"].split(",")]) * 1e-6


@pytest.fixture(scope="module")
def mems_flight():
    return _flight("mems")


def test_ideal_field_is_the_model_seen_in_the_true_attitude():
    log = _flight("ideal")
    field_n, mat_nb = _model_at_truth(log)
    expected_b = np.einsum("nji,nj->ni", mat_nb, field_n)
    np.testing.assert_allclose(log.mag.field_b, expected_b, rtol=0, atol=1e-15)  # T
    # the attitude changes what the body sees (turns, climbs), not the field's size or dip
    np.testing.assert_allclose(
        np.linalg.norm(log.mag.field_b, axis=1), np.linalg.norm(field_n, axis=1), rtol=1e-12
    )
    assert np.ptp(log.mag.field_b[:, 0]) > 1e-6  # the body axes do move through the field
    assert np.all(_hard_iron_t(log) == 0.0)
    assert log.metadata["compass_dec_deg"] == log.metadata["declination_deg_model"]
    assert log.metadata["flight_date"] == FLIGHT_DATE.isoformat() == "2026-12-15"


def test_mems_field_magnitude_inclination_and_noise_match_the_model_and_spec(mems_flight):
    log, spec = mems_flight, load_spec("mems").mag
    assert log.mag.t.size == math.floor(DURATION_S * spec.rate_hz) + 1
    field_n, mat_nb = _model_at_truth(log)
    # back to NED with the true attitude, less the hard iron the run drew
    measured_n = np.einsum("nij,nj->ni", mat_nb, log.mag.field_b - _hard_iron_t(log))
    residual = measured_n - field_n
    n = residual.shape[0]
    assert np.all(np.abs(residual.mean(axis=0)) < 4 * spec.noise_sigma / math.sqrt(n))
    np.testing.assert_allclose(residual.std(axis=0), spec.noise_sigma, rtol=0.1)  # 1001 samples
    # magnitude and inclination within the noise (0.5 uT of ~52 uT: ~0.5 deg per sample)
    f_meas, f_model = np.linalg.norm(measured_n, axis=1), np.linalg.norm(field_n, axis=1)
    assert abs(np.mean(f_meas - f_model)) < 4 * spec.noise_sigma / math.sqrt(n)
    dip = np.arctan2(measured_n[:, 2], np.hypot(measured_n[:, 0], measured_n[:, 1]))
    dip_model = np.arctan2(field_n[:, 2], np.hypot(field_n[:, 0], field_n[:, 1]))
    assert abs(np.degrees(np.mean(dip - dip_model))) < 0.05
    assert np.degrees(np.std(dip - dip_model)) < 1.0


def test_hard_iron_is_drawn_per_run_from_the_spec_sigma():
    spec = load_spec("mems").mag
    t = np.arange(10) / spec.rate_hz
    mat_nb = np.broadcast_to(np.eye(3), (10, 3, 3))
    field_n = np.broadcast_to([20e-6, 1e-6, 45e-6], (10, 3))
    draws = np.array(
        [mag_measurements(random_streams(seed), t, mat_nb, field_n, spec)[1] for seed in range(400)]
    )
    assert abs(draws.mean()) < 4 * spec.hard_iron_sigma / math.sqrt(draws.size)
    np.testing.assert_allclose(draws.std(), spec.hard_iron_sigma, rtol=0.1)  # 1200 values
    # the same seed, the same hard iron, whatever the flight
    for seed in (1, 2, 3):
        log = _flight("mems", seed=seed, duration_s=2.0)
        expected = random_streams(seed)["mag_hard_iron"].standard_normal(3) * spec.hard_iron_sigma
        np.testing.assert_allclose(_hard_iron_t(log), expected, rtol=0, atol=1e-12)


def test_hard_iron_drift_when_the_spec_has_one():
    spec = dataclasses.replace(
        load_spec("mems").mag,
        noise_sigma=0.0,
        hard_iron_drift=GaussMarkovSpec(2e-6, 30.0),
    )
    t = np.arange(0, 600, 0.1)
    mat_nb = np.broadcast_to(np.eye(3), (t.size, 3, 3))
    field_n = np.zeros((t.size, 3))
    stream, hard_iron, drift = mag_measurements(random_streams(9), t, mat_nb, field_n, spec)
    np.testing.assert_allclose(stream.field_b, hard_iron + drift, rtol=0, atol=1e-18)
    assert 1e-6 < drift.std() < 3e-6


def test_compass_dec_override_is_the_fields_declination():
    override = -7.5
    log = _flight("ideal", compass_dec_deg=override)
    plain = _flight("ideal")
    assert log.metadata["compass_dec_deg"] == "-7.500000"
    dec_model = float(log.metadata["declination_deg_model"])
    assert dec_model == float(plain.metadata["declination_deg_model"])
    assert abs(dec_model - override) > 10.0  # the paper's start: about +12 deg
    field_n, mat_nb = _model_at_truth(log)
    measured_n = np.einsum("nij,nj->ni", mat_nb, log.mag.field_b)
    dec = np.degrees(np.arctan2(measured_n[:, 1], measured_n[:, 0]))
    assert dec[0] == pytest.approx(override, abs=1e-9)
    # everywhere the model's declination turned by the same angle; dip and size unchanged
    dec_model_all = np.degrees(np.arctan2(field_n[:, 1], field_n[:, 0]))
    np.testing.assert_allclose(dec - dec_model_all, override - dec_model_all[0], rtol=0, atol=1e-9)
    assert dec_model_all[0] == pytest.approx(dec_model, abs=1e-6)  # metadata to 1e-6 deg
    np.testing.assert_allclose(measured_n[:, 2], field_n[:, 2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        np.linalg.norm(measured_n, axis=1), np.linalg.norm(field_n, axis=1), rtol=1e-12
    )


def test_other_streams_are_bit_identical_with_and_without_a_magnetometer(mems_flight):
    spec = load_spec("mems")
    without = simulate(
        load_scenario("paper"),
        dataclasses.replace(spec, mag=None),
        SimulationConfig(seed=5, duration_s=DURATION_S, outages=EXPERIMENTS[2]),
    )
    assert without.mag is None and mems_flight.mag is not None
    for name in ("imu", "baro", "gnss", "truth", "sensor_errors"):
        a, b = getattr(mems_flight, name), getattr(without, name)
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y, err_msg=f"{name}.{f.name}")
            else:
                assert x == y, f"{name}.{f.name}"
    mag_keys = {"magnetic_model", "declination_deg_model", "compass_dec_deg", "mag_hard_iron_b_ut"}
    assert set(mems_flight.metadata) - set(without.metadata) == mag_keys
    assert {k: v for k, v in mems_flight.metadata.items() if k not in mag_keys} == without.metadata
    assert STREAMS[-3:] == ("mag_hard_iron", "mag_hard_iron_drift", "mag_noise")  # appended
