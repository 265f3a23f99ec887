"""Plot builders for the results: they fill given pyqtgraph PlotItems from a ``Figures``.

The report (rendered offscreen on white) and the GUI's Results view (on pyqtgraph's dark
background) draw the same plots from here; ``theme`` picks colours readable on each. A builder
never creates a QApplication, clears the PlotItem it is given and leaves it fully labelled:
axis labels with units, a title, a legend where there is more than one curve.

Data arrive in SI (tesla, volts, hertz, degrees); units for display are chosen here, at the
edge, by ``display_unit`` (tesla) and ``display_unit_v`` (volts) from the largest magnitude
shown. The noise spectrum is always in pT/sqrt(Hz), the unit the paper quotes.

The azimuth plots follow the paper's Fig. 3: (a) raw outputs against the stage angle, (b) polar
plot of raw V1 against V2, (c) calibrated field ``B = A (V - o)`` against the angle, (d) polar
plot of the calibrated Bx against By, equal aspect, centred on the origin, circles as guides.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import pyqtgraph as pg
from pyqtgraph.Qt import QtCore, QtWidgets

from app.procedure.figures import AzimuthCurves, NoiseSpectrum, ReferencePoints, SweepCurve

Array = npt.NDArray[np.float64]
Theme = Literal["light", "dark"]

OUTPUT_NAMES = ("V1", "V2", "V3")
FIELD_NAMES = ("Bx", "By", "Bz")
_SUB = {"V1": "V<sub>1</sub>", "V2": "V<sub>2</sub>", "V3": "V<sub>3</sub>"}
_FIELD_HTML = ("B<sub>x</sub>", "B<sub>y</sub>", "B<sub>z</sub>")
_PRETTY_UNIT = {"uT": "µT", "uV": "µV"}
ANGLE_TICKS_DEG = (0, 90, 180, 270, 360)
ANGLE_RANGE_DEG = (-15.0, 375.0)  # room for the 0° and 360° tick labels


@dataclass(frozen=True)
class Palette:
    """Colours of one theme (hex strings or RGBA tuples, as pyqtgraph's mkColor takes them)."""

    background: str
    foreground: str
    axes: tuple[str, str, str]  # outputs 1, 2, 3 and field components x, y, z
    magnitude: str  # |B|
    accent: str  # markers: the 1 Hz line, the linear range bounds
    region: tuple[int, int, int, int]  # shading of the linear range
    guide: str  # polar guide circles and zero lines
    muted: str  # "before" curves drawn for comparison
    legend_brush: tuple[int, int, int, int]


# Okabe-Ito hues (distinguishable with the common colour-vision deficiencies), darkened for white
# paper and lightened for pyqtgraph's black background.
PALETTES: dict[str, Palette] = {
    "light": Palette(
        background="#ffffff",
        foreground="#1a1a1a",
        axes=("#c0392b", "#00875a", "#0060b0"),
        magnitude="#1a1a1a",
        accent="#d98200",
        region=(0, 96, 176, 28),
        guide="#9a9a9a",
        muted="#8a8a8a",
        legend_brush=(255, 255, 255, 220),
    ),
    "dark": Palette(
        background="#000000",
        foreground="#dcdcdc",
        axes=("#ff7a5c", "#3ddc97", "#56b4e9"),
        magnitude="#f2f2f2",
        accent="#f0b400",
        region=(86, 180, 233, 40),
        guide="#6e6e6e",
        muted="#9a9a9a",
        legend_brush=(20, 20, 20, 220),
    ),
}
_SYMBOLS = ("o", "s", "t")


def palette(theme: Theme) -> Palette:
    """Return the colours of ``theme`` ("light" for white paper, "dark" for the GUI)."""
    try:
        return PALETTES[theme]
    except KeyError:
        raise ValueError(f'theme {theme!r} is unknown; use "light" or "dark".') from None


def _max_abs(values: npt.ArrayLike) -> float:
    arr = np.abs(np.asarray(values, dtype=np.float64)).ravel()
    arr = arr[np.isfinite(arr)]
    return float(arr.max()) if arr.size else 0.0


def display_unit(values_t: npt.ArrayLike) -> tuple[float, str]:
    """Return (scale, unit) to show tesla values: multiply by scale; "uT", "nT" or "pT".

    The unit is the largest one in which the largest finite magnitude is at least 1; an empty,
    all-zero or non-finite input gives "uT", the unit of the Earth's and the coil's fields.
    """
    peak = _max_abs(values_t)
    if peak == 0.0 or peak >= 1e-6:
        return 1e6, "uT"
    if peak >= 1e-9:
        return 1e9, "nT"
    return 1e12, "pT"


def display_unit_v(values_v: npt.ArrayLike) -> tuple[float, str]:
    """Return (scale, unit) to show volt values: multiply by scale; "V", "mV", "uV" or "nV"."""
    peak = _max_abs(values_v)
    if peak == 0.0 or peak >= 1.0:
        return 1.0, "V"
    if peak >= 1e-3:
        return 1e3, "mV"
    if peak >= 1e-6:
        return 1e6, "uV"
    return 1e9, "nV"


def pretty_unit(unit: str) -> str:
    """Return the unit as a person reads it ("uT" -> "µT")."""
    return _PRETTY_UNIT.get(unit, unit)


# ------------------------------------------------------------------------------------ helpers
def _pen(color: object, width: float = 1.5, style: str = "solid") -> object:
    styles = {
        "solid": QtCore.Qt.PenStyle.SolidLine,
        "dash": QtCore.Qt.PenStyle.DashLine,
        "dot": QtCore.Qt.PenStyle.DotLine,
    }
    return pg.mkPen(color=color, width=width, style=styles[style])


def _reset(plot: pg.PlotItem, theme: Theme) -> Palette:
    """Clear ``plot`` of a previous drawing and style its axes for ``theme``."""
    pal = palette(theme)
    plot.clear()
    if plot.legend is not None:
        plot.legend.clear()
    below = getattr(plot, "_fluxcal_legend_below", None)
    if below is not None:
        plot.layout.removeItem(below)
        if below.scene() is not None:
            below.scene().removeItem(below)
        plot._fluxcal_legend_below = None
    plot.setLogMode(False, False)
    plot.setAspectLocked(False)
    plot.showGrid(x=True, y=True, alpha=0.25)
    for name in ("left", "bottom", "right", "top"):
        axis = plot.getAxis(name)
        axis.setPen(pg.mkPen(pal.foreground))
        axis.setTextPen(pg.mkPen(pal.foreground))
        axis.setTicks(None)
        axis.enableAutoSIPrefix(False)  # units are chosen here; no extra "(x0.001)" scaling
    plot.showAxis("right", False)
    plot.showAxis("top", False)
    plot.setContentsMargins(4, 4, 16, 4)  # room for the last tick label at the right edge
    plot.getViewBox().setMouseEnabled(x=True, y=True)
    return pal


def _label(plot: pg.PlotItem, pal: Palette, bottom: str, left: str, title: str) -> None:
    style = {"color": pal.foreground, "font-size": "10pt"}
    plot.setLabel("bottom", bottom, **style)
    plot.setLabel("left", left, **style)
    plot.setTitle(title, color=pal.foreground, size="11pt")


def _legend(plot: pg.PlotItem, pal: Palette, corner: str, columns: int = 1) -> pg.LegendItem:
    """Add (or reuse) the legend of ``plot`` in ``corner`` ("tl", "tr", "bl", "br") and list in
    it every named curve already drawn."""
    legend = plot.addLegend(
        labelTextColor=pal.foreground,
        brush=pal.legend_brush,
        pen=pg.mkPen(pal.guide),
        labelTextSize="9pt",
        colCount=columns,
    )
    legend.setColumnCount(columns)
    x = 0 if corner[1] == "l" else 1
    y = 0 if corner[0] == "t" else 1
    legend.anchor(itemPos=(x, y), parentPos=(x, y), offset=(10 - 20 * x, 10 - 20 * y))
    listed = {id(sample.item) for sample, _ in legend.items}
    for item in plot.listDataItems():
        name = item.name()
        if name and id(item) not in listed:
            legend.addItem(item, name)
    return legend


def _legend_below(plot: pg.PlotItem, pal: Palette, columns: int) -> pg.LegendItem:
    """Put a legend of the named curves under the plot's bottom axis, outside the data."""
    legend = pg.LegendItem(
        labelTextColor=pal.foreground,
        brush=pal.legend_brush,
        pen=pg.mkPen(pal.guide),
        labelTextSize="9pt",
        colCount=columns,
    )
    for item in plot.listDataItems():
        if item.name():
            legend.addItem(item, item.name())
    # hug the entries instead of stretching over the whole width of the plot
    legend.setSizePolicy(QtWidgets.QSizePolicy.Policy.Fixed, QtWidgets.QSizePolicy.Policy.Fixed)
    plot.layout.addItem(legend, 4, 1, alignment=QtCore.Qt.AlignmentFlag.AlignHCenter)
    plot._fluxcal_legend_below = legend  # so that the next _reset removes it
    return legend


def _empty_corner(
    xs: Sequence[Array],
    ys: Sequence[Array],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    width: float = 0.45,
    height: float = 0.3,
) -> str:
    """Return the corner of the view ("tl", "tr", "bl", "br") that holds the fewest points."""
    x = np.concatenate([np.ravel(a) for a in xs])
    y = np.concatenate([np.ravel(a) for a in ys])
    u = (x - x_range[0]) / (x_range[1] - x_range[0])
    v = (y - y_range[0]) / (y_range[1] - y_range[0])
    counts = {
        "tr": int(np.sum((u > 1 - width) & (v > 1 - height))),
        "tl": int(np.sum((u < width) & (v > 1 - height))),
        "br": int(np.sum((u > 1 - width) & (v < height))),
        "bl": int(np.sum((u < width) & (v < height))),
    }
    return min(counts, key=lambda k: (counts[k], list(counts).index(k)))


def _span(values: Sequence[Array], pad: float = 0.05) -> tuple[float, float]:
    """Return (low, high) around the finite values with ``pad`` of their span each side."""
    arr = np.concatenate([np.ravel(v) for v in values])
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return -1.0, 1.0
    lo, hi = float(arr.min()), float(arr.max())
    if hi - lo < 1e-12 * max(1.0, abs(hi)):
        half = max(abs(hi) * 0.1, 1e-12)
        return lo - half, hi + half
    extra = (hi - lo) * pad
    return lo - extra, hi + extra


def _set_range(plot: pg.PlotItem, x: tuple[float, float], y: tuple[float, float]) -> None:
    plot.setXRange(*x, padding=0)
    plot.setYRange(*y, padding=0)


def _with_headroom(y: tuple[float, float], fraction: float) -> tuple[float, float]:
    """Return the range ``y`` extended upwards so the data fill ``1 - fraction`` of it."""
    return y[0], y[0] + (y[1] - y[0]) / (1 - fraction)


def _angle_axis(plot: pg.PlotItem) -> None:
    ticks = [(float(a), f"{a}°") for a in ANGLE_TICKS_DEG]
    minor = [(float(a), "") for a in range(0, 361, 30)]
    plot.getAxis("bottom").setTicks([ticks, minor])


def _log_ticks(lo: float, hi: float) -> list[list[tuple[float, str]]]:
    """Return pyqtgraph ticks for a log axis whose view spans log10 values ``lo`` to ``hi``:
    labelled mantissas chosen for the span so that labels never crowd, the rest unlabelled;
    ticks reach three decades beyond the view so that zooming out still has them."""
    span = hi - lo
    labelled = (1, 2, 3, 5) if span <= 1.3 else (1, 2, 5) if span <= 3.5 else (1,)
    major: list[tuple[float, str]] = []
    minor: list[tuple[float, str]] = []
    for exponent in range(math.floor(lo) - 3, math.ceil(hi) + 4):
        for mantissa in range(1, 10):
            value = mantissa * 10.0**exponent
            tick = (math.log10(value), f"{value:.12g}")
            if mantissa in labelled:
                major.append(tick)
            else:
                minor.append((tick[0], ""))
    return [major, minor]


def _linear_bounds(linear_range_t: object) -> tuple[float, float] | None:
    """Return (low, high) tesla of a linear range given as |B| or (low, high); None if unusable."""
    arr = np.asarray(linear_range_t, dtype=np.float64).ravel()
    if arr.size == 1 and math.isfinite(arr[0]) and arr[0] > 0:
        return -float(arr[0]), float(arr[0])
    if arr.size == 2 and np.all(np.isfinite(arr)) and arr[1] > arr[0]:
        return float(arr[0]), float(arr[1])
    return None


def _fmt(value: float, digits: int = 4) -> str:
    return f"{value:.{digits}g}".replace("-", "−")


# ------------------------------------------------------------------------------------- sweep
def plot_sweep(plot: pg.PlotItem, curve: SweepCurve, theme: Theme = "dark") -> None:
    """Draw one sweep axis: the three outputs against the applied field, the fitted lines over
    the linear range, and the linear range shaded; units chosen for the magnitudes shown."""
    pal = _reset(plot, theme)
    b = np.asarray(curve.field_t, dtype=np.float64)
    v = np.asarray(curve.output_v, dtype=np.float64).reshape(3, -1)
    bounds = _linear_bounds(curve.linear_range_t)
    b_scale, b_unit = display_unit(b)
    v_scale, v_unit = display_unit_v(v)
    axis = html.escape(str(curve.axis))
    x = b * b_scale
    ys = [v[i] * v_scale for i in range(3)]
    x_range = _span([x], pad=0.04)
    y_range = _span(ys, pad=0.06)
    for i in range(3):
        slope = float(curve.slope_v_per_t[i])
        plot.plot(
            x,
            ys[i],
            pen=None,
            symbol=_SYMBOLS[i],
            symbolSize=4,
            symbolPen=None,
            symbolBrush=pg.mkBrush(pal.axes[i]),
            name=f"{_SUB[OUTPUT_NAMES[i]]}: slope {_fmt(slope, 5)} V/T",
        )
    lo, hi = bounds if bounds is not None else (float(b.min()), float(b.max()))
    lo, hi = max(lo, float(np.nanmin(b))), min(hi, float(np.nanmax(b)))
    fit_b = np.array([lo, hi])
    for i in range(3):
        fit_v = curve.slope_v_per_t[i] * fit_b + curve.intercept_v[i]
        plot.plot(
            fit_b * b_scale,
            fit_v * v_scale,
            pen=_pen(pal.foreground, 1.5, "dash"),
            name="least-squares fit" if i == 0 else None,
        )
    title = f"Sweep along {axis}"  # short: three of these share a row in the GUI
    if bounds is not None:
        region = pg.LinearRegionItem(
            values=(lo * b_scale, hi * b_scale),
            movable=False,
            brush=pg.mkBrush(pal.region),
            pen=_pen(pal.accent, 1.0, "dash"),
        )
        region.setZValue(-10)
        plot.addItem(region)
        if abs(lo + hi) < 1e-3 * (hi - lo):
            title += f", linear range ±{_fmt(hi * b_scale, 3)} {pretty_unit(b_unit)}"
        else:
            title += (
                f", linear range {_fmt(lo * b_scale, 3)} to {_fmt(hi * b_scale, 3)} "
                f"{pretty_unit(b_unit)}"
            )
    corner = _empty_corner([x] * 3, ys, x_range, y_range)
    _legend(plot, pal, corner)
    _label(
        plot,
        pal,
        f"applied field B<sub>{axis}</sub> ({pretty_unit(b_unit)})",
        f"output ({pretty_unit(v_unit)})",
        title,
    )
    _set_range(plot, x_range, y_range)


def build_sweep_layout(
    layout: pg.GraphicsLayout, sweeps: Sequence[SweepCurve], theme: Theme = "dark"
) -> list[pg.PlotItem]:
    """Add one plot per sweep axis to ``layout`` in a row and return the PlotItems."""
    plots = []
    for k, curve in enumerate(sweeps):
        plot = layout.addPlot(row=0, col=k)
        plot_sweep(plot, curve, theme)
        plots.append(plot)
    return plots


# ------------------------------------------------------------------------------------- noise
def density_near(spectrum: NoiseSpectrum, frequency_hz: float, relative_band: float = 0.1) -> Array:
    """Return the (3,) mean density in T/sqrt(Hz) over +/-``relative_band`` around a frequency
    (the nearest bin when no bin lies in the band)."""
    f = np.asarray(spectrum.frequency_hz, dtype=np.float64)
    d = np.asarray(spectrum.density_t_per_rthz, dtype=np.float64).reshape(3, -1)
    band = (f >= frequency_hz * (1 - relative_band)) & (f <= frequency_hz * (1 + relative_band))
    if not band.any():
        band = np.zeros(f.size, dtype=bool)
        band[int(np.argmin(np.abs(f - frequency_hz)))] = True
    return np.asarray(d[:, band].mean(axis=1))


def plot_noise(
    plot: pg.PlotItem,
    spectrum: NoiseSpectrum,
    theme: Theme = "dark",
    density_at_1hz_t_per_rthz: npt.ArrayLike | None = None,
) -> None:
    """Draw the noise density of the three outputs, log-log in pT/sqrt(Hz), with the 1 Hz line
    and the density at 1 Hz marked and in the legend (given, e.g. from calibration.json, or the
    mean over 0.9-1.1 Hz of the spectrum)."""
    pal = _reset(plot, theme)
    f = np.asarray(spectrum.frequency_hz, dtype=np.float64)
    d = np.asarray(spectrum.density_t_per_rthz, dtype=np.float64).reshape(3, -1)
    keep = (f > 0) & np.all(np.isfinite(d) & (d > 0), axis=0)  # log axes: no 0 Hz, no zeros
    f, d = f[keep], d[:, keep] * 1e12
    at_1hz = (
        density_near(spectrum, 1.0)
        if density_at_1hz_t_per_rthz is None
        else np.asarray(density_at_1hz_t_per_rthz, dtype=np.float64).reshape(3)
    ) * 1e12
    plot.setLogMode(x=True, y=True)
    for i in range(3):
        plot.plot(
            f,
            d[i],
            pen=_pen(pal.axes[i], 1.2),
            name=f"{_SUB[OUTPUT_NAMES[i]]}: {at_1hz[i]:.1f} pT/√Hz at 1 Hz",
        )
    for i in range(3):
        if math.isfinite(at_1hz[i]) and at_1hz[i] > 0:
            plot.plot(
                [1.0],
                [at_1hz[i]],
                pen=None,
                symbol="o",
                symbolSize=9,
                symbolPen=pg.mkPen(pal.foreground, width=1.2),
                symbolBrush=pg.mkBrush(pal.axes[i]),
            )
    # in log mode, item positions are in log10 units: 1 Hz is at 0
    line = pg.InfiniteLine(
        pos=0.0,
        angle=90,
        pen=_pen(pal.accent, 1.5, "dash"),
        label="1 Hz",
        labelOpts={"position": 0.06, "color": pal.accent, "anchors": [(0, 1), (0, 1)]},
    )
    plot.addItem(line)
    if f.size:
        lf = np.log10(f)
        ld = np.log10(d)
        x_range = (float(lf.min()), float(lf.max()))
        lo, hi = float(np.nanmin(ld)), float(np.nanmax(ld))
        y_range = (lo - 0.15, hi + 0.15 + 0.35 * max(hi - lo, 0.5))
        plot.getAxis("bottom").setTicks(_log_ticks(*x_range))
        plot.getAxis("left").setTicks(_log_ticks(*y_range))
        corner = _empty_corner([lf] * 3, list(ld), x_range, y_range, height=0.25)
        _legend(plot, pal, corner)
        _set_range(plot, x_range, y_range)
    else:
        _legend(plot, pal, "tr")
    _label(
        plot,
        pal,
        "frequency (Hz)",
        "noise density (pT/√Hz)",
        f"Noise spectral density, coils off ({int(spectrum.averages)} averages)",
    )


# ----------------------------------------------------------------------------------- azimuth
def plot_azimuth_outputs(plot: pg.PlotItem, azimuth: AzimuthCurves, theme: Theme = "dark") -> None:
    """Draw the raw outputs against the stage angle (paper Fig. 3a), in V or mV."""
    pal = _reset(plot, theme)
    angle = np.asarray(azimuth.angle_deg, dtype=np.float64)
    v = np.asarray(azimuth.output_v, dtype=np.float64).reshape(3, -1)
    scale, unit = display_unit_v(v)
    ys = [v[i] * scale for i in range(3)]
    for i in range(3):
        plot.plot(
            angle,
            ys[i],
            pen=_pen(pal.axes[i], 1.5),
            symbol=_SYMBOLS[i],
            symbolSize=6,
            symbolPen=None,
            symbolBrush=pg.mkBrush(pal.axes[i]),
            name=_SUB[OUTPUT_NAMES[i]],
        )
    _legend(plot, pal, "tl", columns=3)
    _angle_axis(plot)
    _label(
        plot,
        pal,
        "stage angle about +z (deg)",
        f"raw output ({pretty_unit(unit)})",
        "(a) Raw outputs, before calibration",
    )
    _set_range(plot, ANGLE_RANGE_DEG, _with_headroom(_span(ys), 0.18))


def _polar_guides(plot: pg.PlotItem, pal: Palette, radius: float) -> tuple[float, float]:
    """Draw guide circles at round radii up to ``radius`` and the zero lines; return (the view
    half-width, the circle spacing). The circles sit on major ticks, so they need no labels."""
    if not math.isfinite(radius) or radius <= 0:
        radius = 1.0
    raw = radius / 3
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 5, 10) if s * mag >= raw), default=10 * mag)
    n = math.ceil(radius / step * 1.0001)
    outer = n * step
    phi = np.linspace(0.0, 2 * math.pi, 181)
    for k in range(1, n + 1):
        r = k * step
        plot.plot(r * np.cos(phi), r * np.sin(phi), pen=_pen(pal.guide, 1.0, "dot"))
    for ang in (0, 90):
        plot.addItem(pg.InfiniteLine(pos=0.0, angle=ang, pen=_pen(pal.guide, 1.0)))
    return outer * 1.08, step


