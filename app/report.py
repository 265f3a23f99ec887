"""The calibration certificate: one self-contained report.html with the plots embedded as PNG.

``write_report`` renders what a calibration.json holds (schema ``fluxcal.calibration/1``) and the
``Figures`` of the same analysis: identity of the sensor, the bench and the software, the paper's
Table 1 before and after, the model ``B = A (V - o)`` with ``A`` and ``o``, the sensing
directions, the inter-axis angles with 1-sigma, the sweep fits, the noise spectrum, the azimuth
response (paper Fig. 3), the quality gates, and the paper's three-field result beside the chosen
method. A section whose step did not run is left out. Every string that came from a file is
escaped; numbers are formatted here.

Plots are drawn by ``app.plots`` into hidden pyqtgraph widgets and painted into PNGs at twice
their layout size, so they stay sharp in print. Rendering needs a QApplication on the calling
thread: an existing one is used (call from the GUI thread), otherwise one is created, on the
offscreen platform when there is no display.
"""

from __future__ import annotations

import base64
import html
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.exporting import check_calibration
from app.procedure.figures import Figures

Array = npt.NDArray[np.float64]
PLOT_SCALE = 2.0
"""Device pixels per layout pixel of the embedded PNGs."""
_OUTPUTS = ("V<sub>1</sub>", "V<sub>2</sub>", "V<sub>3</sub>")
_LAB = ("B<sub>x</sub>", "B<sub>y</sub>", "B<sub>z</sub>")
_THETAS = (
    ("theta12", "θ<sub>12</sub>"),
    ("theta23", "θ<sub>23</sub>"),
    ("theta31", "θ<sub>31</sub>"),
)
_app: Any = None  # the QApplication this module created, kept alive for the process


@dataclass(frozen=True)
class Plot:
    """One embedded plot: a name (for files and tests), a caption and the PNG bytes."""

    name: str
    caption: str
    png: bytes
    width_px: int  # layout size; the PNG holds PLOT_SCALE times as many pixels
    height_px: int


# ---------------------------------------------------------------------------------- Qt side
def _qt_application() -> Any:
    """Return the QApplication, creating one (offscreen without a display) if there is none."""
    global _app
    from pyqtgraph.Qt import QtCore, QtWidgets

    app = QtWidgets.QApplication.instance()
    if app is None:
        no_display = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        if sys.platform.startswith("linux") and no_display and "QT_QPA_PLATFORM" not in os.environ:
            os.environ["QT_QPA_PLATFORM"] = "offscreen"
        app = QtWidgets.QApplication(sys.argv[:1] or ["fluxcal"])
        _app = app
    elif not isinstance(app, QtWidgets.QApplication):
        raise RuntimeError(
            f"the report needs a QApplication to draw its plots, but this process runs a "
            f"{type(app).__name__}; create a QApplication instead."
        )
    if QtCore.QThread.currentThread() is not app.thread():
        raise RuntimeError(
            "the report draws its plots with Qt widgets and must be written on the thread that "
            "runs the QApplication (the GUI thread), not from a worker thread."
        )
    return app


def render_plot(
    build: Callable[[Any], None], width_px: int, height_px: int, scale: float = PLOT_SCALE
) -> bytes:
    """Return a PNG of one PlotItem filled by ``build(plot)`` on white, ``scale`` x the size."""
    app = _qt_application()
    import pyqtgraph as pg
    from pyqtgraph.Qt import QtCore, QtGui, QtWidgets

    from app.plots import palette

    widget = pg.GraphicsLayoutWidget()
    try:
        widget.setAttribute(QtCore.Qt.WidgetAttribute.WA_DontShowOnScreen, True)
        widget.setBackground(palette("light").background)
        widget.ci.setContentsMargins(6, 6, 12, 6)
        build(widget.addPlot())
        widget.resize(width_px, height_px)
        widget.show()
        app.processEvents()
        image = QtGui.QImage(
            round(width_px * scale), round(height_px * scale), QtGui.QImage.Format.Format_RGB32
        )
        image.fill(QtGui.QColor(palette("light").background))
        painter = QtGui.QPainter(image)
        try:
            painter.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
            painter.setRenderHint(QtGui.QPainter.RenderHint.TextAntialiasing)
            painter.scale(scale, scale)  # scales text, pens and legends alike
            # QWidget.render (not GraphicsView.render) paints the widget as it shows itself
            QtWidgets.QWidget.render(widget, painter, QtCore.QPoint(0, 0))
        finally:
            painter.end()
        buffer = QtCore.QBuffer()
        buffer.open(QtCore.QIODevice.OpenModeFlag.WriteOnly)
        image.save(buffer, "PNG")
        return bytes(buffer.data().data())
    finally:
        widget.close()
        widget.deleteLater()


