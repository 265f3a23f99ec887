"""Serial link faults end to end: each gives its typed error, and safe_off still zeroes the coils.

The faults are injected the way ``fluxcal bench --fault`` does, through the bench's fault list,
and the emulators act on them; the drivers see only what a real link would show.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from instruments.drivers.kepco import KepcoBopSupply
from instruments.drivers.supply import ThreeAxisSupply
from instruments.drivers.triaxis import TriaxisSupply
from instruments.emulators.scpi_servers import EmulatorGroup, FaultSettings, serve_coil
from instruments.errors import DeviceError, LinkError, ReadbackError
from tests.instruments.emulators.scpi_helpers import TRANSPORTS, RecordingBench, wait_for_threads

TIMEOUT_S = 0.15
FAULTS = FaultSettings(
    drop_s=0.4,
    garbage_replies=3,  # = 1 + the driver's 2 retries: every attempt of one query is garbled
    slow_s=1.5,  # longer than the driver's three patient attempts (~1.2 s)
    reply_delay_s=0.25,  # > TIMEOUT_S: each reply misses its read
)


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    baseline = threading.active_count()
    yield
    assert wait_for_threads(baseline) == baseline, "a server thread was left running"


class Rig:
    """A bench, its emulated supply and the real driver on it, energised at ``START_A``."""

    START_A = np.array([0.4, -0.3, 0.2])

    def __init__(self, driver: str, listen: str, faults: FaultSettings, **options: Any) -> None:
        self.bench = RecordingBench()
        self.group: EmulatorGroup = serve_coil(self.bench, driver, listen, faults=faults)  # type: ignore[arg-type]
        opts: dict[str, Any] = {"timeout_s": TIMEOUT_S, "clock": self.bench.clock}
        opts.update(options)
        if driver == "kepco-bop":
            self.coil: ThreeAxisSupply = KepcoBopSupply.open(self.group.urls, **opts)
        else:
            self.coil = TriaxisSupply.open(self.group.urls[0], **opts)
        self.coil.set_output(True)
        self.coil.set_currents(self.START_A)

    def assert_safe(self) -> None:
        assert self.bench.output_on() == (False, False, False)
        np.testing.assert_array_equal(self.bench.coil_currents_a(), np.zeros(3))
        np.testing.assert_array_equal(self.bench.coil_setpoints_a(), np.zeros(3))

    def close(self) -> None:
        self.coil.close()
        self.group.stop()


@pytest.fixture
def make_rig() -> Iterator[Any]:
    rigs: list[Rig] = []

    def make(driver: str, listen: str, faults: FaultSettings = FAULTS, **options: Any) -> Rig:
        rig = Rig(driver, listen, faults, **options)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


@pytest.mark.parametrize("listen", TRANSPORTS)
@pytest.mark.parametrize("driver", ["kepco-bop", "triaxis-scpi"])
def test_link_drop_is_a_link_error_and_safe_off_works_when_it_is_back(
    make_rig: Any, driver: str, listen: str
) -> None:
    rig = make_rig(driver, listen)
    rig.bench.inject_fault("coil-link-drop")
    with pytest.raises(LinkError) as info:
        rig.coil.set_currents(np.array([0.1, 0.1, 0.1]))
    message = str(info.value)
    assert "axis x" in message  # the first axis sent to meets the dead link
    # socket: the emulator hangs up; pty: nothing answers any more (a pulled cable).
    assert (
        ("link failed" in message or "down" in message)
        if "socket" in rig.group.urls[0]
        else ("no reply" in message)
    )
    time.sleep(FAULTS.drop_s)  # the link comes back
    rig.coil.safe_off()
    rig.assert_safe()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_garbage_is_a_link_error_naming_the_reply(make_rig: Any, listen: str) -> None:
    rig = make_rig("kepco-bop", listen)
    rig.bench.inject_fault("coil-garbage")
    with pytest.raises(LinkError) as info:
        rig.coil.read_currents()
    message = str(info.value)
    assert "Kepco BOP axis x: garbled reply b" in message and "'MEAS:CURR?'" in message
    assert "failed 3 times" in message
    rig.coil.safe_off()  # the burst is over: the next replies are clean
    rig.assert_safe()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_a_short_garbage_burst_is_absorbed_by_the_retry(make_rig: Any, listen: str) -> None:
    rig = make_rig("triaxis-scpi", listen, FaultSettings(garbage_replies=1))
    rig.bench.inject_fault("coil-garbage")
    np.testing.assert_allclose(rig.coil.read_currents(), Rig.START_A, atol=2e-3)
    assert rig.group.servers[0].episodes == ["coil-garbage"]


@pytest.mark.parametrize("listen", TRANSPORTS)
@pytest.mark.parametrize("driver", ["kepco-bop", "triaxis-scpi"])
def test_device_error_names_axis_command_and_entry(make_rig: Any, driver: str, listen: str) -> None:
    rig = make_rig(driver, listen)
    rig.bench.inject_fault("coil-error")
    with pytest.raises(DeviceError) as info:
        rig.coil.set_currents(np.array([0.1, 0.1, 0.1]))
    message = str(info.value)
    assert '-300,"Device-specific error"' in message and "axis x" in message
    assert "CURR 0.100000'" in message
    rig.coil.safe_off()
    rig.assert_safe()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_late_replies_time_out_and_do_not_poison_the_link(make_rig: Any, listen: str) -> None:
    rig = make_rig("kepco-bop", listen)
    start_s = time.monotonic()
    rig.bench.inject_fault("coil-slow")
    with pytest.raises(LinkError, match=r"axis x: no reply to 'MEAS:CURR\?' within 0\.15 s"):
        rig.coil.read_currents()
    # Wait out the episode and the last late reply; the driver drops what is still stale.
    time.sleep(max(0.0, start_s + FAULTS.slow_s + FAULTS.reply_delay_s - time.monotonic()))
    np.testing.assert_allclose(rig.coil.read_currents(), Rig.START_A, atol=2e-3)
    rig.coil.safe_off()
    rig.assert_safe()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_slow_slew_makes_the_readback_lag(make_rig: Any, listen: str) -> None:
    # The output slews at 0.05 A/s of bench time; a 0.3 A step needs 6 s, the driver allows
    # settle_s + readback_timeout_s = 0.2 + 0.5 s: the readback is still ~0.27 A short.
    slow = FaultSettings(slow_mode="slew", slow_slew_a_per_s=0.05, slow_s=0.5)
    rig = make_rig("kepco-bop", listen, slow, readback_timeout_s=0.5)
    rig.bench.inject_fault("coil-slow")
    with pytest.raises(ReadbackError) as info:
        rig.coil.set_currents(np.array([0.7, -0.3, 0.2]))
    message = str(info.value)
    assert "axis x" in message and "setpoint +0.700000 A" in message
    reading_a = float(message.split(" reads ")[1].split(" A")[0])
    assert 0.4 < reading_a < 0.5  # 0.4 A + at most 0.05 A/s x 0.7 s (plus settling lag)
    rig.coil.safe_off()  # output off drops the current at once, even while slewing slowly
    assert rig.bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(rig.bench.coil_currents_a(), np.zeros(3))


def test_faults_count_from_the_first_connection(make_rig: Any) -> None:
    rig = make_rig("kepco-bop", "127.0.0.1:0")
    first_s = rig.group.first_connection_s
    assert first_s is not None and 0.0 <= first_s <= rig.bench.now()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_a_fault_triggered_on_one_link_names_that_axis(make_rig: Any, listen: str) -> None:
    rig = make_rig("kepco-bop", listen)
    rig.group.servers[1].trigger("coil-link-drop")  # only the y supply's link goes down
    with pytest.raises(LinkError, match="axis y"):
        rig.coil.set_currents(np.array([0.1, 0.1, 0.1]))
    # x was set before y failed; z was never sent to.
    np.testing.assert_array_equal(rig.bench.coil_setpoints_a(), [0.1, -0.3, 0.2])
    time.sleep(FAULTS.drop_s)
    rig.coil.safe_off()
    rig.assert_safe()
    assert [s.episodes for s in rig.group.servers] == [[], ["coil-link-drop"], []]


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_replies_cut_short_are_a_link_error_naming_the_partial_reply(
    make_rig: Any, listen: str
) -> None:
    rig = make_rig("kepco-bop", listen)
    rig.bench.inject_fault("coil-partial")
    with pytest.raises(LinkError) as info:
        rig.coil.read_currents()  # all three attempts of the query are cut short
    message = str(info.value)
    assert "axis x: only a partial reply b'" in message and "'MEAS:CURR?'" in message
    assert "failed 3 times" in message
    assert rig.group.servers[0].episodes == ["coil-partial"]
    rig.coil.safe_off()  # the burst is over: the next replies are whole
    rig.assert_safe()


@pytest.mark.parametrize("listen", TRANSPORTS)
def test_a_stuck_coil_does_not_reach_its_setpoint_until_the_episode_ends(
    make_rig: Any, listen: str
) -> None:
    # Slewing at 0.01 A/s, a 0.3 A step is ~0.01 A along when the readback gives up (0.7 s).
    stuck = FaultSettings(stuck_s=1.0)
    rig = make_rig("kepco-bop", listen, stuck, readback_timeout_s=0.5)
    rig.bench.inject_fault("coil-stuck")
    with pytest.raises(ReadbackError, match=r"axis x reads \+0\.4\d+ A against the setpoint"):
        rig.coil.set_currents(np.array([0.7, -0.3, 0.2]))
    time.sleep(stuck.stuck_s)  # the episode ends: the same setpoint is reached and verified
    rig.coil.set_currents(np.array([0.7, -0.3, 0.2]))
    np.testing.assert_allclose(rig.coil.read_currents(), [0.7, -0.3, 0.2], atol=2e-3)
    assert rig.group.servers[0].episodes == ["coil-stuck"]
    rig.coil.safe_off()
    rig.assert_safe()
