"""Tests of calibration.sweep: slopes, R^2, nonlinearity and linear range of a 0.125 Hz sweep."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError, NonFiniteError, ShapeError, SignalTooSmallError
from calibration.geometry import matrix_from_geometry
from calibration.sweep import SweepResult, analyze_sweep

RATE_HZ = 200.0
F_SWEEP_HZ = 0.125
SIGMA_V = 1e-4  # white output noise per sample, volts

# The paper's sensor (section 3.1): S_i and direction angles; row i of M is S_i n_i.
PAPER_M = matrix_from_geometry(
    [2034.9, 1956.0, 2407.0], [[178.2, 88.3, 90.5], [88.68, 178.3, 91.0], [90.3, 92.0, 2.02]]
)
OFFSET_V = np.array([0.012, -0.008, 0.020])


def sweep_record(
    amplitude_t: float, periods: float = 2.0, centre_t: float = 0.0, rate_hz: float = RATE_HZ
) -> np.ndarray:
    """Return the (N,) applied field of a 0.125 Hz sine sweep sampled at rate_hz."""
    t = np.arange(int(periods * rate_hz / F_SWEEP_HZ)) / rate_hz
    return centre_t + amplitude_t * np.sin(2 * np.pi * F_SWEEP_HZ * t)


def outputs(
    b: np.ndarray,
    axis: int,
    rng: np.random.Generator,
    sigma: float = SIGMA_V,
    rail_v: float | None = None,
) -> np.ndarray:
    """Return (3, N) outputs of the paper's sensor for the field b along one axis, clipped."""
    v = PAPER_M[:, axis : axis + 1] * b + OFFSET_V[:, None]
    if rail_v is not None:
        v = np.clip(v, -rail_v, rail_v)
    return v + rng.normal(0.0, sigma, v.shape)


def slope_sigma(b: np.ndarray, sigma: float = SIGMA_V) -> float:
    """Return the OLS 1-sigma of a slope: sigma / sqrt(sum (b - mean b)^2)."""
    return sigma / float(np.sqrt(np.sum((b - b.mean()) ** 2)))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_linear_sweep_recovers_signed_slopes_of_column_of_m(axis: int) -> None:
    rng = np.random.default_rng(100 + axis)
    b = sweep_record(50e-6)
    r = analyze_sweep(b, outputs(b, axis, rng), "xyz"[axis])
    # No saturation: the whole record is linear.
    assert not r.saturated and r.n_linear == b.size
    assert r.linear_range_t == pytest.approx((b.min(), b.max()))
    # Each slope within 5 OLS sigmas of column `axis` of M (including the negative ones).
    tol = 5 * slope_sigma(b)
    assert np.all(np.abs(r.slope_v_per_t - PAPER_M[:, axis]) < tol)
    assert r.sensitivity_v_per_t == pytest.approx(PAPER_M[axis, axis], abs=tol)
    assert np.sign(r.sensitivity_v_per_t) == np.sign(PAPER_M[axis, axis])
    # Intercept: the offsets, within 5 sigma of the mean (b averages to ~0 over whole periods).
    assert np.all(np.abs(r.intercept_v - OFFSET_V) < 5 * SIGMA_V / np.sqrt(b.size) * 1.5)
    # The noise estimate is the per-sample sigma, pooled from lines within the 25 inner bins
    # (the central half of the range): dof = n_inner - 2 * 25, relative sd 1 / sqrt(2 dof).
    dof = np.count_nonzero(np.abs(b) <= 0.5 * np.abs(b).max()) - 2 * 25
    np.testing.assert_allclose(r.noise_v, SIGMA_V, rtol=4 / np.sqrt(2 * dof))
    # R^2 = 1 - var(noise) / var(v); for the own output var(v) = (S b_rms)^2.
    var_v = PAPER_M[:, axis] ** 2 * np.var(b) + SIGMA_V**2
    np.testing.assert_allclose(1 - r.r_squared, SIGMA_V**2 / var_v, rtol=0.1)
    # Nonlinearity of pure noise: the largest of 50 bin means, each with sd sigma / sqrt(n_bin);
    # the fewest samples per bin of a sine sweep are in the central bins.
    counts = np.bincount(np.minimum(((b - b.min()) / np.ptp(b) * 50).astype(int), 49))
    noise_limit_v = 4.5 * SIGMA_V / np.sqrt(counts.min())
    full_scale = np.abs(r.slope_v_per_t) * np.ptp(b)
    assert np.all(r.nonlinearity_pct * full_scale / 100 < noise_limit_v)


