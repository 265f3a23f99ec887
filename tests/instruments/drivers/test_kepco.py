"""Protocol tests of the Kepco BOP driver: the exact conversation of every command."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from instruments.drivers.kepco import KepcoBop, KepcoBopSupply
from instruments.errors import (
    CoilLimitError,
    DeviceError,
    InstrumentError,
    LinkError,
    ReadbackError,
)
from instruments.interfaces import CoilSupply
from tests.instruments.drivers.conversation import (
    DISCONNECT,
    REOPEN,
    TIMEOUT,
    FakeClock,
    expect_conversation,
)

OK = '0,"No error"'
RANGE = '-222,"Data out of range"'
IDN = "KEPCO,BOP 20-10M,E1234,1.63"


# --- one BOP -------------------------------------------------------------------------------


def test_identify() -> None:
    with expect_conversation(KepcoBop, [("*IDN?", IDN)]) as bop:
        assert bop.identify() == IDN


def test_configure_block_then_error_queue_then_state() -> None:
    script = [
        ("*CLS", None),
        ("FUNC:MODE CURR", None),
        ("VOLT 12.500", None),
        ("SYST:ERR?", OK),
        ("CURR?", "+2.50000E-01"),
        ("OUTP?", "1"),
    ]
    with expect_conversation(KepcoBop, script, compliance_v=12.5) as bop:
        bop.configure()
        assert bop.setpoint_a() == 0.25
        assert bop.output_on() is True


def test_configure_refused_names_axis_command_and_reply() -> None:
    script = [
        ("*CLS", None),
        ("FUNC:MODE CURR", None),
        ("VOLT 10.000", None),
        ("SYST:ERR?", RANGE),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(KepcoBop, script, axis="y") as bop:
        with pytest.raises(DeviceError) as info:
            bop.configure()
    message = str(info.value)
    assert "axis y" in message and "VOLT 10.000" in message and RANGE in message


def test_set_current_checks_error_queue() -> None:
    with expect_conversation(KepcoBop, [("CURR 0.250000", None), ("SYST:ERR?", OK)]) as bop:
        bop.set_current(0.25)
        assert bop.setpoint_a() == 0.25


def test_set_negative_current_and_no_negative_zero() -> None:
    script = [
        ("CURR -0.123457", None),
        ("SYST:ERR?", OK),
        ("CURR 0.000000", None),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(KepcoBop, script) as bop:
        bop.set_current(-0.1234567)
        assert bop.setpoint_a() == -0.123457
        bop.set_current(-1e-9)


def test_set_current_refused_by_device_keeps_old_setpoint() -> None:
    script = [("CURR 0.500000", None), ("SYST:ERR?", RANGE), ("SYST:ERR?", OK)]
    with expect_conversation(KepcoBop, script, axis="z") as bop:
        with pytest.raises(DeviceError, match=r"axis z.*-222.*'CURR 0\.500000'"):
            bop.set_current(0.5)
        assert bop.setpoint_a() == 0.0


@pytest.mark.parametrize("current_a", [1.5, -1.0001, float("nan"), float("inf")])
def test_out_of_range_sends_nothing(current_a: float) -> None:
    with expect_conversation(KepcoBop, []) as bop, pytest.raises(CoilLimitError, match="axis x"):
        bop.set_current(current_a)


def test_query_setpoint() -> None:
    with expect_conversation(KepcoBop, [("CURR?", "-0.100000")]) as bop:
        assert bop.query_setpoint_a() == -0.1
        assert bop.setpoint_a() == -0.1


def test_read_current() -> None:
    with expect_conversation(KepcoBop, [("MEAS:CURR?", "2.49990E-01")]) as bop:
        assert bop.read_current() == pytest.approx(0.2499900, abs=1e-12)


def test_empty_acknowledgement_lines_are_skipped() -> None:
    with expect_conversation(KepcoBop, [("MEAS:CURR?", ["", "\r", "0.100000"])]) as bop:
        assert bop.read_current() == 0.1


def test_output_on_and_off() -> None:
    script = [("OUTP ON", None), ("SYST:ERR?", OK), ("OUTP OFF", None), ("SYST:ERR?", OK)]
    with expect_conversation(KepcoBop, script) as bop:
        bop.set_output(True)
        assert bop.output_on() is True
        bop.set_output(False)
        assert bop.output_on() is False


def test_clear_errors_returns_every_entry_oldest_first() -> None:
    script = [
        ("SYST:ERR?", RANGE),
        ("SYST:ERR?", '-113,"Undefined header"'),
        ("SYST:ERR?", '+0,"No error"'),
    ]
    with expect_conversation(KepcoBop, script) as bop:
        assert bop.clear_errors() == [RANGE, '-113,"Undefined header"']


def test_error_queue_that_never_drains_is_a_device_error() -> None:
    script = [("SYST:ERR?", RANGE)] * 32
    with expect_conversation(KepcoBop, script) as bop:
        with pytest.raises(DeviceError, match="not draining"):
            bop.clear_errors()


def test_garbled_idempotent_query_is_retried() -> None:
    script = [("MEAS:CURR?", b"\x8f\xfe#\n"), ("MEAS:CURR?", "0.250000")]
    with expect_conversation(KepcoBop, script) as bop:
        assert bop.read_current() == 0.25


def test_garbage_after_all_retries_names_axis_command_and_reply() -> None:
    script = [("MEAS:CURR?", "#&!x")] * 3
    with expect_conversation(KepcoBop, script, axis="y") as bop:
        with pytest.raises(LinkError) as info:
            bop.read_current()
    message = str(info.value)
    assert "axis y" in message and "MEAS:CURR?" in message and "'#&!x'" in message
    assert "failed 3 times" in message


def test_garbled_error_queue_reply_is_not_retried() -> None:
    # SYST:ERR? pops an entry: asking again could lose it, so one garbled reply is final.
    script = [("CURR 0.100000", None), ("SYST:ERR?", "0,No err\x07")]
    with expect_conversation(KepcoBop, script) as bop:
        with pytest.raises(LinkError, match=r"garbled reply .* to 'SYST:ERR\?'"):
            bop.set_current(0.1)


def test_timeout_is_retried_then_reported() -> None:
    script = [("MEAS:CURR?", TIMEOUT)] * 3
    with expect_conversation(KepcoBop, script, axis="z") as bop:
        with pytest.raises(LinkError, match=r"axis z: no reply to 'MEAS:CURR\?' within 1\.0 s"):
            bop.read_current()


def test_late_reply_is_discarded_before_the_retry() -> None:
    # The first MEAS:CURR? times out with half a line; its late tail must not become a reply.
    script = [("MEAS:CURR?", b"0.24"), ("MEAS:CURR?", "0.250000")]
    with expect_conversation(KepcoBop, script) as bop:
        assert bop.read_current() == 0.25


def test_stale_line_before_a_query_is_discarded() -> None:
    script = [("OUTP ON", "stale"), ("SYST:ERR?", OK)]
    with expect_conversation(KepcoBop, script, allow_discard=True) as bop:
        bop.set_output(True)


def test_timeout_of_the_error_queue_is_not_retried() -> None:
    script = [("OUTP ON", None), ("SYST:ERR?", TIMEOUT)]
    with expect_conversation(KepcoBop, script) as bop:
        with pytest.raises(LinkError, match=r"no reply to 'SYST:ERR\?'"):
            bop.set_output(True)
        assert bop.output_on() is False


def test_lost_link_is_reopened_for_an_idempotent_query() -> None:
    script = [("MEAS:CURR?", DISCONNECT), (REOPEN, None), ("MEAS:CURR?", "0.000000")]
    with expect_conversation(KepcoBop, script) as bop:
        assert bop.read_current() == 0.0


def test_lost_link_is_reopened_before_the_next_command() -> None:
    script = [
        ("CURR 0.100000", None),
        ("SYST:ERR?", DISCONNECT),
        (REOPEN, None),
        ("CURR 0.100000", None),
        ("SYST:ERR?", OK),
    ]
    with expect_conversation(KepcoBop, script) as bop:
        with pytest.raises(LinkError, match="link failed while waiting"):
            bop.set_current(0.1)
        bop.set_current(0.1)
        assert bop.setpoint_a() == 0.1


def test_terminators_are_configurable() -> None:
    script = [("CURR?", "0.000000")]
    with expect_conversation(
        KepcoBop,
        script,
        line_end="\r",
        reply_end="\r\n",
        write_terminator="\r",
        read_terminator="\r\n",
    ) as bop:
        assert bop.query_setpoint_a() == 0.0


def test_timeout_is_set_on_the_link() -> None:
    with expect_conversation(KepcoBop, [], timeout_s=0.25) as bop:
        assert bop._link.timeout_s == 0.25


# --- three BOPs as one CoilSupply ----------------------------------------------------------


def supply(links: list[Any], **kwargs: Any) -> KepcoBopSupply:
    # Binary fractions keep the fake clock's sums exact, so the script's timing is exact.
    options: dict[str, Any] = {
        "clock": FakeClock(),
        "settle_s": 0.25,
        "readback_timeout_s": 0.125,
        "poll_s": 0.0625,
        "ramp_step_s": 0.0625,
        "max_slew_a_per_s": 2.0,
        "configure": False,
    }
    options.update(kwargs)
    return KepcoBopSupply(links, **options)


XYZ = ("x", "y", "z")


def each(*steps: tuple[str, Any]) -> list[tuple[str, str, Any]]:
    """The same steps on x, then y, then z."""
    return [(axis, command, reply) for axis in XYZ for command, reply in steps]


def outputs_on() -> list[tuple[str, str, Any]]:
    return each(("OUTP ON", None), ("SYST:ERR?", OK))


def test_supply_is_a_coil_supply() -> None:
    with expect_conversation(supply, [], links=XYZ) as coil:
        assert isinstance(coil, CoilSupply)
        assert coil.max_current_a == 1.0
        assert coil.max_slew_a_per_s == 2.0


def test_supply_identify_names_each_axis() -> None:
    script = [("x", "*IDN?", "K,1"), ("y", "*IDN?", "K,2"), ("z", "*IDN?", "K,3")]
    with expect_conversation(supply, script, links=XYZ) as coil:
        assert coil.identify() == "x: K,1; y: K,2; z: K,3"


def test_supply_configures_itself_when_built() -> None:
    script = each(
        ("*CLS", None),
        ("FUNC:MODE CURR", None),
        ("VOLT 10.000", None),
        ("SYST:ERR?", OK),
        ("CURR?", "0.000000"),
        ("OUTP?", "0"),
    )
    with expect_conversation(supply, script, links=XYZ, configure=True) as coil:
        assert coil.output_on() == (False, False, False)
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.0, 0.0])


def test_supply_clear_errors_prefixes_the_axis() -> None:
    script = [
        ("x", "SYST:ERR?", OK),
        ("y", "SYST:ERR?", RANGE),
        ("y", "SYST:ERR?", OK),
        ("z", "SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        assert coil.clear_errors() == [f"y: {RANGE}"]


def test_set_currents_with_outputs_off_skips_the_readback() -> None:
    script = [
        ("x", "CURR 0.100000", None),
        ("x", "SYST:ERR?", OK),
        ("y", "CURR -0.200000", None),
        ("y", "SYST:ERR?", OK),
        ("z", "CURR 0.300000", None),
        ("z", "SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.set_currents(np.array([0.1, -0.2, 0.3]))
        np.testing.assert_array_equal(coil.setpoints_a(), [0.1, -0.2, 0.3])


def test_set_currents_verifies_readback_after_settling() -> None:
    script = [
        *outputs_on(),
        *each(("CURR 0.250000", None), ("SYST:ERR?", OK)),
        ("x", "MEAS:CURR?", "0.249"),
        ("y", "MEAS:CURR?", "0.2501"),
        ("z", "MEAS:CURR?", "0.2515"),
    ]
    clock = FakeClock()
    with expect_conversation(supply, script, links=XYZ, clock=clock) as coil:
        coil.set_output(True)
        coil.set_currents(np.full(3, 0.25))
    assert clock.sleeps == [0.25]


def test_lagging_readback_is_polled_until_it_agrees() -> None:
    script = [
        *outputs_on(),
        *each(("CURR 0.250000", None), ("SYST:ERR?", OK)),
        ("x", "MEAS:CURR?", "0.100000"),
        ("x", "MEAS:CURR?", "0.250000"),
        ("y", "MEAS:CURR?", "0.250000"),
        ("z", "MEAS:CURR?", "0.250000"),
    ]
    clock = FakeClock()
    with expect_conversation(supply, script, links=XYZ, clock=clock) as coil:
        coil.set_output(True)
        coil.set_currents(np.full(3, 0.25))
    assert clock.sleeps == [0.25, 0.0625]


def test_readback_failure_names_axis_setpoint_and_reading() -> None:
    script = [
        *outputs_on(),
        *each(("CURR 0.250000", None), ("SYST:ERR?", OK)),
        ("x", "MEAS:CURR?", "0.250000"),
        ("y", "MEAS:CURR?", "0.010000"),
        ("y", "MEAS:CURR?", "0.010000"),
        ("y", "MEAS:CURR?", "0.010000"),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.set_output(True)
        with pytest.raises(ReadbackError) as info:
            coil.set_currents(np.full(3, 0.25))
    message = str(info.value)
    assert "axis y" in message and "+0.010000 A" in message and "+0.250000 A" in message
    assert "MEAS:CURR?" in message


def test_set_currents_out_of_range_sends_nothing() -> None:
    with expect_conversation(supply, [], links=XYZ) as coil:
        with pytest.raises(CoilLimitError, match=r"axis y current \+1\.500000 A"):
            coil.set_currents(np.array([0.0, 1.5, 0.0]))


def test_set_currents_of_the_wrong_shape_sends_nothing() -> None:
    with expect_conversation(supply, [], links=XYZ) as coil:
        with pytest.raises(CoilLimitError, match="shape"):
            coil.set_currents(np.zeros(2))


def test_read_currents() -> None:
    script = [("x", "MEAS:CURR?", "0.1"), ("y", "MEAS:CURR?", "0.2"), ("z", "MEAS:CURR?", "0.3")]
    with expect_conversation(supply, script, links=XYZ) as coil:
        np.testing.assert_array_equal(coil.read_currents(), [0.1, 0.2, 0.3])


def test_set_output_switches_every_axis() -> None:
    with expect_conversation(supply, outputs_on(), links=XYZ) as coil:
        coil.set_output(True)
        assert coil.output_on() == (True, True, True)


def test_ramp_steps_at_the_slew_rate() -> None:
    # 0.25 A at 1 A/s = 0.25 s in 0.0625 s steps: 4 steps, only the moving axes are sent.
    steps = []
    for x_a, z_a in [(0.0625, -0.03125), (0.125, -0.0625), (0.1875, -0.09375), (0.25, -0.125)]:
        steps += [
            ("x", f"CURR {x_a:.6f}", None),
            ("x", "SYST:ERR?", OK),
            ("z", f"CURR {z_a:.6f}", None),
            ("z", "SYST:ERR?", OK),
        ]
    clock = FakeClock()
    with expect_conversation(supply, steps, links=XYZ, clock=clock) as coil:
        coil.ramp_to(np.array([0.25, 0.0, -0.125]), slew_a_per_s=1.0)
        np.testing.assert_array_equal(coil.setpoints_a(), [0.25, 0.0, -0.125])
    assert clock.sleeps == [0.0625] * 4
    assert clock.t_s == 0.25


def test_ramp_never_runs_ahead_when_the_link_is_slow() -> None:
    # A slow link eats the step interval: the driver then sends without sleeping, never early.
    class SlowClock(FakeClock):
        def now(self) -> float:
            self.t_s += 0.04  # every look at the clock costs 40 ms of link time
            return self.t_s

    steps = []
    for x_a in (0.0625, 0.125, 0.1875, 0.25):
        steps += [("x", f"CURR {x_a:.6f}", None), ("x", "SYST:ERR?", OK)]
    clock = SlowClock()
    with expect_conversation(supply, steps, links=XYZ, clock=clock) as coil:
        coil.ramp_to(np.array([0.25, 0.0, 0.0]), slew_a_per_s=1.0)
    assert all(s <= 0.0625 for s in clock.sleeps) and sum(clock.sleeps) < 0.25


def test_ramp_at_the_default_slew_verifies_the_readback() -> None:
    # 0.25 A at the 2 A/s limit = 0.125 s: 2 steps of 0.0625 s.
    script = [
        ("x", "OUTP ON", None),
        ("x", "SYST:ERR?", OK),
        ("x", "CURR 0.125000", None),
        ("x", "SYST:ERR?", OK),
        ("x", "CURR 0.250000", None),
        ("x", "SYST:ERR?", OK),
        ("x", "MEAS:CURR?", "0.250000"),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.axes[0].set_output(True)
        coil.ramp_to(np.array([0.25, 0.0, 0.0]))


@pytest.mark.parametrize("slew", [2.5, 0.0, -1.0, float("nan")])
def test_ramp_faster_than_the_limit_sends_nothing(slew: float) -> None:
    with expect_conversation(supply, [], links=XYZ) as coil:
        with pytest.raises(CoilLimitError, match="slew rate"):
            coil.ramp_to(np.array([0.5, 0.0, 0.0]), slew_a_per_s=slew)


def test_ramp_out_of_range_sends_nothing() -> None:
    with expect_conversation(supply, [], links=XYZ) as coil:
        with pytest.raises(CoilLimitError, match="axis z"):
            coil.ramp_to(np.array([0.0, 0.0, -2.0]))


def at_quarter_amp() -> list[tuple[str, str, Any]]:
    return each(("CURR 0.250000", None), ("SYST:ERR?", OK))


def safe_off_start(y_start: list[tuple[str, Any]] | None = None) -> list[tuple[str, str, Any]]:
    steps = [("x", "SYST:ERR?", OK), ("x", "CURR?", "0.250000")]
    steps += [("y", c, r) for c, r in (y_start or [("SYST:ERR?", OK), ("CURR?", "0.250000")])]
    return [*steps, ("z", "SYST:ERR?", OK), ("z", "CURR?", "0.250000")]


def test_safe_off_ramps_every_axis_to_zero_then_switches_off() -> None:
    script = [*at_quarter_amp(), *safe_off_start()]
    script += each(("CURR 0.125000", None), ("SYST:ERR?", OK))
    script += each(("CURR 0.000000", None), ("SYST:ERR?", OK))
    script += each(("OUTP OFF", None), ("SYST:ERR?", OK))
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.set_currents(np.full(3, 0.25))
        coil.safe_off()
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.0, 0.0])
        assert coil.output_on() == (False, False, False)


def test_safe_off_drains_a_stale_error_first() -> None:
    script = [*at_quarter_amp()]
    script += safe_off_start([("SYST:ERR?", RANGE), ("SYST:ERR?", OK), ("CURR?", "0.250000")])
    script += each(("CURR 0.125000", None), ("SYST:ERR?", OK))
    script += each(("CURR 0.000000", None), ("SYST:ERR?", OK))
    script += each(("OUTP OFF", None), ("SYST:ERR?", OK))
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.set_currents(np.full(3, 0.25))
        coil.safe_off()


def test_safe_off_ramps_from_the_device_setpoint_not_the_cache() -> None:
    # The cache says 0 A (the error check of 'CURR 0.25' was lost) but the BOP is at 0.25 A.
    script = [
        ("x", "SYST:ERR?", OK),
        ("x", "CURR?", "0.250000"),
        ("y", "SYST:ERR?", OK),
        ("y", "CURR?", "0.000000"),
        ("z", "SYST:ERR?", OK),
        ("z", "CURR?", "0.000000"),
        ("x", "CURR 0.125000", None),
        ("x", "SYST:ERR?", OK),
        ("x", "CURR 0.000000", None),
        ("x", "SYST:ERR?", OK),
        *each(("OUTP OFF", None), ("SYST:ERR?", OK)),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.safe_off()


def test_safe_off_keeps_going_when_one_axis_is_dead_then_names_it() -> None:
    script = [*at_quarter_amp(), *safe_off_start([("SYST:ERR?", TIMEOUT)])]
    script += [
        ("x", "CURR 0.125000", None),
        ("x", "SYST:ERR?", OK),
        ("y", "CURR 0.125000", None),
        ("y", "SYST:ERR?", TIMEOUT),
        ("z", "CURR 0.125000", None),
        ("z", "SYST:ERR?", OK),
        ("x", "CURR 0.000000", None),
        ("x", "SYST:ERR?", OK),
        ("z", "CURR 0.000000", None),
        ("z", "SYST:ERR?", OK),
        ("x", "OUTP OFF", None),
        ("x", "SYST:ERR?", OK),
        *[("y", "CURR 0.000000", None), ("y", "SYST:ERR?", TIMEOUT)] * 3,
        *[("y", "OUTP OFF", None), ("y", "SYST:ERR?", TIMEOUT)] * 3,
        ("z", "OUTP OFF", None),
        ("z", "SYST:ERR?", OK),
    ]
    # no patience: the three attempts only (test_supply.py covers the retries that follow)
    with expect_conversation(supply, script, links=XYZ, safe_off_patience_s=0.0) as coil:
        coil.set_currents(np.full(3, 0.25))
        with pytest.raises(InstrumentError) as info:
            coil.safe_off()
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.25, 0.0])
    message = str(info.value)
    assert "axis y (current unknown, output maybe on)" in message
    assert "axis x" not in message and "axis z" not in message


def test_safe_off_works_around_a_refused_ramp_step() -> None:
    script = [*at_quarter_amp(), *safe_off_start()]
    script += [
        ("x", "CURR 0.125000", None),
        ("x", "SYST:ERR?", OK),
        ("y", "CURR 0.125000", None),
        ("y", "SYST:ERR?", RANGE),
        ("y", "SYST:ERR?", OK),
        ("z", "CURR 0.125000", None),
        ("z", "SYST:ERR?", OK),
        ("x", "CURR 0.000000", None),
        ("x", "SYST:ERR?", OK),
        ("z", "CURR 0.000000", None),
        ("z", "SYST:ERR?", OK),
        ("x", "OUTP OFF", None),
        ("x", "SYST:ERR?", OK),
        ("y", "CURR 0.000000", None),
        ("y", "SYST:ERR?", OK),
        ("y", "OUTP OFF", None),
        ("y", "SYST:ERR?", OK),
        ("z", "OUTP OFF", None),
        ("z", "SYST:ERR?", OK),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        coil.set_currents(np.full(3, 0.25))
        coil.safe_off()  # worked around: no raise
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.0, 0.0])


def test_context_manager_calls_safe_off_then_closes() -> None:
    script = [
        ("x", "SYST:ERR?", OK),
        ("x", "CURR?", "0.000000"),
        ("y", "SYST:ERR?", OK),
        ("y", "CURR?", "0.000000"),
        ("z", "SYST:ERR?", OK),
        ("z", "CURR?", "0.000000"),
        *each(("OUTP OFF", None), ("SYST:ERR?", OK)),
    ]
    with expect_conversation(supply, script, links=XYZ) as coil:
        with coil:
            pass
        assert not coil.axes[0]._link._port.is_open


def test_supply_needs_three_links() -> None:
    with pytest.raises(InstrumentError, match="3 links"):
        KepcoBopSupply([])
