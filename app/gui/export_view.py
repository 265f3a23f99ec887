"""The Export tab: firmware exports with a preview, sessions, and calibrations to monitor with."""

from __future__ import annotations

from typing import Any

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QFontDatabase
from PySide6.QtWidgets import (
    QButtonGroup,
    QComboBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QRadioButton,
    QVBoxLayout,
    QWidget,
)

from app.exporting import export_text

FORMATS = (("c", "C header (.h)", "h"), ("json", "JSON", "json"), ("csv", "CSV", "csv"))
FIXED_POINT = (("float only", None), ("+ Q15 fixed point", "q15"), ("+ Q31 fixed point", "q31"))

MODEL_TEXT = (
    "<b>B = A (V \u2212 o)</b><br>"
    "V: the three raw outputs (V<sub>1</sub>, V<sub>2</sub>, V<sub>3</sub>), volts<br>"
    "o: offsets, volts<br>"
    "A: 3\u00d73 transfer matrix, tesla per volt; row j gives lab component j (x, y, z), "
    "column i weighs output i<br>"
    "B: the field in the sensor's calibrated orthogonal axes, tesla"
)


class ExportView(QWidget):
    """Choose a format, preview it, save it; open and save sessions and calibrations."""

    save_export_requested = Signal(str, str)  # path, text
    open_session_requested = Signal(str)
    save_session_requested = Signal(str)
    open_calibration_requested = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.calibration: dict[str, Any] | None = None
        self.calibration_text = ""
        self.session_path: str | None = None
        outer = QHBoxLayout(self)
        left = QVBoxLayout()
        outer.addLayout(left, 0)

        fmt = QGroupBox("Firmware export")
        form = QFormLayout(fmt)
        self.format_buttons: dict[str, QRadioButton] = {}
        group = QButtonGroup(self)
        row = QVBoxLayout()
        for key, label, _ in FORMATS:
            b = QRadioButton(label)
            group.addButton(b)
            row.addWidget(b)
            self.format_buttons[key] = b
        self.format_buttons["c"].setChecked(True)
        form.addRow("Format:", row)
        self.fixed_point = QComboBox()
        for label, value in FIXED_POINT:
            self.fixed_point.addItem(label, value)
        self.fixed_point.currentIndexChanged.connect(self.refresh)
        form.addRow("Numbers:", self.fixed_point)
        self.save_button = QPushButton("Save export...")
        self.save_button.clicked.connect(self._save_export)
        form.addRow(self.save_button)
        self.model_label = model = QLabel(MODEL_TEXT)
        model.setWordWrap(True)
        model.setTextFormat(Qt.TextFormat.RichText)
        model.setMaximumWidth(400)
        form.addRow(model)
        left.addWidget(fmt)

        files = QGroupBox("Sessions and calibrations")
        fv = QVBoxLayout(files)
        self.open_session_button = QPushButton("Open session...")
        self.save_session_button = QPushButton("Save session as...")
        self.open_calibration_button = QPushButton("Open calibration.json to monitor with...")
        for b in (self.open_session_button, self.save_session_button, self.open_calibration_button):
            fv.addWidget(b)
        self.open_session_button.clicked.connect(self._open_session)
        self.save_session_button.clicked.connect(self._save_session)
        self.open_calibration_button.clicked.connect(self._open_calibration)
        self.source_label = QLabel("No calibration yet.")
        self.source_label.setWordWrap(True)
        self.source_label.setMaximumWidth(400)
        self.source_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        fv.addWidget(self.source_label)
        left.addWidget(files)
        left.addStretch(1)

        right = QVBoxLayout()
        outer.addLayout(right, 1)
        self.preview_title = QLabel("Preview")
        right.addWidget(self.preview_title)
        self.preview = QPlainTextEdit()
        self.preview.setReadOnly(True)
        self.preview.setLineWrapMode(QPlainTextEdit.LineWrapMode.NoWrap)
        self.preview.setFont(QFontDatabase.systemFont(QFontDatabase.SystemFont.FixedFont))
        right.addWidget(self.preview)
        for b in self.format_buttons.values():
            b.toggled.connect(self.refresh)
        self.refresh()

    # ------------------------------------------------------------------------- state
    def current_format(self) -> str:
        """Return the chosen format key: c, json or csv."""
        return next(k for k, b in self.format_buttons.items() if b.isChecked())

    def current_fixed_point(self) -> str | None:
        """Return the fixed-point variant (C header only), or None."""
        return self.fixed_point.currentData() if self.current_format() == "c" else None

    def set_calibration(self, calibration: dict[str, Any] | None, text: str, source: str) -> None:
        """Export ``calibration`` (``text``: its exact calibration.json, for the hash)."""
        self.calibration = calibration
        self.calibration_text = text
        self.source_label.setText(source if calibration is not None else "No calibration yet.")
        self.refresh()

    def set_session(self, path: str | None) -> None:
        """Remember the session file that 'Save session as' copies."""
        self.session_path = path
        self.save_session_button.setEnabled(path is not None)

    def set_busy(self, busy: bool) -> None:
        """Disable opening sessions while a run writes one."""
        self.open_session_button.setEnabled(not busy)
        self.save_session_button.setEnabled(not busy and self.session_path is not None)

    def export(self) -> str:
        """Return the export text for the chosen format ('' without a calibration)."""
        if self.calibration is None:
            return ""
        return export_text(
            self.calibration,
            self.current_format(),
            self.current_fixed_point(),
            self.calibration_text,
        )

    def refresh(self) -> None:
        """Recompute the preview."""
        self.fixed_point.setEnabled(self.current_format() == "c")
        has = self.calibration is not None
        self.save_button.setEnabled(has)
        if not has:
            self.preview.setPlainText(
                "Nothing to export yet: run the calibration, open a session, or open a "
                "calibration.json."
            )
            self.preview_title.setText("Preview")
            return
        text = self.export()
        self.preview.setPlainText(text)
        label = next(lab for k, lab, _ in FORMATS if k == self.current_format())
        self.preview_title.setText(f"Preview: {label}, {len(text.splitlines())} lines")

    def suggested_name(self) -> str:
        """Return a file name for the chosen format."""
        fmt = self.current_format()
        ext = next(e for k, _, e in FORMATS if k == fmt)
        fp = self.current_fixed_point()
        if fmt == "c":
            return f"fluxcal_calibration{'_' + fp if fp else ''}.h"
        return f"calibration_firmware.{ext}"

    # ------------------------------------------------------------------------ dialogs
    def _save_export(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save export", self.suggested_name())
        if path:
            self.save_export_requested.emit(path, self.export())

    def _open_session(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open session", "", "Sessions (*.h5)")
        if path:
            self.open_session_requested.emit(path)

    def _save_session(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self, "Save session as", "session.h5", "Sessions (*.h5)"
        )
        if path:
            self.save_session_requested.emit(path)

    def _open_calibration(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open calibration", "", "Calibrations (*.json)")
        if path:
            self.open_calibration_requested.emit(path)