def test_daq_quantisation_larger_than_the_sensor_noise() -> None:
    # A 16-bit DAQ on +/-10 V: LSB 305 uV, far above the 2 uV sensor noise per sample. The
    # cross-axis outputs then move by a few LSB only, a staircase with no noise to dither it.
    rng = np.random.default_rng(15)
    b = sweep_record(100e-6, rate_hz=1000.0)
    lsb = 20.0 / 2**16
    v = np.round(outputs(b, 0, rng, sigma=2e-6) / lsb) * lsb
    r = analyze_sweep(b, v, "x")
    assert not r.saturated
    # The noise floor is the quantisation noise LSB / sqrt(12).
    np.testing.assert_allclose(r.noise_v, lsb / np.sqrt(12), rtol=0.05)
    # Own output: many LSB per bin, the rounding error is white: 5 OLS sigmas.
    assert abs(r.slope_v_per_t[0] - PAPER_M[0, 0]) < 5 * slope_sigma(b, lsb / np.sqrt(12))
    # Cross outputs: the staircase stays within LSB/2 of the line, so the slope error is at most
    # (LSB/2) sum|b| / sum b^2 = (LSB/2) * 4 / (pi A) for a sine of amplitude A.
    bound = (lsb / 2) * 4 / (np.pi * 100e-6)
    assert np.all(np.abs(r.slope_v_per_t[1:] - PAPER_M[1:, 0]) < bound)


def test_reported_slope_sigma_matches_scatter() -> None:
    b = sweep_record(50e-6)
    slopes, sigmas = [], []
    for seed in range(120):
        r = analyze_sweep(b, outputs(b, 0, np.random.default_rng(seed)), "x")
        slopes.append(r.slope_v_per_t)
        sigmas.append(r.slope_sigma_v_per_t)
    scatter = np.std(np.array(slopes), axis=0, ddof=1)
    reported = np.mean(np.array(sigmas), axis=0)
    # 120 repeats: the sample sd is known to 1/sqrt(2 * 119) = 6.5 %; 25 % is ~4 sigma.
    np.testing.assert_allclose(scatter, reported, rtol=0.25)
    np.testing.assert_allclose(reported, slope_sigma(b), rtol=0.05)


def test_hard_saturation_limits_the_linear_range_to_the_rails() -> None:
    rng = np.random.default_rng(5)
    b = sweep_record(100e-6)
    rail = 0.12  # output 1 saturates where |M11 b + o1| reaches 0.12 V
    v = outputs(b, 0, rng, rail_v=rail)
    r = analyze_sweep(b, v, "x")
    m11 = PAPER_M[0, 0]  # negative: +b drives output 1 towards -rail
    b_neg_knee = (rail - OFFSET_V[0]) / m11  # where it hits +rail
    b_pos_knee = (-rail - OFFSET_V[0]) / m11
    width = r.range_resolution_t
    assert width == pytest.approx(np.ptp(b) / r.n_bins)  # no zoom: the range is wide
    assert r.saturated
    lo, hi = r.linear_range_t
    # Each end lies within one bin of its knee: the bin holding the knee is kept only while its
    # mean stays within 5 sigma of the line, and the bin beyond it is dropped.
    assert b_neg_knee - width <= lo <= b_neg_knee + width
    assert b_pos_knee - width <= hi <= b_pos_knee + width
    # The offset makes the knees asymmetric and the rule keeps each side separately.
    assert b_pos_knee + b_neg_knee != pytest.approx(0.0, abs=width)
    assert (hi + lo) == pytest.approx(b_pos_knee + b_neg_knee, abs=2 * width)
    b_in = b[(b >= lo) & (b <= hi)]
    assert abs(r.slope_v_per_t[0] - m11) < 5 * slope_sigma(b_in)


