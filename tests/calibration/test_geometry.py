"""Axis geometry: definitions on known matrices, the analytic Jacobian, and its propagated sigma."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from calibration.errors import (
    GeometryError,
    IllConditionedError,
    NonFiniteError,
    ShapeError,
)
from calibration.geometry import (
    axis_geometry,
    geometry_jacobian,
    matrix_from_geometry,
    virtual_axes,
)
from calibration.solvers import least_squares

Array = npt.NDArray[np.float64]

PAPER_M = matrix_from_geometry(
    [2034.9, 1956.0, 2407.0], [[178.2, 88.3, 90.5], [88.68, 178.3, 91.0], [90.3, 92.0, 2.02]]
)


def rotation(axis: Array, angle_rad: float) -> Array:
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * kx + (1 - np.cos(angle_rad)) * kx @ kx


def geometry_vectorised(m: Array) -> Array:
    """An independent implementation for Monte Carlo: (K, 3, 3) -> (K, 15) S, angles, thetas (deg).

    Uses arccos, which is accurate here because no angle of the test matrices is within 1 deg of
    0 or 180.
    """
    s = np.linalg.norm(m, axis=2)
    n = m / s[..., None]
    direction = np.degrees(np.arccos(np.clip(n, -1, 1))).reshape(-1, 9)
    pairs = [(0, 1), (1, 2), (2, 0)]
    theta = np.stack(
        [
            np.degrees(np.arccos(np.clip(np.sum(n[:, i] * n[:, k], axis=1), -1, 1)))
            for i, k in pairs
        ],
        axis=1,
    )
    return np.hstack([s, direction, theta])


def test_orthogonal_axes_with_signs() -> None:
    m = np.diag([3000.0, -2663.0, 2434.0])  # output 2 wound the other way: along -y
    geo = axis_geometry(m)
    np.testing.assert_allclose(geo.sensitivity, [3000.0, 2663.0, 2434.0])
    np.testing.assert_allclose(geo.unit_vectors, np.diag([1.0, -1.0, 1.0]))
    np.testing.assert_allclose(
        geo.direction_angles_deg, [[0, 90, 90], [90, 180, 90], [90, 90, 0]], atol=1e-12
    )
    np.testing.assert_allclose(geo.inter_axis_angles_deg, 90.0)
    assert geo.max_non_orthogonality_deg == pytest.approx(0.0, abs=1e-12)
    assert geo.sensitivity_sigma is None and geo.sensitivity_unit == "V/T"


def test_known_tilts_give_known_angles() -> None:
    # Output 2 tilted by 3 deg towards +x about z: theta_12 = 87 deg, theta_23 = 90 deg.
    n2 = rotation([0, 0, 1], np.radians(3.0)) @ np.array([0.0, 1.0, 0.0])
    m = np.vstack([2000 * np.array([1.0, 0, 0]), 1500 * n2, 1800 * np.array([0, 0, 1.0])])
    geo = axis_geometry(m)
    np.testing.assert_allclose(geo.inter_axis_angles_deg, [93.0, 90.0, 90.0], atol=1e-12)
    np.testing.assert_allclose(geo.direction_angles_deg[1], [93.0, 3.0, 90.0], atol=1e-12)
    assert geo.max_non_orthogonality_deg == pytest.approx(3.0, abs=1e-12)
    # Rotating the whole sensor leaves S and the thetas unchanged, not the direction angles.
    turned = axis_geometry(m @ rotation([1, 2, 3], 0.4).T)
    np.testing.assert_allclose(turned.sensitivity, geo.sensitivity)
    np.testing.assert_allclose(turned.inter_axis_angles_deg, geo.inter_axis_angles_deg)
    assert not np.allclose(turned.direction_angles_deg, geo.direction_angles_deg, atol=1)


def test_angles_near_0_and_180_deg_are_accurate() -> None:
    # 1e-7 rad off the axis: arccos(cos) would lose it (cos = 1 - 5e-15), atan2 keeps it.
    eps = 1e-7
    m = np.array([[-1.0, eps, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 1000
    geo = axis_geometry(m)
    np.testing.assert_allclose(geo.direction_angles_deg[0, 0], 180 - np.degrees(eps), rtol=1e-14)
    np.testing.assert_allclose(geo.inter_axis_angles_deg[0], 90 - np.degrees(eps), rtol=1e-14)


def test_analytic_jacobian_matches_central_differences() -> None:
    m = PAPER_M
    jac = geometry_jacobian(m)

    def flat(x: Array) -> Array:
        geo = axis_geometry(x.reshape(3, 3))
        return np.radians(
            np.concatenate(
                [
                    np.degrees(geo.sensitivity),
                    geo.direction_angles_deg.ravel(),
                    geo.inter_axis_angles_deg,
                ]
            )
        )

    h = 1e-3  # V/T; truncation error ~ h^2 f''' ~ 1e-6 / 2000^2, far below the tolerance
    numeric = np.column_stack(
        [(flat(m.ravel() + h * e) - flat(m.ravel() - h * e)) / (2 * h) for e in np.eye(9)]
    )
    np.testing.assert_allclose(jac, numeric, atol=1e-9, rtol=1e-6)


@pytest.mark.parametrize("which", ["paper", "tilted"])
def test_propagated_sigma_matches_monte_carlo(which: str) -> None:
    """Draw M from N(M0, C), compare the scatter of every derived figure to its reported sigma.

    Tolerance: with K = 20000 draws the sample std has relative sd 1/sqrt(2K) = 0.5 %; the
    second-order terms of the propagation are ~ sigma_M / S ~ 1e-3 relative. 3 % is > 5 sd.
    """
    rng = np.random.default_rng(42)
    if which == "paper":
        m0 = PAPER_M
    else:
        m0 = np.array([[1500.0, 200.0, -90.0], [-150.0, 2100.0, 60.0], [40.0, -300.0, 900.0]])
    root = rng.normal(size=(12, 12))
    cov12 = root @ root.T * (0.5 / 12)  # ~0.5 (V/T)^2 per parameter, correlated
    geo = axis_geometry(m0, cov12)
    keep = [0, 1, 2, 4, 5, 6, 8, 9, 10]
    draws = rng.multivariate_normal(m0.ravel(), cov12[np.ix_(keep, keep)], size=20000)
    scatter = geometry_vectorised(draws.reshape(-1, 3, 3)).std(axis=0, ddof=1)
    assert geo.sensitivity_sigma is not None
    assert geo.direction_angles_sigma_deg is not None
    assert geo.inter_axis_angles_sigma_deg is not None
    reported = np.concatenate(
        [
            geo.sensitivity_sigma,
            geo.direction_angles_sigma_deg.ravel(),
            geo.inter_axis_angles_sigma_deg,
        ]
    )
    np.testing.assert_allclose(scatter / reported, 1.0, atol=0.03)
    worst = int(np.argmax(np.abs(geo.inter_axis_angles_deg - 90)))
    assert geo.max_non_orthogonality_sigma_deg == geo.inter_axis_angles_sigma_deg[worst]
    # The (9, 9) covariance of M alone gives the same as the (12, 12) one of [M | o].
    same = axis_geometry(m0, cov12[np.ix_(keep, keep)])
    assert same.inter_axis_angles_sigma_deg is not None
    np.testing.assert_array_equal(same.inter_axis_angles_sigma_deg, geo.inter_axis_angles_sigma_deg)


def test_matrix_from_geometry_round_trips() -> None:
    m = np.array([[1500.0, 200.0, -90.0], [-150.0, 2100.0, 60.0], [40.0, -300.0, 900.0]])
    geo = axis_geometry(m)
    np.testing.assert_allclose(
        matrix_from_geometry(geo.sensitivity, geo.direction_angles_deg), m, rtol=1e-12
    )


def test_virtual_axes_after_least_squares_are_unit_and_orthogonal() -> None:
    """Calibrate on one data set, check the virtual axes on an independent one.

    Tolerance: K's errors are the calibration's own (its reported sigma, relative) plus the check
    data's (the reported sigma of K), independent; 5 x their quadrature sum per figure.
    """
    rng = np.random.default_rng(7)
    m = np.array([[1500.0, 200.0, -90.0], [-150.0, 2100.0, 60.0], [40.0, -300.0, 900.0]])
    o = np.array([0.1, -0.2, 0.05])
    sigma_v = 5e-5

    def outputs(b: Array) -> Array:
        return m @ b + o[:, None] + rng.normal(0.0, sigma_v, b.shape)

    b_cal = rng.normal(0.0, 50e-6, (3, 30))
    cal = least_squares(b_cal, outputs(b_cal), sigma_v=[sigma_v] * 3)
    before = axis_geometry(cal.sensitivity_matrix_v_per_t, cal.parameter_covariance)
    b_check = rng.normal(0.0, 50e-6, (3, 30))
    after = virtual_axes(cal.transfer_matrix_t_per_v, cal.offset_v, b_check, outputs(b_check))
    assert after.sensitivity_unit == "T/T"
    assert after.sensitivity_sigma is not None and before.sensitivity_sigma is not None
    assert after.inter_axis_angles_sigma_deg is not None
    assert before.inter_axis_angles_sigma_deg is not None
    assert before.max_non_orthogonality_deg > 5  # the raw axes are far from orthogonal
    s_tol = 5 * np.hypot(after.sensitivity_sigma, before.sensitivity_sigma / before.sensitivity)
    assert np.all(np.abs(after.sensitivity - 1) <= s_tol)
    t_tol = 5 * np.hypot(after.inter_axis_angles_sigma_deg, before.inter_axis_angles_sigma_deg)
    assert np.all(np.abs(after.inter_axis_angles_deg - 90) <= t_tol)
    np.testing.assert_allclose(
        after.direction_angles_deg, [[0, 90, 90], [90, 0, 90], [90, 90, 0]], atol=0.1
    )


def test_virtual_axes_reported_sigma_matches_the_scatter() -> None:
    """A fixed A on 200 independent check sets: the std of K's theta_12 matches its sigma.

    Residual-based sigma with N - 4 = 8 dof: the mean of 200 variances scatters by
    sqrt(2 / 8 / 200) = 3.5 % (1.8 % on the root); the sample std by 5 %. 20 % is > 3.5 sd.
    """
    rng = np.random.default_rng(8)
    m = np.array([[1500.0, 200.0, -90.0], [-150.0, 2100.0, 60.0], [40.0, -300.0, 900.0]])
    o = np.array([0.1, -0.2, 0.05])
    a = np.linalg.inv(m)
    b = rng.normal(0.0, 50e-6, (3, 12))
    clean = m @ b + o[:, None]
    thetas, variances = [], []
    for _ in range(200):
        geo = virtual_axes(a, o, b, clean + rng.normal(0.0, 1e-4, clean.shape))
        assert geo.inter_axis_angles_sigma_deg is not None
        thetas.append(geo.inter_axis_angles_deg[0])
        variances.append(geo.inter_axis_angles_sigma_deg[0] ** 2)
    assert abs(np.std(thetas, ddof=1) / np.sqrt(np.mean(variances)) - 1) < 0.2


def test_geometry_errors() -> None:
    with pytest.raises(ShapeError, match=r"m_v_per_t must have shape \(3, 3\)"):
        axis_geometry(np.eye(2))
    with pytest.raises(NonFiniteError, match="m_v_per_t"):
        axis_geometry(np.diag([1.0, np.nan, 1.0]))
    with pytest.raises(IllConditionedError, match="row 2 of M is zero"):
        axis_geometry(np.diag([1.0, 0.0, 1.0]))
    with pytest.raises(ShapeError, match=r"covariance must be \(12, 12\)"):
        axis_geometry(np.eye(3), np.eye(4))
    with pytest.raises(NonFiniteError, match="covariance"):
        axis_geometry(np.eye(3), np.full((9, 9), np.inf))


def test_virtual_axes_errors() -> None:
    rng = np.random.default_rng(9)
    b = rng.normal(0.0, 50e-6, (3, 10))
    a = np.eye(3) / 2000
    v = 2000 * b
    with pytest.raises(ShapeError, match="b_t has 10 column"):
        virtual_axes(a, np.zeros(3), b, v[:, :9])
    v_bad = v.copy()
    v_bad[0, 4] = np.nan
    with pytest.raises(NonFiniteError, match="v_v"):
        virtual_axes(a, np.zeros(3), b, v_bad)
    with pytest.raises(GeometryError, match="do not span"):
        virtual_axes(a, np.zeros(3), np.vstack([b[:2], b[0]]), v)
    a_dead = a.copy()
    a_dead[2] = 0.0  # a transfer matrix that loses Bz
    with pytest.raises(IllConditionedError, match="calibrated Bz barely responds"):
        virtual_axes(a_dead, np.zeros(3), b, v)