def report_plots(calibration: Mapping[str, Any], figures: Figures | None) -> dict[str, list[Plot]]:
    """Return the plots of each report section ("model", "sweep", "noise", "azimuth")."""
    from app import plots

    out: dict[str, list[Plot]] = {"model": [], "sweep": [], "noise": [], "azimuth": []}
    if figures is None:
        return out

    def add(section: str, name: str, caption: str, build: Callable[[Any], None], w: int, h: int):
        out[section].append(Plot(name, caption, render_plot(build, w, h), w, h))

    if figures.reference is not None and figures.reference.residual_v.size:
        ref = figures.reference
        add(
            "model",
            "reference_residuals",
            "Fit residuals at the reference fields.",
            lambda p: plots.plot_reference_residuals(p, ref, "light"),
            560,
            340,
        )
    for curve in figures.sweep:
        axis = html.escape(str(curve.axis))
        add(
            "sweep",
            f"sweep_{curve.axis}",
            f"Outputs against the field swept along {axis}.",
            lambda p, c=curve: plots.plot_sweep(p, c, "light"),
            560,
            380,
        )
    if figures.noise is not None and figures.noise.frequency_hz.size:
        spectrum = figures.noise
        at_1hz = _array(_dig(calibration, "noise", "density_t_per_rthz_at_1hz"), (3,))
        add(
            "noise",
            "noise_spectrum",
            "Noise spectral density of the three outputs.",
            lambda p: plots.plot_noise(p, spectrum, "light", at_1hz),
            900,
            420,
        )
    if figures.azimuth is not None and figures.azimuth.angle_deg.size:
        az = figures.azimuth
        for name, caption, builder in (
            ("azimuth_outputs", "Fig. 3a: raw outputs over the turn.", plots.plot_azimuth_outputs),
            (
                "azimuth_outputs_polar",
                "Fig. 3b: raw V1 against V2.",
                plots.plot_azimuth_outputs_polar,
            ),
            ("azimuth_field", "Fig. 3c: calibrated field over the turn.", plots.plot_azimuth_field),
            (
                "azimuth_field_polar",
                "Fig. 3d: calibrated Bx against By.",
                plots.plot_azimuth_field_polar,
            ),
            ("heading_error", "Heading error over the turn.", plots.plot_heading_error),
        ):
            add("azimuth", name, caption, lambda p, b=builder: b(p, az, "light"), 560, 420)
    return out


# ------------------------------------------------------------------------------ formatting
def _e(value: object) -> str:
    """Return any value from a file as escaped text."""
    return html.escape(str(value), quote=True)


def _dig(data: Mapping[str, Any], *keys: str) -> Any:
    """Return data[k1][k2]..., or None where a key is missing or a level is not a mapping."""
    value: Any = data
    for key in keys:
        if not isinstance(value, Mapping) or key not in value:
            return None
        value = value[key]
    return value


def _array(value: object, shape: tuple[int, ...]) -> Array | None:
    """Return ``value`` as a float array of ``shape`` ("nan"/"inf" strings allowed), or None."""
    if value is None:
        return None
    try:
        arr = np.array(value, dtype=object)
        flat = [_as_float(x) for x in arr.ravel()]
        if any(x is None for x in flat):
            return None
        out = np.array(flat, dtype=np.float64).reshape(arr.shape)
    except (ValueError, TypeError):
        return None
    return out if out.shape == shape else None


