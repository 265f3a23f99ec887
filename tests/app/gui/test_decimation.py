"""Incremental decimation: the cached bins equal a scan of every sample, and only new bins cost."""

from __future__ import annotations

import numpy as np
import pytest

from app.gui.decimation import BinnedDecimator
from app.gui.ringbuffer import RingBuffer

RATE_HZ = 1000.0


def _fill(rb: RingBuffer, rng: np.random.Generator, n: int, offset: float = 0.0) -> None:
    k = np.arange(rb.total, rb.total + n, dtype=np.float64)
    data = offset + rng.normal(size=(rb.channels, n)) + np.array([[0.0], [5.0], [-3.0]])
    rb.append(k / RATE_HZ, data)


def _reference(rb: RingBuffer, n: int, k: int, bins: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Bins aligned to absolute sample index, straight from every sample: (x, y, samples)."""
    total = rb.total
    t, v = rb.times(), rb.values()
    base = total - len(rb)
    j_end = total // k
    j0 = min(-(-(total - n) // k), j_end)
    p_start = max(j_end * k, total - n)
    if total > p_start and j_end - j0 + 1 > bins:
        j0 = j_end + 1 - bins
    edges = [(j * k, (j + 1) * k) for j in range(j0, j_end)]
    if total > p_start:
        edges.append((p_start, total))
    xs, ys = [], []
    for a, b in edges:
        seg = v[:, a - base : b - base]
        xs += [t[a - base] - t[-1], t[b - 1 - base] - t[-1]]
        ys += [seg.min(axis=1), seg.max(axis=1)]
    first = edges[0][0] if edges else total
    return np.array(xs), np.array(ys).T, total - first


def test_every_frame_equals_a_scan_of_every_sample_while_the_buffer_wraps() -> None:
    rng = np.random.default_rng(11)
    rb = RingBuffer(3, 5_000)
    bins = 50
    dec = BinnedDecimator(bins)
    fresh_bins = 0
    window = 3_000  # 3 s at 1 kHz inside a 5 s buffer
    x = np.zeros(2 * bins)
    y = np.zeros((3, 2 * bins))
    for step, n in enumerate([700, 1, 59, 1234, 61, 2500, 3, 997, 4000, 17] * 3):
        _fill(rb, rng, n)
        shown = min(window, len(rb))
        m = dec.decimate(rb, shown, window, x, y)
        k = dec.bin_size(shown, window)
        rx, ry, used = _reference(rb, shown, k, bins)
        assert m == rx.size <= 2 * bins, step
        np.testing.assert_array_equal(x[:m], rx)
        np.testing.assert_array_equal(y[:, :m], ry)
        assert x[m - 1] == 0.0  # the newest sample is always drawn
        # the statistics are those of exactly the samples drawn; sums of up to 3000 unit
        # normals in float64 agree with numpy's two-pass values to ~1e-13 relative
        v = rb.values()[:, len(rb) - used :]
        for row, st in zip(v, dec.stats("abc"), strict=True):
            assert st.n == used
            assert st.mean == pytest.approx(row.mean(), rel=1e-12, abs=1e-12)
            assert st.std == pytest.approx(row.std(ddof=1), rel=1e-12)
            assert st.peak_to_peak == np.ptp(row)
        fresh_bins = dec.computed_bins
    # each complete bin was computed once: the cache never rescanned the window
    assert fresh_bins <= rb.total // dec.bin_size(window, window) + 1


def test_a_frame_after_a_short_block_computes_only_the_bins_it_completed() -> None:
    rng = np.random.default_rng(12)
    rb = RingBuffer(3, 100_000)
    dec = BinnedDecimator(600)
    x, y = np.zeros(1200), np.zeros((3, 1200))
    _fill(rb, rng, 60_000)
    dec.decimate(rb, 60_000, 60_000, x, y)
    before = dec.computed_bins
    _fill(rb, rng, 250)  # k = 101 samples per bin: 250 samples complete 2 or 3 bins
    dec.decimate(rb, 60_000, 60_000, x, y)
    assert 2 <= dec.computed_bins - before <= 3


def test_a_cleared_buffer_is_rescanned() -> None:
    rng = np.random.default_rng(13)
    rb = RingBuffer(3, 10_000)
    dec = BinnedDecimator(20)
    x, y = np.zeros(40), np.zeros((3, 40))
    _fill(rb, rng, 5_000)
    dec.decimate(rb, 5_000, 5_000, x, y)
    t = rb.times().copy()
    rb.clear()  # as LiveStreams.set_calibration does: the same times, new values
    rb.append(t, np.full((3, t.size), 7.0))
    m = dec.decimate(rb, 5_000, 5_000, x, y)
    np.testing.assert_array_equal(y[:, :m], 7.0)
    assert all(st.std == 0.0 and st.mean == 7.0 for st in dec.stats("abc"))


def test_a_longer_window_changes_the_bin_size_and_the_result_follows() -> None:
    rng = np.random.default_rng(14)
    rb = RingBuffer(3, 20_000)
    dec = BinnedDecimator(100)
    x, y = np.zeros(200), np.zeros((3, 200))
    _fill(rb, rng, 20_000)
    dec.decimate(rb, 2_000, 2_000, x, y)
    m = dec.decimate(rb, 10_000, 10_000, x, y)
    rx, ry, _ = _reference(rb, 10_000, dec.bin_size(10_000, 10_000), 100)
    np.testing.assert_array_equal(x[:m], rx)
    np.testing.assert_array_equal(y[:, :m], ry)


def test_a_spike_survives_and_an_empty_buffer_draws_nothing() -> None:
    rb = RingBuffer(3, 10_000)
    dec = BinnedDecimator(10)
    x, y = np.zeros(20), np.zeros((3, 20))
    assert dec.decimate(rb, 0, 1_000, x, y) == 0
    assert dec.stats("abc")[0].n == 0
    data = np.zeros((3, 1_000))
    data[1, 517] = 9.0
    rb.append(np.arange(1_000) / RATE_HZ, data)
    m = dec.decimate(rb, 1_000, 1_000, x, y)
    assert y[1, :m].max() == 9.0 and y[0, :m].max() == 0.0


def test_a_cache_built_anew_fills_in_from_the_newest_bins_within_its_budget() -> None:
    rng = np.random.default_rng(15)
    rb = RingBuffer(3, 20_000)
    bins = 100
    dec = BinnedDecimator(bins, backfill_samples=2_000)  # 2000 // k=101: 19 bins a call
    x, y = np.zeros(2 * bins), np.zeros((3, 2 * bins))
    _fill(rb, rng, 15_000)
    window = 10_000
    k = dec.bin_size(window, window)
    rx, ry, _ = _reference(rb, window, k, bins)
    drawn = []
    for _ in range(8):
        before = dec.computed_bins
        m = dec.decimate(rb, window, window, x, y)
        assert dec.computed_bins - before <= 2_000 // k  # no call does more than its budget
        # what is drawn is always the newest part of the full result, exact
        np.testing.assert_array_equal(x[:m], rx[rx.size - m :])
        np.testing.assert_array_equal(y[:, :m], ry[:, ry.shape[1] - m :])
        drawn.append(m)
    assert drawn[0] < drawn[1] < drawn[2] and drawn[-1] == rx.size  # filled in over calls
