"""The Compass tab: the calibrated sensor as a live compass, readable from across the bench.

Heading (compass heading of the sensor's x axis, clockwise from north), |B| and inclination come
from ``app.live`` on the newest quarter second of samples. On a simulated (or motorised) stage a
control turns the stage in the Earth's field, so a person can watch the compass follow it:
turning the stage by +theta (right-hand about +z, counter-clockwise from above) lowers the
heading by theta.
"""

from __future__ import annotations

import math

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QFont
from PySide6.QtWidgets import (
    QDoubleSpinBox,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSlider,
    QVBoxLayout,
    QWidget,
)

from app.gui.compass import CompassDial
from app.gui.streams import LiveStreams
from app.gui.viewmodels import compass_point
from app.plots import display_unit, pretty_unit

REFRESH_HZ = 15.0
TURN_DEG_PER_S = 10.0


class CompassView(QWidget):
    """Dial, big numbers, and the stage control of the simulated bench."""

    stage_requested = Signal(float)  # angle_deg

    def __init__(self, streams: LiveStreams, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.streams = streams
        self.stage_angle_deg = 0.0
        self.stage_site = ""
        outer = QHBoxLayout(self)
        self.dial = CompassDial()
        outer.addWidget(self.dial, 3)

        right = QVBoxLayout()
        outer.addLayout(right, 2)
        huge = QFont(self.font())
        huge.setPixelSize(72)
        huge.setBold(True)
        large = QFont(self.font())
        large.setPixelSize(34)
        caption = QFont(self.font())
        caption.setPixelSize(15)

        def title(text: str) -> QLabel:
            lab = QLabel(text)
            lab.setFont(caption)
            lab.setStyleSheet("color: #555555;")
            return lab

        right.addWidget(title("Heading of the sensor's x axis (clockwise from north)"))
        self.heading_label = QLabel("--")
        self.heading_label.setFont(huge)
        right.addWidget(self.heading_label)
        right.addWidget(title("Field magnitude |B|"))
        self.magnitude_label = QLabel("--")
        self.magnitude_label.setFont(large)
        right.addWidget(self.magnitude_label)
        right.addWidget(title("Inclination (dip below horizontal, + down)"))
        self.inclination_label = QLabel("--")
        self.inclination_label.setFont(large)
        right.addWidget(self.inclination_label)
        self.components_label = QLabel("")
        self.components_label.setFont(caption)
        right.addWidget(self.components_label)
        self.note = QLabel("")
        self.note.setWordWrap(True)
        self.note.setFont(caption)
        right.addWidget(self.note)

        stage = QGroupBox("Simulated rotation stage (in the Earth's field)")
        grid = QGridLayout(stage)
        self.stage_slider = QSlider(Qt.Orientation.Horizontal)
        self.stage_slider.setRange(0, 359)
        self.stage_slider.setPageStep(10)
        self.stage_spin = QDoubleSpinBox()
        self.stage_spin.setRange(0.0, 359.9)
        self.stage_spin.setDecimals(1)
        self.stage_spin.setSuffix(" deg")
        self.stage_spin.setWrapping(True)
        self.stage_spin.setKeyboardTracking(False)
        minus = QPushButton("-10 deg")
        plus = QPushButton("+10 deg")
        self.turn_button = QPushButton("Turn continuously")
        self.turn_button.setCheckable(True)
        grid.addWidget(QLabel("Stage angle (right-hand about +z):"), 0, 0, 1, 3)
        grid.addWidget(self.stage_slider, 1, 0, 1, 2)
        grid.addWidget(self.stage_spin, 1, 2)
        grid.addWidget(minus, 2, 0)
        grid.addWidget(plus, 2, 1)
        grid.addWidget(self.turn_button, 2, 2)
        self.stage_state = QLabel("")
        self.stage_state.setWordWrap(True)
        grid.addWidget(self.stage_state, 3, 0, 1, 3)
        self.stage_box = stage
        right.addWidget(stage)
        right.addStretch(1)

        self.stage_slider.valueChanged.connect(lambda v: self.request_stage(float(v)))
        self.stage_spin.valueChanged.connect(self.request_stage)
        minus.clicked.connect(lambda: self.request_stage(self.stage_angle_deg - 10.0))
        plus.clicked.connect(lambda: self.request_stage(self.stage_angle_deg + 10.0))
        self._turn_timer = QTimer(self)
        self._turn_timer.setInterval(100)
        self._turn_timer.timeout.connect(
            lambda: self.request_stage(self.stage_angle_deg + TURN_DEG_PER_S * 0.1)
        )
        self.turn_button.toggled.connect(self._turn_toggled)
        self.set_stage_enabled(False, "Connect the simulated bench to turn its stage.")

        self.timer = QTimer(self)
        self.timer.setInterval(round(1000 / REFRESH_HZ))
        self.timer.timeout.connect(self.refresh)
        self.timer.start()

    # ------------------------------------------------------------------------- stage
    def request_stage(self, angle_deg: float) -> None:
        """Ask for the stage at ``angle_deg`` (wrapped to [0, 360))."""
        angle = float(angle_deg) % 360.0
        if abs(angle - self.stage_angle_deg) < 1e-9 and self.stage_site == "earth":
            return
        self.stage_angle_deg = angle
        self._show_angle(angle)
        self.stage_requested.emit(angle)

    def set_stage(self, angle_deg: float, site: str) -> None:
        """Show the stage's reported orientation."""
        self.stage_angle_deg = float(angle_deg) % 360.0
        self.stage_site = site
        self._show_angle(self.stage_angle_deg)
        where = "in the Earth's field" if site == "earth" else "inside the coil (shielded)"
        self.stage_state.setText(f"Stage at {self.stage_angle_deg:.1f} deg, sensor {where}.")

    def _show_angle(self, angle: float) -> None:
        for w, value in ((self.stage_slider, round(angle) % 360), (self.stage_spin, angle)):
            w.blockSignals(True)
            w.setValue(value)  # type: ignore[attr-defined]
            w.blockSignals(False)

    def set_stage_enabled(self, enabled: bool, why: str = "") -> None:
        """Enable the stage control (simulated or motorised stage, not during a run)."""
        self.stage_box.setEnabled(enabled)
        if not enabled:
            self.turn_button.setChecked(False)
            if why:
                self.stage_state.setText(why)

    def _turn_toggled(self, on: bool) -> None:
        if on:
            self._turn_timer.start()
        else:
            self._turn_timer.stop()

    # ----------------------------------------------------------------------- readout
    def refresh(self) -> None:
        """Show the newest reading."""
        if not self.isVisible():
            return
        reading = self.streams.latest()
        live = self.streams.live
        if reading is None or not live.calibrated or reading.field_t is None:
            self.dial.set_heading(math.nan)
            self.heading_label.setText("--")
            self.magnitude_label.setText("--")
            self.inclination_label.setText("--")
            self.components_label.setText("")
            self.note.setText(
                "No data yet: connect a bench."
                if reading is None
                else "No calibration loaded: the compass needs one. Run the calibration, or open a "
                "calibration.json in the Export tab."
            )
            return
        h = reading.heading_deg
        self.dial.set_heading(h, f"|B| {self._field_text(reading.magnitude_t)}")
        self.heading_label.setText("--" if math.isnan(h) else f"{h:5.1f}\u00b0 {compass_point(h)}")
        self.magnitude_label.setText(self._field_text(reading.magnitude_t))
        inc = reading.inclination_deg
        self.inclination_label.setText("--" if math.isnan(inc) else f"{inc:+.1f}\u00b0")
        scale, unit = display_unit(reading.field_t)
        self.components_label.setText(
            "   ".join(
                f"B{c} {v * scale:+.3f}" for c, v in zip("xyz", reading.field_t, strict=True)
            )
            + f" {pretty_unit(unit)}"
        )
        if math.isnan(h):
            self.note.setText(
                "The field has no horizontal part here (the sensor is in the shielded coil?): "
                "turn the stage to move it into the Earth's field."
            )
        else:
            self.note.setText(f"Calibration of sensor '{live.sensor_id}'.")

    @staticmethod
    def _field_text(value_t: float) -> str:
        if not math.isfinite(value_t):
            return "--"
        scale, unit = display_unit(value_t)
        return f"{value_t * scale:.2f} {pretty_unit(unit)}"
