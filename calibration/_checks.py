"""Input checks shared by the calibration core; each failure raises a typed CalibrationError.

Every check names the array (its argument name), the axis or sample, the value and the threshold,
and says what to do. Names used in messages: the sensor's outputs are "output 1, 2, 3" (rows of a
(3, N) voltage array, the paper's sensing axes); the lab axes are "x, y, z" (rows of a (3, N) field
array, columns of M).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from calibration.errors import (
    GeometryError,
    IllConditionedError,
    NonFiniteError,
    ShapeError,
    SignalTooSmallError,
)

FloatArray = npt.NDArray[np.float64]

OUTPUT_LABELS = ("output 1", "output 2", "output 3")
LAB_LABELS = ("lab x", "lab y", "lab z")

DEFAULT_MAX_CONDITION = 1.0e3
"""Largest accepted condition number of the sensitivity matrix M (2-norm). A healthy tri-axis
sensor has cond(M) = S_max / S_min times a factor near 1 for near-orthogonal axes (the paper's
sensor: 1.25); 1e3 means one axis is a thousand times weaker than another, or two are nearly
parallel."""

DEFAULT_MIN_SPREAD = 0.1
"""Smallest accepted singular value of the normalised field set (1 for an isotropic set)."""

DEFAULT_MIN_SNR = 20.0
"""Smallest accepted signal-to-noise ratio per output. The solvers use the precision of the fitted
sensitivity, S_i / sigma(S_i): 20 means each sensitivity is known to 5 % or better."""


def _shape_text(shape: Sequence[int | None]) -> str:
    inner = ", ".join("N" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def shape_of(value: npt.ArrayLike) -> tuple[int, ...] | None:
    """Return the shape ``value`` would have as an array, or None if it is ragged or not numeric."""
    try:
        return tuple(np.shape(value))
    except (TypeError, ValueError):
        return None


def as_array(value: npt.ArrayLike, name: str, shape: Sequence[int | None]) -> FloatArray:
    """Return ``value`` as a new float64 array of ``shape`` (None: any length); else ShapeError."""
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ShapeError(
            f"{name} must be a real numeric array of shape {_shape_text(shape)}, "
            f"but it could not be read as one ({exc})"
        ) from None
    ok = arr.ndim == len(shape) and all(
        want is None or got == want for got, want in zip(arr.shape, shape, strict=True)
    )
    if not ok:
        hint = ""
        if (
            arr.ndim == 2
            and len(shape) == 2
            and all(
                want is None or got == want
                for got, want in zip(arr.shape[::-1], shape, strict=True)
            )
        ):
            hint = "; it looks transposed: pass one column per sample or state (use .T)"
        raise ShapeError(f"{name} must have shape {_shape_text(shape)}, got {arr.shape}{hint}")
    return arr


def require_finite(arr: FloatArray, name: str, row_labels: Sequence[str] = OUTPUT_LABELS) -> None:
    """Raise NonFiniteError naming the rows and how many columns hold NaN or inf in ``arr``."""
    bad = ~np.isfinite(arr)
    if not bad.any():
        return
    if arr.ndim == 1:
        idx = np.flatnonzero(bad)
        raise NonFiniteError(
            f"{name} holds {idx.size} non-finite value(s) (NaN or inf), first at index "
            f"{int(idx[0])}; replace them with measured values"
        )
    parts = []
    for i, row in enumerate(bad.reshape(arr.shape[0], -1)):
        if row.any():
            label = row_labels[i] if i < len(row_labels) else f"row {i}"
            cols = np.flatnonzero(row)
            parts.append(f"{label}: {cols.size} sample(s), first at column {int(cols[0])}")
    n_cols = int(bad.reshape(arr.shape[0], -1).any(axis=0).sum())
    raise NonFiniteError(
        f"{name} holds NaN or inf in {n_cols} of {arr.shape[-1]} column(s) ({'; '.join(parts)}): "
        "drop those samples (the same columns of every array) or re-acquire them; "
        "an inf often means an over-range ADC reading"
    )


def require_same_columns(a: FloatArray, name_a: str, b: FloatArray, name_b: str) -> None:
    """Raise ShapeError unless ``a`` and ``b`` have the same number of columns (samples)."""
    if a.shape[-1] != b.shape[-1]:
        raise ShapeError(
            f"{name_a} has {a.shape[-1]} column(s) but {name_b} has {b.shape[-1]}: "
            "each column must be one sample or state of both; pass matching records"
        )


def normalised_spread(b_t: FloatArray, centre: bool = True) -> FloatArray:
    """Return the descending singular values of the normalised (3, N) field set.

    The set (centred on its mean when ``centre``, as when offsets are fitted too) is divided by
    its rms vector length and multiplied by sqrt(3), so an isotropic set gives (1, 1, 1) and
    a coplanar one a smallest value near 0. Scale-free: tesla or any unit.
    """
    x = b_t - b_t.mean(axis=1, keepdims=True) if centre else b_t
    n = x.shape[1]
    rms = float(np.sqrt(np.sum(x * x) / max(n, 1)))
    if rms == 0.0 or not np.isfinite(rms):
        return np.zeros(3)
    s = np.linalg.svd(x / (rms * np.sqrt(n)), compute_uv=False) * np.sqrt(3.0)
    return np.concatenate([s, np.zeros(3 - s.size)]) if s.size < 3 else s


def require_spanning(
    b_t: FloatArray,
    name: str,
    min_spread: float = DEFAULT_MIN_SPREAD,
    centre: bool = True,
    n_min: int = 4,
) -> FloatArray:
    """Raise GeometryError if the (3, N) fields are too few or not spanning 3-D; return spread."""
    n = b_t.shape[1]
    if n < n_min:
        raise GeometryError(
            f"{name} holds {n} field(s) but at least {n_min} non-coplanar ones are needed "
            "(3 for M, 1 more for the offsets); apply more reference fields"
        )
    s = normalised_spread(b_t, centre=centre)
    if s[-1] < min_spread:
        what = "around their mean " if centre else ""
        raise GeometryError(
            f"the fields in {name} do not span three dimensions {what}: the smallest singular "
            f"value of the normalised field set is {s[-1]:.3g} (all three: "
            f"{', '.join(f'{v:.3g}' for v in s)}; 1 is isotropic) < {min_spread:g}; "
            "apply fields along all three coil axes (e.g. +B and -B on x, y and z)"
        )
    return s


def require_well_conditioned(
    m_v_per_t: FloatArray,
    name: str,
    max_condition: float = DEFAULT_MAX_CONDITION,
    offset_v: FloatArray | None = None,
    column_labels: Sequence[str] = LAB_LABELS,
    row_labels: Sequence[str] = OUTPUT_LABELS,
    unit: str = "V/T",
    dead_ratio: float = 1.0e-3,
    parallel_deg: float = 5.0,
) -> float:
    """Return cond(M) (2-norm) or raise IllConditionedError naming the likely faulty axis.

    Rows of ``m_v_per_t`` are outputs, columns the inputs (``column_labels``, lab axes by
    default). A row whose norm is below ``dead_ratio`` of the largest is reported as a dead,
    shorted or saturated output (with its offset when given: a saturated output sits at the rail);
    a column below it as an input no output responds to; two rows or columns within
    ``parallel_deg`` of each other as nearly parallel.
    """
    if not np.all(np.isfinite(m_v_per_t)):
        raise IllConditionedError(f"{name} holds NaN or inf; the inputs are degenerate")
    s = np.linalg.svd(m_v_per_t, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    if cond <= max_condition:
        return cond
    causes: list[str] = []
    row_norm = np.linalg.norm(m_v_per_t, axis=1)
    col_norm = np.linalg.norm(m_v_per_t, axis=0)
    for i in np.flatnonzero(row_norm <= dead_ratio * row_norm.max()):
        level = "" if offset_v is None else f", it sits at {offset_v[i]:+.4g} V throughout"
        causes.append(
            f"{row_labels[i]} barely responds to any field ({row_norm[i]:.3g} {unit} against "
            f"{row_norm.max():.3g} {unit} for the strongest{level}): the axis looks dead, "
            "shorted or saturated; check its wiring, its input range and the field amplitude"
        )
    for j in np.flatnonzero(col_norm <= dead_ratio * col_norm.max()):
        causes.append(
            f"no output responds to {column_labels[j]} ({col_norm[j]:.3g} {unit} against "
            f"{col_norm.max():.3g} {unit}): check that this coil axis is connected and driven"
        )
    cos_par = np.cos(np.radians(parallel_deg))

    def parallel_pairs(vectors: FloatArray, norms: FloatArray) -> list[tuple[int, int, float]]:
        pairs = []
        for a in range(3):
            for b in range(a + 1, 3):
                if norms[a] <= dead_ratio * norms.max() or norms[b] <= dead_ratio * norms.max():
                    continue
                c = abs(float(vectors[a] @ vectors[b])) / (norms[a] * norms[b])
                if c >= cos_par:
                    pairs.append((a, b, float(np.degrees(np.arccos(min(c, 1.0))))))
        return pairs

    for a, b, ang in parallel_pairs(m_v_per_t, row_norm):
        causes.append(
            f"{row_labels[a]} and {row_labels[b]} sense nearly the same direction "
            f"({ang:.2g} deg apart): two channels may be shorted together or wired to the same "
            "pick-up coil"
        )
    for a, b, ang in parallel_pairs(m_v_per_t.T, col_norm):
        causes.append(
            f"the responses to {column_labels[a]} and {column_labels[b]} are nearly parallel "
            f"({ang:.2g} deg apart): two coil axes may be wired together, or the same field "
            "was applied twice"
        )
    if not causes:
        causes.append(
            "no single axis stands out; the axes are far from independent; check the wiring "
            "and that each reference field was really applied"
        )
    raise IllConditionedError(
        f"{name} has condition number {cond:.3g} > {max_condition:g} (threshold), so the "
        f"transfer matrix would amplify noise into garbage: {'; '.join(causes)}"
    )


def require_snr(
    snr: FloatArray,
    min_snr: float = DEFAULT_MIN_SNR,
    details: Sequence[str] | None = None,
    labels: Sequence[str] = OUTPUT_LABELS,
) -> None:
    """Raise SignalTooSmallError naming each entry of the (3,) ``snr`` below ``min_snr``.

    ``details`` (one string per entry, e.g. the signal and noise in volts) is quoted for each
    failing entry. A NaN ratio (no noise estimate) passes.
    """
    low = [i for i, value in enumerate(snr) if value < min_snr]
    if not low:
        return
    parts = [
        f"{labels[i]}: SNR {snr[i]:.3g}" + (f" ({details[i]})" if details is not None else "")
        for i in low
    ]
    raise SignalTooSmallError(
        f"the signal is too small for the noise, SNR below {min_snr:g} (threshold) on "
        f"{'; '.join(parts)}: raise the reference field amplitude, average longer per state, "
        "or find the noise source"
    )
