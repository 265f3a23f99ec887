"""Clocks: the virtual bench's own time (free-running or paced) and the wall clock for hardware.

``SimClock(speed=math.inf)`` is free-running: its time stands still until something sleeps on it
or the virtual DAQ asks for samples beyond now, then it jumps, so a whole calibration runs as fast
as the CPU allows. ``SimClock(speed=X)`` is paced: bench time is X times the wall time elapsed
since the clock was made, and ``sleep(dt)`` really sleeps ``dt / X`` seconds. Both start at 0 s.
"""

from __future__ import annotations

import math
import threading
import time

from instruments.errors import ConfigError


class SimClock:
    """The virtual bench's clock: free-running (speed = inf) or paced at ``speed`` x real time.

    Args:
        speed: bench seconds per wall second; ``math.inf`` runs as fast as the CPU allows.
    """

    def __init__(self, speed: float = math.inf) -> None:
        if not speed > 0 or math.isnan(speed):
            raise ConfigError(
                f"clock speed = {speed} must be > 0 (bench seconds per wall second), "
                "or inf to run as fast as possible."
            )
        self._speed = float(speed)
        self._lock = threading.Lock()
        self._t_s = 0.0
        self._wall0_s = time.monotonic()

    @property
    def speed(self) -> float:
        """Return bench seconds per wall second (inf when free-running)."""
        return self._speed

    @property
    def free_running(self) -> bool:
        """True when time advances only by sleeps and DAQ reads (speed = inf)."""
        return math.isinf(self._speed)

    def now(self) -> float:
        """Return the bench time in seconds since the clock was made."""
        if self.free_running:
            with self._lock:
                return self._t_s
        return (time.monotonic() - self._wall0_s) * self._speed

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` bench seconds (free-running: advance time at once)."""
        if not duration_s > 0:
            return
        if self.free_running:
            with self._lock:
                self._t_s += float(duration_s)
            return
        time.sleep(duration_s / self._speed)

    def sleep_until(self, t_s: float) -> None:
        """Wait until the bench time is at least ``t_s`` seconds (free-running: jump to it)."""
        if self.free_running:
            with self._lock:
                self._t_s = max(self._t_s, float(t_s))
            return
        while True:
            remaining_s = t_s - self.now()
            if remaining_s <= 0:
                return
            time.sleep(remaining_s / self._speed)


class WallClock:
    """The wall clock (time.monotonic / time.sleep), for real hardware.

    ``scale`` > 1 is for an emulated bench that runs ``scale`` times faster than real time
    (``fluxcal bench --speed X``): the clock then counts the bench's seconds, so settling and
    averaging times mean the same on both sides. Real hardware uses 1.
    """

    def __init__(self, scale: float = 1.0) -> None:
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale = {scale} must be a positive finite number")
        self.scale = float(scale)

    def now(self) -> float:
        """Return monotonic time in seconds (bench seconds when scaled)."""
        return time.monotonic() * self.scale

    def sleep(self, duration_s: float) -> None:
        """Sleep ``duration_s`` seconds of this clock (duration_s / scale wall seconds)."""
        if duration_s > 0:
            time.sleep(duration_s / self.scale)

    def sleep_until(self, t_s: float) -> None:
        """Sleep until ``now()`` reaches ``t_s``."""
        while (remaining_s := t_s - self.now()) > 0:
            time.sleep(remaining_s / self.scale)
