"""The PX4 ULog reader against pyulog's own parse of the same files (pyulog is the oracle).

The real logs live in ``../shared/realdata`` (its README says what each holds); without them these
tests skip. Expected sources, rates and values are written here from the README and from pyulog,
never from the reader under test.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from replay.flightlog import FIX_3D
from replay.formats.common import LogFormatError, ReadOptions
from replay.formats.ulog import read_ulog
from replay.logs import describe, detect_format, read_log
from replay.rotation import (
    mat_from_quat,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    rotvec_from_quat,
)
from replay.timebase import interp_quaternions

pyulog = pytest.importorskip("pyulog")

FAILURE = "px4_real_quad_ekf_failure.ulg"  # PX4 1.15, new GNSS layout
PIXHAWK = "px4_real_quad_pixhawk6c.ulg"  # PX4 1.14, GPS 2 Hz, 6 EKF2 instances
IRIS = "px4_sitl_iris_box.ulg"  # PX4 1.9 SITL with ground truth
GROUND = "px4_sitl_ground.ulg"  # PX4 1.13 SITL on the ground
LOGS = (FAILURE, PIXHAWK, IRIS, GROUND)

#: stream -> (topic, value column(s) in SI as the oracle computes them) for every log
ORACLE_TOPICS = {
    "imu": "sensor_combined",
    "gnss": "vehicle_gps_position",
    "baro": "vehicle_air_data",
    "mag": "vehicle_magnetometer",
    "reference": "vehicle_attitude",
    "truth": "vehicle_attitude_groundtruth",
}
#: the rates ../shared/realdata/README.md states, Hz: (imu, gnss, baro, mag)
README_RATES = {
    FAILURE: (199, 5, 5, 2),
    PIXHAWK: (222, 2, 5, 2),
    IRIS: (201, 5, 99, 99),
}


@functools.cache
def _read(path: str):
    return read_ulog(path)


@functools.cache
def _oracle(path: str):
    return pyulog.ULog(path)


def _topic(ulog, name: str, multi_id: int = 0) -> dict[str, np.ndarray]:
    return ulog.get_dataset(name, multi_id).data


def _times(d: dict[str, np.ndarray], sample: bool = True) -> np.ndarray:
    """The oracle's times, s: timestamp_sample where every sample has one, else timestamp."""
    ts = d.get("timestamp_sample")
    if sample and ts is not None and np.all(ts > 0):
        return ts.astype(np.float64) / 1e6
    return d["timestamp"].astype(np.float64) / 1e6


def _vec(d: dict[str, np.ndarray], base: str, n: int = 3) -> np.ndarray:
    return np.column_stack([d[f"{base}[{i}]"] for i in range(n)]).astype(np.float64)


def _kept(t_ours: np.ndarray, t_oracle: np.ndarray) -> np.ndarray:
    """Indices into the oracle of the samples we kept, by time (the oracle's are unique)."""
    idx = np.searchsorted(t_oracle, t_ours)
    assert np.array_equal(t_oracle[idx], t_ours), "a time the oracle does not have"
    return idx


@pytest.mark.parametrize("name", LOGS)
def test_streams_match_pyulog_sample_for_sample(realdata: Path, name: str) -> None:
    """Every stream's count, times and values against the topic pyulog decodes: nothing lost
    that is not counted in ``skipped``, nothing rescaled wrongly."""
    path = str(realdata / name)
    log, ulog = _read(path), _oracle(path)
    skipped = log.metadata["skipped"]
    for stream, topic in ORACLE_TOPICS.items():
        ours = getattr(log, stream)
        names = {d.name for d in ulog.data_list}
        if ours is None:
            assert stream in ("truth", "reference") or topic not in names, stream
            continue
        d = _topic(ulog, topic)
        sample = stream not in ("imu", "gnss")  # sensor_combined and GNSS stamp by timestamp
        t_all = _times(d, sample)
        dropped = sum(skipped.get(stream, {}).values())
        if stream in ("reference", "truth"):  # velocity and position sources count there too
            assert ours.t.size <= t_all.size
        else:
            assert ours.t.size == t_all.size - dropped, stream
        k = _kept(ours.t, t_all)
        if stream == "imu":
            np.testing.assert_array_equal(ours.gyro_b, _vec(d, "gyro_rad")[k])
            np.testing.assert_array_equal(ours.accel_b, _vec(d, "accelerometer_m_s2")[k])
        elif stream == "baro":
            np.testing.assert_array_equal(ours.pressure_pa, d["baro_pressure_pa"][k])
        elif stream == "mag":
            np.testing.assert_allclose(ours.field_b, _vec(d, "magnetometer_ga")[k] * 1e-4)
        elif stream in ("reference", "truth"):
            q = _vec(d, "q", 4)[k]
            valid = np.isfinite(ours.quat_nb[:, 0])
            np.testing.assert_array_equal(ours.quat_nb[valid], q[valid])
        elif stream == "gnss":
            np.testing.assert_array_equal(ours.fix >= FIX_3D, d["fix_type"][k] >= 3)


