"""The solvers: exact on noiseless data, noise-limited on noisy data, and loud on bad input.

Noise model of the simulated data: each state mean (or sample) gets independent Gaussian noise
of 1-sigma ``sigma_v`` per output, then is rounded to an ADC step ``q <= sigma_v``. For a step no
larger than the noise, the rounding error is uniform on +/- q/2 and independent of the signal to
better than exp(-2 pi^2 sigma^2 / q^2) < 3e-9 (the first Fourier term of the rounding error), so
it adds variance q^2 / 12: sigma_eff^2 = sigma_v^2 + q^2 / 12.

Every estimator here is linear in the outputs, p_i = E^T v_i, so its errors are Gaussian with
covariance sigma_eff^2 E^T E (derived per method below, independently of the code). A tolerance of
5 sigma per parameter fails by chance with probability 6e-7 per comparison.
"""

from __future__ import annotations

import re

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.errors import (
    CalibrationError,
    GeometryError,
    IllConditionedError,
    NonFiniteError,
    ShapeError,
    SignalTooSmallError,
)
from calibration.geometry import axis_geometry
from calibration.solvers import TransferResult, least_squares, paper_three_field, reversal

Array = npt.NDArray[np.float64]


def random_sensor(rng: np.random.Generator) -> tuple[Array, Array]:
    """Return a random M (3, 3) V/T and o (3,) V: S in [500, 5000], axes within ~6 deg of +/-x,
    +/-y, +/-z (signs random, as a coil wound the other way gives), offsets within +/-0.5 V."""
    s = rng.uniform(500.0, 5000.0, 3)
    signs = rng.choice([-1.0, 1.0], 3)
    n = np.eye(3) * signs[:, None] + rng.normal(0.0, 0.06, (3, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    return s[:, None] * n, rng.uniform(-0.5, 0.5, 3)


def quantise(v: Array, step_v: float) -> Array:
    return v if step_v == 0 else np.round(v / step_v) * step_v


def tilted_pairs(rng: np.random.Generator, field_t: float) -> tuple[Array, Array]:
    """Return +B, -B states (3, 3): tilted up to ~10 deg off the axes, |-B| within 20 % of |+B|."""
    plus = field_t * (np.eye(3) + rng.normal(0.0, 0.1, (3, 3)))
    minus = -plus * rng.uniform(0.8, 1.2, 3)[None, :] + field_t * rng.normal(0.0, 0.05, (3, 3))
    return plus, minus


# ---------------------------------------------------------------------------------------------
# Exact on noiseless data


def test_paper_method_is_eq_4_exactly() -> None:
    rng = np.random.default_rng(1)
    m, o = random_sensor(rng)
    b_ref = np.array([30e-6, 50e-6, 70e-6])
    v_cal = m * b_ref + o[:, None]
    result = paper_three_field(b_ref, v_cal, o)
    expected_a = np.diag(b_ref) @ np.linalg.inv(v_cal - o[:, None])  # A = B_ref V_cal^-1
    np.testing.assert_allclose(result.transfer_matrix_t_per_v, expected_a, rtol=1e-12)
    np.testing.assert_allclose(result.sensitivity_matrix_v_per_t, m, rtol=1e-12)
    np.testing.assert_allclose(result.offset_v, o)
    assert result.method == "paper" and result.n_states == 3 and result.dof == 0
    assert result.parameter_covariance is None and result.noise_source == "none"
    # B_ref as the (3, 3) diagonal matrix of eq. 2 gives the same.
    same = paper_three_field(np.diag(b_ref), v_cal, o)
    np.testing.assert_array_equal(same.transfer_matrix_t_per_v, result.transfer_matrix_t_per_v)
    # Without offsets the paper's eq. 4 takes V_cal as it is.
    raw = paper_three_field(b_ref, v_cal)
    np.testing.assert_allclose(raw.transfer_matrix_t_per_v, np.diag(b_ref) @ np.linalg.inv(v_cal))
    np.testing.assert_array_equal(raw.offset_v, np.zeros(3))


def test_reversal_cancels_offsets_and_ambient_on_tilted_unequal_fields() -> None:
    rng = np.random.default_rng(2)
    m, o = random_sensor(rng)
    plus, minus = tilted_pairs(rng, 50e-6)
    ambient = np.array([12e-6, -3e-6, 40e-6])
    v_plus = m @ (plus + ambient[:, None]) + o[:, None]
    v_minus = m @ (minus + ambient[:, None]) + o[:, None]
    result = reversal(plus, v_plus, minus, v_minus)
    np.testing.assert_allclose(result.sensitivity_matrix_v_per_t, m, rtol=1e-10)
    np.testing.assert_allclose(result.transfer_matrix_t_per_v @ m, np.eye(3), atol=1e-10)
    # Unknown ambient: the offset is what the sensor reads at zero coil current, o + M b_amb.
    np.testing.assert_allclose(result.offset_v, o + m @ ambient, atol=1e-12)
    known = reversal(plus, v_plus, minus, v_minus, ambient_t=ambient)
    np.testing.assert_allclose(known.offset_v, o, atol=1e-12)
    assert result.method == "reversal" and result.n_states == 6 and result.dof == 2


def test_least_squares_is_exact_and_calibrate_inverts_the_model() -> None:
    rng = np.random.default_rng(3)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 50e-6, (3, 9))
    result = least_squares(b, m @ b + o[:, None])
    np.testing.assert_allclose(result.sensitivity_matrix_v_per_t, m, rtol=1e-10)
    np.testing.assert_allclose(result.offset_v, o, atol=1e-12)
    b_new = rng.normal(0.0, 50e-6, (3, 5))
    np.testing.assert_allclose(result.calibrate(m @ b_new + o[:, None]), b_new, atol=1e-16)
    assert result.dof == 5 and result.n_states == 9
    np.testing.assert_allclose(result.condition_number, np.linalg.cond(m), rtol=1e-9)


def test_least_squares_with_four_states_has_no_noise_estimate() -> None:
    rng = np.random.default_rng(4)
    m, o = random_sensor(rng)
    b = 50e-6 * np.array([[1.0, 0, 0, -1], [0, 1, 0, -1], [0, 0, 1, -1]])
    result = least_squares(b, m @ b + o[:, None] + rng.normal(0, 1e-5, (3, 4)))
    assert result.dof == 0
    assert result.parameter_covariance is None and result.residual_rms_v is None
    assert result.noise_source == "none"


# ---------------------------------------------------------------------------------------------
# Noisy random sensors (hypothesis, seeded)

NOISE = dict(
    seed=st.integers(0, 2**32 - 1),
    sigma_v=st.floats(1e-6, 1e-4),
    step_ratio=st.sampled_from([0.0, 0.25, 1.0]),
    field_t=st.floats(20e-6, 100e-6),
)
# SNR floor of these draws: S >= 500 V/T at >= 20 uT is >= 1e-2 V against sigma <= 1e-4 V, so the
# linear (first-order) error propagation holds to ~1 % and no SignalTooSmallError can arise.


def _p_error(result: TransferResult, m: Array, o: Array) -> Array:
    return np.column_stack([result.sensitivity_matrix_v_per_t - m, result.offset_v - o])


@settings(derandomize=True, deadline=None, max_examples=25)
@given(samples_per_state=st.integers(1, 8), n_extra=st.integers(0, 10), **NOISE)
def test_least_squares_reaches_the_noise_limit_on_random_sensors(
    seed: int,
    sigma_v: float,
    step_ratio: float,
    field_t: float,
    samples_per_state: int,
    n_extra: int,
) -> None:
    rng = np.random.default_rng(seed)
    m, o = random_sensor(rng)
    states = np.hstack([field_t * np.eye(3), -field_t * np.eye(3)])
    states = np.hstack([states, rng.normal(0.0, field_t, (3, n_extra))])
    b = np.repeat(states, samples_per_state, axis=1)  # per-sample columns
    step = step_ratio * sigma_v
    v = quantise(m @ b + o[:, None] + rng.normal(0.0, sigma_v, b.shape), step)
    sigma_eff = np.sqrt(sigma_v**2 + step**2 / 12)
    result = least_squares(b, v, sigma_v=np.full(3, sigma_eff))
    # Derivation: OLS on X = [B^T, 1] per output row gives Cov(p_i) = sigma_eff^2 (X^T X)^-1,
    # the same for the three rows.
    x = np.column_stack([b.T, np.ones(b.shape[1])])
    sd = sigma_eff * np.sqrt(np.diag(np.linalg.inv(x.T @ x)))
    assert np.all(np.abs(_p_error(result, m, o)) <= 5 * sd[None, :])
    # The code reports exactly that uncertainty.
    assert result.parameter_covariance is not None
    np.testing.assert_allclose(np.sqrt(np.diag(result.parameter_covariance)), np.tile(sd, 3))
    # And the derived geometry lies within 5 of its reported sigma of the truth.
    truth = axis_geometry(m)
    geo = axis_geometry(result.sensitivity_matrix_v_per_t, result.parameter_covariance)
    assert geo.sensitivity_sigma is not None and geo.inter_axis_angles_sigma_deg is not None
    assert np.all(np.abs(geo.sensitivity - truth.sensitivity) <= 5 * geo.sensitivity_sigma)
    d_theta = geo.inter_axis_angles_deg - truth.inter_axis_angles_deg
    assert np.all(np.abs(d_theta) <= 5 * geo.inter_axis_angles_sigma_deg)


@settings(derandomize=True, deadline=None, max_examples=25)
@given(ambient_scale=st.floats(0.0, 1.0), **NOISE)
def test_reversal_reaches_the_noise_limit_on_random_sensors(
    seed: int, sigma_v: float, step_ratio: float, field_t: float, ambient_scale: float
) -> None:
    rng = np.random.default_rng(seed)
    m, o = random_sensor(rng)
    plus, minus = tilted_pairs(rng, field_t)
    ambient = ambient_scale * rng.normal(0.0, 30e-6, 3)
    step = step_ratio * sigma_v

    def outputs(b: Array) -> Array:
        return quantise(
            m @ (b + ambient[:, None]) + o[:, None] + rng.normal(0, sigma_v, b.shape), step
        )

    sigma_eff = np.sqrt(sigma_v**2 + step**2 / 12)
    result = reversal(plus, outputs(plus), minus, outputs(minus), sigma_v=np.full(3, sigma_eff))
    # Derivation: row i of M is (V+_i - V-_i) D^-1 with D = B+ - B-; the noise of the difference
    # has covariance 2 sigma^2 I, so Cov(M_i) = 2 sigma^2 (D D^T)^-1. The offset
    # o_i = mean(V_i) - M_i c (c = mean applied field: the ambient is unknown here, so the true
    # value is o + M b_amb) has error sum_j (1/6 - u_j) n+_j + (1/6 + u_j) n-_j, u = D^-1 c, so
    # var(o_i) = sigma^2 (1/6 + 2 |u|^2).
    d = plus - minus
    sd_m = sigma_eff * np.sqrt(2 * np.diag(np.linalg.inv(d @ d.T)))
    u = np.linalg.solve(d, np.hstack([plus, minus]).mean(axis=1))
    sd_o = sigma_eff * np.sqrt(1 / 6 + 2 * u @ u)
    sd = np.append(sd_m, sd_o)
    assert np.all(np.abs(_p_error(result, m, o + m @ ambient)) <= 5 * sd[None, :])
    assert result.parameter_covariance is not None
    np.testing.assert_allclose(np.sqrt(np.diag(result.parameter_covariance)), np.tile(sd, 3))


@settings(derandomize=True, deadline=None, max_examples=25)
@given(**NOISE)
def test_paper_method_reaches_the_noise_limit_on_random_sensors(
    seed: int, sigma_v: float, step_ratio: float, field_t: float
) -> None:
    rng = np.random.default_rng(seed)
    m, o = random_sensor(rng)
    b_ref = field_t * rng.uniform(0.5, 1.0, 3)
    step = step_ratio * sigma_v
    v_cal = quantise(m * b_ref + o[:, None] + rng.normal(0.0, sigma_v, (3, 3)), step)
    sigma_eff = np.sqrt(sigma_v**2 + step**2 / 12)
    result = paper_three_field(b_ref, v_cal, o, sigma_v=np.full(3, sigma_eff))
    # Derivation: M_ij = (V_ij - o_i) / B_j, so sigma(M_ij) = sigma / B_j; A = M^-1 moves by
    # dA = -A dM A, so var(A_ij) = sum_kl A_ik^2 A_lj^2 sigma^2 / B_l^2 (first order; the second
    # order is ~ (sigma / (S B))^2 ~ 1e-4 relative here).
    sd_m = sigma_eff / b_ref[None, :] * np.ones((3, 1))
    assert np.all(np.abs(result.sensitivity_matrix_v_per_t - m) <= 5 * sd_m)
    a = np.linalg.inv(m)
    sd_a = np.sqrt((a**2) @ sd_m**2 @ (a**2))
    assert np.all(np.abs(result.transfer_matrix_t_per_v - a) <= 5 * sd_a)
    # The code reports that propagation, evaluated at its fitted A.
    sigma_a = result.transfer_sigma_t_per_v
    assert sigma_a is not None
    a_fit = result.transfer_matrix_t_per_v
    np.testing.assert_allclose(sigma_a, np.sqrt((a_fit**2) @ sd_m**2 @ (a_fit**2)), rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# The reported 1-sigma matches the scatter over repeated seeds


N_REPEATS = 200
# The std of n = 200 Gaussian draws scatters by 1/sqrt(2 (n - 1)) = 5.0 % around the true sigma;
# a mean of 200 residual-based variances with 2 dof (reversal: chi2_2 / 2, relative sd 1)
# scatters by 7 %, i.e. 3.5 % on its square root. The 20 % bound is 3.3 to 4 of these sigma.
SCATTER_TOLERANCE = 0.20


def _scatter_check(fits: list[TransferResult], m: Array) -> None:
    """Compare the spread of S_1, theta_12 and A_11 over the fits to their reported 1-sigma."""
    truth = axis_geometry(m)
    s1, t12, a11 = [], [], []
    var_s1, var_t12, var_a11 = [], [], []
    for r in fits:
        geo = axis_geometry(r.sensitivity_matrix_v_per_t, r.parameter_covariance)
        assert geo.sensitivity_sigma is not None and geo.inter_axis_angles_sigma_deg is not None
        sigma_a = r.transfer_sigma_t_per_v
        assert sigma_a is not None
        s1.append(geo.sensitivity[0])
        t12.append(geo.inter_axis_angles_deg[0])
        a11.append(r.transfer_matrix_t_per_v[0, 0])
        var_s1.append(geo.sensitivity_sigma[0] ** 2)
        var_t12.append(geo.inter_axis_angles_sigma_deg[0] ** 2)
        var_a11.append(sigma_a[0, 0] ** 2)
    for values, variances, true in (
        (s1, var_s1, truth.sensitivity[0]),
        (t12, var_t12, truth.inter_axis_angles_deg[0]),
        (a11, var_a11, np.linalg.inv(m)[0, 0]),
    ):
        scatter = float(np.std(values, ddof=1))
        reported = float(np.sqrt(np.mean(variances)))
        assert abs(scatter / reported - 1) < SCATTER_TOLERANCE, (scatter, reported)
        # Unbiased too: the mean sits within 4 standard errors of the truth.
        assert abs(np.mean(values) - true) < 4 * scatter / np.sqrt(len(values))


@pytest.mark.parametrize("noise_known", [True, False], ids=["sigma-given", "from-residuals"])
def test_reversal_reported_sigma_matches_the_scatter(noise_known: bool) -> None:
    rng = np.random.default_rng(1202)
    m, o = random_sensor(rng)
    plus, minus = tilted_pairs(rng, 40e-6)  # asymmetric: the residual dof factor is not 2
    sigma_v = 2e-4  # SNR per state ~ 0.1 V / 2e-4 V = 500: first order holds to ~0.2 %
    clean_plus, clean_minus = m @ plus + o[:, None], m @ minus + o[:, None]
    noise = rng.normal(0.0, sigma_v, (N_REPEATS, 2, 3, 3))
    fits = [
        reversal(
            plus,
            clean_plus + noise[k, 0],
            minus,
            clean_minus + noise[k, 1],
            sigma_v=[sigma_v] * 3 if noise_known else None,
        )
        for k in range(N_REPEATS)
    ]
    _scatter_check(fits, m)


def test_reversal_residual_noise_is_unbiased_for_unequal_fields() -> None:
    """With -B five times weaker than +B on x, the residual sum of squares has expectation
    2.30 sigma^2, not 2 (the reversal estimator is no projection then); the code must use the
    exact factor. The ratio reported / true variance, averaged over 1500 seeds x 3 outputs
    (each ratio has relative sd ~1), has sd 1.5 %: 6 % is 4 sd, and a factor of 2 would be 15 %
    off."""
    rng = np.random.default_rng(1204)
    m, o = random_sensor(rng)
    plus = 40e-6 * np.eye(3)
    minus = -40e-6 * np.diag([0.2, 1.0, 1.0])
    sigma_v = 1e-4
    clean_plus, clean_minus = m @ plus + o[:, None], m @ minus + o[:, None]
    ratios = []
    for _ in range(1500):
        vp = clean_plus + rng.normal(0.0, sigma_v, (3, 3))
        vm = clean_minus + rng.normal(0.0, sigma_v, (3, 3))
        from_residuals = reversal(plus, vp, minus, vm).parameter_covariance
        stated = reversal(plus, vp, minus, vm, sigma_v=[sigma_v] * 3).parameter_covariance
        assert from_residuals is not None and stated is not None
        ratios.extend(np.diag(from_residuals)[[0, 4, 8]] / np.diag(stated)[[0, 4, 8]])
    assert abs(np.mean(ratios) - 1) < 0.06


@pytest.mark.parametrize("noise_known", [True, False], ids=["sigma-given", "from-residuals"])
def test_least_squares_reported_sigma_matches_the_scatter(noise_known: bool) -> None:
    rng = np.random.default_rng(1203)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 40e-6, (3, 8))
    sigma_v = 2e-4
    clean = m @ b + o[:, None]
    noise = rng.normal(0.0, sigma_v, (N_REPEATS, 3, 8))
    fits = [
        least_squares(b, clean + noise[k], sigma_v=[sigma_v] * 3 if noise_known else None)
        for k in range(N_REPEATS)
    ]
    _scatter_check(fits, m)
    if noise_known:
        # With the true sigma, chi2 / dof averages 1 (sd of the mean: sqrt(2 / 4 / 600) = 3 %).
        chi2 = np.array([f.reduced_chi2 for f in fits])
        assert abs(chi2.mean() - 1) < 0.12


def test_least_squares_weights_and_per_state_sigma_agree() -> None:
    """States averaged over k samples: weights k (scale from the residuals) and sigma / sqrt(k)
    give the same fit; the covariances agree to the ratio of the residual to the true scale."""
    rng = np.random.default_rng(5)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 50e-6, (3, 12))
    k = rng.integers(1, 50, 12).astype(float)
    sigma = 1e-4 / np.sqrt(k)
    v = m @ b + o[:, None] + rng.normal(0.0, 1.0, (3, 12)) * sigma
    by_sigma = least_squares(b, v, sigma_v=np.tile(sigma, (3, 1)))
    by_weight = least_squares(b, v, weights=k)
    np.testing.assert_allclose(
        by_sigma.sensitivity_matrix_v_per_t, by_weight.sensitivity_matrix_v_per_t, rtol=1e-10
    )
    assert by_sigma.parameter_covariance is not None
    assert by_weight.parameter_covariance is not None and by_sigma.reduced_chi2 is not None
    # Residual-based variance of output 1 = chi2_1 x the stated one.
    block = slice(0, 4)
    np.testing.assert_allclose(
        np.diag(by_weight.parameter_covariance)[block],
        np.diag(by_sigma.parameter_covariance)[block] * by_sigma.reduced_chi2[0],
        rtol=1e-9,
    )


