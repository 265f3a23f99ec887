"""The calibration sequence end to end on the virtual bench: truth recovered, coils always safe."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from app.procedure.analysis import analyze_records
from app.procedure.events import Event, StepStarted
from app.procedure.sequence import Sequence
from app.procedure.session import SessionWriter, read_session
from app.runner import session_meta
from calibration.geometry import axis_geometry
from instruments.errors import LinkError
from tests.app.procedure.benches import OTHER_SENSOR, SHORT, SimRig, rig


def run(r: SimRig, tmp_path, procedure=SHORT, on_event=None, abort=None):
    with SessionWriter(tmp_path / "session.h5", session_meta(procedure, r.bench.meta())) as s:
        return Sequence(r.bench, procedure, s, on_event=on_event, abort=abort).run()


def coils_safe(r: SimRig) -> bool:
    """The bench's own state (not the driver's word): zero current, outputs off."""
    return bool(np.all(r.sim.bench.coil_currents_a() == 0) and not any(r.sim.bench.output_on()))


def quantization_bias_v(r: SimRig, range_v: float) -> np.ndarray:
    """The (3,) rms bias that quantization leaves in a mean of noisy samples, per output.

    For Gaussian noise sigma on a quantizer of step q the mean's error is periodic in the input
    with amplitude (q / pi) exp(-2 pi^2 sigma^2 / q^2) (first Fourier term; the others are far
    smaller); over the unknown phase of the input within a step its rms is that over sqrt(2).
    sigma is each output's noise per sample before the quantizer, from the scenario.
    """
    t = r.truth
    q = 2 * range_v / 2**t.bits
    sigma = np.sqrt(t.input_noise_v**2 + t.noise_v_per_rthz**2 * r.bench.daq.rate_hz / 2)
    return q / math.pi * np.exp(-2 * math.pi**2 * sigma**2 / q**2) / math.sqrt(2)


@pytest.mark.parametrize(
    ("scenario", "drive"),
    [(None, "auto"), (OTHER_SENSOR, "steps")],
    ids=["paper-ao-sweep", "other-sensor-stepped-sweep"],
)
def test_full_run_recovers_the_scenario_truth(scenario, drive, tmp_path):
    from dataclasses import replace

    r = rig(scenario)
    result = run(r, tmp_path, procedure=replace(SHORT, sweep=replace(SHORT.sweep, drive=drive)))
    assert result.records["sweep"].attrs["drive"] == ("ao" if drive == "auto" else "steps")
    assert result.status == "complete", result.error
    assert coils_safe(r)
    cal = result.calibration
    truth = r.truth
    true_geo = axis_geometry(truth.matrix_v_per_t)
    unc = cal["uncertainty"]
    field_t = SHORT.reference.field_t
    range_v = result.records["reference"].attrs["range_v"]
    # The reported 1-sigma counts the noise of each state mean and the bias a quantizer leaves
    # in it (which does not average down): both derived from the scenario here, independently
    # of the analysis. M = (V+ - V-) / (2B) per column, so an entry's sigma is
    # sigma_mean sqrt(2) / (2B), and S_i, a row norm of three such entries, has about that.
    n = SHORT.reference.average_s * truth_rate(r)
    per_sample_v = np.sqrt(truth.input_noise_v**2 + truth.noise_v_per_rthz**2 * truth_rate(r) / 2)
    sigma_mean_v = np.hypot(per_sample_v / math.sqrt(n), quantization_bias_v(r, range_v))
    expected = sigma_mean_v * math.sqrt(2) / (2 * field_t)
    ratio = np.asarray(unc["sensitivity_v_per_t"]) / expected
    if truth.bits >= 24:
        # noise-limited: the reported sigma rests on sample deviations of 1000 samples each
        # (~2 % each), so it matches the scenario's to well within 10 %
        assert np.all((ratio > 0.9) & (ratio < 1.1)), ratio
    else:
        # a 16-bit DAQ: the quantizer's floor dominates, and its estimate from the data
        # (exp(-2 pi^2 sigma^2 / q^2) at sigma / q ~ 0.3) moves ~3x faster than sigma does
        assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio

    # the truth lies within 5 of the reported sigmas
    s = np.asarray(cal["sensitivity_v_per_t"])
    np.testing.assert_array_less(
        np.abs(s - true_geo.sensitivity), 5 * np.asarray(unc["sensitivity_v_per_t"])
    )
    thetas = np.array(list(cal["axis_angles_deg"].values()))
    th_sigma = np.array(list(unc["axis_angles_deg"].values()))
    np.testing.assert_array_less(np.abs(thetas - true_geo.inter_axis_angles_deg), 5 * th_sigma)
    # the offsets: reversal's o carries M b_ambient, and the ambient is zero in both scenarios
    o_tol = 5 * np.asarray(unc["offset_v"])
    np.testing.assert_array_less(np.abs(np.asarray(cal["offset_v"]) - truth.offset_v), o_tol)

    # after calibration the axes are orthogonal to within the noise
    assert cal["nonorthogonality_deg"]["after"] < 0.01
    # the heading follows the stage: noise and quantization bias allow ~0.001 deg here
    assert cal["azimuth"]["heading_error_deg"]["after"] < 0.01
    assert cal["azimuth"]["field_magnitude_t"]["after_std"] < 1e-9
    np.testing.assert_allclose(
        cal["azimuth"]["field_magnitude_t"]["after_mean"],
        np.linalg.norm(truth.earth_field_t),
        rtol=1e-4,
    )
    assert all(g["passed"] for g in cal["gates"]), cal["gates"]


def truth_rate(r: SimRig) -> float:
    return r.bench.daq.rate_hz


def test_paper_sensor_before_calibration_is_off_by_degrees(tmp_path):
    r = rig()
    cal = run(r, tmp_path).calibration
    assert cal["nonorthogonality_deg"]["before"] == pytest.approx(3.01, abs=0.01)
    assert cal["azimuth"]["heading_error_deg"]["before"] > 1.0
    # the paper's three-field method on the same data agrees here: ideal coil, no offsets
    paper = cal["paper_method"]["axis_angles_deg"]
    for key, value in cal["axis_angles_deg"].items():
        assert paper[key] == pytest.approx(value, abs=0.01)


def test_noise_density_matches_the_scenario_and_the_daq_floor(tmp_path):
    r = rig()
    cal = run(r, tmp_path).calibration
    t = r.truth
    fs = r.bench.daq.rate_hz
    range_v = float(r.bench.daq.range_v)
    q = 2 * range_v / 2**t.bits
    # what reaches the DAQ: sensor noise, the DAQ's input noise and its quantization noise,
    # all white here (no 1/f corner in the paper scenario), one-sided over fs / 2
    floor_v = np.sqrt(t.noise_v_per_rthz**2 + (t.input_noise_v**2 + q**2 / 12) / (fs / 2))
    expected_t = floor_v / t.sensitivity_v_per_t
    got = np.asarray(cal["noise"]["density_t_per_rthz_at_1hz"])
    rel = cal["noise"]["relative_sigma_at_1hz"]
    np.testing.assert_array_less(np.abs(got / expected_t - 1), 4 * rel)


@pytest.mark.parametrize("step", ["connect", "reference", "sweep", "noise", "azimuth"])
def test_abort_in_each_step_leaves_coils_off_and_the_session_readable(step, tmp_path):
    r = rig()
    abort = threading.Event()
    seen = []

    def on_event(event: Event) -> None:
        if isinstance(event, StepStarted):
            seen.append(event.step)
            if event.step == step:
                abort.set()

    result = run(r, tmp_path, on_event=on_event, abort=abort)
    assert result.status == "aborted"
    assert coils_safe(r)
    data = read_session(tmp_path / "session.h5")
    names = list(data.steps)
    assert names == seen
    assert data.steps[step].status == "aborted"
    assert all(data.steps[s].status == "complete" for s in names[:-1])
    assert data.results is None


def test_instrument_fault_mid_sweep_still_switches_the_coils_off(tmp_path):
    r = rig()
    coil = r.bench.coil
    original = coil.set_currents
    calls = {"n": 0}

    def flaky(currents_a, *, verify=True):
        calls["n"] += 1
        if calls["n"] == 50:
            raise LinkError("coil supply axis x: link dropped (test)")
        return original(currents_a, verify=verify)

    coil.set_currents = flaky  # type: ignore[method-assign]
    from dataclasses import replace

    stepped = SHORT.with_steps(["reference", "sweep"])
    stepped = replace(stepped, sweep=replace(stepped.sweep, drive="steps"))
    result = run(r, tmp_path, procedure=stepped)
    assert result.status == "failed"
    assert isinstance(result.error, LinkError)
    assert coils_safe(r)
    data = read_session(tmp_path / "session.h5")
    assert data.steps["connect"].status == "complete"
    assert data.steps["reference"].status == "complete"
    assert data.steps["sweep"].status == "aborted"


def test_keyboard_interrupt_propagates_after_the_coils_are_off(tmp_path):
    r = rig()

    def on_event(event: Event) -> None:
        if isinstance(event, StepStarted) and event.step == "reference":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(r, tmp_path, on_event=on_event)
    assert coils_safe(r)


def test_offline_analysis_of_the_session_gives_the_same_numbers(tmp_path):
    r = rig(OTHER_SENSOR)
    result = run(r, tmp_path)
    data = read_session(tmp_path / "session.h5")
    assert data.results is not None
    again = analyze_records(data.steps, SHORT, r.bench.meta()).calibration
    for key in (
        "transfer_matrix_t_per_v",
        "offset_v",
        "axis_angles_deg",
        "uncertainty",
        "sweep",
        "noise",
        "azimuth",
        "table",
        "gates",
        "paper_method",
    ):
        assert again[key] == result.calibration[key], key
        assert data.results[key] == result.calibration[key], key


def test_every_sample_is_in_the_session(tmp_path):
    r = rig()
    result = run(r, tmp_path, procedure=SHORT.with_steps(["reference"]))
    data = read_session(tmp_path / "session.h5")
    for name, rec in result.records.items():
        got = data.steps[name]
        np.testing.assert_array_equal(got.raw_v, rec.raw_v)
        np.testing.assert_array_equal(got.t_s, rec.t_s)
        assert np.all(np.diff(got.t_s) > 0)
        # contiguous: one sample period apart, nothing dropped between blocks
        np.testing.assert_allclose(np.diff(got.t_s), 1 / rec.rate_hz, rtol=1e-9)
        assert [s.label for s in got.states] == [s.label for s in rec.states]


DRIFTING = """
seed = 3
[daq]
bits = 24
input_noise_v = 1e-6
[environment]
ambient_t = [30e-9, -20e-9, 10e-9]
ambient_drift_t_per_s = [10e-9, -10e-9, 5e-9]
"""


def _angle_error_arcsec(r: SimRig, cal: dict) -> np.ndarray:
    truth = axis_geometry(r.truth.matrix_v_per_t).inter_axis_angles_deg
    return (np.array(list(cal["axis_angles_deg"].values())) - truth) * 3600


def _sigma_arcsec(cal: dict) -> np.ndarray:
    return np.array(list(cal["uncertainty"]["axis_angles_deg"].values())) * 3600


def test_interleaved_zero_fields_remove_a_drifting_ambient(tmp_path):
    from dataclasses import replace

    plain = SHORT.with_steps(["reference"])
    inter = replace(plain, reference=replace(plain.reference, interleave_zero=True))
    r1, r2 = rig(DRIFTING), rig(DRIFTING)
    e_plain = np.abs(_angle_error_arcsec(r1, run(r1, tmp_path, procedure=plain).calibration))
    cal_inter = run(r2, tmp_path, procedure=inter).calibration
    e_inter = np.abs(_angle_error_arcsec(r2, cal_inter))
    # +B and -B of an axis are ~1.7 s apart: 10 nT/s of drift moves a column of M by
    # ~17 nT / (2 x 50 uT) ~ 1.7e-4 rad ~ 35 arcsec; the interpolated zero level removes a
    # linear drift exactly, leaving the noise: within 5 of the reported sigmas (24-bit DAQ,
    # so no quantization bias to add)
    assert e_plain.max() > 10
    assert np.all(e_inter < 5 * _sigma_arcsec(cal_inter))


def test_each_reference_method_is_reported_by_name(tmp_path):
    from dataclasses import replace

    for method, directions in (("paper", "axes"), ("reversal", "axes"), ("lsq", "axes+diagonals")):
        p = SHORT.with_steps(["reference"]).with_method(method)
        p = replace(p, reference=replace(p.reference, directions=directions))
        r = rig(OTHER_SENSOR)
        cal = run(r, tmp_path, procedure=p).calibration
        assert cal["method"] == method
        # a 24-bit DAQ: noise-limited, so within 5 of the sigmas the method reports
        assert np.all(np.abs(_angle_error_arcsec(r, cal)) < 5 * _sigma_arcsec(cal)), method


def test_coil_separation_sees_through_the_coil_errors(tmp_path):
    from resources import resource_path

    scenario = resource_path("scenarios", "coil-errors.toml")
    plain = SHORT.with_steps(["reference"])
    sep = SHORT.with_steps(["reference"]).with_method("coil-separation")
    r1, r2 = rig(scenario), rig(scenario)
    e_plain = np.abs(_angle_error_arcsec(r1, run(r1, tmp_path, procedure=plain).calibration))
    cal = run(r2, tmp_path, procedure=sep).calibration
    e_sep = np.abs(_angle_error_arcsec(r2, cal))
    # the coil's axes are 0.05 deg (180 arcsec) off: the reversal inherits it, separation
    # does not (issue 6: within 10 arcsec), and it measures the coil's own angles
    assert e_plain.max() > 100
    assert e_sep.max() < 10
    assert cal["method"] == "coil-separation"
    coil_angles = np.array(list(cal["coil"]["axis_angles_deg"].values()))
    np.testing.assert_allclose(coil_angles, 89.95, atol=0.005)
    # the paper's method on the same reference data is off by the coil's error too
    paper = np.array(list(cal["paper_method"]["axis_angles_deg"].values()))
    truth = axis_geometry(r2.truth.matrix_v_per_t).inter_axis_angles_deg
    assert np.abs(paper - truth).max() * 3600 > 100


@pytest.mark.parametrize("method", ["scalar", "ellipsoid"])
def test_rotation_only_methods_recover_the_sensor(method, tmp_path):
    from dataclasses import replace

    r = rig(OTHER_SENSOR)
    p = SHORT.with_steps(["azimuth"]).with_method(method)
    # the user enters |B| at the stage (here the scenario's Earth field, as a reference
    # magnetometer would read it)
    total = float(np.linalg.norm(r.truth.earth_field_t))
    p = replace(p, rotations=replace(p.rotations, total_field_t=total, average_s=0.5))
    cal = run(r, tmp_path, procedure=p).calibration
    assert cal["method"] == method
    e = np.abs(_angle_error_arcsec(r, cal))
    assert np.all(e < 5 * _sigma_arcsec(cal)), (e, _sigma_arcsec(cal))
    # the frame was aligned to the stage: A itself, not only its shape, matches the truth
    a = np.asarray(cal["transfer_matrix_t_per_v"])
    a_true = r.truth.transfer_matrix_t_per_v
    assert np.max(np.abs(a - a_true)) < 1e-4 * np.max(np.abs(a_true))
    assert cal["azimuth"]["heading_error_deg"]["after"] < 0.01


def test_a_rotation_method_without_the_total_field_says_what_to_enter(tmp_path):
    r = rig()
    result = run(r, tmp_path, procedure=SHORT.with_steps([]).with_method("scalar"))
    assert result.status == "failed"
    assert "total_field_t" in str(result.error)
    assert coils_safe(r)


class SlowOperatorTurntable:
    """The simulated stage, turned by an operator who takes 10 s per move (bench time)."""

    def __init__(self, inner, clock) -> None:
        self._inner, self._clock = inner, clock

    def identify(self) -> str:
        return "manual stage (test)"

    def set_orientation(self, angle_deg, *, site="coil", mount="upright") -> None:
        self._clock.sleep(10.0)  # longer than the DAQ's 5 s buffer
        self._inner.set_orientation(angle_deg, site=site, mount=mount)

    def orientation(self):
        return self._inner.orientation()

    def close(self) -> None:
        self._inner.close()


def test_a_slow_operator_does_not_overflow_the_daq(tmp_path):
    from dataclasses import replace

    r = rig()
    r.bench.turntable = SlowOperatorTurntable(r.sim.turntable, r.sim.clock)
    p = SHORT.with_steps(["reference", "azimuth"])
    p = replace(p, azimuth=replace(p.azimuth, step_deg=90.0))
    result = run(r, tmp_path, procedure=p)
    assert result.status == "complete", result.error
    assert all(rec.lost_samples == 0 for rec in result.records.values())
    assert result.calibration["azimuth"]["heading_error_deg"]["after"] < 0.01