def _polar(
    plot: pg.PlotItem,
    pal: Palette,
    curves: Sequence[tuple[Array, Array, str, str, str]],
    unit: str,
    bottom: str,
    left: str,
    title: str,
) -> None:
    """Draw closed x-y curves (x, y, colour, style, name) on an equal-aspect view centred on 0."""
    radius = max(
        (float(np.nanmax(np.hypot(x, y))) for x, y, *_ in curves if np.size(x)), default=1.0
    )
    half, step = _polar_guides(plot, pal, radius)
    for k, (x, y, color, style, name) in enumerate(curves):
        closed_x = np.append(x, x[:1])
        closed_y = np.append(y, y[:1])
        plot.plot(
            closed_x,
            closed_y,
            pen=_pen(color, 1.8 if style == "solid" else 1.3, style),
            symbol=_SYMBOLS[k % 3] if style == "solid" else None,
            symbolSize=5,
            symbolPen=None,
            symbolBrush=pg.mkBrush(color),
            name=name,
        )
    plot.setAspectLocked(True, ratio=1.0)
    _label(plot, pal, bottom, left, f"{title} (circles every {_fmt(step, 3)} {unit})")
    if len(curves) > 1:
        _legend_below(plot, pal, columns=len(curves))
    plot.setXRange(-half, half, padding=0)
    plot.setYRange(-half, half, padding=0)


