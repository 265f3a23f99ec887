"""Scalar calibration: the 9 parameters from |B| alone, in the sensor frame it fixes.

Synthetic data follow the virtual bench's physics (instruments/sim/bench.py): the sensor turned by
``R = Rz(angle) R_mount`` in a uniform field ``B`` sees ``R^T B`` and outputs ``M R^T B + o``.
A 1-second state mean has the 1-sigma ``S_i e_i / sqrt(2 s)`` per output (one-sided white density
e_i). At 1e-6 of the signal the fit is linear in the noise, so its errors are Gaussian with the
reported covariance: 5-sigma bounds fail by chance with probability 6e-7 per comparison.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from scipy import stats

from calibration.coilsep import orientation_matrix
from calibration.errors import CalibrationError, GeometryError, NonFiniteError, ShapeError
from calibration.geometry import axis_geometry
from calibration.scalar import PARAMETER_NAMES, ScalarResult, scalar_calibration
from instruments.sim.scenario import CoilSpec, SensorSpec

Array = npt.NDArray[np.float64]

PAPER_M = SensorSpec().matrix_v_per_t()
OFFSET_V = np.array([1.2e-3, -0.8e-3, 0.5e-3])
E_T = np.array([36e-12, 52.5e-12, 43.2e-12])
EARTH_T = np.array([25e-6, 0.0, -39e-6])
MOUNTS = ("upright", "flipped-x", "side-x")
ARCSEC = 1.0 / 3600.0


def tumble(mounts: tuple[str, ...] = MOUNTS, step_deg: float = 15.0) -> Array:
    """Return (K, 3, 3) orientations: a full turn about z in each mount."""
    angles = np.arange(0.0, 360.0, step_deg)
    return np.array([orientation_matrix(a, m) for m in mounts for a in angles])  # type: ignore[arg-type]


def sensor_fields(rot: Array, field_t: Array) -> Array:
    """Return (3, K): R_k^T B, the field each orientation sees."""
    return np.einsum("kji,j->ik", rot, field_t)


def sigma_v(tau_s: float = 1.0) -> Array:
    return np.linalg.norm(PAPER_M, axis=1) * E_T / math.sqrt(2.0 * tau_s)


def sensor_frame_truth(m_lab: Array) -> Array:
    """Return M in the scalar calibration's frame: x along n_1, y in the (n_1, n_2) plane."""
    n = m_lab / np.linalg.norm(m_lab, axis=1)[:, None]
    e1 = n[0]
    e2 = n[1] - (n[1] @ e1) * e1
    e2 /= np.linalg.norm(e2)
    frame = np.stack([e1, e2, np.cross(e1, e2)])  # rows: the frame's axes in the lab
    return m_lab @ frame.T


def test_noiseless_round_trip_gives_the_lower_triangular_factor() -> None:
    rot = tumble()
    v = PAPER_M @ sensor_fields(rot, EARTH_T) + OFFSET_V[:, None]
    res = scalar_calibration(v, float(np.linalg.norm(EARTH_T)))
    expected = sensor_frame_truth(PAPER_M)
    assert np.allclose(np.triu(expected, 1), 0.0, atol=1e-12)  # the truth is lower triangular
    np.testing.assert_allclose(res.sensitivity_matrix_v_per_t, expected, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.offset_v, OFFSET_V, rtol=0, atol=1e-12)
    true_axes = axis_geometry(PAPER_M)
    np.testing.assert_allclose(res.gains_v_per_t, true_axes.sensitivity, rtol=1e-10)
    np.testing.assert_allclose(
        res.axes.inter_axis_angles_deg, true_axes.inter_axis_angles_deg, rtol=0, atol=1e-8
    )
    # The angles' meaning (module docstring): u1 = theta_12 - 90, u2 = 90 - theta_31 exactly,
    # u3 = 90 - theta_23 to first order (the paper's sensor: |u| < 3 deg, error < 0.1 deg).
    theta = true_axes.inter_axis_angles_deg
    u = res.non_orthogonality_deg
    assert u[0] == pytest.approx(theta[0] - 90.0, abs=1e-8)
    assert u[1] == pytest.approx(90.0 - theta[2], abs=1e-8)
    assert u[2] == pytest.approx(90.0 - theta[1], abs=0.1)
    assert np.allclose(np.triu(res.transfer_matrix_t_per_v, 1), 0.0, atol=1e-18)
    # The calibrated field has the known magnitude everywhere.
    magnitude = np.linalg.norm(res.calibrate(v), axis=0)
    np.testing.assert_allclose(magnitude, np.linalg.norm(EARTH_T), rtol=1e-10)
    assert res.parameter_names == PARAMETER_NAMES
    assert res.dof == rot.shape[0] - 9
    assert "output 1" in res.frame


