"""Reading real DataFlash logs, ArduPilot 3.1 to 4.5: the streams and rates their README states,
SI units in FRD / NED, one boot clock across messages."""

import warnings

import numpy as np
import pytest

from replay.formats.common import ReadOptions
from replay.logs import describe, read_log
from replay.rotation import euler_from_quat
from replay.timebase import interp_columns, interp_quaternions

# file -> expected rates (Hz) of the streams ../shared/realdata/README.md describes
EXPECTED = {
    "plane40_box_pilot.BIN": {"imu": 50, "baro": 10, "gnss": 5, "reference": 25},
    "copter313_2014-10-18_20-04-24.bin": {"imu": 50, "gnss": 5, "reference": 10},
    "copter36_chibios.bin": {"imu": 25, "baro": 10, "gnss": 5, "reference": 10},  # ATT (DCM)
    "copter344_mechanical_failure.bin": {"imu": 25, "baro": 10, "gnss": 5, "reference": 10},
    "sitl_copter_loiter.BIN": {"imu": 25, "baro": 10, "gnss": 5, "reference": 10, "truth": 10},
    "sitl_plane_soaring.bin": {"imu": 50, "baro": 10, "gnss": 5, "truth": 25},
}
FIRMWARE = {
    "plane40_box_pilot.BIN": "ArduPlane V4.0.8",
    "copter313_2014-10-18_20-04-24.bin": "ArduCopter V3.1.3",
    "copter36_chibios.bin": "ArduCopter V3.6",
    "copter344_mechanical_failure.bin": "V3.4.4",
    "sitl_copter_loiter.BIN": "ArduCopter V4.5.0",
    "sitl_plane_soaring.bin": "ArduPlane V4.4.3",
}


@pytest.fixture(scope="module")
def logs(realdata):
    return {name: read_log(realdata / name) for name in EXPECTED}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_streams_and_rates_as_the_readme_says(logs, name):
    info = describe(logs[name])
    for stream, rate in EXPECTED[name].items():
        assert stream in info["streams"], stream
        assert info["streams"][stream]["rate_hz"] == pytest.approx(rate, rel=0.03), stream
    assert FIRMWARE[name] in info["firmware"]
    assert info["replayable"]


@pytest.mark.parametrize("name", list(EXPECTED))
def test_si_units_frd_and_one_clock(logs, name):
    log = logs[name]
    accel = np.linalg.norm(log.imu.accel_b, axis=1)
    assert 9.0 < np.median(accel) < 10.8  # m/s^2
    assert np.median(log.imu.accel_b[:, 2]) < -5.0  # FRD
    assert np.percentile(np.abs(log.imu.gyro_b), 90) < 3.0  # rad/s, not deg/s
    if log.baro.pressure_pa is not None:
        assert 8.0e4 < np.median(log.baro.pressure_pa) < 1.06e5
    fix = log.gnss.fix >= 3
    # GNSS on the same clock as the IMU (3.1: GPS.T, not GPS.TimeMS, the GPS time of week)
    assert log.imu.t[0] - 5 < log.gnss.t[fix][0] and log.gnss.t[-1] < log.imu.t[-1] + 5
    if log.mag is not None:
        assert 1e-5 < np.median(np.linalg.norm(log.mag.field_b, axis=1)) < 1.5e-4  # tesla


@pytest.mark.parametrize(
    "name",
    [n for n in EXPECTED if n not in ("copter313_2014-10-18_20-04-24.bin", "copter36_chibios.bin")],
)
def test_gnss_agrees_with_the_autopilot_estimate(logs, name):
    """The GNSS fixes and the EKF position (POS) on one clock, same datum: metres apart."""
    log = logs[name]
    ref = log.reference if log.reference is not None else log.truth
    fix = log.gnss.fix >= 3
    geo = interp_columns(
        log.gnss.t[fix], ref.t, np.column_stack([ref.lat, ref.lon, ref.height_m]), 1.0
    )
    ok = np.isfinite(geo[:, 0])
    assert ok.sum() > 100
    dn = (log.gnss.lat[fix][ok] - geo[ok, 0]) * 6.37e6
    de = (log.gnss.lon[fix][ok] - geo[ok, 1]) * 6.37e6 * np.cos(geo[ok, 0])
    assert np.median(np.hypot(dn, de)) < 10.0
    offset = np.median(log.gnss.height_m[fix][ok] - geo[ok, 2])
    assert abs(offset) < 10.0 and log.metadata["reference_height_datum"] == "msl"
    # GNSS velocity (course and speed) against the EKF's NED velocity
    if np.isfinite(ref.velocity_n).any():
        v = interp_columns(log.gnss.t[fix], ref.t, ref.velocity_n, 1.0)[ok]
        dv = np.linalg.norm(log.gnss.velocity_n[fix][ok] - v, axis=1)
        assert np.nanmedian(dv) < 1.0


