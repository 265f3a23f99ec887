"""Protocol tests of the bench turntable's line protocol, and the manual turntable's prompts."""

from __future__ import annotations

from typing import Any

import pytest

from instruments.drivers.turntable import (
    BenchTurntable,
    ManualTurntable,
    angle_difference_deg,
    parse_position,
)
from instruments.errors import ConfigError, DeviceError, LinkError, OperatorAbort, ReadbackError
from instruments.interfaces import Turntable
from tests.instruments.drivers.conversation import TIMEOUT, FakeClock, expect_conversation


def table(link: Any, **kwargs: Any) -> BenchTurntable:
    options: dict[str, Any] = {"clock": FakeClock(), "poll_s": 0.125, "move_timeout_s": 0.25}
    options.update(kwargs)
    return BenchTurntable(link, **options)


def move(angle: str, site: str = "coil", mount: str = "upright") -> list[tuple[str, Any]]:
    return [(f"SITE {site}", "OK"), (f"MOUNT {mount}", "OK"), (f"ROT {angle}", "OK")]


def test_is_a_turntable() -> None:
    with expect_conversation(table, []) as stage:
        assert isinstance(stage, Turntable)
    assert isinstance(ManualTurntable(lambda _: True), Turntable)


def test_identify() -> None:
    with expect_conversation(table, [("*IDN?", "FLUXCAL,BENCH-TURNTABLE,0,1")]) as stage:
        assert stage.identify() == "FLUXCAL,BENCH-TURNTABLE,0,1"


def test_set_orientation_sends_site_mount_rot_then_checks_position() -> None:
    script = [*move("90.000", "earth", "flipped-x"), ("POS?", "90.000 earth flipped-x IDLE")]
    with expect_conversation(table, script) as stage:
        stage.set_orientation(90.0, site="earth", mount="flipped-x")


def test_set_orientation_polls_while_moving() -> None:
    script = [
        *move("-45.500"),
        ("POS?", "10.000 coil upright MOVING"),
        ("POS?", "314.500 coil upright IDLE"),  # -45.5 deg reported as 314.5 deg
    ]
    clock = FakeClock()
    with expect_conversation(table, script, clock=clock) as stage:
        stage.set_orientation(-45.5)
    assert clock.sleeps == [0.125]


def test_stuck_motion_is_a_device_error() -> None:
    script = [*move("180.000"), *[("POS?", "90.000 coil upright MOVING")] * 3]
    with expect_conversation(table, script) as stage:
        with pytest.raises(DeviceError, match=r"still MOVING 0\.25 s after 'ROT 180\.000'"):
            stage.set_orientation(180.0)


def test_wrong_final_position_is_a_readback_error() -> None:
    script = [*move("30.000"), ("POS?", "29.900 coil upright IDLE")]
    with expect_conversation(table, script) as stage:
        with pytest.raises(ReadbackError, match=r"30\.000 deg.*29\.900 deg"):
            stage.set_orientation(30.0)


def test_wrong_site_is_a_readback_error() -> None:
    script = [*move("0.000", "earth"), ("POS?", "0.000 coil upright IDLE")]
    with expect_conversation(table, script) as stage:
        with pytest.raises(ReadbackError, match="earth"):
            stage.set_orientation(0.0, site="earth")


def test_err_reply_names_the_command_and_is_not_retried() -> None:
    script = [("SITE coil", "OK"), ("MOUNT upright", "OK"), ("ROT 720.000", "ERR 2 bad angle")]
    with expect_conversation(table, script) as stage:
        with pytest.raises(DeviceError, match=r"refused 'ROT 720\.000': 'ERR 2 bad angle'"):
            stage.set_orientation(720.0)


def test_garbled_acknowledgement_is_not_retried() -> None:
    with expect_conversation(table, [("SITE coil", "OKAY")]) as stage:
        with pytest.raises(LinkError, match=r"garbled reply 'OKAY' to 'SITE coil'"):
            stage.set_orientation(0.0)


def test_missing_acknowledgement_times_out() -> None:
    with expect_conversation(table, [("SITE coil", TIMEOUT)]) as stage:
        with pytest.raises(LinkError, match="no reply to 'SITE coil'"):
            stage.set_orientation(0.0)


def test_orientation_reads_the_position() -> None:
    with expect_conversation(table, [("POS?", "270.000 earth upright IDLE")]) as stage:
        assert stage.orientation() == (270.0, "earth", "upright")


def test_garbled_position_is_retried() -> None:
    script = [("POS?", "270.000 moon upright IDLE"), ("POS?", "270.000 earth upright IDLE")]
    with expect_conversation(table, script) as stage:
        assert stage.orientation() == (270.0, "earth", "upright")


@pytest.mark.parametrize(
    ("angle", "site", "mount"),
    [(float("nan"), "coil", "upright"), (0.0, "lab", "upright"), (0.0, "coil", "sideways")],
)
def test_bad_orientation_sends_nothing(angle: float, site: Any, mount: Any) -> None:
    with expect_conversation(table, []) as stage, pytest.raises(ConfigError):
        stage.set_orientation(angle, site=site, mount=mount)


def test_parse_position_rejects_malformed_replies() -> None:
    for reply in (
        "",
        "1 2 3",
        "x coil upright IDLE",
        "0 coil upright PARKED",
        "inf coil upright IDLE",
    ):
        with pytest.raises(ValueError):
            parse_position(reply)


def test_angle_difference_wraps() -> None:
    assert angle_difference_deg(359.0, 1.0) == -2.0
    assert angle_difference_deg(-45.5, 314.5) == 0.0


# --- the manual turntable ------------------------------------------------------------------


def test_manual_turntable_asks_and_remembers() -> None:
    asked: list[str] = []

    def prompt(message: str) -> bool:
        asked.append(message)
        return True

    stage = ManualTurntable(prompt)
    stage.set_orientation(90.0)
    assert stage.orientation() == (90.0, "coil", "upright")
    stage.set_orientation(0.0, site="earth", mount="flipped-x")
    assert stage.orientation() == (0.0, "earth", "flipped-x")
    assert len(asked) == 2
    assert "turn it to 90.0 deg about lab +z" in asked[0]
    assert "now at 0.0 deg" in asked[0]
    assert "Earth-field stage" in asked[1] and "flipped 180 deg about lab x" in asked[1]


def test_manual_turntable_does_not_ask_for_no_change() -> None:
    stage = ManualTurntable(lambda _: pytest.fail("asked for nothing"))
    stage.set_orientation(360.0)
    assert stage.orientation() == (0.0, "coil", "upright")


def test_manual_turntable_decline_raises_operator_abort() -> None:
    stage = ManualTurntable(lambda _: False)
    with pytest.raises(OperatorAbort, match=r"declined.*stays at 0\.0 deg"):
        stage.set_orientation(45.0)
    assert stage.orientation() == (0.0, "coil", "upright")


def test_manual_turntable_checks_before_asking() -> None:
    stage = ManualTurntable(lambda _: pytest.fail("asked for a bad orientation"))
    with pytest.raises(ConfigError, match="site"):
        stage.set_orientation(0.0, site="bench")  # type: ignore[arg-type]