def test_noisy_tumble_in_the_earth_field_is_within_its_sigma_and_the_sigma_is_right() -> None:
    rot = tumble()
    b = sensor_fields(rot, EARTH_T)
    v0 = PAPER_M @ b + OFFSET_V[:, None]
    f = float(np.linalg.norm(EARTH_T))
    sig = sigma_v()
    expected = sensor_frame_truth(PAPER_M)
    theta_true = np.array(
        [
            *np.linalg.norm(expected, axis=1),
            math.asin(-expected[1, 0] / np.linalg.norm(expected[1])),
            math.asin(expected[2, 0] / np.linalg.norm(expected[2])),
            math.asin(expected[2, 1] / np.linalg.norm(expected[2])),
            *OFFSET_V,
        ]
    )
    n_seeds = 200
    params = np.empty((n_seeds, 9))
    sigmas = np.empty((n_seeds, 9))
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        res = scalar_calibration(v0 + sig[:, None] * rng.standard_normal(v0.shape), f, sigma_v=sig)
        assert res.parameter_covariance is not None
        params[seed] = [
            *res.gains_v_per_t,
            *np.radians(res.non_orthogonality_deg),
            *res.offset_v,
        ]
        sigmas[seed] = np.sqrt(np.diag(res.parameter_covariance))
        if seed == 0:
            assert np.all(np.abs(params[0] - theta_true) < 5 * sigmas[0])
            # chi-square over N - 9 = 63 dof, inside its 1e-6 quantiles.
            assert res.reduced_chi2 is not None
            lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], res.dof) / res.dof
            assert lo < res.reduced_chi2 < hi
            assert res.noise_source == "given"
            assert not res.coverage.poor
    # Unbiased: the mean over 200 seeds is within 5 sigma / sqrt(200) of the truth.
    assert np.all(
        np.abs(params.mean(axis=0) - theta_true) < 5 * sigmas.mean(axis=0) / math.sqrt(200)
    )
    # The reported 1-sigma matches the scatter: the sample sd of 200 draws has a relative 1-sigma
    # of 1 / sqrt(2 * 199) = 5 %, so 20 % is a 4-sigma band.
    np.testing.assert_allclose(sigmas.mean(axis=0), params.std(axis=0, ddof=1), rtol=0.2)
    # Noise-limited: the sensitivities to ppm, the angles to a fraction of an arcsecond.
    assert np.all(sigmas.mean(axis=0)[:3] / theta_true[:3] < 2e-6)
    assert np.all(np.degrees(sigmas.mean(axis=0)[3:6]) < 0.5 * ARCSEC)


def test_with_a_scalar_reference_it_is_independent_of_the_coil_orthogonality() -> None:
    # The coil of the coil-errors scenario (axes 0.05 deg off, constants 0.1 % off), three
    # oblique currents, the sensor tumbled in each. (With this stage a single-axis field only
    # reaches two great circles, which leave the ellipsoid undetermined; see the coverage test.)
    coil = CoilSpec(
        constant_t_per_a=(1.001e-4, 0.999e-4, 1.001e-4),
        axis_direction_deg=((0.05, 89.95, 90.0), (90.0, 0.05, 89.95), (89.95, 90.0, 0.05)),
    ).matrix_t_per_a()
    nominal = CoilSpec().matrix_t_per_a()
    rot = tumble(step_deg=30.0)
    currents = [np.array([0.3, 0.0, -0.4]), np.array([0.0, 0.4, 0.3]), np.array([-0.35, 0.35, 0.0])]
    b = np.hstack([sensor_fields(rot, coil @ i) for i in currents])
    sig = sigma_v()
    rng = np.random.default_rng(11)
    v = PAPER_M @ b + OFFSET_V[:, None] + sig[:, None] * rng.standard_normal(b.shape)
    true = axis_geometry(PAPER_M).inter_axis_angles_deg
    # |B| from a scalar reference magnetometer (the true magnitude): within the noise.
    res = scalar_calibration(v, np.linalg.norm(b, axis=0), sigma_v=sig)
    assert res.axes.inter_axis_angles_sigma_deg is not None
    err = res.axes.inter_axis_angles_deg - true
    assert np.all(np.abs(err) < 5 * res.axes.inter_axis_angles_sigma_deg)
    assert np.max(np.abs(err)) < 1.0 * ARCSEC  # the coil's own error is 180 arcsec
    # |B| computed from the certificate instead carries the coil's errors (module docstring):
    # the angles move by many sigma, and the chi-square shows the inconsistency.
    k = rot.shape[0]
    f_nominal = np.concatenate([np.full(k, np.linalg.norm(nominal @ i)) for i in currents])
    biased = scalar_calibration(v, f_nominal, sigma_v=sig)
    assert biased.reduced_chi2 is not None and biased.reduced_chi2 > 100.0
    assert np.max(np.abs(biased.axes.inter_axis_angles_deg - true)) > 10 * np.max(
        res.axes.inter_axis_angles_sigma_deg
    )


