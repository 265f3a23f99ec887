"""Shared helpers of the serial-emulator tests: leak checks and a bench that records setpoints."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np

from instruments.sim.bench import VirtualBench
from instruments.sim.scenario import load_scenario

TRANSPORTS = ("127.0.0.1:0", "pty")
"""Every end-to-end test runs over a real loopback TCP socket and over a real pty."""


def wait_for_threads(baseline: int, timeout_s: float = 5.0) -> int:
    """Wait until no more than ``baseline`` threads run; return the count."""
    deadline = time.monotonic() + timeout_s
    while threading.active_count() > baseline and time.monotonic() < deadline:
        time.sleep(0.01)
    return threading.active_count()


class RecordingBench(VirtualBench):
    """A virtual bench that records (bench time, setpoints) at every coil setpoint change."""

    def __init__(self) -> None:
        super().__init__(load_scenario())
        self.history: list[tuple[float, np.ndarray]] = []

    def set_coil_currents(self, currents_a: Sequence[float] | np.ndarray) -> None:
        super().set_coil_currents(currents_a)
        self.history.append((self.now(), self.coil_setpoints_a()))

    def fastest_slew_a_per_s(self, since_s: float, start_a: Sequence[float]) -> float:
        """Return the fastest |change| / interval of any axis's setpoint since ``since_s``, A/s.

        Each axis is followed on its own, from ``start_a`` at ``since_s``: the driver sets the
        axes one after another, so changes of different axes share a bench instant.
        """
        fastest = 0.0
        for j in range(3):
            last_t, last_a = since_s, float(start_a[j])
            for t, values in self.history:
                if t < since_s or values[j] == last_a:
                    continue
                if t <= last_t:
                    return float("inf")
                fastest = max(fastest, abs(values[j] - last_a) / (t - last_t))
                last_t, last_a = t, float(values[j])
        return fastest
