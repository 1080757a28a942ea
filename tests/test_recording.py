"""The rerun recording reads like a real log: events, gate bands, NIS per kind with the gate's
threshold, no line across a gap, outage bands, datums, track sizes, verdicts, determinism."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from scipy.stats import chi2

from replay import recording
from replay.logs import read_log
from replay.pipeline import ReplayConfig, replay_log
from replay.recording import gate_threshold, gate_variances, line_breaks, write_recording
from replay.specs import load_spec

SAMPLE = "sample_logs/paper_exp2.mcap"
RID = "00000000-0000-4000-8000-000000000012"


@pytest.fixture(scope="module")
def sample():
    """The sample log, its config and its replay (loose and separate, no smoother)."""
    log = read_log(SAMPLE)
    config = ReplayConfig(spec=load_spec("vn100"))
    return log, config, replay_log(log, config, name=SAMPLE)


@pytest.fixture(scope="module")
def written(sample, tmp_path_factory):
    log, config, result = sample
    path = tmp_path_factory.mktemp("rec") / "exp2.rrd"
    write_recording(result, log, path, RID, config)
    return path


def _rows(path):
    """Per entity: (time s, number of scalars, value or NaN) of its Scalars rows, by time."""
    from rerun.chunk import RrdReader

    parts = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        col = batch.column("Scalars:scalars")
        n = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        v = np.full(n.size, np.nan)
        v[n > 0] = pc.list_flatten(col).to_numpy(zero_copy_only=False)  # one scalar a row
        t = batch.column("time").cast(pa.int64()).to_numpy() / 1e9
        parts[str(chunk.entity_path)].append((t, n, v))
    out = {}
    for entity, p in parts.items():
        t, n, v = (np.concatenate([a[i] for a in p]) for i in range(3))
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], n[order], v[order])
    return out


def _values_at(rows, entity):
    """(times, values) of an entity's rows that hold a scalar."""
    t, n, v = rows[entity]
    return t[n > 0], v[n > 0]


def _texts(path, entity="/events"):
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(str(path)).stream().filter(content=entity):
        batch = chunk.to_record_batch()
        if "TextLog:text" in batch.schema.names:
            out += pc.list_flatten(batch.column("TextLog:text")).to_pylist()
    return out


def test_line_breaks_at_own_gaps_and_known_gaps():
    t = np.array([0.0, 0.1, 0.2, 5.0, 5.1, 5.2])
    np.testing.assert_array_equal(line_breaks(t), [2])
    # a sparse series (1 s apart) across a known gap of 0.8 s breaks there, not elsewhere
    sparse = np.arange(6.0)
    np.testing.assert_array_equal(line_breaks(sparse, np.array([[2.1, 2.9]])), [2])
    # a series sampled through the gap is not broken by it
    dense = np.arange(0, 6, 0.1)
    assert line_breaks(dense, np.array([[2.0, 3.0]])).size == 0


def test_gate_threshold_per_rows():
    inn = np.array([[1.0, 2.0, np.nan], [1.0, 2.0, 3.0], [1.0, np.nan, np.nan]])
    np.testing.assert_allclose(gate_threshold(inn, 0.999), chi2.ppf(0.999, [2, 3, 1]))


def test_recording_holds_the_new_entities(sample, written):
    _, config, result = sample
    rows = _rows(written)
    kinds = result.schemes["loose"].diagnostics.innovations
    assert set(kinds) >= {"baro", "gnss_position", "gnss_velocity"}
    for kind, inn in kinds.items():
        assert f"/loose/nis/{kind}" in rows
        t, thr = _values_at(rows, f"/loose/nis/{kind}/threshold")
        rows_offered = np.isfinite(inn.innovation).sum(axis=1)
        expected = chi2.ppf(config.gate_probability, np.unique(rows_offered))
        np.testing.assert_allclose(np.unique(thr), expected)
        for axis in ("north", "height"):
            base = f"/loose/innovation/{kind}/{axis}"
            if base in rows:
                for band in ("plus3sigma", "minus3sigma", "gate_plus3sigma", "gate_minus3sigma"):
                    assert f"{base}/{band}" in rows, f"{base}/{band}"
    assert "/outages/gnss" in rows
    t, n, _ = rows["/outages/gnss"]
    # each gap from its start to its end at zero, a break row between gaps
    gaps = np.asarray(result.gnss_gaps)
    np.testing.assert_allclose(t[n > 0], gaps.reshape(-1), atol=1e-9)
    assert (n == 0).sum() == len(gaps) - 1
    texts = _texts(written)
    assert any(x.startswith("GNSS gap begins") for x in texts)
    assert any(x.startswith("start (") for x in texts)
    # the baro is gated out at a few epochs, not in bursts on this log; no resets
    assert not any("resets" in x or "reset to" in x for x in texts)