def test_no_baro_message_falls_back_to_ctun(logs):
    log = logs["copter313_2014-10-18_20-04-24.bin"]
    assert log.metadata["selected"]["baro"].startswith("CTUN.BarAlt")
    assert log.baro.pressure_pa is None and log.baro.altitude_datum == "arming"
    assert log.reference.t.size and np.isnan(log.reference.lat).all()  # ATT only: no EKF, no POS


def test_instances_and_cores(realdata, logs):
    loiter = logs["sitl_copter_loiter.BIN"]
    assert loiter.metadata["selected"]["reference"].startswith("XKF1 C=0")
    other = read_log(realdata / "sitl_copter_loiter.BIN", ReadOptions(imu=1, ekf_core=1))
    assert other.metadata["selected"]["imu"] == "IMU I=1"
    assert other.metadata["selected"]["reference"].startswith("XKF1 C=1")
    old = read_log(realdata / "copter36_chibios.bin", ReadOptions(imu=1))
    assert old.metadata["selected"]["imu"] == "IMU2"
    np.testing.assert_allclose(np.median(np.linalg.norm(old.imu.accel_b, axis=1)), 9.8, atol=0.6)


def test_sitl_truth_matches_its_reference(logs):
    soar = logs["sitl_plane_soaring.bin"]
    assert "AHRS_EKF_TYPE=10" in soar.metadata["selected"]["reference"]
    q = interp_quaternions(soar.truth.t, soar.reference.t, soar.reference.quat_nb, 0.5)
    ok = np.isfinite(q[:, 0])
    dot = np.abs(np.sum(q[ok] * soar.truth.quat_nb[ok], axis=1))
    assert np.median(np.degrees(2 * np.arccos(np.clip(dot, 0, 1)))) < 0.5
    # violent flight, as the README says: beyond 170 deg of roll
    roll = np.degrees(euler_from_quat(soar.truth.quat_nb)[0])
    assert np.abs(roll).max() > 170.0
    loiter = logs["sitl_copter_loiter.BIN"]
    assert np.isfinite(loiter.truth.velocity_n).mean() > 0.9  # SIM2 velocity merged onto SIM


def test_receiver_latency_from_parameters(logs):
    log = logs["copter344_mechanical_failure.bin"]
    assert log.gnss.latency_s == pytest.approx(0.22)  # EK2_GPS_DELAY = 220 ms
    assert log.metadata["gnss_latency_source"] == "parameter EK2_GPS_DELAY"
    # GPS_DELAY_MS = 0 means "the driver's default", which the log does not state
    assert logs["sitl_copter_loiter.BIN"].gnss.latency_s is None


def test_plane40_no_fix_first(logs):
    log = logs["plane40_box_pilot.BIN"]
    fix = log.gnss.fix >= 3
    assert not fix[0] and log.gnss.t[fix][0] - log.gnss.t[0] > 15.0
    assert np.isnan(log.gnss.lat[~fix]).all()


# the autopilot's estimate as a reference (issue 12): valid where it is used, trim put back, datum
# stated; what each log holds was read off its XKF4/NKF4 SS bits and MSG lines by hand
VALID_FROM = {  # file -> (attitude from, position from) s, NaN: never
    "plane40_box_pilot.BIN": (28.75, 58.47),  # "EKF3 IMU0 tilt alignment complete" 28.73 s
    "copter36_chibios.bin": (16.74, np.nan),  # NKF4 in constant-position mode throughout
    "copter313_2014-10-18_20-04-24.bin": (312.99, np.nan),  # DCM ATT, no position
    "copter344_mechanical_failure.bin": (224.69, 224.69),  # the log starts in flight
    "sitl_copter_loiter.BIN": (195.69, 195.69),
    "sitl_plane_soaring.bin": (2.80, 2.80),  # AHRS_EKF_TYPE=10: the simulator's state
}
DATUM = {
    "plane40_box_pilot.BIN": "msl",
    "copter36_chibios.bin": "relative",
    "copter313_2014-10-18_20-04-24.bin": "unknown",
    "copter344_mechanical_failure.bin": "msl",
    "sitl_copter_loiter.BIN": "msl",
    "sitl_plane_soaring.bin": "msl",
}


