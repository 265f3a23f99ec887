"""Solve for the transfer matrix: the paper's three-field method, reversal, and least squares.

Model (see the package docstring): ``V = M B + o + n``, ``B = A (V - o)``, ``A = M^-1``. Rows of
``M`` (V/T) are outputs 1, 2, 3; columns are lab axes x, y, z. Fields ``B`` are the fields at the
sensor in the lab frame, in tesla, one column per state or sample: (3, N).

Uncertainty convention. The 12 parameters are ``P = [M | o]`` (3, 4), flattened row-major:
``p = (M11, M12, M13, o1, M21, M22, M23, o2, M31, M32, M33, o3)``; ``parameter_covariance`` is
their (12, 12) covariance. ``transfer_covariance`` is the same for ``[A | o]``, propagated to first
order (``dA = -A dM A``). The noise is taken white and independent between states; between the
three outputs it may be correlated when it is estimated from the residuals (the full 3 x 3
residual covariance is used), and is taken independent when ``sigma_v`` is given.

Applied fields are taken as exact: their errors (coil constant, alignment of the coil axes) are
systematic and do not appear in these covariances.

Checks, in this order, each a ``CalibrationError`` subclass naming the axis and the threshold:
shapes (``ShapeError``), NaN/inf (``NonFiniteError``), too few or coplanar fields
(``GeometryError``, with the smallest singular value of the normalised field set), a singular or
ill-conditioned M (``IllConditionedError``: cond(M) against ``max_condition``, and which output
looks dead, shorted or saturated), and, when a noise estimate exists, a sensitivity known to
worse than 1 / ``min_snr`` (``SignalTooSmallError``; the SNR is S_i / sigma(S_i)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from calibration._checks import (
    DEFAULT_MAX_CONDITION,
    DEFAULT_MIN_SNR,
    DEFAULT_MIN_SPREAD,
    LAB_LABELS,
    OUTPUT_LABELS,
    as_array,
    require_finite,
    require_same_columns,
    require_snr,
    require_spanning,
    require_well_conditioned,
    shape_of,
)
from calibration.errors import CalibrationError, GeometryError, IllConditionedError
from calibration.results import FloatArray, JsonResult

Method = Literal["paper", "reversal", "lsq"]
NoiseSource = Literal["given", "residuals", "none"]


@dataclass(frozen=True, eq=False)
class TransferResult(JsonResult):
    """A solved calibration: ``B = A (V - o)``, ``A = M^-1``, with its uncertainty.

    Attributes:
        method: "paper" (eq. 2-4), "reversal" or "lsq".
        transfer_matrix_t_per_v: A, (3, 3) T/V.
        offset_v: o, (3,) V. For reversal without ``ambient_t`` it includes ``M b_ambient``.
        sensitivity_matrix_v_per_t: M = A^-1, (3, 3) V/T; row i is S_i n_i.
        parameter_covariance: (12, 12) covariance of [M | o] row-major (V/T and V), or None when
            no noise estimate exists (paper without ``sigma_v``, least squares with no spare dof).
        transfer_covariance: (12, 12) covariance of [A | o] row-major (T/V and V), or None.
        residual_rms_v: (3,) rms residual per output over the states, or None with no spare dof.
        n_states: number of fields (states or samples) used.
        dof: spare degrees of freedom per output (states minus 4, or 0 for the paper's method).
        condition_number: cond(M), 2-norm (1 for equal, orthogonal axes).
        reduced_chi2: (3,) chi-square per dof per output when ``sigma_v`` was given, else None;
            near 1 when the stated noise explains the residuals.
        noise_source: where the covariance comes from: "given" sigma_v, "residuals", or "none".
    """

    SCHEMA: ClassVar[str] = "fluxcal.transfer/1"

    method: Method
    transfer_matrix_t_per_v: FloatArray
    offset_v: FloatArray
    sensitivity_matrix_v_per_t: FloatArray
    parameter_covariance: FloatArray | None
    transfer_covariance: FloatArray | None
    residual_rms_v: FloatArray | None
    n_states: int
    dof: int
    condition_number: float
    reduced_chi2: FloatArray | None
    noise_source: NoiseSource

    def calibrate(self, v_v: npt.ArrayLike) -> FloatArray:
        """Return the calibrated field B = A (V - o), (3, N) tesla, from (3, N) volts."""
        v = as_array(v_v, "v_v", (3, None))
        return self.transfer_matrix_t_per_v @ (v - self.offset_v[:, None])

    @property
    def sensitivity_sigma_v_per_t(self) -> FloatArray | None:
        """The (3, 3) 1-sigma of M, V/T, or None."""
        return _sigma_block(self.parameter_covariance, 3)

    @property
    def transfer_sigma_t_per_v(self) -> FloatArray | None:
        """The (3, 3) 1-sigma of A, T/V, or None."""
        return _sigma_block(self.transfer_covariance, 3)

    @property
    def offset_sigma_v(self) -> FloatArray | None:
        """The (3,) 1-sigma of o, V, or None."""
        if self.parameter_covariance is None:
            return None
        return np.sqrt(np.diag(self.parameter_covariance)[3::4])


def _sigma_block(cov: FloatArray | None, ncols: int) -> FloatArray | None:
    if cov is None:
        return None
    return np.sqrt(np.diag(cov)).reshape(3, 4)[:, :ncols]


@dataclass(frozen=True)
class AffineFit:
    """Row-by-row fit of ``Y = K X + c``; the engine of ``least_squares`` and ``virtual_axes``.

    Attributes:
        gain: K, (3, 3) in units of Y per unit of X.
        intercept: c, (3,).
        covariance: (12, 12) of [K | c] row-major, or None without a noise estimate.
        residuals: (3, N) Y - (K X + c).
        dof: N - 4.
        reduced_chi2: (3,) when ``sigma`` was given, else None.
        noise_per_state: (3,) 1-sigma of one state of Y (given, or from the residuals), or None.
        noise_source: "given", "residuals" or "none".
    """

    gain: FloatArray
    intercept: FloatArray
    covariance: FloatArray | None
    residuals: FloatArray
    dof: int
    reduced_chi2: FloatArray | None
    noise_per_state: FloatArray | None
    noise_source: NoiseSource


def fit_affine(
    x: FloatArray,
    y: FloatArray,
    sigma: FloatArray | None = None,
    weights: FloatArray | None = None,
) -> AffineFit:
    """Fit (3, N) ``y`` = K (3, N) ``x`` + c by (weighted) least squares, one row of y at a time.

    ``sigma`` (3, N) is the absolute 1-sigma of each entry of ``y`` (rows independent);
    ``weights`` (N,) are relative weights (1 / variance up to a common factor), with the noise
    scale then taken from the residuals. Inputs must already be checked; x must span 3-D.
    """
    n = x.shape[1]
    # Centre and scale x so the normal equations are well conditioned whatever the units.
    centre = x.mean(axis=1)
    scale = float(np.sqrt(np.mean(np.sum((x - centre[:, None]) ** 2, axis=0))))
    design = np.column_stack([((x - centre[:, None]) / scale).T, np.ones(n)])  # (N, 4)
    # Back to unscaled parameters: p = T q, with [K | c] = [q[:3] / scale | q3 - K centre].
    back = np.zeros((4, 4))
    back[:3, :3] = np.eye(3) / scale
    back[3, :3] = -centre / scale
    back[3, 3] = 1.0

    def estimator(w: FloatArray) -> FloatArray:
        """Return E (N, 4) with p = E^T y_row for weights w (N,)."""
        gram = design.T @ (w[:, None] * design)
        return (w[:, None] * design) @ np.linalg.inv(gram) @ back.T

    if sigma is not None:
        est = np.stack([estimator(1.0 / sigma[i] ** 2) for i in range(3)])
        rel_var = sigma**2
    else:
        w = np.ones(n) if weights is None else weights
        est = np.broadcast_to(estimator(w), (3, n, 4))
        rel_var = np.broadcast_to(1.0 / w, (3, n))
    params = np.einsum("inp,in->ip", est, y)  # (3, 4)
    gain, intercept = params[:, :3], params[:, 3]
    fitted = gain @ x + intercept[:, None]
    residuals = y - fitted
    # For (weighted) least squares E[sum w r^2] = (N - 4) sigma^2 exactly.
    cov, chi2, noise, source = _noise_covariance(
        est, residuals, sigma, None if sigma is not None else rel_var[0], np.full(3, n - 4.0)
    )
    return AffineFit(gain, intercept, cov, residuals, n - 4, chi2, noise, source)


def _noise_covariance(
    est: FloatArray,
    residuals: FloatArray,
    sigma: FloatArray | None,
    rel_var: FloatArray | None,
    expected: FloatArray,
) -> tuple[FloatArray | None, FloatArray | None, FloatArray | None, NoiseSource]:
    """Covariance of a linear estimator p_i = est_i^T y_i, from given sigma or the residuals.

    est: (3, N, 4); residuals: (3, N); expected: (3,) the factor E[sum r^2 / var] / sigma^2 per
    row (N - 4 for least squares; see ``_expected_chi2`` otherwise).
    With ``sigma`` (3, N): rows independent, Cov(p_i) = est_i^T diag(sigma_i^2) est_i.
    Without: Cov(y_i, y_k) = Sigma_ik diag(rel_var), the 3 x 3 Sigma from the residuals.
    """
    if sigma is not None:
        cov = np.zeros((12, 12))
        chi2 = np.full(3, np.nan)
        for i in range(3):
            d = sigma[i] ** 2
            cov[4 * i : 4 * i + 4, 4 * i : 4 * i + 4] = est[i].T @ (d[:, None] * est[i])
            if expected[i] > 1e-9:
                chi2[i] = float(np.sum(residuals[i] ** 2 / d)) / expected[i]
        noise = np.sqrt(np.mean(sigma**2, axis=1))
        return cov, (None if np.all(np.isnan(chi2)) else chi2), noise, "given"
    assert rel_var is not None
    if expected[0] <= 1e-9:
        return None, None, None, "none"
    sigma_hat = (residuals / rel_var) @ residuals.T / expected[0]  # (3, 3) per unit rel_var
    cov = np.kron(sigma_hat, est[0].T @ (rel_var[:, None] * est[0]))
    noise = np.sqrt(np.diag(sigma_hat) * np.mean(rel_var))
    return cov, None, noise, "residuals"


def _expected_chi2(hat: FloatArray, var: FloatArray) -> float:
    """Return E[sum_k r_k^2 / var_k] for residuals r = (I - H) y, Cov(y) = diag(var).

    Equals N - 4 for least squares; the reversal estimator is not a projection when the fields
    are not symmetric, so it needs this exact trace, tr(D^-1 (I - H) D (I - H)^T).
    """
    resid_op = np.eye(hat.shape[0]) - hat
    return float(np.sum(resid_op**2 * var[None, :] / var[:, None]))


def _transfer_covariance(a: FloatArray, cov: FloatArray | None) -> FloatArray | None:
    """Propagate Cov([M | o]) to Cov([A | o]) with dA = -A dM A (first order)."""
    if cov is None:
        return None
    jac = np.zeros((12, 12))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                for m in range(3):
                    jac[4 * i + j, 4 * k + m] = -a[i, k] * a[m, j]
        jac[4 * i + 3, 4 * i + 3] = 1.0
    return jac @ cov @ jac.T


def _sensitivity_snr(m: FloatArray, cov: FloatArray | None) -> FloatArray:
    """Return S_i / sigma(S_i) per output (inf where sigma is 0, NaN without a covariance)."""
    if cov is None:
        return np.full(3, np.nan)
    snr = np.empty(3)
    for i in range(3):
        s = float(np.linalg.norm(m[i]))
        n = m[i] / s if s > 0 else np.zeros(3)
        block = cov[4 * i : 4 * i + 3, 4 * i : 4 * i + 3]
        var = float(n @ block @ n)
        snr[i] = s / np.sqrt(var) if var > 0 else np.inf
    return snr


def _check_signal(
    m: FloatArray,
    cov: FloatArray | None,
    fields_t: FloatArray,
    noise_per_state: FloatArray | None,
    noise_source: NoiseSource,
    min_snr: float,
    centre: bool,
) -> None:
    """Raise SignalTooSmallError when a fitted sensitivity is not known to 1 / min_snr."""
    if cov is None or noise_per_state is None:
        return
    f = fields_t - fields_t.mean(axis=1, keepdims=True) if centre else fields_t
    signal = np.sqrt(np.mean((m @ f) ** 2, axis=1))
    source = "stated" if noise_source == "given" else "from the residuals"
    details = [
        f"S = {np.linalg.norm(m[i]):.4g} V/T, signal {signal[i]:.3g} V rms per state, "
        f"noise {noise_per_state[i]:.3g} V per state ({source})"
        for i in range(3)
    ]
    require_snr(_sensitivity_snr(m, cov), min_snr, details)


def _positive_sigma(sigma_v: npt.ArrayLike, n: int, name: str = "sigma_v") -> FloatArray:
    """Return sigma as (3, n), from (3,) (the same for every state) or (3, n)."""
    arr = (
        as_array(sigma_v, name, (3, n))
        if len(shape_of(sigma_v) or ()) == 2
        else as_array(sigma_v, name, (3,))
    )
    require_finite(arr, name)
    if np.any(arr <= 0):
        bad = sorted({OUTPUT_LABELS[i] for i in np.argwhere(arr <= 0)[:, 0]})
        raise CalibrationError(
            f"{name} must be > 0 V (a 1-sigma noise per state); it is <= 0 on {', '.join(bad)}; "
            "give the measured noise of the state means, or leave it out to use the residuals"
        )
    return np.broadcast_to(arr[:, None], (3, n)).copy() if arr.ndim == 1 else arr


def _inverse(m: FloatArray, name: str) -> FloatArray:
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError:
        raise IllConditionedError(f"{name} is singular; it cannot be inverted") from None


def paper_three_field(
    b_ref_t: npt.ArrayLike,
    v_cal_v: npt.ArrayLike,
    offset_v: npt.ArrayLike | None = None,
    *,
    sigma_v: npt.ArrayLike | None = None,
    max_condition: float = DEFAULT_MAX_CONDITION,
    min_snr: float = DEFAULT_MIN_SNR,
) -> TransferResult:
    """Return A = B_ref V_cal^-1 (paper eq. 2-4) from three reference fields along x, y, z.

    b_ref_t: (3,) the reference fields B_ref-x, B_ref-y, B_ref-z in tesla, or the (3, 3) diagonal
    matrix B_ref. v_cal_v: (3, 3) volts, column j = the outputs under the field along lab axis j.
    offset_v: (3,) volts subtracted from every column first (zero if not given; the offsets are
    then part of V_cal, as in the paper). sigma_v: (3,) or (3, 3) 1-sigma of the entries of V_cal,
    volts, to get a covariance (the offsets are taken as exact) and the signal-to-noise check.
    """
    b_ref = _reference_diagonal(b_ref_t)
    v_cal = as_array(v_cal_v, "v_cal_v", (3, 3))
    require_finite(v_cal, "v_cal_v")
    offset = np.zeros(3) if offset_v is None else as_array(offset_v, "offset_v", (3,))
    require_finite(offset, "offset_v")
    v = v_cal - offset[:, None]
    _require_not_stuck(v, v_cal)
    m = v / b_ref[None, :]  # M = A^-1 = V_cal B_ref^-1 (eq. 4, 6)
    cond = require_well_conditioned(
        m,
        "M = (V_cal - o) B_ref^-1",
        max_condition,
        column_labels=tuple(f"the reference field along {lab}" for lab in LAB_LABELS),
    )
    a = b_ref[:, None] * _inverse(v, "V_cal")  # A = B_ref V_cal^-1 (eq. 4)
    cov = None
    noise = None
    if sigma_v is not None:
        sigma = _positive_sigma(sigma_v, 3)
        # M_ij = (V_ij - o_i) / B_j is linear in V_cal: var(M_ij) = sigma_ij^2 / B_j^2.
        var = np.zeros((3, 4))
        var[:, :3] = sigma**2 / b_ref[None, :] ** 2
        cov = np.diag(var.ravel())
        noise = np.sqrt(np.mean(sigma**2, axis=1))
        _check_signal(m, cov, np.diag(b_ref), noise, "given", min_snr, centre=False)
    return TransferResult(
        method="paper",
        transfer_matrix_t_per_v=a,
        offset_v=offset,
        sensitivity_matrix_v_per_t=m,
        parameter_covariance=cov,
        transfer_covariance=_transfer_covariance(a, cov),
        residual_rms_v=None,
        n_states=3,
        dof=0,
        condition_number=cond,
        reduced_chi2=None,
        noise_source="given" if cov is not None else "none",
    )


def _reference_diagonal(b_ref_t: npt.ArrayLike) -> FloatArray:
    if shape_of(b_ref_t) == (3, 3):
        arr = as_array(b_ref_t, "b_ref_t", (3, 3))
        require_finite(arr, "b_ref_t", LAB_LABELS)
        diag = np.diag(arr).copy()
        off = arr - np.diag(diag)
        if np.any(np.abs(off) > 1e-9 * np.max(np.abs(diag), initial=0.0)):
            i, j = np.unravel_index(int(np.argmax(np.abs(off))), off.shape)
            raise GeometryError(
                f"b_ref_t must be diagonal (paper eq. 2) but entry ({i + 1}, {j + 1}) is "
                f"{off[i, j]:.3g} T: the paper's method needs each reference field along one lab "
                "axis; for fields in other directions use least_squares"
            )
    else:
        diag = as_array(b_ref_t, "b_ref_t", (3,))
        require_finite(diag, "b_ref_t", LAB_LABELS)
    zero = np.flatnonzero(diag == 0.0)
    if zero.size:
        raise GeometryError(
            f"the reference field along {', '.join(LAB_LABELS[j] for j in zero)} is 0 T: "
            "the paper's method needs a nonzero field along each of x, y and z"
        )
    return diag


def _require_not_stuck(v: FloatArray, v_raw: FloatArray, rel: float = 1e-3) -> None:
    """Raise IllConditionedError if an output reads the same under all three reference fields."""
    for i in range(3):
        level = float(np.max(np.abs(v[i])))
        spread = float(np.ptp(v[i]))
        if level > 0 and spread <= rel * level:
            raise IllConditionedError(
                f"{OUTPUT_LABELS[i]} reads the same under all three reference fields "
                f"({v_raw[i, 0]:+.6g} V, spread {spread:.3g} V <= {rel:g} of its level): it looks "
                "saturated or stuck at a rail; lower the reference field or raise the input range"
            )


def reversal(
    b_plus_t: npt.ArrayLike,
    v_plus_v: npt.ArrayLike,
    b_minus_t: npt.ArrayLike,
    v_minus_v: npt.ArrayLike,
    *,
    ambient_t: npt.ArrayLike | None = None,
    sigma_v: npt.ArrayLike | None = None,
    max_condition: float = DEFAULT_MAX_CONDITION,
    min_snr: float = DEFAULT_MIN_SNR,
    min_spread: float = DEFAULT_MIN_SPREAD,
) -> TransferResult:
    """Return M, A and o from a +B and a -B state per axis; offsets and ambient field cancel.

    b_plus_t, b_minus_t: (3, 3) tesla, column j = the applied (coil) field of state j, +B and -B;
    they need not be axis-aligned or equal in magnitude, only the three differences must span
    3-D. v_plus_v, v_minus_v: (3, 3) volts, column j = the outputs in that state.
    ``M = (V+ - V-) (B+ - B-)^-1``, so offsets and any constant field cancel. The offset is
    ``o = mean(V) - M (mean(B) + b_ambient)`` over the six states: without ``ambient_t`` (3,)
    tesla it includes ``M b_ambient``, the ambient field's contribution, which is what a sensor
    reads at zero coil current in that place. sigma_v: (3,) volts, the 1-sigma of every state
    mean, or (3, 6) per state (columns: the three + states, then the three - states); without it
    the covariance comes from the residuals (2 spare dof per output, so a rough estimate).
    """
    b_plus = as_array(b_plus_t, "b_plus_t", (3, 3))
    b_minus = as_array(b_minus_t, "b_minus_t", (3, 3))
    v_plus = as_array(v_plus_v, "v_plus_v", (3, 3))
    v_minus = as_array(v_minus_v, "v_minus_v", (3, 3))
    require_finite(b_plus, "b_plus_t", LAB_LABELS)
    require_finite(b_minus, "b_minus_t", LAB_LABELS)
    require_finite(v_plus, "v_plus_v")
    require_finite(v_minus, "v_minus_v")
    ambient = np.zeros(3) if ambient_t is None else as_array(ambient_t, "ambient_t", (3,))
    require_finite(ambient, "ambient_t", LAB_LABELS)
    d_b = b_plus - b_minus
    require_spanning(d_b, "b_plus_t - b_minus_t", min_spread, centre=False, n_min=3)
    d_b_inv = np.linalg.inv(d_b)
    m = (v_plus - v_minus) @ d_b_inv
    b_all = np.hstack([b_plus, b_minus]) + ambient[:, None]  # the field at the sensor
    v_all = np.hstack([v_plus, v_minus])
    o = v_all.mean(axis=1) - m @ b_all.mean(axis=1)
    cond = require_well_conditioned(m, "M = (V+ - V-) (B+ - B-)^-1", max_condition, offset_v=o)
    a = _inverse(m, "M")
    # The estimator is linear in the outputs: p_i = [M_i, o_i] = est^T v_i, v_i = row i of v_all.
    est_m = np.vstack([d_b_inv, -d_b_inv])  # (6, 3)
    est_o = np.full(6, 1.0 / 6.0) - est_m @ b_all.mean(axis=1)
    est = np.column_stack([est_m, est_o])  # (6, 4)
    x_aug = np.column_stack([b_all.T, np.ones(6)])
    hat = x_aug @ est.T  # fitted row = hat @ v_i
    residuals = v_all - (m @ b_all + o[:, None])
    sigma = None if sigma_v is None else _positive_sigma(sigma_v, 6)
    var = np.ones((3, 6)) if sigma is None else sigma**2
    expected = np.array([_expected_chi2(hat, var[i]) for i in range(3)])
    cov, chi2, noise, source = _noise_covariance(
        np.broadcast_to(est, (3, 6, 4)),
        residuals,
        sigma,
        None if sigma is not None else np.ones(6),
        expected,
    )
    _check_signal(m, cov, b_all, noise, source, min_snr, centre=True)
    return TransferResult(
        method="reversal",
        transfer_matrix_t_per_v=a,
        offset_v=o,
        sensitivity_matrix_v_per_t=m,
        parameter_covariance=cov,
        transfer_covariance=_transfer_covariance(a, cov),
        residual_rms_v=np.sqrt(np.mean(residuals**2, axis=1)),
        n_states=6,
        dof=2,
        condition_number=cond,
        reduced_chi2=chi2,
        noise_source=source,
    )


def least_squares(
    b_t: npt.ArrayLike,
    v_v: npt.ArrayLike,
    sigma_v: npt.ArrayLike | None = None,
    weights: npt.ArrayLike | None = None,
    *,
    max_condition: float = DEFAULT_MAX_CONDITION,
    min_snr: float = DEFAULT_MIN_SNR,
    min_spread: float = DEFAULT_MIN_SPREAD,
) -> TransferResult:
    """Fit M and o together from N >= 4 non-coplanar fields: V = M B + o, row by row.

    b_t: (3, N) tesla, the field at the sensor per state or sample. v_v: (3, N) volts, the outputs
    (per-sample columns, or per-state means). Each output row is an independent linear
    regression on [B; 1]. sigma_v: (3,) or (3, N) volts, the absolute 1-sigma of each column
    (weighted fit, covariance from it, and reduced chi-square); weights: (N,) relative weights
    (e.g. samples averaged per state), noise scale from the residuals. Give at most one. Without
    either, the covariance comes from the residuals (None when N == 4: no spare dof).
    """
    b = as_array(b_t, "b_t", (3, None))
    v = as_array(v_v, "v_v", (3, None))
    require_same_columns(b, "b_t", v, "v_v")
    require_finite(b, "b_t", LAB_LABELS)
    require_finite(v, "v_v")
    require_spanning(b, "b_t", min_spread, centre=True, n_min=4)
    n = b.shape[1]
    if sigma_v is not None and weights is not None:
        raise CalibrationError(
            "give sigma_v (absolute noise) or weights (relative), not both: sigma_v already "
            "sets the weights"
        )
    sigma = None if sigma_v is None else _positive_sigma(sigma_v, n)
    w = None
    if weights is not None:
        w = as_array(weights, "weights", (n,))
        require_finite(w, "weights")
        if np.any(w <= 0):
            raise CalibrationError(
                f"weights must be > 0; {int(np.sum(w <= 0))} of {n} are not; drop those states"
            )
    fit = fit_affine(b, v, sigma, w)
    m, o = fit.gain, fit.intercept
    cond = require_well_conditioned(m, "the fitted M", max_condition, offset_v=o)
    a = _inverse(m, "M")
    _check_signal(m, fit.covariance, b, fit.noise_per_state, fit.noise_source, min_snr, True)
    return TransferResult(
        method="lsq",
        transfer_matrix_t_per_v=a,
        offset_v=o,
        sensitivity_matrix_v_per_t=m,
        parameter_covariance=fit.covariance,
        transfer_covariance=_transfer_covariance(a, fit.covariance),
        residual_rms_v=np.sqrt(np.mean(fit.residuals**2, axis=1)) if fit.dof > 0 else None,
        n_states=n,
        dof=fit.dof,
        condition_number=cond,
        reduced_chi2=fit.reduced_chi2,
        noise_source=fit.noise_source,
    )


__all__ = [
    "AffineFit",
    "TransferResult",
    "fit_affine",
    "least_squares",
    "paper_three_field",
    "reversal",
]
