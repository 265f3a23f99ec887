"""Noise: one-sided amplitude spectral density by Welch, in V/sqrt(Hz) and T/sqrt(Hz).

The record is taken with the coils off. Each output's one-sided power spectral density is
estimated by Welch's method (``scipy.signal.welch``: Hann window, 50 % overlap, each segment
detrended, mean of the segment periodograms) and its square root, the amplitude spectral density
in V/sqrt(Hz), is divided by ``|S_i|`` to give T/sqrt(Hz) along sensing axis ``i``.

Segment length and the figures at 0.1, 1 and 10 Hz
--------------------------------------------------
The spectrum uses segments of ``ceil(rate_hz / resolution_hz)`` samples, so its bin spacing is at
most ``resolution_hz``. The density quoted at a frequency ``f`` is the square root of the mean
PSD over the bins in the band ``0.9 f .. 1.1 f``. For it the segment is
``max(1 / resolution_hz, 10 / f)`` seconds long, so the band spans at least two bin spacings
(three bins or more) and its lowest bin has index >= 9, far from the few lowest bins that the
detrending and the window's leakage from DC bias. The figure is available when the record holds
one such segment and the band lies below Nyquist; otherwise it is None and ``reason`` says why.
The 1 Hz figure is required: without it the record is rejected.

Uncertainty
-----------
For Gaussian noise whose PSD is flat across a band, a Welch estimate that averages ``K``
segments and ``M`` bins is a sum of correlated chi-squared terms. Its relative variance is

    var(P) / P^2 = 1 / n_eff,
    1 / n_eff = sum_{j, d} (K - |j|) (M - |d|) rho(j, d) / (K M)^2,
    rho(j, d) = | sum_n w[n] w[n - j D] exp(-2 pi i d n / L) |^2 / (sum_n w[n]^2)^2,

over segment lags ``j`` (segments ``D = L / 2`` samples apart overlap when ``|j| D < L``) and bin
lags ``d`` (Welch 1967; for one bin, Hann, 50 % overlap, ``rho(1, 0) = 1/36`` and
``n_eff ~ K / 1.05``). Adjacent Hann bins are correlated (``rho(0, 1) = 4/9``), so averaging three
bins gains less than a factor three. The formula ignores the two degrees of freedom per segment
that the detrending removes, which the band's distance from DC makes negligible.

The PSD estimate is then treated as chi-squared with ``nu = 2 n_eff`` equivalent degrees of
freedom (Welch's approximation). The amplitude density is its square root, so its relative
1-sigma is

    relative_sigma = sqrt(1 - c^2),   c = sqrt(2 / nu) Gamma((nu + 1) / 2) / Gamma(nu / 2),

which is ``1 / (2 sqrt(n_eff))`` for many averages (the PSD's relative 1-sigma is
``1 / sqrt(n_eff)``). The square root of the unbiased PSD mean is itself biased low by the factor
``c`` (0.997 for the default 1 Hz figure of a 120 s record, 0.94 for its 0.1 Hz figure); it is
not corrected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from scipy import signal

from calibration._checks import as_array, require_finite, require_same_columns
from calibration.errors import CalibrationError, ShapeError
from calibration.results import FloatArray, JsonResult

Detrend = Literal["linear", "constant"]

DEFAULT_RESOLUTION_HZ = 0.1
"""Bin spacing of the spectrum: three bins in the 0.9-1.1 Hz band around 1 Hz."""
BAND_HALF_WIDTH = 0.1
"""The density at f is averaged over f * (1 -/+ BAND_HALF_WIDTH)."""
BINS_PER_F = 10.0
"""A figure at f uses segments of at least BINS_PER_F / f seconds (bin spacing <= f / 10)."""
MAX_GRID_ERROR_SAMPLES = 0.25
"""Timestamps may stray at most this many sample periods from the uniform grid."""
_WINDOW = "hann"


@dataclass(frozen=True, eq=False)
class DensityAt(JsonResult):
    """The noise density of the three outputs averaged over a band around one frequency.

    Attributes:
        frequency_hz: the nominal frequency f.
        band_hz: (low, high) the band averaged, f * (0.9, 1.1).
        density_t_per_rthz: (3,) sqrt of the band-mean PSD divided by |S_i|, or None.
        relative_sigma: relative 1-sigma of each density (same for all outputs), or None.
        n_averages: segments averaged (K), or None.
        n_bins: spectrum bins in the band (M), or None.
        n_eff: effective number of independent averages of the PSD estimate, or None.
        segment_s: segment length used, seconds, or None.
        reason: why the figure is not available (None when it is).
    """

    SCHEMA: ClassVar[str] = "fluxcal.noise-density/1"

    frequency_hz: float
    band_hz: tuple[float, float]
    density_t_per_rthz: FloatArray | None
    relative_sigma: float | None
    n_averages: int | None
    n_bins: int | None
    n_eff: float | None
    segment_s: float | None
    reason: str | None

    @property
    def available(self) -> bool:
        """Return True when the density could be computed from the record."""
        return self.density_t_per_rthz is not None


@dataclass(frozen=True, eq=False)
class NoiseResult(JsonResult):
    """Welch amplitude spectral density of a coils-off record, and the figures at 0.1, 1, 10 Hz.

    Attributes:
        rate_hz: sample rate of the record.
        n_samples: samples per output.
        capture_s: record length, n_samples / rate_hz.
        sensitivity_v_per_t: (3,) the sensitivities the volts were divided by (sign ignored).
        detrend: "linear" or "constant", applied to each segment.
        window: the window, "hann".
        overlap: the segment overlap, 0.5.
        segment_samples: samples per segment of the spectrum.
        resolution_hz: the spectrum's bin spacing, rate_hz / segment_samples.
        n_averages: segments averaged in the spectrum (K).
        relative_sigma: relative 1-sigma of one spectrum bin's amplitude density.
        frequency_hz: (F,) bin frequencies from the first nonzero one to Nyquist.
        density_t_per_rthz: (3, F) amplitude spectral density of outputs 1, 2, 3, T/sqrt(Hz).
        at_1hz, at_0p1hz, at_10hz: the band-averaged figures.
    """

    SCHEMA: ClassVar[str] = "fluxcal.noise/1"

    rate_hz: float
    n_samples: int
    capture_s: float
    sensitivity_v_per_t: FloatArray
    detrend: str
    window: str
    overlap: float
    segment_samples: int
    resolution_hz: float
    n_averages: int
    relative_sigma: float
    frequency_hz: FloatArray
    density_t_per_rthz: FloatArray
    at_1hz: DensityAt
    at_0p1hz: DensityAt
    at_10hz: DensityAt

    @property
    def density_t_per_rthz_at_1hz(self) -> FloatArray:
        """Return the (3,) density at 1 Hz (averaged over 0.9-1.1 Hz), T/sqrt(Hz)."""
        assert self.at_1hz.density_t_per_rthz is not None
        return self.at_1hz.density_t_per_rthz


def _segment_samples(rate_hz: float, resolution_hz: float) -> int:
    """Return the fewest samples per segment whose bin spacing is <= resolution_hz."""
    # The relative guard keeps 1000 / 0.1 = 10000.000000000002 at 10000.
    return max(2, math.ceil(rate_hz / resolution_hz * (1.0 - 1e-12)))


def _n_segments(n_samples: int, segment: int) -> int:
    """Return how many Welch segments (50 % overlap, trailing remainder dropped) fit."""
    step = segment - segment // 2
    return 0 if n_samples < segment else 1 + (n_samples - segment) // step


def welch_n_eff(segment: int, n_segments: int, n_bins: int) -> float:
    """Return the effective number of averages of a Hann, 50 %-overlap Welch band mean.

    ``segment`` samples per segment, ``n_segments`` (K) segments, ``n_bins`` (M) adjacent bins,
    for Gaussian noise whose PSD is flat across the bins (the module docstring has the formula).
    """
    w = signal.get_window(_WINDOW, segment)
    s2 = float(w @ w)
    step = segment - segment // 2
    angle = 2.0 * np.pi * np.arange(segment) / segment
    total = 0.0
    j = 0
    while j * step < segment and j < n_segments:
        u = np.zeros(segment)
        u[j * step :] = w[j * step :] * w[: segment - j * step]
        weight_j = (n_segments - j) * (1 if j == 0 else 2)
        for d in range(-(n_bins - 1), n_bins):
            # |sum_n u[n] exp(-i d angle[n])|^2, split into cos and sin to stay real
            rho = (float(u @ np.cos(d * angle)) ** 2 + float(u @ np.sin(d * angle)) ** 2) / s2**2
            total += weight_j * (n_bins - abs(d)) * rho
        j += 1
    return (n_segments * n_bins) ** 2 / total


def amplitude_relative_sigma(n_eff: float) -> float:
    """Return the relative 1-sigma of sqrt(PSD) for a chi-squared PSD with 2 n_eff dof."""
    nu = 2.0 * n_eff
    if nu > 1.0e4:  # the series, where the Gamma ratio would lose digits
        return math.sqrt(0.5 / nu - 0.125 / nu**2)
    c = math.sqrt(2.0 / nu) * math.exp(math.lgamma(0.5 * (nu + 1.0)) - math.lgamma(0.5 * nu))
    return math.sqrt(max(0.0, 1.0 - c * c))


def _welch(
    v: FloatArray, rate_hz: float, segment: int, detrend: str
) -> tuple[FloatArray, FloatArray]:
    """Return (frequency_hz (F,), psd_v2_per_hz (3, F)) of the rows of v."""
    f, p = signal.welch(
        v,
        fs=rate_hz,
        window=_WINDOW,
        nperseg=segment,
        noverlap=segment // 2,
        detrend=detrend,
        return_onesided=True,
        scaling="density",
        average="mean",
        axis=-1,
    )
    return np.asarray(f, dtype=np.float64), np.asarray(p, dtype=np.float64)


def _density_at(
    f_target: float,
    v: FloatArray,
    rate_hz: float,
    base_segment: int,
    base: tuple[FloatArray, FloatArray],
    detrend: str,
    sens: FloatArray,
) -> DensityAt:
    """Return the band-averaged density at ``f_target`` or an unavailable DensityAt with reason."""
    lo, hi = (1.0 - BAND_HALF_WIDTH) * f_target, (1.0 + BAND_HALF_WIDTH) * f_target
    n = v.shape[1]
    nyquist = 0.5 * rate_hz
    segment = max(base_segment, _segment_samples(rate_hz, f_target / BINS_PER_F))

    def missing(reason: str) -> DensityAt:
        return DensityAt(f_target, (lo, hi), None, None, None, None, None, None, reason)

    if hi >= nyquist:
        return missing(
            f"the band {lo:g}-{hi:g} Hz reaches the Nyquist frequency {nyquist:g} Hz of the "
            f"{rate_hz:g} Hz sample rate; sample faster than {2 * hi:g} Hz"
        )
    if n < segment:
        return missing(
            f"the record is {n / rate_hz:.4g} s long but {f_target:g} Hz needs segments of "
            f"{segment / rate_hz:.4g} s (bin spacing {f_target / BINS_PER_F:g} Hz); record at "
            f"least {segment / rate_hz:.4g} s"
        )
    f, psd = base if segment == base_segment else _welch(v, rate_hz, segment, detrend)
    tol = 1e-9 * f_target
    band = (f >= lo - tol) & (f <= hi + tol)
    n_bins = int(band.sum())
    k = _n_segments(n, segment)
    n_eff = welch_n_eff(segment, k, n_bins)
    density = np.sqrt(psd[:, band].mean(axis=1)) / sens
    return DensityAt(
        frequency_hz=f_target,
        band_hz=(lo, hi),
        density_t_per_rthz=density,
        relative_sigma=amplitude_relative_sigma(n_eff),
        n_averages=k,
        n_bins=n_bins,
        n_eff=n_eff,
        segment_s=segment / rate_hz,
        reason=None,
    )


def _check_times(times_s: npt.ArrayLike, n: int, rate_hz: float) -> None:
    """Raise unless the (N,) timestamps lie on a uniform grid at ``rate_hz``."""
    t = as_array(times_s, "times_s", (n,))
    require_finite(t, "times_s")
    grid = t[0] + np.arange(n) / rate_hz
    err = np.abs(t - grid) * rate_hz
    worst = int(np.argmax(err))
    if err[worst] > MAX_GRID_ERROR_SAMPLES:
        steps = np.diff(t) * rate_hz
        first_bad = int(np.argmax(np.abs(steps - 1.0) > MAX_GRID_ERROR_SAMPLES))
        raise CalibrationError(
            f"the noise record is not uniformly sampled at {rate_hz:g} Hz: sample {worst} is "
            f"{err[worst]:.3g} sample periods off the uniform grid (limit "
            f"{MAX_GRID_ERROR_SAMPLES:g}); the step after sample {first_bad} is "
            f"{steps[first_bad]:.4g} periods (lost or repeated samples, or a wrong rate); "
            "use a gap-free record, or pass the true rate"
        )


def _positive(value: object, name: str, what: str) -> float:
    """Return ``value`` as a finite positive float or raise CalibrationError."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        x = math.nan
    if isinstance(value, bool) or not (math.isfinite(x) and x > 0):
        raise CalibrationError(f"{name} must be {what}, got {value!r}")
    return x


