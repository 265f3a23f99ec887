"""The report: every section of a full calibration, none of a step that did not run, embedded
PNGs that decode, escaping of everything that came from a file."""

from __future__ import annotations

import base64
import copy
import html
import os
import re
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pyqtgraph.Qt import QtGui

from app import report
from app.procedure.figures import Figures
from instruments.errors import ConfigError
from tests.app.fixtures_results import make_results

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "report"
SECTIONS = (
    "identity",
    "table1",
    "model",
    "geometry",
    "paper",
    "sweep",
    "noise",
    "azimuth",
    "gates",
)
HOSTILE = "<script>alert(1)</script> \"quoted\" 'single' & <b>bold</b>"
IMG = re.compile(
    r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)" width="(\d+)" height="(\d+)" '
    r'alt="[^"]*" data-plot="([^"]*)">'
)


def _pngs(html_text: str) -> dict[str, tuple[bytes, int, int]]:
    """Return {plot name: (PNG bytes, declared width, declared height)} of the embedded images."""
    return {m[4]: (base64.b64decode(m[1]), int(m[2]), int(m[3])) for m in IMG.finditer(html_text)}


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _sections(html_text: str) -> list[str]:
    return re.findall(r'<section id="([a-z0-9]+)">', html_text)


@pytest.fixture(scope="module")
def full(qapp: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str]:
    """A full calibration's report, written once for the module (rendering takes a second)."""
    calibration, figures = make_results(failing_gate=True)
    path = tmp_path_factory.mktemp("report") / "report.html"
    report.write_report(calibration, figures, path)
    text = path.read_text(encoding="utf-8")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "report_full.html").write_text(text, encoding="utf-8")
    for name, (png, _, _) in _pngs(text).items():
        (ARTIFACTS / f"{name}.png").write_bytes(png)
    return calibration, text


def test_a_full_calibration_has_every_section_in_order(full: Any) -> None:
    _, text = full
    assert _sections(text) == list(SECTIONS)
    assert text.startswith("<!DOCTYPE html>")
    assert "<title>Calibration certificate: FG3D-0042 (2019-05-10T09:30:00+00:00)</title>" in text


def test_the_report_states_model_matrix_offsets_and_units(full: Any) -> None:
    calibration, text = full
    assert '<p class="equation">B = A (V − o)</p>' in text
    assert "Transfer matrix A (T/V)" in text
    a = np.asarray(calibration["transfer_matrix_t_per_v"])
    for value in a.ravel():
        assert f"{value:+.6e}".replace("-", "−") in text
    assert "+1.5000 ± " not in text  # no offset sigma in this calibration
    assert "+1.5000 mV" in text and "−0.8000 mV" in text
    assert "2034.90 ± 0.21 V/T" in text


def test_the_report_shows_angles_with_sigma_and_nonorthogonality(full: Any) -> None:
    calibration, text = full
    theta = calibration["axis_angles_deg"]
    sigma = calibration["uncertainty"]["axis_angles_deg"]
    for key in ("theta12", "theta23", "theta31"):
        assert f"{theta[key]:.4f} ± {sigma[key]:.4f}°" in text
    non = calibration["nonorthogonality_deg"]
    assert f"{non['before']:.4f}°" in text and f"{non['after']:.4f}°" in text
    assert "178.228" in text  # alpha_1 of the paper's sensor, 178.2 deg printed


def test_table1_paper_method_and_gates(full: Any) -> None:
    calibration, text = full
    for row in calibration["table"]:
        assert f"<td>{html.escape(row['quantity'])}</td>" in text
    paper = calibration["paper_method"]["axis_angles_deg"]["theta12"]
    assert f"{paper:.4f}°" in text and "paper three-field" in text
    assert text.count('<span class="pass">PASS</span>') == 3
    assert text.count('<span class="fail">FAIL</span>') == 1
    assert "1 of 4 quality gates FAILED: noise at 1 Hz" in text
    assert "check the shield" in text  # the reason is shown


def test_noise_sweep_and_azimuth_numbers(full: Any) -> None:
    calibration, text = full
    d1 = calibration["noise"]["density_t_per_rthz_at_1hz"]
    for value in d1:
        assert f"{value * 1e12:.1f} pT/√Hz" in text
    for s in calibration["sweep"]["sensitivity_v_per_t"]:
        assert f"{s:.2f} V/T".replace("-", "−") in text
    heading = calibration["azimuth"]["heading_error_deg"]
    assert f"{heading['before']:.3f}°" in text and f"{heading['after']:.3f}°" in text


def test_the_simulated_bench_is_declared(full: Any) -> None:
    _, text = full
    assert "Simulated bench" in text
    assert "fluxcal virtual DAQ 0.1" in text and "daq.rate_hz" in text


