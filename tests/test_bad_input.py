"""Bad input gets a clear error and loses nothing: corrupted, truncated, NaN, time jumps, fuzz."""

from __future__ import annotations

import contextlib
import io
import json
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay.cli import main
from replay.flightlog import FlightLog
from replay.formats.common import LogFormatError
from replay.formats.mavlink_bulk import MavBatch, encode_tlog
from replay.formats.mcap_log import write_mcap
from replay.formats.tlog import EPOCH_BASE_US, write_tlog
from replay.logs import read_log, usability
from replay.plausibility import DEFAULT_LIMITS
from replay.specs import load_spec
from synth.scenario import load_scenario
from synth.simulate import SimulationConfig, simulate

SHORT = simulate(
    load_scenario("paper"),
    load_spec("vn100"),
    SimulationConfig(seed=2, duration_s=2.0, outages=((0.5, 1.0),)),
)


@pytest.fixture(scope="module")
def small_logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    write_tlog(folder / "s.tlog", SHORT)
    write_mcap(folder / "s.mcap", SHORT)
    return {"tlog": (folder / "s.tlog").read_bytes(), "mcap": (folder / "s.mcap").read_bytes()}


def _imu_tlog(path, t, accel, gyro):
    """A tlog of HIGHRES_IMU samples at the given times (s), with a SYSTEM_TIME clock."""
    us = np.round(np.asarray(t) * 1e6).astype(np.int64)
    rec = EPOCH_BASE_US + np.arange(us.size) * 2500  # arrival order = file order
    batch = MavBatch(
        "HIGHRES_IMU",
        rec,
        {
            "time_usec": np.where(us > 0, us, 0).astype(np.uint64),
            "xacc": accel[:, 0],
            "yacc": accel[:, 1],
            "zacc": accel[:, 2],
            "xgyro": gyro[:, 0],
            "ygyro": gyro[:, 1],
            "zgyro": gyro[:, 2],
            "fields_updated": 0x3F,
        },
    )
    clock = MavBatch(
        "SYSTEM_TIME",
        rec[::400],
        {"time_unix_usec": rec[::400], "time_boot_ms": np.arange(rec[::400].size) * 1000},
    )
    path.write_bytes(encode_tlog([batch, clock]))


def test_nan_values_and_time_faults_are_dropped_and_counted(tmp_path):
    n = 4000
    t = np.arange(1, n + 1) / 400.0
    accel = np.tile([0.0, 0.0, -9.81], (n, 1))
    gyro = np.zeros((n, 3))
    accel[100] = np.nan
    gyro[200, 1] = np.inf
    t = t.copy()
    t[300] = t[299]  # duplicated stamp
    t[400] = t[398] - 1.0  # backwards
    t[500] = t[499] + 5000.0  # a corrupted stamp, then back on the timeline
    _imu_tlog(tmp_path / "faults.tlog", t, accel, gyro)
    log = read_log(tmp_path / "faults.tlog")
    assert log.imu.t.size == n - 5
    assert np.all(np.diff(log.imu.t) > 0) and np.all(np.isfinite(log.imu.accel_b))
    assert log.metadata["skipped"]["imu"] == {
        "non-finite value": 2,
        "duplicate time": 1,
        "time going backwards": 1,
        "time jump": 1,
    }


def test_missing_streams_are_said(tmp_path):
    n = 800
    _imu_tlog(
        tmp_path / "imu_only.tlog",
        np.arange(1, n + 1) / 400.0,
        np.tile([0.0, 0.0, -9.81], (n, 1)),
        np.zeros((n, 3)),
    )
    log = read_log(tmp_path / "imu_only.tlog")
    use = usability(log)
    assert not use.replayable
    assert use.problems == ["no usable GNSS fix: nothing to aid the INS with"]
    assert "no barometer" in use.warnings[0]
    imu_less = FlightLog(gnss=SHORT.gnss)
    assert "no IMU data" in usability(imu_less).problems[0]