# ---------------------------------------------------------------------------------------------
# Bad input: a typed error whose message names the cause and the remedy


def _paper_case() -> tuple[Array, Array, Array]:
    rng = np.random.default_rng(6)
    m, o = random_sensor(rng)
    b_ref = np.full(3, 50e-6)
    return m, o, b_ref


def test_wrong_shapes_raise_shape_error() -> None:
    m, _o, b_ref = _paper_case()
    with pytest.raises(ShapeError, match=re.escape("v_cal_v must have shape (3, 3), got (3, 4)")):
        paper_three_field(b_ref, np.zeros((3, 4)))
    with pytest.raises(ShapeError, match=re.escape("b_ref_t must have shape (3,), got (2,)")):
        paper_three_field([1e-5, 1e-5], m * b_ref)
    with pytest.raises(ShapeError, match="looks transposed"):
        least_squares(np.zeros((10, 3)), np.zeros((3, 10)))
    with pytest.raises(ShapeError, match=r"b_t has 10 column.*v_v has 9"):
        least_squares(np.ones((3, 10)), np.ones((3, 9)))
    with pytest.raises(ShapeError, match=re.escape("b_minus_t must have shape (3, 3)")):
        reversal(np.eye(3), np.eye(3), np.eye(3)[:, :2], np.eye(3))
    with pytest.raises(ShapeError, match="sigma_v must have shape"):
        least_squares(np.eye(3, 6), np.eye(3, 6), sigma_v=np.ones((3, 5)))
    with pytest.raises(ShapeError, match="weights must have shape"):
        least_squares(np.eye(3, 6), np.eye(3, 6), weights=np.ones(5))
    with pytest.raises(ShapeError, match="real numeric array"):
        least_squares("not a field", np.eye(3, 6))
    with pytest.raises(ShapeError, match="sigma_v must be a real numeric array"):
        least_squares(np.eye(3, 6), np.eye(3, 6), sigma_v=[[1.0], [1.0, 2.0], 3.0])


