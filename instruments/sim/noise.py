"""Streaming noise: white plus 1/f, continuous across blocks, with the scenario's spectrum.

The one-sided power spectral density of channel ``c`` is

    S_c(f) = e_c^2 (1 + fc_c / f) / (1 + fc_c)        (units^2 / Hz)

so its amplitude density at 1 Hz is ``e_c`` and its 1/f corner (where the 1/f part equals the
white part) is ``fc_c``. It is the sum of a white part ``W = e^2 / (1 + fc)`` and a 1/f part
``K / f`` with ``K = e^2 fc / (1 + fc)``.

White part: independent Gaussian samples of variance ``W fs / 2`` (a one-sided density ``W`` over
0 .. fs/2).

1/f part: a bank of independent first-order (AR(1)) processes ``x_k[n] = a_k x_k[n-1] +
sqrt(1 - a_k^2) w[n]`` of unit variance, with corner frequencies ``f_k`` spaced
``POLES_PER_DECADE`` per decade from ``F_MIN_HZ`` to ``fs / 2`` (``a_k = exp(-2 pi f_k / fs)``).
A Lorentzian of variance ``s^2`` and corner ``f_k`` has density ``s^2 (2 / (pi f_k)) / (1 + (f /
f_k)^2)``; summing a continuum of them with ``dk = d ln f_k / ln r`` (``r`` the ratio of adjacent
corners) gives ``S(f) = (s^2 / ln r) * integral_0^inf 2 / (pi (1 + u^2)) du / f = s^2 / (f ln
r)``, so equal variances ``K ln r`` would do in the continuum. The discrete bank's own spectrum
(each process's exact AR(1) density, ``2 / fs * (1 - a^2) / |1 - a e^(-i w)|^2``) ripples and
bends near its ends, so the variances ``K w_k`` are fitted instead, by non-negative least squares
on the relative error of ``sum_k w_k P_k(f)`` against ``1 / f`` from ``3 F_MIN_HZ`` to ``fs / 4``
(``bank_weights``). The result stays within 0.03 % of ``K / f`` from ``10 F_MIN_HZ`` to
``fs / 20``, within 0.2 % up to ``fs / 4``, and up to 27 % above it between ``fs / 4`` and the
Nyquist frequency (where the white part dominates unless ``fc`` is a sizeable fraction of ``fs``);
below ``F_MIN_HZ`` it flattens to a finite variance. ``ColoredNoise.model_psd`` returns the exact
spectrum of the bank. Each process starts in its stationary distribution, so the first block is as
noisy as any later one, and a gap of ``m`` samples is bridged exactly (``x -> a^m x + sqrt(1 -
a^2m) w``) without generating it.

Samples are drawn sample-major (shape (N, channels)), so the record does not depend on how it is
split into blocks.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import numpy.typing as npt
from scipy import optimize, signal

from instruments.errors import ConfigError

Float64Array = npt.NDArray[np.float64]

F_MIN_HZ = 1e-5
"""Lowest corner of the 1/f bank: below it the 1/f part flattens (periods beyond a day)."""

POLES_PER_DECADE = 3

CHUNK_SAMPLES = 16384
"""The 1/f bank works through long requests in chunks of this many samples (bounded memory)."""


def _unit_ar1_psd(a: Float64Array, f_hz: Float64Array, rate_hz: float) -> Float64Array:
    """Return the one-sided PSD (P, F) of unit-variance AR(1) processes with poles ``a`` (P,)."""
    z = np.exp(-2j * math.pi * np.asarray(f_hz, dtype=np.float64) / rate_hz)
    return (2.0 / rate_hz) * (1.0 - a[:, None] ** 2) / np.abs(1.0 - a[:, None] * z[None, :]) ** 2


@functools.lru_cache(maxsize=16)
def bank_weights(rate_hz: float) -> tuple[Float64Array, Float64Array]:
    """Return the 1/f bank at ``rate_hz``: poles ``a`` (P,) and variances ``w`` (P,) per unit K.

    ``sum_k w_k P_k(f)`` approximates ``1 / f`` (``P_k`` the unit AR(1) density), so a channel
    whose 1/f part is ``K / f`` gets process variances ``K w_k``.
    """
    n = max(1, math.ceil(POLES_PER_DECADE * math.log10(rate_hz / 2.0 / F_MIN_HZ)))
    corners_hz = F_MIN_HZ * (rate_hz / 2.0 / F_MIN_HZ) ** (np.arange(n + 1) / n)
    a = np.exp(-2.0 * math.pi * corners_hz / rate_hz)
    f_hz = np.logspace(math.log10(3 * F_MIN_HZ), math.log10(rate_hz / 4.0), 40 * (n + 1))
    design = (_unit_ar1_psd(a, f_hz, rate_hz) * f_hz[None, :]).T
    w, _ = optimize.nnls(design, np.ones(f_hz.size))
    keep = w > 0
    a_kept, w_kept = a[keep], w[keep]
    a_kept.setflags(write=False)
    w_kept.setflags(write=False)
    return a_kept, w_kept


def density_squared(
    f_hz: Float64Array, density_at_1hz: Float64Array, corner_hz: Float64Array
) -> Float64Array:
    """Return the target one-sided PSD (channels, F) in units^2/Hz at frequencies ``f_hz`` (F,)."""
    e2 = np.asarray(density_at_1hz, dtype=np.float64)[:, None] ** 2
    fc = np.asarray(corner_hz, dtype=np.float64)[:, None]
    f = np.asarray(f_hz, dtype=np.float64)[None, :]
    return e2 * (1.0 + fc / f) / (1.0 + fc)


class ColoredNoise:
    """Continuous white + 1/f Gaussian noise on several channels at a fixed sample rate.

    Args:
        density_at_1hz: (channels,) amplitude density at 1 Hz, units/sqrt(Hz).
        corner_hz: (channels,) 1/f corner frequencies in Hz (0: white only).
        rate_hz: sample rate.
        rng: the generator every draw comes from.
    """

    def __init__(
        self,
        density_at_1hz: Float64Array,
        corner_hz: Float64Array,
        rate_hz: float,
        rng: np.random.Generator,
    ) -> None:
        e = np.asarray(density_at_1hz, dtype=np.float64).reshape(-1)
        fc = np.asarray(corner_hz, dtype=np.float64).reshape(-1)
        if e.shape != fc.shape:
            raise ConfigError(f"noise: {e.size} densities but {fc.size} corner frequencies.")
        if np.any(e < 0) or np.any(fc < 0) or not np.all(np.isfinite(e) & np.isfinite(fc)):
            raise ConfigError(f"noise: densities {e} and corners {fc} must be finite and >= 0.")
        if not rate_hz > 0:
            raise ConfigError(f"noise: rate_hz = {rate_hz} must be > 0.")
        self._rng = rng
        self._rate_hz = float(rate_hz)
        self._channels = e.size
        white_psd = e**2 / (1.0 + fc)
        self._white_sigma = np.sqrt(white_psd * rate_hz / 2.0)
        k_pink = e**2 * fc / (1.0 + fc)
        self._pink = bool(np.any(k_pink > 0))
        if self._pink:
            self._a, weights = bank_weights(float(rate_hz))
            self._b = np.sqrt(1.0 - self._a**2)
            self._pole_scale = np.sqrt(weights)  # (P,) sigma of each unit process per sqrt(K)
            self._pink_sigma = np.sqrt(k_pink)  # (channels,) sqrt(K)
            # Unit-variance states, drawn from the stationary distribution.
            self._state = rng.standard_normal((self._a.size, self._channels))

    @property
    def rate_hz(self) -> float:
        """Return the sample rate in Hz."""
        return self._rate_hz

    def generate(self, n: int) -> Float64Array:
        """Return the next ``n`` samples, shape (channels, n), continuing the record."""
        if n < 0:
            raise ConfigError(f"noise: cannot generate {n} samples; ask for n >= 0.")
        out = np.empty((n, self._channels))
        for start in range(0, n, CHUNK_SAMPLES):
            out[start : start + CHUNK_SAMPLES] = self._chunk(min(CHUNK_SAMPLES, n - start))
        return np.ascontiguousarray(out.T)

    def _chunk(self, n: int) -> Float64Array:
        c = self._channels
        if not self._pink:
            return self._rng.standard_normal((n, c)) * self._white_sigma
        # One draw per sample row (white, then each pole), so block splits do not matter.
        draws = self._rng.standard_normal((n, c * (1 + self._a.size)))
        white = draws[:, :c] * self._white_sigma
        drive = draws[:, c:].reshape(n, self._a.size, c)
        pink = np.zeros((n, c))
        for k, a in enumerate(self._a):
            zi = a * self._state[k][None, :]
            y, _ = signal.lfilter([self._b[k]], [1.0, -a], drive[:, k, :], axis=0, zi=zi)
            self._state[k] = y[-1]
            pink += self._pole_scale[k] * y
        return white + pink * self._pink_sigma

    def skip(self, n: int) -> None:
        """Advance the record by ``n`` samples without generating them (a gap, e.g. lost data)."""
        if n <= 0 or not self._pink:
            return
        decay = self._a ** float(n)
        fresh = self._rng.standard_normal(self._state.shape)
        self._state = decay[:, None] * self._state + np.sqrt(1.0 - decay**2)[:, None] * fresh

    def model_psd(self, f_hz: Float64Array) -> Float64Array:
        """Return the generator's exact one-sided PSD (channels, F) at ``f_hz`` (F,), units^2/Hz.

        This is the discrete bank's own spectrum (white plus the fitted AR(1) processes), to
        compare with the ideal ``density_squared``.
        """
        f = np.asarray(f_hz, dtype=np.float64)
        white = (2.0 / self._rate_hz) * self._white_sigma[:, None] ** 2 * np.ones_like(f)[None]
        if not self._pink:
            return white
        unit = (self._pole_scale[:, None] ** 2 * _unit_ar1_psd(self._a, f, self._rate_hz)).sum(0)
        return white + self._pink_sigma[:, None] ** 2 * unit[None, :]
