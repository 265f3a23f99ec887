"""Scalar calibration: 3 gains, 3 offsets and 3 non-orthogonality angles from |B| alone.

Model (the 9-parameter calibration of the Oersted, CHAMP and Swarm vector magnetometers):

    V = M b + o,   M = S P,   |A (V - o)| = F,   A = M^-1

    S = diag(s_1, s_2, s_3)                                   gains, V/T (s_i = S_i = |M_i|)
    P = [[1,        0,        0                           ],
         [-sin u_1, cos u_1,  0                           ],
         [sin u_2,  sin u_3,  sqrt(1 - sin^2 u_2 - sin^2 u_3)]]

``F`` is the field magnitude at the sensor (known: a number the user enters for the Earth's
field, a reference scalar magnetometer's reading per sample, or a single-axis coil field
``constant |i|``), and ``b`` the field in the *sensor frame* that this parametrisation fixes:
x along output 1's sensing direction, y in the plane of outputs 1 and 2 (on output 2's side),
z perpendicular to both on output 3's side (so the frame is right-handed for a right-handed
sensor; magnitudes cannot tell a sensor from its mirror image). Rows of ``M`` are ``s_i n_i``
with ``n_i`` the rows of ``P``, so ``u_1 = theta_12 - 90 deg`` (n_1 . n_2 = -sin u_1),
``sin u_2 = n_3 . n_1`` (so ``theta_31 = 90 deg - u_2``) and ``sin u_3 = n_3 . y``
(``theta_23 = 90 deg - u_3`` to first order); the exact inter-axis angles are in ``axes``.

Mapping to the lab frame. Magnitudes are blind to rotations, so this frame is tied to the sensor,
not the lab: ``M_lab = M R`` and ``A_lab = R^T A`` with ``R`` the rotation from the lab frame to
this frame (rows: n_1, the unit part of n_2 perpendicular to n_1, and their cross product).
``S_i``, the inter-axis angles and the offsets are frame-free and compare directly with the
lab-frame methods; the direction angles here are against the sensor frame. To express ``A`` in
the lab frame, use ``calibration.ellipsoid.align_frame`` with a few known field directions.

Independence of the coil: the fit uses only |B|, so the coil's orthogonality does not enter when
``F`` comes from a scalar reference or from single-axis coil fields; diagonal coil fields whose
magnitude is computed from the nominal coil matrix carry the coil's non-orthogonality into F to
first order, and should not be used without a scalar reference.

The fit is ``calibration._magnitude.fit_magnitude`` (Levenberg-Marquardt on ``|A (v - o)| - F``,
analytic Jacobian, covariance ``(J^T W J)^-1``), started from the algebraic ellipsoid fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from calibration._checks import DEFAULT_MAX_CONDITION, require_well_conditioned
from calibration._magnitude import (
    DEFAULT_MAX_GAP_DEG,
    DEFAULT_MAX_RELATIVE_SIGMA,
    DEFAULT_MIN_SCATTER_EIGENVALUE,
    SphereCoverage,
    algebraic_ellipsoid,
    check_samples,
    field_magnitudes,
    fit_magnitude,
    require_determined,
    sphere_coverage,
)
from calibration.errors import GeometryError, IllConditionedError
from calibration.geometry import AxisGeometry, axis_geometry
from calibration.results import FloatArray, JsonResult
from calibration.solvers import NoiseSource, _transfer_covariance

PARAMETER_NAMES = ("s1", "s2", "s3", "u1", "u2", "u3", "o1", "o2", "o3")
"""The 9 parameters, in the order of ``parameter_covariance``: V/T, rad, V."""

SENSOR_FRAME = (
    "sensor frame: x along output 1's sensing direction, y in the plane of outputs 1 and 2, "
    "z perpendicular to both on output 3's side; M_lab = M R and A_lab = R^T A for the "
    "orthogonal R from the lab frame to it (use align_frame with known field directions)"
)


@dataclass(frozen=True, eq=False)
class ScalarResult(JsonResult):
    """A scalar (9-parameter) calibration, in the sensor frame of the module docstring.

    Attributes:
        transfer_matrix_t_per_v: A = M^-1 (3, 3) T/V, lower triangular.
        offset_v: o (3,) V.
        sensitivity_matrix_v_per_t: M = S P (3, 3) V/T, lower triangular.
        gains_v_per_t: (3,) s_i. non_orthogonality_deg: (3,) u_1, u_2, u_3, degrees.
        gains_sigma_v_per_t, non_orthogonality_sigma_deg, offset_sigma_v: 1-sigma, or None.
        axes: S_i, the direction angles (against the sensor frame) and the inter-axis angles.
        parameter_names: ``PARAMETER_NAMES``. parameter_covariance: (9, 9) in V/T, rad, V.
        sensor_covariance: (12, 12) of [M | o] row-major; transfer_covariance: of [A | o].
        residuals_t: (N,) |A (v - o)| - F, tesla. residual_rms_t: their rms.
        reduced_chi2: with sigma_v given, else None. noise_source: "given", "residuals", "none".
        coverage: how well the directions cover the sphere.
        n_samples, dof (N - 9), evaluations (function evaluations of the fit).
        frame: the frame convention in words.
    """

    SCHEMA: ClassVar[str] = "fluxcal.scalar/1"

    transfer_matrix_t_per_v: FloatArray
    offset_v: FloatArray
    sensitivity_matrix_v_per_t: FloatArray
    gains_v_per_t: FloatArray
    non_orthogonality_deg: FloatArray
    gains_sigma_v_per_t: FloatArray | None
    non_orthogonality_sigma_deg: FloatArray | None
    offset_sigma_v: FloatArray | None
    axes: AxisGeometry
    parameter_names: tuple[str, ...]
    parameter_covariance: FloatArray | None
    sensor_covariance: FloatArray | None
    transfer_covariance: FloatArray | None
    residuals_t: FloatArray
    residual_rms_t: float
    reduced_chi2: float | None
    noise_source: NoiseSource
    coverage: SphereCoverage
    n_samples: int
    dof: int
    evaluations: int
    frame: str

    def calibrate(self, v_v: npt.ArrayLike) -> FloatArray:
        """Return B = A (V - o), (3, N) tesla in the sensor frame, from (3, N) volts."""
        v = np.asarray(v_v, dtype=np.float64)
        return self.transfer_matrix_t_per_v @ (v - self.offset_v[:, None])


def _p_matrix(u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return P (3, 3) and dP/du (3, 3, 3) for the angles u (3,) in radians."""
    s1, s2, s3 = np.sin(u)
    c1, c2, c3 = np.cos(u)
    p33_sq = 1.0 - s2 * s2 - s3 * s3
    if p33_sq <= 0:
        raise IllConditionedError(
            f"the non-orthogonality angles u2 = {np.degrees(u[1]):.3g} deg and u3 = "
            f"{np.degrees(u[2]):.3g} deg leave output 3 no component along z: the fit diverged; "
            "check that the field magnitudes belong to the samples"
        )
    p33 = np.sqrt(p33_sq)
    p = np.array([[1.0, 0.0, 0.0], [-s1, c1, 0.0], [s2, s3, p33]])
    dp = np.zeros((3, 3, 3))
    dp[0, 1] = [-c1, -s1, 0.0]
    dp[1, 2] = [c2, 0.0, -s2 * c2 / p33]
    dp[2, 2] = [0.0, c3, -s3 * c3 / p33]
    return p, dp


