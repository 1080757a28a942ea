"""The IMU noise a log shows: recovered from a simulated log, used only when it is larger."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from replay.imu_noise import estimate_imu_noise, with_log_noise
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SPEC = load_spec("vn100")


@pytest.fixture(scope="module")
def flight():
    return simulate(load_scenario("paper"), SPEC, SimulationConfig(seed=23, duration_s=60.0))


def test_the_simulated_noise_is_recovered(flight):
    """The paper flight manoeuvres, yet the successive-difference spread gives back the spec's
    white noise on every axis (60 s at 400 Hz: 24 000 differences, a 1 % standard error)."""
    noise = estimate_imu_noise(flight.imu)
    np.testing.assert_allclose(noise.accel_density, SPEC.imu.accel.noise_density, rtol=0.05)
    np.testing.assert_allclose(noise.gyro_density, SPEC.imu.gyro.noise_density, rtol=0.05)


def test_a_noisier_log_raises_the_spec_and_a_quieter_one_does_not(flight):
    rng = np.random.default_rng(23)
    extra = 10 * SPEC.imu.gyro.noise_sigma(400.0)
    noisy = dataclasses.replace(
        flight.imu, gyro_b=flight.imu.gyro_b + rng.normal(0.0, extra, flight.imu.gyro_b.shape)
    )
    raised, note = with_log_noise(SPEC, estimate_imu_noise(noisy))
    expected = np.hypot(10.0, 1.0) * SPEC.imu.gyro.noise_density
    assert raised.imu.gyro.noise_density == pytest.approx(expected, rel=0.05)
    assert raised.imu.accel.noise_density >= SPEC.imu.accel.noise_density
    assert "measured in the log" in note
    quiet = dataclasses.replace(flight.imu, gyro_b=0.1 * flight.imu.gyro_b)
    kept, _ = with_log_noise(SPEC, estimate_imu_noise(quiet))
    assert kept.imu.gyro.noise_density == SPEC.imu.gyro.noise_density
