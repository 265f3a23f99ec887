"""The plot builders: data on every plot, labelled axes with units, legends, both themes."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
import pytest
from pyqtgraph.Qt import QtGui

from app import plots
from app.procedure.figures import Figures
from calibration.heading import analyze_azimuth
from tests.app.fixtures_results import make_results

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "plots"


@pytest.fixture(scope="module")
def results() -> tuple[dict[str, Any], Figures]:
    return make_results()


@pytest.fixture
def view(qtbot: Any) -> pg.GraphicsLayoutWidget:
    widget = pg.GraphicsLayoutWidget()
    widget.resize(640, 420)
    qtbot.addWidget(widget)
    return widget


def _label(plot: pg.PlotItem, side: str) -> str:
    return str(plot.getAxis(side).labelText)


def _assert_labelled(plot: pg.PlotItem, x_unit: str, y_unit: str) -> None:
    """Both axes carry a label ending in '(unit)', and the plot has a title."""
    assert _label(plot, "bottom").endswith(f"({x_unit})"), _label(plot, "bottom")
    assert _label(plot, "left").endswith(f"({y_unit})"), _label(plot, "left")
    assert plot.titleLabel.text.strip()


def _curves(plot: pg.PlotItem) -> list[pg.PlotDataItem]:
    """Return the data items that carry data (guide circles included)."""
    return [i for i in plot.listDataItems() if i.getData()[0] is not None]


def _legend_names(plot: pg.PlotItem) -> list[str]:
    legend = plot.legend
    below = getattr(plot, "_fluxcal_legend_below", None)
    items = (legend.items if legend is not None else []) + (below.items if below else [])
    return [label.text for _, label in items]


def _save(widget: pg.GraphicsLayoutWidget, name: str) -> QtGui.QImage:
    """Grab the widget into tests/artifacts/plots/NAME.png (for a person to look at)."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    image = widget.grab().toImage()
    image.save(str(ARTIFACTS / f"{name}.png"))
    return image


def _ink_fraction(image: QtGui.QImage, background: str) -> float:
    """Return the fraction of pixels that differ from the background colour."""
    ptr = image.convertToFormat(QtGui.QImage.Format.Format_RGB32).constBits()
    arr = np.frombuffer(ptr, dtype=np.uint8).reshape(image.height(), image.width(), 4)[..., :3]
    bg = QtGui.QColor(background)
    ref = np.array([bg.blue(), bg.green(), bg.red()])  # RGB32 is BGRA in memory
    return float(np.mean(np.any(arr != ref, axis=-1)))


# ---------------------------------------------------------------------------------- units
@pytest.mark.parametrize(
    ("values", "scale", "unit"),
    [
        (30e-9, 1e9, "nT"),
        (50e-6, 1e6, "uT"),
        ([-48e-6, 12e-6], 1e6, "uT"),
        (999e-9, 1e9, "nT"),
        (1e-6, 1e6, "uT"),
        (36e-12, 1e12, "pT"),
        ([0.0, np.nan, -2e-9], 1e9, "nT"),
        ([], 1e6, "uT"),
        (0.0, 1e6, "uT"),
    ],
)
def test_display_unit_picks_the_unit_of_the_largest_magnitude(
    values: Any, scale: float, unit: str
) -> None:
    assert plots.display_unit(values) == (scale, unit)


@pytest.mark.parametrize(
    ("values", "unit"),
    [(0.25, "mV"), (1.5, "V"), (-3e-4, "uV"), ([2e-3, -0.05], "mV"), (4e-7, "nV")],
)
def test_display_unit_v(values: Any, unit: str) -> None:
    assert plots.display_unit_v(values)[1] == unit


def test_pretty_unit_and_unknown_theme() -> None:
    assert plots.pretty_unit("uT") == "µT"
    assert plots.pretty_unit("nT") == "nT"
    with pytest.raises(ValueError, match="theme"):
        plots.palette("sepia")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------- sweep
