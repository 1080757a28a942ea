"""Reading ROS 2 MCAP bags that insreplay did not write: types, topics, frames, Unix stamps."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from replay.formats import ros2_cdr
from replay.formats.common import LogFormatError, ReadOptions
from replay.formats.mcap_log import write_mcap
from replay.logs import read_log

T0_UNIX_NS = 1_700_000_000_123_000_000


def _bag(path, imu_topics=("/mavros/imu/data",), with_fix=True):
    """A bag as a ROS 2 driver stack writes it: other names, Unix stamps, FLU / ENU."""
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schemas = {
            name: w.register_msgdef(name, ros2_cdr.MSGDEFS[name])
            for name in (
                "sensor_msgs/msg/Imu",
                "sensor_msgs/msg/NavSatFix",
                "geometry_msgs/msg/TwistStamped",
                "sensor_msgs/msg/MagneticField",
            )
        }
        for k in range(200):
            stamp = T0_UNIX_NS + k * 10_000_000  # 100 Hz
            header = {
                "stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9},
                "frame_id": "base_link",
            }
            for i, topic in enumerate(imu_topics):
                w.write_message(
                    topic,
                    schemas["sensor_msgs/msg/Imu"],
                    {
                        "header": header,
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": [-1.0] + [0.0] * 8,
                        "angular_velocity": {"x": 0.01, "y": 0.02 + i, "z": 0.03},
                        "angular_velocity_covariance": [0.0] * 9,
                        "linear_acceleration": {"x": 0.1, "y": 0.2, "z": 9.81},
                        "linear_acceleration_covariance": [0.0] * 9,
                    },
                    log_time=stamp,
                    publish_time=stamp,
                )
            w.write_message(
                "/imu/mag",
                schemas["sensor_msgs/msg/MagneticField"],
                {
                    "header": header,
                    "magnetic_field": {"x": 2e-5, "y": 1e-6, "z": -4.5e-5},
                    "magnetic_field_covariance": [0.0] * 9,
                },
                log_time=stamp,
                publish_time=stamp,
            )
            if with_fix and k % 10 == 0:
                w.write_message(
                    "/fix",
                    schemas["sensor_msgs/msg/NavSatFix"],
                    {
                        "header": header,
                        "status": {"status": 0, "service": 1},
                        "latitude": 47.4 + k * 1e-6,
                        "longitude": 8.5,
                        "altitude": 500.0,
                        "position_covariance": [4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0],
                        "position_covariance_type": 2,
                    },
                    log_time=stamp,
                    publish_time=stamp,
                )
                w.write_message(
                    "/fix_velocity",
                    schemas["geometry_msgs/msg/TwistStamped"],
                    {
                        "header": header,
                        "twist": {
                            "linear": {"x": 3.0, "y": 4.0, "z": 0.5},
                            "angular": {"x": 0.0, "y": 0.0, "z": 0.0},
                        },
                    },
                    log_time=stamp,
                    publish_time=stamp,
                )
        w.finish()
    return path


def test_foreign_bag_by_message_type(tmp_path):
    log = read_log(_bag(tmp_path / "bag.mcap"))
    assert log.metadata["selected"] == {
        "imu": "/mavros/imu/data",
        "gnss": "/fix",
        "gnss_vel": "/fix_velocity",
        "mag": "/imu/mag",
    }
    np.testing.assert_allclose(log.mag.field_b[0], [2e-5, -1e-6, 4.5e-5])  # tesla, FRD
    assert "Unix time, counted from 1700000000 s" in log.metadata["clock"]
    np.testing.assert_allclose(log.imu.t[:2], [0.123, 0.133], atol=1e-9)
    # FLU -> FRD: z up becomes z down
    np.testing.assert_allclose(log.imu.accel_b[0], [0.1, -0.2, -9.81])
    np.testing.assert_allclose(log.imu.gyro_b[0], [0.01, -0.02, -0.03])
    assert log.imu.sample_kind == "point"
    # ENU -> NED velocity, ellipsoidal NavSatFix heights, sigmas from the covariance
    np.testing.assert_allclose(log.gnss.velocity_n[0], [4.0, 3.0, -0.5])
    assert log.gnss.height_datum == "ellipsoid" and log.gnss.h_acc_m[0] == 2.0
    assert log.gnss.v_acc_m[0] == 3.0 and log.gnss.t.size == 20


def test_topic_override_and_choice(tmp_path):
    path = _bag(tmp_path / "two.mcap", imu_topics=("/imu/a", "/imu/b"))
    chosen = read_log(path)
    assert chosen.metadata["selected"]["imu"] in ("/imu/a", "/imu/b")
    b = read_log(path, ReadOptions(topics={"imu": "/imu/b"}))
    assert b.metadata["selected"]["imu"] == "/imu/b"
    np.testing.assert_allclose(b.imu.gyro_b[0, 1], -1.02)
    with pytest.raises(LogFormatError, match="no topic /nope"):
        read_log(path, ReadOptions(topics={"imu": "/nope"}))
    with pytest.raises(LogFormatError, match="needs sensor_msgs/msg/Imu"):
        read_log(path, ReadOptions(topics={"imu": "/fix"}))


def test_bag_without_known_messages(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(
            cid, log_time=1, data=b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", publish_time=1
        )
        w.finish()
    with pytest.raises(LogFormatError, match="no sensor_msgs"):
        read_log(path)


def _raw_imu_bag(path, datas, stamps):
    """An MCAP of raw CDR ``sensor_msgs/msg/Imu`` messages on ``/imu``."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(
            "sensor_msgs/msg/Imu", "ros2msg", ros2_cdr.MSGDEFS["sensor_msgs/msg/Imu"].encode()
        )
        cid = w.register_channel("/imu", "cdr", sid)
        for data, stamp in zip(datas, stamps.tolist(), strict=True):
            w.add_message(cid, log_time=stamp, data=data, publish_time=stamp)
        w.finish()
    return path


