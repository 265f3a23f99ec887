"""``fluxcal gui``: open the window, and the automation hooks (autorun, screenshots, exit).

``fluxcal gui --bench sim --autorun --screenshots DIR --exit-when-done`` connects, runs the
default calibration (on the simulated bench as fast as the CPU allows unless ``--speed``), writes
the run's files (into ``--out DIR`` or a new timestamped folder under the user's data folder),
saves ``bench.png``, ``calibrate.png``, ``live.png``, ``results.png``, ``compass.png`` and
``export.png`` at 1280x800 into DIR, and exits with the calibration's exit code (0 ok, 3
instrument fault, 4 a quality gate failed, 130 aborted).

Ctrl+C in the terminal aborts a running calibration (coils to zero, session kept) and closes.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from PySide6.QtCore import (
    QEventLoop,
    QMessageLogContext,
    QObject,
    QSettings,
    QTimer,
    QtMsgType,
    qInstallMessageHandler,
)
from PySide6.QtWidgets import QApplication

from app.gui.window import MIN_SIZE, TABS, MainWindow
from app.gui.workers import BenchInfo, ConnectRequest, RunOutcome
from app.procedure.config import load_procedure
from instruments.errors import ConfigError

SETTLE_AFTER_RUN_MS = 1500
"""Live monitoring after the run before the screenshots, so the charts and compass have data."""
SCREENSHOT_STAGE_DEG = 60.0
"""Where the simulated stage is turned for the compass screenshot."""


class Autopilot(QObject):
    """Drive a window through connect, one calibration run, screenshots and exit.

    Args:
        window: the window to drive.
        request: the bench to connect.
        autorun: start the calibration once connected.
        screenshots: save the six views here after the run (or at once without autorun).
        exit_when_done: quit the application afterwards with the run's exit code.
    """

    def __init__(
        self,
        window: MainWindow,
        request: ConnectRequest,
        autorun: bool,
        screenshots: Path | None,
        exit_when_done: bool,
    ) -> None:
        super().__init__(window)
        self.window = window
        self.request = request
        self.autorun = autorun
        self.screenshots = screenshots
        self.exit_when_done = exit_when_done
        self.saved: list[Path] = []
        self._started = False
        window.bench_connected.connect(self._on_connected)
        window.run_finished.connect(self._on_run_finished)

    def start(self) -> None:
        """Connect the bench (the rest follows from the window's signals)."""
        self.window.connect_bench(self.request)

    def _on_connected(self, info: BenchInfo | None) -> None:
        if self._started:
            return
        self._started = True
        if info is None:  # connect failed: the window logged why and set the exit code
            self._finish()
            return
        if self.autorun:
            self.window.tabs.setCurrentIndex(TABS.index("live"))
            self.window.start_run()
        else:
            QTimer.singleShot(SETTLE_AFTER_RUN_MS, self._shoot)

    def _on_run_finished(self, outcome: RunOutcome) -> None:
        if self.screenshots is None and not self.exit_when_done:
            return
        info = self.window.bench_info
        if info is not None and info.simulated and info.stage_control:
            self.window.compass_view.request_stage(SCREENSHOT_STAGE_DEG)
        QTimer.singleShot(SETTLE_AFTER_RUN_MS, self._shoot)

    def _shoot(self) -> None:
        if self.screenshots is not None:
            self.saved = save_screenshots(self.window, self.screenshots)
            self.window.log("info", f"saved {len(self.saved)} screenshots to {self.screenshots}")
        self._finish()

    def _finish(self) -> None:
        if self.exit_when_done:
            self.window.close()


def save_screenshots(window: MainWindow, folder: Path) -> list[Path]:
    """Save a PNG of each main view at the window's size (at least 1280x800); return the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    if window.width() < MIN_SIZE[0] or window.height() < MIN_SIZE[1]:
        window.resize(max(window.width(), MIN_SIZE[0]), max(window.height(), MIN_SIZE[1]))
    app = QApplication.instance()
    window.results_view.wait_for_plots()
    current = window.tabs.currentIndex()
    paths = []
    for k, name in enumerate(TABS):
        window.tabs.setCurrentIndex(k)
        if app is not None:
            app.processEvents()
        if name == "live":
            window.live_view.redraw_now()
        elif name == "compass":
            window.compass_view.refresh()
        if app is not None:
            app.processEvents()
        path = folder / f"{name}.png"
        if not window.grab().save(str(path), "PNG"):
            raise OSError(f"could not write the screenshot {path}")
        paths.append(path)
    window.tabs.setCurrentIndex(current)
    return paths


def _ensure_platform(automated: bool) -> None:
    """Use Qt's offscreen platform for automation when there is no display to open.

    Raises:
        ConfigError: there is no display and the window is meant for a person.
    """
    if os.environ.get("QT_QPA_PLATFORM") or not sys.platform.startswith("linux"):
        return
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    if not automated:
        raise ConfigError(
            "fluxcal gui needs a display, and neither DISPLAY nor WAYLAND_DISPLAY is set; run "
            "it in a desktop session, or add --exit-when-done to run it offscreen."
        )
    os.environ["QT_QPA_PLATFORM"] = "offscreen"


OFFSCREEN_NOISE = ("does not support propagateSizeHints", "does not support raise")
"""Messages of Qt's offscreen platform about window-manager features it lacks."""


def _quiet_offscreen() -> Any:
    """Drop the offscreen platform's messages about features it lacks; pass on the rest."""
    previous: list[Any] = [None]

    def handler(mode: QtMsgType, context: QMessageLogContext, message: str) -> None:
        if any(noise in message for noise in OFFSCREEN_NOISE):
            return
        if previous[0] is not None:
            previous[0](mode, context, message)
        else:
            print(message, file=sys.stderr)

    previous[0] = qInstallMessageHandler(handler)
    return previous[0]


def run_gui(args: argparse.Namespace) -> int:
    """Open the desktop app as ``args`` says and return the exit code when it closes."""
    exit_when_done = bool(getattr(args, "exit_when_done", False))
    _ensure_platform(exit_when_done)
    app = QApplication.instance() or QApplication(sys.argv[:1])
    restore_handler = None
    if QApplication.platformName() == "offscreen":
        restore_handler = _quiet_offscreen()
    app.setApplicationName("fluxcal")
    settings: Any = getattr(args, "settings", None) or QSettings("fluxcal", "fluxcal")
    out = Path(args.out) if getattr(args, "out", None) else None
    automated = bool(getattr(args, "autorun", False)) or exit_when_done
    window = MainWindow(settings=settings, out_dir=out, unattended=exit_when_done)
    procedure_path = getattr(args, "procedure", None)
    if automated:
        window.set_procedure(load_procedure(procedure_path))  # the defaults unless given
    elif procedure_path:
        window.load_procedure_file(procedure_path)
    bench = str(getattr(args, "bench", "sim") or "sim")
    speed = getattr(args, "speed", None)
    if bench == "sim":
        window.bench_view.sim_radio.setChecked(True)
        window.bench_view.scenario.setText(getattr(args, "scenario", None) or "")
        if speed is not None or automated:
            window.bench_view.set_speed(None if speed is None or math.isinf(speed) else speed)
    else:
        window.bench_view.bench_file.setText(bench)
        window.bench_view.file_radio.setChecked(True)
    window.resize(*MIN_SIZE)
    window.show()

    shots = getattr(args, "screenshots", None)
    pilot = Autopilot(
        window,
        window.bench_view.request(),
        autorun=bool(getattr(args, "autorun", False)),
        screenshots=Path(shots) if shots else None,
        exit_when_done=exit_when_done,
    )
    QTimer.singleShot(0, pilot.start)

    # Ctrl+C: Python runs signal handlers only between bytecodes, so wake it up regularly
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT) if in_main else None
    if in_main:
        signal.signal(signal.SIGINT, lambda *_: window.request_quit(interrupted=True))
    waker = QTimer()
    waker.timeout.connect(lambda: None)
    waker.start(200)
    loop = QEventLoop()
    window.shutdown_complete.connect(loop.quit)
    try:
        if not window.closed:
            loop.exec()
    finally:
        waker.stop()
        if in_main:
            signal.signal(signal.SIGINT, previous)
        if restore_handler is not None:
            qInstallMessageHandler(restore_handler)
    code = window.exit_code
    window.deleteLater()
    return int(code)
