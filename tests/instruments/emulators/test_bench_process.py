"""`fluxcal bench --fault NAME[@SECONDS][:DURATION]`: parsing, and where durations go."""

from __future__ import annotations

import pytest

from instruments.emulators.bench_process import FaultPlan, fault_settings, parse_fault
from instruments.emulators.scpi_servers import FaultSettings
from instruments.errors import ConfigError


@pytest.mark.parametrize(
    ("text", "plan"),
    [
        ("coil-link-drop", FaultPlan("coil-link-drop", 2.0)),
        ("coil-garbage@4.5", FaultPlan("coil-garbage", 4.5)),
        ("coil-link-drop@4:5", FaultPlan("coil-link-drop", 4.0, 5.0)),
        ("daq-stall:3", FaultPlan("daq-stall", 2.0, 3.0)),
        ("coil-stuck@0:0.5", FaultPlan("coil-stuck", 0.0, 0.5)),
    ],
)
def test_fault_specs(text: str, plan: FaultPlan) -> None:
    assert parse_fault(text) == plan


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("gremlins", "unknown fault 'gremlins'; the faults are coil-error"),
        ("coil-error@soon", "SECONDS must be a number"),
        ("coil-error@-1", "SECONDS must be >= 0"),
        ("coil-garbage@1:2", "coil-garbage has no duration"),
        ("coil-slow@1:0", "DURATION must be a number of seconds in (0, 3600]"),
        ("coil-slow@1:nan", "DURATION must be"),
        ("coil-slow@1:", "DURATION must be"),
    ],
)
def test_bad_fault_specs_name_the_part(text: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_fault(text)
    assert words in str(info.value)


def test_durations_go_to_the_serial_emulators_settings() -> None:
    plans = [parse_fault(t) for t in ("coil-link-drop@1:5", "coil-stuck:9", "daq-stall:2")]
    settings = fault_settings(plans)
    assert (settings.drop_s, settings.stuck_s) == (5.0, 9.0)
    assert settings.slow_s == FaultSettings().slow_s  # untouched: no duration given
