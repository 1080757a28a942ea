"""Sensor specs: the VN-100 preset as docs/paper.md states it, unit conversions, bad files."""

import math

import pytest

from replay.specs import G0, SpecError, load_spec, spec_from_toml


def test_vn100_preset_matches_the_paper_table():
    s = load_spec("vn100")
    assert s.imu.rate_hz == 400 and s.baro.rate_hz == 100 and s.gnss.rate_hz == 10
    assert s.imu.accel.bias_sigma == 4e-4
    assert (s.imu.accel.drift.sigma, s.imu.accel.drift.tau_s) == (1e-4, 50.0)
    assert s.imu.accel.noise_sigma(400) == pytest.approx(2.26e-2)
    assert s.imu.accel.noise_density == pytest.approx(1.13e-3)
    assert s.imu.gyro.bias_sigma == 5e-5
    assert (s.imu.gyro.drift.sigma, s.imu.gyro.drift.tau_s) == (1e-4, 100.0)
    assert s.imu.gyro.noise_sigma(400) == pytest.approx(1e-3)
    assert s.imu.gyro.noise_density == pytest.approx(5e-5)
    assert (s.baro.dynamic_error.sigma, s.baro.dynamic_error.tau_s, s.baro.noise_sigma_m) == (
        0.3,
        3.0,
        10.0,
    )
    g = s.gnss
    assert (g.position_sv_sigma_m, g.position_gm.sigma, g.position_gm.tau_s) == (2.0, 10.0, 1.0)
    assert (g.velocity_sys_sigma_mps, g.velocity_gm.sigma, g.velocity_gm.tau_s) == (0.01, 0.1, 1.0)
    assert g.position_sv_mode == "epoch" and s.imu.bias_mode == "random"


def test_ideal_spec_is_noise_free_at_the_same_rates():
    s = load_spec("ideal")
    assert s.imu.rate_hz == 400 and s.gnss.rate_hz == 10
    values = [
        s.imu.accel.bias_sigma,
        s.imu.accel.drift.sigma,
        s.imu.accel.noise_density,
        s.imu.gyro.bias_sigma,
        s.imu.gyro.drift.sigma,
        s.imu.gyro.noise_density,
        s.baro.dynamic_error.sigma,
        s.baro.noise_sigma_m,
        s.gnss.position_sv_sigma_m,
        s.gnss.position_gm.sigma,
        s.gnss.velocity_sys_sigma_mps,
        s.gnss.velocity_gm.sigma,
    ]
    assert values == [0.0] * len(values)


def test_datasheet_units_convert_once_to_si():
    s = spec_from_toml(
        """
        name = "datasheet"
        [imu]
        rate_hz = 200
        [imu.accel]
        bias_sigma_mg = 0.04
        noise_density_ug_rthz = 140
        [imu.gyro]
        bias_sigma_degph = 10
        drift_sigma_degps = 0.01
        noise_density_deg_rthr = 0.21
        """
    )
    assert s.imu.rate_hz == 200
    assert s.imu.accel.bias_sigma == pytest.approx(0.04e-3 * G0)
    assert s.imu.accel.noise_density == pytest.approx(140e-6 * G0)
    assert s.imu.gyro.bias_sigma == pytest.approx(math.radians(10) / 3600)
    assert s.imu.gyro.drift.sigma == pytest.approx(math.radians(0.01))
    assert s.imu.gyro.noise_density == pytest.approx(math.radians(0.21) / 60)
    # untouched quantities come from the vn100 base
    assert s.imu.gyro.drift.tau_s == 100.0 and s.gnss.position_gm.sigma == 10.0
    text = s.to_datasheet()
    assert "0.04 mg" in text and "10 deg/h" in text and "140 ug/rtHz" in text


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[imu.accel]\nbias_sigma_degph = 1", "not a bias_sigma unit"),
        ("[imu.accel]\nbias = 1", "unknown key"),
        ("[imu.accel]\nbias_sigma_mg = 'x'", "finite number"),
        ("[imu.gyro]\nbias_sigma_degph = 1\nbias_sigma_radps = 1", "given twice"),
        ("[baro]\ndynamic_tau_s = 0", "Gauss-Markov"),
        ("base = 'adis'", "unknown base"),
        ("[imu]\nbias_mode = 'sometimes'", "bias_mode"),
        ("[gnss]\nrate_hz = 0", "rate must be > 0"),
        ("[imu.accel\n", "not valid TOML"),
        ("colour = 'red'", "unknown top-level"),
    ],
)
def test_bad_spec_files_say_what_is_wrong(text, message):
    with pytest.raises(SpecError, match=message) as info:
        spec_from_toml(text, "my.toml")
    assert "my.toml" in str(info.value)


def test_missing_spec_file(tmp_path):
    with pytest.raises(SpecError, match="cannot read"):
        load_spec(tmp_path / "absent.toml")


def test_a_file_can_build_on_the_ideal_preset():
    s = spec_from_toml('base = "ideal"\n[imu.gyro]\nbias_sigma_degph = 10\n', "x.toml")
    assert s.imu.rate_hz == 400 and s.gnss.rate_hz == 10  # ideal's own base, vn100, gives rates
    assert s.imu.gyro.bias_sigma == pytest.approx(math.radians(10) / 3600)
    assert s.imu.accel.noise_density == 0.0 and s.gnss.position_gm.sigma == 0.0
