"""Synthetic ArduPilot logs (.bin and ArduPilot-dialect tlog): what is written is what is read
back (by our readers and by pymavlink's), to the resolution of the messages, and it agrees with
the simulated truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import DFReader, mavutil

from replay.formats.dataflash import read_dataflash
from replay.formats.dataflash_write import write_dataflash
from replay.formats.tlog import read_tlog, write_tlog, write_tlog_ardupilot
from replay.rotation import euler_from_quat, quat_conjugate, quat_multiply, rotvec_from_quat
from replay.specs import load_spec
from synth.ardupilot import (
    ArdupilotConfig,
    autopilot_view,
    lowpass2p,
)
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

DEG_E7_RAD = math.radians(1e-7)


@pytest.fixture(scope="module")
def flight():
    return simulate(
        load_scenario("paper"),
        load_spec("mems"),
        SimulationConfig(seed=3, duration_s=40.0, truth_rate_hz=50.0),
    )


@pytest.fixture(scope="module")
def config():
    return ArdupilotConfig(imu_rate_hz=50.0, gps_delay_ms=120.0, hard_iron_b_t=(2e-6, -1e-6, 3e-6))


@pytest.fixture(scope="module")
def view(flight, config):
    return autopilot_view(flight, config)


@pytest.fixture(scope="module")
def bin_path(tmp_path_factory, view):
    path = tmp_path_factory.mktemp("ap") / "synth.bin"
    write_dataflash(path, view)
    return path


def _angle_between(q1, q2):
    return np.linalg.norm(rotvec_from_quat(quat_multiply(quat_conjugate(q1), q2)), axis=-1)


def test_lowpass_has_unit_dc_gain_and_3db_at_the_cutoff():
    fs, fc = 400.0, 20.0
    t = np.arange(8000) / fs
    x = np.column_stack([np.full(t.size, 1.5), np.sin(2 * np.pi * fc * t)])
    y = lowpass2p(x, fs, fc)
    assert np.allclose(y[:, 0], 1.5, atol=1e-12)  # started in its steady state
    amplitude = np.sqrt(2.0) * np.std(y[4000:, 1])
    assert amplitude == pytest.approx(1 / math.sqrt(2), rel=2e-3)


def test_imu_is_low_passed_point_samples_at_the_log_rate(flight, view):
    imu = view.imu
    assert imu.sample_kind == "point"
    assert np.allclose(np.diff(imu.t), 0.02)
    assert set(np.round(imu.t * 400).astype(int)) <= set(np.round(flight.imu.t * 400).astype(int))
    # the filtered samples follow the raw ones on average but are much less noisy
    k = np.searchsorted(flight.imu.t, imu.t)
    raw = flight.imu.gyro_b[k]
    assert np.abs(np.mean(imu.gyro_b - raw, axis=0)).max() < 2e-3
    assert np.std(np.diff(imu.gyro_b[:, 0])) < np.std(np.diff(flight.imu.gyro_b[:, 0]))


def test_bin_reads_back_what_was_written(bin_path, view, config):
    log = read_dataflash(bin_path)
    sel = log.metadata["selected"]
    assert sel["truth"] == "SIM + SIM2" and sel["reference"].startswith("XKF1")
    assert log.metadata["firmware"].startswith("ArduCopter V4.5.0")
    assert log.metadata["skipped"] == {}
    # IMU: the float32 of what was written, on the same stamps
    assert np.array_equal(log.imu.t, view.imu.t)
    assert np.array_equal(log.imu.gyro_b, view.imu.gyro_b.astype(np.float32).astype(float))
    assert np.array_equal(log.imu.accel_b, view.imu.accel_b.astype(np.float32).astype(float))
    # GNSS: degE7 and cm, times less the stated delay give the time of validity back
    g, w = log.gnss, view.gnss
    assert g.latency_s == pytest.approx(config.gps_delay_ms / 1e3)
    assert np.allclose(g.t - g.latency_s, view.gnss_validity_s, atol=1e-9)
    ok = np.isfinite(w.lat)
    assert np.abs(g.lat[ok] - w.lat[ok]).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert np.abs(g.lon[ok] - w.lon[ok]).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert np.abs(g.height_m[ok] - w.height_m[ok]).max() <= 0.005 + 1e-9
    assert np.allclose(g.velocity_n[ok], w.velocity_n[ok], atol=1e-4)
    assert np.allclose(g.h_acc_m[ok], w.h_acc_m[ok], atol=0.005)
    # baro relative to the ground at arming
    assert log.baro.altitude_m[0] == 0.0 and log.baro.altitude_datum == "arming"
    assert np.allclose(log.baro.altitude_m, view.baro.altitude_m, atol=1e-4)


def test_bin_truth_is_the_simulated_truth(bin_path, flight):
    log = read_dataflash(bin_path)
    tr, sim = log.truth, flight.truth
    undulation = float(flight.metadata["geoid_undulation_m"])
    assert np.array_equal(tr.t, sim.t)
    assert np.abs(tr.lat - sim.lat).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert np.abs(tr.lon - sim.lon).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert np.allclose(tr.height_m, sim.height_m - undulation, atol=1e-4)  # float32 MSL
    assert _angle_between(tr.quat_nb, sim.quat_nb).max() < 1e-6  # float32 quaternion
    assert np.allclose(tr.velocity_n, sim.velocity_n, atol=1e-5)


def test_reference_is_truth_plus_the_stated_error_once_aligned(bin_path, flight, config):
    """XKF1 is written with the trim taken out and an unaligned first 10 s; the reader blanks
    what precedes the alignment and puts the trim back (tests/test_reference_validity.py)."""
    log = read_dataflash(bin_path)
    ref = log.reference
    roll, pitch, yaw = euler_from_quat(ref.quat_nb)
    t_roll, t_pitch, t_yaw = euler_from_quat(flight.truth.quat_nb)
    before, after = ref.t < config.align_s, ref.t >= config.align_s
    assert np.all(np.isnan(ref.quat_nb[before]))
    err = np.radians(config.attitude_error_deg)
    cdeg = math.radians(0.005) + 1e-9  # half a centidegree
    assert np.abs(roll[after] - (t_roll[after] + err[0])).max() < cdeg
    assert np.abs(pitch[after] - (t_pitch[after] + err[1])).max() < cdeg
    d_yaw = np.angle(np.exp(1j * (yaw[after] - t_yaw[after] - err[2])))
    assert np.abs(d_yaw).max() < cdeg
    assert np.all(np.isnan(ref.lat[before])) and np.all(np.isfinite(ref.lat[after]))
    v_err = np.asarray(config.velocity_error_mps)
    assert np.allclose(ref.velocity_n[after], flight.truth.velocity_n[after] + v_err, atol=1e-5)


def test_pymavlink_dfreader_reads_the_bin(bin_path, view, config):
    reader = DFReader.DFReader_binary(str(bin_path))
    counts: dict[str, int] = {}
    first = {}
    while (m := reader.recv_msg()) is not None:
        name = m.get_type()
        counts[name] = counts.get(name, 0) + 1
        first.setdefault(name, m)
    for name in ("PARM", "MSG", "IMU", "GPS", "GPA", "BARO", "MAG", "SIM", "XKF1", "XKF4", "ORGN"):
        assert counts.get(name, 0) > 0, name
    assert counts["IMU"] == view.imu.t.size
    assert first["IMU"].GyrX == pytest.approx(view.imu.gyro_b[0, 0], rel=1e-6)
    assert first["GPS"].Lat == pytest.approx(math.degrees(view.gnss.lat[0]), abs=1e-7)
    assert reader.params["GPS_DELAY_MS"] == config.gps_delay_ms
    assert reader.params["INS_GYRO_FILTER"] == 20.0


def test_mag_is_logged_after_the_offsets_and_the_offsets_are_parameters(bin_path, flight, config):
    log = read_dataflash(bin_path)
    hard = np.asarray(config.hard_iron_b_t)  # the raw iron the offsets took out
    # the logged field is the simulated one: the residual hard iron the calibration left stays
    assert np.abs(log.mag.field_b - flight.mag.field_b).max() <= 0.5e-7 + 1e-12
    reader = DFReader.DFReader_binary(str(bin_path))
    for axis, value in zip("XYZ", hard, strict=True):
        assert reader.params[f"COMPASS_OFS_{axis}"] == pytest.approx(-value / 1e-7)
    assert reader.params["COMPASS_DEC"] == pytest.approx(
        math.radians(float(flight.metadata.get("compass_dec_deg", 0.0))), rel=1e-6
    )


def test_texts_and_origin_at_the_alignment(bin_path, config):
    reader = DFReader.DFReader_binary(str(bin_path))
    texts, origin = [], None
    while (m := reader.recv_match(type=["MSG", "ORGN"])) is not None:
        if m.get_type() == "MSG":
            texts.append((m.TimeUS / 1e6, m.Message))
        else:
            origin = m
    assert texts[0][1].startswith("ArduCopter")
    t_tilt = next(t for t, s in texts if s == "EKF3 IMU0 tilt alignment complete")
    t_origin = next(t for t, s in texts if s == "EKF3 IMU0 origin set")
    assert t_tilt == t_origin == pytest.approx(config.align_s) == origin.TimeUS / 1e6


def test_3x_layout_has_ekf1_and_no_pos(tmp_path, flight):
    ap = autopilot_view(flight, ArdupilotConfig(imu_rate_hz=25.0, layout="3.x"))
    path = tmp_path / "v36.bin"
    write_dataflash(path, ap, layout="3.x")
    log = read_dataflash(path)
    assert log.metadata["selected"]["reference"].startswith("EKF1 PN/PE/PD")  # no POS
    assert log.metadata["selected"]["imu"] == "IMU"
    assert np.allclose(np.diff(log.imu.t), 0.04)
    reader = DFReader.DFReader_binary(str(path))
    names = set()
    while (m := reader.recv_msg()) is not None:
        names.add(m.get_type())
    assert {"EKF1", "EKF4", "IMU", "GPS", "SIM"} <= names and not {"XKF1", "POS"} & names


def test_imu_rate_outside_range_or_not_a_divisor_is_refused(flight):
    for rate in (10.0, 800.0, 30.0):
        with pytest.raises(ValueError):
            autopilot_view(flight, ArdupilotConfig(imu_rate_hz=rate))


# --- the ArduPilot telemetry dialect ------------------------------------------------------------


@pytest.fixture(scope="module")
def tlog_path(tmp_path_factory, view):
    path = tmp_path_factory.mktemp("ap") / "synth.tlog"
    write_tlog_ardupilot(path, view, stream_rate_hz=50.0)
    return path


def test_pymavlink_reads_the_ardupilot_tlog(tlog_path, view):
    conn = mavutil.mavlink_connection(str(tlog_path))
    counts: dict[str, int] = {}
    heartbeat = None
    while (m := conn.recv_match()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        if m.get_type() == "HEARTBEAT":
            heartbeat = m
    n = round(view.imu.t[-1] * 50)
    for name in (
        "RAW_IMU",
        "SCALED_IMU2",
        "SCALED_PRESSURE",
        "GPS_RAW_INT",
        "ATTITUDE",
        "SIMSTATE",
    ):
        assert counts[name] == n, name
    assert counts["PARAM_VALUE"] == len(view.params)
    assert heartbeat.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert heartbeat.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert conn.params["GPS_DELAY_MS"] == 120.0


def test_ardupilot_tlog_reads_with_simstate_truth_and_integer_units(tlog_path, view, bin_path):
    log = read_tlog(tlog_path)
    assert log.metadata["selected"]["truth"].startswith("SIMSTATE")
    assert log.metadata["firmware"].startswith("ArduCopter")
    tr = view.truth
    k = np.searchsorted(tr.t, log.truth.t - 1e-9)
    assert np.abs(log.truth.lat - tr.lat[k]).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert _angle_between(log.truth.quat_nb, tr.quat_nb[k]).max() < 1e-6
    # the IMU: the .bin's samples at the stream times, quantised to 1 mG and 1 mrad/s
    b = read_dataflash(bin_path)
    j = np.searchsorted(b.imu.t, log.imu.t - 1e-9)
    assert np.array_equal(b.imu.t[j], log.imu.t)
    assert np.abs(log.imu.accel_b - b.imu.accel_b[j]).max() <= 0.5 * 9.80665e-3 + 1e-6
    assert np.abs(log.imu.gyro_b - b.imu.gyro_b[j]).max() <= 0.5e-3 + 1e-7
    assert np.abs(log.imu.gyro_b - b.imu.gyro_b[j]).max() > 1e-4  # the quantisation is there
    # the magnetometer in mgauss
    assert (
        np.abs(log.mag.field_b - b.mag.field_b[np.searchsorted(b.mag.t, log.mag.t - 1e-9)]).max()
        <= 0.5e-7 + 1e-12
    )


def test_gps_raw_int_repeats_the_fix_and_has_no_vertical_velocity(tlog_path, view):
    log = read_tlog(tlog_path)
    g, w = log.gnss, view.gnss
    assert "repeat a fix" in log.metadata["gnss_repeats"]  # the repeats, dropped
    assert "duplicate time" not in log.metadata["skipped"].get("gnss", {})
    assert np.allclose(g.t[1:], w.t[1 : g.t.size], atol=1e-9)  # one sample per fix
    k = np.searchsorted(w.t, g.t - 1e-9)
    ok = np.isfinite(g.lat)
    assert np.all(np.isnan(g.velocity_n[ok, 2]))
    assert np.abs(g.lat[ok] - w.lat[k][ok]).max() <= 0.5 * DEG_E7_RAD + 1e-15
    assert np.abs(g.height_m[ok] - w.height_m[k][ok]).max() <= 0.5e-3 + 1e-9
    speed = np.hypot(*w.velocity_n[k][ok, :2].T)
    assert np.abs(np.hypot(*g.velocity_n[ok, :2].T) - speed).max() <= 0.005 + 1e-9
    assert np.allclose(g.h_acc_m[ok], w.h_acc_m[k][ok], atol=5e-4)
    assert np.allclose(g.speed_acc_mps[ok], w.speed_acc_mps[k][ok], atol=5e-4)
    assert g.latency_s == pytest.approx(0.12)


def test_insreplay_tlog_carries_the_magnetometer(tmp_path, flight):
    cut = flight.between(0.0, 5.0)
    path = tmp_path / "own.tlog"
    write_tlog(path, cut)
    log = read_tlog(path)
    k = np.clip(np.searchsorted(cut.mag.t, log.mag.t + 1e-9, side="right") - 1, 0, None)
    assert np.allclose(log.mag.field_b, cut.mag.field_b[k], rtol=1e-6, atol=1e-12)


# --- the replay judges both against their truth -------------------------------------------------


@pytest.mark.parametrize("form", ["bin", "tlog"])
def test_replay_of_the_synthetic_ardupilot_logs_is_judged_against_truth(tmp_path, capsys, form):
    import json

    from replay.cli import main as insreplay
    from synth.cli import main as inssynth

    out = tmp_path / f"f.{form}"
    extra = ["--dialect", "ardupilot", "--stream-rate", "50"] if form == "tlog" else []
    args = ["--format", form, "--imu-rate", "50", "--imu", "mems", "--duration", "60"]
    assert inssynth([*args, *extra, "--seed", "2", "-o", str(out), "-q"]) == 0
    capsys.readouterr()
    assert insreplay([str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["reference_kind"] == "truth"
    assert result["schemes"]["loose"]["rms"]["attitude_deg"] is not None