def test_soft_saturation_range_ends_where_the_curve_leaves_the_line() -> None:
    # tanh compression: v = V_s tanh(M b / V_s); deviation grows as (M b)^3 / (3 V_s^2).
    rng = np.random.default_rng(6)
    b = sweep_record(100e-6)
    v_s = 0.25
    clean = v_s * np.tanh(PAPER_M[:, :1] * b / v_s) + OFFSET_V[:, None]
    r = analyze_sweep(b, clean + rng.normal(0, SIGMA_V, clean.shape), "x")
    assert r.saturated
    lo, hi = r.linear_range_t
    inside = (b >= lo) & (b <= hi)
    # Inside the range the noise-free curve stays within k sigma of the fitted line (plus the
    # bin-mean noise margin) ...
    line = r.slope_v_per_t[0] * b + r.intercept_v[0]
    dev = np.abs(clean[0] - line)
    assert dev[inside].max() < (r.k_sigma + 1) * SIGMA_V
    # ... and it does not stop early: 3 bins further out the curve has left the line clearly.
    width = np.ptp(b) / r.n_bins
    outside = (b > hi + 3 * width) | (b < lo - 3 * width)
    assert outside.any() and dev[outside].min() > r.k_sigma * SIGMA_V


def test_nonlinearity_of_a_cubic_response_matches_the_noise_free_curve() -> None:
    rng = np.random.default_rng(8)
    # 1 kHz so that the bin means average ~200 samples and the cubic stands out of their noise.
    b = sweep_record(60e-6, rate_hz=1000.0)
    s = PAPER_M[0, 0]
    # V/T^3: c3 B^3 = 0.43 mV at 60 uT, so the curve leaves the inner-half line by < 5 sigma
    c3 = 2.0e9
    clean = s * b + c3 * b**3 + OFFSET_V[0]
    v = np.vstack([clean, PAPER_M[1, 0] * b, PAPER_M[2, 0] * b]) + rng.normal(
        0, SIGMA_V, (3, b.size)
    )
    r = analyze_sweep(b, v, "x")
    assert not r.saturated
    # Noise-free reference: fit the same line to the clean curve, take the bin means.
    slope, icpt = np.polyfit(b, clean, 1)
    idx = np.minimum(((b - b.min()) / np.ptp(b) * r.n_bins).astype(int), r.n_bins - 1)
    res = clean - (slope * b + icpt)
    means = np.bincount(idx, weights=res) / np.bincount(idx)
    expected_pct = 100 * np.abs(means).max() / (abs(slope) * np.ptp(b))
    counts = np.bincount(idx)
    noise_pct = 100 * 4.5 * SIGMA_V / np.sqrt(counts.min()) / (abs(slope) * np.ptp(b))
    assert abs(r.nonlinearity_pct[0] - expected_pct) < noise_pct
    assert expected_pct > 3 * noise_pct  # the cubic is really seen, not just the noise


def test_sweep_that_never_leaves_the_noise_is_rejected() -> None:
    rng = np.random.default_rng(9)
    b = sweep_record(50e-6)
    with pytest.raises(SignalTooSmallError, match="never leaves the noise"):
        analyze_sweep(b, rng.normal(0.0, SIGMA_V, (3, b.size)) + OFFSET_V[:, None], "x")
    # A swing of 2 sigma over the whole sweep is still inside the noise.
    tiny = sweep_record(2 * SIGMA_V / abs(PAPER_M[0, 0]) / 2)
    with pytest.raises(SignalTooSmallError, match=r"output \d"):
        analyze_sweep(tiny, outputs(tiny, 0, rng), "x")
    with pytest.raises(SignalTooSmallError, match="constant"):
        analyze_sweep(np.full(b.size, 1e-6), outputs(b, 0, rng), "x")


