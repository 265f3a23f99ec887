"""``fluxcal gui --autorun --screenshots DIR --exit-when-done``: run, six PNGs, exit code."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from PySide6.QtCore import QSettings
from PySide6.QtGui import QImage

from app.gui.main import run_gui
from app.gui.window import TABS

# SHORT of conftest.py as a procedure file, the way a user would pass one
SHORT_TOML = """
sensor_id = "autorun-test"
[connect]
zero_field_s = 0.3
[reference]
settle_s = 0.2
average_s = 0.5
[sweep]
frequency_hz = 0.5
amplitude_t = 50e-6
periods = 2.0
[noise]
duration_s = 20.0
resolution_hz = 0.2
[azimuth]
step_deg = 30.0
settle_s = 0.1
average_s = 0.3
"""


def _args(tmp_path: Path, **kw: Any) -> argparse.Namespace:
    procedure = tmp_path / "short.toml"
    procedure.write_text(SHORT_TOML)
    base = dict(
        bench="sim",
        scenario=None,
        speed=None,
        autorun=True,
        screenshots=str(tmp_path / "shots"),
        exit_when_done=True,
        out=str(tmp_path / "run"),
        procedure=str(procedure),
        settings=QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat),
    )
    base.update(kw)
    return argparse.Namespace(**base)


def test_autorun_writes_the_run_saves_six_views_and_exits_with_the_code(
    qapp: Any, tmp_path: Path
) -> None:
    code = run_gui(_args(tmp_path))
    assert code == 0
    run = tmp_path / "run"
    cal = json.loads((run / "calibration.json").read_text())
    assert cal["sensor_id"] == "autorun-test"
    assert all(g["passed"] for g in cal["gates"])
    for name in (
        "session.h5",
        "report.html",
        "firmware/fluxcal_calibration.h",
        "firmware/calibration.csv",
        "firmware/calibration.json",
    ):
        assert (run / name).is_file(), name
    for view in TABS:
        image = QImage(str(tmp_path / "shots" / f"{view}.png"))
        assert image.width() >= 1280 and image.height() >= 800, view
    # autorun leaves the user's settings alone
    assert not QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat).allKeys()


def test_a_bench_that_cannot_connect_exits_with_its_code(qapp: Any, tmp_path: Path) -> None:
    code = run_gui(_args(tmp_path, bench=str(tmp_path / "missing.toml"), screenshots=None))
    assert code == 2  # a bad bench file, as fluxcal calibrate says
    assert not (tmp_path / "run").exists()
