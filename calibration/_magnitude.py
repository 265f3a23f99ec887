"""The engine shared by the scalar and the ellipsoid calibrations: fit |A (v - o)| = F.

Both calibrations see only the magnitude of the field, so only ``Q = A^T A`` (6 numbers) and
``o`` (3) are determined; ``A`` itself is fixed up to an orthogonal ``U`` (``U A`` fits equally).
The two modules differ in how they fix ``U``: the scalar calibration takes ``M = A^-1`` lower
triangular (the Oersted/CHAMP/Swarm convention), the ellipsoid calibration takes ``A``
symmetric positive definite. This module holds the nonlinear least squares on the residuals
``r_n = |A (v_n - o)| - F_n``, the algebraic ellipsoid fit that starts it, and the coverage
measures of the sphere of field directions.

Noise: with ``sigma_v`` (3,) or (3, N) the residual of sample n has the field-equivalent 1-sigma
``sigma_F,n = |diag(sigma_v,n) A^T b_n|`` (first order, ``b_n`` the unit calibrated field),
evaluated at the start and again at the solution (the fit is repeated once with the updated
weights). Without it the residuals are unweighted and their rms over ``N - 9`` dof sets the scale.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from calibration._checks import as_array, require_finite, shape_of
from calibration.errors import CalibrationError, GeometryError, ShapeError
from calibration.results import FloatArray, JsonResult
from calibration.solvers import NoiseSource, _positive_sigma

MIN_SAMPLES = 12
"""Fewest samples a magnitude fit accepts: 9 parameters, 10 for the algebraic start, spare dof."""

DEFAULT_MAX_GAP_DEG = 75.0
"""Largest accepted empty cap on the sphere of directions: a point of the sphere farther than this
from every measured direction means a region the data never visited (a hemisphere alone: 90)."""

DEFAULT_MIN_SCATTER_EIGENVALUE = 0.05
"""Smallest accepted eigenvalue of the direction scatter (1/N) sum u u^T (1/3 each when
isotropic, 0 when every direction lies on one great circle)."""

DEFAULT_MAX_RELATIVE_SIGMA = 0.05
"""Largest accepted 1-sigma of the worst-determined parameter combination, in scaled units (gains
relative to themselves, angles in radians, offsets relative to S |B|): 1 / DEFAULT_MIN_SNR."""

_PHI = (1.0 + 5.0**0.5) / 2.0


def _icosahedron_face_centres() -> FloatArray:
    """Return the 20 unit face centres (3, 20) of an icosahedron (the dodecahedron's vertices)."""
    pts = [(s1, s2, s3) for s1, s2, s3 in itertools.product((-1.0, 1.0), repeat=3)]
    for a, b in itertools.product((-1.0, 1.0), repeat=2):
        pts += [(0.0, a / _PHI, b * _PHI), (a / _PHI, b * _PHI, 0.0), (b * _PHI, 0.0, a / _PHI)]
    arr = np.array(pts).T
    return arr / np.linalg.norm(arr, axis=0)


def _fibonacci_sphere(n: int) -> FloatArray:
    """Return n nearly uniform unit vectors (3, n) on the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z**2)
    phi = np.pi * (1.0 + 5.0**0.5) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z])


_CELLS = _icosahedron_face_centres()
_GRID = _fibonacci_sphere(2000)
_MAX_GAP_DIRECTIONS = 4000


@dataclass(frozen=True, eq=False)
class SphereCoverage(JsonResult):
    """How well a set of field directions covers the sphere.

    Attributes:
        n_directions: directions measured.
        cells_hit, n_cells: cells of the 20-face icosahedral partition (each 1/20 of the sphere)
            that hold at least one direction.
        cell_fraction: cells_hit / n_cells.
        max_gap_deg: the largest angle from any point of the sphere to the nearest direction
            (a 2000-point grid): the radius of the largest region never visited.
        scatter_eigenvalues: (3,) ascending eigenvalues of (1/N) sum u u^T (1/3 each when
            isotropic; the smallest is 0 when all directions lie on one great circle).
        poor: max_gap_deg or the smallest eigenvalue fails its threshold.
        message: what the figures mean and, when poor, what to do.
    """

    SCHEMA: ClassVar[str] = "fluxcal.sphere-coverage/1"

    n_directions: int
    cells_hit: int
    n_cells: int
    cell_fraction: float
    max_gap_deg: float
    scatter_eigenvalues: FloatArray
    poor: bool
    message: str


def sphere_coverage(
    directions: npt.ArrayLike,
    *,
    max_gap_deg: float = DEFAULT_MAX_GAP_DEG,
    min_scatter_eigenvalue: float = DEFAULT_MIN_SCATTER_EIGENVALUE,
) -> SphereCoverage:
    """Return the coverage of the sphere by (3, N) directions (any lengths; zeros ignored)."""
    u = as_array(directions, "directions", (3, None))
    require_finite(u, "directions", ("x", "y", "z"))
    norm = np.linalg.norm(u, axis=0)
    u = u[:, norm > 0] / norm[norm > 0]
    n = u.shape[1]
    if n == 0:
        raise GeometryError("no nonzero field direction was given: the coverage is empty")
    hit = np.unique(np.argmax(_CELLS.T @ u, axis=0)).size
    sub = u if n <= _MAX_GAP_DIRECTIONS else u[:, :: int(np.ceil(n / _MAX_GAP_DIRECTIONS))]
    nearest = np.max(_GRID.T @ sub, axis=1)
    gap = float(np.degrees(np.max(np.arccos(np.clip(nearest, -1.0, 1.0)))))
    eig = np.linalg.eigvalsh(u @ u.T / n)
    poor = gap > max_gap_deg or eig[0] < min_scatter_eigenvalue
    text = (
        f"{n} directions hit {hit} of {_CELLS.shape[1]} icosahedral cells "
        f"({100 * hit / _CELLS.shape[1]:.0f} %); the largest unvisited cap has radius {gap:.0f} "
        f"deg (threshold {max_gap_deg:g}); the direction scatter's smallest eigenvalue is "
        f"{eig[0]:.3f} (1/3 isotropic, threshold {min_scatter_eigenvalue:g})"
    )
    if poor:
        text += (
            ": coverage is poor; turn the sensor (or the field) through more of the sphere, "
            "about at least two different axes, so that every region is within "
            f"{max_gap_deg:g} deg of a measured direction"
        )
    return SphereCoverage(
        n_directions=n,
        cells_hit=int(hit),
        n_cells=int(_CELLS.shape[1]),
        cell_fraction=hit / _CELLS.shape[1],
        max_gap_deg=gap,
        scatter_eigenvalues=eig,
        poor=bool(poor),
        message=text,
    )


def field_magnitudes(field_magnitude_t: npt.ArrayLike, n: int) -> FloatArray:
    """Return F as (n,) tesla from a scalar or (n,), checked finite and > 0."""
    shape = shape_of(field_magnitude_t)
    if shape == ():
        f = np.full(n, float(np.asarray(field_magnitude_t, dtype=np.float64)))
    else:
        f = as_array(field_magnitude_t, "field_magnitude_t", (n,))
    require_finite(f, "field_magnitude_t")
    if np.any(f <= 0):
        k = int(np.flatnonzero(f <= 0)[0])
        raise CalibrationError(
            f"field_magnitude_t must be > 0 T; sample {k} has {f[k]:.4g} T: give the total field "
            "at the sensor (the number entered, or the reference magnetometer's reading)"
        )
    return f


def check_samples(v_v: npt.ArrayLike) -> FloatArray:
    """Return the (3, N) volts, checked: finite and at least MIN_SAMPLES columns."""
    v = as_array(v_v, "v_v", (3, None))
    require_finite(v, "v_v")
    if v.shape[1] < MIN_SAMPLES:
        raise ShapeError(
            f"v_v holds {v.shape[1]} sample(s) but a magnitude calibration needs at least "
            f"{MIN_SAMPLES} (9 parameters and spare degrees of freedom); measure more field "
            "directions"
        )
    return v


CONSTANT_MAGNITUDE_SPREAD = 1e-3
"""Relative spread of F^2 below which the algebraic start treats the magnitude as constant."""


def algebraic_ellipsoid(v: FloatArray, f: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Return (Q, o) with (v - o)^T Q (v - o) ~ F^2 from the algebraic quadric fit, or None.

    The fit is the homogeneous least squares (smallest singular vector) of
    ``v^T Q v - 2 l^T v + c - kappa F_n^2 = 0`` on centred and scaled data, for Q (symmetric),
    l = Q o, c and kappa. With a (nearly) constant magnitude the c and kappa columns coincide,
    so kappa is dropped and the magnitude's mean used. None when the best quadric is not an
    ellipsoid (Q not positive definite): the points do not enclose a volume.
    """
    c0 = v.mean(axis=1)
    s0 = float(np.sqrt(np.mean(np.sum((v - c0[:, None]) ** 2, axis=0)))) or 1.0
    f2 = f**2 / float(np.mean(f**2))
    x, y, z = (v - c0[:, None]) / s0
    columns = [x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, -2 * x, -2 * y, -2 * z]
    columns.append(np.ones_like(x))
    varying = float(np.std(f2)) > CONSTANT_MAGNITUDE_SPREAD
    if varying:
        columns.append(-f2)
    q = np.linalg.svd(np.column_stack(columns), full_matrices=False)[2][-1]
    quad = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    if np.sum(np.diag(quad)) < 0:
        q, quad = -q, -quad
    if not np.all(np.isfinite(quad)) or np.any(np.linalg.eigvalsh(quad) <= 0):
        return None
    centre = np.linalg.solve(quad, q[6:9])
    # (x - centre)^T quad (x - centre) = kappa F^2 - c + centre^T quad centre, = k F^2 / <F^2>.
    if varying:
        kappa = float(q[10])
        if not kappa > 0:
            return None
        quad, c = quad / kappa, float(q[9]) / kappa
        centre_term = float(centre @ quad @ centre)
        if abs(centre_term - c) > 0.1 * float(np.mean(f2)):
            return None  # the shells are not one ellipsoid scaled by F
        k = 1.0
    else:
        k = float(centre @ quad @ centre - q[9])
        if not k > 0:
            return None
    return quad / k * float(np.mean(f**2)) / s0**2, c0 + s0 * centre


ModelFn = Callable[[FloatArray], tuple[FloatArray, FloatArray]]
"""theta (6,) -> (A (3, 3), dA/dtheta (6, 3, 3))."""


@dataclass(frozen=True)
class MagnitudeFit:
    """The solution of |A (v - o)| = F: theta (9,) = (6 of A, then o), with its covariance."""

    theta: FloatArray
    transfer: FloatArray
    offset_v: FloatArray
    covariance: FloatArray | None
    residuals_t: FloatArray
    sigma_t: FloatArray | None
    reduced_chi2: float | None
    noise_source: NoiseSource
    dof: int
    evaluations: int


def _residuals_and_jacobian(
    model: ModelFn, theta: FloatArray, v: FloatArray, f: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Return r (N,), J (N, 9), the calibrated field (3, N) and A (3, 3)."""
    a, da = model(theta[:6])
    w = v - theta[6:9, None]
    b = a @ w
    mag = np.linalg.norm(b, axis=0)
    bhat = b / mag
    jac = np.empty((v.shape[1], 9))
    # d|A w| / dtheta_A = bhat^T (dA/dtheta) w; d|A w| / do = -bhat^T A.
    jac[:, :6] = np.einsum("an,pab,bn->np", bhat, da, w)
    jac[:, 6:] = -(a.T @ bhat).T
    return mag - f, jac, b, a


def _field_sigma(a: FloatArray, b: FloatArray, sigma_v: FloatArray) -> FloatArray:
    bhat = b / np.linalg.norm(b, axis=0)
    g = a.T @ bhat  # (3, N): d|B| / dv
    return np.sqrt(np.sum((g * sigma_v) ** 2, axis=0))


def fit_magnitude(
    model: ModelFn,
    theta0: FloatArray,
    x_scale: FloatArray,
    v: FloatArray,
    f: FloatArray,
    sigma_v: npt.ArrayLike | None,
) -> MagnitudeFit:
    """Minimise sum ((|A(theta) (v - o)| - F) / sigma)^2 over theta (9,) by Levenberg-Marquardt."""
    n = v.shape[1]
    sig_v = None if sigma_v is None else _positive_sigma(sigma_v, n)
    theta = theta0.copy()
    weight = np.ones(n)
    evaluations = 0
    passes = 1 if sig_v is None else 2
    for _ in range(passes):
        if sig_v is not None:
            _, _, b, a = _residuals_and_jacobian(model, theta, v, f)
            weight = 1.0 / _field_sigma(a, b, sig_v)

        def fun(th: FloatArray, w: FloatArray = weight) -> FloatArray:
            return _residuals_and_jacobian(model, th, v, f)[0] * w

        def jac(th: FloatArray, w: FloatArray = weight) -> FloatArray:
            return _residuals_and_jacobian(model, th, v, f)[1] * w[:, None]

        sol = least_squares(
            fun, theta, jac=jac, method="lm", x_scale=x_scale, xtol=1e-14, ftol=1e-14, gtol=1e-14
        )
        theta = sol.x
        evaluations += int(sol.nfev)
    r, j, b, a = _residuals_and_jacobian(model, theta, v, f)
    dof = n - 9
    if sig_v is not None:
        sigma_t = _field_sigma(a, b, sig_v)
        jw = j / sigma_t[:, None]
        chi2 = float(np.sum((r / sigma_t) ** 2) / dof)
        source: NoiseSource = "given"
    else:
        s = float(np.sqrt(np.sum(r**2) / dof))
        sigma_t = np.full(n, s) if s > 0 else None
        jw = j / s if s > 0 else None
        chi2 = None
        source = "residuals" if s > 0 else "none"
    cov = None
    if jw is not None:
        scaled = jw * x_scale[None, :]
        info = scaled.T @ scaled
        cov = np.linalg.pinv(info) * np.outer(x_scale, x_scale)
    return MagnitudeFit(
        theta=theta,
        transfer=a,
        offset_v=theta[6:9].copy(),
        covariance=cov,
        residuals_t=r,
        sigma_t=sigma_t,
        reduced_chi2=chi2,
        noise_source=source,
        dof=dof,
        evaluations=evaluations,
    )


def require_determined(
    fit: MagnitudeFit,
    model: ModelFn,
    x_scale: FloatArray,
    v: FloatArray,
    f: FloatArray,
    names: tuple[str, ...],
    coverage: SphereCoverage,
    max_relative_sigma: float = DEFAULT_MAX_RELATIVE_SIGMA,
) -> None:
    """Raise GeometryError if a parameter combination is worse than ``max_relative_sigma``.

    The test is on the scaled information matrix J^T W J (theta / x_scale): its smallest
    eigenvalue gives the 1-sigma of the worst-determined combination. Without a noise estimate
    (a perfect fit) the noise is taken as 1e-6 of |B| so that an exact degeneracy still shows.
    """
    _, j, _, _ = _residuals_and_jacobian(model, fit.theta, v, f)
    if fit.sigma_t is not None:
        sigma = fit.sigma_t
    else:
        sigma = np.full(v.shape[1], 1e-6 * float(np.mean(f)))
    scaled = j / sigma[:, None] * x_scale[None, :]
    eigval, eigvec = np.linalg.eigh(scaled.T @ scaled)
    worst = 1.0 / np.sqrt(max(float(eigval[0]), 1e-300))
    if worst <= max_relative_sigma:
        return
    vec = eigvec[:, 0]
    top = np.argsort(-np.abs(vec))[:3]
    combo = " ".join(f"{vec[i]:+.2f} {names[i]}" for i in top)
    raise GeometryError(
        f"the field directions do not determine the calibration: the combination {combo} "
        f"(scaled) has 1-sigma {worst:.3g} > {max_relative_sigma:g}. Coverage: "
        f"{coverage.message}. Directions on one or two planes (for example turning about one "
        "axis, even upright and flipped) leave the ellipsoid undetermined: add orientations "
        "about a second axis"
    )


__all__ = [
    "DEFAULT_MAX_GAP_DEG",
    "DEFAULT_MAX_RELATIVE_SIGMA",
    "DEFAULT_MIN_SCATTER_EIGENVALUE",
    "MIN_SAMPLES",
    "MagnitudeFit",
    "SphereCoverage",
    "algebraic_ellipsoid",
    "check_samples",
    "field_magnitudes",
    "fit_magnitude",
    "require_determined",
    "sphere_coverage",
]