def test_embedded_images_are_pngs_of_sensible_size(full: Any) -> None:
    _, text = full
    images = _pngs(text)
    assert set(images) == {
        "reference_residuals",
        "sweep_x",
        "sweep_y",
        "sweep_z",
        "noise_spectrum",
        "azimuth_outputs",
        "azimuth_outputs_polar",
        "azimuth_field",
        "azimuth_field_polar",
        "heading_error",
    }
    assert text.count("<img ") == len(images)
    for name, (png, width, height) in images.items():
        assert _png_size(png) == (2 * width, 2 * height), name
        assert 400 <= width <= 1000 and 300 <= height <= 500, name
        image = QtGui.QImage.fromData(png, "PNG")
        assert not image.isNull(), name
        # a plot is mostly white paper, but an empty one has almost no ink
        ptr = image.convertToFormat(QtGui.QImage.Format.Format_RGB32).constBits()
        pixels = np.frombuffer(ptr, dtype=np.uint8).reshape(image.height(), image.width(), 4)
        ink = float(np.mean(np.any(pixels[..., :3] < 235, axis=-1)))
        assert 0.02 < ink < 0.6, (name, ink)
    assert len(text) < 3_000_000  # self-contained, yet small enough to mail


def test_sections_whose_step_did_not_run_are_left_out(qapp: Any, tmp_path: Path) -> None:
    calibration, figures = make_results(steps=("reference",))
    path = tmp_path / "report.html"
    report.write_report(calibration, figures, path)
    text = path.read_text(encoding="utf-8")
    assert _sections(text) == ["identity", "table1", "model", "geometry", "paper", "gates"]
    assert set(_pngs(text)) == {"reference_residuals"}
    for absent in ("Sensitivity sweep", "pT/√Hz", "Azimuth response", "Fig. 3"):
        assert absent not in text


def test_without_figures_the_tables_stay_and_no_image(qapp: Any, tmp_path: Path) -> None:
    calibration, _ = make_results()
    path = tmp_path / "report.html"
    report.write_report(calibration, None, path)
    text = path.read_text(encoding="utf-8")
    assert _sections(text) == list(SECTIONS)
    assert "<img" not in text


def test_only_present_keys_are_shown(qapp: Any) -> None:
    calibration, _ = make_results(steps=("reference",))
    for key in ("uncertainty", "paper_method", "bench", "identity", "method", "gates", "table"):
        del calibration[key]
    text = report.render_report(calibration, None, None)
    assert _sections(text) == ["identity", "model", "geometry"]
    assert "±" not in text and "Simulated bench" not in text and "quality gates" not in text


def test_everything_from_a_file_is_escaped(qapp: Any, tmp_path: Path) -> None:
    calibration, figures = make_results(sensor_id=HOSTILE)
    calibration["created"] = HOSTILE
    calibration["software_version"] = HOSTILE
    calibration["method"] = HOSTILE
    calibration["bench"]["name"] = HOSTILE
    calibration["bench"][HOSTILE] = HOSTILE
    calibration["identity"]["daq"] = HOSTILE
    calibration["table"][0] = {"quantity": HOSTILE, "before": HOSTILE, "after": HOSTILE}
    calibration["gates"][0].update(name=HOSTILE, value=HOSTILE, limit=HOSTILE, reason=HOSTILE)
    calibration["sweep"]["axes"] = [HOSTILE, "y", "z"]
    figures.sweep[0].axis = HOSTILE
    figures.reference.labels[0] = HOSTILE
    path = tmp_path / "report.html"
    report.write_report(calibration, figures, path)
    text = path.read_text(encoding="utf-8")
    assert "<script" not in text and "<b>bold" not in text
    assert '"quoted"' not in text and "'single'" not in text
    escaped = "&lt;script&gt;alert(1)&lt;/script&gt; &quot;quoted&quot; &#x27;single&#x27; &amp;"
    assert text.count(escaped) >= 12
    # attributes stay well formed: every image still parses with its four attributes
    assert len(_pngs(text)) == text.count("<img ") == 10
    assert f"<h1>Calibration certificate: {html.escape(HOSTILE)}</h1>" in text


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"schema": "fluxcal.calibration/0"}, "schema"),
        ({"transfer_matrix_t_per_v": [[1, 2], [3, 4]]}, "transfer_matrix_t_per_v"),
        ({"offset_v": None}, "offset_v"),
    ],
)
def test_an_invalid_calibration_raises_config_error(
    qapp: Any, tmp_path: Path, change: dict[str, Any], message: str
) -> None:
    calibration, figures = make_results(steps=("reference",))
    calibration.update(change)
    with pytest.raises(ConfigError, match=message):
        report.write_report(calibration, figures, tmp_path / "report.html")
    assert not (tmp_path / "report.html").exists()