def test_no_line_spans_a_gnss_outage(sample, written):
    _, _, result = sample
    from rerun.chunk import RrdReader

    rows = _rows(written)
    points = {  # drawn as points: no line to break
        str(c.entity_path)
        for c in RrdReader(str(written)).stream()
        if c.is_static
        and any(n.startswith("SeriesPoints:") for n in c.to_record_batch().schema.names)
    }
    assert "/height/gnss" in points
    checked = 0
    for entity, (t, n, _) in rows.items():
        if entity in points or entity.startswith("/outages"):
            continue
        tv = t[n > 0]
        for a, b in result.gnss_gaps:
            before, after = tv[tv <= a], tv[tv >= b]
            inside = tv[(tv > a) & (tv < b)]
            if before.size and after.size and inside.size == 0:
                # the series has nothing in the outage: an empty row must break its line
                breaks = t[(n == 0) & (t > before[-1]) & (t < after[0])]
                assert breaks.size, f"{entity} drawn across {a}-{b} s"
                checked += 1
    assert checked >= 4 * 5  # the GNSS height, innovations and NIS across all four outages


def test_the_gate_band_is_the_one_the_gate_uses(sample, written):
    _, _, result = sample
    rows = _rows(written)
    inn = result.schemes["loose"].diagnostics.innovations["baro"]
    assert (~inn.accepted).any()  # the sample's baro has a few gated-out samples
    t_rej, _ = _values_at(rows, "/loose/rejected/baro")
    t_y, y = _values_at(rows, "/loose/innovation/baro/height")
    t_g, g = _values_at(rows, "/loose/innovation/baro/height/gate_plus3sigma")
    assert t_rej.size == (~inn.accepted).sum()
    for t in t_rej:  # every rejected epoch is written in the innovation and in its gate band
        i, j = np.searchsorted(t_y, t), np.searchsorted(t_g, t)
        assert t_y[i] == t and t_g[j] == t
        assert abs(y[i]) > g[j]  # rejected: outside the gate's 3 sigma (3.29 sigma at 0.999)
    # the GNSS gate bands: the update's S with the gate's R, narrower than the inflated one
    gate = gate_variances(result)
    for kind in ("gnss_position", "gnss_velocity"):
        inn = result.schemes["loose"].diagnostics.innovations[kind]
        assert gate[kind].shape == inn.s_diag.shape
        assert np.all(gate[kind] > 0) and np.all(gate[kind] < inn.s_diag)
        # the NIS is y' S_gate^-1 y: no axis alone can exceed it
        alone = inn.innovation**2 / gate[kind]
        assert np.all(alone <= inn.nis[:, None] * (1 + 1e-9) + 1e-12)