@pytest.fixture(scope="module")
def longer_logs(tmp_path_factory):
    """20 s: several MCAP chunks, so that a cut loses only the chunks after it."""
    flight = simulate(
        load_scenario("paper"), load_spec("vn100"), SimulationConfig(seed=2, duration_s=20.0)
    )
    folder = tmp_path_factory.mktemp("longer")
    write_tlog(folder / "l.tlog", flight)
    write_mcap(folder / "l.mcap", flight)
    return {"tlog": (folder / "l.tlog").read_bytes(), "mcap": (folder / "l.mcap").read_bytes()}


@pytest.mark.parametrize("fmt", ["tlog", "mcap"])
def test_truncated_logs_keep_what_came_before(tmp_path, longer_logs, fmt):
    data = longer_logs[fmt]
    full = read_log(_write(tmp_path / f"full.{fmt}", data))
    for frac in (0.9, 0.5):
        cut = read_log(_write(tmp_path / f"cut.{fmt}", data[: int(len(data) * frac)]))
        assert 0 < cut.imu.t.size < full.imu.t.size
        assert "truncated" in " ".join(cut.metadata["skipped"]["file"])
        np.testing.assert_array_equal(cut.imu.accel_b, full.imu.accel_b[: cut.imu.t.size])


def test_corrupted_bytes_in_a_tlog_lose_only_those_frames(tmp_path, small_logs):
    data = bytearray(small_logs["tlog"])
    rng = np.random.default_rng(13)
    for pos in rng.integers(1000, len(data) - 1000, 20):
        data[pos] ^= 0xFF
    data[5000:5000] = rng.integers(0, 256, 300, dtype=np.uint8).tobytes()  # garbage inserted
    log = read_log(_write(tmp_path / "bad.tlog", bytes(data)))
    assert SHORT.imu.t.size - 25 <= log.imu.t.size < SHORT.imu.t.size
    assert log.metadata["skipped"]["file"]["bytes of garbage"] >= 300
    kept = np.isin(SHORT.imu.t, log.imu.t)
    np.testing.assert_allclose(log.imu.accel_b, SHORT.imu.accel_b[kept], rtol=1e-6)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty"),
        (b"hello world, not a log", "not a log insreplay reads"),
        (bytes(range(256)) * 40, "not a log"),
    ],
)
def test_unreadable_files_give_one_line(tmp_path, content, message):
    path = _write(tmp_path / "junk.dat", content)
    with pytest.raises(LogFormatError, match=message) as info:
        read_log(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_garbage_with_a_log_name_says_so(tmp_path):
    rng = np.random.default_rng(14)
    junk = rng.integers(0, 256, 50_000, dtype=np.uint8).tobytes()
    for name in ("junk.tlog", "junk.mcap"):
        with pytest.raises(LogFormatError) as info:
            read_log(_write(tmp_path / name, junk))
        assert name in str(info.value)


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


_CLEAN_IMU: dict[bytes, int] = {}


def _clean_imu_count(tmp_path_factory, data: bytes, suffix: str) -> int:
    """IMU samples of the unmutated data (cached per input)."""
    key = data[:64] + len(data).to_bytes(8, "little")
    if key not in _CLEAN_IMU:
        path = tmp_path_factory.mktemp("clean") / f"c{suffix}"
        path.write_bytes(data)
        _CLEAN_IMU[key] = read_log(path).imu.t.size
    return _CLEAN_IMU[key]


def _fuzz(tmp_path_factory, data: bytes, suffix: str, mutations, cut: int | None) -> None:
    """A mutated log either reads (no more IMU samples than the clean one) or raises
    LogFormatError; nothing else escapes."""
    clean = _clean_imu_count(tmp_path_factory, data, suffix)
    buf = bytearray(data)
    for pos, value in mutations:
        buf[pos % len(buf)] = value
    if cut is not None:
        buf = buf[: cut % (len(buf) + 1)]
    path = tmp_path_factory.mktemp("fuzz") / f"f{suffix}"
    path.write_bytes(bytes(buf))
    try:
        log = read_log(path)
    except LogFormatError:
        return
    if log.imu is not None:
        # tlog frames and MCAP chunks carry CRCs; a DataFlash message has none, so a mutated
        # type byte can turn another message of the same length into an IMU sample
        if suffix != ".bin":
            assert log.imu.t.size <= clean
        assert np.all(np.diff(log.imu.t) > 0)


MUTATIONS = st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)), max_size=30)
FUZZ = settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(mutations=MUTATIONS, cut=st.one_of(st.none(), st.integers(0, 10**9)))
def test_fuzzed_tlog_never_crashes(tmp_path_factory, small_logs, mutations, cut):
    _fuzz(tmp_path_factory, small_logs["tlog"], ".tlog", mutations, cut)


