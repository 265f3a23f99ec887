"""The Bench tab: choose the simulated bench or a bench file, connect, and see what is attached."""

from __future__ import annotations

from PySide6.QtCore import QSettings, Qt, Signal
from PySide6.QtWidgets import (
    QButtonGroup,
    QComboBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QListWidget,
    QPushButton,
    QRadioButton,
    QVBoxLayout,
    QWidget,
)

from app.gui.viewmodels import SPEEDS
from app.gui.workers import BenchInfo, ConnectRequest, HardwareScan


class BenchView(QWidget):
    """Bench selection, connect/disconnect, identity, serial ports and NI devices."""

    connect_requested = Signal(object)  # ConnectRequest
    disconnect_requested = Signal()
    scan_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._connected = False
        outer = QHBoxLayout(self)

        left = QVBoxLayout()
        outer.addLayout(left, 3)
        choose = QGroupBox("Bench")
        grid = QGridLayout(choose)
        self.sim_radio = QRadioButton(
            "Simulated bench (virtual coil, shield, DAQ; the paper's sensor)"
        )
        self.file_radio = QRadioButton("Bench file:")
        group = QButtonGroup(self)
        group.addButton(self.sim_radio)
        group.addButton(self.file_radio)
        self.sim_radio.setChecked(True)
        self.bench_file = QLineEdit()
        self.bench_file.setPlaceholderText("BENCH.toml naming the drivers and their links")
        browse = QPushButton("Browse...")
        browse.clicked.connect(self._browse_bench)
        self.scenario = QLineEdit()
        self.scenario.setPlaceholderText("default: the paper's sensor (resources/scenarios)")
        browse_sc = QPushButton("Browse...")
        browse_sc.clicked.connect(self._browse_scenario)
        self.speed = QComboBox()
        for label, speed in SPEEDS:
            self.speed.addItem(label, speed)
        grid.addWidget(self.sim_radio, 0, 0, 1, 3)
        grid.addWidget(QLabel("    Scenario:"), 1, 0)
        grid.addWidget(self.scenario, 1, 1)
        grid.addWidget(browse_sc, 1, 2)
        grid.addWidget(QLabel("    Speed:"), 2, 0)
        grid.addWidget(self.speed, 2, 1)
        grid.addWidget(self.file_radio, 3, 0)
        grid.addWidget(self.bench_file, 3, 1)
        grid.addWidget(browse, 3, 2)
        grid.setColumnStretch(1, 1)
        left.addWidget(choose)
        self.speed_note = QLabel(
            "The speed sets the simulated bench's clock. 'As fast as possible' runs a "
            "calibration as fast as the CPU allows and paces the live view at real time. "
            "Changing it reconnects the simulated bench."
        )
        self.speed_note.setWordWrap(True)
        self.speed_note.setStyleSheet("color: #555555;")
        left.addWidget(self.speed_note)

        buttons = QHBoxLayout()
        self.connect_button = QPushButton("Connect")
        self.connect_button.setDefault(True)
        self.disconnect_button = QPushButton("Disconnect")
        self.connect_button.clicked.connect(self._on_connect)
        self.disconnect_button.clicked.connect(self.disconnect_requested)
        buttons.addWidget(self.connect_button)
        buttons.addWidget(self.disconnect_button)
        buttons.addStretch(1)
        left.addLayout(buttons)

        ident = QGroupBox("Connected instruments")
        form = QFormLayout(ident)
        self.state_label = QLabel("Not connected")
        self.daq_label = QLabel("-")
        self.coil_label = QLabel("-")
        self.table_label = QLabel("-")
        self.rate_label = QLabel("-")
        for w in (self.daq_label, self.coil_label, self.table_label):
            w.setWordWrap(True)
            w.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        form.addRow("State:", self.state_label)
        form.addRow("DAQ:", self.daq_label)
        form.addRow("Coil supply:", self.coil_label)
        form.addRow("Turntable:", self.table_label)
        form.addRow("Sample rate:", self.rate_label)
        left.addWidget(ident)
        left.addStretch(1)

        right = QVBoxLayout()
        outer.addLayout(right, 2)
        found = QGroupBox("Hardware on this computer")
        v = QVBoxLayout(found)
        v.addWidget(QLabel("Serial ports (coil supplies, turntable):"))
        self.ports = QListWidget()
        self.ports.setMinimumHeight(90)
        self.ports.setMaximumHeight(160)
        v.addWidget(self.ports)
        v.addWidget(QLabel("NI-DAQmx devices:"))
        self.ni_devices = QListWidget()
        self.ni_devices.setMinimumHeight(60)
        self.ni_devices.setMaximumHeight(100)
        v.addWidget(self.ni_devices)
        self.ni_message = QLabel("")
        self.ni_message.setWordWrap(True)
        v.addWidget(self.ni_message)
        self.scan_button = QPushButton("Refresh")
        self.scan_button.clicked.connect(self.scan_requested)
        v.addWidget(self.scan_button, 0, Qt.AlignmentFlag.AlignLeft)
        right.addWidget(found)
        right.addStretch(1)

        self.sim_radio.toggled.connect(self._update_enabled)
        self._update_enabled()

    # ---------------------------------------------------------------------------- state
    def request(self, datasheet_sensitivity_v_per_t: float = 3000.0) -> ConnectRequest:
        """Return the ConnectRequest the controls describe."""
        if self.sim_radio.isChecked():
            return ConnectRequest(
                bench="sim",
                scenario=self.scenario.text().strip() or None,
                speed=self.speed.currentData(),
                datasheet_sensitivity_v_per_t=datasheet_sensitivity_v_per_t,
            )
        return ConnectRequest(
            bench=self.bench_file.text().strip(),
            datasheet_sensitivity_v_per_t=datasheet_sensitivity_v_per_t,
        )

    def set_speed(self, speed: float | None) -> None:
        """Select the speed choice ``speed`` (None: as fast as possible), adding it if new."""
        for i in range(self.speed.count()):
            if self.speed.itemData(i) == speed:
                self.speed.setCurrentIndex(i)
                return
        self.speed.addItem(f"{speed:g}x real time", speed)
        self.speed.setCurrentIndex(self.speed.count() - 1)

    def set_connected(self, info: BenchInfo | None) -> None:
        """Show the connected bench (None: disconnected)."""
        self._connected = info is not None
        if info is None:
            self.state_label.setText("Not connected")
            for w in (self.daq_label, self.coil_label, self.table_label, self.rate_label):
                w.setText("-")
        else:
            speed = ""
            if info.simulated:
                speed = ", as fast as possible" if info.speed is None else f", {info.speed:g}x"
            self.state_label.setText(f"Connected: {info.name}{speed}")
            self.daq_label.setText(info.identity.get("daq", "?"))
            self.coil_label.setText(info.identity.get("coil", "?"))
            self.table_label.setText(info.identity.get("turntable", "?"))
            self.rate_label.setText(f"{info.rate_hz:g} samples/s per channel")
        self._update_enabled()

    def set_busy(self, busy: bool, text: str = "") -> None:
        """Disable the controls while connecting or running."""
        for w in (self.connect_button, self.disconnect_button, self.sim_radio, self.file_radio):
            w.setEnabled(not busy)
        if busy and text:
            self.state_label.setText(text)
        if not busy:
            self._update_enabled()

    def set_scan(self, scan: HardwareScan) -> None:
        """Show the serial ports and NI devices found."""
        self.ports.clear()
        self.ports.addItems(scan.serial_ports or ["(no serial port found)"])
        self.ni_devices.clear()
        self.ni_devices.addItems(scan.ni_devices or ["(none)"])
        self.ni_message.setText(scan.ni_message)

    def _update_enabled(self) -> None:
        sim = self.sim_radio.isChecked()
        self.scenario.setEnabled(sim)
        self.speed.setEnabled(sim)
        self.bench_file.setEnabled(not sim)
        self.connect_button.setEnabled(True)
        self.disconnect_button.setEnabled(self._connected)
        self.connect_button.setText("Reconnect" if self._connected else "Connect")

    def _on_connect(self) -> None:
        self.connect_requested.emit(self.request())

    def _browse_bench(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Bench file", "", "Bench files (*.toml)")
        if path:
            self.bench_file.setText(path)
            self.file_radio.setChecked(True)

    def _browse_scenario(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Scenario", "", "Scenarios (*.toml)")
        if path:
            self.scenario.setText(path)

    # ------------------------------------------------------------------------- settings
    def save_settings(self, s: QSettings) -> None:
        """Store the choices in ``s``."""
        s.setValue("bench/kind", "sim" if self.sim_radio.isChecked() else "file")
        s.setValue("bench/file", self.bench_file.text())
        s.setValue("bench/scenario", self.scenario.text())
        s.setValue("bench/speed_index", self.speed.currentIndex())

    def load_settings(self, s: QSettings) -> None:
        """Restore the choices from ``s``."""
        self.bench_file.setText(str(s.value("bench/file", "") or ""))
        self.scenario.setText(str(s.value("bench/scenario", "") or ""))
        if s.value("bench/kind", "sim") == "file" and self.bench_file.text():
            self.file_radio.setChecked(True)
        try:
            idx = int(s.value("bench/speed_index", 0))  # type: ignore[call-overload]
        except (TypeError, ValueError):
            idx = 0
        if 0 <= idx < self.speed.count():
            self.speed.setCurrentIndex(idx)
