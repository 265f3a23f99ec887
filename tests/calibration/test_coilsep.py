"""Coil-error separation: exact on noiseless data, noise-limited on noisy data, honest on gauges.

Synthetic data follow the virtual bench's physics exactly (instruments/sim/bench.py): the lab
field is ``C i + b (+ d t)``, the sensor turned by ``R = Rz(angle) R_mount`` sees ``R^T B`` and
outputs ``M R^T B + o``. The noise of a state mean: a one-sided white density ``e_i`` (T/sqrt(Hz))
averaged for ``tau`` seconds has variance ``e_i^2 / (2 tau)``, so output i gets the 1-sigma
``S_i e_i / sqrt(2 tau)`` volts per state.

At these noise levels (1e-6 of the signal) the fit is linear in the noise to far better than the
tolerances, so its errors are Gaussian with the reported covariance; a 5-sigma bound fails by
chance with probability 6e-7 per comparison.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from scipy import stats

from calibration.coilsep import (
    CoilSeparationResult,
    ambient_blind_directions,
    commutant_basis,
    orientation_matrix,
    separate_coil_errors,
    stage_rotations,
)
from calibration.errors import (
    CalibrationError,
    GeometryError,
    IllConditionedError,
    NonFiniteError,
    ShapeError,
)
from calibration.geometry import axis_geometry
from calibration.solvers import paper_three_field
from calibration.uncertainty import noise_limited_angle_sigma_rad
from instruments.sim.bench import VirtualBench, rotation
from instruments.sim.scenario import CoilSpec, SensorSpec, load_scenario
from resources import resource_path

Array = npt.NDArray[np.float64]

PAPER_M = SensorSpec().matrix_v_per_t()
NOMINAL_C = CoilSpec().matrix_t_per_a()  # 1e-4 T/A along the lab axes: the certificate
# The coil of resources/scenarios/coil-errors.toml: each axis 0.05 deg off, constants 0.1 % off.
COIL_ERRORS = CoilSpec(
    constant_t_per_a=(1.001e-4, 0.999e-4, 1.001e-4),
    axis_direction_deg=((0.05, 89.95, 90.0), (90.0, 0.05, 89.95), (89.95, 90.0, 0.05)),
)
ERR_C = COIL_ERRORS.matrix_t_per_a()
E_T = np.array([36e-12, 52.5e-12, 43.2e-12])  # the paper's noise densities, T/sqrt(Hz)
OFFSET_V = np.array([1.2e-3, -0.8e-3, 0.5e-3])
AMBIENT_T = np.array([20e-9, -20e-9, 10e-9])  # 30 nT
DRIFT_T_PER_S = np.array([1.1111e-11, -1.1111e-11, 0.5556e-11])  # 1 nT/min
ORIENTATIONS = (
    (0.0, "upright"),
    (90.0, "upright"),
    (180.0, "upright"),
    (270.0, "upright"),
    (0.0, "flipped-x"),
    (0.0, "side-x"),
)
CURRENT_A = 0.5  # 50 uT with 1e-4 T/A
ARCSEC = 1.0 / 3600.0


def current_states() -> Array:
    """Return (3, 7): zero, then +/- CURRENT_A on x, y and z."""
    cols = [np.zeros(3)]
    for j in range(3):
        for sign in (1.0, -1.0):
            cols.append(sign * CURRENT_A * np.eye(3)[:, j])
    return np.column_stack(cols)


def states(orientations: tuple[tuple[float, str], ...] = ORIENTATIONS) -> tuple[Array, Array]:
    """Return rotations (K, 3, 3) and currents (3, K): every current state in every orientation."""
    cur = current_states()
    rot = [orientation_matrix(a, m) for a, m in orientations for _ in range(cur.shape[1])]  # type: ignore[arg-type]
    return np.array(rot), np.tile(cur, len(orientations))


def outputs(
    m: Array,
    c: Array,
    rot: Array,
    cur: Array,
    *,
    o: Array = OFFSET_V,
    b: Array = AMBIENT_T,
    d: Array | None = None,
    t: Array | None = None,
) -> Array:
    """Return (3, K) volts: M R_k^T (C i_k + b + d t_k) + o, the bench's physics."""
    field = c @ cur + b[:, None]
    if d is not None:
        assert t is not None
        field = field + d[:, None] * t[None, :]
    return np.stack([m @ rot[k].T @ field[:, k] for k in range(rot.shape[0])], axis=1) + o[:, None]


