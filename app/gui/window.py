"""The main window: tabs, toolbar with the always-reachable "Coils off", prompt banner, log, status.

The window talks to the instruments only through ``BenchWorker`` on the bench thread: commands go
out as queued signals (abort and prompt answers as thread-safe calls), results come back as
signals. Files go through ``FileWorker`` on the file thread. Nothing here blocks on an
instrument or a disk.
"""

from __future__ import annotations

import datetime as dt
import html
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QSettings, QStandardPaths, Qt, QThread, Signal
from PySide6.QtGui import QAction, QCloseEvent, QFont, QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QApplication,
    QFrame,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QPlainTextEdit,
    QPushButton,
    QSizePolicy,
    QSplitter,
    QTabWidget,
    QToolBar,
    QVBoxLayout,
    QWidget,
)

from app.gui.bench_view import BenchView
from app.gui.calibrate_view import CalibrateView
from app.gui.compass_view import CompassView
from app.gui.export_view import ExportView
from app.gui.live_view import LiveView
from app.gui.results_view import ResultsView
from app.gui.streams import LiveStreams
from app.gui.viewmodels import EXIT_OK, ProcedureForm, RunProgress
from app.gui.workers import (
    BenchInfo,
    BenchWorker,
    ConnectRequest,
    FileWorker,
    HardwareScan,
    Job,
    LoadedSession,
    RunOutcome,
    RunRequest,
    copy_file_job,
    load_calibration_job,
    load_session_job,
    scan_hardware_job,
    write_text_job,
)
from app.plots import display_unit, pretty_unit
from app.procedure.config import Procedure, load_procedure
from app.procedure.figures import Figures
from instruments.errors import ConfigError

COIL_LABEL_EVERY_S = 0.2
TABS = ("bench", "calibrate", "live", "results", "compass", "export")
TAB_TITLES = ("Bench", "Calibrate", "Live", "Results", "Compass", "Export")
MIN_SIZE = (1280, 800)


def default_data_dir() -> Path:
    """Return the user's data folder for fluxcal (runs go into ``runs/`` inside it)."""
    loc = QStandardPaths.writableLocation(QStandardPaths.StandardLocation.AppDataLocation)
    return Path(loc) if loc else Path.home() / ".fluxcal"