@pytest.mark.parametrize("name", LOGS)
def test_rates_in_info_are_pyulogs(realdata: Path, name: str) -> None:
    """``--info`` rates (steady rate, gaps left out) match pyulog's samples over its span
    within 3 % (the 0.74 s gap at the SITL box's start makes 1.2 %), and the README's rates
    within 3 %."""
    path = str(realdata / name)
    log, ulog = _read(path), _oracle(path)
    info = describe(log)["streams"]
    for stream, topic in ORACLE_TOPICS.items():
        if stream not in info:
            continue
        t = _times(_topic(ulog, topic), stream not in ("imu", "gnss"))
        expected = (t.size - 1) / (t[-1] - t[0])
        assert info[stream]["rate_hz"] == pytest.approx(expected, rel=0.03), stream
    if name in README_RATES:
        for stream, rate in zip(("imu", "gnss", "baro", "mag"), README_RATES[name], strict=True):
            assert info[stream]["rate_hz"] == pytest.approx(rate, rel=0.03), stream


def test_gnss_layouts_decode_to_the_same_physical_values(realdata: Path) -> None:
    """Before 1.15 (``lat``/``lon`` x1e7, ``alt`` mm) and from 1.15 (``latitude_deg``,
    ``longitude_deg``, ``altitude_msl_m``): each equals pyulog's fields scaled by hand, and
    both land within 15 m of the EKF's own position (a wrong scale would not)."""
    for name, layout in ((PIXHAWK, "before 1.15"), (FAILURE, "1.15 and later")):
        path = str(realdata / name)
        log, ulog = _read(path), _oracle(path)
        assert layout in log.metadata["gnss_layout"]
        d = _topic(ulog, "vehicle_gps_position")
        k = _kept(log.gnss.t, d["timestamp"] / 1e6)
        fix = d["fix_type"][k] >= 3
        if name == PIXHAWK:
            lat, lon, alt = d["lat"] * 1e-7, d["lon"] * 1e-7, d["alt"] * 1e-3
        else:
            lat, lon, alt = d["latitude_deg"], d["longitude_deg"], d["altitude_msl_m"]
        g = log.gnss
        np.testing.assert_allclose(np.degrees(g.lat[fix]), lat[k][fix], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.degrees(g.lon[fix]), lon[k][fix], rtol=0, atol=1e-12)
        np.testing.assert_allclose(g.height_m[fix], alt[k][fix], rtol=0, atol=1e-9)
        vel = np.column_stack([d[f"vel_{a}_m_s"] for a in "ned"])[k]
        np.testing.assert_allclose(g.velocity_n[fix], vel[fix], rtol=1e-7)
        np.testing.assert_allclose(g.h_acc_m[fix], d["eph"][k][fix], rtol=1e-7)
        np.testing.assert_allclose(g.v_acc_m[fix], d["epv"][k][fix], rtol=1e-7)
        s = d["s_variance_m_s"][k][fix].astype(float)
        np.testing.assert_allclose(g.speed_acc_mps[fix], np.where(s > 0, s, np.nan), rtol=1e-7)
        ekf = _topic(ulog, "vehicle_global_position")
        t_ekf = _times(ekf)
        lat_ekf = np.interp(g.t[fix], t_ekf, ekf["lat"])
        lon_ekf = np.interp(g.t[fix], t_ekf, ekf["lon"])
        north = np.radians(np.degrees(g.lat[fix]) - lat_ekf) * 6.371e6
        east = np.radians(np.degrees(g.lon[fix]) - lon_ekf) * 6.371e6 * np.cos(g.lat[fix])
        assert np.median(np.hypot(north, east)) < 15.0, name
        assert np.median(np.abs(g.height_m[fix] - np.interp(g.t[fix], t_ekf, ekf["alt"]))) < 15.0
        assert g.height_datum == "msl"


