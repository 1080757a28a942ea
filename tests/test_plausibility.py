"""Impossible values are dropped with their reason: the limits, the jump rule, quiet NaNs, and a
synthetic log with crafted impossible records that replays as its clean twin."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest

from replay.cli import main
from replay.formats.common import Skipped, clean_columns, describe_skipped
from replay.formats.mcap_log import write_mcap
from replay.formats.tlog import write_tlog
from replay.logs import read_log
from replay.plausibility import (
    DEFAULT_LIMITS,
    Limits,
    attitude_jumps,
    implausible,
    position_jumps,
    quiet_nans,
)
from replay.rotation import quat_from_euler
from replay.specs import G0, load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

LIM = DEFAULT_LIMITS


def _counts(stream, t, columns, **kw):
    skipped = Skipped()
    t_out, cols = clean_columns(stream, t, columns, skipped, **kw)
    return t_out, cols, skipped.counts.get(stream, {})


@pytest.mark.parametrize(
    ("column", "good", "bad", "reason"),
    [
        ("accel_b", [0.0, 0.0, -9.8], [0.0, 2e5, -9.8], "accelerometer beyond 16 g"),
        ("accel_b", [15.9 * G0, 0, 0], [-19.3 * G0, 0, 0], "accelerometer beyond 16 g"),
        ("gyro_b", [math.radians(1999.0), 0, 0], [0, 0, math.radians(2401.0)], "gyro beyond"),
        ("velocity_n", [100.0, 100.0, np.nan], [0.0, 0.0, 2e37], "speed above 150 m/s"),
        ("velocity_n", [149.0, 0.0, 0.0], [120.0, 120.0, 0.0], "speed above 150 m/s"),
        ("v", [0.0, 1.0, 0.0], [1e34, 0.0, 0.0], "speed above 150 m/s"),
        ("field_b", [2e-5, 0.0, 4e-5], [17e-4, 0.0, 0.0], "magnetic field beyond 10 G"),
        ("height_m", 19_000.0, 20_001.0, "height outside -500..20000 m"),
        ("h", -450.0, -501.0, "height outside -500..20000 m"),
        ("lat", 1.5, 1.6, "latitude outside -90..90 deg"),
        ("lon", -3.1, 3.2, "longitude outside -180..180 deg"),
        ("pressure_pa", 101_325.0, 1.3e5, "pressure outside 5..120 kPa"),
        ("pressure_pa", 6e3, 4e3, "pressure outside 5..120 kPa"),
        ("altitude_m", 3000.0, -2e6, "baro altitude beyond 20500 m"),
    ],
)
def test_each_limit_drops_only_the_impossible_sample(column, good, bad, reason):
    n = 50
    col = np.array([good] * n, dtype=float)
    col[17] = bad
    t, cols, counts = _counts("s", np.arange(n) * 0.1, {column: col}, required=())
    assert list(counts) == [next(r for r in counts if r.startswith(reason))]
    assert counts[next(iter(counts))] == 1
    assert t.size == n - 1 and 17 * 0.1 not in t
    np.testing.assert_array_equal(cols[column], np.delete(col, 17, axis=0))


def test_limits_state_their_values_and_none_disables_them():
    assert LIM.accel_max_mps2 == pytest.approx(16 * 1.2 * 9.80665)
    assert LIM.gyro_max_rps == pytest.approx(math.radians(2400.0))
    tight = Limits(accel_full_scale_g=4.0, calibration_allowance=1.0)
    assert tight.reason("accel") == "accelerometer beyond 4 g"
    accel = np.array([[0.0, 0.0, -5 * G0]])
    assert implausible({"accel_b": accel}, tight)[0][1].tolist() == [True]
    assert implausible({"accel_b": accel})[0][1].tolist() == [False]
    col = np.full((10, 3), 1e30)
    t, _, counts = _counts("s", np.arange(10.0), {"accel_b": col}, limits=None)
    assert t.size == 10 and counts == {}


def test_a_sample_is_counted_once_under_its_first_reason():
    n = 20
    gyro = np.zeros((n, 3))
    accel = np.tile([0.0, 0.0, -9.8], (n, 1))
    gyro[3] = 1e9
    accel[3] = 1e9  # also beyond: counted under the first column's reason only
    accel[5] = np.nan
    gyro[5] = 1e9  # non-finite first
    t, _, counts = _counts("imu", np.arange(n) / 400.0, {"gyro_b": gyro, "accel_b": accel})
    assert counts == {"non-finite value": 1, "gyro beyond 2000 deg/s": 1}
    assert t.size == n - 2


def test_overflowing_values_give_no_warning():
    v = np.array([[1e200, 1e200, 1e200], [np.inf, 0.0, 0.0], [3.0, 4.0, np.nan]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ((_reason, bad),) = implausible({"velocity_n": v})
    assert bad.tolist() == [True, True, False]


def _track(n: int, seed: int, speed: float = 20.0, dt: float = 0.2):
    """A straight track at ``speed`` m/s with 2 m of noise: t, lat, lon, h."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    north = speed * t + rng.normal(0.0, 2.0, n)
    lat = math.radians(47.0) + north / 6.371e6
    lon = np.full(n, math.radians(8.0)) + rng.normal(0.0, 2.0, n) / 4.3e6
    h = 500.0 + rng.normal(0.0, 3.0, n)
    return t, lat, lon, h