def _as_float(value: object) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str) and value in ("nan", "inf", "-inf"):
        return float(value)
    return None


def _num(value: object, spec: str = ".6g", unit: str = "") -> str:
    """Return a number formatted with ``spec`` (and a unit), or the escaped text of a non-number."""
    x = _as_float(value)
    if x is None:
        if value is None:
            return "—"
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, list | tuple):
            return ", ".join(_num(v, spec) for v in value) + (f" {unit}" if unit else "")
        return _e(value)
    if not math.isfinite(x):
        text = "NaN" if math.isnan(x) else ("∞" if x > 0 else "−∞")
    else:
        text = format(x, spec).replace("-", "−")
    if not unit:
        return text
    return f"{text}{unit}" if unit == "°" else f"{text} {unit}"


def _sentence(parts: Iterable[str]) -> str:
    """Join clauses with semicolons into a sentence: first letter upper case, a full stop."""
    text = "; ".join(parts)
    return text[:1].upper() + text[1:] + "."


def _pm(value: object, sigma: object, spec: str, unit: str) -> str:
    """Return "value ± sigma unit", both to the decimal of sigma's second significant digit
    (``spec`` formats the value when sigma is unknown, zero or not finite)."""
    v, s = _as_float(value), _as_float(sigma)
    if s is None:
        return _num(value, spec, unit)
    if v is None or not (math.isfinite(s) and s > 0 and math.isfinite(v)):
        return f"{_num(value, spec)} ± {_num(sigma, spec.lstrip('+'), unit)}"
    decimals = min(12, max(0, 1 - math.floor(math.log10(s))))
    sign = "+" if spec.startswith("+") else ""
    return f"{_num(v, f'{sign}.{decimals}f')} ± {_num(s, f'.{decimals}f', unit)}"


def _tesla(value: object, digits: int = 4) -> str:
    """Return a field in tesla in the unit ``display_unit`` picks for it."""
    from app.plots import display_unit, pretty_unit

    x = _as_float(value)
    if x is None:
        return _num(value)
    scale, unit = display_unit([x])
    return _num(x * scale, f".{digits}g", pretty_unit(unit))


def _table(head: Iterable[str], rows: Iterable[Iterable[str]], cls: str = "") -> str:
    """Return an HTML table; cells are HTML already (escape before), "<th>..." for row heads."""
    attr = f' class="{cls}"' if cls else ""
    head_html = "".join(f"<th>{h}</th>" for h in head)
    body = "".join("<tr>" + "".join(_cell(c) for c in r) + "</tr>" for r in rows)
    return f"<table{attr}><thead><tr>{head_html}</tr></thead><tbody>{body}</tbody></table>"


def _cell(content: str) -> str:
    """Return a table cell; content that is already a header cell (<th>) is kept as it is."""
    return content if content.startswith("<th>") else f"<td>{content}</td>"


def _matrix(arr: Array | None, rows: Iterable[str], cols: Iterable[str], spec: str) -> str:
    cols = list(cols)
    if arr is None:
        return '<p class="missing">not readable in this calibration file</p>'
    return _table(
        ["", *cols],
        ([f"<th>{r}</th>", *(_num(x, spec) for x in arr[k])] for k, r in enumerate(rows)),
        "matrix",
    )


def _figures_html(items: list[Plot]) -> str:
    out = []
    for p in items:
        data = base64.b64encode(p.png).decode("ascii")
        out.append(
            f'<figure><img src="data:image/png;base64,{data}" width="{p.width_px}" '
            f'height="{p.height_px}" alt="{_e(p.caption)}" data-plot="{_e(p.name)}">'
            f"<figcaption>{_e(p.caption)}</figcaption></figure>"
        )
    return f'<div class="plots">{"".join(out)}</div>' if out else ""


def _section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{title}</h2>{body}</section>'


def _flatten(data: object, prefix: str = "") -> list[tuple[str, object]]:
    """Return (dotted key, leaf value) pairs of nested mappings; lists are kept as leaves."""
    if isinstance(data, Mapping):
        out: list[tuple[str, object]] = []
        for k, v in data.items():
            out += _flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    return [(prefix, data)]