def test_non_finite_samples_name_the_array_axis_and_count() -> None:
    rng = np.random.default_rng(7)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 50e-6, (3, 20))
    v = m @ b + o[:, None]
    v[1, [3, 8, 9]] = np.nan
    with pytest.raises(NonFiniteError) as info:
        least_squares(b, v)
    text = str(info.value)
    assert "v_v" in text and "output 2: 3 sample(s), first at column 3" in text
    assert "3 of 20 column(s)" in text and "drop those samples" in text
    b[2, 5] = np.inf
    with pytest.raises(NonFiniteError, match=r"b_t .*lab z: 1 sample"):
        least_squares(b, m @ b)
    _, _, b_ref = _paper_case()
    v_cal = m * b_ref
    v_cal[0, 2] = np.inf
    with pytest.raises(NonFiniteError, match=r"v_cal_v .*output 1"):
        paper_three_field(b_ref, v_cal)
    plus = 50e-6 * np.eye(3)
    bad = m @ plus
    bad[2, 0] = np.nan
    with pytest.raises(NonFiniteError, match=r"v_minus_v .*output 3"):
        reversal(plus, m @ plus, -plus, bad)


def test_paper_dead_axis_names_the_output_and_the_condition_number() -> None:
    m, _o, b_ref = _paper_case()
    v_cal = m * b_ref
    v_cal[1] = [1e-7, -2e-7, 1e-7]  # output 2 is dead: noise-level readings
    with pytest.raises(IllConditionedError) as info:
        paper_three_field(b_ref, v_cal)
    text = str(info.value)
    assert re.search(r"condition number [0-9.e+]+ > 1000 \(threshold\)", text)
    assert "output 2 barely responds" in text and "dead, shorted or saturated" in text