def _model(theta_a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return A (3, 3) and dA/dtheta (6, 3, 3) for theta_a = (s1, s2, s3, u1, u2, u3)."""
    s = theta_a[:3]
    p, dp = _p_matrix(theta_a[3:6])
    m = s[:, None] * p
    a = np.linalg.inv(m)
    dm = np.zeros((6, 3, 3))
    for i in range(3):
        dm[i, i] = p[i]
    dm[3:] = s[None, :, None] * dp
    return a, -np.einsum("ab,pbc,cd->pad", a, dm, a)


def _matrix(theta_a: FloatArray) -> FloatArray:
    p, _ = _p_matrix(theta_a[3:6])
    return theta_a[:3, None] * p


def _sensor_jacobian(theta: FloatArray) -> FloatArray:
    """Return d[M | o] (12, row-major) / d theta (9,)."""
    s = theta[:3]
    p, dp = _p_matrix(theta[3:6])
    jac = np.zeros((12, 9))
    for i in range(3):
        for j in range(3):
            row = 4 * i + j
            jac[row, i] = p[i, j]
            jac[row, 3:6] = s[i] * dp[:, i, j]
        jac[4 * i + 3, 6 + i] = 1.0
    return jac


def scalar_calibration(
    v_v: npt.ArrayLike,
    field_magnitude_t: npt.ArrayLike,
    *,
    sigma_v: npt.ArrayLike | None = None,
    max_gap_deg: float = DEFAULT_MAX_GAP_DEG,
    min_scatter_eigenvalue: float = DEFAULT_MIN_SCATTER_EIGENVALUE,
    max_relative_sigma: float = DEFAULT_MAX_RELATIVE_SIGMA,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> ScalarResult:
    """Fit gains, offsets and non-orthogonality angles to |A (v - o)| = F (module docstring).

    Args:
        v_v: (3, N) outputs, volts, one column per field direction (N >= 12).
        field_magnitude_t: the field magnitude, tesla: one number for all samples or (N,).
        sigma_v: (3,) or (3, N) 1-sigma of each sample, volts; else from the residuals.
        max_gap_deg, min_scatter_eigenvalue: coverage thresholds (``SphereCoverage``).
        max_relative_sigma: largest accepted 1-sigma of the worst-determined (scaled) parameter
            combination.

    Raises:
        ShapeError, NonFiniteError: bad arrays. CalibrationError: a magnitude <= 0.
        GeometryError: the directions cover too little of the sphere (the coverage is quoted),
            or leave a parameter combination undetermined.
        IllConditionedError: the fitted M is singular or ill-conditioned.
    """
    v = check_samples(v_v)
    f = field_magnitudes(field_magnitude_t, v.shape[1])
    start = algebraic_ellipsoid(v, f)
    if start is None:
        coverage = sphere_coverage(v - v.mean(axis=1, keepdims=True))
        raise GeometryError(
            "the outputs do not lie on an ellipsoid (the best quadric through them is not one), "
            f"so the field directions cover too little of the sphere: {coverage.message}"
            + ("" if coverage.poor else "; turn the sensor about at least two different axes")
        )
    q, o0 = start
    f_mean = float(np.mean(f))
    # Q = A^T A and A = M^-1, so M M^T = Q^-1: M is its (lower) Cholesky factor.
    m0 = np.linalg.cholesky(np.linalg.inv(q))
    coverage = sphere_coverage(
        np.linalg.solve(m0, v - o0[:, None]),
        max_gap_deg=max_gap_deg,
        min_scatter_eigenvalue=min_scatter_eigenvalue,
    )
    if coverage.poor:
        raise GeometryError(f"scalar calibration refused: {coverage.message}")
    s0 = np.linalg.norm(m0, axis=1)
    n0 = m0 / s0[:, None]
    u0 = np.array([np.arcsin(-n0[1, 0]), np.arcsin(n0[2, 0]), np.arcsin(n0[2, 1])])
    theta0 = np.concatenate([s0, u0, o0])
    x_scale = np.concatenate([s0, np.ones(3), np.full(3, float(np.mean(s0)) * f_mean)])
    fit = fit_magnitude(_model, theta0, x_scale, v, f, sigma_v)
    require_determined(fit, _model, x_scale, v, f, PARAMETER_NAMES, coverage, max_relative_sigma)
    theta = fit.theta
    m = _matrix(theta[:6])
    o = fit.offset_v
    require_well_conditioned(m, "the fitted M", max_condition, offset_v=o)
    a = np.linalg.inv(m)
    cov = fit.covariance
    sensor_cov = None if cov is None else _sensor_jacobian(theta) @ cov @ _sensor_jacobian(theta).T
    sig = None if cov is None else np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return ScalarResult(
        transfer_matrix_t_per_v=a,
        offset_v=o,
        sensitivity_matrix_v_per_t=m,
        gains_v_per_t=theta[:3].copy(),
        non_orthogonality_deg=np.degrees(theta[3:6]),
        gains_sigma_v_per_t=None if sig is None else sig[:3],
        non_orthogonality_sigma_deg=None if sig is None else np.degrees(sig[3:6]),
        offset_sigma_v=None if sig is None else sig[6:9],
        axes=axis_geometry(m, sensor_cov),
        parameter_names=PARAMETER_NAMES,
        parameter_covariance=cov,
        sensor_covariance=sensor_cov,
        transfer_covariance=_transfer_covariance(a, sensor_cov),
        residuals_t=fit.residuals_t,
        residual_rms_t=float(np.sqrt(np.mean(fit.residuals_t**2))),
        reduced_chi2=fit.reduced_chi2,
        noise_source=fit.noise_source,
        coverage=coverage,
        n_samples=int(v.shape[1]),
        dof=fit.dof,
        evaluations=fit.evaluations,
        frame=SENSOR_FRAME,
    )


__all__ = ["PARAMETER_NAMES", "SENSOR_FRAME", "ScalarResult", "scalar_calibration"]