def state_sigma_v(m: Array, tau_s: float = 1.0) -> Array:
    """Return (3,) the 1-sigma of a tau-second state mean, S_i e_i / sqrt(2 tau) volts."""
    return np.linalg.norm(m, axis=1) * E_T / math.sqrt(2.0 * tau_s)


def angle_error_arcsec(result: CoilSeparationResult, m_true: Array) -> Array:
    true = axis_geometry(m_true).inter_axis_angles_deg
    return (result.sensor_axes.inter_axis_angles_deg - true) / ARCSEC


# -- orientations --------------------------------------------------------------------------------


def test_orientation_matrix_is_the_benchs_rotation() -> None:
    for mount in ("upright", "flipped-x", "side-x"):
        for angle in (0.0, 33.0, 90.0, 180.0, 271.5):
            np.testing.assert_allclose(
                orientation_matrix(angle, mount), rotation(angle, mount), atol=1e-15
            )
    rots = stage_rotations([0.0, 90.0], ["upright", "side-x"])
    np.testing.assert_allclose(rots[1], rotation(90.0, "side-x"), atol=1e-15)
    assert stage_rotations([0.0, 90.0, 180.0], "flipped-x").shape == (3, 3, 3)
    with pytest.raises(ShapeError, match="2 entries but mounts has 3"):
        stage_rotations([0.0, 90.0], ["upright", "upright", "side-x"])
    with pytest.raises(CalibrationError, match="'sideways' is not one of"):
        orientation_matrix(0.0, "sideways")  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="finite"):
        orientation_matrix(math.nan)


# -- gauge freedoms ------------------------------------------------------------------------------


def test_commutant_shrinks_to_the_scale_only_with_a_side_mount() -> None:
    z_only = stage_rotations([0.0, 90.0, 180.0, 270.0], "upright")
    with_flip = np.concatenate([z_only, stage_rotations([0.0], "flipped-x")])
    full = np.concatenate([with_flip, stage_rotations([0.0], "side-x")])
    # Rotations about z commute with a z scale, an x-y scale and rotations about z: dimension 3.
    assert commutant_basis(z_only).shape[0] == 3
    # A flip about x removes the rotation: G = diag(a, a, c) is left (dimension 2).
    basis = commutant_basis(with_flip)
    assert basis.shape[0] == 2
    for g in basis:
        np.testing.assert_allclose(g, np.diag(np.diag(g)), atol=1e-12)
        assert abs(g[0, 0] - g[1, 1]) < 1e-12
    # Tilting z into y leaves the identity alone: the overall scale.
    (g,) = commutant_basis(full)
    np.testing.assert_allclose(g / g[0, 0], np.eye(3), atol=1e-12)
    # The ambient field along z reads the same in every z rotation; the flip separates it.
    blind = ambient_blind_directions(z_only)
    assert blind.shape == (1, 3)
    np.testing.assert_allclose(np.abs(blind[0]), [0.0, 0.0, 1.0], atol=1e-12)
    assert ambient_blind_directions(with_flip).shape[0] == 0


def test_diag_gauge_is_invisible_without_the_side_mount_and_visible_with_it() -> None:
    # The claim of docs/decisions/coil-separation-gauge.md, checked on the model itself.
    g = np.diag([1.0, 1.0, 1.01])
    g_inv = np.linalg.inv(g)
    rot, cur = states(ORIENTATIONS[:5])  # z rotations and the flip about x
    v = outputs(PAPER_M, ERR_C, rot, cur)
    v_gauge = outputs(PAPER_M @ g, g_inv @ ERR_C, rot, cur, b=g_inv @ AMBIENT_T)
    np.testing.assert_allclose(v_gauge, v, rtol=0, atol=1e-15)
    # ... and it changes the sensor's angles by far more than the target (10 arcsec):
    moved = (
        axis_geometry(PAPER_M @ g).inter_axis_angles_deg
        - axis_geometry(PAPER_M).inter_axis_angles_deg
    )
    assert np.max(np.abs(moved)) > 10 * ARCSEC
    rot, cur = states()
    v = outputs(PAPER_M, ERR_C, rot, cur)
    v_gauge = outputs(PAPER_M @ g, g_inv @ ERR_C, rot, cur, b=g_inv @ AMBIENT_T)
    assert np.max(np.abs(v_gauge - v)) > 1e-4  # the side-x states see the difference (V)


