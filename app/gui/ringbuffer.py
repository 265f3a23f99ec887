"""Preallocated ring buffers for the strip charts: every sample kept, views without copies.

Each sample is written twice, at ``i`` and ``i + capacity`` of a buffer twice the capacity, so
the newest ``count`` samples are always one contiguous slice: the redraw timer reads a view, and
appending never allocates. No Qt here, so the tests drive it directly.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


class RingBuffer:
    """The newest ``capacity`` samples of ``channels`` signals with their timestamps.

    Args:
        channels: number of signals (rows).
        capacity: samples kept per signal.
    """

    def __init__(self, channels: int, capacity: int) -> None:
        if channels < 1 or capacity < 1:
            raise ValueError(
                f"a ring buffer needs channels >= 1 and capacity >= 1, not {channels}, {capacity}"
            )
        self.channels = channels
        self.capacity = capacity
        self._data = np.zeros((channels, 2 * capacity), dtype=np.float64)
        self._t = np.zeros(2 * capacity, dtype=np.float64)
        self._head = 0  # where the next sample goes, in [0, capacity)
        self._count = 0
        self.total = 0  # samples ever appended (none is dropped before it was stored)
        self.generation = 0  # bumped by clear(): what was derived from older samples is stale

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        """Forget every sample (the total count is kept)."""
        self._head = 0
        self._count = 0
        self.generation += 1

    def append(self, t_s: npt.ArrayLike, data: npt.ArrayLike) -> None:
        """Append (N,) timestamps in seconds and the (channels, N) samples taken at them."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        d = np.asarray(data, dtype=np.float64)
        if d.shape != (self.channels, t.size):
            raise ValueError(
                f"ring buffer append: data has shape {d.shape}, expected "
                f"({self.channels}, {t.size}) to match the timestamps"
            )
        self.total += t.size
        cap = self.capacity
        if t.size >= cap:  # only the newest capacity samples can be kept
            t, d = t[-cap:], d[:, -cap:]
        n = t.size
        first = min(n, cap - self._head)
        for lo, hi, src in (
            (self._head, self._head + first, slice(0, first)),
            (0, n - first, slice(first, n)),
        ):
            if hi <= lo:
                continue
            self._t[lo:hi] = t[src]
            self._t[lo + cap : hi + cap] = t[src]
            self._data[:, lo:hi] = d[:, src]
            self._data[:, lo + cap : hi + cap] = d[:, src]
        self._head = (self._head + n) % cap
        self._count = min(cap, self._count + n)

    def times(self) -> Array:
        """Return a (count,) view of the timestamps, oldest first (valid until the next append)."""
        end = self._head + self.capacity
        return self._t[end - self._count : end]

    def values(self) -> Array:
        """Return a (channels, count) view of the samples, oldest first."""
        end = self._head + self.capacity
        return self._data[:, end - self._count : end]

    def latest_time(self) -> float:
        """Return the newest timestamp in seconds (NaN when empty)."""
        return float(self.times()[-1]) if self._count else float("nan")

    def window(self, span_s: float) -> tuple[Array, Array]:
        """Return views (t (n,), data (channels, n)) of the newest ``span_s`` seconds."""
        t = self.times()
        if t.size == 0:
            return t, self.values()
        start = int(np.searchsorted(t, t[-1] - span_s, side="left"))
        return t[start:], self.values()[:, start:]