@pytest.mark.parametrize("name", list(VALID_FROM))
def test_reference_valid_span_and_blanking(logs, name):
    """metadata["reference_valid"] gives the spans; the samples before them are NaN."""
    log = logs[name]
    valid = log.metadata["reference_valid"]
    t_att, t_pos = VALID_FROM[name]
    np.testing.assert_allclose(valid["attitude_from_s"], t_att, atol=0.01)
    np.testing.assert_allclose(valid["position_from_s"], t_pos, atol=0.01)
    assert valid["how"]
    t_att, t_pos = valid["attitude_from_s"], valid["position_from_s"]
    ref = log.reference
    att = np.isfinite(ref.quat_nb).all(axis=1)
    assert not att[ref.t < t_att].any() and att[ref.t >= t_att].mean() > 0.99
    pos = np.isfinite(ref.lat) | np.isfinite(ref.velocity_n).any(axis=1)
    if np.isnan(t_pos):
        assert not pos.any()
    else:
        assert not pos[ref.t < t_pos].any() and pos[ref.t >= t_pos].mean() > 0.99


def test_plane40_unaligned_xkf1_is_blanked(logs):
    """Plane 4.0's XKF1 before alignment: yaw 0 and roll / pitch frozen; none of it is kept."""
    ref = logs["plane40_box_pilot.BIN"].reference
    kept = np.isfinite(ref.quat_nb[:, 0])
    assert ref.t[kept][0] > 28.7  # the XKF1 samples from 5.7 s on are frozen until 25.7 s
    _, pitch, yaw = (np.degrees(a) for a in euler_from_quat(ref.quat_nb[kept][:50]))
    assert not np.any((np.abs(yaw) < 0.01) & (np.abs(pitch) < 0.01))
    assert "XKF4.SS" in logs["plane40_box_pilot.BIN"].metadata["reference_valid"]["how"]


@pytest.mark.parametrize("name", list(DATUM))
def test_reference_height_datum(logs, name):
    meta = logs[name].metadata
    assert meta["reference_height_datum"] == DATUM[name]
    assert meta["reference_height_note"]
    if name == "copter36_chibios.bin":  # POS.Alt relative (-1.4 to 2.8 m), GPS.Alt 12-28 m
        assert "+20.2 m" in meta["reference_height_note"]


def test_reference_trim_put_back(logs):
    """AHRS_TRIM_X/Y go back onto the logged roll / pitch: copter36's 3.4 deg of roll."""
    log = logs["copter36_chibios.bin"]
    trim = log.metadata["reference_trim_deg"]
    np.testing.assert_allclose(trim["roll_deg"], np.degrees(0.05856412276625633), rtol=1e-6)
    plane = logs["plane40_box_pilot.BIN"].metadata["reference_trim_deg"]
    np.testing.assert_allclose(plane["pitch_deg"], 3.46, atol=0.01)
    # the frozen pre-alignment pitch of XKF1 is 0 - AHRS_TRIM_Y: with the trim back, level
    # (checked on the raw message, the reference itself blanks those samples)


def test_ekf_core_missing_fails_naming_the_cores(realdata):
    from replay.formats.common import LogFormatError

    with pytest.raises(LogFormatError, match=r"EKF core 3 is not in the log.*XKF1 cores 0, 1"):
        read_log(realdata / "plane40_box_pilot.BIN", ReadOptions(ekf_core=3))
    with pytest.raises(LogFormatError, match=r"core 2 .*XKF1 cores 0, 1"):
        read_log(realdata / "sitl_copter_loiter.BIN", ReadOptions(ekf_core=2))
    second = read_log(realdata / "plane40_box_pilot.BIN", ReadOptions(ekf_core=1))
    assert second.metadata["selected"]["reference"].startswith("XKF6")
    assert "XKF9.SS" in second.metadata["reference_valid"]["how"]
    # POS is the primary core's: another core's position is its own PN/PE/PD
    assert "PN/PE/PD about the origin" in second.metadata["selected"]["reference"]


def test_an_ekf_core_named_is_taken_where_the_simulators_truth_flew(realdata):
    """sitl_plane_soaring flies on AHRS_EKF_TYPE=10 (ATT and POS are the simulator's state);
    EKF2 ran beside it. By default the reference is what it flew on; --ekf-core 0 takes NKF1,
    with its own status bits and its own PN/PE/PD (POS is not EKF2's)."""
    flown = read_log(realdata / "sitl_plane_soaring.bin")
    assert flown.metadata["selected"]["reference"].startswith("ATT + POS")
    ekf2 = read_log(realdata / "sitl_plane_soaring.bin", ReadOptions(ekf_core=0))
    assert ekf2.metadata["selected"]["reference"] == "NKF1 C=0 PN/PE/PD about the origin"
    assert "NKF4.SS" in ekf2.metadata["reference_valid"]["how"]
    # NKF1 is EKF2's: its attitude is not the simulator's
    both = np.isfinite(ekf2.reference.quat_nb[:, 0])
    assert both.any() and not np.allclose(
        ekf2.reference.quat_nb[both][-50:], flown.reference.quat_nb[-50:], atol=1e-3
    )