def test_gnss_without_fix_is_no_position(realdata: Path) -> None:
    """The 1.13 SITL log's GPS has no fix for its first 9.5 s: those epochs are NaN, the fix
    type says so, and the receiver latency is EKF2_GPS_DELAY."""
    path = str(realdata / GROUND)
    log, ulog = _read(path), _oracle(path)
    d = _topic(ulog, "vehicle_gps_position")
    no_fix = d["fix_type"] < 3
    assert no_fix.sum() > 100
    assert np.isnan(log.gnss.lat[no_fix]).all() and np.isfinite(log.gnss.lat[~no_fix]).all()
    assert (log.gnss.fix[d["fix_type"] <= 1] == 1).all()
    assert log.gnss.latency_s == pytest.approx(ulog.initial_parameters["EKF2_GPS_DELAY"] / 1e3)


def test_sitl_gyro_integrates_to_the_truth_attitude(realdata: Path) -> None:
    """On the 1.9 SITL box, the gyro integrated over 3 s windows of the flight turns the body as
    the ground truth does, within 0.3 deg (measured 0.07-0.16 deg), once the gyro's constant
    bias (the simulator's turn-on bias, ~0.34 deg/s, taken from 5-30 s on the ground) is out.
    A wrong frame, sign or unit would miss by the 25-45 deg the windows turn."""
    log = _read(str(realdata / IRIS))
    imu, truth = log.imu, log.truth
    still = (imu.t > 5.0) & (imu.t < 30.0)
    bias = imu.gyro_b[still].mean(axis=0)
    assert np.degrees(np.linalg.norm(bias)) < 1.0
    turns = []
    for t0 in np.arange(34.0, 58.0, 3.0):
        sel = (imu.t > t0) & (imu.t <= t0 + 3.0)
        t = imu.t[sel]
        dt = np.diff(np.concatenate([[t0], t]))  # interval averages: each over (t[k-1], t[k]]
        q = np.array([1.0, 0.0, 0.0, 0.0])
        for dq in quat_from_rotvec((imu.gyro_b[sel] - bias) * dt[:, None]):
            q = quat_multiply(q, dq)
        q0, q1 = interp_quaternions(np.array([t0, t[-1]]), truth.t, truth.quat_nb)
        q_true = quat_multiply(quat_conjugate(q0), q1)  # the body's turn, in body axes
        err = np.degrees(np.linalg.norm(rotvec_from_quat(quat_multiply(quat_conjugate(q_true), q))))
        turns.append(np.degrees(np.linalg.norm(rotvec_from_quat(q_true))))
        assert err < 0.3, f"{t0:.0f} s: {err:.3f} deg"
    assert max(turns) > 25.0  # the windows do turn


def test_sitl_accelerometer_reads_minus_g_down_at_rest(realdata: Path) -> None:
    """Specific force on the ground, turned to NED by the truth: (0, 0, -g) within 0.5 m/s^2."""
    log = _read(str(realdata / IRIS))
    still = (log.imu.t > 5.0) & (log.imu.t < 30.0)
    q = interp_quaternions(log.imu.t[still], log.truth.t, log.truth.quat_nb)
    f_n = np.einsum("nij,nj->ni", mat_from_quat(q), log.imu.accel_b[still]).mean(axis=0)
    np.testing.assert_allclose(f_n, [0.0, 0.0, -9.8], atol=0.5)


def test_reference_blanked_before_the_ekf_uses_gnss(realdata: Path) -> None:
    """On the SITL box EKF2 is aligned at 1.93 s and uses GPS from the first estimator_status
    with control_mode_flags bit 2 (pyulog: 11.34 s): position is NaN before, there after."""
    path = str(realdata / IRIS)
    log, ulog = _read(path), _oracle(path)
    es = _topic(ulog, "estimator_status")
    gps = (es["control_mode_flags"] & 0b111) == 0b111
    t_gps = es["timestamp"][np.argmax(gps)] / 1e6
    valid = log.metadata["reference_valid"]
    assert valid["position_from_s"] == pytest.approx(t_gps)
    ref = log.reference
    assert np.isnan(ref.lat[ref.t < t_gps]).all() and np.isnan(ref.velocity_n[ref.t < t_gps]).all()
    after = ref.t > t_gps + 0.5
    assert np.isfinite(ref.lat[after]).mean() > 0.99
    assert np.isfinite(ref.quat_nb[:, 0]).all()  # aligned before its first logged attitude
    assert log.metadata["reference_height_datum"] == "msl"
    assert "control_mode_flags" in valid["how"]