def test_isolated_jumps_are_found_and_nothing_else():
    t, lat, lon, h = _track(300, seed=3)
    assert not position_jumps(t, lat, lon, h).any()
    lat, lon, h = lat.copy(), lon.copy(), h.copy()
    lat[0] += 2e3 / 6.371e6  # 2 km off at the start
    lat[40] -= 5e3 / 6.371e6
    h[101] += 400.0  # a height-only jump
    lon[200] += 0.01  # 43 km east
    lon[299] += 1e-3  # 4.3 km, at the end
    found = position_jumps(t, lat, lon, h)
    assert np.flatnonzero(found).tolist() == [0, 40, 101, 200, 299]


def test_a_lasting_step_is_kept_and_nan_positions_take_no_part():
    t, lat, lon, h = _track(100, seed=4)
    lat = lat.copy()
    lat[50:] += 5e3 / 6.371e6  # a step that stays
    assert not position_jumps(t, lat, lon, h).any()
    lat[20] = np.nan  # no fix there: its neighbours are each other's
    lat[21] += 3e3 / 6.371e6
    assert np.flatnonzero(position_jumps(t, lat, lon, h)).tolist() == [21]


def test_a_fast_but_continuous_flight_is_no_jump():
    t, lat, lon, h = _track(200, seed=5, speed=140.0, dt=1.0)
    assert not position_jumps(t, lat, lon, h).any()


def test_clean_columns_counts_jumps_after_the_time_faults():
    t, lat, lon, h = _track(100, seed=6)
    lat = lat.copy()
    lat[30] += 1e4 / 6.371e6
    t = t.copy()
    t[60] = t[58]  # backwards
    cols = {"lat": lat, "lon": lon, "height_m": h, "velocity_n": np.zeros((100, 3))}
    t_out, kept, counts = _counts("gnss", t, cols, required=())
    assert counts == {"time going backwards": 1, "position jump faster than 150 m/s": 1}
    assert t_out.size == 98 and np.all(np.diff(t_out) > 0)
    assert kept["lat"].size == 98


def _tumble(n: int, rate_dps: float, dt: float, seed: int):
    """Quaternions of a vehicle turning at ``rate_dps`` about an axis that wanders (90° per
    sample at most), sampled every ``dt`` s."""
    rng = np.random.default_rng(seed)
    roll = np.cumsum(rng.uniform(-1, 1, n)) * math.radians(rate_dps) * dt / 2
    pitch = np.clip(np.cumsum(rng.uniform(-1, 1, n)) * 0.05, -1.2, 1.2)
    yaw = np.cumsum(np.full(n, math.radians(rate_dps) * dt / 2))
    return quat_from_euler(roll, pitch, yaw)


def test_attitude_jumps_find_an_isolated_corrupted_quaternion_only():
    q = _tumble(200, rate_dps=300.0, dt=0.1, seed=7)
    assert not attitude_jumps(q).any()
    # a turn with its axis turned by 90° between two 77° steps detours by 49.5°
    c, h = math.cos(math.radians(38.5)), math.sin(math.radians(38.5))
    steps = np.array(
        [
            [1.0, 0.0, 0.0, 0.0],
            [c, h, 0.0, 0.0],  # 77° about x
            [c * c, h * c, c * h, h * h],  # then 77° about the new y
            [c * c, h * c, c * h, h * h],
        ]
    )
    assert not attitude_jumps(steps).any()
    bad = q.copy()
    bad[50] = [0.0, 0.0, 0.0, 1.0]  # a SIM.Q4 of 3.8e4, normalised: yaw 180° off
    bad[120] = [0.0, 0.0, 0.0, 3.8e4]  # the same, unnormalised
    bad[0] = [0.0, 1.0, 0.0, 0.0]
    assert np.flatnonzero(attitude_jumps(bad)).tolist() == [0, 50, 120]


