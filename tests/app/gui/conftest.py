"""Fixtures of the desktop-app tests: offscreen Qt, private settings, a window that shuts down."""

from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # before anything loads Qt

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PySide6.QtCore import QSettings

from app.gui.window import MainWindow
from app.procedure.config import (
    AzimuthStep,
    ConnectStep,
    NoiseStep,
    Procedure,
    ReferenceStep,
    SweepStep,
)

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "gui"

# Every step, but brief: a run takes a few seconds on the free-running simulated bench.
SHORT = Procedure(
    sensor_id="gui-test",
    connect=ConnectStep(zero_field_s=0.3),
    reference=ReferenceStep(settle_s=0.2, average_s=0.5),
    # 50 uT at 0.5 Hz slews 1.6 A/s with the 1e-4 T/A coil, within the supply's 2 A/s
    sweep=SweepStep(periods=2.0, frequency_hz=0.5, amplitude_t=50e-6),
    noise=NoiseStep(duration_s=20.0, resolution_hz=0.2),
    azimuth=AzimuthStep(step_deg=30.0, settle_s=0.1, average_s=0.3),
)

# On the offscreen platform every change of a top-level window's size limits logs this; it is
# the platform plugin's limitation, not the app's.
OFFSCREEN_NOISE = r"This plugin does not support propagateSizeHints\(\)"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if Path(str(item.fspath)).parent == Path(__file__).parent:
            item.add_marker(pytest.mark.qt_log_ignore(OFFSCREEN_NOISE))


@pytest.fixture
def settings(tmp_path: Path) -> QSettings:
    """Settings in a private INI file, so tests never touch the user's."""
    return QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)


def close_window(qtbot: Any, window: MainWindow) -> None:
    """Close ``window`` and wait until its worker threads have stopped."""
    if not window.closed:
        window.close()
        qtbot.waitUntil(lambda: window.closed, timeout=20_000)
    assert not window.bench_thread.isRunning()
    assert not window.file_thread.isRunning()


@pytest.fixture
def make_window(qtbot: Any, tmp_path: Path, settings: QSettings) -> Iterator[Any]:
    """Return a factory of windows (private settings and data folder), all closed at the end."""
    windows: list[MainWindow] = []

    def make(**kwargs: Any) -> MainWindow:
        kwargs.setdefault("settings", settings)
        kwargs.setdefault("data_dir", tmp_path / "data")
        w = MainWindow(**kwargs)
        w.resize(1280, 800)
        w.show()
        windows.append(w)
        return w

    yield make
    for w in windows:
        close_window(qtbot, w)
        w.deleteLater()


def connect_sim(qtbot: Any, window: MainWindow) -> None:
    """Click Connect with the simulated bench chosen and wait for the connection."""
    window.bench_view.sim_radio.setChecked(True)
    with qtbot.waitSignal(window.bench_connected, timeout=20_000) as blocker:
        qtbot.mouseClick(window.bench_view.connect_button, _left())
    assert blocker.args[0] is not None, "the simulated bench did not connect"


def _left() -> Any:
    from PySide6.QtCore import Qt

    return Qt.MouseButton.LeftButton


@pytest.fixture(scope="session")
def headless_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run SHORT headless on the simulated bench once: its session and calibration.json."""
    import json

    from app.procedure.sequence import Sequence
    from app.procedure.session import SessionWriter
    from app.runner import session_meta
    from instruments.bench import open_bench
    from instruments.benchfile import SIM_BENCH

    out = tmp_path_factory.mktemp("headless")
    with open_bench(SIM_BENCH) as bench:
        meta = session_meta(SHORT, bench.meta())
        with SessionWriter(out / "session.h5", meta) as session:
            result = Sequence(bench, SHORT, session).run()
    assert result.status == "complete", result.error
    assert result.calibration is not None
    path = out / "calibration.json"
    path.write_text(json.dumps(result.calibration, indent=2) + "\n")
    return {"session": out / "session.h5", "calibration": result.calibration, "path": path}
