"""Ring buffers: every sample kept in order, views without copies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.gui.ringbuffer import RingBuffer


def _block(start: int, n: int, channels: int = 3) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(start, start + n, dtype=np.float64)
    return k / 1000.0, np.vstack([k + 1000.0 * c for c in range(channels)])


def test_appends_wrap_around_and_keep_the_newest_in_order() -> None:
    rb = RingBuffer(3, 10)
    total = 0
    for n in (3, 4, 5, 1, 7):  # crosses the end of the buffer twice
        t, d = _block(total, n)
        rb.append(t, d)
        total += n
    assert rb.total == total == 20
    assert len(rb) == 10
    np.testing.assert_array_equal(rb.times(), np.arange(10, 20) / 1000.0)
    np.testing.assert_array_equal(rb.values()[2], np.arange(10, 20) + 2000.0)


def test_a_block_longer_than_the_buffer_keeps_its_tail() -> None:
    rb = RingBuffer(2, 8)
    t, d = _block(0, 30, channels=2)
    rb.append(t, d)
    assert rb.total == 30
    np.testing.assert_array_equal(rb.values()[0], np.arange(22, 30))


def test_views_share_memory_and_window_selects_by_time() -> None:
    rb = RingBuffer(3, 100)
    t, d = _block(0, 250)
    for k in range(0, 250, 25):
        rb.append(t[k : k + 25], d[:, k : k + 25])
    times, values = rb.window(0.0095)  # the newest 10 samples (1 ms apart) span 9 ms
    assert times.size == 10 and values.shape == (3, 10)
    np.testing.assert_array_equal(values[0], np.arange(240, 250))
    assert np.shares_memory(values, rb.values())  # a view: the redraw copies nothing twice
    assert rb.latest_time() == pytest.approx(0.249)


def test_shape_mismatch_and_bad_sizes_are_refused() -> None:
    rb = RingBuffer(3, 4)
    with pytest.raises(ValueError, match="expected \\(3, 2\\)"):
        rb.append([0.0, 1.0], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="capacity"):
        RingBuffer(3, 0)
    assert math.isnan(rb.latest_time())
