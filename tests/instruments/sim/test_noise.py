"""The streaming noise generator: the 1/f bank's spectrum, continuity and stationarity.

The Welch test of the spectrum the bench actually delivers is in test_bench.py; here are the
generator's own properties, which hold exactly or with a tolerance derived below.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from instruments.errors import ConfigError
from instruments.sim import noise
from instruments.sim.noise import ColoredNoise, bank_weights, density_squared


@pytest.mark.parametrize("rate_hz", [20.0, 1000.0, 50_000.0])
def test_bank_spectrum_matches_the_target_within_the_documented_ripple(rate_hz: float) -> None:
    e, fc = np.array([1.0]), np.array([1e6])  # almost pure 1/f: the bank alone is tested
    gen = ColoredNoise(e, fc, rate_hz, np.random.default_rng(0))
    f_mid = np.logspace(math.log10(10 * noise.F_MIN_HZ), math.log10(rate_hz / 20), 3000)
    ratio = gen.model_psd(f_mid)[0] / density_squared(f_mid, e, fc)[0]
    assert np.max(np.abs(ratio - 1)) < 3e-4  # the module documents 0.03 %
    f_high = np.linspace(rate_hz / 20, rate_hz / 4, 500)
    ratio = gen.model_psd(f_high)[0] / density_squared(f_high, e, fc)[0]
    assert np.max(np.abs(ratio - 1)) < 2e-3  # and 0.2 % up to fs / 4


def test_white_only_noise_has_the_exact_variance_and_no_bank() -> None:
    gen = ColoredNoise(np.array([2e-12]), np.array([0.0]), 1000.0, np.random.default_rng(0))
    f = np.array([0.01, 1.0, 400.0])
    np.testing.assert_allclose(gen.model_psd(f)[0], (2e-12) ** 2, rtol=1e-12)


def test_record_does_not_depend_on_how_it_is_split_into_blocks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(noise, "CHUNK_SAMPLES", 250)  # cross chunk boundaries too
    args = (np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 5.0]), 100.0)
    whole = ColoredNoise(*args, np.random.default_rng(42)).generate(2000)
    split = ColoredNoise(*args, np.random.default_rng(42))
    parts = [split.generate(n) for n in (1, 249, 250, 500, 1000)]
    np.testing.assert_array_equal(np.hstack(parts), whole)
    assert whole.shape == (3, 2000)


def test_noise_is_stationary_from_the_first_sample_and_after_a_gap() -> None:
    # 4000 independent channels, e = 1, fc = 2 Hz at 100 Hz: the variance across channels of
    # one sample estimates the process variance with relative standard deviation
    # sqrt(2 / 4000) = 2.2 % (Gaussian); 4 sigma = 9 %. A generator started at zero state would
    # miss most of the 1/f variance (which sits in the slow poles) and fail by far more.
    channels, rate_hz, fc = 4000, 100.0, 2.0
    a, w = bank_weights(rate_hz)
    k_pink = fc / (1 + fc)
    white_var = (1 / (1 + fc)) * rate_hz / 2
    expected = white_var + k_pink * float(np.sum(w))
    assert k_pink * np.sum(w) > 0.05 * expected  # the 1/f part matters in this check
    gen = ColoredNoise(np.ones(channels), np.full(channels, fc), rate_hz, np.random.default_rng(3))
    first = gen.generate(1)[:, 0]
    assert np.var(first) == pytest.approx(expected, rel=0.09)
    gen.skip(10_000_000)
    after_gap = gen.generate(1)[:, 0]
    assert np.var(after_gap) == pytest.approx(expected, rel=0.09)
    assert a.size == w.size > 10


@pytest.mark.parametrize(
    ("e", "fc", "rate"),
    [([-1.0], [0.0], 10.0), ([1.0], [-1.0], 10.0), ([1.0], [0.0], 0.0), ([1.0, 1.0], [0.0], 1.0)],
)
def test_bad_noise_parameters_are_refused(e: list[float], fc: list[float], rate: float) -> None:
    with pytest.raises(ConfigError, match="noise"):
        ColoredNoise(np.array(e), np.array(fc), rate, np.random.default_rng(0))