def plot_azimuth_outputs_polar(
    plot: pg.PlotItem, azimuth: AzimuthCurves, theme: Theme = "dark"
) -> None:
    """Draw raw V1 against V2 over the turn (paper Fig. 3b): equal aspect, centred on 0."""
    pal = _reset(plot, theme)
    v = np.asarray(azimuth.output_v, dtype=np.float64).reshape(3, -1)
    scale, unit = display_unit_v(v[:2])
    u = pretty_unit(unit)
    _polar(
        plot,
        pal,
        [(v[0] * scale, v[1] * scale, pal.axes[0], "solid", "raw V<sub>1</sub>, V<sub>2</sub>")],
        u,
        f"V<sub>1</sub> ({u})",
        f"V<sub>2</sub> ({u})",
        "(b) Raw V<sub>1</sub> against V<sub>2</sub>, before calibration",
    )


def plot_azimuth_field(plot: pg.PlotItem, azimuth: AzimuthCurves, theme: Theme = "dark") -> None:
    """Draw the calibrated Bx, By, Bz and |B| against the stage angle (paper Fig. 3c)."""
    pal = _reset(plot, theme)
    angle = np.asarray(azimuth.angle_deg, dtype=np.float64)
    b = np.asarray(azimuth.field_after_t, dtype=np.float64).reshape(3, -1)
    mag = np.linalg.norm(b, axis=0)
    scale, unit = display_unit(np.concatenate([b.ravel(), mag]))
    ys = [b[i] * scale for i in range(3)] + [mag * scale]
    colors = [*pal.axes, pal.magnitude]
    names = [*_FIELD_HTML, "|B|"]
    for i in range(4):
        plot.plot(
            angle,
            ys[i],
            pen=_pen(colors[i], 1.5 if i < 3 else 2.0, "solid" if i < 3 else "dash"),
            symbol=_SYMBOLS[i] if i < 3 else None,
            symbolSize=6,
            symbolPen=None,
            symbolBrush=pg.mkBrush(colors[i]),
            name=names[i],
        )
    _legend(plot, pal, "tl", columns=4)
    _angle_axis(plot)
    _label(
        plot,
        pal,
        "stage angle about +z (deg)",
        f"field ({pretty_unit(unit)})",
        "(c) Calibrated field B = A (V − o)",
    )
    _set_range(plot, ANGLE_RANGE_DEG, _with_headroom(_span(ys), 0.18))


