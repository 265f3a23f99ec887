"""Incremental min/max decimation and window statistics for the strip charts.

The strip charts show the newest ``span_s`` seconds of a ring buffer at up to 83 kHz per
channel: 10 s is 833 000 samples per curve, and scanning them all at every frame cost more
than drawing them. Instead the samples are grouped in bins of ``k`` consecutive samples aligned
to each sample's absolute index (``RingBuffer.total`` counts every sample ever appended), so a
bin, once complete, never changes: its minimum, maximum, sum and sum of squared deviations are
computed once and kept. A frame combines the cached bins of the window with the partial newest
bin, so its cost follows the samples that arrived since the last frame, not the window's length.

Each bin contributes its minimum and its maximum, in that order, at the times of its first and
last sample, so every peak stays visible. The statistics (mean, standard deviation with
ddof = 1, peak-to-peak) are exact over the samples of the bins shown, the bins combined with
Chan's parallel formula; as in ``live_view.decimate_into``, up to one bin of the window's
oldest samples (less than one bin in ``bins``) is left out of both. No Qt here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.gui.ringbuffer import RingBuffer
from app.gui.viewmodels import ChannelStats

Array = npt.NDArray[np.float64]

CHUNK_SAMPLES = 16_384
"""Samples per channel handled at once when many bins complete together."""
BACKFILL_SAMPLES = 1 << 19
"""Samples per channel a call computes at most when it builds the cache anew (~5 ms)."""


class BinnedDecimator:
    """Min/max decimation of one ring buffer's newest samples, cached bin by bin.

    Args:
        bins: bins per curve at most (two points each).
        backfill_samples: samples per channel computed at most per call when the cache has
            to be built anew (a longer window, a new calibration, a view shown again): the
            newest bins first, the older ones over the next calls, so no call blocks long.
    """

    def __init__(self, bins: int, backfill_samples: int = BACKFILL_SAMPLES) -> None:
        if bins < 1 or backfill_samples < 1:
            raise ValueError(
                f"a decimator needs bins >= 1 and backfill_samples >= 1, not {bins}, "
                f"{backfill_samples}"
            )
        self.bins = bins
        self.backfill_samples = backfill_samples
        self.computed_bins = 0
        """Complete bins computed so far (each only once while the cache holds)."""
        self._cap = bins + 2
        self._buf: RingBuffer | None = None
        self._generation = -1
        self._k = 0
        self._lo = 0  # absolute index of the oldest cached complete bin
        self._hi = 0  # one past the newest cached complete bin
        self._slots = np.zeros(0, dtype=np.int64)  # cache slots of the bins last drawn
        self._partial = 0  # samples in the partial newest bin last drawn
        self._alloc(1)

    def _alloc(self, channels: int) -> None:
        cap = self._cap
        self._min = np.zeros((channels, cap))
        self._max = np.zeros((channels, cap))
        self._sum = np.zeros((channels, cap))
        self._m2 = np.zeros((channels, cap))
        self._t_first = np.zeros(cap)
        self._t_last = np.zeros(cap)
        self._part = np.zeros((channels, 4))  # min, max, sum, m2 of the partial newest bin

    def bin_size(self, window_samples: int, nominal_samples: int) -> int:
        """Return the samples per bin for a window of this many samples (nominal: when full)."""
        # +2: a full window holds span * rate samples give or take one; k must not flip
        # between two values as it does, or the cache would be rebuilt at every frame
        return max(1, -(-max(window_samples, nominal_samples + 2) // self.bins))

    def decimate(
        self,
        buf: RingBuffer,
        window_samples: int,
        nominal_samples: int,
        x_out: Array,
        y_out: Array,
    ) -> int:
        """Write the min/max decimation of ``buf``'s newest ``window_samples`` into the arrays.

        ``x_out`` (>= 2 bins,) gets seconds relative to the newest sample, ``y_out``
        (channels, >= 2 bins) the unscaled values; ``nominal_samples`` is the window's length
        once full (span times rate), which fixes the bin size while the buffer fills. Returns
        the number of points written; ``stats`` then describes the same samples.
        """
        total = buf.total
        count = len(buf)
        n = min(window_samples, count)
        self._slots = np.zeros(0, dtype=np.int64)
        self._partial = 0
        if n == 0:
            return 0
        k = self.bin_size(n, nominal_samples)
        channels = buf.channels
        if self._min.shape[0] != channels:
            self._alloc(channels)
            self._buf = None
        if buf is not self._buf or buf.generation != self._generation or k != self._k:
            self._buf, self._generation, self._k = buf, buf.generation, k
            self._lo = self._hi = total // k
        base = total - count  # absolute index of the oldest sample in the ring
        start = total - n  # ... and of the window's oldest
        j_end = total // k  # complete bins end here; the partial newest bin starts at j_end k
        j0 = min(-(-start // k), j_end)  # the first complete bin wholly inside the window
        p_start = max(j_end * k, start)
        if total > p_start and j_end - j0 + 1 > self.bins:
            j0 = j_end + 1 - self.bins  # keep room for the partial bin
        budget = max(1, self.backfill_samples // k)
        if self._hi < j0 or j_end - self._hi > budget:
            self._lo = self._hi = j_end  # too far behind: start again from the newest bins
        values = buf.values()
        times = buf.times()
        if j_end > self._hi:
            self._compute(values, times, base, self._hi, j_end, k)
            self._hi = j_end
        if self._lo > j0:  # fill in older bins, newest first, within the budget
            a = max(j0, self._lo - budget)
            self._compute(values, times, base, a, self._lo, k)
            self._lo = a
        self._lo = max(self._lo, self._hi - self._cap)
        j0 = max(j0, self._lo)  # while filling in, only the bins computed so far are drawn

        slots = np.arange(j0, j_end, dtype=np.int64) % self._cap
        r = total - p_start
        nb = slots.size + (1 if r > 0 else 0)
        xb = x_out[: 2 * nb].reshape(nb, 2)
        yb = y_out[:channels, : 2 * nb].reshape(channels, nb, 2)
        if slots.size:
            np.take(self._t_first, slots, out=xb[: slots.size, 0])
            np.take(self._t_last, slots, out=xb[: slots.size, 1])
            np.take(self._min, slots, axis=1, out=yb[:, : slots.size, 0])
            np.take(self._max, slots, axis=1, out=yb[:, : slots.size, 1])
        if r > 0:
            seg = values[:, p_start - base :]
            p = self._part
            np.min(seg, axis=1, out=p[:, 0])
            np.max(seg, axis=1, out=p[:, 1])
            np.sum(seg, axis=1, out=p[:, 2])
            p[:, 3] = np.sum((seg - (p[:, 2] / r)[:, None]) ** 2, axis=1)
            xb[-1, 0] = times[p_start - base]
            xb[-1, 1] = times[-1]
            yb[:, -1, 0] = p[:, 0]
            yb[:, -1, 1] = p[:, 1]
        xb -= times[-1]
        self._slots, self._partial = slots, r
        return 2 * nb

    def _compute(
        self, values: Array, times: Array, base: int, j_from: int, j_to: int, k: int
    ) -> None:
        """Compute and cache complete bins ``j_from .. j_to - 1`` (at most ``cap`` of them)."""
        j_from = max(j_from, j_to - self._cap)
        # a few bins at a time: the deviations' temporary stays in cache (a whole 10 s window
        # at once took 90 ms, most of it faulting in fresh memory for the temporaries)
        step = max(1, CHUNK_SAMPLES // k)
        for a in range(j_from, j_to, step):
            b = min(a + step, j_to)
            lo = a * k - base
            seg = values[:, lo : lo + (b - a) * k].reshape(values.shape[0], b - a, k)
            slots = np.arange(a, b, dtype=np.int64) % self._cap
            sums = seg.sum(axis=2)
            self._min[:, slots] = seg.min(axis=2)
            self._max[:, slots] = seg.max(axis=2)
            self._sum[:, slots] = sums
            self._m2[:, slots] = np.sum((seg - (sums / k)[:, :, None]) ** 2, axis=2)
            self._t_first[slots] = times[lo : lo + (b - a) * k : k]
            self._t_last[slots] = times[lo + k - 1 : lo + (b - a) * k : k]
        self.computed_bins += j_to - j_from

    def stats(self, names: Sequence[str]) -> list[ChannelStats]:
        """Return mean, std (ddof = 1) and peak-to-peak per channel of the samples last drawn."""
        slots, k, r = self._slots, self._k, self._partial
        nb = slots.size
        n_total = nb * k + r
        out = []
        for c, name in enumerate(names):
            if n_total == 0:
                out.append(ChannelStats(name, math.nan, math.nan, math.nan, 0))
                continue
            counts = np.full(nb, float(k))
            sums = self._sum[c, slots]
            m2 = self._m2[c, slots]
            mins = self._min[c, slots]
            maxs = self._max[c, slots]
            if r > 0:
                p = self._part[c]
                counts = np.append(counts, float(r))
                sums = np.append(sums, p[2])
                m2 = np.append(m2, p[3])
                mins = np.append(mins, p[0])
                maxs = np.append(maxs, p[1])
            mean = float(sums.sum() / n_total)
            # Chan et al.: M2 of the union = sum of the bins' M2 + n_j (mean_j - mean)^2
            spread = float(m2.sum() + np.sum(counts * (sums / counts - mean) ** 2))
            std = math.sqrt(spread / (n_total - 1)) if n_total > 1 else math.nan
            out.append(ChannelStats(name, mean, std, float(maxs.max() - mins.min()), n_total))
        return out
