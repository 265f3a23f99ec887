"""The strip charts: min/max decimation keeps every peak; pausing freezes the view, not the data."""

from __future__ import annotations

from typing import Any

import numpy as np

from app.gui.live_view import DISPLAY_POINTS, LiveView, decimate_into
from app.gui.streams import LiveStreams


def test_decimation_keeps_every_bin_extreme_aligned_to_the_newest_sample() -> None:
    rng = np.random.default_rng(3)
    n = 10_007
    t = np.arange(n) / 1000.0
    data = rng.normal(size=(2, n))
    data[0, 5_000] = 40.0  # a spike must survive
    data[1, -1] = -30.0  # and so must the newest sample's dip
    x = np.zeros(DISPLAY_POINTS)
    y = np.zeros((2, DISPLAY_POINTS))
    m = decimate_into(t, data, x, y, scale=2.0)
    assert m <= DISPLAY_POINTS and m % 2 == 0
    assert y[0, :m].max() == 80.0 and y[1, :m].min() == -60.0
    assert x[m - 1] == 0.0  # the last bin ends at the newest sample
    # every bin's min and max are the extremes of its samples
    k = -(-n // (DISPLAY_POINTS // 2))
    bins = m // 2
    seg = data[:, n - bins * k :].reshape(2, bins, k)
    np.testing.assert_array_equal(y[:, 0:m:2], 2.0 * seg.min(axis=2))
    np.testing.assert_array_equal(y[:, 1:m:2], 2.0 * seg.max(axis=2))


def test_short_windows_pass_through_unchanged() -> None:
    t = np.arange(10) / 10.0
    data = np.arange(30.0).reshape(3, 10)
    x = np.zeros(DISPLAY_POINTS)
    y = np.zeros((3, DISPLAY_POINTS))
    assert decimate_into(t, data, x, y, 1e3) == 10
    np.testing.assert_allclose(x[:10], t - t[-1])
    np.testing.assert_array_equal(y[:, :10], data * 1e3)


def test_pause_freezes_the_charts_while_samples_keep_arriving(qtbot: Any) -> None:
    streams = LiveStreams(rate_hz=1000.0, history_s=5.0)
    view = LiveView(streams)
    qtbot.addWidget(view)
    view.resize(1100, 600)
    view.show()
    qtbot.waitExposed(view)
    streams.append(np.arange(500) / 1000.0, np.full((3, 500), 0.01))
    view.redraw_now()
    before = view.raw_curves[0].getData()[1].copy()
    assert before.size == 500 and view.stats_table.item(0, 0).text() == "10"  # 10 mV
    view.set_paused(True)
    streams.append(np.arange(500, 1000) / 1000.0, np.full((3, 500), 0.02))
    view.redraw()
    np.testing.assert_array_equal(view.raw_curves[0].getData()[1], before)
    assert streams.received == 1000  # nothing was dropped while paused
    view.set_paused(False)
    after = view.raw_curves[0].getData()[1]
    assert after.size == 1000 and after[-1] == 20.0
    assert view.raw_plots[0].getAxis("left").labelText == "V1 (mV)"
    view.timer.stop()


def test_a_long_fast_window_is_drawn_from_cached_bins_with_every_sample_in_its_statistics(
    qtbot: Any,
) -> None:
    rate_hz = 20_000.0
    streams = LiveStreams(rate_hz=rate_hz, history_s=12.0)
    view = LiveView(streams)
    qtbot.addWidget(view)
    view.resize(1100, 600)
    view.show()
    qtbot.waitExposed(view)
    view.timer.stop()
    rng = np.random.default_rng(5)
    block = 1_000
    for i in range(220):  # 11 s, more than the 10 s window
        k = np.arange(i * block, (i + 1) * block)
        v = 0.2 + 1e-3 * rng.normal(size=(3, block))
        if i == 150:
            v[2, 123] = 0.5  # a single-sample spike must reach the chart
        streams.append(k / rate_hz, v)
    view.redraw_now()
    y = view.raw_curves[2].getData()[1]
    assert y.size <= DISPLAY_POINTS and y.max() == 500.0  # mV
    # the statistics cover the samples drawn: the 10 s window less under one bin (k = 334)
    shown = int(view.count_label.text().split()[0])
    assert 200_000 - 334 < shown <= 200_001
    v1 = streams.raw.values()[0, -shown:]
    assert view.stats_table.item(0, 0).text() == f"{v1.mean() * 1e3:.5g}"
    assert view.stats_table.item(0, 1).text() == f"{v1.std(ddof=1) * 1e3:.5g}"
    before = view._raw_bins.computed_bins
    streams.append(np.arange(220_000, 220_700) / rate_hz, np.full((3, 700), 0.2))
    view.redraw()
    assert view._raw_bins.computed_bins - before <= 3  # only the bins the block completed
