"""The Calibrate tab: the steps as a checklist with progress, Start/Abort and the settings."""

from __future__ import annotations

from pathlib import Path

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QFont
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from app.gui.viewmodels import (
    ProcedureForm,
    RunProgress,
    method_choices,
    step_title,
    steps_for_method,
)
from app.procedure.config import STEPS

_STATUS_TEXT = {
    "pending": "waiting",
    "running": "running",
    "complete": "done",
    "aborted": "aborted",
    "failed": "FAILED",
    "skipped": "skipped",
}
_STATUS_COLOR = {
    "running": "#1565c0",
    "complete": "#2e7d32",
    "aborted": "#ef6c00",
    "failed": "#c62828",
    "skipped": "#888888",
}

# (form field, label, unit suffix, minimum, maximum, decimals, step)
_FIELDS = (
    ("reference_field_ut", "Reference field", " uT", 0.1, 1000.0, 1, 5.0),
    ("reference_settle_s", "Settle time", " s", 0.0, 60.0, 2, 0.1),
    ("reference_average_s", "Averaging time", " s", 0.01, 600.0, 2, 0.1),
    ("sweep_amplitude_ut", "Sweep amplitude", " uT", 0.1, 1000.0, 1, 5.0),
    ("sweep_periods", "Sweep periods", "", 2.0, 100.0, 1, 1.0),
    ("sweep_frequency_hz", "Sweep frequency", " Hz", 0.001, 10.0, 3, 0.025),
    ("noise_duration_s", "Noise record length", " s", 1.0, 7200.0, 1, 10.0),
    ("azimuth_step_deg", "Azimuth step", " deg", 1.0, 90.0, 1, 5.0),
    ("azimuth_settle_s", "Azimuth settle time", " s", 0.0, 60.0, 2, 0.1),
    ("azimuth_average_s", "Azimuth averaging time", " s", 0.01, 600.0, 2, 0.1),
)


