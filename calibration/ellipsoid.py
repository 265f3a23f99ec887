"""Rotation-only calibration without a coil: fit the ellipsoid of the outputs in a uniform field.

Turned freely in a uniform field of magnitude F, the outputs ``V = M b + o`` lie on the ellipsoid
``|A (V - o)| = F`` (``A = M^-1``), the approach of Magneto, MotionCal and drone autopilots. The
data determine ``Q = A^T A`` and ``o`` (9 numbers), and nothing more:

- **the frame**: ``U A`` fits as well as ``A`` for any orthogonal ``U``, so the sensor's
  directions against the lab (and the heading's zero) are not determined. This module returns the
  symmetric positive-definite ``A`` (the polar factor, Magneto's "soft-iron" matrix), whose frame
  is the one closest to the sensor's own output axes; ``align_frame`` finds ``U`` from a few
  known field directions. Rotation-invariant figures are determined: the inter-axis angles, the
  ratios of the sensitivities, the offsets.
- **the scale**, unless the field magnitude is given: without it ``|B|`` is normalised to 1, so A
  is in 1/V ("field in units of the local field") and the sensitivities are in V per unit field.

Coverage decides whether even these are determined: points on one plane or on two parallel
planes (turning about one axis, upright and flipped) lie on a whole family of ellipsoids. The fit
reports the coverage (``SphereCoverage``), refuses a poor one, and refuses a fit whose worst
parameter combination is not determined (see ``calibration._magnitude``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from calibration._checks import (
    DEFAULT_MAX_CONDITION,
    LAB_LABELS,
    as_array,
    require_finite,
    require_same_columns,
    require_well_conditioned,
)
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
from calibration.errors import GeometryError
from calibration.geometry import AxisGeometry, axis_geometry
from calibration.results import FloatArray, JsonResult
from calibration.solvers import NoiseSource, _transfer_covariance

PARAMETER_NAMES = ("A11", "A22", "A33", "A12", "A13", "A23", "o1", "o2", "o3")
"""The 9 parameters of the symmetric A and the offsets, in the order of the covariance."""

UNDETERMINED_FRAME = (
    "a rotation (or reflection) of the frame: the true A is U A for an unknown orthogonal U, so "
    "the direction angles are against the ellipsoid's own frame and the heading's zero is not "
    "known; align_frame finds U from known field directions"
)
UNDETERMINED_SCALE = "the field magnitude: |B| is normalised to 1 (no field magnitude was given)"

MIN_ALIGN_SPREAD = 0.05
"""Smallest accepted ratio of the second to the first singular value of the direction pairs'
cross-covariance in ``align_frame`` (0 when all directions are parallel)."""

TransferUnit = Literal["T/V", "1/V"]


@dataclass(frozen=True, eq=False)
class EllipsoidResult(JsonResult):
    """An ellipsoid (rotation-only) calibration in the ellipsoid's frame.

    Attributes:
        transfer_matrix: A (3, 3), symmetric positive definite, in ``transfer_unit``.
        transfer_unit: "T/V" when the field magnitude was given, "1/V" when |B| = 1.
        offset_v: o (3,) V.
        sensitivity_matrix: M = A^-1 (3, 3), V/T or V per unit field.
        axes: S_i, direction angles (against the ellipsoid frame) and inter-axis angles.
        parameter_names: ``PARAMETER_NAMES``; parameter_covariance: (9, 9) or None.
        sensor_covariance: (12, 12) of [M | o] row-major; transfer_covariance: of [A | o].
        residuals: (N,) |A (v - o)| - F in the field unit (T, or fractions of |B|).
        residual_rms: their rms. reduced_chi2: with sigma_v, else None. noise_source.
        coverage: how well the directions cover the sphere.
        magnitude_known: whether a field magnitude fixed the scale.
        undetermined: what the data cannot determine, in words.
        n_samples, dof (N - 9), evaluations.
    """

    SCHEMA: ClassVar[str] = "fluxcal.ellipsoid/1"

    transfer_matrix: FloatArray
    transfer_unit: TransferUnit
    offset_v: FloatArray
    sensitivity_matrix: FloatArray
    axes: AxisGeometry
    parameter_names: tuple[str, ...]
    parameter_covariance: FloatArray | None
    sensor_covariance: FloatArray | None
    transfer_covariance: FloatArray | None
    residuals: FloatArray
    residual_rms: float
    reduced_chi2: float | None
    noise_source: NoiseSource
    coverage: SphereCoverage
    magnitude_known: bool
    undetermined: tuple[str, ...]
    n_samples: int
    dof: int
    evaluations: int

    def calibrate(self, v_v: npt.ArrayLike) -> FloatArray:
        """Return A (V - o), (3, N) in the field unit and the ellipsoid frame, from volts."""
        v = np.asarray(v_v, dtype=np.float64)
        return self.transfer_matrix @ (v - self.offset_v[:, None])


_SYM_INDEX = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _model(theta_a: FloatArray) -> tuple[FloatArray, FloatArray]:
    a = np.empty((3, 3))
    da = np.zeros((6, 3, 3))
    for p, (i, j) in enumerate(_SYM_INDEX):
        a[i, j] = a[j, i] = theta_a[p]
        da[p, i, j] = da[p, j, i] = 1.0
    return a, da


def _sqrt_psd(q: FloatArray) -> FloatArray:
    w, vec = np.linalg.eigh(q)
    return (vec * np.sqrt(w)) @ vec.T


def ellipsoid_calibration(
    v_v: npt.ArrayLike,
    field_magnitude_t: npt.ArrayLike | None = None,
    *,
    sigma_v: npt.ArrayLike | None = None,
    max_gap_deg: float = DEFAULT_MAX_GAP_DEG,
    min_scatter_eigenvalue: float = DEFAULT_MIN_SCATTER_EIGENVALUE,
    max_relative_sigma: float = DEFAULT_MAX_RELATIVE_SIGMA,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> EllipsoidResult:
    """Fit the ellipsoid |A (v - o)| = F (or 1) to (3, N) outputs taken in a uniform field.

    Args:
        v_v: (3, N) outputs, volts, from free rotations in a uniform field (N >= 12).
        field_magnitude_t: the field magnitude, tesla (one number or (N,)), or None to normalise
            |B| to 1 (A then in 1/V).
        sigma_v: (3,) or (3, N) 1-sigma per sample, volts; else from the residuals.
        max_gap_deg, min_scatter_eigenvalue, max_relative_sigma: as in ``scalar_calibration``.

    Raises:
        ShapeError, NonFiniteError: bad arrays. CalibrationError: a magnitude <= 0.
        GeometryError: poor coverage (quoted), or an undetermined parameter combination.
        IllConditionedError: an ill-conditioned M.
    """
    v = check_samples(v_v)
    known = field_magnitude_t is not None
    f = field_magnitudes(field_magnitude_t, v.shape[1]) if known else np.ones(v.shape[1])
    start = algebraic_ellipsoid(v, f)
    if start is None:
        coverage = sphere_coverage(v - v.mean(axis=1, keepdims=True))
        raise GeometryError(
            "the outputs do not lie on an ellipsoid (the best quadric through them is not one), "
            f"so the rotations cover too little of the sphere: {coverage.message}"
            + ("" if coverage.poor else "; turn the sensor about at least two different axes")
        )
    q, o0 = start
    f_mean = float(np.mean(f))
    a0 = _sqrt_psd(q)
    coverage = sphere_coverage(
        a0 @ (v - o0[:, None]),
        max_gap_deg=max_gap_deg,
        min_scatter_eigenvalue=min_scatter_eigenvalue,
    )
    if coverage.poor:
        raise GeometryError(f"ellipsoid calibration refused: {coverage.message}")
    theta0 = np.concatenate([[a0[i, j] for i, j in _SYM_INDEX], o0])
    a_scale = float(np.mean(np.abs(np.diag(a0))))
    x_scale = np.concatenate([np.full(6, a_scale), np.full(3, f_mean / a_scale)])
    fit = fit_magnitude(_model, theta0, x_scale, v, f, sigma_v)
    require_determined(fit, _model, x_scale, v, f, PARAMETER_NAMES, coverage, max_relative_sigma)
    a = fit.transfer
    o = fit.offset_v
    m = np.linalg.inv(a)
    unit = "V/T" if known else "V per unit field"
    require_well_conditioned(m, "the fitted M", max_condition, offset_v=o, unit=unit)
    sensor_cov = None
    if fit.covariance is not None:
        # d[M | o] / d theta: dM = -M dA M for each symmetric basis matrix.
        _, da = _model(fit.theta[:6])
        jac = np.zeros((12, 9))
        for p in range(6):
            dm = -m @ da[p] @ m
            for i in range(3):
                jac[4 * i : 4 * i + 3, p] = dm[i]
        for i in range(3):
            jac[4 * i + 3, 6 + i] = 1.0
        sensor_cov = jac @ fit.covariance @ jac.T
    undetermined = (UNDETERMINED_FRAME,) if known else (UNDETERMINED_FRAME, UNDETERMINED_SCALE)
    return EllipsoidResult(
        transfer_matrix=a,
        transfer_unit="T/V" if known else "1/V",
        offset_v=o,
        sensitivity_matrix=m,
        axes=axis_geometry(m, sensor_cov, sensitivity_unit=unit),
        parameter_names=PARAMETER_NAMES,
        parameter_covariance=fit.covariance,
        sensor_covariance=sensor_cov,
        transfer_covariance=_transfer_covariance(a, sensor_cov),
        residuals=fit.residuals_t,
        residual_rms=float(np.sqrt(np.mean(fit.residuals_t**2))),
        reduced_chi2=fit.reduced_chi2,
        noise_source=fit.noise_source,
        coverage=coverage,
        magnitude_known=known,
        undetermined=undetermined,
        n_samples=int(v.shape[1]),
        dof=fit.dof,
        evaluations=fit.evaluations,
    )


@dataclass(frozen=True, eq=False)
class FrameAlignment(JsonResult):
    """The orthogonal U that turns a magnitude-only calibration into the lab frame.

    Attributes:
        rotation: U (3, 3), orthogonal: b_lab = U A (v - o).
        transfer_matrix: U A, the aligned transfer matrix (the unit of the A given).
        is_reflection: det U = -1 (the sensor is the mirror image of its ellipsoid frame).
        handedness_determined: the directions span 3-D, so they tell a rotation from a
            reflection; with coplanar directions U is taken as a proper rotation.
        rotation_angle_deg: the angle of U (of -U for a reflection), degrees.
        residual_rms_deg: rms angle between U b_cal and the reference directions, degrees.
        n_directions: directions used.
    """

    SCHEMA: ClassVar[str] = "fluxcal.frame-alignment/1"

    rotation: FloatArray
    transfer_matrix: FloatArray
    is_reflection: bool
    handedness_determined: bool
    rotation_angle_deg: float
    residual_rms_deg: float
    n_directions: int


def align_frame(
    transfer_matrix: npt.ArrayLike,
    offset_v: npt.ArrayLike,
    v_v: npt.ArrayLike,
    reference_directions: npt.ArrayLike,
    *,
    allow_reflection: bool = True,
) -> FrameAlignment:
    """Return the orthogonal U with U A (v - o) along the known lab directions (least squares).

    transfer_matrix: (3, 3) A of an ellipsoid or scalar calibration; offset_v: (3,) o; v_v:
    (3, N) outputs in N >= 2 orientations whose lab-frame field directions are known,
    ``reference_directions`` (3, N) (any lengths: only directions are used). The solution is the
    orthogonal Procrustes (Kabsch) fit of the unit vectors; with ``allow_reflection`` False, or
    with coplanar directions (two tell no handedness), U is kept a proper rotation.
    """
    a = as_array(transfer_matrix, "transfer_matrix", (3, 3))
    o = as_array(offset_v, "offset_v", (3,))
    v = as_array(v_v, "v_v", (3, None))
    ref = as_array(reference_directions, "reference_directions", (3, None))
    require_finite(a, "transfer_matrix", LAB_LABELS)
    require_finite(o, "offset_v")
    require_finite(v, "v_v")
    require_finite(ref, "reference_directions", LAB_LABELS)
    require_same_columns(v, "v_v", ref, "reference_directions")
    cal = a @ (v - o[:, None])
    n_cal, n_ref = np.linalg.norm(cal, axis=0), np.linalg.norm(ref, axis=0)
    if np.any(n_cal == 0) or np.any(n_ref == 0):
        raise GeometryError(
            "a calibrated field or a reference direction is zero: every column must name a "
            "direction; drop the zero ones"
        )
    x, y = cal / n_cal, ref / n_ref
    h = x @ y.T
    w, s, zt = np.linalg.svd(h)
    if v.shape[1] < 2 or s[1] < MIN_ALIGN_SPREAD * s[0]:
        raise GeometryError(
            f"the {v.shape[1]} reference direction(s) are (nearly) parallel (singular values "
            f"{', '.join(f'{x:.3g}' for x in s)}; ratio threshold {MIN_ALIGN_SPREAD:g}): "
            "a rotation needs at least two known directions far from parallel, e.g. the field "
            "upright and after a 90 deg turn about a horizontal axis"
        )
    u = zt.T @ w.T
    determined = bool(s[2] >= MIN_ALIGN_SPREAD * s[0])
    if (not allow_reflection or not determined) and np.linalg.det(u) < 0:
        u = zt.T @ np.diag([1.0, 1.0, -1.0]) @ w.T
    reflection = bool(np.linalg.det(u) < 0)
    proper = -u if reflection else u
    angle = float(np.degrees(np.arccos(np.clip((np.trace(proper) - 1.0) / 2.0, -1.0, 1.0))))
    aligned = u @ x
    err = np.arctan2(np.linalg.norm(np.cross(aligned.T, y.T), axis=1), np.sum(aligned * y, axis=0))
    return FrameAlignment(
        rotation=u,
        transfer_matrix=u @ a,
        is_reflection=reflection,
        handedness_determined=determined,
        rotation_angle_deg=angle,
        residual_rms_deg=float(np.degrees(np.sqrt(np.mean(err**2)))),
        n_directions=int(v.shape[1]),
    )


__all__ = [
    "PARAMETER_NAMES",
    "EllipsoidResult",
    "FrameAlignment",
    "SphereCoverage",
    "align_frame",
    "ellipsoid_calibration",
    "sphere_coverage",
]