def _leaf(value: object) -> str:
    if isinstance(value, list | tuple):
        return _e(", ".join("—" if v is None else str(v) for v in value))
    return "—" if value is None else _e(value)


# -------------------------------------------------------------------------------- sections
def _is_simulated(cal: Mapping[str, Any]) -> bool:
    bench = cal.get("bench")
    drivers = [_dig(bench, part, "driver") for part in ("daq", "coil")] if bench else []
    return "scenario" in cal or (bool(drivers) and all(d == "sim" for d in drivers))


def _identity_section(cal: Mapping[str, Any]) -> str:
    rows = [
        ("sensor", _e(cal.get("sensor_id", "—"))),
        ("calibrated", _e(cal.get("created", "—"))),
        ("software", "fluxcal " + _e(cal.get("software_version", "(version not recorded)"))),
        ("result schema", _e(cal.get("schema", "—"))),
    ]
    if "method" in cal:
        rows.append(("solver of A", _e(cal["method"])))
    bench = cal.get("bench")
    if isinstance(bench, Mapping) and "name" in bench:
        rows.append(("bench", _e(bench["name"])))
    identity = cal.get("identity")
    if isinstance(identity, Mapping):
        rows += [(f"{_e(k)}", _leaf(v)) for k, v in _flatten(identity)]
    body = "<div>" + _table(["", ""], ([f"<th>{k}</th>", v] for k, v in rows), "keyvalue")
    body += "</div>"
    if isinstance(bench, Mapping):
        details = [(k, v) for k, v in _flatten(bench) if k != "name"]
        if details:
            body += (
                "<div><h3>Bench configuration</h3>"
                + _table(["key", "value"], ([_e(k), _leaf(v)] for k, v in details), "compact")
                + "</div>"
            )
    body = f'<div class="side">{body}</div>'
    return _section("identity", "Sensor, bench and software", body)


def _verdict(cal: Mapping[str, Any]) -> str:
    gates = [g for g in cal.get("gates", []) if isinstance(g, Mapping)]
    if not gates:
        return ""
    failed = [g for g in gates if g.get("passed") is not True]
    if failed:
        names = ", ".join(_e(g.get("name", "?")) for g in failed)
        return (
            f'<p class="verdict fail">{len(failed)} of {len(gates)} quality gates FAILED: '
            f'{names}. See <a href="#gates">Quality gates</a>.</p>'
        )
    return f'<p class="verdict pass">All {len(gates)} quality gates passed.</p>'


def _table1_section(cal: Mapping[str, Any]) -> str:
    rows = [r for r in cal.get("table", []) if isinstance(r, Mapping)]
    if not rows:
        return ""
    body = _table(
        ["Performance", "Before calibration", "After calibration"],
        ([_e(r.get("quantity", "")), _num(r.get("before")), _num(r.get("after"))] for r in rows),
        "table1",
    )
    return _section("table1", "Before and after calibration (paper Table 1)", body)