def test_reference_blanked_while_the_quaternion_is_identity(realdata: Path, tmp_path: Path) -> None:
    """A copy of the SITL box whose first 40 vehicle_attitude samples are the identity (as an
    EKF logs before it initialises), written by pyulog: those samples are NaN."""
    keep = ["vehicle_attitude", "estimator_status", "sensor_combined", "vehicle_gps_position"]
    ulog = pyulog.ULog(str(realdata / IRIS), keep)
    att = ulog.get_dataset("vehicle_attitude").data
    for i, v in enumerate((1.0, 0.0, 0.0, 0.0)):
        att[f"q[{i}]"][:40] = v
    out = tmp_path / "identity.ulg"
    ulog.write_ulog(str(out))
    log = read_ulog(out)
    t_first = att["timestamp"][40] / 1e6
    assert log.metadata["reference_valid"]["attitude_from_s"] == pytest.approx(t_first)
    assert np.isnan(log.reference.quat_nb[log.reference.t < t_first]).all()
    assert np.isfinite(log.reference.quat_nb[log.reference.t >= t_first]).all()
    assert "identity in its first 40 samples" in log.metadata["reference_valid"]["how"]


def test_truth_height_datum_is_stated(realdata: Path) -> None:
    """The 1.9 SITL truth: global altitude on MSL, within 0.5 m of the GNSS on the ground; its
    local z (+0.73 m on the ground) is named and not used. The 1.13 SITL log's truth topics
    hold no state (identity, altitude 0): no truth, and the metadata says why."""
    log = _read(str(realdata / IRIS))
    meta = log.metadata
    assert meta["truth_height_datum"] == "msl"
    assert abs(meta["truth_height_offset_m"]) < 0.5
    assert "+0.73 m" in meta["truth_height_note"]
    ground = log.truth.t < 30.0
    assert np.nanmedian(log.truth.height_m[ground]) == pytest.approx(488.1, abs=0.3)
    empty = _read(str(realdata / GROUND))
    assert empty.truth is None
    assert "identity quaternion throughout" in empty.metadata["truth_note"]


def test_parameters_dropouts_and_firmware(realdata: Path) -> None:
    """SDLOG_PROFILE, EKF2_GPS_DELAY and the EKF2 noise figures into ``params``; the logger's
    dropouts counted as pyulog counts them; the version from ``ver_sw_release``."""
    for name, firmware in ((FAILURE, "PX4 1.15.0 beta"), (PIXHAWK, "PX4 1.14.0 beta")):
        path = str(realdata / name)
        log, ulog = _read(path), _oracle(path)
        params = log.metadata["params"]
        for key in ("SDLOG_PROFILE", "EKF2_GPS_DELAY", "EKF2_GYR_NOISE", "EKF2_ACC_NOISE"):
            assert params[key] == pytest.approx(ulog.initial_parameters[key])
        assert log.metadata["logger_dropouts"]["count"] == len(ulog.dropouts)
        assert log.metadata["firmware"] == firmware
        assert log.metadata["vehicle"] == "copter"


def test_dropouts_go_into_the_skipped_summary(realdata: Path, tmp_path: Path) -> None:
    """Two logger dropouts written into a copy by pyulog: counted, with their duration."""
    ulog = pyulog.ULog(str(realdata / GROUND), ["sensor_combined", "vehicle_gps_position"])
    for stamp, ms in ((2_000_000, 30), (5_000_000, 120)):
        drop = object.__new__(pyulog.ULog.MessageDropout)
        drop.timestamp, drop.duration = stamp, ms
        ulog.dropouts.append(drop)
    out = tmp_path / "dropouts.ulg"
    ulog.write_ulog(str(out))
    log = read_ulog(out)
    assert log.metadata["skipped"]["file"]["logger dropouts"] == 2
    assert log.metadata["logger_dropouts"]["total_s"] == pytest.approx(0.15)
    assert log.metadata["logger_dropouts"]["longest_s"] == pytest.approx(0.12)


