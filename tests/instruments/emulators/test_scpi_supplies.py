"""The real coil-supply drivers end to end against the emulators, over a real socket and a pty."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from instruments.drivers.kepco import KepcoBopSupply
from instruments.drivers.scpi import open_link
from instruments.drivers.supply import ThreeAxisSupply
from instruments.drivers.triaxis import TriaxisSupply
from instruments.emulators.scpi_servers import EmulatorGroup, serve_coil
from instruments.errors import CoilLimitError, DeviceError, LinkError
from instruments.interfaces import CoilSupply
from tests.instruments.emulators.scpi_helpers import TRANSPORTS, RecordingBench, wait_for_threads

DRIVERS = ("kepco-bop", "triaxis-scpi")

# The emulator answers "%.5E": 6 significant digits, so |reported - true| <= 5e-7 A below 1 A.
REPORT_RESOLUTION_A = 5e-7
# The bench settles to 1e-6 of a step settle_s after it, and the driver waits settle_s.
SETTLED_FRACTION = 1e-6


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    baseline = threading.active_count()
    yield
    assert wait_for_threads(baseline) == baseline, "a server thread was left running"


def open_supply(driver: str, urls: list[str], bench: RecordingBench, **kw: Any) -> ThreeAxisSupply:
    options: dict[str, Any] = {"timeout_s": 0.5, "clock": bench.clock}
    options.update(kw)
    if driver == "kepco-bop":
        return KepcoBopSupply.open(urls, **options)
    return TriaxisSupply.open(urls[0], **options)


@pytest.fixture(params=[(d, t) for d in DRIVERS for t in TRANSPORTS], ids=lambda p: "-".join(p))
def rig(request: pytest.FixtureRequest) -> Iterator[tuple[RecordingBench, EmulatorGroup, str]]:
    driver, listen = request.param
    bench = RecordingBench()
    with serve_coil(bench, driver, listen) as group:
        yield bench, group, driver


@pytest.fixture
def coil(rig: tuple[RecordingBench, EmulatorGroup, str]) -> Iterator[ThreeAxisSupply]:
    bench, group, driver = rig
    supply = open_supply(driver, group.urls, bench)
    yield supply
    supply.close()


def test_configures_and_identifies(rig: tuple[RecordingBench, EmulatorGroup, str]) -> None:
    bench, group, driver = rig
    supply = open_supply(driver, group.urls, bench)
    try:
        assert isinstance(supply, CoilSupply)
        assert "EMULATOR" in supply.identify()
        assert supply.output_on() == (False, False, False)
        np.testing.assert_array_equal(supply.setpoints_a(), np.zeros(3))
        assert supply.clear_errors() == []
    finally:
        supply.close()


def test_set_currents_reach_the_bench_and_read_back(
    rig: tuple[RecordingBench, EmulatorGroup, str], coil: ThreeAxisSupply
) -> None:
    bench = rig[0]
    target = np.array([0.3, -0.2, 0.1])
    coil.set_output(True)
    coil.set_currents(target)
    assert bench.output_on() == (True, True, True)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), target)
    # Every axis stepped at the same bench instant, settle_s before: off by 1e-6 of its step.
    np.testing.assert_allclose(
        bench.coil_currents_a(), target, rtol=0, atol=SETTLED_FRACTION * 0.3 + 1e-15
    )
    np.testing.assert_allclose(
        coil.read_currents(), bench.coil_currents_a(), rtol=0, atol=REPORT_RESOLUTION_A
    )


def test_output_off_drops_the_bench_current(
    rig: tuple[RecordingBench, EmulatorGroup, str], coil: ThreeAxisSupply
) -> None:
    bench = rig[0]
    coil.set_output(True)
    coil.set_currents(np.array([0.2, 0.2, 0.2]))
    coil.set_output(False)
    assert bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(bench.coil_currents_a(), np.zeros(3))
    np.testing.assert_array_equal(coil.read_currents(), np.zeros(3))


def test_ramp_is_bounded_on_the_bench(
    rig: tuple[RecordingBench, EmulatorGroup, str], coil: ThreeAxisSupply
) -> None:
    bench = rig[0]
    coil.set_output(True)
    t0_s = bench.now()
    target = np.array([0.5, -0.5, 0.25])
    coil.ramp_to(target, slew_a_per_s=1.0)
    # 0.5 A at 1 A/s: at least 0.5 bench seconds, never faster than 1 A/s on any axis.
    assert bench.now() - t0_s >= 0.5
    assert bench.fastest_slew_a_per_s(t0_s, np.zeros(3)) <= 1.0 * (1 + 1e-9)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), target)


def test_safe_off_leaves_the_bench_at_zero_and_off(
    rig: tuple[RecordingBench, EmulatorGroup, str], coil: ThreeAxisSupply
) -> None:
    bench = rig[0]
    coil.set_output(True)
    coil.set_currents(np.array([0.8, -0.6, 0.4]))
    t0_s = bench.now()
    coil.safe_off()
    assert bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), np.zeros(3))
    np.testing.assert_array_equal(bench.coil_currents_a(), np.zeros(3))
    assert bench.fastest_slew_a_per_s(t0_s, [0.8, -0.6, 0.4]) <= coil.max_slew_a_per_s * (1 + 1e-9)


def test_limit_refusal_reaches_nothing(
    rig: tuple[RecordingBench, EmulatorGroup, str], coil: ThreeAxisSupply
) -> None:
    bench = rig[0]
    with pytest.raises(CoilLimitError):
        coil.set_currents(np.array([0.0, 0.0, 1.2]))
    assert bench.history == []


def test_device_refusal_comes_back_typed(rig: tuple[RecordingBench, EmulatorGroup, str]) -> None:
    # The driver's limit (2 A) is above the coil's (1 A): the emulated device refuses.
    bench, group, driver = rig
    supply = open_supply(driver, group.urls, bench, max_current_a=2.0)
    try:
        with pytest.raises(DeviceError) as info:
            supply.set_currents(np.array([1.5, 0.0, 0.0]))
        assert '-222,"Data out of range"' in str(info.value) and "axis x" in str(info.value)
        np.testing.assert_array_equal(bench.coil_setpoints_a(), np.zeros(3))
        supply.set_currents(np.array([0.5, 0.0, 0.0]))  # the queue was drained: usable again
    finally:
        supply.close()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_stopped_servers_close_their_ports(listen: str) -> None:
    bench = RecordingBench()
    group = serve_coil(bench, "triaxis-scpi", listen)
    url = group.urls[0]
    link = open_link(url, timeout_s=0.5)
    link.close()
    group.stop()
    with pytest.raises(LinkError, match="could not open"):
        open_link(url, timeout_s=0.5)
