"""The run's files are written by the CLI's code in a child process; failures come back plainly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.gui.outputs import OutputError, write_outputs_in_child
from app.gui.workers import load_session_job


def test_the_child_writes_what_fluxcal_calibrate_writes(
    tmp_path: Path, headless_run: dict[str, Any]
) -> None:
    loaded = load_session_job(headless_run["session"])
    assert loaded.analysis is not None
    write_outputs_in_child(Path(headless_run["session"]), tmp_path / "out")
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert cal["transfer_matrix_t_per_v"] == loaded.analysis.calibration["transfer_matrix_t_per_v"]
    html = (tmp_path / "out" / "report.html").read_text()
    assert "data:image/png;base64," in html  # the plots were rendered in the child
    assert (tmp_path / "out" / "firmware" / "fluxcal_calibration.h").is_file()


def test_a_failure_in_the_child_names_its_cause(tmp_path: Path) -> None:
    bad = tmp_path / "not-a-session.h5"
    bad.write_text("this is no HDF5 file")
    with pytest.raises(OutputError, match=r"failed: .*not-a-session\.h5"):
        write_outputs_in_child(bad, tmp_path / "out")
