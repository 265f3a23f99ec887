"""Sensitivity sweep: slope, intercept, R^2, nonlinearity and linear range along one coil axis.

During the sweep the coil applies ``b(t)`` tesla along one lab axis (a 0.125 Hz sine, paper
section 3.1) and the three outputs are recorded. In the model ``V = M B + o + n`` (see the package
docstring) a field ``b`` along lab axis ``j`` gives ``V_i = M[i, j] b + c_i + n_i``: the signed
slope of output ``i`` is ``M[i, j]`` (V/T) and the intercept ``c_i`` is the offset plus the
response to any constant ambient field. The slope of the output that belongs to the swept axis
(output 1 for x, 2 for y, 3 for z) is that axis's sweep sensitivity; it is negative when the
sensing direction points against the lab axis (the paper's sensor: alpha_1 = 178.2 deg).

The linear range (documented rule, see ``analyze_sweep``) is found around zero applied field,
where a fluxgate is linear, by iterated trimming. The applied-field axis is cut into equal bins;
a line fitted to the inner half of the current range (half of its extent on each side of zero)
predicts the rest, and the range ends at the first bin, going outward from zero on each side,
whose mean residual on any output departs from that line by more than ``k_sigma`` times the
per-sample noise. The two ends are trimmed independently, so a sweep that saturates on one side
only keeps the other side. The noise is estimated apart from any curvature: it is the pooled rms
residual of straight lines fitted within each bin of the inner half, so white and 1/f noise,
quantisation and hysteresis between the passes of the sweep all count as noise while the
nonlinearity does not; it is never taken below the quantisation noise ``LSB / sqrt(12)`` of the
output (the LSB found as the step between its distinct values). Each end of the range is
resolved to one bin (2 % of the applied range by default, reported as ``range_resolution_t``).
A range narrower than 10 bins is searched again with finer bins across it (a zoom, at least 4
samples per bin); if it still spans fewer than 10 bins the sweep is rejected as mostly saturated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from calibration._checks import as_array, require_finite, require_same_columns
from calibration.errors import CalibrationError, ShapeError, SignalTooSmallError
from calibration.results import FloatArray, JsonResult

Axis = Literal["x", "y", "z"]
AXES: tuple[Axis, ...] = ("x", "y", "z")

DEFAULT_K_SIGMA = 5.0
"""A bin leaves the linear range when its mean residual exceeds this many noise sigmas."""
DEFAULT_N_BINS = 50
"""Bins across the applied range for the departure test and the nonlinearity."""
DEFAULT_MIN_POINTS = 20
"""Fewest samples accepted in the linear range (and in the inner half used for each fit)."""
DEFAULT_MIN_SNR = 10.0
"""Smallest accepted ratio of the swept axis's own output swing over the linear range to its
noise."""
_MAX_ITERATIONS = 50
_MIN_BINS_IN_RANGE = 10
"""A linear range narrower than this many bins is searched again with finer bins."""
_MAX_ZOOMS = 4


@dataclass(frozen=True, eq=False)
class SweepResult(JsonResult):
    """Straight-line fit of each output against the applied field in the detected linear range.

    Attributes:
        axis: the swept lab axis, "x", "y" or "z".
        frequency_hz: the sweep frequency as stated by the caller (not used by the fit).
        slope_v_per_t: (3,) signed slope of outputs 1, 2, 3 (V/T), i.e. column ``axis`` of M.
        slope_sigma_v_per_t: (3,) 1-sigma of the slope from the residuals (white-noise OLS).
        intercept_v: (3,) output at zero applied field (offset plus ambient response), volts.
        r_squared: (3,) coefficient of determination of each line over the linear range.
        nonlinearity_pct: (3,) largest |bin-mean residual| over the linear range in % of that
            output's full scale ``|slope| * (high - low)``; NaN for a slope of exactly zero.
        noise_v: (3,) per-sample noise sigma (within-bin rms residual) of the departure test.
        linear_range_t: (low, high) applied field bounds of the linear range, tesla.
        applied_range_t: (low, high) applied field bounds of the whole record, tesla.
        saturated: True when the linear range is narrower than the applied range.
        n_samples: samples in the record.
        n_linear: samples inside the linear range (those the final fit uses).
        k_sigma: the departure threshold used, in noise sigmas.
        n_bins: bins across the applied range.
        range_resolution_t: the bin width of the search that set the linear range, tesla; each
            end of the range is known to about one such bin.
    """

    SCHEMA: ClassVar[str] = "fluxcal.sweep/1"

    axis: str
    frequency_hz: float
    slope_v_per_t: FloatArray
    slope_sigma_v_per_t: FloatArray
    intercept_v: FloatArray
    r_squared: FloatArray
    nonlinearity_pct: FloatArray
    noise_v: FloatArray
    linear_range_t: tuple[float, float]
    applied_range_t: tuple[float, float]
    saturated: bool
    n_samples: int
    n_linear: int
    k_sigma: float
    n_bins: int
    range_resolution_t: float

    @property
    def axis_index(self) -> int:
        """Return the index (0, 1, 2) of the swept axis and of the output that belongs to it."""
        return AXES.index(self.axis)  # type: ignore[arg-type]

    @property
    def sensitivity_v_per_t(self) -> float:
        """Return the signed sweep sensitivity (V/T) of the output belonging to the swept axis."""
        return float(self.slope_v_per_t[self.axis_index])


def _fit_lines(b: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return the least-squares (slope, intercept), each (3,), of the rows of v against b."""
    b_mean = b.mean()
    db = b - b_mean
    sxx = float(db @ db)
    v_mean = v.mean(axis=1)
    slope = (v - v_mean[:, None]) @ db / sxx
    return slope, v_mean - slope * b_mean