def noise_density(
    v_v: npt.ArrayLike,
    rate_hz: float,
    sensitivity_v_per_t: npt.ArrayLike,
    resolution_hz: float = DEFAULT_RESOLUTION_HZ,
    *,
    detrend: Detrend = "linear",
    times_s: npt.ArrayLike | None = None,
) -> NoiseResult:
    """Return the Welch amplitude spectral density (T/sqrt(Hz)) of a (3, N) coils-off record.

    Args:
        v_v: (3, N) outputs 1, 2, 3 in volts, uniformly sampled at ``rate_hz``.
        rate_hz: sample rate.
        sensitivity_v_per_t: (3,) sensitivity of each output, V/T (its magnitude is used).
        resolution_hz: largest bin spacing of the spectrum.
        detrend: "linear" or "constant", removed from each segment.
        times_s: optional (N,) timestamps, checked to lie on the uniform grid.

    Raises:
        ShapeError: wrong shapes, or a record too short for the resolution or for 1 Hz (the
            message says how long it must be).
        NonFiniteError: NaN or inf in the record.
        CalibrationError: non-uniform timestamps, a rate too low for 1 Hz, bad parameters or a
            zero or non-finite sensitivity.
    """
    rate_hz = _positive(rate_hz, "rate_hz", "a positive sample rate")
    resolution_hz = _positive(resolution_hz, "resolution_hz", "a positive bin spacing")
    if not resolution_hz < rate_hz / 2:
        raise CalibrationError(
            f"resolution_hz must be below Nyquist ({rate_hz / 2:g} Hz), got {resolution_hz!r}"
        )
    if detrend not in ("linear", "constant"):
        raise CalibrationError(f"detrend must be 'linear' or 'constant', got {detrend!r}")
    v = as_array(v_v, "v_v", (3, None))
    require_finite(v, "v_v")
    sens = np.abs(as_array(sensitivity_v_per_t, "sensitivity_v_per_t", (3,)))
    bad = [i + 1 for i in range(3) if not (np.isfinite(sens[i]) and sens[i] > 0)]
    if bad:
        raise CalibrationError(
            f"sensitivity_v_per_t of output(s) {bad} is zero or not finite ({sens.tolist()}): "
            "pass the measured sensitivities in V/T"
        )
    n = v.shape[1]
    if times_s is not None:
        t = as_array(times_s, "times_s", (None,))
        require_same_columns(t, "times_s", v, "v_v")
        _check_times(t, n, rate_hz)
    segment = _segment_samples(rate_hz, resolution_hz)
    if n < segment:
        raise ShapeError(
            f"the noise record holds {n} samples ({n / rate_hz:.4g} s) but a resolution of "
            f"{resolution_hz:g} Hz needs segments of {segment} samples ({segment / rate_hz:.4g} "
            f"s): record at least {segment / rate_hz:.4g} s, better "
            f"{(segment + 9 * (segment - segment // 2)) / rate_hz:.4g} s for 10 averages"
        )
    if (1.0 + BAND_HALF_WIDTH) >= rate_hz / 2:
        raise CalibrationError(
            f"the noise record is sampled at {rate_hz:g} Hz, so its Nyquist frequency is below "
            f"the {1.0 + BAND_HALF_WIDTH:g} Hz edge of the 1 Hz band: sample faster than "
            f"{2 * (1.0 + BAND_HALF_WIDTH):g} Hz (better 100 Hz or more)"
        )
    segment_1hz = max(segment, _segment_samples(rate_hz, 1.0 / BINS_PER_F))
    if n < segment_1hz:
        raise ShapeError(
            f"the noise record holds {n} samples ({n / rate_hz:.4g} s) but the density at 1 Hz "
            f"needs segments of {segment_1hz / rate_hz:.4g} s (bin spacing "
            f"{1.0 / BINS_PER_F:g} Hz or finer): record at least {segment_1hz / rate_hz:.4g} s"
        )
    base = _welch(v, rate_hz, segment, detrend)
    at = {f: _density_at(f, v, rate_hz, segment, base, detrend, sens) for f in (0.1, 1.0, 10.0)}
    f, psd = base
    keep = f > 0
    k = _n_segments(n, segment)
    return NoiseResult(
        rate_hz=rate_hz,
        n_samples=n,
        capture_s=n / rate_hz,
        sensitivity_v_per_t=sens,
        detrend=detrend,
        window=_WINDOW,
        overlap=0.5,
        segment_samples=segment,
        resolution_hz=rate_hz / segment,
        n_averages=k,
        relative_sigma=amplitude_relative_sigma(welch_n_eff(segment, k, 1)),
        frequency_hz=f[keep],
        density_t_per_rthz=np.sqrt(psd[:, keep]) / sens[:, None],
        at_1hz=at[1.0],
        at_0p1hz=at[0.1],
        at_10hz=at[10.0],
    )
