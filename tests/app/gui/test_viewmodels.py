"""The window's logic without pixels: settings, progress, result rows, exit codes and hints."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.gui.viewmodels import (
    EXIT_ABORTED,
    EXIT_FAILED,
    EXIT_GATE,
    EXIT_INSTRUMENT,
    EXIT_OK,
    EXIT_USAGE,
    ProcedureForm,
    ResultsModel,
    RunProgress,
    compass_point,
    exit_code,
    format_duration,
    method_title,
    steps_for_method,
    what_to_check,
    window_stats,
)
from app.procedure.config import STEPS, Procedure
from calibration.errors import IllConditionedError
from instruments.errors import (
    CoilLimitError,
    ConfigError,
    DaqOverflowError,
    LinkError,
    OperatorAbort,
)


def test_form_shows_the_procedure_in_display_units_and_returns_si() -> None:
    p = Procedure()
    form = ProcedureForm.from_procedure(p)
    assert form.reference_field_ut == pytest.approx(p.reference.field_t * 1e6)
    assert form.sweep_amplitude_ut == pytest.approx(p.sweep.amplitude_t * 1e6)
    assert ProcedureForm() == form  # the form's defaults are the procedure's
    form.reference_field_ut = 30.0
    form.noise_duration_s = 60.0
    form.steps["azimuth"] = False
    out = form.to_procedure(p)
    assert out.reference.field_t == pytest.approx(30e-6)
    assert out.noise.duration_s == 60.0
    assert not out.azimuth.enabled and out.connect.enabled
    assert out.gates == p.gates  # what the form does not show comes from the base


def test_form_refuses_settings_the_procedure_refuses() -> None:
    form = ProcedureForm(sweep_periods=1.0)
    with pytest.raises(ConfigError, match="periods"):
        form.to_procedure()
    form = ProcedureForm()
    form.steps["reference"] = False
    with pytest.raises(ConfigError, match="method 'auto' needs the reference step"):
        form.to_procedure()
    form = ProcedureForm(steps=dict.fromkeys(STEPS, False))
    with pytest.raises(ConfigError, match="no step is ticked"):
        form.to_procedure()
    with pytest.raises(ConfigError, match="unknown method"):
        ProcedureForm(method="magic").to_procedure()


def test_form_carries_the_method_and_every_step() -> None:
    form = ProcedureForm.from_procedure(Procedure())
    assert form.method == "auto"
    assert set(form.steps) == set(STEPS)
    assert form.steps["rotations"] is Procedure().rotations.enabled  # off by default
    form.method = "coil-separation"
    for step in steps_for_method("coil-separation"):
        form.steps[step] = True
    out = form.to_procedure()
    assert out.method == "coil-separation" and out.orientations.enabled
    assert ProcedureForm.from_settings({"method": "magic"}).method == "auto"
    assert method_title("paper").startswith("paper")


def test_form_settings_round_trip_through_ini_strings() -> None:
    form = ProcedureForm(sensor_id="s-42", azimuth_step_deg=15.0)
    form.steps["noise"] = False
    flat = {
        k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in form.to_settings().items()
    }  # what an INI file gives back
    back = ProcedureForm.from_settings(flat)
    assert back == form
    # unreadable values keep their defaults
    assert (
        ProcedureForm.from_settings({"noise_duration_s": "abc"}).noise_duration_s
        == Procedure().noise.duration_s
    )
    assert (
        ProcedureForm.from_settings({"noise_duration_s": "nan"}).noise_duration_s
        == Procedure().noise.duration_s
    )


def test_run_progress_follows_the_events() -> None:
    p = RunProgress(
        {"connect": True, "reference": True, "sweep": False, "noise": True, "azimuth": True}
    )
    assert p.steps["sweep"].status == "skipped"
    p.step_started("connect")
    p.progress("connect", 0.5, 0.1, 30.0)
    assert p.current() == "connect" and p.time_left_text() == "30 s left"
    p.step_finished("connect", "complete")
    p.step_started("reference")
    p.progress("reference", 2.0, 0.4, 95.0)  # clipped to 1
    assert p.steps["reference"].fraction == 1.0
    assert p.time_left_text() == "1 min 35 s left"
    p.finished("aborted")
    assert p.steps["reference"].status == "aborted" and not p.running


CAL = {
    "table": [{"quantity": "Sensitivities X/Y/Z", "before": "1.0 V/T", "after": "2.0 V/T"}],
    "direction_deg": [[178.2, 88.3, 90.5], [88.68, 178.3, 91.0], [90.3, 92.0, 2.02]],
    "axis_angles_deg": {"theta12": 93.0118, "theta23": 89.0082, "theta31": 90.2591},
    "uncertainty": {"axis_angles_deg": {"theta12": 1.6e-4, "theta23": 0.02, "theta31": 3.0}},
    "paper_method": {"axis_angles_deg": {"theta12": 93.0115}},
    "nonorthogonality_deg": {"before": 3.0118, "after": None},
    "sensitivity_v_per_t": [2034.9, 1956.0, 2407.0],
    "gates": [
        {"name": "a", "passed": True, "value": 1.25, "limit": 100.0, "reason": "ok"},
        {"name": "b", "passed": False, "value": None, "limit": 5.0, "reason": "bad"},
    ],
}


def test_results_rows_format_values_with_their_uncertainty() -> None:
    m = ResultsModel(CAL)
    assert m.table_rows() == [("Sensitivities X/Y/Z", "1.0 V/T", "2.0 V/T")]
    angles = dict(m.angle_rows())
    # sigma to two significant digits, the value to the same decimals
    assert angles["theta12"] == "93.01180 \u00b1 0.00016 deg"
    assert angles["theta23"] == "89.0082 \u00b1 0.0200 deg"  # never fewer than 4 decimals
    assert angles["theta31"] == "90.2591 \u00b1 3.0000 deg"
    assert dict(m.paper_angle_rows()) == {"theta12": "93.0115 deg"}
    assert m.nonorthogonality() == ("3.0118 deg", "n/a")
    assert m.direction_rows()[2][2] == "2.020"
    gates = m.gates()
    assert [g.passed for g in gates] == [True, False] and gates[1].value == "n/a"
    assert m.verdict() == "1 of 2 quality gates FAILED: b"


def test_window_stats_of_each_row() -> None:
    data = np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]])
    s = window_stats(["a", "b"], data)
    assert s[0].mean == 2.0 and s[0].std == 1.0 and s[0].peak_to_peak == 2.0
    assert s[1].std == 0.0
    assert math.isnan(window_stats(["c"], np.zeros((1, 0)))[0].mean)


def test_exit_codes_match_the_cli() -> None:
    assert exit_code("complete", None, False) == EXIT_OK
    assert exit_code("complete", None, True) == EXIT_GATE
    assert exit_code("aborted", None, False) == EXIT_ABORTED
    assert exit_code("failed", OperatorAbort("no"), False) == EXIT_ABORTED
    assert exit_code("failed", LinkError("gone"), False) == EXIT_INSTRUMENT
    assert exit_code("failed", CoilLimitError("3 A"), False) == EXIT_INSTRUMENT
    assert exit_code("failed", ConfigError("key"), False) == EXIT_USAGE
    assert exit_code("failed", IllConditionedError("cond"), False) == EXIT_USAGE
    assert exit_code("failed", RuntimeError("bug"), False) == EXIT_FAILED


def test_hints_name_what_to_check() -> None:
    assert "cable" in what_to_check(LinkError("x"))
    assert "fast enough" in what_to_check(DaqOverflowError("x"))
    assert "max_current_a" in what_to_check(CoilLimitError("x"))
    assert "fluxcal fault" in what_to_check(KeyError("x"))


def test_text_helpers() -> None:
    assert format_duration(5.4) == "5 s"
    assert format_duration(3725) == "1 h 02 min"
    assert format_duration(math.nan) == "--"
    assert [compass_point(h) for h in (0, 11.2, 11.3, 90, 180, 270, 359)] == [
        "N",
        "N",
        "NNE",
        "E",
        "S",
        "W",
        "N",
    ]
    assert replace(ProcedureForm(), sensor_id="").to_procedure().sensor_id == "fluxgate"