class MainWindow(QMainWindow):
    """fluxcal's desktop window.

    Args:
        settings: where choices persist (default: the user's fluxcal settings).
        out_dir: write every run's files exactly here (``--out``); None: a new timestamped
            folder in the runs folder.
        data_dir: the default runs folder's parent (None: the user's data directory).
        unattended: no dialogs (automation); errors go to the log and the exit code.
    """

    run_finished = Signal(object)  # RunOutcome, after the window has shown it
    bench_connected = Signal(object)  # BenchInfo or None
    job_finished = Signal(str, object)  # token, result or None on failure
    shutdown_complete = Signal()  # the workers stopped and the window closed
    # commands to the workers (queued: they run on the workers' threads)
    _to_connect = Signal(object)
    _to_disconnect = Signal()
    _to_run = Signal(object)
    _to_coils_off = Signal()
    _to_stage = Signal(float)
    _to_monitor = Signal(bool)
    _to_shutdown = Signal()
    _to_job = Signal(object)

    def __init__(
        self,
        settings: QSettings | None = None,
        out_dir: Path | None = None,
        data_dir: Path | None = None,
        unattended: bool = False,
    ) -> None:
        super().__init__()
        self.settings = settings if settings is not None else QSettings("fluxcal", "fluxcal")
        self.fixed_out_dir = out_dir
        self.data_dir = data_dir if data_dir is not None else default_data_dir()
        self.unattended = unattended
        self.bench_info: BenchInfo | None = None
        self.running = False
        self.connecting = False
        self.calibration: dict[str, Any] | None = None
        self.calibration_text = ""
        self.figures: Figures | None = None
        self.session_path: Path | None = None
        self.last_outcome: RunOutcome | None = None
        self.exit_code = EXIT_OK
        self.base_procedure = Procedure()
        self.progress_model = RunProgress()
        self.confirm_close: Callable[[], bool] = self._ask_close
        self._close_after_run = False
        self._shutting_down = False
        self._closed = False
        self._dialogs: list[QMessageBox] = []
        self._coil_shown_at = 0.0
        self.setWindowTitle("fluxcal - tri-axis fluxgate calibration")
        self.resize(*MIN_SIZE)

        self.streams = LiveStreams()
        self._build_ui()
        self._start_workers()
        self._load_settings()
        self._update_state()
        self.run_job("scan", scan_hardware_job)
        last = str(self.settings.value("calibration/last_path", "") or "")
        if last and Path(last).is_file():
            self.run_job("startup-calibration", load_calibration_job, Path(last))

    # ============================================================================ building
    def _build_ui(self) -> None:
        bar = QToolBar("Run")
        bar.setMovable(False)
        bar.setFloatable(False)
        self.addToolBar(Qt.ToolBarArea.TopToolBarArea, bar)
        self.start_action = QAction("Start calibration", self)
        self.start_action.setShortcut(QKeySequence(Qt.Key.Key_F5))
        self.start_action.setToolTip("Start the calibration (F5)")
        self.start_action.triggered.connect(self.start_run)
        self.abort_action = QAction("Abort", self)
        self.abort_action.setShortcuts([QKeySequence(Qt.Key.Key_Escape), QKeySequence("Shift+F5")])
        self.abort_action.setToolTip("Abort the run: coils to zero, session kept (Esc)")
        self.abort_action.triggered.connect(self.abort_run)
        bar.addAction(self.start_action)
        bar.addAction(self.abort_action)
        self.run_label = QLabel("")
        self.run_label.setContentsMargins(12, 0, 12, 0)
        self.run_label.setFixedWidth(420)  # a changing text must not re-layout the window
        bar.addWidget(self.run_label)
        spacer = QWidget()
        spacer.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Preferred)
        bar.addWidget(spacer)
        self.coils_button = QPushButton("COILS OFF  (F12)")
        self.coils_button.setToolTip(
            "Ramp the coil currents to zero and switch the outputs off; aborts a running "
            "calibration first (F12 or Ctrl+Shift+X, from any tab)"
        )
        f = QFont(self.font())
        f.setBold(True)
        f.setPixelSize(17)
        self.coils_button.setFont(f)
        self.coils_button.setMinimumSize(210, 40)
        self.coils_button.setStyleSheet(
            "QPushButton { background: #c62828; color: white; border-radius: 6px; "
            "padding: 4px 14px; } QPushButton:pressed { background: #8e0000; }"
        )
        self.coils_button.clicked.connect(self.coils_off)
        bar.addWidget(self.coils_button)
        self.coils_action = QAction("Coils off", self)
        self.coils_action.setShortcuts([QKeySequence(Qt.Key.Key_F12), QKeySequence("Ctrl+Shift+X")])
        self.coils_action.setShortcutContext(Qt.ShortcutContext.ApplicationShortcut)
        self.coils_action.triggered.connect(self.coils_off)
        self.addAction(self.coils_action)

        central = QWidget()
        outer = QVBoxLayout(central)
        outer.setContentsMargins(4, 2, 4, 2)
        outer.setSpacing(4)
        self.setCentralWidget(central)

        self.prompt_banner = QFrame()
        self.prompt_banner.setStyleSheet(
            "QFrame { background: #ffd600; border: 3px solid #e65100; border-radius: 6px; }"
            "QLabel { color: #1a1a1a; border: none; }"
        )
        pb = QHBoxLayout(self.prompt_banner)
        self.prompt_label = QLabel("")
        pf = QFont(self.font())
        pf.setPixelSize(24)
        pf.setBold(True)
        self.prompt_label.setFont(pf)
        self.prompt_label.setWordWrap(True)
        self.prompt_ok = QPushButton("Done - continue  (Enter)")
        self.prompt_cancel = QPushButton("Abort the run")
        for b in (self.prompt_ok, self.prompt_cancel):
            b.setMinimumHeight(44)
            b.setFont(pf)
        self.prompt_ok.clicked.connect(lambda: self.answer_prompt(True))
        self.prompt_cancel.clicked.connect(lambda: self.answer_prompt(False))
        pb.addWidget(self.prompt_label, 1)
        pb.addWidget(self.prompt_ok)
        pb.addWidget(self.prompt_cancel)
        self.prompt_banner.hide()
        outer.addWidget(self.prompt_banner)
        self._prompt_keys = [
            QShortcut(QKeySequence(k), self, lambda: self.answer_prompt(True))
            for k in (Qt.Key.Key_Return, Qt.Key.Key_Enter)
        ]
        for s in self._prompt_keys:
            s.setEnabled(False)

        splitter = QSplitter(Qt.Orientation.Vertical)
        outer.addWidget(splitter, 1)
        self.tabs = QTabWidget()
        self.bench_view = BenchView()
        self.calibrate_view = CalibrateView()
        self.live_view = LiveView(self.streams)
        self.results_view = ResultsView()
        self.compass_view = CompassView(self.streams)
        self.export_view = ExportView()
        self.views: dict[str, QWidget] = dict(
            zip(
                TABS,
                (
                    self.bench_view,
                    self.calibrate_view,
                    self.live_view,
                    self.results_view,
                    self.compass_view,
                    self.export_view,
                ),
                strict=True,
            )
        )
        for k, (name, title) in enumerate(zip(TABS, TAB_TITLES, strict=True)):
            self.tabs.addTab(self.views[name], f"{title}")
            self.tabs.setTabToolTip(k, f"{title} (Ctrl+{k + 1})")
            QShortcut(QKeySequence(f"Ctrl+{k + 1}"), self, lambda k=k: self.tabs.setCurrentIndex(k))
        splitter.addWidget(self.tabs)
        self.log_panel = QPlainTextEdit()
        self.log_panel.setReadOnly(True)
        self.log_panel.setMaximumBlockCount(5000)
        self.log_panel.setPlaceholderText("Log")
        splitter.addWidget(self.log_panel)
        splitter.setStretchFactor(0, 1)
        splitter.setStretchFactor(1, 0)
        splitter.setSizes([620, 90])
        self.splitter = splitter
        QShortcut(
            QKeySequence(Qt.Key.Key_Space),
            self.live_view,
            lambda: self.live_view.set_paused(not self.live_view.paused),
            context=Qt.ShortcutContext.WidgetWithChildrenShortcut,
        )

        self.state_label = QLabel("Not connected")
        self.coil_label = QLabel("Coils: -")
        self.coil_label.setFixedWidth(300)
        self.identity_label = QLabel("")
        self.identity_label.setMaximumWidth(560)
        self.statusBar().addWidget(self.state_label, 1)
        self.statusBar().addPermanentWidget(self.identity_label)
        self.statusBar().addPermanentWidget(self.coil_label)

        # view signals
        self.bench_view.connect_requested.connect(self.connect_bench)
        self.bench_view.disconnect_requested.connect(self.disconnect_bench)
        self.bench_view.scan_requested.connect(lambda: self.run_job("scan", scan_hardware_job))
        self.bench_view.speed.currentIndexChanged.connect(self._speed_changed)
        self.calibrate_view.start_requested.connect(self.start_run)
        self.calibrate_view.abort_requested.connect(self.abort_run)
        self.calibrate_view.defaults_requested.connect(self._defaults)
        self.calibrate_view.load_procedure_requested.connect(self.load_procedure_file)
        self.compass_view.stage_requested.connect(self._request_stage)
        self.export_view.save_export_requested.connect(self.save_export)
        self.export_view.open_session_requested.connect(self.open_session)
        self.export_view.save_session_requested.connect(self.save_session)
        self.export_view.open_calibration_requested.connect(self.load_calibration)
        self.export_view.set_session(None)

    def _start_workers(self) -> None:
        self.bench_thread = QThread(self)
        self.bench_thread.setObjectName("fluxcal-bench")
        self.worker = BenchWorker()
        self.worker.moveToThread(self.bench_thread)
        self.file_thread = QThread(self)
        self.file_thread.setObjectName("fluxcal-files")
        self.file_worker = FileWorker()
        self.file_worker.moveToThread(self.file_thread)

        w = self.worker
        self._to_connect.connect(w.connect_bench)
        self._to_disconnect.connect(w.disconnect_bench)
        self._to_run.connect(w.start_run)
        self._to_coils_off.connect(w.coils_off)
        self._to_stage.connect(w.set_stage)
        self._to_monitor.connect(w.set_monitoring)
        self._to_shutdown.connect(w.shutdown)
        self._to_job.connect(self.file_worker.run_job)

        w.connected.connect(self._on_connected)
        w.disconnected.connect(self._on_disconnected)
        w.connect_failed.connect(self._on_connect_failed)
        w.samples.connect(self._on_samples)
        w.step_started.connect(self._on_step_started)
        w.progress.connect(self._on_progress)
        w.step_finished.connect(self._on_step_finished)
        w.log.connect(self.log)
        w.run_started.connect(self._on_run_started)
        w.run_finished.connect(self._on_run_finished)
        w.prompt.connect(self._on_prompt)
        w.prompt_closed.connect(self._on_prompt_closed)
        w.coil_state.connect(self._on_coil_state)
        w.stage.connect(self.compass_view.set_stage)
        w.fault.connect(self._on_fault)
        w.shut_down.connect(self._on_shut_down)
        self.file_worker.done.connect(self._on_job_done)
        self.file_worker.failed.connect(self._on_job_failed)
        self.bench_thread.start()
        self.file_thread.start()

    # ============================================================================= commands
    def connect_bench(self, request: ConnectRequest | None = None) -> None:
        """Connect the bench the Bench tab describes (or ``request``), off the GUI thread."""
        if self.running:
            return
        req = request or self.bench_view.request()
        try:
            sens = self._procedure().datasheet_sensitivity_v_per_t
        except ConfigError:
            sens = self.base_procedure.datasheet_sensitivity_v_per_t
        if req.datasheet_sensitivity_v_per_t != sens:
            req = ConnectRequest(req.bench, req.scenario, req.speed, sens)
        if req.bench != "sim" and not req.bench:
            self._warn(
                "Choose a bench file", "Give the bench file's path, or choose the simulated bench."
            )
            return
        self.connecting = True
        self.log(
            "info", f"connecting to {'the simulated bench' if req.bench == 'sim' else req.bench}"
        )
        self._update_state()
        self._to_connect.emit(req)

    def disconnect_bench(self) -> None:
        """Switch the coils off and close the bench."""
        if not self.running:
            self._to_disconnect.emit()

    def start_run(self) -> None:
        """Start the calibration with the Calibrate tab's settings."""
        if self.running or self.bench_info is None or self.connecting:
            if self.bench_info is None:
                self.log("warning", "start: connect a bench first (Bench tab)")
            return
        try:
            proc = self._procedure()
        except ConfigError as exc:
            self._warn("Check the settings", str(exc))
            return
        out = self._new_out_dir()
        self.progress_model.reset(proc_steps(proc))
        self.calibrate_view.show_progress(self.progress_model)
        self.running = True
        self._update_state()
        self.log("info", f"starting the calibration; files go to {out}")
        self._to_run.emit(RunRequest(proc, out))

    def abort_run(self) -> None:
        """Abort a running calibration: coils to zero, session kept."""
        if self.running:
            self.log("warning", "abort requested: stopping at the next block, coils to zero")
            self.worker.request_abort()
            self.calibrate_view.set_message("Aborting: ramping the coils to zero...")

    def coils_off(self) -> None:
        """Switch the coils off now; during a run, abort it first (the run's finally ramps down)."""
        if self.running:
            self.abort_run()
        self._to_coils_off.emit()

    def answer_prompt(self, confirmed: bool) -> None:
        """Answer the operator prompt on screen."""
        if not self.prompt_banner.isVisible():
            return
        self.log("info", "operator: done" if confirmed else "operator: declined; aborting")
        self.worker.answer_prompt(confirmed)
        self._on_prompt_closed()

    def run_job(self, token: str, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the file thread; the result comes back in ``_on_job_done``."""
        self._to_job.emit(Job(token, fn, args))

    def load_calibration(self, path: str | Path) -> None:
        """Load a calibration.json to monitor with (and to export)."""
        self.run_job("calibration", load_calibration_job, Path(path))

    def open_session(self, path: str | Path) -> None:
        """Open a session file and show its results."""
        self.log("info", f"opening session {path}")
        self.run_job("session", load_session_job, Path(path))

    def save_session(self, path: str | Path) -> None:
        """Copy the current session file to ``path``."""
        if self.session_path is None:
            return
        self.run_job("save-session", copy_file_job, self.session_path, Path(path))

    def save_export(self, path: str | Path, text: str | None = None) -> None:
        """Write the Export tab's current export (or ``text``) to ``path``."""
        body = self.export_view.export() if text is None else text
        if body:
            self.run_job("save-export", write_text_job, Path(path), body)

    def load_procedure_file(self, path: str | Path) -> None:
        """Use a procedure TOML as the base (its gates and extras) and show its settings."""
        try:
            proc = load_procedure(path)
        except ConfigError as exc:
            self._warn("Cannot use this procedure file", str(exc))
            return
        self.base_procedure = proc
        self.calibrate_view.set_form(ProcedureForm.from_procedure(proc))
        self.calibrate_view.settings_note.setText(f"Based on {path}.")
        self.log("info", f"procedure settings from {path}")

    def set_procedure(self, proc: Procedure) -> None:
        """Show ``proc`` in the Calibrate tab and use it as the base."""
        self.base_procedure = proc
        self.calibrate_view.set_form(ProcedureForm.from_procedure(proc))

    def request_quit(self, interrupted: bool = False) -> None:
        """Close the window; ``interrupted`` (Ctrl+C) aborts a run without asking."""
        if interrupted and self.running:
            self.log("warning", "interrupted: aborting the run, coils to zero, session kept")
            self._close_after_run = True
            self.abort_run()
            return
        self.close()

    def _procedure(self) -> Procedure:
        return self.calibrate_view.form().to_procedure(self.base_procedure)

    def _new_out_dir(self) -> Path:
        if self.fixed_out_dir is not None:
            return self.fixed_out_dir
        parent = self.calibrate_view.output_dir() or (self.data_dir / "runs")
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = parent / stamp
        k = 1
        while out.exists():
            k += 1
            out = parent / f"{stamp}-{k}"
        return out

    def _request_stage(self, angle_deg: float) -> None:
        if self.bench_info is not None and not self.running:
            self._to_stage.emit(float(angle_deg))

    def _speed_changed(self) -> None:
        info = self.bench_info
        if info is not None and info.simulated and not self.running and not self.connecting:
            if self.bench_view.sim_radio.isChecked():
                self.connect_bench()

    def _defaults(self) -> None:
        self.base_procedure = Procedure()
        self.calibrate_view.set_form(ProcedureForm())
        self.calibrate_view.settings_note.setText("")

    # ========================================================================= worker events
    def _on_connected(self, info: BenchInfo) -> None:
        self.connecting = False
        self.bench_info = info
        if info.rate_hz != self.streams.rate_hz:
            self.streams.resize(info.rate_hz)
            self.live_view.resize_buffers()
        self.bench_view.set_connected(info)
        self._update_state()
        self.bench_connected.emit(info)

    def _on_disconnected(self) -> None:
        self.bench_info = None
        self.connecting = False
        self.bench_view.set_connected(None)
        self.coil_label.setText("Coils: -")
        self._update_state()
        self.bench_connected.emit(None)

    def _on_connect_failed(self, message: str, hint: str, code: int) -> None:
        self.connecting = False
        self.bench_info = None
        self.bench_view.set_connected(None)
        self.log("error", f"connect failed: {message}")
        self.exit_code = code
        self._update_state()
        self._error("Could not connect the bench", message, hint)
        self.bench_connected.emit(None)

    def _on_samples(self, t: Any, v: Any, b: Any) -> None:
        self.streams.append(t, v)
        if self.running and b.shape[1]:
            now = time.monotonic()
            if now - self._coil_shown_at >= COIL_LABEL_EVERY_S:
                self._coil_shown_at = now
                self._show_run_field(b[:, -1])

    def _show_run_field(self, field_t: Any) -> None:
        """During a run the coils follow the sequence: show the field it commands."""
        if float(np.max(np.abs(field_t))) > 0.0:
            scale, unit = display_unit(field_t)
            text = "Coils: ON  B = " + " ".join(f"{x * scale:+.1f}" for x in field_t)
            self.coil_label.setText(f"{text} {pretty_unit(unit)}")
            self.coil_label.setStyleSheet("color: white; background: #c62828; padding: 0 6px;")
        else:
            self.coil_label.setText("Coils: run, commanded field zero")
            self.coil_label.setStyleSheet("color: #e65100; font-weight: bold;")

    def _on_run_started(self, request: RunRequest) -> None:
        self.running = True
        self._update_state()

    def _on_step_started(self, step: str, index: int, total: int) -> None:
        self.progress_model.step_started(step)
        self.calibrate_view.show_progress(self.progress_model)
        self.run_label.setText(f"step {index + 1}/{total}: {step}")

    def _on_progress(self, step: str, frac: float, overall: float, left: float) -> None:
        self.progress_model.progress(step, frac, overall, left)
        self.calibrate_view.show_progress(self.progress_model)
        self.run_label.setText(
            f"{step} {round(100 * overall)} %, {self.progress_model.time_left_text()}"
        )

    def _on_step_finished(self, step: str, status: str) -> None:
        self.progress_model.step_finished(step, status)
        self.calibrate_view.show_progress(self.progress_model)

    def _on_run_finished(self, outcome: RunOutcome) -> None:
        self.running = False
        self.last_outcome = outcome
        self.exit_code = outcome.exit_code
        self.progress_model.finished(outcome.status)
        self.calibrate_view.show_progress(self.progress_model)
        self._on_prompt_closed()
        self.session_path = outcome.session_path if outcome.session_path.exists() else None
        self.export_view.set_session(None if self.session_path is None else str(self.session_path))
        self.calibrate_view.last_out.setText(f"Last run: {outcome.out_dir}")
        if outcome.calibration is not None:
            figures = None if outcome.analysis is None else outcome.analysis.figures
            self._use_calibration(
                outcome.calibration,
                outcome.calibration_text or "",
                figures,
                f"Run of {dt.datetime.now():%Y-%m-%d %H:%M}, files in {outcome.out_dir}",
            )
            cal_path = outcome.out_dir / "calibration.json"
            if outcome.calibration_text is not None and not self.unattended:
                self.settings.setValue("calibration/last_path", str(cal_path))
        status_text = {
            "complete": "Calibration complete"
            if outcome.exit_code == EXIT_OK
            else "Calibration complete, but a quality gate failed",
            "aborted": "Aborted: coils at zero, session kept",
            "failed": "The calibration failed: coils at zero, session kept",
        }[outcome.status]
        self.calibrate_view.set_message(status_text)
        self.run_label.setText(status_text)
        self._update_state()
        if outcome.status == "complete" and outcome.calibration is not None:
            self.tabs.setCurrentIndex(TABS.index("results"))
        if outcome.status == "failed" and outcome.error_type == "OperatorAbort":
            self.log("warning", f"the operator declined a prompt: {outcome.error}")
        elif outcome.status == "failed":
            self._error(
                "The calibration stopped",
                outcome.error or "unknown error",
                (outcome.hint or "")
                + (
                    "\n\nThe coils are at zero and switched off."
                    if outcome.coils_safe
                    else "\n\nTHE COILS MAY STILL BE ON: switch the supply off at its front panel."
                )
                + f"\nThe session so far is in {outcome.session_path}.",
            )
        self.run_finished.emit(outcome)
        if self._close_after_run:
            self._close_after_run = False
            self._begin_shutdown()

    def _on_prompt(self, message: str) -> None:
        if self.unattended:  # --exit-when-done: nobody is there to turn the stage
            self.log("error", f"no operator to ask (unattended run), declining: {message}")
            self.worker.answer_prompt(False)
            return
        self.prompt_label.setText(
            f"\u26a0  {message}\nPress Enter (or Done) when it is done; Abort stops the run."
        )
        self.prompt_banner.show()
        for s in self._prompt_keys:
            s.setEnabled(True)
        self.prompt_ok.setFocus()
        if QApplication.platformName() not in ("offscreen", "minimal"):  # no stacking there
            self.raise_()
            self.activateWindow()
        QApplication.alert(self)
        QApplication.beep()

    def _on_prompt_closed(self) -> None:
        self.prompt_banner.hide()
        for s in self._prompt_keys:
            s.setEnabled(False)

    def _on_coil_state(self, currents: Any, on: Any) -> None:
        if any(on):
            text = "Coils: ON  " + " ".join(f"{c:+.3f}" for c in currents) + " A"
            self.coil_label.setStyleSheet("color: white; background: #c62828; padding: 0 6px;")
        else:
            peak = max(abs(float(c)) for c in currents) if len(currents) else 0.0
            text = f"Coils: off ({peak:.3f} A)"
            self.coil_label.setStyleSheet("color: #2e7d32; font-weight: bold;")
        self.coil_label.setText(text)

    def _on_fault(self, message: str, hint: str) -> None:
        self.log("error", message)
        self._error("Instrument fault", message, hint + "\n\nThe coils were switched off.")

    def _on_job_done(self, token: str, result: Any) -> None:
        if token == "scan" and isinstance(result, HardwareScan):
            self.bench_view.set_scan(result)
        elif token in ("calibration", "startup-calibration"):
            calibration, text = result
            self._use_calibration(calibration, text, None, "Loaded calibration.json")
            if token == "calibration":
                self.log("info", "calibration loaded; the live view and compass use it now")
        elif token == "session" and isinstance(result, LoadedSession):
            self.session_path = result.path
            self.export_view.set_session(str(result.path))
            steps = ", ".join(f"{k} {v}" for k, v in result.steps.items())
            self.log("info", f"session {result.path}: {steps}")
            if result.note:
                self.log("warning", result.note)
            if result.calibration is not None:
                figures = None if result.analysis is None else result.analysis.figures
                self._use_calibration(
                    result.calibration,
                    result.calibration_text or "",
                    figures,
                    f"Session {result.path}",
                )
                self.tabs.setCurrentIndex(TABS.index("results"))
        elif token in ("save-export", "save-session"):
            self.log("info", f"wrote {result}")
        self.job_finished.emit(token, result)

    def _on_job_failed(self, token: str, message: str, hint: str) -> None:
        self.log("error", f"{token}: {message}")
        if token != "startup-calibration":
            self._error("That did not work", message, hint)
        self.job_finished.emit(token, None)

    def _use_calibration(
        self, calibration: dict[str, Any], text: str, figures: Figures | None, source: str
    ) -> None:
        self.calibration = calibration
        self.calibration_text = text
        self.figures = figures
        self.results_view.show_results(calibration, figures, source)
        self.export_view.set_calibration(calibration, text, source)
        self.streams.set_calibration(calibration)
        self.live_view.update_calibration_label()

    # ================================================================================ state
    def _update_state(self) -> None:
        connected = self.bench_info is not None
        can_start = connected and not self.running and not self.connecting
        self.start_action.setEnabled(can_start)
        self.abort_action.setEnabled(self.running)
        self.calibrate_view.set_running(self.running, can_start)
        self.bench_view.set_busy(
            self.running or self.connecting, "Connecting..." if self.connecting else ""
        )
        self.export_view.set_busy(self.running)
        info = self.bench_info
        stage_ok = connected and info is not None and info.stage_control and not self.running
        why = (
            "Not available during a run."
            if self.running
            else "Connect a bench with a simulated or motorised stage to turn it."
        )
        self.compass_view.set_stage_enabled(stage_ok, "" if stage_ok else why)
        if self.running:
            state = "Running the calibration"
        elif self.connecting:
            state = "Connecting..."
        elif connected and info is not None:
            state = f"Connected: {info.name}; live view running"
        else:
            state = "Not connected"
        self.state_label.setText(state)
        if info is not None:
            ident = " | ".join(f"{k}: {v}" for k, v in info.identity.items())
            self.identity_label.setText(_elide(ident, 90))
            self.identity_label.setToolTip(ident)
        else:
            self.identity_label.setText("")

    def log(self, level: str, message: str) -> None:
        """Append a line to the log panel."""
        color = {"error": "#c62828", "warning": "#e65100"}.get(level, "")
        stamp = dt.datetime.now().strftime("%H:%M:%S")
        text = html.escape(message).replace("\n", "<br>")
        style = f' style="color:{color}"' if color else ""
        self.log_panel.appendHtml(f"<span{style}>{stamp} {level}: {text}</span>")

    def _warn(self, title: str, message: str) -> None:
        self.log("warning", message)
        if not self.unattended:
            self._show_box(QMessageBox.Icon.Warning, title, message)

    def _error(self, title: str, message: str, hint: str) -> None:
        if self.unattended:
            self.log("error", f"{title}: {message} {hint}")
            return
        self._show_box(QMessageBox.Icon.Critical, title, f"{message}\n\nWhat to check: {hint}")

    def _show_box(self, icon: QMessageBox.Icon, title: str, text: str) -> None:
        box = QMessageBox(icon, title, text, QMessageBox.StandardButton.Ok, self)
        box.setWindowModality(Qt.WindowModality.WindowModal)
        box.finished.connect(
            lambda _=0, b=box: self._dialogs.remove(b) if b in self._dialogs else None
        )
        self._dialogs.append(box)
        box.open()  # never blocks: worker signals keep flowing

    @property
    def open_dialogs(self) -> list[QMessageBox]:
        """Return the message boxes on screen (for tests and automation)."""
        return list(self._dialogs)

    # ============================================================================= settings
    def _load_settings(self) -> None:
        s = self.settings
        self.bench_view.load_settings(s)
        values = {
            k.removeprefix("procedure/"): s.value(k)
            for k in s.allKeys()
            if k.startswith("procedure/")
        }
        self.calibrate_view.set_form(ProcedureForm.from_settings(values))
        self.calibrate_view.out_dir.setText(str(s.value("run/folder", "") or ""))
        try:
            span = float(s.value("live/span_s", 10.0))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            span = 10.0
        idx = self.live_view.span.findData(span)
        if idx >= 0:
            self.live_view.span.setCurrentIndex(idx)
        geometry = s.value("window/geometry")
        if geometry is not None:
            self.restoreGeometry(geometry)  # type: ignore[arg-type]
        try:
            tab = int(s.value("window/tab", 0))  # type: ignore[call-overload]
        except (TypeError, ValueError):
            tab = 0
        self.tabs.setCurrentIndex(min(max(tab, 0), len(TABS) - 1))

    def save_settings(self) -> None:
        """Write the window's choices to the settings."""
        s = self.settings
        self.bench_view.save_settings(s)
        for k, v in self.calibrate_view.form().to_settings().items():
            s.setValue(f"procedure/{k}", v)
        s.setValue("run/folder", self.calibrate_view.out_dir.text())
        s.setValue("live/span_s", self.live_view.span_s)
        s.setValue("window/geometry", self.saveGeometry())
        s.setValue("window/tab", self.tabs.currentIndex())
        s.sync()

    # ============================================================================= closing
    def _ask_close(self) -> bool:
        answer = QMessageBox.question(
            self,
            "A calibration is running",
            "A calibration is running. Abort it, ramp the coils to zero, keep the session "
            "recorded so far, and close fluxcal?",
        )
        return answer == QMessageBox.StandardButton.Yes

    def closeEvent(self, event: QCloseEvent) -> None:
        if self._closed:
            event.accept()
            return
        event.ignore()
        if self.running:
            if self._close_after_run or self.unattended or self.confirm_close():
                self._close_after_run = True
                self.abort_run()
            return
        self._begin_shutdown()

    def _begin_shutdown(self) -> None:
        if self._shutting_down:
            return
        self._shutting_down = True
        if not self.unattended:
            self.save_settings()
        self.live_view.timer.stop()
        self.compass_view.timer.stop()
        self.state_label.setText("Closing: coils to zero...")
        self._to_shutdown.emit()

    def _on_shut_down(self) -> None:
        self.file_thread.quit()
        self.bench_thread.quit()
        self.file_thread.wait()
        self.bench_thread.wait()
        self._closed = True
        for box in list(self._dialogs):
            box.close()
        self.close()
        self.shutdown_complete.emit()

    @property
    def closed(self) -> bool:
        """True once the workers have stopped and the window has closed."""
        return self._closed


def proc_steps(proc: Procedure) -> dict[str, bool]:
    """Return {step: enabled} of a procedure."""
    from app.procedure.config import STEPS

    return {s: bool(getattr(proc, s).enabled) for s in STEPS}


def _elide(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "\u2026"