class CalibrateView(QWidget):
    """Checklist, progress, Start/Abort, output folder and the procedure settings."""

    start_requested = Signal()
    abort_requested = Signal()
    defaults_requested = Signal()
    load_procedure_requested = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        outer = QHBoxLayout(self)
        left = QVBoxLayout()
        outer.addLayout(left, 3)

        steps = QGroupBox("Steps")
        grid = QGridLayout(steps)
        self.step_checks: dict[str, QCheckBox] = {}
        self.step_status: dict[str, QLabel] = {}
        self.step_bars: dict[str, QProgressBar] = {}
        for row, step in enumerate(STEPS):
            check = QCheckBox(f"{row + 1}. {step_title(step)}")
            check.setChecked(True)
            if step == "connect":
                check.setEnabled(False)  # the self-check always runs
                check.setToolTip("The self-check always runs.")
            status = QLabel(_STATUS_TEXT["pending"])
            status.setMinimumWidth(70)
            bar = QProgressBar()
            bar.setRange(0, 1000)
            bar.setTextVisible(False)
            bar.setMaximumHeight(14)
            grid.addWidget(check, row, 0)
            grid.addWidget(status, row, 1)
            grid.addWidget(bar, row, 2)
            self.step_checks[step] = check
            self.step_status[step] = status
            self.step_bars[step] = bar
        grid.setColumnStretch(2, 1)
        left.addWidget(steps)

        overall = QGroupBox("Progress")
        v = QVBoxLayout(overall)
        self.overall_bar = QProgressBar()
        self.overall_bar.setRange(0, 1000)
        self.overall_bar.setFormat("%p %")
        self.overall_bar.setMinimumHeight(26)
        self.time_left = QLabel("--")
        big = QFont(self.font())
        big.setPointSizeF(big.pointSizeF() * 1.3)
        self.time_left.setFont(big)
        self.current = QLabel("Not running")
        v.addWidget(self.overall_bar)
        h = QHBoxLayout()
        h.addWidget(self.current, 1)
        h.addWidget(self.time_left, 0, Qt.AlignmentFlag.AlignRight)
        v.addLayout(h)
        left.addWidget(overall)

        run = QHBoxLayout()
        self.start_button = QPushButton("Start calibration  (F5)")
        self.abort_button = QPushButton("Abort  (Esc)")
        for b in (self.start_button, self.abort_button):
            b.setMinimumHeight(40)
            b.setFont(big)
        self.start_button.setStyleSheet(
            "QPushButton:enabled { background: #2e7d32; color: white; }"
        )
        self.abort_button.setStyleSheet(
            "QPushButton:enabled { background: #ef6c00; color: white; }"
        )
        self.start_button.clicked.connect(self.start_requested)
        self.abort_button.clicked.connect(self.abort_requested)
        self.abort_button.setEnabled(False)
        run.addWidget(self.start_button, 1)
        run.addWidget(self.abort_button, 1)
        left.addLayout(run)

        outbox = QGroupBox("Runs folder (each run writes a new timestamped folder in it)")
        oh = QGridLayout(outbox)
        self.out_dir = QLineEdit()
        self.out_dir.setPlaceholderText("default: fluxcal's folder in the user's data directory")
        browse = QPushButton("Browse...")
        browse.clicked.connect(self._browse_out)
        oh.addWidget(self.out_dir, 0, 0)
        oh.addWidget(browse, 0, 1)
        self.last_out = QLabel("")
        self.last_out.setWordWrap(True)
        self.last_out.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        oh.addWidget(self.last_out, 1, 0, 1, 2)
        left.addWidget(outbox)
        left.addStretch(1)

        settings = QGroupBox("Procedure settings")
        form = QFormLayout(settings)
        self.sensor_id = QLineEdit()
        self.sensor_id.setMaxLength(200)
        form.addRow("Sensor id", self.sensor_id)
        self.method = QComboBox()
        for key, title in method_choices():
            self.method.addItem(title, key)
        self.method.setToolTip("How the transfer matrix is found; it ticks the steps it needs.")
        self.method.currentIndexChanged.connect(self._method_changed)
        form.addRow("Method", self.method)
        self.spins: dict[str, QDoubleSpinBox] = {}
        for name, label, suffix, lo, hi, decimals, step in _FIELDS:
            spin = QDoubleSpinBox()
            spin.setRange(lo, hi)
            spin.setDecimals(decimals)
            spin.setSingleStep(step)
            spin.setSuffix(suffix.replace("uT", "\u00b5T"))
            spin.setKeyboardTracking(False)
            form.addRow(label, spin)
            self.spins[name] = spin
        buttons = QHBoxLayout()
        defaults = QPushButton("Defaults")
        defaults.clicked.connect(self.defaults_requested)
        load = QPushButton("Load procedure file...")
        load.clicked.connect(self._browse_procedure)
        buttons.addWidget(defaults)
        buttons.addWidget(load)
        buttons.addStretch(1)
        form.addRow(buttons)
        self.settings_note = QLabel("")
        self.settings_note.setWordWrap(True)
        form.addRow(self.settings_note)
        self.settings_box = settings
        outer.addWidget(settings, 2)
        self.set_form(ProcedureForm())

    # ------------------------------------------------------------------------- form
    def form(self) -> ProcedureForm:
        """Return the settings as typed."""
        f = ProcedureForm(sensor_id=self.sensor_id.text(), method=str(self.method.currentData()))
        for name, spin in self.spins.items():
            setattr(f, name, float(spin.value()))
        f.steps = {s: self.step_checks[s].isChecked() for s in STEPS}
        return f

    def set_form(self, f: ProcedureForm) -> None:
        """Show the settings of ``f``."""
        self.sensor_id.setText(f.sensor_id)
        idx = self.method.findData(f.method)
        self.method.blockSignals(True)  # showing a form must not tick steps by itself
        self.method.setCurrentIndex(max(idx, 0))
        self.method.blockSignals(False)
        for name, spin in self.spins.items():
            spin.setValue(float(getattr(f, name)))
        for s in STEPS:
            self.step_checks[s].setChecked(bool(f.steps.get(s, True)) or s == "connect")

    # ---------------------------------------------------------------------- progress
    def set_running(self, running: bool, can_start: bool) -> None:
        """Enable Start or Abort and freeze the settings while running."""
        self.start_button.setEnabled(can_start and not running)
        self.abort_button.setEnabled(running)
        self.settings_box.setEnabled(not running)
        for s, c in self.step_checks.items():
            c.setEnabled(not running and s != "connect")

    def show_progress(self, p: RunProgress) -> None:
        """Show the state of every step and the overall progress."""
        for s, st in p.steps.items():
            self.step_status[s].setText(_STATUS_TEXT.get(st.status, st.status))
            color = _STATUS_COLOR.get(st.status)
            self.step_status[s].setStyleSheet(
                f"color: {color}; font-weight: bold;" if color else ""
            )
            self.step_bars[s].setValue(round(st.fraction * 1000))
        self.overall_bar.setValue(round(p.overall * 1000))
        self.time_left.setText(p.time_left_text())
        cur = p.current()
        if cur is not None:
            self.current.setText(f"Running: {step_title(cur)}")

    def set_message(self, text: str) -> None:
        """Show ``text`` under the progress bar (the run's state)."""
        self.current.setText(text)

    def _method_changed(self) -> None:
        for step in steps_for_method(str(self.method.currentData())):
            if step in self.step_checks:
                self.step_checks[step].setChecked(True)

    def _browse_out(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Runs folder", self.out_dir.text())
        if path:
            self.out_dir.setText(path)

    def _browse_procedure(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Procedure file", "", "Procedures (*.toml)")
        if path:
            self.load_procedure_requested.emit(path)

    def output_dir(self) -> Path | None:
        """Return the chosen runs folder (None: the default one)."""
        text = self.out_dir.text().strip()
        return Path(text) if text else None