def _model_section(cal: Mapping[str, Any], plots: list[Plot]) -> str:
    from app.plots import display_unit_v, pretty_unit

    a = _array(cal.get("transfer_matrix_t_per_v"), (3, 3))
    o = _array(cal.get("offset_v"), (3,))
    s = _array(cal.get("sensitivity_v_per_t"), (3,))
    s_sigma = _array(_dig(cal, "uncertainty", "sensitivity_v_per_t"), (3,))
    o_sigma = _array(_dig(cal, "uncertainty", "offset_v"), (3,))
    blocks = ["<h3>Transfer matrix A (T/V)</h3>" + _matrix(a, _LAB, _OUTPUTS, "+.6e")]
    if o is not None:
        scale, unit = display_unit_v(o)
        rows = [
            [
                f"<th>{_OUTPUTS[i]}</th>",
                _pm(
                    o[i] * scale,
                    None if o_sigma is None else o_sigma[i] * scale,
                    "+.4f",
                    pretty_unit(unit),
                ),
            ]
            for i in range(3)
        ]
        head = "offset (1σ)" if o_sigma is not None else "offset"
        blocks.append("<h3>Offset o</h3>" + _table(["", head], rows, "matrix"))
    if s is not None:
        rows = [
            [
                f"<th>{_OUTPUTS[i]}</th>",
                _pm(s[i], None if s_sigma is None else s_sigma[i], ".2f", "V/T"),
            ]
            for i in range(3)
        ]
        head = "S (1σ)" if s_sigma is not None else "S"
        blocks.append(
            "<h3>Sensitivities S<sub>i</sub> = |row i of M|</h3>"
            + _table(["", head], rows, "matrix")
        )
    facts = []
    if _as_float(cal.get("condition_number")) is not None:
        facts.append(f"condition number of M: {_num(cal['condition_number'], '.4g')}")
    source = _dig(cal, "uncertainty", "source")
    if source is not None:
        facts.append(f"1σ from: {_e(source)}")
    body = (
        '<p class="equation">B = A (V − o)</p>'
        "<p>B: the field in tesla, lab frame (the coil's x, y, z axes); V: the three raw outputs "
        "in volts; o: the offsets in volts; A = M<sup>−1</sup> in T/V. Row j of A gives lab "
        "component j, column i weighs output i (paper eq. 1).</p>"
        + '<div class="side">'
        + "".join(f"<div>{b}</div>" for b in blocks)
        + "</div>"
        + (f"<p>{_sentence(facts)}</p>" if facts else "")
        + _figures_html(plots)
    )
    return _section("model", "Calibration model", body)


def _geometry_section(cal: Mapping[str, Any]) -> str:
    direction = _array(cal.get("direction_deg"), (3, 3))
    angles = cal.get("axis_angles_deg")
    if direction is None and not isinstance(angles, Mapping):
        return ""
    body = (
        "<p>Row i holds the angles of sensing direction n<sub>i</sub> against the lab x, y and z "
        "axes (paper eq. 5-6): n<sub>i</sub> = (cos α<sub>i</sub>, cos β<sub>i</sub>, "
        "cos γ<sub>i</sub>).</p>"
        "<h3>Direction angles (deg)</h3>"
        + _matrix(
            direction,
            ("n<sub>1</sub>", "n<sub>2</sub>", "n<sub>3</sub>"),
            ("α (x)", "β (y)", "γ (z)"),
            ".3f",
        )
    )
    if isinstance(angles, Mapping):
        sigma = _dig(cal, "uncertainty", "axis_angles_deg") or {}
        body += "<h3>Angles between the sensing axes</h3>" + _table(
            ["", "angle (1σ)", "deviation from 90°"],
            (
                [
                    f"<th>{label}</th>",
                    _pm(angles.get(key), _dig(sigma, key), ".4f", "°"),
                    _num(_deviation(angles.get(key)), "+.4f", "°"),
                ]
                for key, label in _THETAS
            ),
            "matrix",
        )
    non = cal.get("nonorthogonality_deg")
    if isinstance(non, Mapping):
        body += "<h3>Non-orthogonality, max |θ − 90°|</h3>" + _table(
            ["before calibration", "after calibration"],
            [[_num(non.get("before"), ".4f", "°"), _num(non.get("after"), ".4f", "°")]],
            "matrix",
        )
    return _section("geometry", "Sensing directions and orthogonality", body)


def _deviation(theta: object) -> float | None:
    x = _as_float(theta)
    return None if x is None else x - 90.0


