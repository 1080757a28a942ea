"""Reading real ArduPilot telemetry logs: streams, units, clocks, usability."""

import numpy as np
import pytest

from replay.logs import describe, read_log, usability
from replay.rotation import euler_from_quat
from replay.timebase import interp_quaternions


@pytest.fixture(scope="module")
def quadplane(realdata):
    return read_log(realdata / "sitl_quadplane_vtol.tlog")


@pytest.fixture(scope="module")
def copter(realdata):
    return read_log(realdata / "sitl_copter_pymavtut.tlog")


def test_quadplane_streams_rates_and_refusal(quadplane):
    info = describe(quadplane)
    assert set(info["streams"]) == {"imu", "baro", "gnss", "mag", "reference", "truth"}
    for name in ("imu", "baro", "gnss", "reference", "truth"):
        assert 3.0 < info["streams"][name]["rate_hz"] < 6.0, name  # telemetry at ~4 Hz
    assert info["vehicle"] == "fixed_wing" and "ArduPlane V3.10" in info["firmware"]
    assert not info["replayable"] and "too slow" in info["problems"][0]
    forced = usability(quadplane, force=True)
    assert forced.replayable and "[forced]" in forced.warnings[0]


@pytest.mark.parametrize("name", ["quadplane", "copter"])
def test_units_are_si_and_frames_frd(name, request):
    log = request.getfixturevalue(name)
    # RAW_IMU in mG and mrad/s: the specific force reads about 1 g
    norm = np.linalg.norm(log.imu.accel_b, axis=1)
    assert 9.0 < np.median(norm) < 10.6
    assert np.median(log.imu.accel_b[:, 2]) < -5.0  # FRD: down axis reads -g when level
    assert np.percentile(np.abs(log.imu.gyro_b), 50) < 0.5
    mag = np.linalg.norm(log.mag.field_b, axis=1)
    assert 1e-5 < np.median(mag) < 1e-4  # tesla: the Earth's field is 25-65 uT
    assert 9.0e4 < np.median(log.baro.pressure_pa) < 1.05e5
    fix = log.gnss.fix >= 3
    assert np.abs(np.degrees(log.gnss.lat[fix]) + 35.36).max() < 0.1  # SITL home, Canberra
    assert log.gnss.height_datum == "msl"


@pytest.mark.parametrize("name", ["quadplane", "copter"])
def test_untimed_truth_lands_on_the_vehicle_clock(name, request):
    """SIMSTATE has no time field; placed by record time it must agree with the timed EKF."""
    log = request.getfixturevalue(name)
    ref, truth = log.reference, log.truth
    inside = (truth.t > ref.t[0]) & (truth.t < ref.t[-1])
    q_ref = interp_quaternions(truth.t[inside], ref.t, ref.quat_nb, max_gap_s=1.0)
    ok = np.isfinite(q_ref[:, 0])
    yaw_ref = euler_from_quat(q_ref[ok])[2]
    yaw_truth = euler_from_quat(truth.quat_nb[inside][ok])[2]
    diff = np.degrees(np.angle(np.exp(1j * (yaw_ref - yaw_truth))))
    assert ok.sum() > 500
    assert np.median(np.abs(diff)) < 2.0
    # and positions: the autopilot's estimate within metres of the simulator's truth
    lat_ref = np.interp(truth.t, ref.t, ref.lat)
    dn = (lat_ref - truth.lat) * 6.37e6
    assert np.nanmedian(np.abs(dn[inside])) < 5.0


def test_gcs_messages_are_left_out(copter):
    assert copter.metadata["sysid"] == "1"
    assert copter.metadata["vehicle"] == "quadrotor"
    assert "ArduCopter V4.3" in copter.metadata["firmware"]


def test_imu_instances(realdata):
    from replay.formats.common import ReadOptions

    second = read_log(realdata / "sitl_copter_pymavtut.tlog", ReadOptions(imu=1))
    assert second.metadata["selected"]["imu"].startswith("SCALED_IMU2")
    assert 9.0 < np.median(np.linalg.norm(second.imu.accel_b, axis=1)) < 10.6


def test_reference_valid_from_the_ekf_status(copter):
    """pymavtut: EKF3 flags 167 (constant-position mode) until it uses GPS, then 831."""
    valid = copter.metadata["reference_valid"]
    assert "EKF_STATUS_REPORT" in valid["how"]
    assert valid["attitude_from_s"] < valid["position_from_s"]
    ref = copter.reference
    early = ref.t < valid["position_from_s"]
    assert early.any() and np.isnan(ref.lat[early]).all()
    assert np.isnan(ref.velocity_n[early]).all()
    assert np.isfinite(ref.lat[~early]).mean() > 0.99
    assert np.isnan(ref.quat_nb[ref.t < valid["attitude_from_s"]]).all()
    # "EKF3 IMU0 is using GPS" is the first text of that kind, near the flags' switch
    assert copter.metadata["reference_height_datum"] == "msl"


def test_simulated_estimator_is_valid_throughout(quadplane):
    valid = quadplane.metadata["reference_valid"]
    assert "AHRS_EKF_TYPE=10" in valid["how"]
    assert valid["attitude_from_s"] == quadplane.reference.t[0]
    assert quadplane.metadata["reference_trim_deg"]["roll_deg"] == 0.0