@FUZZ
@given(mutations=MUTATIONS, cut=st.one_of(st.none(), st.integers(0, 10**9)))
def test_fuzzed_mcap_never_crashes(tmp_path_factory, small_logs, mutations, cut):
    _fuzz(tmp_path_factory, small_logs["mcap"], ".mcap", mutations, cut)


@pytest.fixture(scope="module")
def real_bin(realdata):
    return (realdata / "sitl_copter_loiter.BIN").read_bytes()


def test_truncated_and_corrupted_dataflash(tmp_path, real_bin):
    full = read_log(_write(tmp_path / "full.bin", real_bin))
    cut = read_log(_write(tmp_path / "cut.bin", real_bin[: len(real_bin) // 2]))
    assert 0 < cut.imu.t.size < full.imu.t.size
    np.testing.assert_array_equal(cut.imu.accel_b, full.imu.accel_b[: cut.imu.t.size])
    bad = bytearray(real_bin)
    rng = np.random.default_rng(15)
    for pos in rng.integers(10_000, len(bad) - 10_000, 50):
        bad[pos] ^= 0x5A
    bad[20_000:20_000] = b"\xa3\x95" + bytes(500)  # a fake header and garbage
    log = read_log(_write(tmp_path / "bad.bin", bytes(bad)))
    assert full.imu.t.size - 60 <= log.imu.t.size <= full.imu.t.size
    assert log.metadata["skipped"]["file"]["bytes of garbage"] >= 500


@FUZZ
@given(mutations=MUTATIONS, cut=st.one_of(st.none(), st.integers(0, 10**9)))
def test_fuzzed_dataflash_never_crashes(tmp_path_factory, real_bin, mutations, cut):
    _fuzz(tmp_path_factory, real_bin[:200_000], ".bin", mutations, cut)


def test_non_positive_pressure_is_dropped_and_counted(tmp_path):
    n = 200
    rec = EPOCH_BASE_US + np.arange(n) * 10_000
    press = np.full(n, 1000.0)
    press[[5, 6]] = [0.0, -3.0]
    press[7] = np.nan
    baro = MavBatch("SCALED_PRESSURE", rec, {"time_boot_ms": np.arange(n) * 10, "press_abs": press})
    path = tmp_path / "baro.tlog"
    path.write_bytes(encode_tlog([baro]))
    log = read_log(path)
    assert log.baro.t.size == n - 3 and np.all(log.baro.pressure_pa == 100_000.0)
    assert log.metadata["skipped"]["baro"] == {"non-finite value": 1, "non-positive pressure_pa": 2}


# --- a real DataFlash log corrupted every 4 KiB (issue 12's target) ------------------------------

#: messages that define the others: a corrupted one loses (or garbles) a whole message type, which
#: no check on values can bring back, so the corruption spares them
_DEFINITIONS = ("FMT", "FMTU", "UNIT", "MULT")


def _message_spans(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offset, length, is a definition) of every message of a clean DataFlash log, in order."""
    from replay.formats.dataflash_bulk import scan_dataflash

    scan = scan_dataflash(data)
    offsets, lengths, defs = [], [], []
    for name, m in scan.messages.items():
        offsets.append(m["_offset"])
        lengths.append(np.full(m.size, scan.formats[name].length))
        defs.append(np.full(m.size, name in _DEFINITIONS))
    order = np.argsort(np.concatenate(offsets), kind="stable")
    return tuple(np.concatenate(a)[order] for a in (offsets, lengths, defs))


def corrupt_every_4k(
    data: bytes, seed: int, n_bad: int = 44, block: int = 4096, spare_definitions: bool = True
):
    """The log with ``n_bad`` random bytes at a random place in every ``block`` bytes (from the
    second block on; with ``spare_definitions``, a window that would touch an FMT / FMTU / UNIT
    / MULT message is left out), and the same log with every message those bytes touch removed
    (the bad records removed).

    Returns
    -------
    corrupted, removed : bytes
    n_windows, n_touched : int
        Corrupted windows, and messages they touch.
    """
    offsets, lengths, defs = _message_spans(data)
    ends = offsets + lengths
    rng = np.random.default_rng(seed)
    bad = bytearray(data)
    touched = np.zeros(offsets.size, dtype=bool)
    n_windows = 0
    for start in range(block, len(data) - n_bad, block):
        at = start + int(rng.integers(0, min(block, len(data) - start) - n_bad))
        noise = rng.integers(0, 256, n_bad, dtype=np.uint8).tobytes()
        hit = (offsets < at + n_bad) & (ends > at)
        if spare_definitions and (hit & defs).any():
            continue
        bad[at : at + n_bad] = noise
        touched |= hit
        n_windows += 1
    view = memoryview(data)
    removed = b"".join(view[o:e] for o, e in zip(offsets[~touched], ends[~touched], strict=True))
    return bytes(bad), removed, n_windows, int(touched.sum())


_REASONS = (
    "accelerometer beyond",
    "gyro beyond",
    "speed above",
    "height outside",
    "latitude outside",
    "longitude outside",
    "magnetic field beyond",
    "pressure outside",
    "position jump",
)


def _loose_figures(path) -> tuple[dict, str]:
    """insreplay --json on ``path``: the loose filter's RMS figures, and its stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(path), "--json"])
    assert code == 0, err.getvalue()
    return json.loads(out.getvalue().splitlines()[0])["schemes"]["loose"]["rms"], err.getvalue()


#: slack for figures near zero, beside the factor 2 (the issue's d): m, m, m/s, deg
_SLACK = {"horizontal_m": 0.05, "height_m": 0.1, "velocity_mps": 0.05, "attitude_deg": 0.5}


@pytest.mark.parametrize("name", ["sitl_copter_loiter.BIN", "plane40_box_pilot.BIN"])
def test_a_log_corrupted_every_4k_replays_as_the_log_without_its_bad_records(
    tmp_path, realdata, name
):
    """Every 4 KiB, 44 seeded random bytes (the definitions spared). The corrupted file exits 0,
    counts what it drops per reason, raises no Python warning while read and prints none from
    numpy, and its loose figures are within 2x of the same log with every touched message
    removed (written as a DataFlash file of the untouched messages)."""
    data = (realdata / name).read_bytes()
    corrupted, removed, n_windows, n_touched = corrupt_every_4k(data, seed=12)
    assert n_windows > 0.8 * len(data) / 4096 and n_touched >= n_windows
    bad_path = _write(tmp_path / f"corrupted_{name}", corrupted)
    ref_path = _write(tmp_path / f"removed_{name}", removed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log = read_log(bad_path)
    skipped = log.metadata["skipped"]
    reasons = {r for per in skipped.values() for r in per}
    assert any(r.startswith(_REASONS) for r in reasons), skipped
    got, err = _loose_figures(bad_path)
    assert "skipped records" in err and "encountered" not in err, err
    for reason in (r for r in reasons if r.startswith(_REASONS)):
        assert reason in err
    want, _ = _loose_figures(ref_path)
    for key, ref in want.items():
        if ref is None:
            continue
        assert got[key] is not None, key
        slack = _SLACK[key]
        assert got[key] <= 2 * ref + slack and ref <= 2 * got[key] + slack, (key, got, want)


# --- the same corruption, definitions included: a garbled FMT loses its type, nothing else --------


@pytest.fixture(scope="module")
def synth_bin(tmp_path_factory) -> bytes:
    """A synthetic ArduPilot 4.x log: its FMT / FMTU / UNIT / MULT fill the first ~25 KiB."""
    from replay.formats.dataflash_write import write_dataflash
    from synth.ardupilot import ArdupilotConfig, autopilot_view

    flight = simulate(
        load_scenario("paper"), load_spec("mems"), SimulationConfig(seed=7, duration_s=30.0)
    )
    path = tmp_path_factory.mktemp("synth_bin") / "s.bin"
    write_dataflash(path, autopilot_view(flight, ArdupilotConfig(imu_rate_hz=50.0)))
    return path.read_bytes()


def _reads_plausibly_or_says_why(path) -> FlightLog | None:
    """Read ``path`` with every warning an error: a one-line LogFormatError naming the file
    (None), or a log whose streams hold only plausible values."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            log = read_log(path)
        except LogFormatError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc)
            return None
    limit = DEFAULT_LIMITS
    if log.imu is not None:
        assert np.all(np.diff(log.imu.t) > 0)
        assert np.abs(log.imu.accel_b).max() <= limit.accel_max_mps2
        assert np.abs(log.imu.gyro_b).max() <= limit.gyro_max_rps
    for nav in (log.gnss, log.reference, log.truth):
        if nav is not None:
            h = nav.height_m[np.isfinite(nav.height_m)]
            assert np.all((h >= limit.height_min_m) & (h <= limit.height_max_m))
            assert np.nanmax(np.abs(nav.lat), initial=0.0) <= np.pi / 2
    return log


def test_each_fmt_of_a_synthetic_log_corrupted_in_turn(tmp_path, synth_bin):
    """44 seeded random bytes at a random place in one FMT message at a time (a synthetic log
    has all its FMTs in its first block, which the 4 KiB corruption spares): the log reads with
    that type left out and counted (it used to fail with "no field of name ..."), or says in
    one line why not."""
    from replay.formats.dataflash_bulk import scan_dataflash

    fmts = scan_dataflash(synth_bin, ["FMT"]).messages["FMT"]
    rng = np.random.default_rng(16)
    n_read = 0
    for offset in fmts["_offset"].tolist():
        at = offset + int(rng.integers(3, 89))
        bad = bytearray(synth_bin)
        bad[at : at + 44] = rng.integers(0, 256, 44, dtype=np.uint8).tobytes()
        log = _reads_plausibly_or_says_why(_write(tmp_path / "c.bin", bytes(bad)))
        if log is not None:
            n_read += 1
            assert log.metadata["skipped"].get("file")  # what was lost is counted
    assert n_read >= fmts.size - 2  # the IMU's (and FMT's own) may leave nothing to read


@pytest.mark.parametrize("seed", [3, 4, 5])
@pytest.mark.parametrize("name", ["sitl_copter_loiter.BIN", "plane40_box_pilot.BIN"])
def test_a_real_log_corrupted_every_4k_fmts_included(tmp_path, realdata, name, seed):
    """As above on real logs, whose FMTs are spread through the file (plane40 seed 5 garbles the
    XKF1 FMT: it used to fail with "no field of name VE")."""
    data = (realdata / name).read_bytes()
    corrupted, _, _, _ = corrupt_every_4k(data, seed=seed, spare_definitions=False)
    log = _reads_plausibly_or_says_why(_write(tmp_path / f"c_{name}", corrupted))
    assert log is not None and log.imu is not None and log.gnss is not None
