"""The uncertainty budget: the noise limit, the noise term, and each systematic term against a
direct simulation of that error.

Every systematic term is checked the same way: make noiseless data with one 1-sigma component of
the error (a coil constant 1e-6 high, a coil axis tilted 1e-6 rad, ...) exactly as the virtual
bench's physics would produce it (instruments/sim/bench.py: the sensor outputs M R^T B + o),
solve with the method that ignores that error, and take the change of every figure; the
root-sum-square over the components must equal the budget's term. The budget is first order and
the perturbations are 1e-6, so the second-order remainder is ~1e-6 relative: rtol 1e-4.

Noise: a one-sided white density e (T/sqrt(Hz)) averaged for tau seconds gives a state mean the
variance e^2 / (2 tau); output i's 1-sigma is S_i e_i / sqrt(2 tau) volts.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt
import pytest

from calibration.coilsep import orientation_matrix, separate_coil_errors
from calibration.errors import CalibrationError, ShapeError
from calibration.geometry import axis_geometry
from calibration.heading import heading_deg
from calibration.solvers import TransferResult, least_squares, paper_three_field, reversal
from calibration.uncertainty import (
    TERMS,
    Figures,
    SystematicSpec,
    UncertaintyBudget,
    noise_limited_angle_sigma_rad,
    uncertainty_budget,
)
from instruments.sim.scenario import SensorSpec

Array = npt.NDArray[np.float64]

PAPER_M = SensorSpec().matrix_v_per_t()
OFFSET_V = np.array([1.2e-3, -0.8e-3, 0.5e-3])
E_T = np.array([36e-12, 52.5e-12, 43.2e-12])
B_REF = 50e-6
EARTH_T = np.array([25e-6, 0.0, -39e-6])
PAIRS = ((0, 1), (1, 2), (2, 0))
SMALL = 1e-6  # the size of the direct perturbations


def reversal_fields() -> tuple[Array, Array]:
    return B_REF * np.eye(3), -B_REF * np.eye(3)


def solve_reversal(
    applied_plus: Array, applied_minus: Array, o: Array = OFFSET_V
) -> TransferResult:
    """Reversal on noiseless outputs of the true fields, told the nominal fields."""
    bp, bm = reversal_fields()
    vp = PAPER_M @ applied_plus + o[:, None]
    vm = PAPER_M @ applied_minus + o[:, None]
    return reversal(bp, vp, bm, vm)


def figures_of(m: Array) -> Array:
    """Return (A 9, S 3, direction angles 9 deg, thetas 3 deg) of M, flattened."""
    g = axis_geometry(m)
    return np.concatenate(
        [
            np.linalg.inv(m).ravel(),
            g.sensitivity,
            g.direction_angles_deg.ravel(),
            g.inter_axis_angles_deg,
        ]
    )


def flat(f: Figures) -> Array:
    return np.concatenate(
        [
            f.transfer_matrix_t_per_v.ravel(),
            f.sensitivity_v_per_t,
            f.direction_angles_deg.ravel(),
            f.inter_axis_angles_deg,
        ]
    )


def heading_rms_deg(a: Array, o_est: Array, o_true: Array = OFFSET_V) -> float:
    """Rms heading deviation (mounting offset removed) over a full turn, with calibration (A, o).

    A level sensor turned by the stage to +theta sees Rz(theta)^T E (heading.py convention:
    the heading falls by theta); the deviation is heading + theta, as analyze_azimuth takes it.
    """
    angles = np.arange(0.0, 360.0, 10.0)
    b = np.stack([orientation_matrix(t).T @ EARTH_T for t in angles], axis=1)
    cal = a @ (PAPER_M @ b + o_true[:, None] - o_est[:, None])
    d = np.radians(heading_deg(cal) + angles)
    mean = np.angle(np.mean(np.exp(1j * d)))
    dev = np.angle(np.exp(1j * (d - mean)))
    return math.degrees(float(np.sqrt(np.mean(dev**2))))


def rss(changes: list[Array]) -> Array:
    return np.sqrt(np.sum(np.square(changes), axis=0))


def budget(spec: SystematicSpec, method: str = "reversal", **kw: object) -> UncertaintyBudget:
    return uncertainty_budget(
        PAPER_M,
        None,
        spec,
        reference_field_t=B_REF,
        duration_s=60.0,
        method=method,  # type: ignore[arg-type]
        earth_field_t=EARTH_T,
        **kw,  # type: ignore[arg-type]
    )


# -- the noise limit -----------------------------------------------------------------------------


def test_noise_limit_formula_is_the_reversals_reported_sigma() -> None:
    # Six states sharing T: each state mean has sigma_i = S_i e_i sqrt(6 / (2 T)) volts. The
    # reversal's M columns are (V+ - V-) / (2 B), so the entries of row i are independent with
    # one 1-sigma, and a projection of that row on any unit vector has the same 1-sigma: the
    # formula (module docstring) is then exact to first order for any geometry, not only for
    # orthogonal axes. Checked on the paper's sensor and on a strongly skewed one.
    total_s = 60.0
    skewed = PAPER_M + np.array([[0.0, 300.0, -200.0], [150.0, 0.0, 400.0], [-250.0, 100.0, 0.0]])
    for m in (PAPER_M, skewed):
        sigma = np.linalg.norm(m, axis=1) * E_T * math.sqrt(6.0 / (2.0 * total_s))
        bp, bm = reversal_fields()
        res = reversal(bp, m @ bp, bm, m @ bm, sigma_v=sigma)
        geo = axis_geometry(res.sensitivity_matrix_v_per_t, res.parameter_covariance)
        assert geo.inter_axis_angles_sigma_deg is not None
        limit = [
            math.degrees(
                noise_limited_angle_sigma_rad(
                    math.sqrt((E_T[i] ** 2 + E_T[k] ** 2) / 2), B_REF, total_s
                )
            )
            for i, k in PAIRS
        ]
        np.testing.assert_allclose(geo.inter_axis_angles_sigma_deg, limit, rtol=1e-9)
        b = uncertainty_budget(
            m,
            res.parameter_covariance,
            SystematicSpec(),
            reference_field_t=B_REF,
            duration_s=total_s,
            method="reversal",
            noise_density_t_per_rthz=E_T,
        )
        assert b.noise_limit_angle_deg is not None
        np.testing.assert_allclose(b.noise_limit_angle_deg, limit, rtol=1e-12)
        np.testing.assert_allclose(b.noise.inter_axis_angles_deg, limit, rtol=1e-9)
    # 40 pT/sqrt(Hz), 50 uT, six 1-s states: 0.12 arcsec, the "about 0.2 arcsecond".
    arcsec = math.degrees(noise_limited_angle_sigma_rad(40e-12, 50e-6, 6.0)) * 3600
    assert arcsec == pytest.approx(math.sqrt(3) * 40e-12 / (50e-6 * math.sqrt(6)) * 206264.8)
    assert 0.1 < arcsec < 0.3
    for bad in ((0.0, 5e-5, 6.0), (4e-11, -1.0, 6.0), (4e-11, 5e-5, math.inf)):
        with pytest.raises(CalibrationError, match="must be a finite number > 0"):
            noise_limited_angle_sigma_rad(*bad)


def test_ideal_coil_scatter_is_at_the_noise_limit_and_the_reported_sigma_matches() -> None:
    total_s = 6.0  # 1 s per state
    sigma = np.linalg.norm(PAPER_M, axis=1) * E_T * math.sqrt(6.0 / (2.0 * total_s))
    bp, bm = reversal_fields()
    n_seeds = 400
    thetas = np.empty((n_seeds, 3))
    reported = np.empty((n_seeds, 3))
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        vp = PAPER_M @ bp + OFFSET_V[:, None] + sigma[:, None] * rng.standard_normal((3, 3))
        vm = PAPER_M @ bm + OFFSET_V[:, None] + sigma[:, None] * rng.standard_normal((3, 3))
        res = reversal(bp, vp, bm, vm, sigma_v=sigma)
        b = uncertainty_budget(
            res.sensitivity_matrix_v_per_t,
            res.parameter_covariance,
            SystematicSpec(),
            reference_field_t=B_REF,
            duration_s=total_s,
            method="reversal",
        )
        thetas[seed] = axis_geometry(res.sensitivity_matrix_v_per_t).inter_axis_angles_deg
        reported[seed] = b.noise.inter_axis_angles_deg
        np.testing.assert_allclose(b.total.inter_axis_angles_deg, reported[seed], rtol=1e-12)
    scatter = thetas.std(axis=0, ddof=1)
    limit = np.array(
        [
            math.degrees(
                noise_limited_angle_sigma_rad(
                    math.sqrt((E_T[i] ** 2 + E_T[k] ** 2) / 2), B_REF, total_s
                )
            )
            for i, k in PAIRS
        ]
    )
    # The sample sd of 400 draws has a relative 1-sigma of 1 / sqrt(2 * 399) = 3.5 %: the
    # issue's 1.5x and 20 % bounds are far outside chance; the expected ratio is 1.
    assert np.all(scatter < 1.5 * limit)
    np.testing.assert_allclose(reported.mean(axis=0), scatter, rtol=0.2)
    np.testing.assert_allclose(scatter, limit, rtol=5 * 0.035)


# -- each systematic term against a direct simulation --------------------------------------------


def test_coil_constant_and_axis_terms_match_mis_scaled_and_tilted_fields() -> None:
    bp, bm = reversal_fields()
    ref = figures_of(solve_reversal(bp, bm).sensitivity_matrix_v_per_t)
    scale_changes, tilt_changes = [], []
    for j in range(3):
        d = np.eye(3)
        d[j, j] += SMALL  # coil constant j high by SMALL
        scale_changes.append(
            figures_of(solve_reversal(d @ bp, d @ bm).sensitivity_matrix_v_per_t) - ref
        )
        for k in range(3):
            if k != j:
                t = np.eye(3)
                t[k, j] = SMALL  # coil axis j tilted towards lab k by SMALL rad
                m = solve_reversal(t @ bp, t @ bm).sensitivity_matrix_v_per_t
                tilt_changes.append(figures_of(m) - ref)
    spec = SystematicSpec(coil_constant_rel=SMALL, coil_axis_deg=math.degrees(SMALL))
    b = budget(spec)
    np.testing.assert_allclose(flat(b.coil_constant), rss(scale_changes), rtol=1e-4, atol=1e-14)
    np.testing.assert_allclose(flat(b.coil_axis), rss(tilt_changes), rtol=1e-4, atol=1e-14)
    # The axis error moves the angles by ~sqrt(2) x the tilt; the constant error barely.
    assert np.all(b.coil_axis.inter_axis_angles_deg > math.degrees(SMALL))
    # Heading: the same perturbations through heading.py's own heading.
    head_ref = heading_rms_deg(np.linalg.inv(PAPER_M), OFFSET_V)
    assert head_ref < 1e-9
    a_nominal = np.linalg.inv(PAPER_M)
    heads = []
    for j in range(3):
        d = np.eye(3)
        d[j, j] += SMALL
        # The solver finds M D, so A_est = D^-1 A: the heading moves as the calibration does.
        heads.append(heading_rms_deg(np.linalg.inv(d) @ a_nominal, OFFSET_V))
    assert b.coil_constant.heading_deg == pytest.approx(
        float(np.sqrt(np.sum(np.square(heads)))), rel=1e-3
    )


def test_ambient_field_term_is_the_offset_it_leaves_and_its_heading_error() -> None:
    bp, bm = reversal_fields()
    a = np.linalg.inv(PAPER_M)
    heads = []
    for c in range(3):
        ambient = SMALL * 1e-6 * np.eye(3)[:, c]  # 1 pT along lab c, read into the offsets
        res = solve_reversal(bp + ambient[:, None], bm + ambient[:, None])
        np.testing.assert_allclose(res.offset_v, OFFSET_V + PAPER_M @ ambient, rtol=0, atol=1e-15)
        np.testing.assert_allclose(res.sensitivity_matrix_v_per_t, PAPER_M, rtol=1e-9)
        heads.append(heading_rms_deg(a, res.offset_v))
    b = budget(SystematicSpec(ambient_field_t=SMALL * 1e-6))
    assert b.ambient_field.heading_deg == pytest.approx(
        float(np.sqrt(np.sum(np.square(heads)))), rel=1e-4
    )
    np.testing.assert_allclose(b.ambient_field.inter_axis_angles_deg, 0.0, atol=0)
    # Size: 30 nT per component against the 25 uT horizontal field is 1.2 mrad = 0.069 deg rms.
    big = budget(SystematicSpec(ambient_field_t=30e-9))
    assert big.ambient_field.heading_deg == pytest.approx(math.degrees(30e-9 / 25e-6), rel=1e-3)


def test_drift_term_matches_a_drifting_field_over_the_default_sequences() -> None:
    duration = 60.0
    rate = SMALL * 1e-6  # T/s
    bp, bm = reversal_fields()
    # Reversal default: +x, -x, +y, -y, +z, -z at the centres of six equal slots.
    times = (np.arange(6) + 0.5) * duration / 6
    tau = times - times.mean()
    ref = figures_of(PAPER_M)
    changes = []
    for c in range(3):
        drift = rate * np.eye(3)[:, c][:, None] * tau[None, :]  # (3, 6), in state order
        plus = bp + drift[:, [0, 2, 4]]
        minus = bm + drift[:, [1, 3, 5]]
        changes.append(figures_of(solve_reversal(plus, minus).sensitivity_matrix_v_per_t) - ref)
    b = budget(SystematicSpec(ambient_drift_t_per_s=rate))
    np.testing.assert_allclose(flat(b.ambient_drift), rss(changes), rtol=1e-4, atol=1e-15)
    assert any("default sequence" in n for n in b.notes)
    # Paper default: the zero-field state (the offsets), then +x, +y, +z.
    times = (np.arange(4) + 0.5) * duration / 4
    tau = times - times.mean()
    changes = []
    for c in range(3):
        field = np.column_stack([np.zeros(3), B_REF * np.eye(3)])
        field = field + rate * np.eye(3)[:, c][:, None] * tau[None, :]
        v = PAPER_M @ field + OFFSET_V[:, None]
        m = paper_three_field(np.full(3, B_REF), v[:, 1:], v[:, 0]).sensitivity_matrix_v_per_t
        changes.append(figures_of(m) - ref)
    bp_budget = budget(SystematicSpec(ambient_drift_t_per_s=rate), method="paper")
    np.testing.assert_allclose(flat(bp_budget.ambient_drift), rss(changes), rtol=1e-4, atol=1e-15)


def test_drift_term_with_the_fields_and_times_of_a_least_squares_run() -> None:
    axes = [s * np.eye(3)[:, j] for j in range(3) for s in (1.0, -1.0)]
    corners = [np.array(c) / math.sqrt(3) for c in itertools.product((-1.0, 1.0), repeat=3)]
    fields = B_REF * np.column_stack(axes + corners)
    times = np.linspace(0.0, 70.0, fields.shape[1]) ** 1.2  # uneven spacing
    rate = SMALL * 1e-6
    ref = figures_of(PAPER_M)
    changes = []
    for c in range(3):
        true = fields + rate * np.eye(3)[:, c][:, None] * (times - times.mean())[None, :]
        m = least_squares(fields, PAPER_M @ true + OFFSET_V[:, None]).sensitivity_matrix_v_per_t
        changes.append(figures_of(m) - ref)
    b = budget(
        SystematicSpec(ambient_drift_t_per_s=rate), method="lsq", fields_t=fields, times_s=times
    )
    np.testing.assert_allclose(flat(b.ambient_drift), rss(changes), rtol=1e-4, atol=1e-15)
    with pytest.raises(CalibrationError, match="both fields_t"):
        budget(SystematicSpec(ambient_drift_t_per_s=rate), method="lsq", fields_t=fields)


def test_stage_angle_adds_to_the_heading_directly() -> None:
    b = budget(SystematicSpec(stage_angle_deg=0.01))
    assert b.stage_angle.heading_deg == pytest.approx(0.01, rel=1e-12)
    np.testing.assert_allclose(flat(b.stage_angle), 0.0, atol=0)


# -- other methods -------------------------------------------------------------------------------


def _coil_separation_data() -> tuple[Array, Array, Array, Array]:
    orientations = [(a, "upright") for a in (0.0, 90.0, 180.0, 270.0)]
    orientations += [(0.0, "flipped-x"), (0.0, "side-x")]
    cur = np.column_stack(
        [np.zeros(3)] + [s * 0.5 * np.eye(3)[:, j] for j in range(3) for s in (1.0, -1.0)]
    )
    rot = np.array([orientation_matrix(a, m) for a, m in orientations for _ in range(7)])  # type: ignore[arg-type]
    cur = np.tile(cur, len(orientations))
    c = 1e-4 * np.eye(3)
    v = np.stack([PAPER_M @ rot[k].T @ (c @ cur[:, k]) for k in range(rot.shape[0])], axis=1)
    return rot, cur, v + OFFSET_V[:, None], c


def test_coil_separation_budget_uses_its_jacobians_and_drops_what_it_measures() -> None:
    rot, cur, v, c = _coil_separation_data()
    sigma = np.linalg.norm(PAPER_M, axis=1) * E_T / math.sqrt(2.0)
    res = separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=c, sigma_v=sigma)
    m = res.sensitivity_matrix_v_per_t
    spec = SystematicSpec(
        coil_constant_rel=1e-3,
        coil_axis_deg=0.05,
        ambient_field_t=30e-9,
        stage_angle_deg=math.degrees(SMALL),
    )
    kw = {"reference_field_t": B_REF, "duration_s": 42.0, "method": "coil-separation"}
    with pytest.raises(CalibrationError, match="stage_angle_jacobian"):
        uncertainty_budget(m, res.sensor_covariance, spec, **kw)  # type: ignore[arg-type]
    b = uncertainty_budget(
        m,
        res.sensor_covariance,
        spec,
        stage_angle_jacobian=res.stage_angle_jacobian,
        earth_field_t=EARTH_T,
        **kw,  # type: ignore[arg-type]
    )
    # Measured by the fit: no coil-axis or ambient-field term; the constants' mean scales M only.
    np.testing.assert_allclose(flat(b.coil_axis), 0.0, atol=0)
    np.testing.assert_allclose(flat(b.ambient_field), 0.0, atol=0)
    np.testing.assert_allclose(b.coil_constant.inter_axis_angles_deg, 0.0, atol=1e-12)
    np.testing.assert_allclose(
        b.coil_constant.sensitivity_v_per_t,
        np.linalg.norm(m, axis=1) * 1e-3 / math.sqrt(3),
        rtol=1e-12,
    )
    # The stage term: each orientation really turned by SMALL rad, refitted (fixed weights).
    ref = figures_of(m)
    changes = []
    for g in range(res.n_orientations):
        turned = rot.copy()
        members = np.array(res.orientation_of_state) == g
        extra = orientation_matrix(math.degrees(SMALL))
        turned[members] = extra @ rot[members]
        vt = np.stack(
            [PAPER_M @ turned[k].T @ (c @ cur[:, k]) for k in range(rot.shape[0])], axis=1
        )
        refit = separate_coil_errors(
            rot, cur, vt + OFFSET_V[:, None], nominal_coil_t_per_a=c, sigma_v=sigma
        )
        changes.append(figures_of(refit.sensitivity_matrix_v_per_t) - ref)
    np.testing.assert_allclose(flat(b.stage_angle), rss(changes), rtol=1e-3, atol=1e-13)
    assert any("measures the constants' ratios" in n for n in b.notes)
    # Drift: declared without the result's Jacobian is refused; the fitted drift's is zero.
    with pytest.raises(CalibrationError, match="drift_jacobian"):
        uncertainty_budget(m, None, SystematicSpec(ambient_drift_t_per_s=1e-11), **kw)  # type: ignore[arg-type]
    t = np.arange(rot.shape[0], dtype=float)
    fitted = separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=c, sigma_v=sigma, times_s=t)
    zero = uncertainty_budget(
        m,
        None,
        SystematicSpec(ambient_drift_t_per_s=1e-11),
        drift_jacobian=fitted.drift_jacobian,
        **kw,  # type: ignore[arg-type]
    )
    np.testing.assert_allclose(flat(zero.ambient_drift), 0.0, atol=0)


def test_scalar_and_ellipsoid_budgets_have_only_the_magnitude_scale() -> None:
    spec = SystematicSpec(coil_constant_rel=1e-3, coil_axis_deg=0.05, field_magnitude_rel=2e-4)
    for method in ("scalar", "ellipsoid"):
        b = budget(spec, method=method)
        np.testing.assert_allclose(flat(b.coil_constant), 0.0, atol=0)
        np.testing.assert_allclose(flat(b.coil_axis), 0.0, atol=0)
        np.testing.assert_allclose(
            b.field_magnitude.sensitivity_v_per_t,
            2e-4 * np.linalg.norm(PAPER_M, axis=1),
            rtol=1e-12,
        )
        np.testing.assert_allclose(b.field_magnitude.inter_axis_angles_deg, 0.0, atol=1e-12)
        assert any("field_magnitude_rel" in n for n in b.notes)
        drift = budget(SystematicSpec(ambient_drift_t_per_s=1e-11), method=method)
        np.testing.assert_allclose(flat(drift.ambient_drift), 0.0, atol=0)
        assert any("fold the drift" in n for n in drift.notes)
    # For the coil methods the magnitude term does not exist.
    np.testing.assert_allclose(flat(budget(spec).field_magnitude), 0.0, atol=0)


# -- the result ----------------------------------------------------------------------------------


def test_budget_dict_is_keyed_by_term_and_round_trips() -> None:
    sigma = np.linalg.norm(PAPER_M, axis=1) * E_T
    bp, bm = reversal_fields()
    res = reversal(bp, PAPER_M @ bp, bm, PAPER_M @ bm, sigma_v=sigma)
    spec = SystematicSpec(
        coil_constant_rel=1e-3,
        coil_axis_deg=0.05,
        ambient_field_t=30e-9,
        ambient_drift_t_per_s=1.667e-11,
        stage_angle_deg=0.01,
    )
    b = uncertainty_budget(
        res.sensitivity_matrix_v_per_t,
        res.parameter_covariance,
        spec,
        reference_field_t=B_REF,
        duration_s=6.0,
        method="reversal",
        earth_field_t=EARTH_T,
        noise_density_t_per_rthz=40e-12,
    )
    d = b.to_dict()
    for key in ("value", *TERMS, "total", "systematics", "method", "notes"):
        assert key in d
    assert b.terms == TERMS
    back = UncertaintyBudget.from_json(b.to_json())
    assert back == b
    item = b.itemised("inter_axis_angles_deg")
    assert set(item) == {*TERMS, "total"}
    parts = np.array([item[t] for t in TERMS])
    np.testing.assert_allclose(item["total"], np.sqrt(np.sum(parts**2, axis=0)), rtol=1e-12)
    heading = b.itemised("heading_deg")
    assert heading["total"] == pytest.approx(
        math.sqrt(sum(h**2 for t, h in heading.items() if t != "total")), rel=1e-12
    )
    assert b.value.heading_deg is None
    np.testing.assert_allclose(b.value.transfer_matrix_t_per_v, res.transfer_matrix_t_per_v)
    # The paper's coil: 0.05 deg axes dominate the angles (sqrt(2) x 0.05 deg = 255 arcsec).
    assert b.total.inter_axis_angles_deg == pytest.approx(np.full(3, 0.0707), rel=0.02)
    with pytest.raises(CalibrationError, match="not one of"):
        b.itemised("heading")


def test_bad_input_is_refused_with_the_cause() -> None:
    with pytest.raises(CalibrationError, match="coil_axis_deg = -1"):
        SystematicSpec(coil_axis_deg=-1.0)
    with pytest.raises(CalibrationError, match="stage_angle_deg = nan"):
        SystematicSpec(stage_angle_deg=math.nan)
    with pytest.raises(CalibrationError, match="must be a number"):
        SystematicSpec(coil_constant_rel=True)
    spec = SystematicSpec()
    kw = {"reference_field_t": B_REF, "duration_s": 6.0}
    with pytest.raises(ShapeError, match=r"\(12, 12\)"):
        uncertainty_budget(PAPER_M, np.eye(4), spec, **kw)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="reference_field_t = 0"):
        uncertainty_budget(PAPER_M, None, spec, reference_field_t=0.0, duration_s=6.0)
    with pytest.raises(CalibrationError, match="duration_s = -1"):
        uncertainty_budget(PAPER_M, None, spec, reference_field_t=B_REF, duration_s=-1.0)
    with pytest.raises(CalibrationError, match="'magic' is not one of"):
        uncertainty_budget(PAPER_M, None, spec, method="magic", **kw)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="no horizontal part"):
        uncertainty_budget(PAPER_M, None, spec, earth_field_t=[0.0, 0.0, -5e-5], **kw)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="SystematicSpec"):
        uncertainty_budget(PAPER_M, None, {"coil_axis_deg": 0.05}, **kw)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="must be > 0 on every axis"):
        uncertainty_budget(PAPER_M, None, spec, noise_density_t_per_rthz=[4e-11, 0.0, 4e-11], **kw)  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match=r"\(12, G\)"):
        uncertainty_budget(PAPER_M, None, spec, stage_angle_jacobian=np.zeros((9, 2)), **kw)  # type: ignore[arg-type]
    # No covariance: the noise term is zero, and the notes say so.
    b = uncertainty_budget(PAPER_M, None, spec, **kw)  # type: ignore[arg-type]
    np.testing.assert_allclose(flat(b.noise), 0.0, atol=0)
    assert b.noise.heading_deg is None
    assert any("no covariance" in n for n in b.notes)