@pytest.mark.parametrize(
    ("orientations", "pattern"),
    [
        (ORIENTATIONS[:4], r"2 continuous gauge freedom\(s\).*along \(0, 0, 1\).*side-x at 0 deg"),
        (ORIENTATIONS[:5], r"1 continuous gauge freedom\(s\).*diag\(.*side-x at 0 deg"),
        (((0.0, "upright"), (0.0, "flipped-x"), (0.0, "side-x")), r"upright at 90 deg"),
    ],
)
def test_orientation_sets_that_leave_a_gauge_are_refused(
    orientations: tuple[tuple[float, str], ...], pattern: str
) -> None:
    rot, cur = states(orientations)
    v = outputs(PAPER_M, ERR_C, rot, cur)
    with pytest.raises(GeometryError, match=pattern):
        separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=NOMINAL_C)


# -- round trips ---------------------------------------------------------------------------------


def test_noiseless_data_give_the_truth_up_to_the_certificates_scale() -> None:
    rot, cur = states()
    v = outputs(PAPER_M, ERR_C, rot, cur)
    res = separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=NOMINAL_C)
    # The one gauge: the mean fitted constant is the certificate's 1e-4 T/A, so everything is
    # the truth rescaled by a = mean(true constants) / 1e-4 (M a, C / a, b / a).
    a = np.mean(COIL_ERRORS.constant_t_per_a) / 1e-4
    np.testing.assert_allclose(res.sensitivity_matrix_v_per_t, PAPER_M * a, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.coil_matrix_t_per_a, ERR_C / a, rtol=0, atol=1e-13 * 1e-4)
    np.testing.assert_allclose(res.ambient_t, AMBIENT_T / a, rtol=1e-7, atol=1e-16)
    np.testing.assert_allclose(res.offset_v, OFFSET_V, rtol=0, atol=1e-12)
    assert np.mean(res.coil_constant_t_per_a) == pytest.approx(1e-4, rel=1e-12)
    # Angles are scale-free: the sensor's and the coil's come out exactly.
    np.testing.assert_allclose(angle_error_arcsec(res, PAPER_M), 0.0, atol=1e-5)
    np.testing.assert_allclose(
        res.coil_inter_axis_angles_deg,
        axis_geometry(ERR_C.T).inter_axis_angles_deg,
        rtol=0,
        atol=1e-9,
    )
    assert "certificate" in res.gauge
    assert res.gauge_scale_t_per_a == pytest.approx(1e-4)
    assert res.n_orientations == 6
    assert res.orientation_of_state[:8] == (0, 0, 0, 0, 0, 0, 0, 1)
    assert res.noise_source == "residuals"
    assert np.max(np.abs(res.residuals_v)) < 1e-12