def test_paper_shorted_outputs_are_reported_as_parallel() -> None:
    m, _o, b_ref = _paper_case()
    v_cal = m * b_ref
    v_cal[2] = v_cal[0] * 1.0001  # outputs 1 and 3 wired together
    with pytest.raises(IllConditionedError, match="output 1 and output 3 sense nearly the same"):
        paper_three_field(b_ref, v_cal)


def test_paper_missing_reference_field_names_the_lab_axis() -> None:
    m, o, b_ref = _paper_case()
    v_cal = m * b_ref + o[:, None]
    v_cal[:, 1] = o  # the y coil never came on: the outputs stay at their offsets
    with pytest.raises(
        IllConditionedError, match="no output responds to the reference field along lab y"
    ):
        paper_three_field(b_ref, v_cal, o)


def test_paper_parallel_reference_fields_are_reported() -> None:
    m, _o, b_ref = _paper_case()
    v_cal = m * b_ref
    v_cal[:, 2] = v_cal[:, 0] * 0.9  # the x field applied a second time instead of z
    with pytest.raises(
        IllConditionedError,
        match="responses to the reference field along lab x and the reference field along lab z",
    ):
        paper_three_field(b_ref, v_cal)


def test_paper_saturated_output_is_reported() -> None:
    m, _o, b_ref = _paper_case()
    v_cal = m * b_ref
    v_cal[0] = 10.0  # output 1 railed at +10 V for all three fields
    with pytest.raises(IllConditionedError, match=r"output 1 reads the same.*saturated"):
        paper_three_field(b_ref, v_cal)


