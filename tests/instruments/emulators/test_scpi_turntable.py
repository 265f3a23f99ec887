"""The real turntable driver end to end against the emulated stage, over a socket and a pty."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from instruments.drivers.turntable import BenchTurntable
from instruments.emulators.scpi_servers import serve_turntable
from instruments.errors import DeviceError
from instruments.sim.bench import VirtualBench
from tests.instruments.emulators.scpi_helpers import TRANSPORTS, wait_for_threads


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    baseline = threading.active_count()
    yield
    assert wait_for_threads(baseline) == baseline, "a server thread was left running"


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_instant_stage_places_the_bench_sensor(listen: str) -> None:
    bench = VirtualBench()
    with serve_turntable(bench, listen) as group:
        stage = BenchTurntable.open(group.urls[0], timeout_s=0.5, clock=bench.clock)
        try:
            assert "TURNTABLE" in stage.identify()
            stage.set_orientation(135.0, site="earth", mount="flipped-x")
            assert bench.orientation() == (135.0, "earth", "flipped-x")
            assert stage.orientation() == (135.0, "earth", "flipped-x")
            stage.set_orientation(-90.0)  # reported as 270 deg: the driver compares wrapped
            assert bench.orientation() == (270.0, "coil", "upright")
        finally:
            stage.close()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_motorised_stage_is_polled_until_idle(listen: str) -> None:
    # 90 deg at 45 deg/s takes 2 bench seconds; the driver polls POS? every 0.25 s on the
    # bench's clock, so it must see MOVING and wait at least those 2 s.
    bench = VirtualBench()
    with serve_turntable(bench, listen, speed_deg_per_s=45.0) as group:
        stage = BenchTurntable.open(group.urls[0], timeout_s=0.5, clock=bench.clock, poll_s=0.25)
        try:
            t0_s = bench.now()
            stage.set_orientation(90.0)
            assert bench.now() - t0_s >= 2.0
            assert bench.orientation() == (90.0, "coil", "upright")
        finally:
            stage.close()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_slow_stage_times_out_then_refuses_while_busy(listen: str) -> None:
    # 10 deg at 1 deg/s takes 10 bench seconds; the driver allows 0.5 s.
    bench = VirtualBench()
    with serve_turntable(bench, listen, speed_deg_per_s=1.0) as group:
        stage = BenchTurntable.open(
            group.urls[0], timeout_s=0.5, clock=bench.clock, poll_s=0.25, move_timeout_s=0.5
        )
        try:
            with pytest.raises(DeviceError, match=r"still MOVING 0\.5 s after 'ROT 10\.000'"):
                stage.set_orientation(10.0)
            with pytest.raises(DeviceError, match=r"refused 'SITE coil': 'ERR 3 busy"):
                stage.set_orientation(20.0)
            angle_deg, _, _ = stage.orientation()
            assert 0.0 < angle_deg < 10.0
        finally:
            stage.close()
