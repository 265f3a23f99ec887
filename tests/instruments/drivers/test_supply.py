"""safe_off's patience: an axis whose link drops out is retried until it comes back, bounded."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from instruments.errors import ConfigError, InstrumentError
from tests.instruments.drivers.conversation import TIMEOUT, FakeClock, expect_conversation
from tests.instruments.drivers.test_kepco import OK, XYZ, at_quarter_amp, each, supply

# The start of safe_off with the y link dead: x and z ramp to 0 A and switch off, y fails its
# ramp step, its three steps to 0 A and its three output-offs.
DEAD_Y_FIRST_PASS: list[tuple[str, str, Any]] = [
    ("x", "SYST:ERR?", OK),
    ("x", "CURR?", "0.250000"),
    ("y", "SYST:ERR?", TIMEOUT),
    ("z", "SYST:ERR?", OK),
    ("z", "CURR?", "0.250000"),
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


def test_an_axis_whose_link_comes_back_is_made_safe_without_an_error() -> None:
    wall = FakeClock()
    script = [*at_quarter_amp(), *DEAD_Y_FIRST_PASS]
    script += [("y", "CURR 0.000000", None), ("y", "SYST:ERR?", TIMEOUT)]  # retry 1: still dead
    script += [("y", "CURR 0.000000", None), ("y", "SYST:ERR?", OK)]  # retry 2: back
    script += [("y", "OUTP OFF", None), ("y", "SYST:ERR?", OK)]
    with expect_conversation(
        supply, script, links=XYZ, wall_clock=wall, safe_off_patience_s=1.0
    ) as coil:
        coil.set_currents(np.full(3, 0.25))
        coil.safe_off()  # worked around: no raise
        np.testing.assert_array_equal(coil.setpoints_a(), [0.0, 0.0, 0.0])
        assert coil.output_on() == (False, False, False)
    assert wall.sleeps == [0.25, 0.25]  # two retries, each after a pause of SAFE_OFF_RETRY_S


def test_an_axis_that_stays_dead_is_retried_for_the_patience_then_named() -> None:
    wall = FakeClock()
    script = [*at_quarter_amp(), *DEAD_Y_FIRST_PASS]
    # 1 s of patience at 0.25 s per retry: four retries, each stops at the failed 0 A step
    script += [("y", "CURR 0.000000", None), ("y", "SYST:ERR?", TIMEOUT)] * 4
    with expect_conversation(
        supply, script, links=XYZ, wall_clock=wall, safe_off_patience_s=1.0
    ) as coil:
        coil.set_currents(np.full(3, 0.25))
        with pytest.raises(InstrumentError) as info:
            coil.safe_off()
    assert wall.sleeps == [0.25] * 4 and wall.t_s == 1.0  # bounded by the patience
    message = str(info.value)
    assert "axis y (current unknown, output maybe on)" in message
    assert "still failing after 1 s" in message and "by hand" in message


def test_every_axis_confirmed_at_once_needs_no_retry() -> None:
    wall = FakeClock()
    script = [*each(("SYST:ERR?", OK), ("CURR?", "0.000000"))]
    script += each(("OUTP OFF", None), ("SYST:ERR?", OK))
    with expect_conversation(supply, script, links=XYZ, wall_clock=wall) as coil:
        coil.safe_off()
    assert wall.sleeps == []


@pytest.mark.parametrize("patience_s", [-1.0, float("nan"), float("inf")])
def test_patience_must_be_a_finite_duration(patience_s: float) -> None:
    with (
        pytest.raises(ConfigError, match="safe_off_patience_s"),
        expect_conversation(supply, [], links=XYZ, safe_off_patience_s=patience_s),
    ):
        pass