def _bin_means(
    resid: FloatArray, bin_index: npt.NDArray[np.intp], n_bins: int
) -> tuple[FloatArray, npt.NDArray[np.intp]]:
    """Return the (3, n_bins) mean residual per bin (0 where empty) and the (n_bins,) counts."""
    counts = np.bincount(bin_index, minlength=n_bins)
    sums = np.stack([np.bincount(bin_index, weights=r, minlength=n_bins) for r in resid])
    means = np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)
    return means, counts


def _within_bin_noise(
    b: FloatArray,
    v: FloatArray,
    bin_index: npt.NDArray[np.intp],
    n_bins: int,
    floor: FloatArray,
) -> FloatArray | None:
    """Return the (3,) pooled rms residual of straight lines fitted within each bin, or None.

    Bins with fewer than 3 samples carry no noise information; bins whose residual variance
    exceeds 9 times the median (a saturation knee inside the bin) are left out, the median taken
    no lower than ``floor**2``. The result is at least ``floor`` (3,). None when fewer than 10
    degrees of freedom remain.
    """
    counts = np.bincount(bin_index, minlength=n_bins)
    safe = np.maximum(counts, 1)
    b_mean = np.bincount(bin_index, weights=b, minlength=n_bins) / safe
    db = b - b_mean[bin_index]
    sbb = np.bincount(bin_index, weights=db * db, minlength=n_bins)
    ssr = np.empty((3, n_bins))
    for i, row in enumerate(v):
        v_mean = np.bincount(bin_index, weights=row, minlength=n_bins) / safe
        dv = row - v_mean[bin_index]
        sbv = np.bincount(bin_index, weights=db * dv, minlength=n_bins)
        svv = np.bincount(bin_index, weights=dv * dv, minlength=n_bins)
        ssr[i] = svv - np.divide(sbv * sbv, sbb, out=np.zeros(n_bins), where=sbb > 0)
    dof = np.where((counts >= 3) & (sbb > 0), counts - 2, 0)
    use = dof > 0
    if dof.sum() < 10:
        return None
    var = np.maximum(ssr[:, use], 0.0) / dof[use]
    typical = np.maximum(np.median(var, axis=1), floor**2)
    keep = var <= 9.0 * typical[:, None]
    pooled = np.sum(np.where(keep, var * dof[use], 0.0), axis=1) / np.sum(
        np.where(keep, dof[use], 0), axis=1
    )
    return np.maximum(np.sqrt(pooled), floor)


def output_quantum_v(v: FloatArray) -> FloatArray:
    """Return the (3,) step between adjacent output levels (an ADC's LSB), 0 if continuous.

    The 10th percentile of the gaps between the sorted distinct values of each output: for
    quantised data every gap is a multiple of the LSB, for continuous data it is tiny. Gaps
    below 1e-12 of the output's magnitude (float rounding) are ignored.
    """
    out = np.zeros(3)
    for i, row in enumerate(v):
        gaps = np.diff(np.unique(row))
        gaps = gaps[gaps > 1e-12 * max(float(np.abs(row).max()), 1e-300)]
        if gaps.size:
            out[i] = float(np.percentile(gaps, 10))
    return out