def plot_azimuth_field_polar(
    plot: pg.PlotItem, azimuth: AzimuthCurves, theme: Theme = "dark", show_before: bool = True
) -> None:
    """Draw the calibrated Bx against By over the turn (paper Fig. 3d), equal aspect, centred
    on 0, with guide circles; ``show_before`` adds the uncalibrated field (offsets removed, each
    axis divided by its sweep sensitivity) dashed, for comparison."""
    pal = _reset(plot, theme)
    after = np.asarray(azimuth.field_after_t, dtype=np.float64).reshape(3, -1)
    before = np.asarray(azimuth.field_before_t, dtype=np.float64).reshape(3, -1)
    shown = [after[:2]] + ([before[:2]] if show_before else [])
    scale, unit = display_unit(np.concatenate([s.ravel() for s in shown]))
    u = pretty_unit(unit)
    curves = [(after[0] * scale, after[1] * scale, pal.axes[2], "solid", "after: A (V − o)")]
    if show_before:
        curves.append(
            (before[0] * scale, before[1] * scale, pal.muted, "dash", "before: (V − o) / S")
        )
    _polar(
        plot,
        pal,
        curves,
        u,
        f"B<sub>x</sub> ({u})",
        f"B<sub>y</sub> ({u})",
        "(d) Calibrated B<sub>x</sub> against B<sub>y</sub>",
    )


