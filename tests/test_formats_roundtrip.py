"""Our own logs round-trip: MCAP exactly (float64), tlog to float32; third-party decoders agree."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from pymavlink import mavutil

from replay import atmosphere
from replay.formats.mcap_log import read_mcap, write_mcap
from replay.formats.tlog import EPOCH_BASE_US, read_tlog, write_tlog
from replay.rotation import quat_enu_flu_from_quat_nb
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import EXPERIMENTS, SimulationConfig, simulate

UNDULATION = 17.0  # the paper scenario's constant


@pytest.fixture(scope="module")
def flight():
    return simulate(
        load_scenario("paper"),
        load_spec("vn100"),
        SimulationConfig(seed=3, outages=EXPERIMENTS[2], duration_s=60.0, experiment=2),
    )


@pytest.fixture(scope="module")
def mcap_file(flight, tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "f.mcap"
    write_mcap(path, flight, {"gyro": 1e-6, "accel": 5e-4, "baro_m2": 100.0})
    return path


@pytest.fixture(scope="module")
def tlog_file(flight, tmp_path_factory):
    path = tmp_path_factory.mktemp("tlog") / "f.tlog"
    write_tlog(path, flight)
    return path


def _same_nan(a, b, **tol):
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(np.nan_to_num(a), np.nan_to_num(b), **tol)


def test_mcap_round_trip_is_exact(flight, mcap_file):
    back = read_mcap(mcap_file)
    for name in ("imu", "baro", "gnss", "truth", "sensor_errors"):
        a, b = getattr(flight, name), getattr(back, name)
        np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(back.imu.gyro_b, flight.imu.gyro_b, rtol=0, atol=0)
    np.testing.assert_allclose(back.imu.accel_b, flight.imu.accel_b, rtol=0, atol=0)
    assert back.imu.sample_kind == "interval_average"
    np.testing.assert_array_equal(back.baro.pressure_pa, flight.baro.pressure_pa)
    g, gb = flight.gnss, back.gnss
    np.testing.assert_array_equal(gb.fix, g.fix)
    _same_nan(gb.lat, g.lat, rtol=1e-15, atol=0)  # through degrees and back
    _same_nan(gb.lon, g.lon, rtol=1e-15, atol=0)
    _same_nan(gb.height_m, g.height_m, rtol=0, atol=0)
    _same_nan(gb.velocity_n, g.velocity_n, rtol=0, atol=0)
    _same_nan(gb.h_acc_m, g.h_acc_m, rtol=1e-15)
    tr, tb = flight.truth, back.truth
    np.testing.assert_allclose(tb.lat, tr.lat, rtol=1e-15)
    np.testing.assert_array_equal(tb.height_m, tr.height_m)
    np.testing.assert_array_equal(tb.velocity_n, tr.velocity_n)
    # the same rotation (q and -q are one attitude)
    dots = np.abs(np.sum(tb.quat_nb * tr.quat_nb, axis=1))
    assert np.all(dots > 1 - 1e-14)
    e, eb = flight.sensor_errors, back.sensor_errors
    for attr in (
        "accel_bias_b",
        "accel_drift_b",
        "gyro_bias_b",
        "gyro_drift_b",
        "baro_dynamic_error_m",
    ):
        np.testing.assert_array_equal(getattr(eb, attr), getattr(e, attr))
    assert (
        back.metadata["seed"] == "3" and back.metadata["outages_s"] == "22-55,64-95,100-120,135-145"
    )


def test_mcap_decodes_with_mcap_ros2_in_ros_axes(flight, mcap_file):
    factory = DecoderFactory()
    seen: dict[str, list] = {}
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert types == {
            "/imu": "sensor_msgs/msg/Imu",
            "/baro": "sensor_msgs/msg/FluidPressure",
            "/gnss/fix": "sensor_msgs/msg/NavSatFix",
            "/gnss/vel": "geometry_msgs/msg/TwistStamped",
            "/mag": "sensor_msgs/msg/MagneticField",
            "/truth/fix": "sensor_msgs/msg/NavSatFix",
            "/truth/vel": "geometry_msgs/msg/TwistStamped",
            "/truth/attitude": "geometry_msgs/msg/QuaternionStamped",
            "/truth/sensor_errors": "sensor_msgs/msg/JointState",
        }
        decoders = {}
        for schema, channel, message in reader.iter_messages():
            key = schema.id
            if key not in decoders:
                decoders[key] = factory.decoder_for("cdr", schema)
            msgs = seen.setdefault(channel.topic, [])
            if len(msgs) < 3000:
                msgs.append((message.log_time, decoders[key](message.data)))
    imu = seen["/imu"]
    log_time, m = imu[1000]
    assert log_time == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
    assert log_time == round(flight.imu.t[1000] * 1e9)
    # FLU: x forward, y left, z up; a level vehicle reads about +g on z
    frd = flight.imu.accel_b[1000]
    assert (m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) == (
        frd[0],
        -frd[1],
        -frd[2],
    )
    assert m.linear_acceleration.z > 9.0 and m.orientation_covariance[0] == -1.0
    # GNSS: degrees, ellipsoidal altitude, NO_FIX and NaN inside the first outage (22-55 s)
    fixes = {round(t / 1e6): msg for t, msg in seen["/gnss/fix"]}
    assert fixes[21900].status.status == 0 and fixes[22000].status.status == -1
    assert np.isnan(fixes[22000].latitude)
    k = 219
    assert fixes[21900].latitude == np.degrees(flight.gnss.lat[k])
    vel = {round(t / 1e6): msg for t, msg in seen["/gnss/vel"]}
    assert vel[21900].twist.linear.x == flight.gnss.velocity_n[k, 1]  # east
    att = seen["/truth/attitude"][100][1].quaternion
    q = quat_enu_flu_from_quat_nb(flight.truth.quat_nb[100])
    assert abs(abs(np.dot([att.w, att.x, att.y, att.z], q)) - 1) < 1e-12
    errs = seen["/truth/sensor_errors"][0][1]
    assert list(errs.name)[:3] == ["accel_bias_x", "accel_bias_y", "accel_bias_z"]
    assert errs.position[1] == -flight.sensor_errors.accel_bias_b[0, 1]  # FLU y = -FRD y
    p = seen["/baro"][5][1]
    assert p.fluid_pressure == flight.baro.pressure_pa[5]
    assert p.variance == pytest.approx((10.0 / atmosphere.altitude_per_pascal(30.0)) ** 2, rel=0.01)


def test_mcap_mag_round_trips_and_reads_with_the_mcap_library(flight, tmp_path):
    assert flight.mag is not None  # the vn100 spec has a magnetometer
    path = tmp_path / "mag.mcap"
    write_mcap(path, flight, {"mag_t2": (0.2e-6) ** 2})
    back = read_mcap(path)
    np.testing.assert_array_equal(back.mag.t, flight.mag.t)
    np.testing.assert_array_equal(back.mag.field_b, flight.mag.field_b)  # tesla, exactly
    assert back.metadata["compass_dec_deg"] == flight.metadata["compass_dec_deg"]
    assert back.metadata["mag_hard_iron_b_ut"] == flight.metadata["mag_hard_iron_b_ut"]
    # the mcap library's own reader and mcap_ros2's decoder: ROS axes (FLU) and units (T)
    with open(path, "rb") as f:
        msgs = [
            (message.log_time, decoded)
            for _, channel, message, decoded in make_reader(
                f, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages(topics=["/mag"])
            if channel.topic == "/mag"
        ]
    assert len(msgs) == flight.mag.t.size
    k = 123
    log_time, m = msgs[k]
    assert log_time == round(flight.mag.t[k] * 1e9)
    assert log_time == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
    frd = flight.mag.field_b[k]
    field = m.magnetic_field
    assert (field.x, field.y, field.z) == (frd[0], -frd[1], -frd[2])
    assert 30e-6 < np.linalg.norm(frd) < 70e-6  # the Earth's field, in tesla
    assert m.magnetic_field_covariance[0] == pytest.approx(4e-14)
    assert m.magnetic_field_covariance[1] == 0.0


def test_mcap_without_a_magnetometer_has_no_mag_topic(flight, tmp_path):
    path = tmp_path / "nomag.mcap"
    write_mcap(path, dataclasses.replace(flight, mag=None))
    with open(path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert "/mag" not in topics and "/imu" in topics
    assert read_mcap(path).mag is None


def test_tlog_round_trip_to_float32(flight, tlog_file):
    back = read_tlog(tlog_file)
    np.testing.assert_allclose(back.imu.t, flight.imu.t, atol=1e-12)
    np.testing.assert_allclose(back.imu.gyro_b, flight.imu.gyro_b, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(back.imu.accel_b, flight.imu.accel_b, rtol=1e-7, atol=1e-9)
    assert back.imu.sample_kind == "interval_average"
    # hPa in float32: 1e-7 relative, about 1 mm of altitude
    h = atmosphere.altitude_from_pressure(back.baro.pressure_pa)
    h0 = atmosphere.altitude_from_pressure(flight.baro.pressure_pa)
    assert np.max(np.abs(h - h0)) < 0.01
    g, gb = flight.gnss, back.gnss
    np.testing.assert_array_equal(gb.fix, g.fix)
    assert gb.height_datum == "msl"
    _same_nan(gb.height_m, g.height_m - UNDULATION, atol=1e-4)
    _same_nan(gb.lat, g.lat, atol=2e-9)  # degE7: 1.1 cm
    _same_nan(gb.velocity_n, g.velocity_n, atol=1e-5)
    tr, tb = flight.truth, back.truth
    np.testing.assert_allclose(tb.t, tr.t, atol=1e-9)  # placed by record time on the vehicle clock
    np.testing.assert_allclose(tb.lat, tr.lat, atol=2e-9)
    np.testing.assert_allclose(tb.height_m, tr.height_m - UNDULATION, atol=1e-4)
    np.testing.assert_allclose(tb.quat_nb, tr.quat_nb, atol=1e-6)
    e, eb = flight.sensor_errors, back.sensor_errors
    np.testing.assert_allclose(eb.gyro_drift_b, e.gyro_drift_b, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(eb.baro_dynamic_error_m, e.baro_dynamic_error_m, atol=1e-6)
    assert back.metadata["seed"] == "3" and back.metadata["geoid_undulation_m"] == "17.000"


def test_tlog_reads_with_pymavlink(flight, tlog_file):
    conn = mavutil.mavlink_connection(str(tlog_file), dialect="ardupilotmega")
    counts: dict[str, int] = {}
    first: dict[str, object] = {}
    while (msg := conn.recv_match(blocking=False)) is not None:
        kind = msg.get_type()
        assert kind != "BAD_DATA"
        counts[kind] = counts.get(kind, 0) + 1
        first.setdefault(kind, msg)
        if kind == "HIGHRES_IMU" and counts[kind] == 400:
            assert msg.time_usec == 1_000_000
            assert msg._timestamp == pytest.approx(EPOCH_BASE_US / 1e6 + 1.0)
            assert msg.xacc == pytest.approx(flight.imu.accel_b[399, 0], rel=1e-6)
    assert counts["HIGHRES_IMU"] == flight.imu.t.size
    assert counts["SCALED_PRESSURE"] == flight.baro.t.size
    assert counts["GPS_INPUT"] == counts["GPS_RAW_INT"] == flight.gnss.t.size
    assert counts["SIM_STATE"] == flight.truth.t.size
    assert counts["DEBUG_VECT"] == 5 * flight.sensor_errors.t.size
    assert counts["HEARTBEAT"] == counts["SYSTEM_TIME"] == 61
    hb = first["HEARTBEAT"]
    assert hb.type == mavutil.mavlink.MAV_TYPE_FIXED_WING
    gps = first["GPS_RAW_INT"]
    assert gps.fix_type == 3 and gps.alt == round((flight.gnss.height_m[0] - UNDULATION) * 1e3)


def test_same_seed_same_values_and_different_seed_differs(tmp_path):
    scen, spec = load_scenario("paper"), load_spec("vn100")
    logs = []
    for seed, name in ((5, "a"), (5, "b"), (6, "c")):
        flight = simulate(scen, spec, SimulationConfig(seed=seed, duration_s=10.0))
        write_mcap(tmp_path / f"{name}.mcap", flight)
        logs.append(read_mcap(tmp_path / f"{name}.mcap"))
    a, b, c = logs
    np.testing.assert_allclose(a.imu.accel_b, b.imu.accel_b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.gnss.lat, b.gnss.lat, rtol=1e-14)
    np.testing.assert_allclose(a.baro.pressure_pa, b.baro.pressure_pa, rtol=1e-14)
    assert np.max(np.abs(a.imu.accel_b - c.imu.accel_b)) > 1e-3
