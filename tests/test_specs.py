"""Sensor specs: the VN-100 preset as docs/paper.md states it, unit conversions, bad files."""

import math
from importlib import resources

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


def test_magnetometer_presets_in_tesla():
    vn, mems, ideal = (load_spec(n).mag for n in ("vn100", "mems", "ideal"))
    assert vn.rate_hz == 50 and vn.noise_sigma == pytest.approx(0.2e-6)  # 2 mGauss
    assert vn.hard_iron_sigma == pytest.approx(0.5e-6)  # 5 mGauss
    # issue 11's consumer compass: 0.5 uT per sample, residual hard iron N(0, 1 uT) per axis
    assert mems.noise_sigma == pytest.approx(0.5e-6) and mems.hard_iron_sigma == pytest.approx(1e-6)
    assert ideal.rate_hz == vn.rate_hz and ideal.noise_sigma == 0.0 == ideal.hard_iron_sigma
    assert vn.hard_iron_drift is None and mems.hard_iron_drift is None
    assert "mag 50 Hz, noise 0.5 uT per sample" in load_spec("mems").to_datasheet()


def test_magnetometer_units_convert_once_to_si():
    s = spec_from_toml(
        """
        [mag]
        rate_hz = 100
        noise_sigma_nt = 300
        hard_iron_sigma_gauss = 0.02
        hard_iron_drift_sigma_mgauss = 4
        hard_iron_drift_tau_s = 600
        """
    )
    m = s.mag
    assert m.rate_hz == 100 and m.noise_sigma == pytest.approx(300e-9)
    assert m.hard_iron_sigma == pytest.approx(2e-6)  # 0.02 G = 2 uT
    assert (m.hard_iron_drift.sigma, m.hard_iron_drift.tau_s) == (pytest.approx(0.4e-6), 600.0)
    assert "hard-iron drift 0.4 uT / 600 s" in s.to_datasheet()
    # one quantity over the vn100 base keeps the rest of its [mag]
    s = spec_from_toml("[mag]\nnoise_sigma_ut = 1\n")
    assert s.mag.noise_sigma == pytest.approx(1e-6) and s.mag.rate_hz == 50


def test_a_spec_without_a_magnetometer_loads_with_none():
    # the vn100 file cut before its [mag] section: a root spec (no base) with no magnetometer
    text = resources_text("vn100").split("[mag]")[0]
    s = spec_from_toml(text, "nomag.toml")
    assert s.mag is None and s.imu.rate_hz == 400 and s.gnss.rate_hz == 10
    assert "mag" not in s.to_datasheet()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[mag]\nnoise_sigma_degps = 1", "not a noise_sigma unit"),
        ("[mag]\nhard_iron_drift_sigma_ut = 1", "together"),
        ("[mag]\nrate_hz = 0", "rate > 0"),
    ],
)
def test_bad_magnetometer_sections(text, message):
    with pytest.raises(SpecError, match=message):
        spec_from_toml(text, "my.toml")


def resources_text(name: str) -> str:
    """The text of a preset file."""
    return resources.files("replay").joinpath("specs", f"{name}.toml").read_text()