def test_per_sample_magnitudes_and_noise_from_the_residuals() -> None:
    rot = tumble(step_deg=20.0)
    strong = sensor_fields(rot, np.array([30e-6, 10e-6, -40e-6]))
    weak = sensor_fields(rot, np.array([-5e-6, 12e-6, 15e-6]))
    b = np.hstack([strong, weak])
    f = np.linalg.norm(b, axis=0)
    sig = sigma_v()
    rng = np.random.default_rng(3)
    v = PAPER_M @ b + OFFSET_V[:, None] + sig[:, None] * rng.standard_normal(b.shape)
    res = scalar_calibration(v, f)
    assert res.noise_source == "residuals"
    assert res.reduced_chi2 is None
    assert res.gains_sigma_v_per_t is not None
    assert np.all(
        np.abs(res.gains_v_per_t - np.linalg.norm(PAPER_M, axis=1)) < 5 * res.gains_sigma_v_per_t
    )
    # The residual rms estimates the field noise |d|B|/dv| sigma, ~ e / sqrt(2) ~ 30 pT.
    assert 10e-12 < res.residual_rms_t < 60e-12


def test_poor_coverage_is_refused_with_the_coverage() -> None:
    f = float(np.linalg.norm(EARTH_T))
    # One turn about z: the directions lie on one cone (a plane section of the ellipsoid).
    one_turn = PAPER_M @ sensor_fields(tumble(("upright",)), EARTH_T) + OFFSET_V[:, None]
    with pytest.raises(GeometryError, match=r"cover too little.*icosahedral cells"):
        scalar_calibration(one_turn, f)
    # Directions in the upper hemisphere only: the far side is 90 deg from any of them.
    rng = np.random.default_rng(0)
    u = rng.normal(size=(3, 200))
    u /= np.linalg.norm(u, axis=0)
    u[2] = np.abs(u[2])
    hemi = PAPER_M @ (50e-6 * u) + OFFSET_V[:, None]
    with pytest.raises(GeometryError, match=r"refused.*largest unvisited cap has radius (8|9)\d"):
        scalar_calibration(hemi, 50e-6)
    # Two great circles: enough of the sphere by the coverage figures, but a family of
    # ellipsoids passes through both: the worst combination is undetermined.
    phi = np.radians(np.arange(0.0, 360.0, 10.0))
    circles = np.hstack(
        [
            np.stack([np.cos(phi), np.sin(phi), 0 * phi]),
            np.stack([0 * phi, np.cos(phi), np.sin(phi)]),
        ]
    )
    sig = sigma_v()
    v = (
        PAPER_M @ (50e-6 * circles)
        + OFFSET_V[:, None]
        + sig[:, None] * rng.standard_normal(circles.shape)
    )
    with pytest.raises(GeometryError, match=r"do not determine the calibration.*Coverage: 72"):
        scalar_calibration(v, 50e-6, sigma_v=sig)


def test_bad_input_is_refused_with_the_cause() -> None:
    rot = tumble()
    v = PAPER_M @ sensor_fields(rot, EARTH_T) + OFFSET_V[:, None]
    f = float(np.linalg.norm(EARTH_T))
    with pytest.raises(ShapeError, match="at least 12"):
        scalar_calibration(v[:, :11], f)
    with pytest.raises(ShapeError, match=r"\(3, N\)"):
        scalar_calibration(v[:2], f)
    with pytest.raises(ShapeError, match="field_magnitude_t"):
        scalar_calibration(v, np.full(5, f))
    with pytest.raises(CalibrationError, match="must be > 0 T; sample 3"):
        scalar_calibration(v, np.where(np.arange(v.shape[1]) == 3, -1.0, f))
    bad = v.copy()
    bad[2, 7] = np.inf
    with pytest.raises(NonFiniteError, match="output 3"):
        scalar_calibration(bad, f)
    with pytest.raises(CalibrationError, match="sigma_v must be > 0"):
        scalar_calibration(v, f, sigma_v=[1e-6, -1e-6, 1e-6])


def test_result_round_trips_through_json() -> None:
    rot = tumble()
    sig = sigma_v()
    rng = np.random.default_rng(8)
    b = sensor_fields(rot, EARTH_T)
    v = PAPER_M @ b + OFFSET_V[:, None] + sig[:, None] * rng.standard_normal(b.shape)
    res = scalar_calibration(v, float(np.linalg.norm(EARTH_T)), sigma_v=sig)
    back = ScalarResult.from_json(res.to_json())
    assert back == res
    assert back.coverage.max_gap_deg == res.coverage.max_gap_deg
