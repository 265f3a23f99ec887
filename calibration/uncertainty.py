"""The uncertainty budget: noise and declared systematics, per reported figure, itemised.

Figures. For a sensitivity matrix ``M`` (and offsets ``o``) the reported figures are the entries of
``A = M^-1`` (T/V), the sensitivities ``S_i``, the direction angles and the inter-axis angles
``theta_ij`` (degrees, ``calibration.geometry``) and the heading. The heading figure is the rms,
over a full turn of a level sensor in the field ``earth_field_t``, of the heading deviation that
an error of the calibration causes once the constant mounting offset is removed (as
``calibration.heading.analyze_azimuth`` removes it); the largest deviation over the turn is at
most twice this rms (the deviation holds only the first two harmonics of the heading).

Propagation. Every term is a perturbation ``d[M | o]`` of the 12 parameters (row-major, as in
``TransferResult``), pushed through the figures' Jacobian (first order):

- ``noise``: the least-squares covariance of ``[M | o]`` (or of ``M`` alone, offsets then exact).
- ``coil_constant`` (``coil_constant_rel``, 1-sigma relative, independent per coil axis): the
  applied field along axis j is ``(1 + e_j)`` times the nominal, so a solver that takes the
  nominal field finds ``M diag(1 + e)``: ``dM = M diag(e)``. With coil separation only the mean
  of the three constants is taken from the certificate, so ``dM = M e_mean`` with
  ``sigma(e_mean) = coil_constant_rel / sqrt(3)``.
- ``coil_axis`` (``coil_axis_deg``, 1-sigma): each coil axis is tilted by an independent small
  angle in each of the two directions perpendicular to it; the applied field is ``(I + D) B``
  with ``D_kj`` the tilt of axis j towards lab k, so ``dM = M D`` (six components). Coil
  separation measures the axes, so this term is then absent (its noise is in ``noise``).
- ``ambient_field`` (``ambient_field_t``, 1-sigma per lab component): a residual field in the
  coil that the offsets absorb (the zero-current reading includes ``M b``): ``do = M b``. It
  moves no angle but shifts the heading. Coil separation fits it, so it is then absent.
- ``ambient_drift`` (``ambient_drift_t_per_s``, 1-sigma per lab component): the field gains
  ``d (t_k - t_mean)`` over the states. A linear fit of ``V = M B + o`` then finds
  ``dM = M d beta^T`` and ``do = M d gamma`` with ``(beta, gamma)`` the regression of the state
  times on ``[B; 1]`` (exact for the paper's method with its zero-field state, the reversal and
  least squares). Without ``fields_t`` and ``times_s`` the states are taken as the method's
  default sequence spread evenly over ``duration_s``: the paper's (0, +x, +y, +z) and the
  reversal's (+x, -x, +y, -y, +z, -z) otherwise, at ``reference_field_t``. Coil separation
  passes its result's ``drift_jacobian`` (zero when it fitted the drift); the scalar and
  ellipsoid methods see only |B|, so for them a drift belongs in ``field_magnitude_rel``.
- ``stage_angle`` (``stage_angle_deg``, 1-sigma per step): the heading verification compares the
  heading with the stage angle, so an angle error adds to the heading deviation directly; with
  coil separation a wrong orientation also moves M (``stage_angle_jacobian`` of the result).
- ``field_magnitude`` (``field_magnitude_rel``): a scale error of the known |B| of the scalar or
  ellipsoid calibration, ``dM = M e``.

The total is the root-sum-square of the terms (independent). Terms a method does not have are
zero, and ``notes`` says why.

The noise limit (issue 6): ``sigma_theta = sqrt(3) e / (B sqrt(T))``. For the reversal (six
states, +/-B on each axis, the total averaging time T shared equally) each state mean has the
field-equivalent noise ``e / sqrt(2 T / 6)`` (a one-sided density e: the mean of a white record
of length tau has variance ``e^2 / (2 tau)``); a column of M is ``(V+ - V-) / (2 B)``, so each
entry of ``M / S`` has 1-sigma ``sqrt(2) e sqrt(3 / T) / (2 B) = e sqrt(3 / 2) / (B sqrt(T))``;
an inter-axis angle moves with the components of two rows perpendicular to each other,
``d theta_ik = -(dn_i . n_k + dn_k . n_i)``, two such terms: ``sqrt(2)`` times that, which is
``sqrt(3) e / (B sqrt(T))``. With different densities on the two axes, e is their rms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from calibration._checks import as_array, require_finite, shape_of
from calibration.errors import CalibrationError, ShapeError
from calibration.geometry import PAIRS, axis_geometry, geometry_jacobian
from calibration.results import FloatArray, JsonResult

BudgetMethod = Literal["paper", "reversal", "lsq", "coil-separation", "scalar", "ellipsoid"]
TERMS = (
    "noise",
    "coil_constant",
    "coil_axis",
    "ambient_field",
    "ambient_drift",
    "stage_angle",
    "field_magnitude",
)
"""The term names: keys of ``UncertaintyBudget.to_dict()`` next to ``value`` and ``total``."""

HEADING_STEPS = 36
"""Headings (every 10 deg) over which the heading figure is averaged."""

_COIL_METHODS = ("paper", "reversal", "lsq")


def noise_limited_angle_sigma_rad(
    e_t_per_rthz: float, field_t: float, total_time_s: float
) -> float:
    """Return sqrt(3) e / (B sqrt(T)), radians: the reversal's inter-axis angle 1-sigma.

    e_t_per_rthz: one-sided noise density (rms of the two axes'), T/sqrt(Hz); field_t: the
    reference field B; total_time_s: the averaging time of all six states together (module
    docstring for the derivation).
    """
    for name, value in (
        ("e_t_per_rthz", e_t_per_rthz),
        ("field_t", field_t),
        ("total_time_s", total_time_s),
    ):
        if not (math.isfinite(value) and value > 0):
            raise CalibrationError(f"{name} = {value} must be a finite number > 0")
    return math.sqrt(3.0) * e_t_per_rthz / (field_t * math.sqrt(total_time_s))


@dataclass(frozen=True, eq=False)
class SystematicSpec(JsonResult):
    """The systematic errors a user declares, each a 1-sigma (module docstring for their model).

    Attributes:
        coil_constant_rel: relative error of each coil constant (the certificate's), e.g. 1e-3.
        coil_axis_deg: tilt of each coil axis in each perpendicular direction, degrees.
        ambient_drift_t_per_s: drift rate of the ambient field per lab component, T/s.
        stage_angle_deg: error of each stage angle (and re-mount about z), degrees.
        ambient_field_t: residual ambient field per lab component left in the offsets, tesla.
        field_magnitude_rel: relative error of the known |B| (scalar, ellipsoid).
    """

    SCHEMA: ClassVar[str] = "fluxcal.systematics/1"

    coil_constant_rel: float = 0.0
    coil_axis_deg: float = 0.0
    ambient_drift_t_per_s: float = 0.0
    stage_angle_deg: float = 0.0
    ambient_field_t: float = 0.0
    field_magnitude_rel: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise CalibrationError(f"systematic {f.name} = {value!r} must be a number")
            if not (math.isfinite(value) and value >= 0):
                raise CalibrationError(
                    f"systematic {f.name} = {value} must be a finite 1-sigma >= 0; give the "
                    "certificate's or the estimated uncertainty (0 to leave the term out)"
                )


@dataclass(frozen=True, eq=False)
class Figures(JsonResult):
    """One value, or one 1-sigma, for every reported figure.

    Attributes:
        transfer_matrix_t_per_v: (3, 3) the entries of A.
        sensitivity_v_per_t: (3,) S_i (in the unit of the M given).
        direction_angles_deg: (3, 3) row i = (alpha_i, beta_i, gamma_i).
        inter_axis_angles_deg: (3,) (theta_12, theta_23, theta_31).
        heading_deg: rms heading deviation over a full turn (module docstring), or None (no
            field given, and for the values, which have no heading).
    """

    SCHEMA: ClassVar[str] = "fluxcal.figures/1"

    transfer_matrix_t_per_v: FloatArray
    sensitivity_v_per_t: FloatArray
    direction_angles_deg: FloatArray
    inter_axis_angles_deg: FloatArray
    heading_deg: float | None


@dataclass(frozen=True, eq=False)
class UncertaintyBudget(JsonResult):
    """Every figure's value, its 1-sigma per term, and their root-sum-square ``total``.

    ``to_dict()`` is calibration.json's ``uncertainty`` section: the keys ``value``, the term
    names of ``TERMS``, ``total``, and what they were computed from.
    """

    SCHEMA: ClassVar[str] = "fluxcal.uncertainty/1"

    method: BudgetMethod
    value: Figures
    noise: Figures
    coil_constant: Figures
    coil_axis: Figures
    ambient_field: Figures
    ambient_drift: Figures
    stage_angle: Figures
    field_magnitude: Figures
    total: Figures
    systematics: SystematicSpec
    reference_field_t: float
    duration_s: float
    noise_limit_angle_deg: FloatArray | None
    notes: tuple[str, ...]

    @property
    def terms(self) -> tuple[str, ...]:
        """Return the names of the terms, in order."""
        return TERMS

    def itemised(self, figure: str) -> dict[str, FloatArray | float | None]:
        """Return {term: 1-sigma, ..., "total": ...} for one figure (a ``Figures`` field name)."""
        names = [f.name for f in fields(Figures)]
        if figure not in names:
            raise CalibrationError(f"figure {figure!r} is not one of {', '.join(names)}")
        return {t: getattr(getattr(self, t), figure) for t in (*TERMS, "total")}


def _figure_jacobian(m: FloatArray) -> FloatArray:
    """Return d(A 9, S 3, direction angles 9 (rad), thetas 3 (rad)) / d[M | o] (12): (24, 12)."""
    a = np.linalg.inv(m)
    jac = np.zeros((24, 12))
    m_cols = [4 * i + j for i in range(3) for j in range(3)]
    # dA = -A dM A: dA_ab / dM_ij = -A_ai A_jb.
    jac[:9, m_cols] = -np.einsum("ai,jb->abij", a, a).reshape(9, 9)
    jac[9:, m_cols] = geometry_jacobian(m)
    return jac


def _heading_jacobian(m: FloatArray, earth_field_t: FloatArray) -> FloatArray:
    """Return (HEADING_STEPS, 12) d(heading deviation, rad) / d[M | o], mean over the turn removed.

    At heading psi a level sensor sees b = (B_h cos psi, B_h sin psi, B_z); the calibrated field
    moves by db = -A (dM b + do) and the heading by (cos psi db_y - sin psi db_x) / B_h.
    """
    a = np.linalg.inv(m)
    bh = float(np.hypot(earth_field_t[0], earth_field_t[1]))
    psi = np.radians(np.arange(HEADING_STEPS) * 360.0 / HEADING_STEPS)
    g = np.zeros((HEADING_STEPS, 12))
    for n, p in enumerate(psi):
        b = np.array([bh * np.cos(p), bh * np.sin(p), earth_field_t[2]])
        w = -(np.cos(p) * a[1] - np.sin(p) * a[0]) / bh  # d heading / d(A^-1-side field), (3,)
        for i in range(3):
            g[n, 4 * i : 4 * i + 3] = w[i] * b
            g[n, 4 * i + 3] = w[i]
    return g - g.mean(axis=0, keepdims=True)


def _figures(
    jac: FloatArray,
    heading_jac: FloatArray | None,
    *,
    covariance: FloatArray | None = None,
    columns: FloatArray | None = None,
    heading_extra_rad: float = 0.0,
) -> Figures:
    """Return the 1-sigma figures for a covariance (12, 12) or perturbation columns (12, n)."""
    if covariance is not None:
        var = np.clip(np.einsum("fp,pq,fq->f", jac, covariance, jac), 0.0, None)
        h_var = (
            None
            if heading_jac is None
            else float(np.trace(heading_jac @ covariance @ heading_jac.T)) / HEADING_STEPS
        )
    else:
        cols = np.zeros((12, 0)) if columns is None else columns
        var = np.sum((jac @ cols) ** 2, axis=1)
        h_var = (
            None
            if heading_jac is None
            else float(np.sum((heading_jac @ cols) ** 2)) / (HEADING_STEPS)
        )
    if h_var is not None:
        h_var = max(h_var, 0.0) + heading_extra_rad**2
    sig = np.sqrt(var)
    return Figures(
        transfer_matrix_t_per_v=sig[:9].reshape(3, 3),
        sensitivity_v_per_t=sig[9:12],
        direction_angles_deg=np.degrees(sig[12:21]).reshape(3, 3),
        inter_axis_angles_deg=np.degrees(sig[21:24]),
        heading_deg=None if h_var is None else math.degrees(math.sqrt(h_var)),
    )


def _rss(parts: list[Figures]) -> Figures:
    def combine(name: str) -> FloatArray:
        return np.sqrt(sum(np.asarray(getattr(p, name)) ** 2 for p in parts))

    headings = [p.heading_deg for p in parts]
    heading = None if headings[0] is None else math.sqrt(sum(h**2 for h in headings if h))
    return Figures(
        transfer_matrix_t_per_v=combine("transfer_matrix_t_per_v"),
        sensitivity_v_per_t=combine("sensitivity_v_per_t"),
        direction_angles_deg=combine("direction_angles_deg"),
        inter_axis_angles_deg=combine("inter_axis_angles_deg"),
        heading_deg=heading,
    )


def _vec_columns(deltas: list[tuple[FloatArray, FloatArray]]) -> FloatArray:
    """Return (12, n) columns from (dM (3, 3), do (3,)) pairs."""
    cols = [np.column_stack([dm, do]).ravel() for dm, do in deltas]
    return np.column_stack(cols) if cols else np.zeros((12, 0))


def _default_schedule(
    method: BudgetMethod, field_t: float, duration_s: float
) -> tuple[FloatArray, FloatArray]:
    if method == "paper":
        fields_t = np.column_stack([np.zeros(3), field_t * np.eye(3)])
    else:
        fields_t = np.column_stack(
            [s * field_t * np.eye(3)[:, j] for j in range(3) for s in (1, -1)]
        )
    n = fields_t.shape[1]
    return fields_t, (np.arange(n) + 0.5) * duration_s / n


def _drift_columns(
    m: FloatArray, fields_t: FloatArray, times_s: FloatArray, sigma: float
) -> FloatArray:
    """Return (12, 3): d[M | o] for a drift of sigma T/s along each lab axis (linear fit)."""
    tau = times_s - times_s.mean()
    design = np.column_stack([fields_t.T, np.ones(fields_t.shape[1])])
    coef = np.linalg.lstsq(design, tau, rcond=None)[0]
    beta, gamma = coef[:3], coef[3]
    return _vec_columns(
        [(sigma * np.outer(m[:, c], beta), sigma * m[:, c] * gamma) for c in range(3)]
    )


def _m_o_covariance(cov: npt.ArrayLike | None) -> FloatArray | None:
    if cov is None:
        return None
    arr = np.asarray(cov, dtype=np.float64)
    if arr.shape == (9, 9):
        full = np.zeros((12, 12))
        keep = [4 * i + j for i in range(3) for j in range(3)]
        full[np.ix_(keep, keep)] = arr
        arr = full
    elif arr.shape != (12, 12):
        raise ShapeError(
            f"parameter_covariance must be (12, 12) for [M | o] row-major or (9, 9) for M, got "
            f"{arr.shape}"
        )
    require_finite(arr, "parameter_covariance", [f"parameter {k + 1}" for k in range(12)])
    return arr


def uncertainty_budget(
    m_v_per_t: npt.ArrayLike,
    parameter_covariance: npt.ArrayLike | None,
    systematics: SystematicSpec,
    *,
    reference_field_t: float,
    duration_s: float,
    method: BudgetMethod = "lsq",
    fields_t: npt.ArrayLike | None = None,
    times_s: npt.ArrayLike | None = None,
    earth_field_t: npt.ArrayLike | None = None,
    noise_density_t_per_rthz: npt.ArrayLike | None = None,
    stage_angle_jacobian: npt.ArrayLike | None = None,
    drift_jacobian: npt.ArrayLike | None = None,
) -> UncertaintyBudget:
    """Return the itemised 1-sigma of every figure of M (module docstring for each term).

    Args:
        m_v_per_t: (3, 3) the fitted M (rows S_i n_i).
        parameter_covariance: (12, 12) of [M | o] row-major, (9, 9) of M, or None (no noise
            term).
        systematics: the declared systematic 1-sigmas.
        reference_field_t: the reference field amplitude B, tesla (default states, noise limit).
        duration_s: the total averaging time of the calibration states, seconds.
        method: which solver produced M; decides which systematic terms exist.
        fields_t, times_s: (3, K) applied fields and (K,) times of the states, for the drift term
            (else the method's default sequence).
        earth_field_t: (3,) the field of the heading check in the lab frame at stage 0 (its
            horizontal magnitude and vertical component matter), in the field unit of M (for
            a normalised ellipsoid calibration, |B| = 1); None: no heading figure.
        noise_density_t_per_rthz: (3,) or one number, for ``noise_limit_angle_deg``.
        stage_angle_jacobian: (12, G) d[M | o] per radian of each orientation's angle error
            (``CoilSeparationResult.stage_angle_jacobian``).
        drift_jacobian: (12, 3) d[M | o] per T/s of drift along each lab axis (overrides the
            linear-fit formula; ``CoilSeparationResult.drift_jacobian``).

    Raises:
        ShapeError, NonFiniteError: bad arrays. CalibrationError: a non-positive field or
            duration, or a declared stage angle or drift error with method "coil-separation"
            and no ``stage_angle_jacobian`` / ``drift_jacobian`` (pass the result's).
    """
    m = as_array(m_v_per_t, "m_v_per_t", (3, 3))
    require_finite(m, "m_v_per_t")
    if not isinstance(systematics, SystematicSpec):
        raise CalibrationError(
            f"systematics must be a SystematicSpec, got {type(systematics).__name__}"
        )
    for name, value in (("reference_field_t", reference_field_t), ("duration_s", duration_s)):
        if not (math.isfinite(value) and value > 0):
            raise CalibrationError(f"{name} = {value} must be a finite number > 0")
    if method not in BudgetMethod.__args__:  # type: ignore[attr-defined]
        raise CalibrationError(
            f"method = {method!r} is not one of {', '.join(BudgetMethod.__args__)}"  # type: ignore[attr-defined]
        )
    cov = _m_o_covariance(parameter_covariance)
    sys_ = systematics
    jac = _figure_jacobian(m)
    heading_jac = None
    if earth_field_t is not None:
        earth = as_array(earth_field_t, "earth_field_t", (3,))
        require_finite(earth, "earth_field_t", ("x", "y", "z"))
        if np.hypot(earth[0], earth[1]) <= 1e-6 * np.linalg.norm(earth):
            raise CalibrationError(
                f"earth_field_t = {earth.tolist()} T has no horizontal part, so it defines no "
                "heading; give the field of the heading check"
            )
        heading_jac = _heading_jacobian(m, earth)
    notes: list[str] = []

    def terms_of(columns: FloatArray, extra_rad: float = 0.0) -> Figures:
        return _figures(jac, heading_jac, columns=columns, heading_extra_rad=extra_rad)

    noise = (
        _figures(jac, heading_jac, covariance=cov)
        if cov is not None
        else terms_of(np.zeros((12, 0)))
    )
    if cov is None:
        notes.append("noise: no covariance was given, so the noise term is zero")
    zero = np.zeros(3)

    # coil constant
    cc = sys_.coil_constant_rel
    if method in _COIL_METHODS:
        coil_constant = terms_of(
            _vec_columns([(cc * np.outer(m[:, j], np.eye(3)[j]), zero) for j in range(3)])
        )
    elif method == "coil-separation":
        coil_constant = terms_of(_vec_columns([(cc / math.sqrt(3.0) * m, zero)]))
        notes.append(
            "coil_constant: coil separation measures the constants' ratios; only their mean, "
            "taken from the certificate, scales M"
        )
    else:
        coil_constant = terms_of(np.zeros((12, 0)))
        if cc > 0:
            notes.append(
                f"coil_constant: not used by the {method} method (its scale is the known |B|: "
                "declare that error as field_magnitude_rel)"
            )

    # coil axes
    ca = math.radians(sys_.coil_axis_deg)
    if method in _COIL_METHODS:
        deltas = []
        for j in range(3):
            for k in range(3):
                if k != j:
                    d = np.zeros((3, 3))
                    d[k, j] = ca
                    deltas.append((m @ d, zero))
        coil_axis = terms_of(_vec_columns(deltas))
    else:
        coil_axis = terms_of(np.zeros((12, 0)))
        if sys_.coil_axis_deg > 0:
            notes.append(
                f"coil_axis: the {method} method does not assume the coil's axes "
                + ("(it measures them)" if method == "coil-separation" else "(magnitudes only)")
            )

    # ambient field left in the offsets
    af = sys_.ambient_field_t
    if method in _COIL_METHODS:
        ambient_field = terms_of(_vec_columns([(np.zeros((3, 3)), af * m[:, c]) for c in range(3)]))
    else:
        ambient_field = terms_of(np.zeros((12, 0)))
        if af > 0:
            notes.append(
                f"ambient_field: the {method} method "
                + (
                    "fits the ambient field"
                    if method == "coil-separation"
                    else "works in the field it measures"
                )
            )

    # ambient drift
    dr = sys_.ambient_drift_t_per_s
    if drift_jacobian is not None:
        dj = as_array(drift_jacobian, "drift_jacobian", (12, 3))
        require_finite(dj, "drift_jacobian", [f"parameter {k + 1}" for k in range(12)])
        ambient_drift = terms_of(dj * dr)
    elif dr == 0:
        ambient_drift = terms_of(np.zeros((12, 0)))
    elif method in _COIL_METHODS:
        if fields_t is None and times_s is None:
            f_t, t_s = _default_schedule(method, reference_field_t, duration_s)
            notes.append(
                f"ambient_drift: the states are taken as the {method} method's default sequence "
                f"spread evenly over {duration_s:g} s"
            )
        elif fields_t is None or times_s is None:
            raise CalibrationError(
                "give both fields_t (3, K) and times_s (K,) for the drift term, or neither "
                "(then the method's default sequence is used)"
            )
        else:
            f_t = as_array(fields_t, "fields_t", (3, None))
            t_s = as_array(times_s, "times_s", (f_t.shape[1],))
            require_finite(f_t, "fields_t", ("lab x", "lab y", "lab z"))
            require_finite(t_s, "times_s")
        ambient_drift = terms_of(_drift_columns(m, f_t, t_s, dr))
    elif method == "coil-separation":
        raise CalibrationError(
            f"ambient_drift_t_per_s = {dr:g} T/s is declared but coil separation needs the "
            "drift_jacobian of its result (CoilSeparationResult.drift_jacobian; give the state "
            "times to separate_coil_errors, which then fits the drift)"
        )
    else:
        ambient_drift = terms_of(np.zeros((12, 0)))
        notes.append(
            f"ambient_drift: not propagated by the {method} method, which sees only |B|: fold "
            "the drift of |B| over the rotations into field_magnitude_rel"
        )

    # stage angle
    sa = math.radians(sys_.stage_angle_deg)
    if stage_angle_jacobian is not None:
        sj = np.asarray(stage_angle_jacobian, dtype=np.float64)
        if sj.ndim != 2 or sj.shape[0] != 12:
            raise ShapeError(f"stage_angle_jacobian must have shape (12, G), got {sj.shape}")
        require_finite(sj, "stage_angle_jacobian", [f"parameter {k + 1}" for k in range(12)])
        stage_cols = sj * sa
    elif method == "coil-separation" and sa > 0:
        raise CalibrationError(
            f"stage_angle_deg = {sys_.stage_angle_deg:g} deg is declared but coil separation "
            "needs the stage_angle_jacobian of its result (CoilSeparationResult)"
        )
    else:
        stage_cols = np.zeros((12, 0))
    stage_angle = terms_of(stage_cols, extra_rad=sa)

    # field magnitude
    fm = sys_.field_magnitude_rel
    if method in ("scalar", "ellipsoid"):
        field_magnitude = terms_of(_vec_columns([(fm * m, zero)]))
    else:
        field_magnitude = terms_of(np.zeros((12, 0)))

    parts = [noise, coil_constant, coil_axis, ambient_field, ambient_drift, stage_angle]
    parts.append(field_magnitude)
    geo = axis_geometry(m)
    value = Figures(
        transfer_matrix_t_per_v=np.linalg.inv(m),
        sensitivity_v_per_t=geo.sensitivity,
        direction_angles_deg=geo.direction_angles_deg,
        inter_axis_angles_deg=geo.inter_axis_angles_deg,
        heading_deg=None,
    )
    limit = None
    if noise_density_t_per_rthz is not None:
        e = np.asarray(noise_density_t_per_rthz, dtype=np.float64)
        e = np.full(3, float(e)) if shape_of(noise_density_t_per_rthz) == () else e
        e = as_array(e, "noise_density_t_per_rthz", (3,))
        require_finite(e, "noise_density_t_per_rthz")
        if np.any(e <= 0):
            raise CalibrationError(
                f"noise_density_t_per_rthz = {e.tolist()} must be > 0 on every axis"
            )
        limit = np.array(
            [
                math.degrees(
                    noise_limited_angle_sigma_rad(
                        math.sqrt((e[i] ** 2 + e[k] ** 2) / 2.0), reference_field_t, duration_s
                    )
                )
                for i, k in PAIRS
            ]
        )
    return UncertaintyBudget(
        method=method,
        value=value,
        noise=noise,
        coil_constant=coil_constant,
        coil_axis=coil_axis,
        ambient_field=ambient_field,
        ambient_drift=ambient_drift,
        stage_angle=stage_angle,
        field_magnitude=field_magnitude,
        total=_rss(parts),
        systematics=sys_,
        reference_field_t=float(reference_field_t),
        duration_s=float(duration_s),
        noise_limit_angle_deg=limit,
        notes=tuple(notes),
    )


__all__ = [
    "TERMS",
    "BudgetMethod",
    "Figures",
    "SystematicSpec",
    "UncertaintyBudget",
    "noise_limited_angle_sigma_rad",
    "uncertainty_budget",
]