def test_sweep_has_data_fits_linear_range_and_labels(view: Any, results: Any) -> None:
    _, figures = results
    curve = figures.sweep[0]
    plot = view.addPlot()
    plots.plot_sweep(plot, curve, "light")
    items = _curves(plot)
    data = [i for i in items if i.opts["symbol"] is not None]
    fits = [i for i in items if i.opts["symbol"] is None]
    assert len(data) == 3 and len(fits) == 3
    x, y = data[0].getData()
    np.testing.assert_allclose(x, curve.field_t * 1e6)  # shown in uT
    np.testing.assert_allclose(y, curve.output_v[0] * 1e3)  # shown in mV
    # the fits span exactly the linear range, +/-120 uT
    np.testing.assert_allclose(fits[0].getData()[0], [-120.0, 120.0])
    regions = [i for i in plot.items if isinstance(i, pg.LinearRegionItem)]
    assert len(regions) == 1
    np.testing.assert_allclose(regions[0].getRegion(), (-120.0, 120.0))
    _assert_labelled(plot, "µT", "mV")
    assert "±120 µT" in plot.titleLabel.text
    names = _legend_names(plot)
    assert len(names) == 4 and "least-squares fit" in names
    assert any("−2033.9 V/T" in n for n in names), names
    image = _save(view, "sweep_x_light")
    assert _ink_fraction(image, plots.palette("light").background) > 0.05


def test_sweep_without_a_usable_linear_range_draws_no_region(view: Any, results: Any) -> None:
    _, figures = results
    curve = figures.sweep[1]
    curve = type(curve)(**{**curve.__dict__, "linear_range_t": float("nan")})
    plot = view.addPlot()
    plots.plot_sweep(plot, curve, "dark")
    assert not [i for i in plot.items if isinstance(i, pg.LinearRegionItem)]
    assert "linear range" not in plot.titleLabel.text
    assert len(_curves(plot)) == 6


def test_sweep_layout_makes_one_plot_per_axis(view: Any, results: Any) -> None:
    _, figures = results
    made = plots.build_sweep_layout(view.ci, figures.sweep, "dark")
    assert [p.getAxis("bottom").labelText for p in made] == [
        f"applied field B<sub>{a}</sub> (µT)" for a in "xyz"
    ]
    view.resize(1500, 420)
    _save(view, "sweep_layout_dark")


# ---------------------------------------------------------------------------------- noise
def test_noise_is_log_log_in_pt_with_the_1hz_marker(view: Any, results: Any) -> None:
    calibration, figures = results
    plot = view.addPlot()
    at_1hz = calibration["noise"]["density_t_per_rthz_at_1hz"]
    plots.plot_noise(plot, figures.noise, "light", at_1hz)
    assert plot.getAxis("bottom").logMode and plot.getAxis("left").logMode
    items = _curves(plot)
    spectra = [i for i in items if i.opts["symbol"] is None]
    markers = [i for i in items if i.opts["symbol"] is not None]
    assert len(spectra) == 3 and len(markers) == 3
    f, d = spectra[0].getOriginalDataset()
    assert f[0] > 0  # the 0 Hz bin is dropped on a log axis
    np.testing.assert_allclose(d, figures.noise.density_t_per_rthz[0, 1:] * 1e12)
    for i, marker in enumerate(markers):
        fx, dy = marker.getOriginalDataset()
        assert fx[0] == 1.0
        assert dy[0] == pytest.approx(at_1hz[i] * 1e12)
    lines = [i for i in plot.items if isinstance(i, pg.InfiniteLine)]
    assert [line.value() for line in lines] == [0.0]  # log10(1 Hz)
    _assert_labelled(plot, "Hz", "pT/√Hz")
    names = _legend_names(plot)
    assert len(names) == 3
    assert f"{at_1hz[0] * 1e12:.1f} pT/√Hz at 1 Hz" in names[0]
    view.resize(900, 420)
    image = _save(view, "noise_light")
    assert _ink_fraction(image, "#ffffff") > 0.05


def test_noise_density_at_1hz_defaults_to_the_band_mean(view: Any, results: Any) -> None:
    calibration, figures = results
    expected = np.asarray(calibration["noise"]["density_t_per_rthz_at_1hz"])
    np.testing.assert_allclose(plots.density_near(figures.noise, 1.0), expected)
    plot = view.addPlot()
    plots.plot_noise(plot, figures.noise, "dark")
    marker = next(i for i in _curves(plot) if i.opts["symbol"] is not None)
    assert marker.getOriginalDataset()[1][0] == pytest.approx(expected[0] * 1e12)
    _save(view, "noise_dark")


def test_log_ticks_label_few_mantissas_over_wide_spans() -> None:
    def labelled(lo: float, hi: float) -> set[str]:
        major = plots._log_ticks(lo, hi)[0]
        return {s for p, s in major if lo <= p <= hi}

    assert labelled(np.log10(0.05), np.log10(50)) == {
        "0.05", "0.1", "0.2", "0.5", "1", "2", "5", "10", "20", "50"
    }  # fmt: skip
    assert labelled(np.log10(20), np.log10(150)) == {"20", "30", "50", "100"}
    assert labelled(-3, 3) == {"0.001", "0.01", "0.1", "1", "10", "100", "1000"}