def test_signalling_nan_in_a_message_is_dropped_without_a_warning(tmp_path):
    """A corrupted float that is a signalling NaN: counted as non-finite, and no numpy
    "invalid value encountered" RuntimeWarning reaches the user."""
    n = 400
    stamps = (np.arange(n) + 1) * 2_500_000  # 400 Hz, ns since boot
    gyro_x = np.full(n, 0.01)
    datas = ros2_cdr.encode(
        "sensor_msgs/msg/Imu",
        "imu_link",
        stamps,
        {
            "orientation.w": 1.0,
            "angular_velocity.x": gyro_x,
            "linear_acceleration.z": np.full(n, 9.81),
        },
    )
    value = np.float64(0.01).tobytes()
    snan = np.uint64(0x7FF0000000000001).tobytes()
    for k in (50, 51, 300):
        assert datas[k].count(value) == 1
        datas[k] = datas[k].replace(value, snan)
    path = _raw_imu_bag(tmp_path / "snan.mcap", datas, stamps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log = read_log(path)
        _ = log.imu.gyro_b * 2.0
    assert log.imu.t.size == n - 3 and np.all(np.isfinite(log.imu.gyro_b))
    assert log.metadata["skipped"]["imu"] == {"non-finite value": 3}


@pytest.fixture(scope="module")
def short_flight():
    from replay.specs import load_spec
    from synth.scenario import load_scenario
    from synth.simulate import SimulationConfig, simulate

    return simulate(
        load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=21, duration_s=3.0)
    )


def test_truth_goes_through_the_plausibility_limits(tmp_path, short_flight):
    """Impossible truth positions and velocities (corrupted records) are dropped and counted
    under "truth", as the sensors' are; the truth keeps its attitude times."""
    truth = short_flight.truth
    lat, height, vel = truth.lat.copy(), truth.height_m.copy(), truth.velocity_n.copy()
    lat[20] = 2.0  # rad: beyond the pole
    height[50] = 1e6  # m
    vel[80] = [3e4, 0.0, 0.0]  # m/s
    lat[110] += 1e-3  # a 6 km jump for one record
    bad = dataclasses.replace(truth, lat=lat, height_m=height, velocity_n=vel)
    path = tmp_path / "bad_truth.mcap"
    write_mcap(path, dataclasses.replace(short_flight, truth=bad))
    write_mcap(tmp_path / "clean.mcap", short_flight)
    clean, log = read_log(tmp_path / "clean.mcap"), read_log(path)
    assert log.metadata["skipped"]["truth"] == {
        "latitude outside -90..90 deg": 1,
        "height outside -500..20000 m": 1,
        "speed above 150 m/s": 1,
        "position jump faster than 150 m/s": 1,
    }
    assert "truth" not in clean.metadata.get("skipped", {})
    got = log.truth
    np.testing.assert_array_equal(got.t, clean.truth.t)
    assert np.abs(got.lat).max() < np.pi / 2 and got.height_m.max() < 20_000.0
    assert np.linalg.norm(got.velocity_n, axis=1).max() < 150.0
    # the dropped records are interpolated from their neighbours: metres from the clean truth
    dn = (got.lat - clean.truth.lat) * 6.4e6
    assert np.abs(dn).max() < 1.0 and np.abs(got.height_m - clean.truth.height_m).max() < 1.0
    assert np.abs(got.velocity_n - clean.truth.velocity_n).max() < 0.5