def _paper_section(cal: Mapping[str, Any]) -> str:
    paper = cal.get("paper_method")
    if not isinstance(paper, Mapping):
        return ""
    method = _e(cal.get("method", "chosen method"))
    ours = cal.get("axis_angles_deg") if isinstance(cal.get("axis_angles_deg"), Mapping) else {}
    theirs = (
        paper.get("axis_angles_deg") if isinstance(paper.get("axis_angles_deg"), Mapping) else {}
    )
    rows = []
    for key, label in _THETAS:
        a, b = _as_float(ours.get(key)), _as_float(theirs.get(key))
        diff = None if a is None or b is None else b - a
        rows.append(
            [
                f"<th>{label}</th>",
                _num(ours.get(key), ".4f", "°"),
                _num(theirs.get(key), ".4f", "°"),
                _num(diff, "+.4f", "°"),
            ]
        )
    body = (
        "<p>The paper's three-field method, A = B<sub>ref</sub> V<sub>cal</sub><sup>−1</sup> "
        f"(eq. 2-4), on the same reference data, beside the chosen solver ({method}).</p>"
        + _table(["", method, "paper three-field", "paper − chosen"], rows, "matrix")
    )
    a_ours = _array(cal.get("transfer_matrix_t_per_v"), (3, 3))
    a_paper = _array(paper.get("transfer_matrix_t_per_v"), (3, 3))
    body += (
        '<div class="side"><div><h3>A, '
        + method
        + " (T/V)</h3>"
        + _matrix(a_ours, _LAB, _OUTPUTS, "+.6e")
        + "</div><div><h3>A, paper three-field (T/V)</h3>"
        + _matrix(a_paper, _LAB, _OUTPUTS, "+.6e")
        + "</div></div>"
    )
    return _section("paper", "Paper's three-field method beside the chosen method", body)


def _sweep_section(cal: Mapping[str, Any], plots: list[Plot]) -> str:
    sweep = cal.get("sweep")
    if not isinstance(sweep, Mapping) and not plots:
        return ""
    body = ""
    if isinstance(sweep, Mapping):
        axes = sweep.get("axes") if isinstance(sweep.get("axes"), list) else ["x", "y", "z"]
        ranges = sweep.get("linear_range_t")
        saturated = sweep.get("saturated")
        rows = []
        for i, axis in enumerate(axes):
            out = {"x": 0, "y": 1, "z": 2}.get(str(axis))
            head = _e(axis) + ("" if out is None else f" ({_OUTPUTS[out]})")
            rows.append(
                [
                    f"<th>{head}</th>",
                    _num(_at(sweep.get("sensitivity_v_per_t"), i), ".2f", "V/T"),
                    _one_minus(_at(sweep.get("r_squared"), i)),
                    _num(_at(sweep.get("nonlinearity_pct"), i), ".4f", "%"),
                    _range(_at(ranges, i)),
                    _num(_at(saturated, i)),
                ]
            )
        head = ["axis", "sensitivity", "1 − R²", "nonlinearity", "linear range", "saturated"]
        if ranges is None:
            head, rows = head[:4], [r[:4] for r in rows]
        body += (
            f"<p>Sine sweep at {_num(sweep.get('frequency_hz'), '.4g', 'Hz')} along each coil axis "
            "in turn; the sensitivity is the slope of the output belonging to the swept axis in "
            "its linear range (negative: that sensing direction points against the lab axis). "
            "The nonlinearity is the largest deviation from the line in % of full scale.</p>"
            + _table(head, rows, "matrix")
        )
    body += _figures_html(plots)
    return _section("sweep", "Sensitivity sweep", body)


def _one_minus(r_squared: object) -> str:
    """Return 1 - R^2 in scientific notation: R^2 itself reads 1.000000 for a good line."""
    x = _as_float(r_squared)
    return _num(r_squared) if x is None else _num(1.0 - x, ".2e")


def _range(value: object) -> str:
    """Return a (low, high) field range in tesla as text in the unit display_unit picks."""
    arr = _array(value, (2,))
    if arr is None:
        return _num(value)
    from app.plots import display_unit, pretty_unit

    scale, unit = display_unit(arr)
    return f"{_num(arr[0] * scale, '.4g')} to {_num(arr[1] * scale, '.4g', pretty_unit(unit))}"


def _at(values: object, i: int) -> object:
    return values[i] if isinstance(values, list | tuple) and len(values) > i else None


def _pt(value: object) -> str:
    x = _as_float(value)
    return _num(value) if x is None else _num(x * 1e12, ".1f", "pT/√Hz")


