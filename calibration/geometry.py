"""Axis geometry from a sensitivity matrix: sensitivities, directions, inter-axis angles.

Row i of ``M`` is ``S_i n_i`` (paper eq. 5-6): ``S_i = |M_i|`` and ``n_i = M_i / S_i`` with
``n_i = (cos alpha_i, cos beta_i, cos gamma_i)`` in the lab frame. The inter-axis angles are
``theta_12 = angle(n_1, n_2)``, ``theta_23 = angle(n_2, n_3)``, ``theta_31 = angle(n_3, n_1)``,
in [0, 180] degrees, and the non-orthogonality is ``max |theta - 90 deg|``. A sensor whose
output 1 points along -x has ``alpha_1`` near 180 deg, as the paper's does.

Angles are computed as ``atan2(|u x v|, u . v)``, accurate near 0 and 180 deg where ``arccos``
is not. Their 1-sigma comes from first-order propagation of the covariance of M through the
analytic Jacobian; it is valid while each angle is many sigma away from 0 and 180 deg, where the
angle stops being a smooth function of M.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from calibration._checks import (
    DEFAULT_MAX_CONDITION,
    DEFAULT_MIN_SPREAD,
    LAB_LABELS,
    as_array,
    require_finite,
    require_same_columns,
    require_spanning,
    require_well_conditioned,
)
from calibration.errors import IllConditionedError, ShapeError
from calibration.results import FloatArray, JsonResult
from calibration.solvers import fit_affine

PAIRS = ((0, 1), (1, 2), (2, 0))
"""The axis pairs of theta_12, theta_23, theta_31 (zero-based)."""


@dataclass(frozen=True, eq=False)
class AxisGeometry(JsonResult):
    """Sensitivities and directions of three sensing axes, with 1-sigma where known.

    Attributes:
        sensitivity: (3,) S_i, the row norms of the matrix, in ``sensitivity_unit``.
        sensitivity_unit: "V/T" for a sensor's M; "T/T" for virtual (calibrated) axes.
        unit_vectors: (3, 3) row i = n_i, lab frame.
        direction_angles_deg: (3, 3) row i = (alpha_i, beta_i, gamma_i), degrees.
        inter_axis_angles_deg: (3,) (theta_12, theta_23, theta_31), degrees.
        max_non_orthogonality_deg: max |theta - 90|, degrees.
        sensitivity_sigma: (3,) 1-sigma of S_i, or None without a covariance.
        direction_angles_sigma_deg: (3, 3) 1-sigma of the direction angles, or None.
        inter_axis_angles_sigma_deg: (3,) 1-sigma of the thetas, or None.
        max_non_orthogonality_sigma_deg: 1-sigma of the theta that is furthest from 90, or None.
    """

    SCHEMA: ClassVar[str] = "fluxcal.axes/1"

    sensitivity: FloatArray
    sensitivity_unit: str
    unit_vectors: FloatArray
    direction_angles_deg: FloatArray
    inter_axis_angles_deg: FloatArray
    max_non_orthogonality_deg: float
    sensitivity_sigma: FloatArray | None = None
    direction_angles_sigma_deg: FloatArray | None = None
    inter_axis_angles_sigma_deg: FloatArray | None = None
    max_non_orthogonality_sigma_deg: float | None = None


def _angle(u: FloatArray, v: FloatArray) -> float:
    """Return the angle between unit vectors in radians, accurate over [0, pi]."""
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), float(u @ v)))


def _derived(m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Return S (3,), n (3, 3), direction angles (3, 3) rad, thetas (3,) rad."""
    s = np.linalg.norm(m, axis=1)
    n = m / s[:, None]
    eye = np.eye(3)
    direction = np.array([[_angle(n[i], eye[j]) for j in range(3)] for i in range(3)])
    theta = np.array([_angle(n[i], n[k]) for i, k in PAIRS])
    return s, n, direction, theta


def geometry_jacobian(m_v_per_t: npt.ArrayLike) -> FloatArray:
    """Return the (15, 9) Jacobian of (S_1..3, the 9 direction angles row-major, theta_12,
    theta_23, theta_31) with respect to M row-major; angles in radians.

    dS_i/dM_i = n_i; d(angle to e_j)/dM_i = -(e_j - n_ij n_i) / (S_i sin angle);
    d theta_ik/dM_i = -(n_k - cos theta n_i) / (S_i sin theta), and symmetrically for M_k.
    The vectors in the numerators have length sin(angle), so the quotients are unit vectors,
    computed from their own norms to stay accurate near 0 and 180 deg.
    """
    m = as_array(m_v_per_t, "m_v_per_t", (3, 3))
    s = np.linalg.norm(m, axis=1)
    n = m / s[:, None]
    jac = np.zeros((15, 9))
    eye = np.eye(3)

    def unit(vec: FloatArray) -> FloatArray:
        norm = float(np.linalg.norm(vec))
        return vec / norm if norm > 0 else np.zeros(3)

    for i in range(3):
        jac[i, 3 * i : 3 * i + 3] = n[i]
        for j in range(3):
            jac[3 + 3 * i + j, 3 * i : 3 * i + 3] = -unit(eye[j] - n[i, j] * n[i]) / s[i]
    for row, (i, k) in enumerate(PAIRS):
        c = float(n[i] @ n[k])
        jac[12 + row, 3 * i : 3 * i + 3] = -unit(n[k] - c * n[i]) / s[i]
        jac[12 + row, 3 * k : 3 * k + 3] = -unit(n[i] - c * n[k]) / s[k]
    return jac


