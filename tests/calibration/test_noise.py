"""Tests of calibration.noise: Welch densities of white and 1/f noise, their uncertainty, errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from calibration.errors import CalibrationError, NonFiniteError, ShapeError
from calibration.noise import NoiseResult, noise_density, welch_n_eff

# The paper's figures (section 3.1): densities at 1 Hz and the effective sensitivities.
DENSITY_T = np.array([36e-12, 52.5e-12, 43.2e-12])
SENS_V_PER_T = np.array([2034.9, -1956.0, 2407.0])  # one sign flipped: only |S| matters
RATE_HZ = 40.0


def white(rng: np.random.Generator, seconds: float, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Return (3, N) volts of white noise whose field density is DENSITY_T.

    A one-sided density d (T/sqrt(Hz)) sampled at fs has per-sample sd d * sqrt(fs / 2).
    """
    n = int(seconds * rate_hz)
    sd = DENSITY_T * np.abs(SENS_V_PER_T) * np.sqrt(rate_hz / 2)
    return sd[:, None] * rng.standard_normal((3, n))


def pink(rng: np.random.Generator, seconds: float, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Return (3, N) volts of 1/f noise: PSD(f) = (DENSITY_T * |S|)^2 * (1 Hz / f).

    Shaped in the frequency domain: for a periodic record of N samples, rfft bin k has
    E|X_k|^2 = PSD(f_k) * fs * N / 2, split equally between real and imaginary parts.
    """
    n = int(seconds * rate_hz)
    f = np.fft.rfftfreq(n, 1 / rate_hz)
    psd = np.zeros((3, f.size))
    psd[:, 1:] = (DENSITY_T * np.abs(SENS_V_PER_T))[:, None] ** 2 / f[1:]
    scale = np.sqrt(psd * rate_hz * n / 4)
    spec = scale * (rng.standard_normal(psd.shape) + 1j * rng.standard_normal(psd.shape))
    spec[:, -1] = spec[:, -1].real * np.sqrt(2) if n % 2 == 0 else spec[:, -1]
    return np.fft.irfft(spec, n=n, axis=1)


def psd_ratio_bounds(n_eff: float, tail: float = 1e-5) -> tuple[float, float]:
    """Return the (tail, 1 - tail) quantiles of P_hat / P, chi-squared with 2 n_eff dof.

    Welch's approximation; the noise module derives n_eff from the number of averages.
    """
    nu = 2 * n_eff
    return float(chi2.ppf(tail, nu) / nu), float(chi2.ppf(1 - tail, nu) / nu)


def test_white_noise_density_at_three_frequencies() -> None:
    rng = np.random.default_rng(1)
    r = noise_density(white(rng, 120.0), RATE_HZ, SENS_V_PER_T)
    for at in (r.at_0p1hz, r.at_1hz, r.at_10hz):
        assert at.available and at.density_t_per_rthz is not None and at.relative_sigma
        # Tolerance: the chi-squared quantiles of the PSD estimate for its n_eff averages.
        low, high = psd_ratio_bounds(at.n_eff or 0)
        ratio = (at.density_t_per_rthz / DENSITY_T) ** 2
        assert np.all((low < ratio) & (ratio < high)), (at.frequency_hz, ratio)
    # The default resolution (0.1 Hz) puts three bins in 0.9-1.1 Hz; 120 s give 23 segments.
    assert r.at_1hz.n_bins == 3 and r.at_1hz.n_averages == 23
    assert r.resolution_hz == pytest.approx(0.1) and r.n_averages == 23
    # 0.1 Hz needs 100 s segments (bin spacing 0.01 Hz): one segment in 120 s.
    assert r.at_0p1hz.segment_s == pytest.approx(100.0) and r.at_0p1hz.n_averages == 1
    np.testing.assert_allclose(r.density_t_per_rthz_at_1hz, r.at_1hz.density_t_per_rthz)


def test_whole_spectrum_of_white_noise_is_flat_at_the_density() -> None:
    rng = np.random.default_rng(2)
    r = noise_density(white(rng, 120.0), RATE_HZ, SENS_V_PER_T)
    assert r.frequency_hz[0] == pytest.approx(r.resolution_hz)
    assert r.frequency_hz[-1] == pytest.approx(RATE_HZ / 2)
    # Mean PSD over the bins from 1 Hz to 0.9 Nyquist: ~170 bins, each with relative PSD sd
    # 2 * relative_sigma; neighbouring Hann bins are correlated, so allow 1/sqrt(bins / 2).
    band = (r.frequency_hz >= 1.0) & (r.frequency_hz <= 0.9 * RATE_HZ / 2)
    mean_psd = np.mean(r.density_t_per_rthz[:, band] ** 2, axis=1)
    tol = 4 * 2 * r.relative_sigma / np.sqrt(band.sum() / 2)
    assert np.all(np.abs(mean_psd / DENSITY_T**2 - 1) < tol)


def test_one_over_f_noise_follows_f_to_the_minus_half() -> None:
    rng = np.random.default_rng(3)
    r = noise_density(pink(rng, 240.0), RATE_HZ, SENS_V_PER_T)
    for at in (r.at_0p1hz, r.at_1hz, r.at_10hz):
        assert at.density_t_per_rthz is not None and at.relative_sigma
        # PSD ~ 1/f; the mean of 1/f over three bins at 0.9, 1, 1.1 f is 0.67 % above 1/f,
        # and less for more bins: widen the chi-squared quantiles by that.
        low, high = psd_ratio_bounds(at.n_eff or 0)
        ratio = (at.density_t_per_rthz / DENSITY_T) ** 2 * at.frequency_hz
        assert np.all((low < ratio) & (ratio < high * 1.0067)), (at.frequency_hz, ratio)
    assert r.at_0p1hz.n_averages == 3  # 240 s of 100 s segments at 50 % overlap


def test_reported_uncertainty_matches_the_scatter() -> None:
    estimates, sigmas = [], []
    for seed in range(150):
        r = noise_density(white(np.random.default_rng(100 + seed), 60.0), RATE_HZ, SENS_V_PER_T)
        estimates.append(
            [r.at_1hz.density_t_per_rthz / DENSITY_T, r.at_10hz.density_t_per_rthz / DENSITY_T]
        )
        sigmas.append([r.at_1hz.relative_sigma, r.at_10hz.relative_sigma])
    scatter = np.std(np.array(estimates), axis=(0, 2), ddof=1)
    reported = np.array(sigmas)[0]
    # 150 seeds x 3 outputs = 450 estimates: the sample sd is known to 1/sqrt(2 * 449) = 3.3 %;
    # 20 % is ~6 sigma of that, room for the chi-squared approximation itself.
    np.testing.assert_allclose(scatter, reported, rtol=0.2)


def test_effective_number_of_averages_matches_the_closed_forms() -> None:
    # One segment, one bin: a single periodogram value, n_eff = 1.
    assert welch_n_eff(1000, 1, 1) == pytest.approx(1.0)
    # K segments, Hann, 50 % overlap: rho(1) = (sum w[n] w[n + L/2] / sum w^2)^2 = (1/6)^2, so
    # n_eff = K^2 / (K + 2 (K - 1) / 36).
    k = 23
    assert welch_n_eff(1000, k, 1) == pytest.approx(k**2 / (k + 2 * (k - 1) / 36), rel=1e-3)
    # One segment, three adjacent bins: Hann bin correlations rho(d=1) = (2/3)^2, rho(2) = (1/6)^2
    # so n_eff = 9 / (3 + 2 * 2 * 4/9 + 2 * 1/36).
    assert welch_n_eff(1000, 1, 3) == pytest.approx(9 / (3 + 16 / 9 + 2 / 36), rel=1e-3)


def test_sensitivity_sign_is_ignored_and_volts_scale_to_tesla() -> None:
    v = white(np.random.default_rng(4), 30.0)
    a = noise_density(v, RATE_HZ, SENS_V_PER_T)
    b = noise_density(v, RATE_HZ, np.abs(SENS_V_PER_T) * 2)
    np.testing.assert_allclose(b.density_t_per_rthz, a.density_t_per_rthz / 2, rtol=1e-12)
    np.testing.assert_allclose(a.sensitivity_v_per_t, np.abs(SENS_V_PER_T))


def test_unavailable_figures_say_why() -> None:
    rng = np.random.default_rng(5)
    r = noise_density(white(rng, 30.0, rate_hz=20.0), 20.0, SENS_V_PER_T)
    assert not r.at_0p1hz.available and r.at_0p1hz.density_t_per_rthz is None
    assert "100 s" in str(r.at_0p1hz.reason) and "30 s" in str(r.at_0p1hz.reason)
    assert not r.at_10hz.available and "Nyquist" in str(r.at_10hz.reason)
    assert r.at_1hz.available and r.at_1hz.reason is None


def test_bad_records_raise_typed_errors() -> None:
    rng = np.random.default_rng(6)
    v = white(rng, 30.0)
    with pytest.raises(ShapeError, match=r"record at least 10 s"):
        noise_density(v[:, : int(5 * RATE_HZ)], RATE_HZ, SENS_V_PER_T)
    with pytest.raises(ShapeError, match=r"record at least 50 s"):
        noise_density(v, RATE_HZ, SENS_V_PER_T, resolution_hz=0.02)
    bad = v.copy()
    bad[2, 5] = np.inf
    with pytest.raises(NonFiniteError, match="output 3"):
        noise_density(bad, RATE_HZ, SENS_V_PER_T)
    t = np.arange(v.shape[1]) / RATE_HZ
    t[200:] += 1 / RATE_HZ  # one lost sample
    with pytest.raises(CalibrationError, match=r"not uniformly sampled.*sample 200"):
        noise_density(v, RATE_HZ, SENS_V_PER_T, times_s=t)
    # Rounded timestamps (1 us) are fine.
    noise_density(v, RATE_HZ, SENS_V_PER_T, times_s=np.round(np.arange(v.shape[1]) / RATE_HZ, 6))
    with pytest.raises(CalibrationError, match="Nyquist"):
        noise_density(v, 2.0, SENS_V_PER_T, resolution_hz=0.1)
    with pytest.raises(CalibrationError, match="output"):
        noise_density(v, RATE_HZ, [2000.0, 0.0, 2000.0])
    with pytest.raises(ShapeError, match="transposed"):
        noise_density(v.T, RATE_HZ, SENS_V_PER_T)
    with pytest.raises(CalibrationError, match="rate_hz"):
        noise_density(v, 0.0, SENS_V_PER_T)
    with pytest.raises(CalibrationError, match="resolution_hz"):
        noise_density(v, RATE_HZ, SENS_V_PER_T, resolution_hz=RATE_HZ)
    with pytest.raises(CalibrationError, match="detrend"):
        noise_density(v, RATE_HZ, SENS_V_PER_T, detrend="none")  # type: ignore[arg-type]


def test_result_round_trips_through_json() -> None:
    r = noise_density(white(np.random.default_rng(7), 30.0, rate_hz=20.0), 20.0, SENS_V_PER_T)
    back = NoiseResult.from_json(r.to_json())
    assert back == r
    assert back.to_dict()["schema"] == "fluxcal.noise/1"
    assert back.at_0p1hz.density_t_per_rthz is None and back.at_0p1hz.reason
    assert back.at_1hz.band_hz == pytest.approx((0.9, 1.1))
