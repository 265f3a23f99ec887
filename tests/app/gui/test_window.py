"""End to end through the widgets, on the simulated bench: run, show, export, abort, close.

Each test drives the real window (offscreen) with pytest-qt: it clicks the buttons a person
clicks and reads back what the widgets show.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QTableWidget

from app.exporting import export_text
from app.gui.export_view import FIXED_POINT, FORMATS
from app.gui.main import save_screenshots
from app.gui.viewmodels import EXIT_ABORTED, EXIT_INSTRUMENT, EXIT_OK, EXIT_USAGE, ResultsModel
from app.gui.window import TABS, MainWindow
from app.gui.workers import RunOutcome
from app.procedure.config import AzimuthStep, SweepStep
from app.procedure.session import read_session
from instruments.errors import DaqTimeoutError
from tests.app.gui.conftest import ARTIFACTS, SHORT, close_window, connect_sim

RUN_TIMEOUT_MS = 90_000

# A run whose sweep lasts long enough (20 periods of 0.125 Hz on 3 axes, several seconds of
# wall time) to be interrupted mid-step with the coils on.
LONG = SHORT.__class__(**{**SHORT.__dict__, "sweep": SweepStep(periods=20.0, frequency_hz=0.125)})


def _texts(table: QTableWidget) -> list[list[str]]:
    return [
        [table.item(r, c).text() for c in range(table.columnCount())]
        for r in range(table.rowCount())
    ]


def _start_and_wait(qtbot: Any, window: MainWindow) -> RunOutcome:
    with qtbot.waitSignal(window.run_finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.calibrate_view.start_button, Qt.MouseButton.LeftButton)
    outcome = blocker.args[0]
    assert isinstance(outcome, RunOutcome)
    return outcome


def _job(qtbot: Any, window: MainWindow, token: str) -> Any:
    """Wait for the file job ``token`` to finish (other jobs may finish first)."""
    return qtbot.waitSignal(
        window.job_finished, timeout=30_000, check_params_cb=lambda t, result: t == token
    )


def _wait_for_step(qtbot: Any, window: MainWindow, step: str) -> None:
    qtbot.waitUntil(
        lambda: (
            window.progress_model.steps[step].status == "running"
            and window.progress_model.steps[step].fraction > 0.05
        ),
        timeout=RUN_TIMEOUT_MS,
    )


def _coils_safe(window: MainWindow) -> None:
    bench = window.worker.bench
    assert bench is not None
    # a switched-off output carries no current in the bench's model; 1 nA allows rounding
    np.testing.assert_allclose(bench.coil.read_currents(), 0.0, atol=1e-9)
    assert bench.coil.output_on() == (False, False, False)


def _value_pm(text: str) -> tuple[float, float, int]:
    """Parse 'v +/- s [deg]' into (v, s, decimals shown)."""
    m = re.fullmatch(r"([-+0-9.]+) \u00b1 ([0-9.]+)( deg)?", text)
    assert m, text
    return float(m.group(1)), float(m.group(2)), len(m.group(1).split(".")[1])


def test_a_calibration_through_the_widgets_shows_what_calibration_json_says(
    qtbot: Any, make_window: Any, tmp_path: Path
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(SHORT)
    # settings typed into the widgets, as a person would
    window.calibrate_view.sensor_id.setText("gui-widgets")
    window.calibrate_view.spins["noise_duration_s"].setValue(20.0)
    window.calibrate_view.spins["azimuth_step_deg"].setValue(45.0)
    run_samples: list[int] = []
    counting = [False]
    window.worker.run_started.connect(lambda _: counting.__setitem__(0, True))
    window.worker.run_finished.connect(lambda _: counting.__setitem__(0, False))
    window.worker.samples.connect(
        lambda t, v, b: run_samples.append(int(t.size)) if counting[0] else None
    )
    outcome = _start_and_wait(qtbot, window)
    assert outcome.status == "complete", outcome.error
    assert outcome.exit_code == EXIT_OK

    files = outcome.out_dir
    for name in ("calibration.json", "session.h5", "report.html", "firmware/fluxcal_calibration.h"):
        assert (files / name).is_file(), name
    text = (files / "calibration.json").read_text()
    cal = json.loads(text)
    assert cal["sensor_id"] == "gui-widgets"
    assert cal["azimuth"]["step_deg"] == 45.0

    # every sample the run recorded reached the live buffers (none dropped on the way)
    session = read_session(outcome.session_path)
    recorded = sum(rec.raw_v.shape[1] for rec in session.steps.values())
    assert sum(run_samples) == recorded

    # Table 1, the angles, the directions and the gates as shown, against calibration.json
    rv = window.results_view
    assert window.tabs.currentIndex() == TABS.index("results")
    assert _texts(rv.table) == [[r["quantity"], r["before"], r["after"]] for r in cal["table"]]
    shown = {row[0]: row for row in _texts(rv.angles)}
    for key in ("theta12", "theta23", "theta31"):
        value, sigma, decimals = _value_pm(shown["\u03b8" + key[-2:]][1])
        half_ulp = 0.5 * 10.0**-decimals
        assert abs(value - cal["axis_angles_deg"][key]) <= half_ulp
        assert abs(sigma - cal["uncertainty"]["axis_angles_deg"][key]) <= half_ulp
        assert (
            shown["\u03b8" + key[-2:]][2]
            == f"{cal['paper_method']['axis_angles_deg'][key]:.4f} deg"
        )
    directions = _texts(rv.directions)
    for i in range(3):
        for j in range(3):
            value, _, decimals = _value_pm(directions[i][j])
            assert abs(value - cal["direction_deg"][i][j]) <= 0.5 * 10.0**-decimals
    before, after = cal["nonorthogonality_deg"]["before"], cal["nonorthogonality_deg"]["after"]
    assert f"before calibration: {before:.4f} deg" in rv.nonorth.text()
    assert f"after calibration: {after:.4f} deg" in rv.nonorth.text()
    gates = _texts(rv.gates)
    assert [g[0] for g in gates] == [g["name"] for g in cal["gates"]]
    assert [g[1] == "pass" for g in gates] == [g["passed"] for g in cal["gates"]]
    assert ResultsModel(cal).verdict().lower() in rv.verdict.text().lower()
    rv.wait_for_plots()  # drawn one per event-loop turn after the run
    assert not rv.building
    for name, widget in rv.plot_widgets.items():
        plots = [i for i in widget.ci.items if hasattr(i, "listDataItems")]
        assert plots, f"the {name} tab has no plot"
        assert all(p.listDataItems() for p in plots), f"an empty plot in {name}"

    # each export format previews exactly what the exporter writes, and saves it
    ev = window.export_view
    for fmt, _, _ in FORMATS:
        ev.format_buttons[fmt].setChecked(True)
        points = [v for _, v in FIXED_POINT] if fmt == "c" else [None]
        for fp in points:
            if fmt == "c":
                ev.fixed_point.setCurrentIndex(ev.fixed_point.findData(fp))
            expected = export_text(cal, fmt, fp, text)
            assert ev.preview.toPlainText() == expected
            target = tmp_path / f"export_{fmt}_{fp}.txt"
            with _job(qtbot, window, "save-export"):
                window.save_export(target)
            assert target.read_text() == expected
    assert "B = A (V \u2212 o)" in ev.model_label.text()

    # the live charts and the compass show the run's data
    window.tabs.setCurrentIndex(TABS.index("live"))
    qtbot.waitUntil(lambda: window.live_view.frames > 0, timeout=5_000)
    window.live_view.redraw_now()
    for curve in (*window.live_view.raw_curves, *window.live_view.field_curves):
        x, y = curve.getData()
        assert x is not None and len(x) > 100 and np.all(np.isfinite(y))
    paths = save_screenshots(window, ARTIFACTS)
    assert [p.name for p in paths] == [f"{t}.png" for t in TABS]
    from PySide6.QtGui import QImage

    for p in paths:
        image = QImage(str(p))
        assert image.width() >= 1280 and image.height() >= 800, p


def test_abort_mid_step_leaves_the_coils_at_zero_and_the_session_readable(
    qtbot: Any, make_window: Any
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(LONG)
    with qtbot.waitSignal(window.run_finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.calibrate_view.start_button, Qt.MouseButton.LeftButton)
        _wait_for_step(qtbot, window, "sweep")  # the coils are driven now
        # and the status bar says so, with the field the run commands
        qtbot.waitUntil(lambda: "Coils: ON" in window.coil_label.text(), timeout=5_000)
        assert "\u00b5T" in window.coil_label.text()
        assert window.calibrate_view.abort_button.isEnabled()
        qtbot.mouseClick(window.calibrate_view.abort_button, Qt.MouseButton.LeftButton)
    outcome = blocker.args[0]
    assert outcome.status == "aborted" and outcome.exit_code == EXIT_ABORTED
    _coils_safe(window)
    session = read_session(outcome.session_path)
    assert session.steps["reference"].status == "complete"
    assert session.steps["sweep"].status == "aborted"
    assert session.steps["sweep"].raw_v.shape[1] > 0
    assert window.progress_model.steps["sweep"].status == "aborted"
    assert not window.open_dialogs  # an abort is not an error


def test_coils_off_shortcut_during_a_run_aborts_it_and_makes_the_coils_safe(
    qtbot: Any, make_window: Any
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(LONG)
    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=5_000)
    with qtbot.waitSignal(window.run_finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.keyClick(window, Qt.Key.Key_F5)  # start
        _wait_for_step(qtbot, window, "sweep")
        qtbot.keyClick(window, Qt.Key.Key_F12)  # coils off
    assert blocker.args[0].status == "aborted"
    qtbot.waitUntil(lambda: "off" in window.coil_label.text(), timeout=5_000)
    _coils_safe(window)


class _FailingDaq:
    """The bench's DAQ, but reads fail with a timeout once armed and past ``after`` reads."""

    def __init__(self, daq: Any, after: int) -> None:
        self._daq = daq
        self.after = after
        self.reads = 0
        self.armed = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._daq, name)

    def read(self, n: int | None = None, timeout_s: float = 10.0) -> Any:
        if self.armed:
            self.reads += 1
            if self.reads > self.after:
                raise DaqTimeoutError("virtual DAQ: a read timed out (injected by the test)")
        return self._daq.read(n, timeout_s)