def heading_deviation_deg(heading_deg: npt.ArrayLike, angle_deg: npt.ArrayLike) -> Array:
    """Return (K,) degrees: heading + stage angle, its circular mean (the mounting offset)
    removed, wrapped to [-180, 180).

    The convention of ``calibration.heading`` (docs/conventions.md): a right-hand turn of the
    stage by +theta changes the compass heading by -theta, so heading + angle is constant for a
    perfect magnetometer, and the largest |deviation| is the heading error of calibration.json.
    """
    d = np.radians(np.asarray(heading_deg, dtype=np.float64) + np.asarray(angle_deg))
    offset = np.angle(np.mean(np.exp(1j * d)))
    return np.asarray(np.degrees(np.angle(np.exp(1j * (d - offset)))))


def plot_heading_error(plot: pg.PlotItem, azimuth: AzimuthCurves, theme: Theme = "dark") -> None:
    """Draw the heading error against the stage angle before and after calibration, degrees."""
    pal = _reset(plot, theme)
    angle = np.asarray(azimuth.angle_deg, dtype=np.float64)
    before = heading_deviation_deg(azimuth.heading_before_deg, angle)
    after = heading_deviation_deg(azimuth.heading_after_deg, angle)
    plot.plot(
        angle,
        before,
        pen=_pen(pal.muted, 1.3, "dash"),
        symbol="s",
        symbolSize=5,
        symbolPen=None,
        symbolBrush=pg.mkBrush(pal.muted),
        name=f"before: max {_fmt(float(np.max(np.abs(before))), 3)}°",
    )
    plot.plot(
        angle,
        after,
        pen=_pen(pal.axes[2], 1.8),
        symbol="o",
        symbolSize=5,
        symbolPen=None,
        symbolBrush=pg.mkBrush(pal.axes[2]),
        name=f"after: max {_fmt(float(np.max(np.abs(after))), 3)}°",
    )
    plot.addItem(pg.InfiniteLine(pos=0.0, angle=0, pen=_pen(pal.guide, 1.0)))
    _legend(plot, pal, "tl", columns=2)
    _angle_axis(plot)
    _label(
        plot,
        pal,
        "stage angle about +z (deg)",
        "heading error (deg)",
        "(e) Heading error, mounting offset removed",
    )
    lim = max(float(np.nanmax(np.abs(np.concatenate([before, after])))), 0.05) * 1.1
    _set_range(plot, ANGLE_RANGE_DEG, _with_headroom((-lim, lim), 0.2))