def test_a_rejected_gnss_fix_lies_outside_the_gate_band():
    """A position glitch between the gate's and the update's 3 sigma: the gate rejects it, the
    gate band shows why, and the update band (inflated) would have it inside."""
    log = read_log(SAMPLE)
    config = ReplayConfig(spec=load_spec("vn100"), schemes=("loose",))
    clean = replay_log(log, config, name=SAMPLE)
    gate = gate_variances(clean)["gnss_position"]
    inn = clean.schemes["loose"].diagnostics.innovations["gnss_position"]
    k = np.nonzero((inn.t > 10.0) & (inn.t < 10.5))[0]
    sg, su = np.sqrt(gate[k, 0]).max(), np.sqrt(inn.s_diag[k, 0]).min()
    assert 3 * sg < 3 * su / 2
    glitch_m = 0.5 * (3 * sg + 3 * su)  # between the two bands
    g = log.gnss
    bad = (g.t > 10.0) & (g.t < 10.5)
    lat = g.lat.copy()
    lat[bad] += glitch_m / 6.371e6
    glitched = dataclasses.replace(log, gnss=dataclasses.replace(g, lat=lat))
    result = replay_log(glitched, config, name=SAMPLE)
    inn = result.schemes["loose"].diagnostics.innovations["gnss_position"]
    gate = gate_variances(result)["gnss_position"]
    rejected = ~inn.accepted
    assert rejected.any()
    y = inn.innovation[rejected, 0]
    assert np.all(np.abs(y) > 3 * np.sqrt(gate[rejected, 0]))
    assert np.any(np.abs(y) < 3 * np.sqrt(inn.s_diag[rejected, 0]))


def test_white_noise_gate_band_is_the_update_band(sample):
    log, _, _ = sample
    config = ReplayConfig(spec=load_spec("vn100"), schemes=("loose",), coloured_noise="white")
    result = replay_log(log, config, name=SAMPLE)
    gate = gate_variances(result)
    for kind in ("gnss_position", "gnss_velocity", "baro"):
        s_update = result.schemes["loose"].diagnostics.innovations[kind].s_diag
        np.testing.assert_allclose(gate[kind], s_update, rtol=1e-6)


def test_heights_name_their_datum_and_tracks_suit_the_scale(sample, written):
    _, _, result = sample
    assert recording.height_datum(result) == "ellipsoid"
    from rerun.chunk import RrdReader

    radii, extent = None, None
    for chunk in RrdReader(str(written)).stream().filter(content="/world/gnss"):
        batch = chunk.to_record_batch()
        if "Points3D:radii" in batch.schema.names:
            radii = pc.list_flatten(batch.column("Points3D:radii")).to_numpy()
            pos = pc.list_flatten(batch.column("Points3D:positions")).to_pylist()
            extent = float(np.ptp(np.array(pos, float), axis=0).max())
    assert radii is not None and extent > 1000.0
    assert np.all(radii < extent / 200.0)  # a point is a small fraction of the flight


def test_legends_go_where_the_data_is_not():
    import rerun as rr
    import rerun.blueprint as rrb

    w = recording._Writer(rr.RecordingStream("test", recording_id=RID, send_properties=False))
    t = np.linspace(0.0, 100.0, 200)
    w.series["/a"] = ("rising", t, t)  # fills the bottom left and the top right
    w.series["/b"] = ("rising too", t, t + 1.0)
    w.series["/c"] = ("alone", t, t)
    assert w.legend_corner(["/a", "/b"]) in (rrb.Corner2D.LeftTop, rrb.Corner2D.RightBottom)
    w.series["/d"] = ("falling", t, 100.0 - t)
    w.series["/e"] = ("low", t, np.full(t.size, 0.0))
    # both diagonals and the bottom edge: every corner holds data, and no legend is drawn
    assert w.legend_corner(["/a", "/d", "/e"]) is None
    w.series["/f"] = ("low too", t, np.full(t.size, 1.0))
    w.series["/g"] = ("a spike", np.array([50.0]), np.array([10.0]))
    # two flat lines along the bottom: the top corners are free and tie, the first is taken
    assert w.legend_corner(["/e", "/f", "/g"]) == rrb.Corner2D.RightTop
    assert w.legend_corner(["/c"]) is None


def test_verdicts_are_drawn_when_the_result_has_them(sample, tmp_path):
    from replay.verdict import Verdict

    log, config, result = sample
    loose = dataclasses.replace(
        result.schemes["loose"], verdict=Verdict("overconfident", ("NIS 9 > 2",))
    )
    judged = dataclasses.replace(result, schemes=dict(result.schemes, loose=loose))
    path = tmp_path / "v.rrd"
    write_recording(judged, log, path, RID, config)
    doc = _texts_doc(path)
    assert "overconfident" in doc and "NIS 9 > 2" in doc
    assert any("overconfident" in x for x in _texts(path))