def test_coil_axis_errors_leave_the_sensor_angles_within_10_arcsec() -> None:
    """The issue's target: 0.05 deg coil axis errors, 30 nT ambient drifting 1 nT/min."""
    rot, cur = states()
    k = cur.shape[1]
    t = 1.5 * np.arange(k)  # 1 s average plus settling per state
    sigma = state_sigma_v(PAPER_M)
    rng = np.random.default_rng(2024)
    v = outputs(PAPER_M, ERR_C, rot, cur, d=DRIFT_T_PER_S, t=t)
    v = v + sigma[:, None] * rng.standard_normal(v.shape)
    res = separate_coil_errors(
        rot, cur, v, nominal_coil_t_per_a=NOMINAL_C, sigma_v=sigma, times_s=t
    )
    err = angle_error_arcsec(res, PAPER_M)
    sig = res.sensor_axes.inter_axis_angles_sigma_deg / ARCSEC
    assert np.max(np.abs(err)) < 10.0
    assert np.all(np.abs(err) < 5 * sig)
    assert np.all(sig < 1.0)  # noise-limited: ~0.05 arcsec here
    # The coil's own non-orthogonality (0.05 deg) is measured, within its 1-sigma.
    coil_true = axis_geometry(ERR_C.T).inter_axis_angles_deg
    coil_err = res.coil_inter_axis_angles_deg - coil_true
    assert np.all(np.abs(coil_err) < 5 * res.coil_axes.inter_axis_angles_sigma_deg)
    a = np.mean(COIL_ERRORS.constant_t_per_a) / 1e-4
    cov = res.parameter_covariance
    names = res.parameter_names
    # With the drift fitted, b is the ambient field at the mean state time.
    b_mean_time = AMBIENT_T + DRIFT_T_PER_S * t.mean()
    for axis in range(3):
        idx = names.index(f"b_{'xyz'[axis]}")
        assert abs(res.ambient_t[axis] - b_mean_time[axis] / a) < 5 * math.sqrt(cov[idx, idx])
    assert res.ambient_drift_t_per_s is not None
    for axis in range(3):
        idx = names.index(f"d_{'xyz'[axis]}")
        assert abs(res.ambient_drift_t_per_s[axis] - DRIFT_T_PER_S[axis] / a) < 5 * math.sqrt(
            cov[idx, idx]
        )
    # chi-square per output with dof / 3 degrees of freedom: inside its 1e-6 quantiles.
    nu = res.dof / 3
    assert res.reduced_chi2 is not None
    lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], nu) / nu
    assert np.all((res.reduced_chi2 > lo) & (res.reduced_chi2 < hi))

    # The paper's method on the upright 0 deg states of the same data: B_ref taken as the
    # certificate's field, so M_paper = M C C_nom^-1 (the offsets, read at zero current, cancel
    # the ambient field), and its angles are off by the coil's error, not by noise.
    v_cal = v[:, [1, 3, 5]]
    paper = paper_three_field(np.full(3, 1e-4 * CURRENT_A), v_cal, v[:, 0])
    paper_err = axis_geometry(paper.sensitivity_matrix_v_per_t).inter_axis_angles_deg
    paper_err = (paper_err - axis_geometry(PAPER_M).inter_axis_angles_deg) / ARCSEC
    predicted = axis_geometry(PAPER_M @ ERR_C @ np.linalg.inv(NOMINAL_C)).inter_axis_angles_deg
    predicted = (predicted - axis_geometry(PAPER_M).inter_axis_angles_deg) / ARCSEC
    # Noise of the paper's angles: 3 states, each entry sigma / B: far below 1 arcsec; the
    # drift over 6 states (9 s) adds < 0.1 nT / 50 uT = 0.4 arcsec.
    np.testing.assert_allclose(paper_err, predicted, atol=1.0)
    assert np.max(np.abs(paper_err)) > 100.0  # the coil's 0.05 deg = 180 arcsec


def test_reported_sigma_matches_the_scatter_and_the_noise_limit_over_seeds() -> None:
    """Ideal coil: scatter within 1.5x the noise limit, reported 1-sigma within 20 %."""
    rot, cur = states()
    k = cur.shape[1]
    sigma = state_sigma_v(PAPER_M)
    v0 = outputs(PAPER_M, NOMINAL_C, rot, cur)
    n_seeds = 120
    thetas = np.empty((n_seeds, 3))
    reported = np.empty((n_seeds, 3))
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        v = v0 + sigma[:, None] * rng.standard_normal(v0.shape)
        res = separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=NOMINAL_C, sigma_v=sigma)
        thetas[seed] = res.sensor_axes.inter_axis_angles_deg
        assert res.sensor_axes.inter_axis_angles_sigma_deg is not None
        reported[seed] = res.sensor_axes.inter_axis_angles_sigma_deg
    scatter = thetas.std(axis=0, ddof=1)
    # The sample standard deviation of 120 Gaussian draws has a relative 1-sigma of
    # 1 / sqrt(2 * 119) = 6.5 %, so 20 % is a 3-sigma band; the reported sigma hardly varies.
    np.testing.assert_allclose(reported.mean(axis=0), scatter, rtol=0.2)
    # The noise limit sqrt(3) e / (B sqrt(T)) with T the averaging time of all K states (1 s
    # each) and e the rms of the pair's densities.
    pairs = ((0, 1), (1, 2), (2, 0))
    limit = np.array(
        [
            math.degrees(
                noise_limited_angle_sigma_rad(
                    math.sqrt((E_T[i] ** 2 + E_T[j] ** 2) / 2), 1e-4 * CURRENT_A, float(k)
                )
            )
            for i, j in pairs
        ]
    )
    assert np.all(scatter < 1.5 * limit)


# -- drift and stage-angle Jacobians -------------------------------------------------------------