def _noise_section(cal: Mapping[str, Any], plots: list[Plot]) -> str:
    noise = cal.get("noise")
    if not isinstance(noise, Mapping) and not plots:
        return ""
    body = ""
    if isinstance(noise, Mapping):
        columns = [("0.1 Hz", "density_t_per_rthz_at_0p1hz"), ("1 Hz", "density_t_per_rthz_at_1hz")]
        if noise.get("density_t_per_rthz_at_10hz") is not None:
            columns.append(("10 Hz", "density_t_per_rthz_at_10hz"))
        facts = [f"coils off, {_num(noise.get('capture_s'), '.4g', 's')} record"]
        if "averages" in noise:
            facts.append(f"{_num(noise['averages'], '.0f')} Welch averages")
        for key, what in (
            ("relative_sigma_at_1hz", "relative 1σ of the density at 1 Hz"),
            ("relative_uncertainty", "relative 1σ of each density"),
        ):
            rel = _as_float(noise.get(key))
            if rel is not None:
                facts.append(f"{what} {_num(100 * rel, '.1f')} %")
                break
        body += f"<p>{_sentence(facts)}</p>" + _table(
            ["output", *(f"at {label}" for label, _ in columns)],
            (
                [f"<th>{_OUTPUTS[i]}</th>", *(_pt(_at(noise.get(key), i)) for _, key in columns)]
                for i in range(3)
            ),
            "matrix",
        )
    body += _figures_html(plots)
    return _section("noise", "Noise", body)


def _azimuth_section(cal: Mapping[str, Any], plots: list[Plot]) -> str:
    az = cal.get("azimuth")
    if not isinstance(az, Mapping) and not plots:
        return ""
    body = ""
    if isinstance(az, Mapping):
        heading = (
            az.get("heading_error_deg") if isinstance(az.get("heading_error_deg"), Mapping) else {}
        )
        mag = (
            az.get("field_magnitude_t") if isinstance(az.get("field_magnitude_t"), Mapping) else {}
        )
        body += (
            f"<p>The sensor turned about the lab +z axis in the Earth's field in steps of "
            f"{_num(az.get('step_deg'), '.4g', '°')}. Before: offsets removed and each output "
            "divided by its sweep sensitivity; after: B = A (V − o). The heading error is the "
            "largest deviation of the heading change from the stage rotation, mounting offset "
            "removed.</p>"
            + _table(
                ["", "before calibration", "after calibration"],
                [
                    [
                        "<th>heading error, max</th>",
                        _num(heading.get("before"), ".3f", "°"),
                        _num(heading.get("after"), ".3f", "°"),
                    ],
                    [
                        "<th>|B| over the turn</th>",
                        _mean_std(mag, "before"),
                        _mean_std(mag, "after"),
                    ],
                ],
                "matrix",
            )
        )
    body += _figures_html(plots)
    return _section("azimuth", "Azimuth response in the Earth's field (paper Fig. 3)", body)


def _mean_std(mag: Mapping[str, Any], which: str) -> str:
    """Return "mean X, std Y" of |B| (either may be absent) in the units display_unit picks."""
    parts = []
    if f"{which}_mean" in mag:
        parts.append("mean " + _tesla(mag[f"{which}_mean"], 5))
    if f"{which}_std" in mag:
        parts.append("std " + _tesla(mag[f"{which}_std"]))
    return ", ".join(parts) or "—"


def _gates_section(cal: Mapping[str, Any]) -> str:
    gates = [g for g in cal.get("gates", []) if isinstance(g, Mapping)]
    if not gates:
        return ""
    rows = []
    for g in gates:
        ok = g.get("passed") is True
        badge = '<span class="pass">PASS</span>' if ok else '<span class="fail">FAIL</span>'
        rows.append(
            [
                _e(g.get("name", "")),
                badge,
                _num(g.get("value"), ".4g"),
                _num(g.get("limit"), ".4g"),
                _e(g.get("reason", "")),
            ]
        )
    return _section(
        "gates",
        "Quality gates",
        _table(["gate", "result", "value", "limit", "reason"], rows, "gates"),
    )


