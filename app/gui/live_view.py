"""The Live tab: strip charts of the raw outputs and the calibrated field, with statistics.

A QTimer looks at ``REDRAW_HZ`` for new samples in the ring buffers of ``LiveStreams`` and
redraws when there are: the visible window is decimated to a min and a max per bin (bins cached
as they complete, ``app.gui.decimation``), scaled to its display unit in preallocated arrays
and handed to ``setData``. Samples are appended as they arrive, whether or not the charts are
paused or drawn, so drawing never loses one; decimation is for display only.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QAbstractItemView,
    QComboBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.gui.decimation import BinnedDecimator
from app.gui.streams import LiveStreams
from app.gui.viewmodels import ChannelStats, window_stats
from app.plots import display_unit, display_unit_v, palette, pretty_unit

REDRAW_HZ = 60.0
"""How often the timer looks for new samples; a frame is drawn only when some arrived (the
monitor delivers 40 blocks a second). At 30 Hz a block waited up to 33 ms for its frame,
and with the frame's own ~15 ms the newest samples reached the pixels up to 50 ms late."""
SIDE_PANEL_PX = 340
DISPLAY_POINTS = 1200
"""Points per curve handed to pyqtgraph: a min and a max for each of 600 columns, more than
a chart is pixels wide, so the decimation is invisible."""
STATS_EVERY_S = 0.4
SPANS_S = (2.0, 5.0, 10.0, 30.0, 60.0)
RAW_NAMES = ("V1", "V2", "V3")
FIELD_NAMES = ("Bx", "By", "Bz", "|B|")


