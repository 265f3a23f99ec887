"""The live streams behind the Live and Compass tabs: raw and calibrated ring buffers.

Every block the worker delivers is appended here on the GUI thread (a few vectorised numpy
operations); the redraw timer only reads. The calibrated buffer is kept in step with the raw one
(NaN without a calibration) and recomputed from the raw samples when the calibration changes, so
the charts always show one consistent ``B = A (V - o)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.gui.ringbuffer import RingBuffer
from app.live import LiveField, Reading

Array = npt.NDArray[np.float64]

HISTORY_S = 60.0
"""Seconds of samples the strip charts keep (whatever their visible window)."""
RECOMPUTE_CHUNK = 65_536
"""Samples recomputed at once when the calibration changes."""


class LiveStreams:
    """Raw outputs (3 rows, volts) and calibrated field (Bx, By, Bz, |B|, tesla) over time.

    Args:
        rate_hz: the DAQ's sample rate (sizes the buffers for ``history_s``).
        calibration: a calibration.json dict, or None for raw volts only.
        history_s: seconds kept.
    """

    def __init__(
        self,
        rate_hz: float = 1000.0,
        calibration: Mapping[str, Any] | None = None,
        history_s: float = HISTORY_S,
    ) -> None:
        self.history_s = history_s
        self.live = LiveField(calibration)
        self.resize(rate_hz)

    def resize(self, rate_hz: float) -> None:
        """Make empty buffers for ``rate_hz`` samples per second."""
        self.rate_hz = float(rate_hz)
        capacity = max(16, round(self.history_s * self.rate_hz))
        self.raw = RingBuffer(3, capacity)
        self.field = RingBuffer(4, capacity)
        self._offset_s = 0.0
        self._last_t = -math.inf

    @property
    def received(self) -> int:
        """Return the number of samples appended since the buffers were made."""
        return self.raw.total

    def set_calibration(self, calibration: Mapping[str, Any] | None) -> None:
        """Use ``calibration`` from now on and recompute the field of every sample kept."""
        self.live = LiveField(calibration)
        # straight from views of the raw buffer, a chunk at a time: copying 60 s at 83 kHz
        # whole and computing on it took 1.5 s of fresh temporaries; chunks take 0.2 s
        t, v = self.raw.times(), self.raw.values()
        self.field.clear()
        for lo in range(0, t.size, RECOMPUTE_CHUNK):
            hi = lo + RECOMPUTE_CHUNK
            self.field.append(t[lo:hi], self._field_rows(v[:, lo:hi]))

    def append(self, t_s: npt.ArrayLike, raw_v: npt.ArrayLike) -> None:
        """Append (N,) DAQ timestamps and (3, N) raw volts; a restarted DAQ clock is continued."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        v = np.asarray(raw_v, dtype=np.float64)
        if t.size == 0:
            return
        if t[0] + self._offset_s <= self._last_t:
            # a new acquisition restarted its clock: keep the time axis running on
            self._offset_s = self._last_t + 1.0 / self.rate_hz - t[0]
        t = t + self._offset_s
        self._last_t = float(t[-1])
        self.raw.append(t, v)
        self.field.append(t, self._field_rows(v))

    def _field_rows(self, v: Array) -> Array:
        if not self.live.calibrated:
            return np.full((4, v.shape[1]), np.nan)
        b = self.live.field_t(v)
        return np.vstack([b, np.sqrt(np.einsum("ij,ij->j", b, b))])

    def latest(self, span_s: float = 0.25) -> Reading | None:
        """Return the Reading of the mean over the newest ``span_s`` seconds (None if empty)."""
        _, v = self.raw.window(span_s)
        if v.shape[1] == 0:
            return None
        return self.live.read(v)
