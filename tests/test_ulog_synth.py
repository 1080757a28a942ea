"""Synthetic PX4 ULog (issue 13, item 3): ``inssynth --format ulg`` against pyulog, our reader,
the exact truth, and the replay of the same flight written as MCAP.

One 40 s paper flight with the ``mems`` spec (IMU 400 Hz, baro 10 Hz, GNSS 5 Hz, magnetometer
50 Hz), seed 11, truth at 50 Hz; the estimate is the ArduPilot view's (aligned at 10 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from golden_figures import ABSOLUTE, RELATIVE, _unit

from replay.flightlog import FIX_3D
from replay.formats.mcap_log import read_mcap, write_mcap
from replay.formats.ulog import SWITCH_BLANK_S, parse_ulog, read_ulog
from replay.formats.ulog_write import (
    INFO_PREFIX,
    Px4LogConfig,
    UlogFormat,
    UlogTopic,
    encode_ulog,
    px4_log,
    synth_metadata,
    write_ulog_px4,
)
from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log
from replay.specs import load_spec
from synth.cli import main as inssynth
from synth.cli import px4_estimate
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SEED, DURATION_S = 11, 40.0
F32 = np.finfo(np.float32).eps


@pytest.fixture(scope="module")
def flight():
    return simulate(
        load_scenario("paper"),
        load_spec("mems"),
        SimulationConfig(seed=SEED, duration_s=DURATION_S, truth_rate_hz=50.0),
    )


@pytest.fixture(scope="module")
def estimate(flight):
    return px4_estimate(flight)


@pytest.fixture(scope="module")
def ulg(flight, estimate, tmp_path_factory):
    path = tmp_path_factory.mktemp("ulog") / "f.ulg"
    write_ulog_px4(path, flight, *estimate)
    return path


def _undulation(flight) -> float:
    return float(flight.metadata["geoid_undulation_m"])


@pytest.mark.parametrize("version", ["1.15", "1.14"])
def test_pyulog_reads_every_field_as_written(flight, estimate, tmp_path, version):
    """pyulog (the oracle) reads back every topic, field, info and parameter exactly as the
    writer cast them to their field types, with no corruption and the formats as defined."""
    log = px4_log(flight, *estimate, Px4LogConfig(version=version, vehicle_imu_rate_hz=50.0))
    data, n_messages = encode_ulog(log)
    path = tmp_path / "f.ulg"
    path.write_bytes(data)
    ulog, cut_off = parse_ulog(path, None)
    assert not cut_off and not ulog.file_corruption and not ulog.dropouts
    assert ulog.start_timestamp == log.start_us
    got = {(d.name, d.multi_id): d for d in ulog.data_list}
    assert set(got) == {(tp.name, tp.multi_id) for tp in log.topics}
    # header, B, F, I, P and A, D: every message counted
    n_data = sum(tp.size for tp in log.topics)
    assert n_messages == 2 + len(got) + len(log.info) + len(log.params) + len(got) + n_data - 1
    for tp in log.topics:
        fmt = log.formats[tp.name]
        assert ulog.message_formats[tp.name].fields == list(fmt.fields)  # padding included
        d = got[tp.name, tp.multi_id].data
        assert {f.field_name for f in got[tp.name, 0].field_data} == {
            f"{n}[{i}]" if k else n for t, k, n in fmt.data_fields for i in range(max(k, 1))
        }
        dtype = fmt.dtype
        for name, values in tp.columns.items():
            want = np.asarray(values)
            if want.dtype.kind == "f" and dtype[name].base.kind in "iu":
                want = np.round(want)
            want = want.astype(dtype[name].base)
            if want.ndim == 1:
                np.testing.assert_array_equal(d[name], want, err_msg=f"{tp.name}.{name}")
            else:
                for i in range(want.shape[1]):
                    np.testing.assert_array_equal(
                        d[f"{name}[{i}]"], want[:, i], err_msg=f"{tp.name}.{name}[{i}]"
                    )
        # fields not given are 0, besides the ones set here
        unset = [n for _, _, n in fmt.data_fields if n not in tp.columns]
        for name in unset:
            cols = [c for c in d if c == name or c.startswith(name + "[")]
            assert all(not np.any(d[c]) for c in cols), f"{tp.name}.{name} not 0"
    assert ulog.msg_info_dict == dict(log.info)
    for k, v in log.params.items():
        assert ulog.initial_parameters[k] == pytest.approx(v, rel=F32), k
        assert isinstance(ulog.initial_parameters[k], type(v)), k


def test_our_reader_gives_the_flights_streams_at_its_rates(flight, ulg):
    """read_ulog: sensor_combined is the IMU (same times, float32 values, interval averages);
    the fixes are stamped EKF2_GPS_DELAY late and say so; baro and magnetometer as simulated."""
    log = read_ulog(ulg)
    m = log.metadata
    assert m["firmware"] == "PX4 1.15.0"
    assert m["selected"]["imu"].startswith("sensor_combined")
    imu, sim = log.imu, flight.imu
    assert imu.sample_kind == "interval_average"
    np.testing.assert_allclose(imu.t, sim.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(imu.gyro_b, sim.gyro_b, rtol=F32, atol=1e-12)
    np.testing.assert_allclose(imu.accel_b, sim.accel_b, rtol=F32, atol=1e-9)
    g, gs = log.gnss, flight.gnss
    assert g.latency_s == pytest.approx(0.110) and g.height_datum == "msl"
    np.testing.assert_allclose(g.t - g.latency_s, gs.t, atol=1e-9)
    fix = gs.fix >= FIX_3D
    np.testing.assert_array_equal(g.fix >= FIX_3D, fix)
    np.testing.assert_allclose(g.lat[fix], gs.lat[fix], rtol=1e-15)  # double degrees
    np.testing.assert_allclose(g.lon[fix], gs.lon[fix], rtol=1e-15)
    np.testing.assert_allclose(g.height_m[fix], gs.height_m[fix] - _undulation(flight), atol=1e-9)
    np.testing.assert_allclose(g.velocity_n[fix], gs.velocity_n[fix], rtol=F32, atol=1e-6)
    np.testing.assert_allclose(g.h_acc_m[fix], gs.h_acc_m[fix], rtol=F32)
    np.testing.assert_allclose(g.v_acc_m[fix], gs.v_acc_m[fix], rtol=F32)
    np.testing.assert_allclose(g.speed_acc_mps[fix], gs.speed_acc_mps[fix], rtol=F32)
    np.testing.assert_allclose(log.baro.t, flight.baro.t, atol=1e-9)
    np.testing.assert_allclose(log.baro.pressure_pa, flight.baro.pressure_pa, rtol=F32)
    np.testing.assert_allclose(log.mag.t, flight.mag.t, atol=1e-9)
    np.testing.assert_allclose(log.mag.field_b, flight.mag.field_b, rtol=F32, atol=1e-12)
    for name in ("imu", "baro", "gnss", "mag"):
        a, b = getattr(log, name).t, getattr(flight, name).t
        assert (a.size - 1) / (a[-1] - a[0]) == pytest.approx((b.size - 1) / (b[-1] - b[0]))
    assert m["params"]["EKF2_GPS_DELAY"] == 110.0
    assert float(m["compass_dec_deg"]) == pytest.approx(float(flight.metadata["compass_dec_deg"]))


def test_a_full_rate_vehicle_imu_is_read_as_the_same_imu(flight, estimate, tmp_path):
    """vehicle_imu at the IMU rate: the reader takes its increments, which give the same
    interval averages to float32."""
    path = tmp_path / "f.ulg"
    write_ulog_px4(path, flight, *estimate, Px4LogConfig(vehicle_imu_rate_hz=400.0))
    log = read_ulog(path)
    assert log.metadata["selected"]["imu"].startswith("vehicle_imu[0]")
    np.testing.assert_allclose(log.imu.t, flight.imu.t, atol=1e-9)
    np.testing.assert_allclose(log.imu.gyro_b, flight.imu.gyro_b, rtol=4 * F32, atol=1e-10)
    np.testing.assert_allclose(log.imu.accel_b, flight.imu.accel_b, rtol=4 * F32, atol=1e-8)


def test_the_1_14_layout_reads_to_its_integer_units(flight, estimate, tmp_path):
    """PX4 1.14's GNSS: lat / lon deg x 1e7 (1.1 cm), alt mm."""
    path = tmp_path / "f.ulg"
    write_ulog_px4(path, flight, *estimate, Px4LogConfig(version="1.14"))
    log = read_ulog(path)
    assert log.metadata["firmware"] == "PX4 1.14.0"
    assert "before 1.15" in log.metadata["gnss_layout"]
    g, gs = log.gnss, flight.gnss
    fix = gs.fix >= FIX_3D
    np.testing.assert_allclose(g.lat[fix], gs.lat[fix], rtol=0, atol=math.radians(0.5e-7))
    np.testing.assert_allclose(g.height_m[fix], gs.height_m[fix] - _undulation(flight), atol=5e-4)


