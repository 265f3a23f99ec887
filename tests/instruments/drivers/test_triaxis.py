"""Protocol tests of the tri-axis SCPI driver: every command's exact conversation on one link."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from instruments.drivers.triaxis import TriaxisChannel, TriaxisSupply
from instruments.errors import CoilLimitError, ConfigError, DeviceError, LinkError, ReadbackError
from instruments.interfaces import CoilSupply
from tests.instruments.drivers.conversation import TIMEOUT, FakeClock, expect_conversation

OK = '0,"No error"'
RANGE = '-222,"Data out of range"'


def supply(link: Any, **kwargs: Any) -> TriaxisSupply:
    # Binary fractions keep the fake clock's sums exact.
    options: dict[str, Any] = {
        "clock": FakeClock(),
        "settle_s": 0.25,
        "readback_timeout_s": 0.125,
        "poll_s": 0.0625,
        "ramp_step_s": 0.0625,
        "configure": False,
    }
    options.update(kwargs)
    return TriaxisSupply(link, **options)


def per_channel(*steps: tuple[str, Any]) -> list[tuple[str, Any]]:
    """The steps for channels 1, 2, 3, with ``{n}`` replaced by the channel number."""
    return [
        (command.format(n=n), reply.format(n=n) if isinstance(reply, str) else reply)
        for n in (1, 2, 3)
        for command, reply in steps
    ]


def test_is_a_coil_supply() -> None:
    with expect_conversation(supply, []) as coil:
        assert isinstance(coil, CoilSupply)


def test_identify_asks_once() -> None:
    with expect_conversation(supply, [("*IDN?", "ACME,TRI-3,7,1.0")]) as coil:
        assert coil.identify() == "ACME,TRI-3,7,1.0"


def test_configures_itself_when_built() -> None:
    script = [
        ("*CLS", None),
        *per_channel(
            ("SOUR{n}:FUNC:MODE CURR", None),
            ("SOUR{n}:VOLT 5.000", None),
            ("SYST:ERR?", OK),
            ("SOUR{n}:CURR?", "0.0{n}0000"),
            ("OUTP{n}?", "OFF"),
        ),
    ]
    with expect_conversation(supply, script, configure=True, compliance_v=5.0) as coil:
        np.testing.assert_array_equal(coil.setpoints_a(), [0.01, 0.02, 0.03])
        assert coil.output_on() == (False, False, False)


def test_configure_refusal_names_the_channel() -> None:
    script = [
        ("*CLS", None),
        ("SOUR1:FUNC:MODE CURR", None),
        ("SOUR1:VOLT 10.000", None),
        ("SYST:ERR?", OK),
        ("SOUR1:CURR?", "0"),
        ("OUTP1?", "0"),
        ("SOUR2:FUNC:MODE CURR", None),
        ("SOUR2:VOLT 10.000", None),
        ("SYST:ERR?", RANGE),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script) as coil:
        with pytest.raises(DeviceError, match=r"channel 2 \(axis y\).*-222.*SOUR2:VOLT 10\.000"):
            coil.configure()


def test_clear_errors_drains_the_shared_queue_once() -> None:
    script = [("SYST:ERR?", RANGE), ("SYST:ERR?", OK)]
    with expect_conversation(supply, script) as coil:
        assert coil.clear_errors() == [RANGE]


def test_set_currents_addresses_each_channel() -> None:
    script = [
        ("SOUR1:CURR 0.100000", None),
        ("SYST:ERR?", OK),
        ("SOUR2:CURR 0.000000", None),
        ("SYST:ERR?", OK),
        ("SOUR3:CURR -0.300000", None),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script) as coil:
        coil.set_currents(np.array([0.1, 0.0, -0.3]))
        np.testing.assert_array_equal(coil.setpoints_a(), [0.1, 0.0, -0.3])


def test_stepping_without_verify_sends_only_the_axes_that_change() -> None:
    script = [
        ("SOUR1:CURR 0.100000", None),
        ("SYST:ERR?", OK),
        ("SOUR2:CURR 0.000000", None),
        ("SYST:ERR?", OK),
        ("SOUR3:CURR -0.300000", None),
        ("SYST:ERR?", OK),
        ("SOUR1:CURR 0.110000", None),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script) as coil:
        coil.set_currents(np.array([0.1, 0.0, -0.3]))
        coil.set_currents(np.array([0.11, 0.0, -0.3]), verify=False)
        np.testing.assert_array_equal(coil.setpoints_a(), [0.11, 0.0, -0.3])


def test_set_current_refused_names_channel_command_and_reply() -> None:
    script = [
        ("SOUR1:CURR 0.100000", None),
        ("SYST:ERR?", OK),
        ("SOUR2:CURR 0.200000", None),
        ("SYST:ERR?", RANGE),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script) as coil:
        with pytest.raises(DeviceError) as info:
            coil.set_currents(np.array([0.1, 0.2, 0.3]))
    message = str(info.value)
    assert "axis y" in message and "'SOUR2:CURR 0.200000'" in message and RANGE in message


def test_limit_refusal_sends_nothing() -> None:
    with expect_conversation(supply, [], max_current_a=0.5) as coil:
        with pytest.raises(CoilLimitError, match=r"axis z current -0\.600000 A .* \+/-0\.5 A"):
            coil.set_currents(np.array([0.1, 0.2, -0.6]))


def test_channel_limit_refusal_sends_nothing() -> None:
    with expect_conversation(supply, []) as coil:
        with pytest.raises(CoilLimitError, match="channel 3"):
            coil.axes[2].set_current(1.01)


def test_read_currents() -> None:
    script = per_channel(("MEAS{n}:CURR?", "0.{n}00000"))
    with expect_conversation(supply, script) as coil:
        np.testing.assert_array_equal(coil.read_currents(), [0.1, 0.2, 0.3])


def test_query_setpoint() -> None:
    with expect_conversation(supply, [("SOUR3:CURR?", "-0.500000")]) as coil:
        assert coil.axes[2].query_setpoint_a() == -0.5


def test_output_on_and_off() -> None:
    script = [
        *per_channel(("OUTP{n} ON", None), ("SYST:ERR?", OK)),
        *per_channel(("OUTP{n} OFF", None), ("SYST:ERR?", OK)),
    ]
    with expect_conversation(supply, script) as coil:
        coil.set_output(True)
        assert coil.output_on() == (True, True, True)
        coil.set_output(False)
        assert coil.output_on() == (False, False, False)


def test_readback_verified_after_settling() -> None:
    script = [
        *per_channel(("OUTP{n} ON", None), ("SYST:ERR?", OK)),
        *per_channel(("SOUR{n}:CURR 0.500000", None), ("SYST:ERR?", OK)),
        *per_channel(("MEAS{n}:CURR?", "0.5004")),
    ]
    clock = FakeClock()
    with expect_conversation(supply, script, clock=clock) as coil:
        coil.set_output(True)
        coil.set_currents(np.full(3, 0.5))
    assert clock.sleeps == [0.25]


def test_readback_failure_names_channel_setpoint_reading_and_command() -> None:
    script = [
        ("OUTP3 ON", None),
        ("SYST:ERR?", OK),
        *per_channel(("SOUR{n}:CURR 0.500000", None), ("SYST:ERR?", OK)),
        ("MEAS3:CURR?", "0.000000"),
        ("MEAS3:CURR?", "0.000000"),
        ("MEAS3:CURR?", "0.000000"),
    ]
    with expect_conversation(supply, script, readback_tolerance_a=1e-3) as coil:
        coil.axes[2].set_output(True)
        with pytest.raises(ReadbackError) as info:
            coil.set_currents(np.full(3, 0.5))
    message = str(info.value)
    assert "axis z" in message and "+0.000000 A" in message and "+0.500000 A" in message
    assert "'MEAS3:CURR?'" in message and "tolerance 0.001 A" in message


def test_garbled_readback_is_retried() -> None:
    script = [("MEAS1:CURR?", b"\xa0\x9f\r\n"), ("MEAS1:CURR?", "0.000000")]
    with expect_conversation(supply, script) as coil:
        assert coil.axes[0].read_current() == 0.0


def test_timeout_names_the_channel() -> None:
    script = [("MEAS2:CURR?", TIMEOUT)] * 3
    with expect_conversation(supply, script) as coil:
        with pytest.raises(LinkError, match=r"channel 2 \(axis y\): no reply to 'MEAS2:CURR\?'"):
            coil.axes[1].read_current()


def test_ramp_and_safe_off() -> None:
    # Ramp channel 2 to 0.125 A at 1 A/s in two 0.0625 s steps; safe_off reads the setpoints
    # back (2 is at 0.125 A) and ramps it down at the 2 A/s limit: one step.
    script = [
        ("SOUR2:CURR 0.062500", None),
        ("SYST:ERR?", OK),
        ("SOUR2:CURR 0.125000", None),
        ("SYST:ERR?", OK),
        ("SYST:ERR?", OK),
        ("SOUR1:CURR?", "0"),
        ("SYST:ERR?", OK),
        ("SOUR2:CURR?", "0.125000"),
        ("SYST:ERR?", OK),
        ("SOUR3:CURR?", "0"),
        ("SOUR2:CURR 0.000000", None),
        ("SYST:ERR?", OK),
        *per_channel(("OUTP{n} OFF", None), ("SYST:ERR?", OK)),
    ]
    with expect_conversation(supply, script) as coil:
        coil.ramp_to(np.array([0.0, 0.125, 0.0]), slew_a_per_s=1.0)
        coil.safe_off()
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.0, 0.0])


def test_ramp_too_fast_sends_nothing() -> None:
    with expect_conversation(supply, []) as coil:
        with pytest.raises(CoilLimitError, match=r"slew rate 3\.0 A/s"):
            coil.ramp_to(np.array([0.5, 0.0, 0.0]), slew_a_per_s=3.0)


def test_bad_channel_number() -> None:
    with expect_conversation(supply, []) as coil:
        with pytest.raises(ConfigError, match="channel = 4"):
            TriaxisChannel(coil._link, 4)