def test_an_attitude_step_is_kept():
    yaw = np.where(np.arange(100) < 60, 0.1, 1.9)  # an EKF yaw reset of 103°
    q = quat_from_euler(np.zeros(100), np.zeros(100), yaw)
    assert not attitude_jumps(q).any()
    t, _, counts = _counts("reference", np.arange(100) * 0.1, {"q": q})
    assert t.size == 100 and counts == {}


def test_quiet_nans_makes_signalling_nans_quiet_and_leaves_the_rest():
    rec = np.zeros(4, dtype=[("a", "<f4"), ("b", "<f8"), ("c", "<i4"), ("d", "(2,)<f4")])
    rec["a"].view("<u4")[:] = [0x7F800001, 0x7FC00000, 0x3F800000, 0xFF800002]
    rec["b"].view("<u8")[:] = [0x7FF0000000000001, 0, 0x7FF0000000000000, 0xFFF0000000000003]
    rec["c"] = [0x7F800001, 1, 2, 3]
    rec["d"].view("<u4")[:] = 0x7F800005
    with pytest.warns(RuntimeWarning, match="invalid value encountered in cast"):
        rec["a"].astype(np.float64)
    quiet_nans(rec)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = rec["a"].astype(np.float64)
        b = rec["b"] * 2.0
        d = rec["d"].astype(np.float64)
    assert np.isnan(a[[0, 1, 3]]).all() and a[2] == 1.0
    assert np.isnan(b[[0, 3]]).all() and b[1] == 0.0 and b[2] == np.inf
    assert np.isnan(d).all() and rec["c"][0] == 0x7F800001


def test_describe_skipped_names_each_reason_with_its_count():
    text = describe_skipped(
        {"imu": {"accelerometer beyond 16 g": 2, "time jump": 1}, "mag": {"x": 3}}
    )
    assert text == "imu: 2 accelerometer beyond 16 g, 1 time jump; mag: 3 x"


# --- a synthetic log with crafted impossible records -------------------------------------------

FLIGHT = simulate(
    load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=21, duration_s=60.0)
)


def _with_impossible_records(log):
    """The flight with a 2e5 m/s² accelerometer sample, an 18 km fix climbing at 2e37 m/s and a
    17 G magnetometer sample, at fixed mid-flight times; and the indices used."""
    imu, gnss, mag = log.imu, log.gnss, log.mag
    i, g, m = imu.t.size // 2, gnss.t.size // 2 + 3, mag.t.size // 2 - 5
    accel = imu.accel_b.copy()
    accel[i, 1] = 2e5
    height, vel = gnss.height_m.copy(), gnss.velocity_n.copy()
    height[g], vel[g, 2] = 18_000.0, -2e37
    field = mag.field_b.copy()
    field[m] = [17e-4, 0.0, 0.0]
    bad = dataclasses.replace(
        log,
        imu=dataclasses.replace(imu, accel_b=accel),
        gnss=dataclasses.replace(gnss, height_m=height, velocity_n=vel),
        mag=dataclasses.replace(mag, field_b=field),
    )
    return bad, (i, g, m)


@pytest.fixture(scope="module", params=["mcap", "tlog"])
def synthetic_pair(tmp_path_factory, request):
    """The clean and the crafted flight as one of our formats; the crafted samples' indices."""
    fmt = request.param
    folder = tmp_path_factory.mktemp("plausible")
    bad, where = _with_impossible_records(FLIGHT)
    write = {"mcap": write_mcap, "tlog": write_tlog}[fmt]
    write(folder / f"clean.{fmt}", FLIGHT)
    write(folder / f"bad.{fmt}", bad)
    return folder / f"clean.{fmt}", folder / f"bad.{fmt}", where