def test_the_truth_round_trips(flight, ulg):
    """The groundtruth topics give the simulator's truth (MSL heights) to float32."""
    truth, sim = read_ulog(ulg).truth, flight.truth
    np.testing.assert_allclose(truth.t, sim.t, atol=1e-9)
    np.testing.assert_allclose(truth.lat, sim.lat, rtol=1e-15)
    np.testing.assert_allclose(truth.lon, sim.lon, rtol=1e-15)
    np.testing.assert_allclose(truth.height_m, sim.height_m - _undulation(flight), atol=2e-5)
    np.testing.assert_allclose(truth.velocity_n, sim.velocity_n, rtol=F32, atol=1e-5)
    np.testing.assert_allclose(truth.quat_nb, sim.quat_nb, atol=2 * F32)
    assert truth.height_datum == "msl"


def test_the_reference_is_unaligned_for_10_s_then_the_estimate(flight, estimate, ulg):
    """EKF2's topics: identity quaternion and no position before alignment, flagged by
    estimator_status; afterwards the estimate as given."""
    log = read_ulog(ulg)
    est, aligned_s = estimate
    valid = log.metadata["reference_valid"]
    assert valid["attitude_from_s"] == valid["position_from_s"] == pytest.approx(aligned_s)
    assert "identity in its first" in valid["how"]
    ref = log.reference
    before, after = ref.t < aligned_s, ref.t >= aligned_s
    assert before.any() and np.isnan(ref.lat[before]).all()
    k = np.searchsorted(est.t, ref.t[after])
    np.testing.assert_allclose(ref.t[after], est.t[k], atol=1e-9)
    np.testing.assert_allclose(ref.lat[after], est.lat[k], rtol=1e-15)
    np.testing.assert_allclose(ref.height_m[after], est.height_m[k], atol=2e-5)
    np.testing.assert_allclose(ref.quat_nb[after], est.quat_nb[k], atol=2 * F32)
    np.testing.assert_allclose(ref.velocity_n[after], est.velocity_n[k], rtol=F32, atol=1e-5)