def _texts_doc(path):
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(str(path)).stream().filter(content="/verdicts"):
        batch = chunk.to_record_batch()
        if "TextDocument:text" in batch.schema.names:
            out += pc.list_flatten(batch.column("TextDocument:text")).to_pylist()
    return "\n".join(out)


def test_imu_gaps_are_events_and_breaks(tmp_path):
    """IMU samples missing for 3 s: the gap and the segments in /events, and the band."""
    log = read_log(SAMPLE)
    imu = log.imu
    keep = (imu.t < 100.0) | (imu.t > 103.0)
    columns = {
        f.name: getattr(imu, f.name)[keep]
        for f in dataclasses.fields(imu)
        if isinstance(getattr(imu, f.name), np.ndarray)
        and getattr(imu, f.name).shape[:1] == imu.t.shape
    }
    gapped = dataclasses.replace(log, imu=dataclasses.replace(imu, **columns))
    config = ReplayConfig(spec=load_spec("vn100"), schemes=("loose",))
    result = replay_log(gapped, config, name=SAMPLE)
    path = tmp_path / "gap.rrd"
    write_recording(result, gapped, path, RID, config)
    texts = _texts(path)
    assert any(x.startswith("IMU gap begins (3.0 s") for x in texts)
    assert sum(x.startswith("IMU segment") for x in texts) == 2
    assert "/outages/imu" in _rows(path)


def _rerun_command() -> str:
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        pytest.fail(f"no rerun command beside {sys.executable} nor on PATH")
    return found


