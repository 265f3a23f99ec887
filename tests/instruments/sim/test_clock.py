"""The bench clock: free-running jumps, paced follows the wall clock at its speed."""

from __future__ import annotations

import math
import threading
import time

import pytest

from instruments.errors import ConfigError
from instruments.interfaces import Clock
from instruments.sim import SimClock, WallClock


def test_both_clocks_satisfy_the_clock_protocol() -> None:
    assert isinstance(SimClock(), Clock)
    assert isinstance(SimClock(5.0), Clock)
    assert isinstance(WallClock(), Clock)


def test_free_running_clock_advances_only_when_slept_on() -> None:
    clock = SimClock()
    assert clock.free_running and clock.now() == 0.0
    wall0 = time.monotonic()
    clock.sleep(3600.0)
    clock.sleep(0.25)
    assert clock.now() == 3600.25
    clock.sleep_until(10.0)  # in the past: no change
    assert clock.now() == 3600.25
    clock.sleep_until(4000.0)
    assert clock.now() == 4000.0
    clock.sleep(-1.0)
    assert clock.now() == 4000.0
    assert time.monotonic() - wall0 < 0.1  # an hour of bench time took no wall time


def test_paced_clock_sleep_takes_duration_over_speed_of_wall_time() -> None:
    clock = SimClock(speed=10.0)
    wall0 = time.monotonic()
    t0 = clock.now()
    clock.sleep(0.2)
    wall_s = time.monotonic() - wall0
    # time.sleep never returns early; the upper bound leaves room for a loaded machine but is
    # far below the 0.2 s an unscaled sleep would take.
    assert 0.02 <= wall_s < 0.12
    assert clock.now() - t0 == pytest.approx(10.0 * (time.monotonic() - wall0), abs=0.05)
    assert clock.now() - t0 >= 0.2


def test_paced_clock_sleep_until_reaches_the_time() -> None:
    clock = SimClock(speed=50.0)
    target = clock.now() + 1.0
    clock.sleep_until(target)
    assert clock.now() >= target


@pytest.mark.parametrize("speed", [0.0, -1.0, math.nan])
def test_bad_speed_is_refused(speed: float) -> None:
    with pytest.raises(ConfigError, match="speed"):
        SimClock(speed)


def test_free_running_clock_is_thread_safe() -> None:
    clock = SimClock()

    def sleeper() -> None:
        for _ in range(2000):
            clock.sleep(0.5)

    threads = [threading.Thread(target=sleeper) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert clock.now() == 4 * 2000 * 0.5  # every sleep counted once, none lost to a race