def test_an_ekf2_instance_switch_splits_the_reference(flight, estimate, ulg, tmp_path):
    """Where estimator_selector_status changes its primary instance, the selected estimate is
    blanked for SWITCH_BLANK_S after it, each span is named by its instance, and the notes say
    so; elsewhere the estimate is kept as logged."""
    import dataclasses

    est, aligned_s = estimate
    log = px4_log(flight, est, aligned_s)
    t_us = np.arange(0, int(DURATION_S * 1e6), 100_000, dtype=np.int64)  # 10 Hz
    switch_s = (20.0, 31.5)
    primary = np.where(t_us < switch_s[0] * 1e6, 0, np.where(t_us < switch_s[1] * 1e6, 2, 1))
    fmt = UlogFormat.parse(
        "estimator_selector_status",
        "uint64_t timestamp; uint8_t primary_instance; uint8_t[7] _padding0;",
    )
    selector = UlogTopic(
        "estimator_selector_status", {"timestamp": t_us, "primary_instance": primary}
    )
    log = dataclasses.replace(
        log,
        topics=(*log.topics, selector),
        formats={**log.formats, "estimator_selector_status": fmt},
    )
    path = tmp_path / "switch.ulg"
    path.write_bytes(encode_ulog(log)[0])
    read = read_ulog(path)
    parts = read.metadata["reference_instances"]
    assert [p["instance"] for p in parts] == [0, 2, 1]
    assert [p["from_s"] for p in parts[1:]] == pytest.approx(switch_s)
    assert [p["to_s"] for p in parts[:-1]] == pytest.approx(switch_s)
    how = read.metadata["reference_valid"]["how"]
    assert "0 -> 2 at 20.00 s" in how and "2 -> 1 at 31.50 s" in how, how
    assert "switches to 2 at 20.00 s, to 1 at 31.50 s" in read.metadata["selected"]["reference"]
    ref, plain = read.reference, read_ulog(ulg).reference
    assert ref.t.size == plain.t.size
    gap = np.zeros(ref.t.size, bool)
    for t in switch_s:
        gap |= (ref.t >= t) & (ref.t <= t + SWITCH_BLANK_S)
    assert gap.sum() >= 2 * SWITCH_BLANK_S * 10 - 2  # the estimate at 10 Hz
    for name in ("lat", "height_m", "quat_nb", "velocity_n"):
        assert np.isnan(getattr(ref, name)[gap]).all(), name
        np.testing.assert_array_equal(getattr(ref, name)[~gap], getattr(plain, name)[~gap])