def test_drift_is_fitted_with_times_and_its_jacobian_predicts_the_bias_without() -> None:
    rot, cur = states()
    t = 2.0 * np.arange(cur.shape[1])
    # Fixed weights in every fit: a response to a data change is only defined for given weights
    # (noiseless residuals would give each fit its own arbitrary ones).
    kw = {"nominal_coil_t_per_a": NOMINAL_C, "sigma_v": state_sigma_v(PAPER_M)}
    v = outputs(PAPER_M, ERR_C, rot, cur, d=DRIFT_T_PER_S, t=t)
    fitted = separate_coil_errors(rot, cur, v, times_s=t, **kw)
    a = np.mean(COIL_ERRORS.constant_t_per_a) / 1e-4
    assert fitted.ambient_drift_t_per_s is not None
    np.testing.assert_allclose(fitted.ambient_drift_t_per_s, DRIFT_T_PER_S / a, rtol=1e-6)
    assert fitted.drift_jacobian is not None
    assert np.all(fitted.drift_jacobian == 0)
    # Not fitted: the estimate is biased by the drift, to first order by drift_jacobian @ d,
    # with d in the fit's field scale (the certificate's: the truth / a).
    biased = separate_coil_errors(rot, cur, v, times_s=t, fit_drift=False, **kw)
    assert biased.ambient_drift_t_per_s is None
    assert biased.drift_jacobian is not None
    clean = separate_coil_errors(rot, cur, outputs(PAPER_M, ERR_C, rot, cur), **kw)
    got = np.column_stack([biased.sensitivity_matrix_v_per_t, biased.offset_v]).ravel()
    ref = np.column_stack([clean.sensitivity_matrix_v_per_t, clean.offset_v]).ravel()
    predicted = biased.drift_jacobian @ (DRIFT_T_PER_S / a)
    # The model is bilinear: the second-order remainder is ~ the relative change of the fitted
    # parameters, 1e-5 or less here.
    np.testing.assert_allclose(got - ref, predicted, rtol=1e-4, atol=1e-12)
    assert np.max(np.abs(predicted)) > 1e-8  # a drift of 1 nT/min over 84 s is visible
    assert separate_coil_errors(rot, cur, v, **kw).drift_jacobian is None


def test_stage_angle_jacobian_predicts_a_mis_turned_orientation() -> None:
    rot, cur = states()
    kw = {"nominal_coil_t_per_a": NOMINAL_C, "sigma_v": state_sigma_v(PAPER_M)}
    clean = separate_coil_errors(rot, cur, outputs(PAPER_M, ERR_C, rot, cur), **kw)
    eps = 1e-5  # rad: orientation 1 (upright 90 deg) was really at 90 deg + eps
    turned = rot.copy()
    members = np.array(clean.orientation_of_state) == 1
    turned[members] = orientation_matrix(90.0 + math.degrees(eps), "upright")
    res = separate_coil_errors(rot, cur, outputs(PAPER_M, ERR_C, turned, cur), **kw)
    got = np.column_stack([res.sensitivity_matrix_v_per_t, res.offset_v]).ravel()
    ref = np.column_stack([clean.sensitivity_matrix_v_per_t, clean.offset_v]).ravel()
    predicted = clean.stage_angle_jacobian[:, 1] * eps
    assert clean.stage_angle_jacobian.shape == (12, 6)
    # First order: the relative second-order remainder is ~eps = 1e-5.
    np.testing.assert_allclose(
        got - ref, predicted, rtol=1e-3, atol=1e-3 * np.max(np.abs(predicted))
    )
    assert np.max(np.abs(predicted[[0, 1, 2, 4, 5, 6, 8, 9, 10]])) > 1e-3  # V/T: it matters


# -- the virtual bench ---------------------------------------------------------------------------


def test_on_the_virtual_bench_with_coil_errors() -> None:
    """The coil-errors scenario: coil 0.05 deg off, 30 nT drifting, offsets, 1/f noise, 16 bits."""
    sc = load_scenario(resource_path("scenarios", "coil-errors.toml"))
    bench = VirtualBench(sc)
    truth = bench.truth()
    for axis in range(3):
        bench.set_output(axis, True)
    bench.start_acquisition()
    settle = math.ceil(2 * sc.coil.settle_s * bench.rate_hz) + 1
    rot, cur, v, t = [], [], [], []
    for angle, mount in ORIENTATIONS:
        bench.set_orientation(angle, "coil", mount)  # type: ignore[arg-type]
        for i in current_states().T:
            bench.set_coil_currents(i)
            bench.acquire(settle)
            block = bench.acquire(1000)
            rot.append(orientation_matrix(angle, mount))  # type: ignore[arg-type]
            cur.append(i)
            v.append(block.data_v.mean(axis=1))
            t.append(float(block.times_s().mean()))
    bench.stop_acquisition()
    res = separate_coil_errors(
        np.array(rot), np.array(cur).T, np.array(v).T, nominal_coil_t_per_a=NOMINAL_C, times_s=t
    )
    assert np.max(np.abs(angle_error_arcsec(res, truth.matrix_v_per_t))) < 10.0
    coil_err = (
        res.coil_inter_axis_angles_deg
        - axis_geometry(truth.coil_matrix_t_per_a.T).inter_axis_angles_deg
    )
    assert np.max(np.abs(coil_err)) < 10 * ARCSEC  # against the coil's 180 arcsec
    np.testing.assert_allclose(res.offset_v, truth.offset_v, rtol=0, atol=1e-6)


