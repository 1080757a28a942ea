"""The autopilot's estimate as a reference, on synthetic ArduPilot logs whose estimate is known:
truth plus a stated error, with the AHRS trim taken out and an unaligned first 10 s
(:mod:`synth.ardupilot`). Read back, the reference is the truth plus exactly that error (the trim
put back), blank before the alignment, on the MSL datum; in the 3.x layout (EKF1, no POS) its
position comes from PN/PE/PD about ORGN."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay import earth
from replay.formats import reference
from replay.formats.common import LogFormatError, ReadOptions
from replay.formats.dataflash import read_dataflash
from replay.formats.dataflash_write import write_dataflash
from replay.formats.tlog import read_tlog, write_tlog_ardupilot
from replay.rotation import euler_from_quat, quat_from_euler
from replay.specs import load_spec
from synth.ardupilot import ArdupilotConfig, autopilot_view
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

CDEG = math.radians(0.005) + 1e-9  # half a centidegree: DataFlash Roll/Pitch/Yaw resolution
TRIM = (math.radians(-1.9), math.radians(4.3))  # the plane of issue 12


@pytest.fixture(scope="module")
def flight():
    return simulate(
        load_scenario("paper"),
        load_spec("mems"),
        SimulationConfig(seed=12, duration_s=30.0, truth_rate_hz=50.0),
    )


def _write(tmp_path_factory, flight, layout):
    config = ArdupilotConfig(imu_rate_hz=50.0, trim_rad=TRIM, layout=layout)
    view = autopilot_view(flight, config)
    path = tmp_path_factory.mktemp("ref") / f"synth_{layout[0]}x.bin"
    write_dataflash(path, view, layout=layout)
    return config, view, read_dataflash(path)


@pytest.fixture(scope="module", params=["4.x", "3.x"])
def written(request, tmp_path_factory, flight):
    return _write(tmp_path_factory, flight, request.param)


def _truth_at(view, t):
    k = np.searchsorted(view.truth.t, t - 1e-9)
    assert np.allclose(view.truth.t[k], t, atol=1e-6)
    return k


def test_valid_from_the_alignment_and_blank_before(written):
    config, _, log = written
    valid = log.metadata["reference_valid"]
    assert valid["attitude_from_s"] == pytest.approx(config.align_s, abs=1e-6)
    assert valid["position_from_s"] == pytest.approx(config.align_s, abs=1e-6)
    assert "4.SS" in valid["how"]  # XKF4 / EKF4 solution status
    ref = log.reference
    before = ref.t < config.align_s
    assert before.sum() > 100  # 10 s at 50 Hz
    assert np.isnan(ref.quat_nb[before]).all() and np.isnan(ref.lat[before]).all()
    assert np.isnan(ref.velocity_n[before]).all() and np.isnan(ref.height_m[before]).all()
    assert np.isfinite(ref.quat_nb[~before]).all() and np.isfinite(ref.lat[~before]).all()


def test_attitude_is_truth_plus_the_stated_error_trim_back(written, flight):
    config, view, log = written
    ref = log.reference
    ok = ref.t >= config.align_s
    k = _truth_at(view, ref.t[ok])
    roll, pitch, yaw = euler_from_quat(ref.quat_nb[ok])
    t_roll, t_pitch, t_yaw = euler_from_quat(view.truth.quat_nb[k])
    err = np.radians(config.attitude_error_deg)
    # the trim is back: the IMU body's attitude, not the logged "level"
    assert np.abs(roll - (t_roll + err[0])).max() < CDEG
    assert np.abs(pitch - (t_pitch + err[1])).max() < CDEG
    assert np.abs(np.angle(np.exp(1j * (yaw - t_yaw - err[2])))).max() < CDEG
    trim = log.metadata["reference_trim_deg"]
    assert trim["roll_deg"] == pytest.approx(-1.9, abs=1e-5)
    assert trim["pitch_deg"] == pytest.approx(4.3, abs=1e-5)


def test_position_and_velocity_are_truth_plus_the_stated_error(written):
    config, view, log = written
    ref = log.reference
    ok = ref.t >= config.align_s
    k = _truth_at(view, ref.t[ok])
    tr = view.truth
    ned = earth.geodetic_to_ned(
        ref.lat[ok], ref.lon[ok], ref.height_m[ok], (tr.lat[k[0]], tr.lon[k[0]], tr.height_m[k[0]])
    ) - earth.geodetic_to_ned(
        tr.lat[k], tr.lon[k], tr.height_m[k], (tr.lat[k[0]], tr.lon[k[0]], tr.height_m[k[0]])
    )
    # POS holds 1e-7 deg (1.1 cm) and float32 metres; EKF1 PN/PE/PD float32, ORGN 1e-7 deg, cm
    np.testing.assert_allclose(ned, np.broadcast_to(config.position_error_m, ned.shape), atol=0.03)
    v = ref.velocity_n[ok] - tr.velocity_n[k]
    np.testing.assert_allclose(v, np.broadcast_to(config.velocity_error_mps, v.shape), atol=1e-4)
    assert ref.height_datum == "msl" and log.metadata["reference_height_datum"] == "msl"


def test_3x_position_from_ekf1_about_orgn(tmp_path_factory, flight):
    _, _, log = _write(tmp_path_factory, flight, "3.x")
    assert log.metadata["selected"]["reference"] == "EKF1 PN/PE/PD about the origin"
    assert log.metadata["reference_origin"]["how"].startswith("ORGN")


def test_tlog_reference_valid_from_the_texts_and_trim_back(tmp_path_factory, flight):
    config = ArdupilotConfig(imu_rate_hz=50.0, trim_rad=TRIM)
    view = autopilot_view(flight, config)
    path = tmp_path_factory.mktemp("ref") / "synth.tlog"
    write_tlog_ardupilot(path, view, stream_rate_hz=10.0)
    log = read_tlog(path)
    valid = log.metadata["reference_valid"]
    # the ArduPilot telemetry has no EKF_STATUS_REPORT: STATUSTEXT "EKF3 IMU0 ..." tells
    assert "tilt alignment complete" in valid["how"]
    assert valid["attitude_from_s"] == pytest.approx(config.align_s, abs=0.15)
    ref = log.reference
    ok = np.isfinite(ref.quat_nb[:, 0])
    assert ok.any() and (ref.t[ok] >= config.align_s - 0.15).all()
    k = np.clip(np.searchsorted(view.truth.t, ref.t[ok] + 1e-9, side="right") - 1, 0, None)
    roll = euler_from_quat(ref.quat_nb[ok])[0]
    t_roll = euler_from_quat(view.truth.quat_nb[k])[0]
    err = math.radians(config.attitude_error_deg[0])
    assert np.abs(roll - t_roll - err).max() < 1e-5  # float32 radians


def test_missing_ekf_core_names_the_cores(tmp_path_factory, flight):
    _, _, log = _write(tmp_path_factory, flight, "4.x")
    path = log.metadata["source"]
    with pytest.raises(
        LogFormatError, match=r"EKF core 1 is not in the log \(it has XKF1 cores 0\)"
    ):
        read_dataflash(path, ReadOptions(ekf_core=1))


# the shared logic, on arrays of known answers


def test_status_bits():
    t = np.arange(6.0)
    flags = np.array([0, 0x80, 0x85, 0x80A5, 0x33F, 0x3BF])  # the last: const_pos_mode again
    v = reference.from_status(t, flags, "SS")
    assert (v.attitude_from_s, v.position_from_s) == (2.0, 4.0)
    assert "lost again in 1" in v.how
    never = reference.from_status(t, np.full(6, 0xA5), "SS")
    assert never.attitude_from_s == 0.0 and math.isnan(never.position_from_s)
    assert "constant-position mode" in never.how


def test_texts_of_the_core():
    texts = [(1.0, "EKF3 IMU1 tilt alignment complete"), (2.0, "EKF3 IMU0 tilt alignment complete")]
    texts += [(3.0, "EKF3 IMU0 origin set"), (5.0, "EKF3 IMU0 is using GPS")]
    v = reference.from_texts(texts, "EKF3", 0)
    assert (v.attitude_from_s, v.position_from_s) == (2.0, 5.0)
    assert reference.from_texts(texts, "EKF2", 0) is None


def test_frozen_attitude_until_it_moves():
    rng = np.random.default_rng(12)
    t = np.arange(0.0, 30.0, 0.04)
    euler = np.column_stack([rng.normal(0, 0.02, t.size), rng.normal(0, 0.02, t.size), t * 0.1])
    euler[t < 12.5] = (0.001, -0.06, 0.0)  # Plane 4.0: yaw 0, roll and pitch frozen
    assert reference.frozen_until(t, euler) == pytest.approx(12.52)
    moving = t >= 12.5
    assert reference.frozen_until(t[moving], euler[moving]) == pytest.approx(12.52)  # at once
    assert math.isnan(reference.frozen_until(t[:10], euler[:10]))


def test_untrim_is_the_inverse_of_the_logged_euler_minus_trim():
    rng = np.random.default_rng(3)
    euler = rng.uniform(-0.5, 0.5, (100, 3))
    logged = euler - [TRIM[0], TRIM[1], 0.0]
    np.testing.assert_allclose(reference.untrim(logged, TRIM), euler, atol=1e-15)
    assert quat_from_euler(*reference.untrim(logged, TRIM).T).shape == (100, 4)