def test_a_sim_record_with_impossible_values_gives_no_truth():
    """A real flight has no SIM; corrupted bytes can make one record that looks like it. When
    the plausibility limits drop it, the log has no truth (it used to fail to read)."""
    from replay.formats.common import Skipped
    from replay.formats.dataflash import _truth

    dtype = [(n, "f8") for n in ("Roll", "Pitch", "Yaw", "Lat", "Lng", "Alt")]
    sim = np.zeros(1, dtype=[("TimeUS", "u8"), *dtype])
    sim["TimeUS"], sim["Lat"], sim["Lng"], sim["Alt"] = 10_000_000, 412.0, 30.0, 50.0
    skipped = Skipped()
    meta = {"selected": {}}
    assert _truth({"SIM": sim}, skipped, meta) is None
    assert skipped.as_dict()["truth"]


# --- garbled FMT messages: the type is left out, counted, never a raw error ----------------------

#: byte offset of the Columns string (char[64]) in an FMT message: header 3, Type, Length, Name 4,
#: Format 16
_FMT_COLUMNS_AT = 3 + 1 + 1 + 4 + 16


@pytest.fixture(scope="module")
def synth_bin(tmp_path_factory):
    """A synthetic ArduPilot 4.x log (all FMTs at the start) and its clean reading."""
    from replay.formats.dataflash_write import write_dataflash
    from replay.specs import load_spec
    from synth.ardupilot import ArdupilotConfig, autopilot_view
    from synth.scenario import load_scenario
    from synth.simulate import SimulationConfig, simulate

    flight = simulate(
        load_scenario("paper"),
        load_spec("mems"),
        SimulationConfig(seed=31, duration_s=20.0, truth_rate_hz=50.0),
    )
    path = tmp_path_factory.mktemp("garbled") / "clean.bin"
    write_dataflash(path, autopilot_view(flight, ArdupilotConfig(imu_rate_hz=50.0)))
    return path.read_bytes(), read_log(path)


def _fmt_of(data: bytes, name: str) -> int:
    """Offset of the FMT message that defines ``name``."""
    from replay.formats.dataflash_bulk import scan_dataflash

    fmt = scan_dataflash(data, ["FMT"]).messages["FMT"]
    return int(fmt["_offset"][np.flatnonzero(fmt["Name"] == name.encode())[0]])


def _garbled(fmt_message: bytes, how: str) -> bytes:
    """An FMT message with its column names garbled: ``"case"`` swaps the case of every letter
    (still identifiers, but not the names read), ``"bytes"`` sets the top bit of a few bytes."""
    out = bytearray(fmt_message)
    columns = out[_FMT_COLUMNS_AT:].split(b"\0", 1)[0]
    if how == "case":
        out[_FMT_COLUMNS_AT : _FMT_COLUMNS_AT + len(columns)] = columns.swapcase()
    else:
        for k in range(0, len(columns), 5):
            out[_FMT_COLUMNS_AT + k] |= 0x80
    return bytes(out)


def _read_bytes(path, data: bytes):
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return read_log(path)


@pytest.mark.parametrize("how", ["case", "bytes"])
@pytest.mark.parametrize(
    ("name", "stream"), [("GPS", "gnss"), ("BARO", "baro"), ("MAG", "mag"), ("SIM", "truth")]
)
def test_a_garbled_fmt_leaves_its_stream_out(tmp_path, synth_bin, name, stream, how):
    """Corrupted column names of one FMT (it used to fail: "no field of name Status"): that
    stream is absent, its messages are counted under the type's name, the rest is as read
    from the clean log."""
    from replay.formats.dataflash_bulk import scan_dataflash

    data, clean = synth_bin
    at = _fmt_of(data, name)
    bad = data[:at] + _garbled(data[at : at + 89], how) + data[at + 89 :]
    log = _read_bytes(tmp_path / "garbled.bin", bad)
    assert getattr(log, stream) is None and getattr(clean, stream) is not None
    file_skips = log.metadata["skipped"]["file"]
    counted = {k: v for k, v in file_skips.items() if k.startswith(f"{name} messages of a garbled")}
    assert list(counted.values()) == [scan_dataflash(data, [name]).messages[name].size], file_skips
    assert "skipped" not in clean.metadata or "file" not in clean.metadata["skipped"]
    for other in ("imu", "baro", "gnss", "mag"):
        if other != stream:
            np.testing.assert_array_equal(getattr(log, other).t, getattr(clean, other).t)