class LiveView(QWidget):
    """Seven strip charts (V1-V3; Bx, By, Bz, |B|), pause, window length and statistics."""

    paused_changed = Signal(bool)

    def __init__(self, streams: LiveStreams, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.streams = streams
        self.paused = False
        self.span_s = 10.0
        self.frames = 0
        self._units = {"raw": ("V", 1.0), "field": ("uT", 1e6)}
        self._stats_age = math.inf
        self._stats_clock = time.monotonic()
        self._last_total = -1
        self._alloc(streams.raw.capacity)

        pal = palette("dark")
        outer = QHBoxLayout(self)
        outer.setContentsMargins(4, 4, 4, 4)
        self.raw_graphics = pg.GraphicsLayoutWidget()
        self.field_graphics = pg.GraphicsLayoutWidget()
        for g in (self.raw_graphics, self.field_graphics):
            g.setBackground(pal.background)
            g.ci.setSpacing(2)
            outer.addWidget(g, 1)
        self.raw_plots: list[pg.PlotItem] = []
        self.field_plots: list[pg.PlotItem] = []
        self.raw_curves: list[pg.PlotDataItem] = []
        self.field_curves: list[pg.PlotDataItem] = []
        colors = [*pal.axes, pal.magnitude]
        for i, name in enumerate(RAW_NAMES):
            plot = self.raw_graphics.addPlot(row=i, col=0)
            self._style(plot, f"{name} (V)", i == 2)
            curve = plot.plot(pen=pg.mkPen(colors[i], width=1))
            self.raw_plots.append(plot)
            self.raw_curves.append(curve)
        for i, name in enumerate(FIELD_NAMES):
            plot = self.field_graphics.addPlot(row=i, col=0)
            self._style(plot, f"{name} (\u00b5T)", i == 3)
            curve = plot.plot(pen=pg.mkPen(colors[i], width=1))
            self.field_plots.append(plot)
            self.field_curves.append(curve)
        for plots in (self.raw_plots, self.field_plots):
            for p in plots[1:]:
                p.setXLink(plots[0])
        self.raw_plots[0].setTitle("Raw outputs", color=pal.foreground, size="10pt")
        self.field_plots[0].setTitle(
            "Calibrated field B = A (V \u2212 o)", color=pal.foreground, size="10pt"
        )

        panel = QWidget()
        panel.setFixedWidth(SIDE_PANEL_PX)  # changing texts must not re-layout the charts
        side = QVBoxLayout(panel)
        side.setContentsMargins(0, 0, 0, 0)
        outer.addWidget(panel, 0)
        controls = QGroupBox("View")
        form = QFormLayout(controls)
        self.pause_button = QPushButton("Pause  (Space)")
        self.pause_button.setCheckable(True)
        self.pause_button.toggled.connect(self.set_paused)
        self.span = QComboBox()
        for s in SPANS_S:
            self.span.addItem(f"last {s:g} s", s)
        self.span.setCurrentIndex(SPANS_S.index(self.span_s))
        self.span.currentIndexChanged.connect(self._span_changed)
        form.addRow(self.pause_button)
        form.addRow("Window:", self.span)
        self.cal_label = QLabel("")
        self.cal_label.setWordWrap(True)
        form.addRow(self.cal_label)
        self.count_label = QLabel("")
        form.addRow(self.count_label)
        side.addWidget(controls)

        stats = QGroupBox("Visible window")
        sv = QVBoxLayout(stats)
        self.stats_table = QTableWidget(len(RAW_NAMES) + len(FIELD_NAMES), 4)
        self.stats_table.setHorizontalHeaderLabels(["mean", "std", "peak-peak", "unit"])
        self.stats_table.setVerticalHeaderLabels([*RAW_NAMES, *FIELD_NAMES])
        self.stats_table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        header = self.stats_table.horizontalHeader()
        header.setSectionResizeMode(QHeaderView.ResizeMode.Fixed)
        header.setDefaultSectionSize(68)
        header.resizeSection(3, 48)
        self.stats_table.verticalHeader().setDefaultSectionSize(22)
        sv.addWidget(self.stats_table)
        side.addWidget(stats, 1)

        self.timer = QTimer(self)
        self.timer.setTimerType(Qt.TimerType.PreciseTimer)
        self.timer.setInterval(round(1000 / REDRAW_HZ))
        self.timer.timeout.connect(self.redraw)
        self.timer.start()
        self.update_calibration_label()

    # ------------------------------------------------------------------------- set-up
    def _alloc(self, capacity: int) -> None:
        self._x = np.zeros(DISPLAY_POINTS)
        self._x_field = np.zeros(DISPLAY_POINTS)
        self._raw = np.zeros((3, DISPLAY_POINTS))
        self._field = np.zeros((4, DISPLAY_POINTS))
        self._raw_bins = BinnedDecimator(DISPLAY_POINTS // 2)
        self._field_bins = BinnedDecimator(DISPLAY_POINTS // 2)

    def _style(self, plot: pg.PlotItem, name: str, bottom: bool) -> None:
        pal = palette("dark")
        plot.showGrid(x=True, y=True, alpha=0.25)
        plot.setDownsampling(auto=False)  # redraw already decimated, once for all curves
        plot.setMenuEnabled(False)
        plot.getViewBox().setMouseEnabled(x=False, y=True)
        plot.enableAutoRange(axis="y", enable=True)
        plot.setXRange(-self.span_s, 0, padding=0)
        for ax in ("left", "bottom"):
            plot.getAxis(ax).setTextPen(pg.mkPen(pal.foreground))
            plot.getAxis(ax).setPen(pg.mkPen(pal.foreground))
        plot.getAxis("left").setWidth(62)
        if bottom:
            plot.setLabel("bottom", "time (s; 0 = newest sample)", color=pal.foreground)
        else:
            plot.getAxis("bottom").setStyle(showValues=False)
        plot.setLabel("left", name, color=pal.foreground)

    def resize_buffers(self) -> None:
        """Reallocate the display arrays after the streams were resized."""
        self._alloc(self.streams.raw.capacity)
        self._last_total = -1

    # ------------------------------------------------------------------------ control
    def set_paused(self, paused: bool) -> None:
        """Freeze the charts (acquisition goes on into the buffers) or resume them."""
        self.paused = bool(paused)
        if self.pause_button.isChecked() != self.paused:
            self.pause_button.setChecked(self.paused)
        self.pause_button.setText("Resume  (Space)" if self.paused else "Pause  (Space)")
        self.paused_changed.emit(self.paused)
        if not self.paused:
            self._last_total = -1
            self.redraw()

    def _span_changed(self) -> None:
        self.span_s = float(self.span.currentData())
        for p in (*self.raw_plots, *self.field_plots):
            p.setXRange(-self.span_s, 0, padding=0)
        self._last_total = -1
        self._stats_age = math.inf

    def update_calibration_label(self) -> None:
        """Say which calibration turns volts into the field shown."""
        live = self.streams.live
        if live.calibrated:
            cal = live.calibration or {}
            created = str(cal.get("created", ""))
            self.cal_label.setText(
                f"Field from calibration of sensor '{live.sensor_id}'"
                + (f", {created}" if created else "")
            )
            self.cal_label.setStyleSheet("")
        else:
            self.cal_label.setText(
                "No calibration loaded: the field charts stay empty and the raw outputs are in "
                "volts. Run the calibration or open a calibration.json (Export tab)."
            )
            self.cal_label.setStyleSheet("color: #ef6c00; font-weight: bold;")
        self._last_total = -1
        self._stats_age = math.inf

    # ------------------------------------------------------------------------- redraw
    def redraw_now(self) -> None:
        """Redraw at once, units and statistics included (for screenshots and tests)."""
        self._last_total = -1
        self._stats_age = math.inf
        self.redraw()

    def redraw(self) -> None:
        """Decimate the visible window into the display arrays and update the curves."""
        if self.paused or not self.isVisible():
            return
        s = self.streams
        if s.raw.total == self._last_total:
            return
        self._last_total = s.raw.total
        t, v = s.raw.window(self.span_s)
        _, b = s.field.window(self.span_s)
        n = t.size
        self.frames += 1
        if n == 0:
            for c in (*self.raw_curves, *self.field_curves):
                c.setData([], [])
            return
        now = time.monotonic()
        self._stats_age += now - self._stats_clock
        self._stats_clock = now
        field = s.live.calibrated and b.shape[1] == n
        mf = 0
        if n <= DISPLAY_POINTS:  # every sample is drawn
            m = decimate_into(t, v, self._x, self._raw, 1.0)
            if field:
                mf = decimate_into(t, b, self._x_field, self._field, 1.0)
        else:
            # bins cached as they complete: a frame costs the samples that arrived since the
            # last one, not the window (10 s x 83 kHz x 7 channels took ~6 ms a frame)
            nominal = round(self.span_s * s.rate_hz)
            m = self._raw_bins.decimate(s.raw, n, nominal, self._x, self._raw)
            if field:
                mf = self._field_bins.decimate(s.field, n, nominal, self._x_field, self._field)
        stats_due = self._stats_age >= STATS_EVERY_S
        if stats_due:
            # the min/max decimation holds the window's extremes: choose units from it, not
            # from every sample (a scan of 7 x 10 s x 83 kHz stalled the GUI for 80 ms)
            self._choose_units(self._raw[:, :m], self._field[:, :mf])
        x = self._x[:m]
        self._raw[:, :m] *= self._units["raw"][1]
        for i, c in enumerate(self.raw_curves):
            c.setData(x, self._raw[i, :m])
        if field:
            xf = self._x_field[:mf]
            self._field[:, :mf] *= self._units["field"][1]
            for i, c in enumerate(self.field_curves):
                c.setData(xf, self._field[i, :mf])
        else:
            for c in self.field_curves:
                c.setData([], [])
        if stats_due:
            self._stats_age = 0.0
            if n <= DISPLAY_POINTS:
                rows = window_stats(RAW_NAMES, v)
                field_rows = window_stats(FIELD_NAMES, b) if field else None
            else:  # from the cached bins: the same samples as drawn, no scan of the window
                rows = self._raw_bins.stats(RAW_NAMES)
                field_rows = self._field_bins.stats(FIELD_NAMES) if field else None
            self._update_stats(rows, field_rows)

    def _choose_units(self, v: np.ndarray, b: np.ndarray) -> None:
        rs, ru = display_unit_v(v)
        fs, fu = display_unit(b) if self.streams.live.calibrated else (1e6, "uT")
        if (ru, rs) != self._units["raw"]:
            self._units["raw"] = (ru, rs)
            for p, name in zip(self.raw_plots, RAW_NAMES, strict=True):
                p.setLabel("left", f"{name} ({pretty_unit(ru)})")
        if (fu, fs) != self._units["field"]:
            self._units["field"] = (fu, fs)
            for p, name in zip(self.field_plots, FIELD_NAMES, strict=True):
                p.setLabel("left", f"{name} ({pretty_unit(fu)})")

    def _update_stats(
        self, raw_rows: list[ChannelStats], field_rows: list[ChannelStats] | None
    ) -> None:
        """Show mean, std and peak-peak of the samples drawn (every one, not the decimated)."""
        ru = pretty_unit(self._units["raw"][0])
        fu = pretty_unit(self._units["field"][0])
        n = raw_rows[0].n if raw_rows else 0
        # statistics of the unscaled samples, scaled here: no copy of the whole window
        rows = raw_rows + (field_rows or [])
        units = [ru] * 3 + [fu] * 4
        scales = [self._units["raw"][1]] * 3 + [self._units["field"][1]] * 4
        for r in range(self.stats_table.rowCount()):
            if r < len(rows):
                st, k = rows[r], scales[r]
                cells = [_num(st.mean * k), _num(st.std * k), _num(st.peak_to_peak * k), units[r]]
            else:
                cells = ["-", "-", "-", "no cal."]
            for col, text in enumerate(cells):
                item = self.stats_table.item(r, col)
                if item is None:
                    item = QTableWidgetItem()
                    item.setTextAlignment(
                        Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter
                    )
                    self.stats_table.setItem(r, col, item)
                item.setText(text)
        self.count_label.setText(f"{n} samples shown; {self.streams.received} received")


def _num(x: float) -> str:
    if not math.isfinite(x):
        return "-"
    return f"{x:.5g}"


def decimate_into(
    t: np.ndarray, data: np.ndarray, x_out: np.ndarray, y_out: np.ndarray, scale: float
) -> int:
    """Write a min/max decimation of (C, n) ``data`` over time ``t`` (s) into the buffers.

    ``x_out`` gets the time relative to the newest sample; ``y_out`` (C, >= len(x_out)) the
    data times ``scale``. Each bin of consecutive samples contributes its minimum and its
    maximum, so every peak stays visible. Bins are aligned to the newest sample; up to one
    bin's worth of the oldest samples may be left out. Returns the number of points written.
    """
    n = t.size
    cap = x_out.size
    if n <= cap:
        np.subtract(t, t[-1], out=x_out[:n])
        np.multiply(data, scale, out=y_out[:, :n])
        return n
    bins = cap // 2
    k = -(-n // bins)  # samples per bin, rounded up
    used = (n // k) * k
    bins = used // k
    seg = data[:, n - used :].reshape(data.shape[0], bins, k)
    ts = t[n - used :].reshape(bins, k)
    y = y_out[:, : 2 * bins].reshape(data.shape[0], bins, 2)
    np.min(seg, axis=2, out=y[:, :, 0])
    np.max(seg, axis=2, out=y[:, :, 1])
    y *= scale
    xb = x_out[: 2 * bins].reshape(bins, 2)
    xb[:, 0] = ts[:, 0]
    xb[:, 1] = ts[:, -1]
    xb -= t[-1]
    return 2 * bins