def test_least_squares_saturated_output_names_its_level() -> None:
    rng = np.random.default_rng(8)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 50e-6, (3, 12))
    v = m @ b + o[:, None] + rng.normal(0, 1e-6, (3, 12))
    v[2] = 9.9 + rng.normal(0, 1e-6, 12)  # output 3 at the rail
    with pytest.raises(IllConditionedError, match=r"output 3 barely responds.*sits at \+9.9 V"):
        least_squares(b, v)


def test_threshold_is_adjustable_and_stated() -> None:
    b_ref = np.full(3, 50e-6)
    m_weak = np.diag([2000.0, 1800.0, 2200.0])
    m_weak[0] *= 0.02  # output 1 fifty times weaker: cond 2200 / 40 = 55
    cond = np.linalg.cond(m_weak)
    paper_three_field(b_ref, m_weak * b_ref)  # passes the default 1e3
    with pytest.raises(IllConditionedError, match=f"{cond:.3g} > 10 \\(threshold\\)"):
        paper_three_field(b_ref, m_weak * b_ref, max_condition=10.0)


def test_reversal_dead_axis_is_ill_conditioned() -> None:
    rng = np.random.default_rng(9)
    m, o = random_sensor(rng)
    m[1] = 0.0
    plus = 50e-6 * np.eye(3)
    with pytest.raises(IllConditionedError, match="output 2 barely responds"):
        reversal(plus, m @ plus + o[:, None], -plus, -m @ plus + o[:, None])