def _accepted_bins(
    departs: npt.NDArray[np.bool_], counts: npt.NDArray[np.intp], anchor: int
) -> tuple[int, int]:
    """Return the first and last bin of the run of non-departing bins around ``anchor``."""
    lo = hi = anchor
    while lo - 1 >= 0 and not (counts[lo - 1] > 0 and departs[lo - 1]):
        lo -= 1
    while hi + 1 < departs.size and not (counts[hi + 1] > 0 and departs[hi + 1]):
        hi += 1
    return lo, hi


@dataclass(frozen=True)
class _Found:
    """The outcome of one linear-range search over a set of samples."""

    b_min: float
    width: float
    bin_index: npt.NDArray[np.intp]
    lo_bin: int
    hi_bin: int
    sigma: FloatArray
    n_bins: int

    @property
    def in_range(self) -> npt.NDArray[np.bool_]:
        return (self.bin_index >= self.lo_bin) & (self.bin_index <= self.hi_bin)

    def edge(self, k: int) -> float:
        """Return the lower edge of bin k (k may lie outside 0 .. n_bins), tesla."""
        return self.b_min + k * self.width


def _search(
    b: FloatArray,
    v: FloatArray,
    axis: str,
    k_sigma: float,
    n_bins: int,
    min_points: int,
    sigma_floor: FloatArray,
) -> _Found:
    """Run the iterated trimming of ``analyze_sweep`` over (N,) b and (3, N) v."""
    b_min, b_max = float(b.min()), float(b.max())
    width = (b_max - b_min) / n_bins
    bin_index = np.minimum(((b - b_min) / width).astype(np.intp), n_bins - 1)
    anchor = min(int((min(max(0.0, b_min), b_max) - b_min) / width), n_bins - 1)
    lo_bin, hi_bin = 0, n_bins - 1
    sigma = sigma_floor
    seen: set[tuple[int, int]] = set()
    for _ in range(_MAX_ITERATIONS):
        seen.add((lo_bin, hi_bin))
        in_lo = anchor - (anchor - lo_bin + 1) // 2
        in_hi = anchor + (hi_bin - anchor + 1) // 2
        inner = (bin_index >= in_lo) & (bin_index <= in_hi)
        n_inner = int(inner.sum())
        if n_inner < min_points or np.ptp(b[inner]) == 0.0:
            raise ShapeError(
                f"only {n_inner} sample(s) lie in the inner half "
                f"[{b_min + in_lo * width:.4g}, {b_min + (in_hi + 1) * width:.4g}] T of the "
                f"current range of the {axis} sweep (need >= {min_points}): the outputs depart "
                "from a line almost everywhere, the sweep is mostly saturated or too sparse; "
                "lower the sweep amplitude or record more samples"
            )
        slope, intercept = _fit_lines(b[inner], v[:, inner])
        resid = v - slope[:, None] * b - intercept[:, None]
        local = _within_bin_noise(b[inner], v[:, inner], bin_index[inner], n_bins, sigma_floor)
        if local is None:
            raise ShapeError(
                f"the {n_inner} samples of the inner half of the {axis} sweep are too sparse "
                f"for {n_bins} bins: fewer than 10 degrees of freedom to estimate the noise; "
                "record more samples per period or pass a smaller n_bins"
            )
        sigma = local
        means, counts = _bin_means(resid, bin_index, n_bins)
        departs = np.any(np.abs(means) > k_sigma * sigma[:, None], axis=0)
        if counts[anchor] > 0 and departs[anchor]:
            new = (in_lo, in_hi)
        else:
            new = _accepted_bins(departs, counts, anchor)
        lo_bin, hi_bin = new
        if new in seen:
            break
    return _Found(b_min, width, bin_index, lo_bin, hi_bin, sigma, n_bins)


