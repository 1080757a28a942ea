"""Time alignment: cleaning, unwrapping, boots, offsets, resampling (jittered, missing samples)."""

import numpy as np

from replay.rotation import quat_from_euler
from replay.timebase import (
    boot_segments,
    clean_times,
    fit_offset_us,
    interp_columns,
    interp_quaternions,
    unwrap_counter,
)


def test_clean_times_drops_bad_stamps_and_keeps_real_gaps():
    rng = np.random.default_rng(11)
    t = np.arange(1000) * 0.01 + rng.uniform(-0.002, 0.002, 1000)  # jittered 100 Hz
    t = np.delete(t, [100, 101, 102])  # missing samples: a short real gap
    bad = t.copy()
    bad[200] = np.nan
    bad[300] = bad[299]  # duplicate
    bad[400] = bad[398] - 0.5  # goes backwards
    bad[500] = bad[499] + 1e5  # corrupted stamp far in the future, then back on the timeline
    bad = np.concatenate([bad, bad[-1] + 120 + np.arange(50) * 0.01])  # a real 2-minute gap
    c = clean_times(bad)
    assert (c.non_finite, c.duplicate, c.backwards, c.jump) == (1, 1, 1, 1)
    kept = bad[c.keep]
    assert np.all(np.diff(kept) > 0)
    assert kept.size == bad.size - 4
    assert kept[-1] == bad[-1]  # the real gap is kept


def test_clean_times_on_a_clean_stream_keeps_everything():
    t = np.arange(10000) / 400.0
    c = clean_times(t)
    assert c.keep.all() and c.counts() == {}


def test_unwrap_counter():
    ms = (np.arange(0, 10_000_000_000, 7_000_000) % 2**32).astype(np.uint32)
    np.testing.assert_array_equal(unwrap_counter(ms, 32), np.arange(0, 10_000_000_000, 7_000_000))


def test_boot_segments_and_offset():
    boot = np.concatenate([np.arange(0, 100_000_000, 250_000), np.arange(0, 50_000_000, 250_000)])
    rng = np.random.default_rng(12)
    latency = rng.uniform(0, 300_000, boot.size).astype(np.int64)  # telemetry latency < 0.3 s
    record = (
        np.concatenate([1_700_000_000_000_000 + boot[:400], 1_700_000_200_000_000 + boot[400:]])
        + latency
    )
    seg = boot_segments(record, boot)
    np.testing.assert_array_equal(seg, np.repeat([0, 1], [400, 200]))
    offset = fit_offset_us(record[:400], boot[:400])
    assert abs(offset - (1_700_000_000_000_000 + 150_000)) < 30_000
    # an isolated corrupted stamp does not start a new boot
    boot[100] += 10**9
    assert boot_segments(record[:400], boot[:400]).max() == 0


def test_interpolation_with_gaps_and_quaternions():
    t = np.array([0.0, 1.0, 2.0, 10.0, 11.0])
    v = np.column_stack([t, 2 * t])
    out = interp_columns(np.array([-1.0, 0.5, 5.0, 10.5]), t, v, max_gap_s=2.0)
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    np.testing.assert_allclose(out[1], [0.5, 1.0])
    np.testing.assert_allclose(out[3], [10.5, 21.0])
    yaw = np.radians([170.0, 179.0, -172.0])  # across +-180 deg
    q = quat_from_euler(np.zeros(3), np.zeros(3), yaw)
    q[1] *= -1  # the same attitude with the other sign
    mid = interp_quaternions(np.array([1.5]), np.arange(3.0), q)
    np.testing.assert_allclose(abs(mid[0, 0]), abs(np.cos(np.radians(183.5) / 2)), atol=1e-4)


def test_a_shifted_stamp_lands_on_the_clocks_own_instant():
    """Fixes stamped 110 ms after their validity on a microsecond clock: shifted back, each is
    the IMU sample time it was taken at, exactly (plain subtraction misses by 1e-15 s)."""
    from replay.timebase import shifted

    us = np.arange(1_000_000, 60_000_000, 200_011, dtype=np.int64)
    imu_t = us / 1e6
    stamped = (us + 110_000) / 1e6
    assert np.any(stamped - 0.11 != imu_t)  # what rounding is for
    np.testing.assert_array_equal(shifted(stamped, 0.11), imu_t)


def test_spans_merge_where_they_touch_or_lie_within_the_gap():
    from replay.timebase import inside_spans, merge_spans

    assert merge_spans([0.0, 1.0, 5.0], [2.0, 3.0, 6.0]) == [(0.0, 3.0), (5.0, 6.0)]
    assert merge_spans([0.0, 0.5], [0.2, 0.9], gap_s=0.3) == [(0.0, 0.9)]
    assert merge_spans([0.0, 0.5], [0.2, 0.9], gap_s=0.2) == [(0.0, 0.2), (0.5, 0.9)]
    assert merge_spans([0.0, 0.5], [3.0, 1.0]) == [(0.0, 3.0)]  # an interval inside another
    assert merge_spans([], []) == []
    np.testing.assert_array_equal(
        inside_spans([0.0, 1.0, 2.5, 5.0], [(0.0, 1.0), (5.0, 6.0)]), [True, True, False, True]
    )