# -- bad input -----------------------------------------------------------------------------------


def test_bad_input_is_refused_with_the_cause() -> None:
    rot, cur = states()
    v = outputs(PAPER_M, ERR_C, rot, cur)
    kw = {"nominal_coil_t_per_a": NOMINAL_C}
    with pytest.raises(ShapeError, match=r"\(K, 3, 3\)"):
        separate_coil_errors(rot[:, 0], cur, v, **kw)
    with pytest.raises(ShapeError, match="one rotation per state"):
        separate_coil_errors(rot[:-1], cur, v, **kw)
    with pytest.raises(ShapeError, match="column"):
        separate_coil_errors(rot, cur[:, :-1], v, **kw)
    bad = rot.copy()
    bad[3] = np.diag([1.0, 1.0, -1.0])  # a mirror, not a rotation
    with pytest.raises(CalibrationError, match=r"rotations\[3\] is not a proper rotation"):
        separate_coil_errors(bad, cur, v, **kw)
    nan = v.copy()
    nan[1, 5] = np.nan
    with pytest.raises(NonFiniteError, match="output 2"):
        separate_coil_errors(rot, cur, nan, **kw)
    with pytest.raises(GeometryError, match="at least"):
        separate_coil_errors(rot[:7], cur[:, :7], v[:, :7], **kw)
    with pytest.raises(IllConditionedError, match="nominal_coil_t_per_a"):
        separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=np.diag([1e-4, 1e-4, 0.0]))
    with pytest.raises(CalibrationError, match="sigma_v must be > 0"):
        separate_coil_errors(rot, cur, v, sigma_v=[1e-6, 0.0, 1e-6], **kw)
    # Currents on coil x only: the sensor sees them in the x-y plane in every orientation here.
    x_only = cur * np.array([1.0, 0.0, 0.0])[:, None]
    with pytest.raises(GeometryError, match="do not span three dimensions"):
        separate_coil_errors(rot, x_only, outputs(PAPER_M, ERR_C, rot, x_only), **kw)
    # Currents on x and y only: the fields span 3-D, but nothing fixes the coil's z column.
    no_z = cur * np.array([1.0, 1.0, 0.0])[:, None]
    with pytest.raises(IllConditionedError, match=r"do not determine the combination.*C[xyz]3"):
        separate_coil_errors(rot, no_z, outputs(PAPER_M, ERR_C, rot, no_z), **kw)


def test_result_round_trips_through_json() -> None:
    rot, cur = states()
    rng = np.random.default_rng(5)
    sigma = state_sigma_v(PAPER_M)
    v = outputs(PAPER_M, ERR_C, rot, cur) + sigma[:, None] * rng.standard_normal((3, cur.shape[1]))
    res = separate_coil_errors(rot, cur, v, nominal_coil_t_per_a=NOMINAL_C, sigma_v=sigma)
    back = CoilSeparationResult.from_json(res.to_json())
    assert back == res
    assert back.parameter_names == res.parameter_names
    # Upright at 0 deg the sensor frame is the lab frame: A (v - o) is the field, in the
    # certificate's scale (the truth / a). Noise: one state's ~40 pT plus A's and o's errors of
    # the same order (the fit averages 42 states): 5e-10 T is > 5 sigma.
    a = np.mean(COIL_ERRORS.constant_t_per_a) / 1e-4
    b = res.calibrate(v[:, :7])
    np.testing.assert_allclose(b, (ERR_C @ cur[:, :7] + AMBIENT_T[:, None]) / a, rtol=0, atol=5e-10)