def test_mostly_saturated_sweep_has_too_few_linear_points() -> None:
    rng = np.random.default_rng(10)
    b = sweep_record(100e-6)
    # Output 1 reaches its rails at |b| = 0.5 uT: 0.3 % of the samples of a 100 uT sine, and
    # both knees inside the bin that holds zero field.
    rail = abs(PAPER_M[0, 0]) * 0.5e-6
    v = outputs(b, 0, rng)
    v[0] = np.clip(v[0] - OFFSET_V[0], -rail, rail) + OFFSET_V[0]
    with pytest.raises(ShapeError, match="saturated"):
        analyze_sweep(b, v, "x")
    # Knees at 2.5 bins from zero: a few bins stay, and their slope is the true one.
    rail = abs(PAPER_M[0, 0]) * 10e-6
    v[0] = np.clip(outputs(b, 0, rng)[0] - OFFSET_V[0], -rail, rail) + OFFSET_V[0]
    r = analyze_sweep(b, v, "x")
    assert -10e-6 <= r.linear_range_t[0] < 0 < r.linear_range_t[1] <= 10e-6
    b_in = b[(b >= r.linear_range_t[0]) & (b <= r.linear_range_t[1])]
    assert abs(r.slope_v_per_t[0] - PAPER_M[0, 0]) < 5 * slope_sigma(b_in)


def test_one_sided_sweep_finds_the_linear_range_next_to_zero() -> None:
    # Half a period, 0 .. 100 uT: the linear part is next to zero, the rest a plateau at the rail
    # (a flat line that would fit well if the search started from the middle of the range).
    rng = np.random.default_rng(13)
    b = sweep_record(100e-6, periods=0.5)
    rail = 0.016
    r = analyze_sweep(b, outputs(b, 0, rng, rail_v=rail), "x")
    knee = (-rail - OFFSET_V[0]) / PAPER_M[0, 0]
    width = r.range_resolution_t
    # The linear part covers 7 of 50 bins, so the search zoomed in on it with finer bins.
    assert width < np.ptp(b) / r.n_bins
    assert r.saturated
    assert r.linear_range_t[0] == pytest.approx(b.min())
    assert knee - width <= r.linear_range_t[1] <= knee + width
    b_in = b[b <= r.linear_range_t[1]]
    assert abs(r.slope_v_per_t[0] - PAPER_M[0, 0]) < 5 * slope_sigma(b_in)


def test_own_output_on_a_rail_is_rejected_even_if_others_respond() -> None:
    rng = np.random.default_rng(14)
    b = sweep_record(50e-6)
    v = outputs(b, 0, rng)
    v[0] = 9.99 + rng.normal(0.0, SIGMA_V, b.size)  # output 1 stuck at the +10 V rail
    with pytest.raises(SignalTooSmallError, match="output 1"):
        analyze_sweep(b, v, "x")


def test_bad_input_raises_typed_errors() -> None:
    rng = np.random.default_rng(11)
    b = sweep_record(50e-6)
    v = outputs(b, 0, rng)
    with pytest.raises(CalibrationError, match="axis"):
        analyze_sweep(b, v, "w")  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="column"):
        analyze_sweep(b[:-1], v, "x")
    with pytest.raises(ShapeError, match="transposed"):
        analyze_sweep(b, v.T, "x")
    with pytest.raises(ShapeError, match="at least 20"):
        analyze_sweep(b[:10], v[:, :10], "x")
    bad = v.copy()
    bad[1, 17] = np.nan
    with pytest.raises(NonFiniteError, match="output 2"):
        analyze_sweep(b, bad, "x")
    with pytest.raises(CalibrationError, match="k_sigma"):
        analyze_sweep(b, v, "x", k_sigma=0.0)


def test_result_round_trips_through_json() -> None:
    rng = np.random.default_rng(12)
    b = sweep_record(100e-6)
    r = analyze_sweep(b, outputs(b, 1, rng, rail_v=0.15), "y")
    back = SweepResult.from_json(r.to_json())
    assert back == r
    assert back.to_dict()["schema"] == "fluxcal.sweep/1"
    assert back.axis_index == 1 and back.sensitivity_v_per_t == r.slope_v_per_t[1]
    assert isinstance(back.linear_range_t, tuple) and back.saturated