def _m_covariance(covariance: npt.ArrayLike) -> FloatArray:
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape == (12, 12):
        keep = [4 * i + j for i in range(3) for j in range(3)]  # drop the offsets
        cov = cov[np.ix_(keep, keep)]
    elif cov.shape != (9, 9):
        raise ShapeError(
            f"covariance must be (12, 12) for [M | o] row-major or (9, 9) for M row-major, "
            f"got {cov.shape}"
        )
    require_finite(cov, "covariance", [f"parameter {k + 1}" for k in range(cov.shape[0])])
    return cov


def axis_geometry(
    m_v_per_t: npt.ArrayLike,
    covariance: npt.ArrayLike | None = None,
    *,
    sensitivity_unit: str = "V/T",
) -> AxisGeometry:
    """Return S_i, n_i, the direction angles and inter-axis angles (deg) of a (3, 3) M.

    m_v_per_t: (3, 3) V/T, rows S_i n_i. covariance: (12, 12) of [M | o] row-major (as in
    ``TransferResult.parameter_covariance``) or (9, 9) of M row-major; gives the 1-sigma fields.
    """
    m = as_array(m_v_per_t, "m_v_per_t", (3, 3))
    require_finite(m, "m_v_per_t")
    zero = np.flatnonzero(np.linalg.norm(m, axis=1) == 0)
    if zero.size:
        raise IllConditionedError(
            f"row {int(zero[0]) + 1} of M is zero: that axis has no sensing direction; "
            "check that it responds to the field"
        )
    s, n, direction, theta = _derived(m)
    non_orth = np.abs(np.degrees(theta) - 90.0)
    worst = int(np.argmax(non_orth))
    sig_s = sig_dir = sig_theta = sig_worst = None
    if covariance is not None:
        cov = _m_covariance(covariance)
        jac = geometry_jacobian(m)
        sig = np.sqrt(np.clip(np.diag(jac @ cov @ jac.T), 0.0, None))
        sig_s = sig[:3]
        sig_dir = np.degrees(sig[3:12]).reshape(3, 3)
        sig_theta = np.degrees(sig[12:])
        sig_worst = float(sig_theta[worst])
    return AxisGeometry(
        sensitivity=s,
        sensitivity_unit=sensitivity_unit,
        unit_vectors=n,
        direction_angles_deg=np.degrees(direction),
        inter_axis_angles_deg=np.degrees(theta),
        max_non_orthogonality_deg=float(non_orth[worst]),
        sensitivity_sigma=sig_s,
        direction_angles_sigma_deg=sig_dir,
        inter_axis_angles_sigma_deg=sig_theta,
        max_non_orthogonality_sigma_deg=sig_worst,
    )


def matrix_from_geometry(
    sensitivity: npt.ArrayLike, direction_angles_deg: npt.ArrayLike
) -> FloatArray:
    """Return M (3, 3) with rows S_i n_i from S (3,) and direction angles (3, 3) in degrees.

    The direction cosines of each row are normalised to a unit vector first, since rounded
    printed angles do not give exactly unit cosines.
    """
    s = as_array(sensitivity, "sensitivity", (3,))
    ang = as_array(direction_angles_deg, "direction_angles_deg", (3, 3))
    require_finite(s, "sensitivity")
    require_finite(ang, "direction_angles_deg")
    cosines = np.cos(np.radians(ang))
    return s[:, None] * cosines / np.linalg.norm(cosines, axis=1)[:, None]


def virtual_axes(
    a_t_per_v: npt.ArrayLike,
    offset_v: npt.ArrayLike,
    b_t: npt.ArrayLike,
    v_v: npt.ArrayLike,
    *,
    max_condition: float = DEFAULT_MAX_CONDITION,
    min_spread: float = DEFAULT_MIN_SPREAD,
) -> AxisGeometry:
    """Return the geometry of the calibrated (virtual) axes on independent data.

    a_t_per_v: (3, 3) the transfer matrix A; offset_v: (3,) o. b_t: (3, N) tesla, the applied
    fields of data not used to find A; v_v: (3, N) volts, the outputs. Applies B_cal = A (V - o),
    fits B_cal = K B + c by least squares and returns the geometry of K (dimensionless, "T/T"):
    sensitivities near 1 and angles near 90 deg for a good calibration (paper Table 1, after).
    The 1-sigma is that of the independent data's noise (from the residuals, N > 4); the
    uncertainty of A itself is a fixed error of this data set and is not included.
    """
    a = as_array(a_t_per_v, "a_t_per_v", (3, 3))
    o = as_array(offset_v, "offset_v", (3,))
    b = as_array(b_t, "b_t", (3, None))
    v = as_array(v_v, "v_v", (3, None))
    require_finite(a, "a_t_per_v", LAB_LABELS)
    require_finite(o, "offset_v")
    require_same_columns(b, "b_t", v, "v_v")
    require_finite(b, "b_t", LAB_LABELS)
    require_finite(v, "v_v")
    require_spanning(b, "b_t", min_spread, centre=True, n_min=4)
    b_cal = a @ (v - o[:, None])
    fit = fit_affine(b, b_cal)
    require_well_conditioned(
        fit.gain,
        "K, the fit of the calibrated field B_cal = K B + c,",
        max_condition,
        row_labels=tuple(f"calibrated B{c}" for c in "xyz"),
        unit="T/T",
    )
    return axis_geometry(fit.gain, fit.covariance, sensitivity_unit="T/T")