def analyze_sweep(
    b_t: npt.ArrayLike,
    v_v: npt.ArrayLike,
    axis: Axis,
    *,
    frequency_hz: float = 0.125,
    k_sigma: float = DEFAULT_K_SIGMA,
    n_bins: int = DEFAULT_N_BINS,
    min_points: int = DEFAULT_MIN_POINTS,
    min_snr: float = DEFAULT_MIN_SNR,
) -> SweepResult:
    """Fit each output against the applied field in the linear range of one coil-axis sweep.

    Args:
        b_t: (N,) applied field along ``axis``, tesla (the coil's field, e.g. from its readback).
        v_v: (3, N) outputs 1, 2, 3, volts, sampled together with ``b_t``.
        axis: the swept lab axis, "x", "y" or "z".
        frequency_hz: the sweep frequency, recorded in the result.
        k_sigma: departure threshold in noise sigmas for the linear-range rule.
        n_bins: bins across the applied range for the departure test and the nonlinearity.
        min_points: fewest samples accepted in the linear range.
        min_snr: fewest noise sigmas the own output's swing over the linear range must span.

    The linear-range rule: the anchor is the bin holding zero field (or the end of the applied
    range nearest to zero). Start from the whole applied range, cut into ``n_bins`` equal bins.
    Repeat: fit a line per output to the samples in the inner half of the current range (the
    bins within half its extent on each side of the anchor), take each output's noise sigma as
    the pooled rms residual of lines fitted within each inner bin (bins whose variance exceeds
    nine times the median are left out), and compute the mean residual against the inner line
    in every bin. If the anchor bin itself departs by more than ``k_sigma`` sigma on any output, the
    line is spoilt by saturated samples and the new range is the inner half; otherwise it is the
    run of bins around the anchor in which no output departs (empty bins do not stop the run).
    Stop when a range repeats. If the range spans fewer than 10 bins, search again over it and
    two bins either side with ``min(n_bins, samples // 4)`` finer bins (up to four times); a
    range still narrower than 10 bins is rejected. The final line is fitted to every sample in
    the range and must itself stay within ``k_sigma`` sigma of every bin mean there; the
    nonlinearity is the largest bin-mean residual against it, so sample noise is averaged over
    each bin.

    Raises:
        ShapeError: wrong shapes, fewer than ``min_points`` samples overall, in an inner half or
            in the linear range, or a linear range narrower than 10 bins (the sweep is mostly
            saturated).
        NonFiniteError: NaN or inf in the record.
        SignalTooSmallError: the applied field is constant, or the swept axis's own output swings
            less than ``min_snr`` times its noise over the linear range (the sweep never leaves
            the noise, or that output is dead or sits on a rail).
        CalibrationError: an unknown axis or a bad parameter.
    """
    if axis not in AXES:
        raise CalibrationError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
    if not (k_sigma > 0 and np.isfinite(k_sigma)):
        raise CalibrationError(f"k_sigma must be a positive number of sigmas, got {k_sigma!r}")
    if not (isinstance(n_bins, int) and n_bins >= 3):
        raise CalibrationError(f"n_bins must be an integer >= 3, got {n_bins!r}")
    if not (isinstance(min_points, int) and min_points >= 3):
        raise CalibrationError(f"min_points must be an integer >= 3, got {min_points!r}")
    if not (min_snr > 0 and np.isfinite(min_snr)):
        raise CalibrationError(f"min_snr must be positive, got {min_snr!r}")
    if not (frequency_hz > 0 and np.isfinite(frequency_hz)):
        raise CalibrationError(f"frequency_hz must be a positive frequency, got {frequency_hz!r}")
    b = as_array(b_t, "b_t", (None,))
    v = as_array(v_v, "v_v", (3, None))
    require_same_columns(b, "b_t", v, "v_v")
    require_finite(b, "b_t")
    require_finite(v, "v_v")
    n = b.size
    if n < min_points:
        raise ShapeError(
            f"the sweep record holds {n} sample(s) but at least {min_points} are needed; "
            "record at least one full period of the sweep"
        )
    b_min, b_max = float(b.min()), float(b.max())
    if not b_max > b_min:
        raise SignalTooSmallError(
            f"the applied field along {axis} is constant ({b_min:.6g} T) throughout the sweep: "
            "the coil was not driven; check that the sweep ran on this axis"
        )

    # Floor for sigma: the quantisation noise LSB / sqrt(12) of each output (a DAQ's LSB is often
    # larger than the sensor's noise per sample), and rounding level for exact synthetic data.
    sigma_floor = np.maximum(
        output_quantum_v(v) / np.sqrt(12.0),
        64.0 * np.finfo(np.float64).eps * max(float(np.abs(v).max()), 1e-300),
    )
    # Zoom: a linear range of few bins cannot show a knee inside a bin, so search again with
    # n_bins across that range and two bins either side of it.
    sel = np.arange(n)
    found = _search(b, v, axis, k_sigma, n_bins, min_points, sigma_floor)
    for _ in range(_MAX_ZOOMS):
        if found.hi_bin - found.lo_bin + 1 >= _MIN_BINS_IN_RANGE:
            break
        lo_t, hi_t = found.edge(found.lo_bin - 2), found.edge(found.hi_bin + 3)
        zoom = sel[(b[sel] >= lo_t) & (b[sel] <= hi_t)]
        # Keep about 4 samples per bin for the within-bin noise estimate.
        zoom_bins = min(n_bins, zoom.size // 4)
        if zoom_bins < _MIN_BINS_IN_RANGE or np.array_equal(zoom, sel):
            break
        sel = zoom
        found = _search(b[sel], v[:, sel], axis, k_sigma, zoom_bins, min_points, sigma_floor)
    if found.hi_bin - found.lo_bin + 1 < _MIN_BINS_IN_RANGE:
        raise ShapeError(
            f"the linear range of the {axis} sweep, about {found.edge(found.lo_bin):.4g} .. "
            f"{found.edge(found.hi_bin + 1):.4g} T, spans only {found.hi_bin - found.lo_bin + 1} "
            f"bin(s) and holds too few samples to resolve it with {_MIN_BINS_IN_RANGE} or more "
            "bins of 4 samples: the sweep is mostly saturated; lower the sweep amplitude or "
            "record more samples"
        )
    in_range = np.zeros(n, dtype=bool)
    in_range[sel[found.in_range]] = True
    sigma = found.sigma
    n_linear = int(in_range.sum())
    b_in = b[in_range]
    if n_linear < min_points or np.ptp(b_in) == 0.0:
        raise ShapeError(
            f"only {n_linear} sample(s) remain in the linear range of the {axis} sweep "
            f"(need >= {min_points}): the outputs depart from a line almost everywhere, the "
            "sweep is mostly saturated; lower the sweep amplitude or record more samples"
        )
    v_in = v[:, in_range]
    slope, intercept = _fit_lines(b_in, v_in)
    resid = v_in - slope[:, None] * b_in - intercept[:, None]
    ss_res = np.sum(resid**2, axis=1)
    ss_tot = np.sum((v_in - v_in.mean(axis=1, keepdims=True)) ** 2, axis=1)
    r_squared = np.divide(ss_tot - ss_res, ss_tot, out=np.full(3, np.nan), where=ss_tot > 0)
    db = b_in - b_in.mean()
    slope_sigma = np.sqrt(ss_res / max(n_linear - 2, 1) / float(db @ db))
    lin_low, lin_high = float(b_in.min()), float(b_in.max())
    full_scale = np.abs(slope) * (lin_high - lin_low)
    means, counts = _bin_means(resid, found.bin_index[found.in_range], found.n_bins)
    worst = np.abs(means) / sigma[:, None]
    if np.any(worst > k_sigma):
        i, k = np.unravel_index(int(np.argmax(worst)), worst.shape)
        centre_t = found.edge(int(k)) + 0.5 * found.width
        raise ShapeError(
            f"the {axis} sweep has no linear range at the resolution of {found.n_bins} bins: even "
            f"the line fitted to {lin_low:.4g} .. {lin_high:.4g} T misses the mean of output "
            f"{i + 1} in the bin at {centre_t:.4g} T by {worst[i, k]:.3g} noise "
            f"sigmas (threshold {k_sigma:g}): the sweep is mostly saturated; lower the sweep "
            "amplitude so that most of it stays linear"
        )
    max_dev = np.max(np.abs(means[:, counts > 0]), axis=1)
    nonlinearity = np.divide(
        100.0 * max_dev, full_scale, out=np.full(3, np.nan), where=full_scale > 0
    )

    own = AXES.index(axis)
    snr = full_scale[own] / sigma[own]
    if not snr >= min_snr:
        raise SignalTooSmallError(
            f"the {axis} sweep never leaves the noise on output {own + 1}: over the applied field "
            f"{lin_low:.4g} .. {lin_high:.4g} T its swing is {full_scale[own]:.3g} V, "
            f"{snr:.3g} times its noise ({sigma[own]:.3g} V rms), below {min_snr:g} "
            "(threshold): raise the sweep amplitude, check that the coil is driven, and that "
            f"output {own + 1} is connected and not sitting on a rail"
        )
    return SweepResult(
        axis=axis,
        frequency_hz=float(frequency_hz),
        slope_v_per_t=slope,
        slope_sigma_v_per_t=slope_sigma,
        intercept_v=intercept,
        r_squared=r_squared,
        nonlinearity_pct=nonlinearity,
        noise_v=sigma,
        linear_range_t=(lin_low, lin_high),
        applied_range_t=(b_min, b_max),
        saturated=bool(n_linear < n),
        n_samples=n,
        n_linear=n_linear,
        k_sigma=float(k_sigma),
        n_bins=n_bins,
        range_resolution_t=found.width,
    )