# -------------------------------------------------------------------------------- azimuth
def test_azimuth_outputs_against_angle(view: Any, results: Any) -> None:
    _, figures = results
    az = figures.azimuth
    plot = view.addPlot()
    plots.plot_azimuth_outputs(plot, az, "light")
    items = _curves(plot)
    assert len(items) == 3
    for i, item in enumerate(items):
        x, y = item.getData()
        np.testing.assert_allclose(x, az.angle_deg)
        np.testing.assert_allclose(y, az.output_v[i] * 1e3)
    _assert_labelled(plot, "deg", "mV")
    assert len(_legend_names(plot)) == 3
    ticks = plot.getAxis("bottom")._tickLevels[0]
    assert [t[1] for t in ticks] == ["0°", "90°", "180°", "270°", "360°"]
    x0, x1 = plot.viewRange()[0]
    assert x0 < 0 and x1 > 360  # both end labels have room
    _save(view, "azimuth_a_light")


def _assert_centred_equal_aspect(plot: pg.PlotItem, view: Any) -> None:
    view.show()  # the aspect lock applies once the view has a size
    (x0, x1), (y0, y1) = plot.viewRange()
    assert abs(x0 + x1) < 1e-9 * (x1 - x0) and abs(y0 + y1) < 1e-9 * (y1 - y0)
    vb = plot.getViewBox()
    px_per_x = vb.width() / (x1 - x0)
    px_per_y = vb.height() / (y1 - y0)
    assert px_per_x == pytest.approx(px_per_y, rel=1e-3)


def test_raw_polar_is_centred_with_equal_aspect(view: Any, results: Any) -> None:
    _, figures = results
    az = figures.azimuth
    plot = view.addPlot()
    plots.plot_azimuth_outputs_polar(plot, az, "light")
    items = _curves(plot)
    data = [i for i in items if i.opts["symbol"] is not None]
    guides = [i for i in items if i.opts["symbol"] is None]
    assert len(data) == 1 and len(guides) >= 2
    x, y = data[0].getData()
    np.testing.assert_allclose(x[:-1], az.output_v[0] * 1e3)  # closed: first point repeated
    np.testing.assert_allclose(y[:-1], az.output_v[1] * 1e3)
    radius = np.hypot(*az.output_v[:2]).max() * 1e3
    outer = max(np.hypot(*g.getData()).max() for g in guides)
    assert radius <= outer < 2 * radius
    _assert_labelled(plot, "mV", "mV")
    _assert_centred_equal_aspect(plot, view)
    _save(view, "azimuth_b_light")


def test_calibrated_field_against_angle_has_components_and_magnitude(
    view: Any, results: Any
) -> None:
    calibration, figures = results
    az = figures.azimuth
    plot = view.addPlot()
    plots.plot_azimuth_field(plot, az, "dark")
    items = _curves(plot)
    assert len(items) == 4
    magnitude = items[3].getData()[1]
    mean_t = calibration["azimuth"]["field_magnitude_t"]["after_mean"]
    np.testing.assert_allclose(magnitude.mean(), mean_t * 1e6, rtol=1e-9)
    _assert_labelled(plot, "deg", "µT")
    assert _legend_names(plot) == ["B<sub>x</sub>", "B<sub>y</sub>", "B<sub>z</sub>", "|B|"]
    _save(view, "azimuth_c_dark")


def test_calibrated_polar_shows_after_and_before_with_a_legend(view: Any, results: Any) -> None:
    _, figures = results
    az = figures.azimuth
    plot = view.addPlot()
    plots.plot_azimuth_field_polar(plot, az, "light")
    data = [i for i in _curves(plot) if i.name()]
    assert [i.name() for i in data] == ["after: A (V − o)", "before: (V − o) / S"]
    np.testing.assert_allclose(data[0].getData()[0][:-1], az.field_after_t[0] * 1e6)
    assert len(_legend_names(plot)) == 2
    _assert_labelled(plot, "µT", "µT")
    _assert_centred_equal_aspect(plot, view)
    view.resize(480, 480)
    image = _save(view, "azimuth_d_light")
    assert _ink_fraction(image, "#ffffff") > 0.03
    plots.plot_azimuth_field_polar(plot, az, "light", show_before=False)
    assert [i.name() for i in _curves(plot) if i.name()] == ["after: A (V − o)"]
    assert getattr(plot, "_fluxcal_legend_below", None) is None  # one curve: no legend