def test_the_flights_metadata_is_carried_in_info_messages(flight, ulg):
    ulog, _ = parse_ulog(ulg, ())
    meta = synth_metadata(ulog.msg_info_dict)
    assert meta == {**flight.metadata, "gnss_latency_s": "0.11"}
    assert all(
        k.startswith(INFO_PREFIX)
        or k in {"sys_name", "ver_sw_release", "ver_hw", "sys_os_name", "time_ref_utc"}
        for k in ulog.msg_info_dict
    )


def test_insreplay_takes_the_spec_and_seed_the_ulog_was_made_with(ulg):
    meta = read_log(ulg).metadata
    assert meta.get("spec") == "mems" and meta.get("seed") == str(SEED)


def _figures_apart(mcap, ulog) -> list[str]:
    """Every accuracy figure of the two replays further apart than the golden tolerances."""
    a = replay_log(mcap, ReplayConfig.for_log(mcap))
    b = replay_log(ulog, ReplayConfig.for_log(ulog))
    assert a.reference.kind == b.reference.kind == "truth"
    # the ULog has the autopilot's estimate too: judged beside the schemes
    assert set(b.schemes) - set(a.schemes) == {"autopilot"}
    problems = []
    for key, sa in a.schemes.items():
        sb = b.schemes[key]
        assert sa.accuracy.samples == sb.accuracy.samples, key
        for stat in ("rms", "max"):
            for name, va in getattr(sa.accuracy, stat).items():
                vb = getattr(sb.accuracy, stat)[name]
                limit = max(RELATIVE * abs(va), ABSOLUTE[_unit(name)])
                if not abs(va - vb) <= limit:
                    problems.append(f"{key} {stat}.{name}: mcap {va:.6g}, ulog {vb:.6g}")
    return problems


@pytest.fixture(scope="module")
def mcap(flight, tmp_path_factory):
    spec = load_spec("mems")  # the variances inssynth writes
    variances = {
        "gyro": spec.imu.gyro.noise_sigma(spec.imu.rate_hz) ** 2,
        "accel": spec.imu.accel.noise_sigma(spec.imu.rate_hz) ** 2,
        "baro_m2": spec.baro.noise_sigma_m**2,
    }
    path = tmp_path_factory.mktemp("mcap") / "f.mcap"
    write_mcap(path, flight, variances)
    return read_mcap(path)


def test_its_replay_matches_the_same_flight_as_mcap(flight, estimate, mcap, tmp_path):
    """Both schemes on the ULog (fixes stamped at their validity, EKF2_GPS_DELAY 0) give the
    figures of the same flight written as MCAP, to the golden tolerances (2 %, floors 2 mm,
    0.2 mm/s, 0.002 deg), on the same samples. Achieved (seed 11): loose 1.185 m horizontal,
    0.800 m height, 0.129 m/s, 1.82 deg in both; separate 2.90 m, 0.63 m, 0.210 m/s, 10.4 deg."""
    path = tmp_path / "f.ulg"
    write_ulog_px4(path, flight, *estimate, Px4LogConfig(gps_delay_ms=0.0))
    assert not _figures_apart(mcap, read_ulog(path))


def test_its_replay_matches_mcap_with_the_default_gps_delay(mcap, ulg):
    """The same with PX4's default EKF2_GPS_DELAY of 110 ms, which the replay takes out
    (rounded to the nanosecond: in plain floating point 46 of 201 fix times landed 1e-15 s
    off their IMU sample and the loose velocity RMS moved 3 %)."""
    assert not _figures_apart(mcap, read_ulog(ulg))


def test_inssynth_writes_a_ulog_that_insreplay_reads(tmp_path, capsys):
    out = tmp_path / "f.ulg"
    args = ["--imu", "mems", "--duration", "30", "--seed", "2", "-o", str(out)]
    assert inssynth(["--format", "ulg", *args]) == 0
    assert "PX4 1.15 ULog" in capsys.readouterr().out
    log = read_log(out)
    assert log.metadata["format"] == "ulog" and log.truth is not None
    assert inssynth([*args[:-1], str(tmp_path / "g.ulg"), "-q"]) == 0  # by the extension
    with pytest.raises(SystemExit):
        inssynth(["--format", "ulg", "-o", str(tmp_path / "f.mcap"), "-q"])


def test_a_write_into_a_missing_folder_fails_and_leaves_nothing(flight, estimate, tmp_path):
    with pytest.raises(FileNotFoundError):
        write_ulog_px4(tmp_path / "missing" / "f.ulg", flight, *estimate)
    assert not (tmp_path / "missing").exists()
    # a flight that cannot be written leaves an existing file as it was, and no temporary
    good = tmp_path / "good.ulg"
    good.write_bytes(b"old")
    with pytest.raises(ValueError, match="aligned_s"):
        write_ulog_px4(good, flight, estimate[0])
    assert good.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.ulg"]