def test_crafted_impossible_records_are_dropped_with_their_reasons(synthetic_pair):
    clean_path, bad_path, (i, g, m) = synthetic_pair
    clean, bad = read_log(clean_path), read_log(bad_path)
    assert not clean.metadata.get("skipped")
    # a tlog carries the field in HIGHRES_IMU, each sample repeated until the next one
    t0, t1 = FLIGHT.mag.t[m] - 1e-6, FLIGHT.mag.t[m + 1] - 1e-6
    is_bad = (clean.mag.t >= t0) & (clean.mag.t < t1)
    n_mag = int(is_bad.sum())
    assert n_mag == (1 if bad_path.suffix == ".mcap" else 8)
    assert bad.metadata["skipped"] == {
        "imu": {"accelerometer beyond 16 g": 1},
        "gnss": {"speed above 150 m/s": 1},
        "mag": {"magnetic field beyond 10 G": n_mag},
    }
    np.testing.assert_array_equal(bad.imu.t, np.delete(clean.imu.t, i))
    np.testing.assert_array_equal(bad.gnss.t, np.delete(clean.gnss.t, g))
    if bad_path.suffix == ".tlog":  # and the field of the dropped IMU sample goes with it
        is_bad |= clean.mag.t == clean.imu.t[i]
    np.testing.assert_array_equal(bad.mag.t, clean.mag.t[~is_bad])
    np.testing.assert_array_equal(bad.imu.accel_b, np.delete(clean.imu.accel_b, i, axis=0))


def _replay_json(capsys, path) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main([str(path), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    return json.loads(out.out.splitlines()[0]), out.err


def test_the_replay_of_the_crafted_log_is_the_clean_one(synthetic_pair, capsys):
    clean_path, bad_path, _ = synthetic_pair
    clean, _ = _replay_json(capsys, clean_path)
    bad, err = _replay_json(capsys, bad_path)
    assert "1 accelerometer beyond 16 g" in err and "magnetic field beyond 10 G" in err
    assert "1 speed above 150 m/s" in err
    for scheme in ("loose", "separate"):
        for stat in ("rms", "max"):
            for key, value in clean["schemes"][scheme][stat].items():
                if value is None:
                    assert bad["schemes"][scheme][stat][key] is None
                    continue
                got = bad["schemes"][scheme][stat][key]
                assert got == pytest.approx(value, rel=0.05, abs=1e-3), (scheme, stat, key)


def test_one_sample_imu_spikes_are_replaced_and_steps_are_not():
    """A 5 g one-sample spike on a smooth accelerometer goes (its neighbours' mean), a 5 g
    step stays, and so does a fast but smooth manoeuvre."""
    from replay.plausibility import despiked

    rng = np.random.default_rng(3)
    n = 200
    accel = np.tile([0.0, 0.0, -9.81], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    gyro = np.zeros((n, 3))
    spiked = accel.copy()
    spiked[50, 2] -= 5 * 9.81
    spiked[120:, 0] += 5 * 9.81  # a step: stays
    gyro[150:160, 2] = np.radians(np.linspace(0, 300, 10))  # a fast smooth turn: stays
    a, g, rows = despiked(spiked, gyro)
    assert rows.tolist() == [50]
    np.testing.assert_allclose(a[50], 0.5 * (spiked[49] + spiked[51]))
    np.testing.assert_array_equal(a[120:], spiked[120:])
    np.testing.assert_array_equal(g, gyro)


def test_a_quiet_stream_has_smaller_spikes_than_a_vibrating_one():
    """A sample reading 0 where its neighbours read -g (a corrupted record) is a spike on a
    quiet accelerometer (a simulator's: 0.01 m/s^2 noise), though under 3 g; on one vibrating
    at 2 m/s^2 the same 1 g is not (20x the typical deviation), and 4 g still is."""
    from replay.plausibility import despiked

    rng = np.random.default_rng(41)
    n = 2000
    gyro = rng.normal(0.0, 1e-4, (n, 3))
    for noise, found in ((0.01, {300, 900}), (2.0, {900})):
        accel = np.tile([0.0, 0.0, -9.81], (n, 1)) + rng.normal(0.0, noise, (n, 3))
        accel[300] = 0.0  # 1 g off its neighbours
        accel[900, 2] -= 4 * 9.81
        _, _, rows = despiked(accel, gyro)
        assert set(rows.tolist()) == found, (noise, rows)