def test_heading_deviation_follows_the_calibration_convention(results: Any) -> None:
    calibration, figures = results
    az = figures.azimuth
    truth = analyze_azimuth(az.angle_deg, az.field_before_t, az.field_after_t)
    np.testing.assert_allclose(
        plots.heading_deviation_deg(az.heading_after_deg, az.angle_deg),
        truth.heading_deviation_after_deg,
        atol=1e-9,
    )
    before = plots.heading_deviation_deg(az.heading_before_deg, az.angle_deg)
    assert np.max(np.abs(before)) == pytest.approx(
        calibration["azimuth"]["heading_error_deg"]["before"]
    )


def test_heading_error_plot(view: Any, results: Any) -> None:
    calibration, figures = results
    plot = view.addPlot()
    plots.plot_heading_error(plot, figures.azimuth, "light")
    assert len(_curves(plot)) == 2
    _assert_labelled(plot, "deg", "deg")
    before = calibration["azimuth"]["heading_error_deg"]["before"]
    assert _legend_names(plot)[0] == f"before: max {before:.3g}°"
    _save(view, "heading_error_light")


def test_azimuth_layout_is_the_papers_figure_3(view: Any, results: Any) -> None:
    _, figures = results
    made = plots.build_azimuth_layout(view.ci, figures.azimuth, "dark")
    titles = [p.titleLabel.text[:3] for p in made]
    assert titles == ["(a)", "(b)", "(c)", "(d)"]
    view.resize(1200, 900)
    image = _save(view, "azimuth_layout_dark")
    assert _ink_fraction(image, plots.palette("dark").background) > 0.05


def test_reference_residuals(view: Any, results: Any) -> None:
    _, figures = results
    plot = view.addPlot()
    plots.plot_reference_residuals(plot, figures.reference, "dark")
    items = _curves(plot)
    assert len(items) == 3
    np.testing.assert_allclose(items[0].getData()[1], figures.reference.residual_v[0] * 1e6)
    assert _label(plot, "left").endswith("(µV)")
    _save(view, "reference_residuals_dark")


def test_sub_microvolt_residuals_get_nanovolts_and_no_extra_axis_scaling(
    view: Any, results: Any
) -> None:
    """A good fit on the simulated bench leaves residuals of a few 100 nV."""
    _, figures = results
    reference = copy.deepcopy(figures.reference)
    reference.residual_v *= 0.1  # 1.5 uV -> 150 nV
    plot = view.addPlot()
    plots.plot_reference_residuals(plot, reference, "light")
    view.show()
    assert _label(plot, "left").endswith("(nV)")
    axis = plot.getAxis("left")
    assert not axis.autoSIPrefix and axis.autoSIPrefixScale == 1.0
    assert "x0.001" not in axis.labelString()
    assert _label(plot, "bottom") == "reference state"  # categories: no unit
    ticks = [t[1] for t in plot.getAxis("bottom")._tickLevels[0]]
    assert ticks == figures.reference.labels


# ------------------------------------------------------------------------------- themes, reuse
def test_dark_and_light_themes_colour_the_axes(view: Any, results: Any) -> None:
    _, figures = results
    for theme in ("light", "dark"):
        plot = view.addPlot()
        plots.plot_sweep(plot, figures.sweep[2], theme)
        fg = QtGui.QColor(plots.palette(theme).foreground)
        assert plot.getAxis("left").textPen().color() == fg
        assert plot.titleLabel.opts["color"] == plots.palette(theme).foreground
    assert plots.palette("light").axes != plots.palette("dark").axes


def test_a_plot_item_can_be_reused_for_another_plot(view: Any, results: Any) -> None:
    """The GUI redraws the same PlotItems for each new result: nothing may linger."""
    _, figures = results
    plot = view.addPlot()
    plots.plot_noise(plot, figures.noise, "dark")
    plots.plot_azimuth_field_polar(plot, figures.azimuth, "dark")
    plots.plot_sweep(plot, figures.sweep[0], "dark")
    assert not plot.getAxis("bottom").logMode
    assert not plot.getViewBox().state["aspectLocked"]
    assert getattr(plot, "_fluxcal_legend_below", None) is None
    assert len(_legend_names(plot)) == 4
    assert not [i for i in plot.items if isinstance(i, pg.InfiniteLine)]
    plots.plot_sweep(plot, figures.sweep[0], "dark")
    assert len(_curves(plot)) == 6 and len(_legend_names(plot)) == 4