def test_odd_values_do_not_break_the_report(qapp: Any) -> None:
    calibration, _ = make_results()
    calibration = copy.deepcopy(calibration)
    calibration["nonorthogonality_deg"]["after"] = None  # no independent data
    calibration["noise"]["density_t_per_rthz_at_1hz"] = ["nan", 3.6e-11, "inf"]
    calibration["sweep"]["r_squared"] = "not a list"
    calibration["gates"].append("not a gate")
    calibration["table"].append({"quantity": "flag", "before": True, "after": None})
    text = report.render_report(calibration, None, None)
    # "nan" and "inf" are how calibration.json writes non-finite numbers
    assert "<td>NaN pT/√Hz</td><td>36.0 pT/√Hz</td><td>∞ pT/√Hz</td>" not in text
    assert "<td>NaN pT/√Hz</td>" in text and "<td>∞ pT/√Hz</td>" in text
    assert "<td>36.0 pT/√Hz</td>" in text
    assert "<td>flag</td><td>yes</td><td>—</td>" in text
    assert "R²" in text and text.count("<td>—</td>") >= 4  # r_squared unreadable: dashes


@pytest.mark.parametrize(
    ("value", "sigma", "spec", "unit", "text"),
    [
        (2034.92131, 0.00312, ".2f", "V/T", "2034.9213 ± 0.0031 V/T"),
        (93.01104, 0.004, ".4f", "°", "93.0110 ± 0.0040°"),
        (-0.0432, 0.0726, "+.4f", "µV", "−0.043 ± 0.073 µV"),
        (1.5, 0.25, "+.4f", "mV", "+1.50 ± 0.25 mV"),
        (1234.0, 56.0, ".2f", "V/T", "1234 ± 56 V/T"),
        (2.0, None, ".3f", "V", "2.000 V"),
        (2.0, 0.0, ".3f", "V", "2.000 ± 0.000 V"),
        ("nan", 0.1, ".3f", "V", "NaN ± 0.100 V"),
    ],
)
def test_value_and_sigma_are_rounded_to_two_digits_of_sigma(
    value: object, sigma: object, spec: str, unit: str, text: str
) -> None:
    assert report._pm(value, sigma, spec, unit) == text


def test_offsets_carry_their_sigma_and_r_squared_shows_its_distance_from_1(qapp: Any) -> None:
    calibration, _ = make_results()
    calibration["uncertainty"]["offset_v"] = [1.2e-6, 0.9e-6, 1.1e-6]
    calibration["sweep"]["r_squared"] = [1 - 2.3e-9, 1 - 4.1e-9, 0.99]
    text = report.render_report(calibration, None, None)
    assert "+1.5000 ± 0.0012 mV" in text and "−0.80000 ± 0.00090 mV" in text
    assert "<td>2.30e−09</td>" in text and "<td>1.00e−02</td>" in text


def test_noise_facts_name_the_averages_and_the_relative_sigma(qapp: Any) -> None:
    calibration, _ = make_results(steps=("noise",))
    calibration["noise"].update(averages=11, relative_sigma_at_1hz=0.092)
    text = report.render_report(calibration, None, None)
    assert "Coils off, 120 s record; 11 Welch averages; relative 1σ of the density at 1 Hz" in text
    assert "9.2 %" in text


def test_a_worker_thread_gets_a_clear_error(qapp: Any, tmp_path: Path) -> None:
    calibration, figures = make_results(steps=("reference",))
    errors: list[BaseException] = []

    def work() -> None:
        try:
            report.write_report(calibration, figures, tmp_path / "report.html")
        except RuntimeError as exc:
            errors.append(exc)

    thread = threading.Thread(target=work)
    thread.start()
    thread.join(timeout=30)
    assert len(errors) == 1 and "GUI thread" in str(errors[0])


def test_without_a_qapplication_it_makes_an_offscreen_one(tmp_path: Path) -> None:
    """The CLI case: no QApplication, no display, nothing set QT_QPA_PLATFORM."""
    code = (
        "import os, sys; from pathlib import Path;"
        "from tests.app.fixtures_results import make_results;"
        "from app.report import write_report;"
        "cal, fig = make_results(steps=('reference', 'noise'));"
        f"write_report(cal, fig, Path({str(tmp_path / 'r.html')!r}));"
        "print(os.environ.get('QT_QPA_PLATFORM'))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("QT_QPA_PLATFORM", "DISPLAY")}
    env.pop("WAYLAND_DISPLAY", None)
    root = Path(__file__).resolve().parents[2]
    result = subprocess.run(
        [sys.executable, "-W", "error", "-c", code],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "offscreen"
    text = (tmp_path / "r.html").read_text(encoding="utf-8")
    assert set(_pngs(text)) == {"reference_residuals", "noise_spectrum"}


def test_report_plots_can_be_had_alone(qapp: Any) -> None:
    calibration, figures = make_results(steps=("noise",))
    got = report.report_plots(calibration, figures)
    assert [p.name for p in got["noise"]] == ["noise_spectrum"]
    assert got["sweep"] == got["azimuth"] == got["model"] == []
    assert report.report_plots(calibration, Figures()) == {
        "model": [],
        "sweep": [],
        "noise": [],
        "azimuth": [],
    }