def test_paper_reference_must_be_nonzero_and_diagonal() -> None:
    m, _o, b_ref = _paper_case()
    with pytest.raises(GeometryError, match="reference field along lab z is 0 T"):
        paper_three_field([50e-6, 50e-6, 0.0], m)
    b_mat = np.diag(b_ref)
    b_mat[0, 1] = 5e-6
    with pytest.raises(GeometryError, match=r"must be diagonal.*\(1, 2\).*use least_squares"):
        paper_three_field(b_mat, m * b_ref)


def test_too_few_fields_raise_geometry_error() -> None:
    with pytest.raises(GeometryError, match=r"holds 3 field.*at least 4"):
        least_squares(50e-6 * np.eye(3), np.eye(3))


def test_coplanar_fields_report_the_smallest_singular_value() -> None:
    rng = np.random.default_rng(10)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 50e-6, (3, 10))
    b[2] = 0.3 * b[0] - 0.2 * b[1] + 1e-9 * rng.normal(size=10)  # all in one plane
    with pytest.raises(GeometryError) as info:
        least_squares(b, m @ b + o[:, None])
    text = str(info.value)
    smallest = float(re.search(r"normalised field set is ([0-9.e+-]+)", text).group(1))  # type: ignore[union-attr]
    assert 0 <= smallest < 1e-3 and "< 0.1" in text and "+B and -B on x, y and z" in text
    # A plane off the origin is coplanar too once the offsets are fitted.
    b_off = np.vstack([b[:2], np.full(10, 30e-6)])
    with pytest.raises(GeometryError, match="around their mean"):
        least_squares(b_off, m @ b_off + o[:, None])


