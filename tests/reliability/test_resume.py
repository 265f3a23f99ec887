"""Restarting after a fault: from scratch, or ``--resume`` keeping the completed steps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.procedure.session import read_session
from instruments.errors import LinkError
from instruments.sim.drivers import SimCoilSupply
from tests.reliability.harness import QUICK


def calibrate(out: Path, *extra: str) -> int:
    return main(["calibrate", "--bench", "sim", *extra, "--quiet", "--out", str(out)])


@pytest.fixture
def interrupted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A run whose coil link fails in the middle of the sweep: connect and reference done."""
    original = SimCoilSupply.set_currents
    calls = {"n": 0}

    def flaky(self: SimCoilSupply, currents_a: np.ndarray, *, verify: bool = True) -> None:
        if not verify:  # stepping the sweep
            calls["n"] += 1
            if calls["n"] == 60:
                raise LinkError("coil supply axis x: link dropped (injected)")
        original(self, currents_a, verify=verify)

    monkeypatch.setattr(SimCoilSupply, "set_currents", flaky)
    monkeypatch.setattr("instruments.sim.drivers.SimDaq.has_ao", property(lambda s: False))
    out = tmp_path / "first"
    assert calibrate(out, "--procedure", str(QUICK), "--steps", "reference,sweep") == 3
    monkeypatch.undo()
    return out / "session.h5"


def test_resume_keeps_the_completed_steps_and_measures_the_rest(
    capsys: pytest.CaptureFixture[str], interrupted: Path, tmp_path: Path
) -> None:  # capsys first: it captures the interrupted run as well
    first = read_session(interrupted)
    assert [(k, v.status) for k, v in first.steps.items()] == [
        ("connect", "complete"),
        ("reference", "complete"),
        ("sweep", "aborted"),
    ]
    assert "--resume" in capsys.readouterr().err  # the failure says how to keep them
    out = tmp_path / "second"
    assert calibrate(out, "--resume", str(interrupted)) == 0
    said = capsys.readouterr().out
    assert "keeping reference; measuring connect, sweep" in said
    second = read_session(out / "session.h5")
    assert [(k, v.status) for k, v in second.steps.items()] == [
        ("connect", "complete"),
        ("reference", "complete"),
        ("sweep", "complete"),
    ]
    # the kept step is the same measurement, sample for sample; connect and sweep are new
    np.testing.assert_array_equal(second.steps["reference"].raw_v, first.steps["reference"].raw_v)
    assert [s.label for s in second.steps["reference"].states] == [
        s.label for s in first.steps["reference"].states
    ]
    assert second.steps["sweep"].raw_v.shape[1] > first.steps["sweep"].raw_v.shape[1]
    cal = json.loads((out / "calibration.json").read_text())
    assert "transfer_matrix_t_per_v" in cal and "sweep" in cal
    # and the resumed session analyses to the same numbers offline
    assert main(["analyze", str(out / "session.h5"), "--out", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "calibration.json").read_text())
    assert again["transfer_matrix_t_per_v"] == cal["transfer_matrix_t_per_v"]


def test_restart_from_scratch_works_too(interrupted: Path, tmp_path: Path) -> None:
    out = tmp_path / "scratch"
    assert calibrate(out, "--procedure", str(QUICK), "--steps", "reference,sweep") == 0
    assert [v.status for v in read_session(out / "session.h5").steps.values()] == ["complete"] * 3


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (("--procedure", str(QUICK)), "drop --procedure"),
        (("--steps", "sweep"), "drop --procedure, --steps"),
    ],
)
def test_resume_takes_the_sessions_procedure_only(
    interrupted: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: tuple[str, ...],
    words: str,
) -> None:
    capsys.readouterr()
    assert calibrate(tmp_path / "x", "--resume", str(interrupted), *extra) == 2
    assert words in capsys.readouterr().err


def test_resume_into_the_folder_it_resumes_is_refused(
    interrupted: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    assert calibrate(interrupted.parent, "--resume", str(interrupted)) == 2
    assert "give a new folder" in capsys.readouterr().err
    assert read_session(interrupted).steps["reference"].status == "complete"  # untouched