def test_ekf_instance_option(realdata: Path) -> None:
    """``ekf_core`` k takes EKF2 instance k's estimator_* topics; one the log lacks is a
    one-line error naming the instances there are."""
    path = realdata / PIXHAWK
    log = read_ulog(path, ReadOptions(ekf_core=1))
    assert "estimator_attitude[1]" in log.metadata["selected"]["reference"]
    d = _topic(_oracle(str(path)), "estimator_attitude", 1)
    assert log.reference.t.size == d["timestamp"].size
    with pytest.raises(LogFormatError, match=r"EKF core 7 is not in the log.*0, 1, 2, 3, 4, 5"):
        read_ulog(path, ReadOptions(ekf_core=7))


def test_truncated_copy_reads_with_the_cut_counted(realdata: Path, tmp_path: Path) -> None:
    """A copy cut in the middle of its data: read, the cut message counted, every stream as
    pyulog reads the same cut file."""
    data = (realdata / IRIS).read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: int(len(data) * 0.6) + 1])
    log = read_ulog(cut)
    assert log.metadata["skipped"]["file"]["truncated message at the end"] == 1
    oracle = pyulog.ULog(str(cut), ["sensor_combined"])
    n = oracle.get_dataset("sensor_combined").data["timestamp"].size
    assert log.imu.t.size == n - sum(log.metadata["skipped"].get("imu", {}).values())
    assert log.imu.t[-1] < 45.0
    whole = _read(str(realdata / IRIS))
    assert "truncated message at the end" not in whole.metadata["skipped"].get("file", {})


@pytest.mark.parametrize("size", [0, 10, 3000])
def test_cut_in_its_header_or_definitions_is_a_one_line_error(
    realdata: Path, tmp_path: Path, size: int
) -> None:
    data = (realdata / IRIS).read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:size])
    with pytest.raises(LogFormatError) as err:
        read_log(cut)
    text = str(err.value)
    assert "\n" not in text and str(cut) in text


def test_not_a_ulog_with_ulg_suffix(tmp_path: Path) -> None:
    """Detected by its suffix, refused by the reader in one line naming the file."""
    bad = tmp_path / "flight.ulg"
    bad.write_bytes(b"this is a text file, not a log\n" * 20)
    assert detect_format(bad) == "ulog"
    with pytest.raises(LogFormatError, match=r"flight\.ulg: not a ULog file") as err:
        read_log(bad)
    assert "\n" not in str(err.value)


def test_ulog_detected_by_its_magic_whatever_its_name(realdata: Path, tmp_path: Path) -> None:
    renamed = tmp_path / "flight.bin"
    renamed.write_bytes((realdata / GROUND).read_bytes())
    assert detect_format(renamed) == "ulog"
    assert read_log(renamed).imu is not None


def test_no_mapped_topics_is_an_error(realdata: Path, tmp_path: Path) -> None:
    """A ULog holding only topics this reader does not map: one line saying what it has."""
    ulog = pyulog.ULog(str(realdata / GROUND), ["vehicle_attitude_setpoint"])
    out = tmp_path / "setpoints.ulg"
    ulog.write_ulog(str(out))
    with pytest.raises(LogFormatError, match="without data messages of the topics") as err:
        read_ulog(out)
    assert "\n" not in str(err.value)


