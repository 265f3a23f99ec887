"""Faults injected into the real drivers against ``fluxcal bench``, through the real CLI.

Each case (``harness.CASES``) runs ``fluxcal calibrate`` or ``fluxcal monitor`` as a user would,
against ``fluxcal bench --fault ...`` (Kepco BOPs over TCP, the NI gRPC device server, the
turntable), and checks on the bench's own state file that the coils are at zero and off within
the case's bound after the fault, that the error output names the cause and the fix, that the
session holds every step completed before the fault, and that the same command run again
succeeds. A representative subset runs here, at 5 x real time; ``benchmarks/faults.py`` runs
all of them at real time and writes docs/reliability.md.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.reliability.harness import CASES_BY_KEY, Outcome, run_case

SPEED = 5.0
"""The bench clock here: 5 x real time keeps a case to about ten seconds."""


def run(key: str, tmp_path: Path) -> Outcome:
    outcome = run_case(CASES_BY_KEY[key], tmp_path, speed=SPEED)
    assert outcome.problems == [], outcome
    return outcome


def test_a_coil_link_dropped_mid_step_and_back(tmp_path: Path) -> None:
    outcome = run("link-drop", tmp_path)
    if outcome.exit_code == 3:  # the drop met a command (it can fall between commands)
        assert outcome.energised_at_fault
        # the link was down for 3 s: safe_off waited for it, then made the coils safe
        assert outcome.safe_after_s is not None and 2.5 <= outcome.safe_after_s <= 6.0
    assert outcome.session.startswith("connect complete")


def test_a_run_killed_mid_step_has_its_coils_switched_off_by_the_guardian(
    tmp_path: Path,
) -> None:
    outcome = run("sigkill", tmp_path)
    assert outcome.exit_code == -9 and outcome.energised_at_fault
    assert outcome.safe_after_s is not None and outcome.safe_after_s < 5.0
    assert "cleared 1 of its 1 DAQ task(s)" in outcome.message  # so the restart could start
    assert (tmp_path / "run" / "guardian.log").read_text().count("ramped to zero") == 1
    assert outcome.session.startswith("connect complete, reference running")


def test_a_full_disk_mid_step_keeps_the_completed_steps(tmp_path: Path) -> None:
    outcome = run_case(CASES_BY_KEY["disk-full"], tmp_path, speed=SPEED)
    if outcome.problems == ["no tmpfs could be mounted here (needs root): not run"]:
        # test_session_faults.py fills the disk by injection, which needs no root
        pytest.skip("mounting a small tmpfs needs root")
    assert outcome.problems == [], outcome
    assert outcome.exit_code == 2 and outcome.energised_at_fault
    assert outcome.session.startswith("connect complete")


def test_a_daq_overflow_mid_step_stops_the_run_safely(tmp_path: Path) -> None:
    outcome = run("daq-overflow", tmp_path)
    assert outcome.energised_at_fault and outcome.safe_after_s is not None
    assert outcome.safe_after_s < 2.0


def test_monitor_rides_through_a_daq_overflow(tmp_path: Path) -> None:
    outcome = run("monitor-overflow", tmp_path)
    assert outcome.exit_code == 0 and not outcome.energised_at_fault