def _assert_same_recording(a, b, tmp_path):
    """rerun's own ``rrd compare`` finds the recordings ``a`` and ``b`` the same."""
    env = dict(os.environ, HOME=str(tmp_path))
    same = subprocess.run(
        [_rerun_command(), "rrd", "compare", "--unordered", str(a), str(b)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        timeout=300,
    )
    assert same.returncode == 0, same.stderr[-4000:]


def test_recordings_stay_deterministic(sample, written, tmp_path):
    log, config, result = sample
    again = tmp_path / "again.rrd"
    write_recording(result, log, again, RID, config)
    _assert_same_recording(written, again, tmp_path)


def _descriptors() -> set[tuple[str, str]]:
    """This process's open file descriptors, each with what it points to (Linux).

    A leak is a pair that was not there before; counting them instead failed in CI where an
    earlier test's writer thread, still draining its stalled pipe, closed its own descriptor
    meanwhile."""
    fds = set()
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # the listing's own descriptor is gone already
            fds.add((name, os.readlink(f"/proc/self/fd/{name}")))
    return fds


def test_the_piped_recording_is_the_one_encoded_in_memory(sample, written, tmp_path, monkeypatch):
    """rerun's file sink through our pipe writes the recording the in-memory encoder writes
    (rerun's own ``rrd compare``), also when our writer is slow enough for the pipe to fill
    while rerun finishes the stream; no thread or descriptor is left behind."""
    import contextlib
    import threading
    import time

    log, config, result = sample
    if not recording._OWN_FDS.is_dir():
        pytest.skip("needs /proc/self/fd (Linux): rerun writes into the pipe by that path")
    real = recording.atomic_output
    writes = []

    @contextlib.contextmanager
    def slow(path):
        with real(path) as f:

            class Slow:
                def write(self, data: bytes) -> None:
                    writes.append(len(data))
                    time.sleep(0.2 if len(writes) == 1 else 0.01)  # the encoder waits on us
                    f.write(data)

            yield Slow()

    before, threads = _descriptors(), set(threading.enumerate())
    monkeypatch.setattr(recording, "atomic_output", slow)
    piped = tmp_path / "piped.rrd"
    write_recording(result, log, piped, RID, config)
    assert len(writes) > 1  # the stream came through the pipe in pieces
    assert not [t for t in set(threading.enumerate()) - threads if t.name == "recording_writer"]
    assert _descriptors() - before == set()
    monkeypatch.setattr(recording, "atomic_output", real)
    monkeypatch.setattr(recording, "_OWN_FDS", tmp_path / "no such directory")
    in_memory = tmp_path / "in_memory.rrd"
    write_recording(result, log, in_memory, RID, config)
    _assert_same_recording(piped, in_memory, tmp_path)


def test_an_encoder_that_does_not_finish_leaves_no_file(sample, tmp_path, monkeypatch):
    """When the piped stream does not end in time, the write fails with a TimeoutError (an
    OSError: the command says it in one line) and leaves nothing at the path."""
    import contextlib
    import time

    log, config, result = sample
    if not recording._OWN_FDS.is_dir():
        pytest.skip("needs /proc/self/fd (Linux): rerun writes into the pipe by that path")
    real = recording.atomic_output

    @contextlib.contextmanager
    def stalled(path):
        with real(path) as f:

            class Stalled:
                def write(self, data: bytes) -> None:
                    time.sleep(0.5)
                    f.write(data)

            yield Stalled()

    monkeypatch.setattr(recording, "atomic_output", stalled)
    monkeypatch.setattr(recording, "FLUSH_TIMEOUT_S", 0.1)
    target = tmp_path / "out.rrd"
    with pytest.raises(TimeoutError, match="did not finish"):
        write_recording(result, log, target, RID, config)
    assert list(tmp_path.iterdir()) == []


def test_a_pipe_rerun_cannot_open_falls_back_to_memory(sample, written, tmp_path, monkeypatch):
    """Where rerun's file sink cannot open the pipe, the recording is encoded in memory: the
    same recording (rerun's ``rrd compare``), and no descriptor left open."""
    import rerun as rr

    log, config, result = sample

    def refused(self, path, *args, **kwargs):
        raise RuntimeError(f"cannot open {path}")

    monkeypatch.setattr(rr.RecordingStream, "save", refused)
    before = _descriptors() if recording._OWN_FDS.is_dir() else set()
    again = tmp_path / "again.rrd"
    write_recording(result, log, again, RID, config)
    if recording._OWN_FDS.is_dir():
        assert _descriptors() - before == set()
    _assert_same_recording(written, again, tmp_path)


def test_noisy_lines_are_drawn_to_their_full_spread(written):
    """Every line is aggregated min-max where a pixel holds many samples: the viewer's default
    (the average of min and max) drew the baro innovations at about a third of their spread,
    against bands of the right size."""
    from rerun.chunk import RrdReader

    policies = {}
    for chunk in RrdReader(str(written)).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static and "SeriesLines:aggregation_policy" in batch.schema.names:
            col = pc.list_flatten(batch.column("SeriesLines:aggregation_policy")).to_pylist()
            policies[str(chunk.entity_path)] = col
    assert "/loose/innovation/baro/height" in policies
    import rerun as rr

    minmax = int(rr.components.AggregationPolicy.MinMax.value)
    assert all(v == [minmax] for v in policies.values()), policies


def test_a_height_plot_spans_its_values_not_zero():
    import rerun as rr

    w = recording._Writer(rr.RecordingStream("test", recording_id=RID, send_properties=False))
    t = np.linspace(0.0, 10.0, 50)
    w.series["/height/gnss"] = ("gnss", t, 584.0 + 0.3 * t)
    w.series["/height/loose"] = ("loose", t, 584.5 + 0.2 * t)
    lo, hi = w.value_range(["/height/**"])
    assert 583.8 < lo < 584.0 and 587.0 < hi < 587.2
    assert w.value_range(["/nothing/**"]) is None


def test_simplified_rows_draw_the_line_within_its_tolerance():
    t = np.arange(0.0, 100.0, 0.1)
    none = np.zeros(t.size, bool)
    noise = np.random.default_rng(1).uniform(-0.01, 0.01, t.size)
    v = np.interp(t, [0.0, 20.0, 50.0, 70.0, 99.9], [0.0, 5.0, -3.0, -3.0, 10.0]) + noise
    keep = recording._simplified_rows(t, v, np.array([0.05]), 0.0, none)
    assert keep[0] and keep[-1]
    assert keep.sum() < 40  # a few rows per straight piece, not 1000
    drawn = np.interp(t, t[keep], v[keep])  # the line the viewer draws through the rows kept
    assert np.all(np.abs(drawn - v) <= 0.05 + 1e-12)
    # tolerance 0: a step is written as its two ends, a flat run as its first and last row
    step = np.where(t < 50.0, 1.0, 2.0)
    last = int(np.flatnonzero(step == 1.0)[-1])
    keep = recording._simplified_rows(t, step, np.array([0.0]), 0.0, none)
    np.testing.assert_array_equal(np.flatnonzero(keep), [0, last, last + 1, t.size - 1])
    fixed = none.copy()
    fixed[[123, 777]] = True  # rows that must be written are
    keep = recording._simplified_rows(t, step, np.array([0.0]), 0.0, fixed)
    np.testing.assert_array_equal(np.flatnonzero(keep), [0, 123, last, last + 1, 777, t.size - 1])
    # a tolerance relative to the value (a band: within 0.5 % of its size) and one per row
    band = 1.0 + 0.001 * t**2 + 0.001 * np.sin(7.0 * t)
    keep = recording._simplified_rows(t, band, np.array([0.0]), 0.005, none)
    assert keep.sum() < 100
    assert np.all(np.abs(np.interp(t, t[keep], band[keep]) - band) <= 0.005 * band + 1e-12)
    tol = np.where(t < 50.0, 0.0, 0.5)
    keep = recording._simplified_rows(t, v, tol, 0.0, none)
    assert keep[t < 50.0].sum() > 400 and keep[t >= 50.0].sum() < 10


def test_minmax_rows_keep_each_bins_extremes():
    t = np.arange(0.0, 10.0, 0.01)
    v = np.sin(t) + np.random.default_rng(2).normal(0.0, 0.3, t.size)
    fixed = np.zeros(t.size, bool)
    fixed[[0, 555, t.size - 1]] = True
    keep = recording._minmax_rows(t, v, fixed, 5.0)  # bins of 0.2 s
    assert keep[fixed].all()
    bins = np.floor(t * 5.0)
    for b in np.unique(bins):
        inside = bins == b
        kept = inside & keep
        assert kept.sum() <= 2 + (inside & fixed).sum()
        assert v[kept].max() == v[inside].max() and v[kept].min() == v[inside].min()


def _document(path, entity):
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(str(path)).stream().filter(content=entity):
        batch = chunk.to_record_batch()
        if "TextDocument:text" in batch.schema.names:
            out += pc.list_flatten(batch.column("TextDocument:text")).to_pylist()
    return "\n".join(out)


def test_series_are_at_most_the_grid_rate_by_default(sample, written):
    """No series above 10 Hz (the judging grid) unless --full-rate: the 100 Hz baro and its
    innovations, the 50 Hz truth MinMax-decimated, the grid's errors whole; /notes says so."""
    log, _, result = sample
    rows = _rows(written)
    rejected = np.concatenate(
        [
            inn.t[~inn.accepted]
            for s in result.schemes.values()
            if s.diagnostics is not None
            for inn in s.diagnostics.innovations.values()
        ]
    )
    edges = np.asarray(result.gnss_gaps, float).reshape(-1)
    checked = 0
    for entity, (t, n, _) in rows.items():
        if entity.startswith("/outages"):
            continue
        tv = t[n > 0]
        # written whatever the rate: the rejected epochs and the samples at an outage's edges
        extra = np.isin(tv, rejected) | (np.abs(tv[:, None] - edges[None, :]).min(axis=1) < 0.05)
        if extra.all():
            continue
        per_second = np.bincount(np.floor(tv[~extra]).astype(np.int64))
        # 10 Hz: the grid's 10 rows (11 where one falls just before a whole second), or the
        # min and max of five 0.2 s bins (six where a second's edge cuts one)
        assert per_second.max() <= 12, f"{entity}: {per_second.max()} rows in a second"
        checked += 1
    assert checked > 100
    t, _ = _values_at(rows, "/height/baro")
    assert log.baro.t.size > 9 * t.size  # 100 Hz written at 10 Hz
    baro = result.schemes["loose"].diagnostics.innovations["baro"]
    t, _ = _values_at(rows, "/loose/innovation/baro/height")
    assert baro.t.size > 8 * t.size
    t, _ = _values_at(rows, "/truth/sensor/baro_error")
    assert log.sensor_errors.t.size > 4 * t.size
    loose = result.schemes["loose"]
    for entity in ("/loose/error/height", "/loose/error/velocity/n", "/separate/error/north"):
        t, _ = _values_at(rows, entity)  # the errors: every row of the grid
        grid = result.schemes[entity.split("/")[1]].errors.t
        np.testing.assert_array_equal(np.round(t * 1e9), np.round(grid * 1e9))
    gnss = loose.diagnostics.innovations["gnss_position"]
    t, _ = _values_at(rows, "/loose/nis/gnss_position")  # the GNSS at its own 10 Hz, whole
    np.testing.assert_array_equal(np.round(t * 1e9), np.round(gnss.t * 1e9))
    notes = _document(written, "/notes")
    assert "At most 10 Hz" in notes
    assert "| `/height/baro` | 100 |" in notes and "min and max of each 0.2 s" in notes
    assert "| `/loose/error/height` | 10 | 1499 | every sample |" in notes


def test_full_rate_keeps_every_sample(sample, tmp_path):
    log, _, _ = sample
    config = ReplayConfig(spec=load_spec("vn100"), schemes=("loose",), full_rate=True)
    result = replay_log(log, config, name=SAMPLE)
    assert recording._full_rate(result, None)  # without the config: from the result's notes
    path = tmp_path / "full.rrd"
    write_recording(result, log, path, RID, config)
    rows = _rows(path)
    loose = result.schemes["loose"]
    t, v = _values_at(rows, "/loose/error/height")
    np.testing.assert_array_equal(np.round(t * 1e9), np.round(loose.errors.t * 1e9))
    assert 1.0 / np.median(np.diff(t)) > 300.0  # the IMU's 400 Hz
    np.testing.assert_allclose(v, -loose.errors.position_n[:, 2], rtol=0, atol=1e-12)
    for entity in ("/loose/error/height/plus3sigma", "/loose/sensor/accel_bias/x"):
        assert _values_at(rows, entity)[0].size == loose.solution.nav.t.size, entity
    t, _ = _values_at(rows, "/height/baro")
    assert t.size == log.baro.t.size
    baro = loose.diagnostics.innovations["baro"]
    for entity in ("", "/plus3sigma", "/gate_minus3sigma"):
        t, _ = _values_at(rows, f"/loose/innovation/baro/height{entity}")
        np.testing.assert_array_equal(np.round(t * 1e9), np.round(baro.t * 1e9))
    t, _ = _values_at(rows, "/truth/sensor/gyro_drift/x")
    assert t.size == log.sensor_errors.t.size
    assert "Full rate" in _document(path, "/notes")


def test_recording_id_is_stable_and_reads_only_the_ends(tmp_path, monkeypatch):
    from replay.recording import recording_id

    data = bytearray(np.random.default_rng(3).integers(0, 256, 3 << 20, dtype=np.uint8))
    log = tmp_path / "log.bin"
    log.write_bytes(data)
    st = log.stat()

    def rewrite(offset: int) -> None:  # one byte changed, the size and the mtime kept
        data[offset] ^= 0xFF
        log.write_bytes(data)
        os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns))

    first = recording_id(log, "settings")
    assert first == recording_id(log, "settings")
    assert first != recording_id(log, "other settings")
    monkeypatch.chdir(tmp_path)
    assert recording_id("log.bin", "settings") == first  # the absolute path names the file
    rewrite(len(data) // 2)  # the middle is not read: the id costs two 1 MiB reads
    assert recording_id(log, "settings") == first
    rewrite(len(data) - 10)
    changed = recording_id(log, "settings")
    assert changed != first
    rewrite(10)
    assert recording_id(log, "settings") not in (first, changed)
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 1))  # touched: another id
    assert recording_id(log, "settings") not in (first, changed)