def test_an_instrument_fault_shows_what_to_check_with_the_coils_already_safe(
    qtbot: Any, make_window: Any
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(SHORT)
    bench = window.worker.bench
    assert bench is not None
    failing = _FailingDaq(bench.daq, after=25)  # inside the reference step: coils on
    bench.daq = failing  # type: ignore[assignment]
    seen: list[Any] = []

    def at_finish(outcome: RunOutcome) -> None:
        # the dialog is up when the window announces the end of the run: are the coils safe?
        seen.append((list(window.open_dialogs), bench.coil.read_currents(), bench.coil.output_on()))

    window.run_finished.connect(at_finish)
    failing.armed = True
    outcome = _start_and_wait(qtbot, window)
    assert outcome.status == "failed" and outcome.exit_code == EXIT_INSTRUMENT
    assert outcome.error_type == "DaqTimeoutError"
    dialogs, currents, on = seen[0]
    assert len(dialogs) == 1
    text = dialogs[0].text()
    assert "timed out" in text and "What to check" in text and "DAQ is connected" in text
    assert "coils are at zero" in text
    np.testing.assert_allclose(currents, 0.0, atol=1e-9)
    assert on == (False, False, False)
    failing.armed = False
    dialogs[0].close()


def test_closing_during_a_run_asks_then_aborts_and_keeps_the_session(
    qtbot: Any, make_window: Any
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(LONG)
    answers = [False, True]
    asked: list[bool] = []

    def confirm() -> bool:
        asked.append(True)
        return answers[len(asked) - 1]

    window.confirm_close = confirm
    states: list[tuple[Any, Any]] = []
    window.worker.coil_state.connect(lambda c, on: states.append((np.array(c), tuple(on))))
    outcomes: list[RunOutcome] = []
    window.run_finished.connect(outcomes.append)
    qtbot.mouseClick(window.calibrate_view.start_button, Qt.MouseButton.LeftButton)
    _wait_for_step(qtbot, window, "sweep")
    window.close()  # declined: the run goes on
    assert asked == [True] and window.running and window.isVisible()
    window.close()  # confirmed: abort, coils to zero, session kept, then close
    qtbot.waitUntil(lambda: window.closed, timeout=RUN_TIMEOUT_MS)
    assert len(asked) == 2
    assert outcomes and outcomes[0].status == "aborted"
    currents, on = states[-1]
    np.testing.assert_allclose(currents, 0.0, atol=1e-9)
    assert on == (False, False, False)
    session = read_session(outcomes[0].session_path)
    assert session.steps["sweep"].status == "aborted"


def test_a_saved_session_reopens_with_the_same_results(
    qtbot: Any, make_window: Any, headless_run: dict[str, Any], tmp_path: Path
) -> None:
    window = make_window()
    with _job(qtbot, window, "session") as blocker:
        window.open_session(headless_run["session"])
    assert blocker.args[1] is not None
    cal = headless_run["calibration"]
    rv = window.results_view
    assert _texts(rv.table) == [[r["quantity"], r["before"], r["after"]] for r in cal["table"]]
    assert [r[1] for r in _texts(rv.angles)] == [v for _, v in ResultsModel(cal).angle_rows()]
    assert rv.figures is not None and rv.figures.azimuth is not None
    rv.wait_for_plots()
    assert all(w.ci.items for w in rv.plot_widgets.values())
    assert window.export_view.calibration == cal
    # and it can be saved elsewhere and read again
    copy = tmp_path / "copy.h5"
    with _job(qtbot, window, "save-session"):
        window.save_session(copy)
    assert read_session(copy).results == cal


def test_a_manual_stage_prompts_the_operator_in_a_banner(
    qtbot: Any, make_window: Any, tmp_path: Path
) -> None:
    bench_file = tmp_path / "manual.toml"
    bench_file.write_text(
        'name = "virtual bench, stage turned by hand"\n'
        '[daq]\ndriver = "sim"\n[coil]\ndriver = "sim"\n[turntable]\ndriver = "manual"\n'
    )
    window = make_window()
    window.bench_view.file_radio.setChecked(True)
    window.bench_view.bench_file.setText(str(bench_file))
    with qtbot.waitSignal(window.bench_connected, timeout=20_000):
        qtbot.mouseClick(window.bench_view.connect_button, Qt.MouseButton.LeftButton)
    assert window.bench_info is not None and not window.bench_info.stage_control
    window.set_procedure(
        SHORT.__class__(
            **{**SHORT.__dict__, "azimuth": AzimuthStep(step_deg=90.0, settle_s=0.1, average_s=0.2)}
        )
    )
    window.activateWindow()
    qtbot.mouseClick(window.calibrate_view.start_button, Qt.MouseButton.LeftButton)
    banner = window.prompt_banner
    qtbot.waitUntil(banner.isVisible, timeout=RUN_TIMEOUT_MS)
    assert "turn it to 0.0 deg" in window.prompt_label.text()
    assert "Earth" in window.prompt_label.text() or "earth" in window.prompt_label.text()
    assert window.prompt_label.font().pixelSize() >= 20  # big enough to read from the bench
    qtbot.keyClick(window, Qt.Key.Key_Return)  # the operator confirms with Enter
    qtbot.waitUntil(
        lambda: "90.0 deg" in window.prompt_label.text() and banner.isVisible(),
        timeout=RUN_TIMEOUT_MS,
    )
    with qtbot.waitSignal(window.run_finished, timeout=RUN_TIMEOUT_MS) as blocker:
        qtbot.mouseClick(window.prompt_cancel, Qt.MouseButton.LeftButton)  # declines
    outcome = blocker.args[0]
    assert outcome.exit_code == EXIT_ABORTED and outcome.error_type == "OperatorAbort"
    assert not banner.isVisible() and not window.open_dialogs
    _coils_safe(window)


def test_an_unattended_run_declines_a_prompt_instead_of_waiting_forever(
    qtbot: Any, make_window: Any, tmp_path: Path
) -> None:
    bench_file = tmp_path / "manual.toml"
    bench_file.write_text(
        '[daq]\ndriver = "sim"\n[coil]\ndriver = "sim"\n[turntable]\ndriver = "manual"\n'
    )
    window = make_window(unattended=True)
    window.set_procedure(SHORT)
    from app.gui.workers import ConnectRequest

    with qtbot.waitSignal(window.bench_connected, timeout=20_000):
        window.connect_bench(ConnectRequest(str(bench_file)))
    with qtbot.waitSignal(window.run_finished, timeout=RUN_TIMEOUT_MS) as blocker:
        window.start_run()
    assert blocker.args[0].exit_code == EXIT_ABORTED
    assert "unattended" in window.log_panel.toPlainText()
    assert not window.open_dialogs


def test_the_compass_follows_the_simulated_stage(
    qtbot: Any, make_window: Any, headless_run: dict[str, Any]
) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    with _job(qtbot, window, "calibration"):
        window.load_calibration(headless_run["path"])
    assert window.streams.live.calibrated
    window.tabs.setCurrentIndex(TABS.index("compass"))
    view = window.compass_view
    assert view.stage_box.isEnabled()
    # Tolerance: the heading of a 25 uT horizontal field from 0.25 s of samples (noise about
    # 50 pT/sqrt(Hz): sigma ~ 0.1 nT, 4e-6 rad) and a calibration good to ~0.01 deg (its
    # heading gate measures 0.002 deg): 0.05 deg leaves a factor five.
    for stage, heading in ((90.0, 270.0), (200.0, 160.0)):
        view.stage_spin.setValue(stage)
        qtbot.waitUntil(
            lambda h=heading: abs((view.dial.heading_deg - h + 180.0) % 360.0 - 180.0) < 0.05,
            timeout=10_000,
        )
    value, unit = view.magnitude_label.text().split()
    # |(25, 0, -39)| = 46.325 uT; the calibrated scale is good to ~1e-4 (5 nT), the label
    # rounds to 5 nT: 15 nT covers both
    assert unit == "\u00b5T" and abs(float(value) - math.hypot(25, 39)) < 0.015
    assert view.inclination_label.text() == f"{math.degrees(math.atan2(39, 25)):+.1f}\u00b0"
    assert "S" in view.heading_label.text()


def test_settings_are_kept_between_sessions(qtbot: Any, make_window: Any, settings: Any) -> None:
    window = make_window()
    window.calibrate_view.spins["reference_field_ut"].setValue(40.0)
    window.calibrate_view.step_checks["noise"].setChecked(False)
    window.bench_view.speed.setCurrentIndex(2)
    window.live_view.span.setCurrentIndex(1)
    window.tabs.setCurrentIndex(TABS.index("compass"))
    close_window(qtbot, window)
    again = make_window()
    assert again.calibrate_view.spins["reference_field_ut"].value() == 40.0
    assert not again.calibrate_view.step_checks["noise"].isChecked()
    assert again.bench_view.speed.currentIndex() == 2
    assert again.live_view.span_s == 5.0
    assert again.tabs.currentIndex() == TABS.index("compass")


def test_a_bench_file_that_does_not_exist_says_so(
    qtbot: Any, make_window: Any, tmp_path: Path
) -> None:
    window = make_window()
    window.bench_view.file_radio.setChecked(True)
    window.bench_view.bench_file.setText(str(tmp_path / "nowhere.toml"))
    with qtbot.waitSignal(window.bench_connected, timeout=10_000) as blocker:
        qtbot.mouseClick(window.bench_view.connect_button, Qt.MouseButton.LeftButton)
    assert blocker.args[0] is None and window.bench_info is None
    assert window.exit_code == EXIT_USAGE
    assert len(window.open_dialogs) == 1
    assert "nowhere.toml" in window.open_dialogs[0].text()
    assert not window.calibrate_view.start_button.isEnabled()


def test_ctrl_c_during_a_run_aborts_without_asking_and_closes(qtbot: Any, make_window: Any) -> None:
    window = make_window()
    connect_sim(qtbot, window)
    window.set_procedure(LONG)
    asked: list[bool] = []
    window.confirm_close = lambda: asked.append(True) or True
    outcomes: list[RunOutcome] = []
    window.run_finished.connect(outcomes.append)
    qtbot.mouseClick(window.calibrate_view.start_button, Qt.MouseButton.LeftButton)
    _wait_for_step(qtbot, window, "sweep")
    window.request_quit(interrupted=True)  # what the SIGINT handler of run_gui calls
    qtbot.waitUntil(lambda: window.closed, timeout=RUN_TIMEOUT_MS)
    assert not asked  # the terminal's Ctrl+C was the confirmation
    assert outcomes[0].status == "aborted" and outcomes[0].coils_safe
    assert read_session(outcomes[0].session_path).steps["sweep"].status == "aborted"