@pytest.mark.parametrize("how", ["case", "bytes"])
def test_a_garbled_imu_fmt_is_one_line_naming_the_file_and_the_type(tmp_path, synth_bin, how):
    from replay.formats.common import LogFormatError

    data, _ = synth_bin
    at = _fmt_of(data, "IMU")
    path = tmp_path / "garbled_imu.bin"
    path.write_bytes(data[:at] + _garbled(data[at : at + 89], how) + data[at + 89 :])
    with pytest.raises(LogFormatError, match="IMU messages cannot be read") as info:
        read_log(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("how", ["case", "bytes"])
def test_a_garbled_repeat_of_an_fmt_keeps_the_first(tmp_path, synth_bin, how):
    """The GPS FMT repeated mid-log with its column names garbled: the first FMT's names
    decode every GPS message, before and after the repeat, and the repeat is counted."""
    from replay.formats.dataflash_bulk import scan_dataflash

    data, clean = synth_bin
    at = _fmt_of(data, "GPS")
    gps = scan_dataflash(data, ["GPS"]).messages["GPS"]
    where = int(gps["_offset"][gps.size // 2])  # a message boundary mid-log
    bad = data[:where] + _garbled(data[at : at + 89], how) + data[where:]
    scan = scan_dataflash(bad, ["GPS"])
    assert scan.messages["GPS"].dtype == gps.dtype and scan.messages["GPS"].size == gps.size
    assert scan.n_garbled_formats == 1 and scan.n_format_errors == 0
    log = _read_bytes(tmp_path / "repeat.bin", bad)
    np.testing.assert_array_equal(log.gnss.t, clean.gnss.t)
    np.testing.assert_array_equal(log.gnss.lat, clean.gnss.lat)
    assert log.metadata["skipped"]["file"] == {"garbled FMT definitions": 1}


def test_a_garbled_instance_column_is_not_read_as_one_instance(tmp_path, synth_bin):
    """The IMU FMT's ``I`` (the instance FMTU marks) garbled into ``i``: reading every IMU
    message as instance 0 would mix the instances, so the IMU is unreadable instead."""
    from replay.formats.common import LogFormatError

    data, _ = synth_bin
    at = _fmt_of(data, "IMU")
    fmt = bytearray(data[at : at + 89])
    columns = bytes(fmt[_FMT_COLUMNS_AT:]).split(b"\0", 1)[0]
    assert columns.startswith(b"TimeUS,I,")
    fmt[_FMT_COLUMNS_AT + len("TimeUS,")] = ord("i")
    path = tmp_path / "instance.bin"
    path.write_bytes(data[:at] + bytes(fmt) + data[at + 89 :])
    with pytest.raises(LogFormatError, match=r"IMU .*instance column 'i', not 'I'"):
        read_log(path)


def test_the_flight_date_comes_from_the_receivers_week(realdata):
    """GPS week and time of week (GWk / GMS; 3.1's Week / TimeMS) date the flight for the
    magnetic model: the copter 3.1 log named 2014-10-18_20-04-24 (local time) flew on
    2014-10-19 UTC; a week of 0 (no fix yet) dates nothing."""
    from replay.formats.common import flight_date_from_gps_week

    assert flight_date_from_gps_week([0, 2232], [0, 86_400_000]) == "2022-10-17"
    assert flight_date_from_gps_week([0], [5]) == ""
    old = read_log(realdata / "copter313_2014-10-18_20-04-24.bin").metadata
    assert old["flight_date"] == "2014-10-19" and "Week / TimeMS" in old["flight_date_source"]
    plane = read_log(realdata / "plane40_box_pilot.BIN").metadata
    assert plane["flight_date"] == "2022-01-26"


def test_the_satellites_are_summarised_over_the_fixes(realdata):
    """GPS.NSats over the 3-D fixes, against pymavlink's own reading of the same messages."""
    from pymavlink import mavutil

    path = realdata / "plane40_box_pilot.BIN"
    meta = read_log(path).metadata
    conn = mavutil.mavlink_connection(str(path))
    sats = []
    while (m := conn.recv_match(type="GPS")) is not None:
        if getattr(m, "I", 0) == 0 and m.Status >= 3:
            sats.append(m.NSats)
    conn.close()
    assert meta["gnss_satellites"] == {
        "min": min(sats),
        "median": float(np.median(sats)),
        "max": max(sats),
    }