def build_azimuth_layout(
    layout: pg.GraphicsLayout, azimuth: AzimuthCurves, theme: Theme = "dark"
) -> list[pg.PlotItem]:
    """Add the paper's Fig. 3 a-d to ``layout`` as a 2 x 2 grid and return the PlotItems."""
    builders = (
        plot_azimuth_outputs,
        plot_azimuth_outputs_polar,
        plot_azimuth_field,
        plot_azimuth_field_polar,
    )
    plots = []
    for k, build in enumerate(builders):
        plot = layout.addPlot(row=k // 2, col=k % 2)
        build(plot, azimuth, theme)
        plots.append(plot)
    return plots


# --------------------------------------------------------------------------------- reference
def plot_reference_residuals(
    plot: pg.PlotItem, reference: ReferencePoints, theme: Theme = "dark"
) -> None:
    """Draw the fit residual of each output at each reference state, in uV or mV."""
    pal = _reset(plot, theme)
    r = np.asarray(reference.residual_v, dtype=np.float64).reshape(3, -1)
    scale, unit = display_unit_v(r)
    k = np.arange(r.shape[1], dtype=np.float64)
    ys = []
    for i in range(3):
        y = r[i] * scale
        ys.append(y)
        plot.plot(
            k + (i - 1) * 0.12,
            y,
            pen=None,
            symbol=_SYMBOLS[i],
            symbolSize=8,
            symbolPen=None,
            symbolBrush=pg.mkBrush(pal.axes[i]),
            name=_SUB[OUTPUT_NAMES[i]],
        )
    plot.addItem(pg.InfiniteLine(pos=0.0, angle=0, pen=_pen(pal.guide, 1.0)))
    plot.getAxis("bottom").setTicks(
        [[(float(j), str(label)) for j, label in enumerate(reference.labels)]]
    )
    lim = max(_max_abs(np.concatenate(ys)), 1e-12) * 1.15
    _legend(plot, pal, "tl", columns=3)
    _label(
        plot,
        pal,
        "reference state",
        f"fit residual ({pretty_unit(unit)})",
        "Reference fields: residuals of the fit",
    )
    _set_range(plot, (-0.6, r.shape[1] - 0.4), _with_headroom((-lim, lim), 0.2))