def test_reversal_differences_must_span_3d() -> None:
    rng = np.random.default_rng(11)
    m, _o = random_sensor(rng)
    plus = 50e-6 * np.eye(3)
    plus[:, 2] = plus[:, 0]  # z state repeats x
    with pytest.raises(GeometryError, match="b_plus_t - b_minus_t"):
        reversal(plus, m @ plus, -plus, -m @ plus)


def test_fields_too_small_for_the_noise_raise_signal_too_small() -> None:
    rng = np.random.default_rng(12)
    m, o = random_sensor(rng)
    b = rng.normal(0.0, 1e-9, (3, 10))  # 1 nT against 1 mV noise
    v = m @ b + o[:, None] + rng.normal(0.0, 1e-3, (3, 10))
    with pytest.raises(SignalTooSmallError) as info:
        least_squares(b, v, sigma_v=[1e-3] * 3)
    text = str(info.value)
    assert "SNR below 20 (threshold)" in text and "output 1: SNR" in text
    assert "noise 0.001 V per state (stated)" in text and "raise the reference field" in text
    # The same from the residuals alone.
    with pytest.raises(SignalTooSmallError, match="from the residuals"):
        least_squares(b, v)
    plus = 1e-9 * np.eye(3)
    with pytest.raises(SignalTooSmallError):
        reversal(
            plus, m @ plus + 1e-3 * rng.normal(size=(3, 3)), -plus, -m @ plus, sigma_v=[1e-3] * 3
        )
    b_ref = np.full(3, 1e-9)
    with pytest.raises(SignalTooSmallError):
        paper_three_field(b_ref, m * b_ref + 1e-3 * rng.normal(size=(3, 3)), sigma_v=[1e-3] * 3)


def test_conflicting_or_invalid_noise_arguments() -> None:
    b = np.hstack([50e-6 * np.eye(3), -50e-6 * np.eye(3)])
    with pytest.raises(CalibrationError, match="not both"):
        least_squares(b, b, sigma_v=[1.0] * 3, weights=np.ones(6))
    with pytest.raises(CalibrationError, match=r"sigma_v must be > 0 V.*output 2"):
        least_squares(b, b, sigma_v=[1.0, 0.0, 1.0])
    with pytest.raises(CalibrationError, match="weights must be > 0"):
        least_squares(b, b, weights=[1, 1, 1, 1, 1, -1])
    with pytest.raises(NonFiniteError, match="sigma_v"):
        least_squares(b, b, sigma_v=[1.0, np.nan, 1.0])