def test_full_rate_vehicle_imu_is_read_as_increments(realdata: Path, tmp_path: Path) -> None:
    """A copy of the 1.13 SITL log whose vehicle_imu[1] is logged at the sensor_combined rate
    (made from sensor_combined: delta = average x integral dt) and whose EKF uses that IMU's
    device: the reader takes vehicle_imu[1] and gives delta / dt, interval averages."""
    topics = ["sensor_combined", "vehicle_imu", "estimator_status"]
    ulog = pyulog.ULog(str(realdata / GROUND), topics)
    sc = ulog.get_dataset("sensor_combined").data
    vi = ulog.get_dataset("vehicle_imu", 1).data
    n = sc["timestamp"].size
    for key in list(vi):
        vi[key] = np.repeat(vi[key][:1], n)
    vi["timestamp"] = sc["timestamp"].copy()
    vi["timestamp_sample"] = sc["timestamp"].copy()
    vi["delta_angle_dt"] = sc["gyro_integral_dt"].astype(vi["delta_angle_dt"].dtype)
    vi["delta_velocity_dt"] = sc["accelerometer_integral_dt"].astype(vi["delta_velocity_dt"].dtype)
    for i in range(3):
        vi[f"delta_angle[{i}]"] = (sc[f"gyro_rad[{i}]"] * sc["gyro_integral_dt"] / 1e6).astype(
            np.float32
        )
        dv = sc[f"accelerometer_m_s2[{i}]"] * sc["accelerometer_integral_dt"] / 1e6
        vi[f"delta_velocity[{i}]"] = dv.astype(np.float32)
    es = ulog.get_dataset("estimator_status").data
    es["gyro_device_id"][:] = vi["gyro_device_id"][0]
    out = tmp_path / "full_rate_imu.ulg"
    ulog.write_ulog(str(out))
    log = read_ulog(out)
    assert log.metadata["selected"]["imu"].startswith("vehicle_imu[1]")
    assert log.imu.sample_kind == "interval_average"
    assert log.imu.t.size == n
    np.testing.assert_allclose(log.imu.gyro_b, _vec(sc, "gyro_rad"), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(log.imu.accel_b, _vec(sc, "accelerometer_m_s2"), rtol=1e-5)


def test_a_velocity_never_marked_valid_is_used_when_it_agrees_with_the_fixes(realdata: Path):
    """PX4 1.9's SITL never sets vel_ned_valid, yet its velocities are right: they agree with
    the fixes' own displacement (0.06 m/s RMS), so they are used, and the metadata says so;
    against the truth, 0.05-0.08 m/s per axis with the receiver's delay taken out."""
    from replay.flightlog import NavStream
    from replay.metrics import state_errors
    from replay.pipeline import choose_reference

    log = _read(str(realdata / IRIS))
    assert "vel_ned_valid is 0 on every fix" in log.metadata["gnss_velocity_note"]
    assert "used" in log.metadata["gnss_velocity_note"]
    g = log.gnss
    fixed = g.fix >= FIX_3D
    assert np.isfinite(g.velocity_n[fixed]).all()
    truth = choose_reference(log, "truth").nav
    raw = NavStream(
        g.t - g.latency_s,
        g.lat,
        g.lon,
        g.height_m,
        g.velocity_n,
        np.full((g.t.size, 4), np.nan),
        height_datum=truth.height_datum,
    )
    e = state_errors(raw, truth)
    assert np.all(np.sqrt(np.nanmean(e.velocity_n**2, axis=0)) < 0.15)


def test_the_flight_date_comes_from_the_receivers_utc(realdata: Path) -> None:
    """time_utc_usec of the fixes dates the flight for the magnetic model; PX4 1.9's SITL
    logs 0 there, and gets no date."""
    from replay.formats.common import flight_date_from_unix_us

    assert flight_date_from_unix_us([0.0, 1_700_000_000e6]) == "2023-11-14"
    real = _read(str(realdata / "px4_real_quad_pixhawk6c.ulg")).metadata
    assert real["flight_date"] == "2023-06-26" and "time_utc_usec" in real["flight_date_source"]
    assert "flight_date" not in _read(str(realdata / IRIS)).metadata


def test_accelerometer_clipping_is_read_per_sample(realdata: Path) -> None:
    """sensor_combined's accelerometer_clipping bits mark the samples (the failing quad clips
    in its 3.5-4.6 g manoeuvres from 71.9 s); the replay's notes say so."""
    import pyulog

    path = str(realdata / "px4_real_quad_ekf_failure.ulg")
    log = _read(path)
    sc = pyulog.ULog(path, ["sensor_combined"]).data_list[0].data
    assert log.imu.clipped is not None
    dropped = sum(log.metadata["skipped"]["imu"].values())  # beyond 2000 deg/s, 16 g
    assert 0 <= int((sc["accelerometer_clipping"] != 0).sum()) - log.imu.clipped.sum() <= dropped
    assert 70.0 < log.imu.t[log.imu.clipped][0] < 73.0
    assert (
        _read(str(realdata / IRIS)).imu.clipped is None
        or not _read(str(realdata / IRIS)).imu.clipped.any()
    )
