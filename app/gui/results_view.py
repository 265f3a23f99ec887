"""The Results tab: the paper's Table 1, the angles with 1-sigma, the gates, and the plots.

Every number shown comes from the calibration.json dict through ``ResultsModel``; the plots are
drawn by ``app.plots`` (the same builders as the report) from the run's ``Figures``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import pyqtgraph as pg
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QColor, QFont
from PySide6.QtWidgets import (
    QAbstractItemView,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QScrollArea,
    QSizePolicy,
    QSplitter,
    QStackedWidget,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app import plots
from app.gui.viewmodels import ResultsModel
from app.procedure.figures import Figures, SweepCurve

PLOT_JOB_GAP_MS = 20
PLOT_TABS = ("Sweep and reference", "Noise", "Azimuth (Fig. 3)", "Heading error")


class ResultsView(QWidget):
    """Tables on the left, plot tabs on the right."""

    plots_done = Signal()  # every plot of the latest results is drawn

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.calibration: dict[str, Any] | None = None
        self.figures: Figures | None = None
        self.building = False
        self._generation = 0
        self._jobs: list[tuple[str, int, int, Callable[..., None], Any]] = []
        self._columns: dict[str, int] = {}
        self._empty_tabs: set[str] = set()
        outer = QVBoxLayout(self)
        outer.setContentsMargins(4, 4, 4, 4)
        self.stack = QStackedWidget()
        outer.addWidget(self.stack)
        self.empty = QLabel(
            "No results yet.\n\nRun the calibration (Calibrate tab, F5) or open a session "
            "(Export tab)."
        )
        self.empty.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.stack.addWidget(self.empty)

        splitter = QSplitter(Qt.Orientation.Horizontal)
        self.stack.addWidget(splitter)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setMinimumWidth(480)
        body = QWidget()
        left = QVBoxLayout(body)
        scroll.setWidget(body)
        splitter.addWidget(scroll)

        self.verdict = QLabel("")
        bold = QFont(self.font())
        bold.setBold(True)
        bold.setPointSizeF(bold.pointSizeF() * 1.2)
        self.verdict.setFont(bold)
        self.verdict.setWordWrap(True)
        left.addWidget(self.verdict)
        self.source = QLabel("")
        self.source.setWordWrap(True)
        self.source.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        left.addWidget(self.source)

        self.table = _table(["quantity", "before", "after"], stretch=0)
        left.addWidget(_boxed("Before and after calibration (paper Table 1)", self.table))
        self.directions = _table(["\u03b1 (to x)", "\u03b2 (to y)", "\u03b3 (to z)"])
        self.directions.setVerticalHeaderLabels(["axis 1", "axis 2", "axis 3"])
        left.addWidget(
            _boxed(
                "Direction angles of the sensing axes, deg (\u00b1 1\u03c3)",
                self.directions,
                vertical_header=True,
            )
        )
        self.angles = _table(["angle", "this calibration (\u00b1 1\u03c3)", "paper 3-field"])
        left.addWidget(_boxed("Angles between the axes", self.angles))
        self.nonorth = QLabel("")
        self.nonorth.setWordWrap(True)
        left.addWidget(_boxed("Maximum non-orthogonality", self.nonorth))
        self.sensitivity = _table(["output", "sensitivity (\u00b1 1\u03c3)"])
        left.addWidget(_boxed("Effective sensitivities", self.sensitivity))
        self.gates = _table(["gate", "result", "reason (value against its limit)"], stretch=2)
        left.addWidget(_boxed("Quality gates", self.gates))
        left.addStretch(1)

        self.plot_tabs = QTabWidget()
        self.plot_widgets: dict[str, pg.GraphicsLayoutWidget] = {}
        for name in PLOT_TABS:
            w = pg.GraphicsLayoutWidget()
            w.setBackground(plots.palette("dark").background)
            self.plot_widgets[name] = w
            self.plot_tabs.addTab(w, name)
        splitter.addWidget(self.plot_tabs)
        splitter.setStretchFactor(0, 0)
        splitter.setStretchFactor(1, 1)
        splitter.setSizes([580, 680])
        self.show_results(None, None)

    # ------------------------------------------------------------------------- content
    def show_results(
        self, calibration: dict[str, Any] | None, figures: Figures | None, source: str = ""
    ) -> None:
        """Show a calibration (None: the empty page) and its figures (None: no plots)."""
        self.calibration = calibration
        self.figures = figures
        if calibration is None:
            self.stack.setCurrentIndex(0)
            return
        self.stack.setCurrentIndex(1)
        m = ResultsModel(calibration)
        verdict = m.verdict()
        ok = all(g.passed for g in m.gates())
        self.verdict.setText(verdict[0].upper() + verdict[1:])
        self.verdict.setStyleSheet(f"color: {'#2e7d32' if ok else '#c62828'};")
        created = calibration.get("created", "")
        method = calibration.get("method", "")
        self.source.setText(
            f"Sensor '{calibration.get('sensor_id', '')}', {created}"
            + (f", method {method}" if method else "")
            + f". {source}".rstrip()
        )
        _fill(self.table, [list(r) for r in m.table_rows()])
        _fill(self.directions, m.direction_rows())
        paper = dict(m.paper_angle_rows())
        _fill(
            self.angles,
            [[_theta(name), value, paper.get(name, "n/a")] for name, value in m.angle_rows()],
        )
        before, after = m.nonorthogonality()
        self.nonorth.setText(f"before calibration: {before}\nafter calibration: {after}")
        _fill(self.sensitivity, [list(r) for r in m.sensitivity_rows()])
        gate_rows = m.gates()
        # the reason states value and limit with their units; the bare SI numbers would not
        _fill(self.gates, [[g.name, "pass" if g.passed else "FAIL", g.reason] for g in gate_rows])
        for r, g in enumerate(gate_rows):
            self.gates.item(r, 2).setToolTip(f"{g.reason}\n(value {g.value}, limit {g.limit}, SI)")
            item = self.gates.item(r, 1)
            item.setForeground(QColor("#2e7d32" if g.passed else "#c62828"))
            f = item.font()
            f.setBold(True)
            item.setFont(f)
        self.building = True
        self._draw_plots(calibration, figures)

    def _draw_plots(self, calibration: dict[str, Any], figures: Figures | None) -> None:
        """Queue one job per plot; they run one per event-loop turn (current tab first), so
        building the plots (half a second in all) never freezes the window."""
        self._generation += 1
        for w in self.plot_widgets.values():
            w.clear()
        self._jobs = []
        if figures is None:
            for name, w in self.plot_widgets.items():
                w.addLabel(f"{name}: no plot data (only calibration.json was loaded)")
            self._finish_plots()
            return
        at_1hz = calibration.get("noise", {}).get("density_t_per_rthz_at_1hz")

        def noise(plot: pg.PlotItem, data: Any, theme: plots.Theme) -> None:
            plots.plot_noise(plot, data, theme, at_1hz)

        sweep_tab, noise_tab, az_tab, heading_tab = PLOT_TABS
        jobs: list[tuple[str, int, int, Callable[..., None], Any]] = []
        for k, curve in enumerate(figures.sweep[:3]):
            jobs.append((sweep_tab, k // 2, k % 2, plots.plot_sweep, _thinned(curve)))
        if figures.reference is not None:
            jobs.append((sweep_tab, 1, 1, plots.plot_reference_residuals, figures.reference))
        if figures.noise is not None:
            jobs.append((noise_tab, 0, 0, noise, figures.noise))
        if figures.azimuth is not None:
            for k, build in enumerate(
                (
                    plots.plot_azimuth_outputs,
                    plots.plot_azimuth_outputs_polar,
                    plots.plot_azimuth_field,
                    plots.plot_azimuth_field_polar,
                )
            ):  # the paper's Fig. 3 a-d, as plots.build_azimuth_layout arranges them
                jobs.append((az_tab, k // 2, k % 2, build, figures.azimuth))
            jobs.append((heading_tab, 0, 0, plots.plot_heading_error, figures.azimuth))
        current = PLOT_TABS[self.plot_tabs.currentIndex()]
        jobs.sort(key=lambda j: j[0] != current)  # stable: the visible tab first
        self._jobs = jobs
        self._columns = {t: 1 + max(j[2] for j in jobs if j[0] == t) for t, *_ in jobs}
        self._empty_tabs = {t for t in PLOT_TABS if not any(j[0] == t for j in jobs)}
        gen = self._generation
        QTimer.singleShot(PLOT_JOB_GAP_MS, lambda: self._run_plot_job(gen))

    def _run_plot_job(self, generation: int) -> None:
        if generation != self._generation:
            return  # newer results replaced these
        if not self._jobs:
            for name in self._empty_tabs:
                self.plot_widgets[name].ci.addLabel(
                    f"{name}: this step did not run", color="#bbbbbb"
                )
            self._finish_plots()
            return
        tab, row, col, build, data = self._jobs.pop(0)
        view = self.plot_widgets[tab]
        plot = view.ci.addPlot(row=row, col=col)
        build(plot, data, "dark")
        columns = self._columns.get(tab, 1)
        _compact_titles(view.ci, max(view.width(), self.plot_tabs.width() - 12) / columns)
        view.setRange(view.range, padding=0, disableAutoPixel=False)  # re-fit the grid
        # a pause between plots lets paints and other timers through (0 ms would not)
        QTimer.singleShot(PLOT_JOB_GAP_MS, lambda: self._run_plot_job(generation))

    def _finish_plots(self) -> None:
        self.building = False
        self.plots_done.emit()

    def wait_for_plots(self, timeout_s: float = 10.0) -> None:
        """Process events until every plot is built (screenshots and tests)."""
        from PySide6.QtCore import QDeadlineTimer
        from PySide6.QtWidgets import QApplication

        deadline = QDeadlineTimer(round(timeout_s * 1000))
        while self.building and not deadline.hasExpired():
            QApplication.processEvents()


SWEEP_POINTS = 500
"""Sweep samples drawn per axis on screen: the dots form the same line as the report's 2000,
and a scatter of 2000 points costs a tenth of a second to build."""


def _thinned(curve: SweepCurve, max_points: int = SWEEP_POINTS) -> SweepCurve:
    """Return ``curve`` with every k-th sample, at most ``max_points`` (fits unchanged)."""
    k = -(-curve.field_t.size // max_points)
    if k <= 1:
        return curve
    return replace(curve, field_t=curve.field_t[::k], output_v=curve.output_v[:, ::k])


TITLE_SIZES = ("9pt", "8pt")


def _compact_titles(layout: pg.GraphicsLayout, width_px: float) -> None:
    """Fit plot titles into plots ``width_px`` wide: 9 pt, then 8 pt, then two lines of 8 pt.

    A title sets its plot's minimum width, and the report's titles at the report's size would
    push two plots side by side beyond the tab at 1280 px. PlotItem gives a title 30 px of
    height: two lines of 8 pt fit, two of 11 pt would not.
    """
    for item in list(layout.items):
        if not (isinstance(item, pg.PlotItem) and item.titleLabel.text):
            continue
        label = item.titleLabel
        room = max(120.0, width_px - item.getAxis("left").width() - 16)
        for size in TITLE_SIZES:
            label.setText(label.text, size=size)
            if label.item.boundingRect().width() <= room:
                break
        else:
            label.item.setTextWidth(room)
            label.updateMin()
        item.layout.activate()  # now, not at the next event: the grid is re-fitted next
    layout.layout.activate()


def _theta(name: str) -> str:
    return "\u03b8" + name.removeprefix("theta")


class _FitTable(QTableWidget):
    """A table as tall as its rows (inside the scroll area), re-fitted when its width changes."""

    def __init__(self, headers: list[str], stretch: int) -> None:
        super().__init__(0, len(headers))
        self.setHorizontalHeaderLabels(headers)
        self.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.setSelectionMode(QAbstractItemView.SelectionMode.ContiguousSelection)
        self.setWordWrap(True)
        self.verticalHeader().setVisible(False)
        self.setVerticalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Fixed)
        header = self.horizontalHeader()
        for c in range(len(headers)):
            mode = (
                QHeaderView.ResizeMode.Stretch
                if c == stretch
                else QHeaderView.ResizeMode.ResizeToContents
            )
            header.setSectionResizeMode(c, mode)
        # the wrapped rows' heights follow the column widths, which settle after a resize
        self._fit_pending = False
        header.sectionResized.connect(self._schedule_fit)

    def _schedule_fit(self, *_: object) -> None:
        if not self._fit_pending:
            self._fit_pending = True
            QTimer.singleShot(0, self.fit)

    def fit(self) -> None:
        """Make the table exactly as tall as its header and rows."""
        self._fit_pending = False
        self.resizeRowsToContents()
        height = self.horizontalHeader().height() + 2 * self.frameWidth()
        height += sum(self.rowHeight(r) for r in range(self.rowCount()))
        if self.height() != height:
            self.setFixedHeight(height)

    def resizeEvent(self, event: Any) -> None:
        super().resizeEvent(event)
        self.fit()


def _table(headers: list[str], stretch: int = -1) -> _FitTable:
    return _FitTable(headers, len(headers) - 1 if stretch < 0 else stretch)


def _boxed(title: str, w: QWidget, vertical_header: bool = False) -> QGroupBox:
    box = QGroupBox(title)
    lay = QHBoxLayout(box)
    lay.setContentsMargins(6, 6, 6, 6)
    lay.addWidget(w)
    if vertical_header and isinstance(w, QTableWidget):
        w.verticalHeader().setVisible(True)
    return box


def _fill(t: _FitTable, rows: list[list[str]]) -> None:
    t.setRowCount(len(rows))
    for r, row in enumerate(rows):
        for c, text in enumerate(row):
            item = QTableWidgetItem(text)
            item.setToolTip(text)
            t.setItem(r, c, item)
    t.fit()