_CSS = """
body { font-family: "DejaVu Sans", "Segoe UI", Helvetica, Arial, sans-serif; color: #1a1a1a;
       max-width: 1180px; margin: 24px auto; padding: 0 16px; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.1em; }
h2 { font-size: 1.25em; border-bottom: 2px solid #0060b0; padding-bottom: 2px; margin-top: 1.6em; }
h3 { font-size: 1.0em; margin: 1em 0 0.3em; }
.subtitle { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.3em 0 0.8em; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #c8c8c8; padding: 3px 9px; text-align: left; vertical-align: top; }
thead th { background: #eef3f8; }
table.matrix td { text-align: right; font-family: "DejaVu Sans Mono", Consolas, monospace; }
table.keyvalue thead { display: none; }
table.compact { font-size: 0.85em; }
table.gates td:nth-child(3), table.gates td:nth-child(4) { text-align: right; }
.equation { font-size: 1.3em; font-family: "DejaVu Serif", Georgia, serif; margin: 0.4em 0; }
.pass { color: #00703c; font-weight: bold; }
.fail { color: #b00020; font-weight: bold; }
.verdict { padding: 6px 10px; border-radius: 4px; display: inline-block; }
.verdict.pass { background: #e3f4ea; } .verdict.fail { background: #fbe4e7; }
.simulated { background: #fff4d6; border: 1px solid #d98200; padding: 6px 10px; }
.missing { color: #b00020; }
.plots { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; } figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #444; }
.side { display: flex; flex-wrap: wrap; gap: 24px; }
footer { margin-top: 2em; font-size: 0.8em; color: #666; }
@page { size: A4; margin: 12mm; }
@media print { body { max-width: none; margin: 0; font-size: 10pt; }
               table, figure, .verdict, .simulated { break-inside: avoid; }
               h2, h3 { break-after: avoid; } }
"""


def render_report(
    calibration: Mapping[str, Any], figures: Figures | None, plots: dict[str, list[Plot]] | None
) -> str:
    """Return the report as one HTML document (``plots`` from ``report_plots``, or None)."""
    check_calibration(calibration, "calibration")
    cal = calibration
    plots = plots or {}
    sensor = _e(cal.get("sensor_id", "unnamed sensor"))
    created = _e(cal.get("created", "date not recorded"))
    banner = (
        '<p class="simulated">Simulated bench: these numbers come from the virtual bench, not '
        "from a physical sensor.</p>"
        if _is_simulated(cal)
        else ""
    )
    parts = [
        _identity_section(cal),
        _table1_section(cal),
        _model_section(cal, plots.get("model", [])),
        _geometry_section(cal),
        _paper_section(cal),
        _sweep_section(cal, plots.get("sweep", [])),
        _noise_section(cal, plots.get("noise", [])),
        _azimuth_section(cal, plots.get("azimuth", [])),
        _gates_section(cal),
    ]
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        f"<title>Calibration certificate: {sensor} ({created})</title>"
        f"<style>{_CSS}</style></head><body>"
        f"<header><h1>Calibration certificate: {sensor}</h1>"
        f'<p class="subtitle">Tri-axis fluxgate magnetometer, calibrated {created} with fluxcal '
        f"{_e(cal.get('software_version', ''))}</p>{banner}{_verdict(cal)}</header>"
        + "".join(p for p in parts if p)
        + "<footer>Model and conventions: B = A (V − o), A = M<sup>−1</sup>, rows of M are "
        "S<sub>i</sub> n<sub>i</sub>; SI units in calibration.json; method after Trinh, Jeng, "
        "Lu and Luong, “Orthogonality Correction for Concentric Tri-axis Fluxgate "
        "Magnetometer”.</footer></body></html>\n"
    )


def write_report(calibration: dict[str, Any], figures: Figures | None, path: Path) -> None:
    """Write the self-contained report.html of ``calibration`` (and its ``figures``) to ``path``.

    Raises ConfigError for a calibration without a valid schema, transfer matrix and offset.
    Call it on the GUI thread when a QApplication runs; without one it makes its own.
    """
    check_calibration(calibration, "calibration")
    html_text = render_report(calibration, figures, report_plots(calibration, figures))
    Path(path).write_text(html_text, encoding="utf-8")
