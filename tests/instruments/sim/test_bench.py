"""The virtual bench's physics, each effect checked against the scenario's numbers.

Tolerances on averages come from the scenario's noise: a sample's output noise on axis i has
variance ``(S_i e_i)^2 fs / 2`` (white sensor noise, one-sided density over 0 .. fs/2) plus the
DAQ's ``input_noise_v^2``; the mean of N independent samples has standard deviation that over
sqrt(N). Quantization with step q adds a bias that the noise does not fully dither away: for
Gaussian noise of rms s the mean's bias is bounded by (q / pi) sum_k exp(-2 pi^2 k^2 s^2 / q^2)
/ k (the Fourier series of the rounding error), which ``_mean_tolerance_v`` adds in.
"""

from __future__ import annotations

import itertools
import math
import threading
import time

import numpy as np
import numpy.typing as npt
import pytest
from scipy import signal

from instruments.errors import (
    CoilLimitError,
    ConfigError,
    DaqError,
    DaqOverflowError,
    DaqTimeoutError,
)
from instruments.sim import Scenario, SimClock, VirtualBench
from instruments.sim.bench import (
    NI_RANGES_V,
    choose_range_v,
    quantum_v,
    rotation,
    saturate_t,
)
from tests.instruments.sim.helpers import noiseless, scenario_with

Float64Array = npt.NDArray[np.float64]

IDEAL_SENSOR = {
    "sensitivity_v_per_t": (2000.0, 2000.0, 2000.0),
    "direction_deg": ((0.0, 90.0, 90.0), (90.0, 0.0, 90.0), (90.0, 90.0, 0.0)),
}


def _mean_tolerance_v(sc: Scenario, n: int, sigmas: float = 5.0) -> Float64Array:
    """Return the (3,) bound on |mean of n samples - truth| for a white-noise scenario."""
    s = np.asarray(sc.sensor.sensitivity_v_per_t)
    e = np.asarray(sc.sensor.noise_t_per_rthz)
    assert not any(sc.sensor.noise_corner_hz), "the formula holds for white noise only"
    rms_v = np.sqrt((s * e) ** 2 * sc.daq.rate_hz / 2 + sc.daq.input_noise_v**2)
    assert isinstance(sc.daq.range_v, float)
    q = quantum_v(sc.daq.range_v, sc.daq.bits)
    bias_v = np.zeros(3)
    if q > 0:
        k = np.arange(1, 50)[:, None]
        bias_v = (q / math.pi) * np.sum(np.exp(-2 * math.pi**2 * k**2 * rms_v**2 / q**2) / k, 0)
    return sigmas * rms_v / math.sqrt(n) + bias_v


def _settled_mean(bench: VirtualBench, n: int) -> Float64Array:
    """Skip 2 settle_s of samples (a step settles to 1 ppm in settle_s, 1e-12 in twice that),
    then return the mean of the next n samples."""
    rate = bench.rate_hz
    bench.acquire(math.ceil(2 * bench.scenario.coil.settle_s * rate) + 1)
    return bench.acquire(n).data_v.mean(axis=1)


# -- noise spectrum ----------------------------------------------------------------------------


def test_noise_spectrum_density_at_1hz_and_1f_slope_match_the_scenario() -> None:
    e_t = (36e-12, 52.5e-12, 43.2e-12)
    fc_hz = (0.0, 1.0, 5.0)
    rate_hz, n, nperseg = 20.0, 2**18, 2048
    sc = scenario_with(
        sensor={**IDEAL_SENSOR, "noise_t_per_rthz": e_t, "noise_corner_hz": fc_hz},
        daq={"rate_hz": rate_hz, "bits": 0, "input_noise_v": 0.0},
    )
    bench = VirtualBench(sc)
    bench.start_acquisition()
    noise_t = bench.acquire(n).data_v / np.asarray(sc.sensor.sensitivity_v_per_t)[:, None]
    f, psd = signal.welch(noise_t, fs=rate_hz, nperseg=nperseg)  # Hann, 50 % overlap
    target = np.asarray(e_t)[:, None] ** 2 * (1 + np.asarray(fc_hz)[:, None] / f[None, 1:])
    target /= 1 + np.asarray(fc_hz)[:, None]

    # Derivation of the tolerances. Each Welch bin averages K = (n - nperseg) / (nperseg / 2) + 1
    # = 255 Hann-windowed periodograms; with 50 % overlap the variance of that average is
    # 1.06 / K times its mean squared (Welch 1967: adjacent Hann segments correlate by
    # rho^2 = 0.028 -> 1 + 2 rho^2). Hann also correlates adjacent bins (equivalent noise
    # bandwidth 1.5 bins), so B bins are counted as B / 2 independent ones (conservative).
    k_avg = (n - nperseg) // (nperseg // 2) + 1
    var_bin = 1.06 / k_avg

    # Density at 1 Hz: mean of psd / target over 0.8 .. 1.25 Hz (B = 47 bins).
    band = (f[1:] >= 0.8) & (f[1:] <= 1.25)
    ratio = (psd[:, 1:][:, band] / target[:, band]).mean(axis=1)
    sigma_ratio = math.sqrt(var_bin / (band.sum() / 2))  # 1.3 %
    np.testing.assert_array_less(np.abs(ratio - 1), 4 * sigma_ratio)
    density_1hz = np.sqrt(ratio) * np.asarray(e_t)
    np.testing.assert_allclose(density_1hz, e_t, rtol=2 * sigma_ratio)

    # 1/f slope: least-squares slope of ln psd against ln f over 0.08 .. 0.8 Hz, compared with
    # the same fit to the target (whose local slope there is -fc/(f + fc)). The ln of a Welch bin
    # has variance var_bin, so the slope's standard error is sqrt(var_bin / (Sxx / 2)).
    fit = (f[1:] >= 0.08) & (f[1:] <= 0.8)
    x = np.log(f[1:][fit])
    sxx = float(np.sum((x - x.mean()) ** 2))
    sigma_slope = math.sqrt(var_bin / (sxx / 2))  # 0.018
    for axis in range(3):
        measured = np.polyfit(x, np.log(psd[axis, 1:][fit]), 1)[0]
        expected = np.polyfit(x, np.log(target[axis, fit]), 1)[0]
        assert abs(measured - expected) < 4 * sigma_slope, (axis, measured, expected)
    # The corners really shape the spectrum: white stays flat, fc = 5 Hz is nearly 1/f.
    assert abs(np.polyfit(x, np.log(target[0, fit]), 1)[0]) < 1e-12
    assert np.polyfit(x, np.log(target[2, fit]), 1)[0] < -0.9


# -- sensor: offsets, saturation ---------------------------------------------------------------


def test_offsets_appear_at_zero_field() -> None:
    offset_v = (1.5e-3, -2.5e-3, 0.25e-3)
    sc = scenario_with(
        sensor={"offset_v": offset_v}, environment={"earth_field_t": (0.0, 0.0, 0.0)}
    )
    bench = VirtualBench(sc)
    bench.start_acquisition()
    n = 4000
    mean = bench.acquire(n).data_v.mean(axis=1)
    np.testing.assert_array_less(np.abs(mean - offset_v), _mean_tolerance_v(sc, n))


def test_saturation_is_linear_inside_the_range_and_smooth_beyond() -> None:
    linear_t, knee_t = 200e-6, 50e-6  # knee = SATURATION_KNEE_FRACTION (0.25) * range
    sc = noiseless(
        sensor={**IDEAL_SENSOR, "linear_range_t": linear_t, "offset_v": (0.01, 0.0, 0.0)},
        coil={"constant_t_per_a": (3e-4, 3e-4, 3e-4)},
        daq={"range_v": 1.0},
    )
    bench = VirtualBench(sc)
    for axis in range(3):
        bench.set_output(axis, True)
    bench.start_acquisition()
    for current_a in (0.5, 0.6, 2 / 3, 0.8, 1.0, -1.0):
        bench.set_coil_currents([current_a, 0.0, 0.0])
        v = _settled_mean(bench, 10)[0]
        b_t = 3e-4 * current_a
        if abs(b_t) <= linear_t:
            expected_t = b_t
        else:
            expected_t = math.copysign(
                linear_t + knee_t * math.tanh((abs(b_t) - linear_t) / knee_t), b_t
            )
        assert v == pytest.approx(2000.0 * expected_t + 0.01, rel=1e-9, abs=1e-12), current_a
        assert abs(v - 0.01) < 2000.0 * (linear_t + knee_t)
    # The curve's value and slope are continuous at the edge of the linear range.
    edge = np.array([linear_t - 1e-12, linear_t + 1e-12])
    out = saturate_t(edge, linear_t)
    assert (out[1] - out[0]) / 2e-12 == pytest.approx(1.0, rel=1e-3)


def test_sensor_saturation_fault_pins_the_output() -> None:
    sc = noiseless(sensor={"offset_v": (0.01, -0.02, 0.0)}, daq={"range_v": 1.0})
    bench = VirtualBench(sc)
    bench.start_acquisition()
    normal = bench.acquire(5).data_v
    bench.inject_fault("sensor-saturation")
    assert bench.faults == ["sensor-saturation"]
    pinned = bench.acquire(5).data_v
    level_v = np.asarray(sc.sensor.sensitivity_v_per_t) * 250e-6 + np.asarray(sc.sensor.offset_v)
    np.testing.assert_allclose(pinned, np.repeat(level_v[:, None], 5, axis=1), rtol=1e-12)
    bench.clear_fault("sensor-saturation")
    np.testing.assert_allclose(bench.acquire(5).data_v, normal, rtol=1e-12, atol=1e-15)


# -- DAQ: quantization, clipping, input noise, range ------------------------------------------


def test_quantization_step_is_two_range_over_two_to_the_bits() -> None:
    sc = Scenario()  # 16 bits over +/- 0.5 V
    bench = VirtualBench(sc)
    bench.start_acquisition()
    v = bench.acquire(2000).data_v
    q = 2 * 0.5 / 2**16
    assert quantum_v(0.5, 16) == q
    codes = v / q
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-9)
    # The noise (4.4 uV rms against q = 15.3 uV) spans a few codes, all multiples of q.
    steps = np.diff(np.unique(v[0]))
    assert steps.size >= 1
    np.testing.assert_allclose(steps / q, np.round(steps / q), atol=1e-9)
    assert np.min(steps) == pytest.approx(q, rel=1e-9)


@pytest.mark.parametrize("bits", [16, 0])
def test_clipping_at_the_input_range(bits: int) -> None:
    sc = noiseless(sensor=IDEAL_SENSOR, daq={"range_v": 0.1, "bits": bits})
    bench = VirtualBench(sc)
    for axis in range(3):
        bench.set_output(axis, True)
    bench.set_coil_currents([1.0, -1.0, 0.02])  # 0.2 V, -0.2 V, 4 mV
    bench.start_acquisition()
    v = _settled_mean(bench, 10)
    q = quantum_v(0.1, bits)
    top = 0.1 - q  # the largest code is 2^(bits-1) - 1 steps
    assert v[0] == pytest.approx(top, rel=1e-12)
    assert v[1] == pytest.approx(-0.1, rel=1e-12)
    expected_z = 0.004 if bits == 0 else round(0.004 / q) * q
    assert v[2] == pytest.approx(expected_z, rel=1e-9)


def test_daq_input_noise_has_its_rms() -> None:
    sc = noiseless(daq={"input_noise_v": 4e-6}, environment={"earth_field_t": (0.0, 0.0, 0.0)})
    bench = VirtualBench(sc)
    bench.start_acquisition()
    n = 20000
    rms = bench.acquire(n).data_v.std(axis=1)
    # The sample standard deviation of n Gaussian samples has relative sd 1 / sqrt(2 n) = 0.5 %.
    np.testing.assert_allclose(rms, 4e-6, rtol=4 / math.sqrt(2 * n))


def test_auto_range_picks_the_smallest_ni_range_that_holds_the_signal() -> None:
    assert [choose_range_v(v) for v in (0.0, 0.1, 0.1001, 0.45, 3.0, 12.0)] == [
        0.1,
        0.1,
        0.2,
        0.5,
        5.0,
        10.0,
    ]
    paper = VirtualBench(scenario_with(daq={"range_v": "auto"}))
    # The paper's sensor at 1 A on every coil axis (100 uT each): about 0.25 V -> 0.5 V.
    assert 0.2 < paper.expected_max_v() <= 0.5
    paper.start_acquisition()
    assert paper.range_v == 0.5
    strong = VirtualBench(
        scenario_with(daq={"range_v": "auto"}, coil={"constant_t_per_a": (4e-4, 4e-4, 4e-4)})
    )
    strong.start_acquisition()
    # 400 uT per axis saturates the sensor: 2407 V/T * 250 uT = 0.60 V -> 1 V.
    assert strong.range_v == 1.0
    assert NI_RANGES_V == (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)


# -- coil: field through C, settling, outputs, AO ---------------------------------------------


def test_field_from_coil_currents_goes_through_the_coil_matrix() -> None:
    errors = Scenario.from_dict(
        {
            "coil": {
                "constant_t_per_a": [1.001e-4, 0.999e-4, 1.001e-4],
                "axis_direction_deg": [[0.05, 89.95, 90], [90, 0.05, 89.95], [89.95, 90, 0.05]],
            },
            "sensor": {"offset_v": [1e-3, -1e-3, 2e-3]},
            "environment": {"ambient_t": [20e-9, -20e-9, 10e-9]},
        }
    )
    bench = VirtualBench(errors)
    truth = bench.truth()
    for axis in range(3):
        bench.set_output(axis, True)
    bench.start_acquisition()
    n = 2000
    tol = _mean_tolerance_v(errors, n)
    for currents in ([0.0, 0.0, 0.0], [0.8, 0.0, 0.0], [0.0, -0.6, 0.0], [0.3, -0.5, 0.7]):
        bench.set_coil_currents(currents)
        b_lab = truth.coil_matrix_t_per_a @ np.asarray(currents) + truth.ambient_t
        expected = truth.matrix_v_per_t @ b_lab + truth.offset_v
        np.testing.assert_array_less(np.abs(_settled_mean(bench, n) - expected), tol)
    # C's columns are constant_j times the tilted axis j: here, not the identity.
    np.testing.assert_allclose(
        truth.coil_matrix_t_per_a[1, 0], 1.001e-4 * math.sin(math.radians(0.05))
    )


def _step_curve(t: Float64Array, steps: list[tuple[float, float]], tau_s: float) -> Float64Array:
    """Return the first-order response to setpoint steps [(t_s, target_a)], starting at 0 A."""
    current = np.zeros_like(t)
    level, t_prev = 0.0, -math.inf
    segments = [*steps, (math.inf, 0.0)]
    start_a = 0.0
    target_a = 0.0
    for (t_s, new_target), (t_next, _) in itertools.pairwise(segments):
        if t_prev > -math.inf:
            start_a = target_a + (start_a - target_a) * math.exp(-(t_s - t_prev) / tau_s)
        target_a = new_target
        sel = (t >= t_s) & (t < t_next)
        current[sel] = target_a + (start_a - target_a) * np.exp(-(t[sel] - t_s) / tau_s)
        t_prev = t_s
    del level
    return current


def test_first_order_settling_with_the_documented_time_constant() -> None:
    sc = noiseless(sensor=IDEAL_SENSOR)  # V_x = 2000 V/T * 1e-4 T/A * I = 0.2 V/A * I
    tau_s = sc.coil.settle_s / math.log(1e6)  # settled to 1 ppm after settle_s
    bench = VirtualBench(sc)
    bench.set_output(0, True)
    bench.start_acquisition()
    bench.acquire(100)  # 0 .. 0.099 s: the step comes at 0.099 s
    t_step = bench.now()
    bench.set_coil_current(0, 0.5)
    block = bench.acquire(400)
    t = block.times_s()
    expected = 0.2 * 0.5 * (1 - np.exp(-(t - t_step) / tau_s))
    np.testing.assert_allclose(block.data_v[0], expected, rtol=1e-9, atol=1e-15)
    # The time constant from the data: ln of the remaining fraction falls at 1 / tau.
    early = (t - t_step) < 5 * tau_s
    slope = np.polyfit(t[early], np.log(1 - block.data_v[0][early] / 0.1), 1)[0]
    assert -1 / slope == pytest.approx(tau_s, rel=1e-6)
    after = (t - t_step) >= sc.coil.settle_s
    assert np.max(np.abs(block.data_v[0][after] / 0.1 - 1)) <= 1e-6 * (1 + 1e-9)


def test_steps_made_while_nobody_reads_show_at_their_sample_times() -> None:
    sc = noiseless(sensor=IDEAL_SENSOR)
    tau_s = sc.coil.time_constant_s
    bench = VirtualBench(sc)
    clock = bench.clock
    bench.set_output(2, True)
    bench.start_acquisition()
    bench.acquire(10)
    steps = []
    for target_a, wait_s in ((0.3, 0.05), (-0.2, 0.0123), (0.6, 0.1)):
        steps.append((clock.now(), target_a))
        bench.set_coil_current(2, target_a)
        clock.sleep(wait_s)  # the supply waits on the clock; nothing is read meanwhile
    t_off = clock.now()
    bench.set_output(2, False)
    clock.sleep(0.05)
    block = bench.acquire(300)
    t = block.times_s()
    expected = 0.2 * _step_curve(t, steps, tau_s)
    expected[t >= t_off] = 0.0  # an output that is off carries zero current
    np.testing.assert_allclose(block.data_v[2], expected, rtol=1e-9, atol=1e-15)
    assert block.first_index == 10


def test_output_off_carries_zero_current_and_setpoints_persist() -> None:
    bench = VirtualBench(noiseless())
    for axis in range(3):
        bench.set_output(axis, True)
    bench.set_coil_currents([0.1, -0.2, 0.3])
    bench.clock.sleep(1.0)
    np.testing.assert_allclose(bench.coil_currents_a(), [0.1, -0.2, 0.3], rtol=1e-12)
    bench.set_output(1, False)
    assert bench.output_on() == (True, False, True)
    np.testing.assert_allclose(bench.coil_currents_a(), [0.1, 0.0, 0.3], rtol=1e-12)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), [0.1, -0.2, 0.3])


def test_coil_refuses_currents_beyond_its_limit_and_applies_nothing() -> None:
    bench = VirtualBench(noiseless())
    bench.set_coil_currents([0.1, 0.2, 0.3])
    with pytest.raises(CoilLimitError, match="axis 1"):
        bench.set_coil_currents([0.1, 1.2, 0.3])
    with pytest.raises(CoilLimitError, match="axis 2"):
        bench.set_coil_current(2, -1.5)
    with pytest.raises(ConfigError, match="axis"):
        bench.set_coil_current(3, 0.0)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), [0.1, 0.2, 0.3])


def test_ao_waveform_drives_the_coil_sample_synchronously() -> None:
    sc = noiseless(sensor=IDEAL_SENSOR)
    bench = VirtualBench(sc)
    bench.set_output(0, True)
    bench.set_output(1, True)  # z stays off: its AO drive carries no current
    n = 500
    k = np.arange(n)
    wave = np.vstack(
        [0.8 * np.sin(2 * np.pi * k / n), 0.5 * np.cos(2 * np.pi * 3 * k / n), np.full(n, 0.4)]
    )
    bench.set_ao_waveform(wave, sc.daq.rate_hz)
    bench.start_acquisition()
    block = bench.acquire(2 * n)
    expected = 0.2 * np.hstack([wave, wave])  # regenerated
    expected[2] = 0.0
    np.testing.assert_allclose(block.data_v, expected, rtol=1e-12, atol=1e-15)
    bench.stop_acquisition()
    # Back on the supply's own (zero) setpoints, settling from where the AO left the coil.
    bench.clock.sleep(sc.coil.settle_s)
    np.testing.assert_allclose(bench.coil_currents_a(), 0.0, atol=1e-6)
    with pytest.raises(CoilLimitError, match="axis 1"):
        bench.set_ao_waveform(np.vstack([wave[0], 2 * wave[1] + 0.3, wave[2]]), 1000.0)


# -- environment: drift; placement: orientation -----------------------------------------------


def test_ambient_drift_is_linear_in_bench_time() -> None:
    ambient_t = np.array([1e-6, -2e-6, 0.5e-6])
    drift_t_per_s = np.array([2e-9, 0.0, -3e-9])
    sc = noiseless(
        environment={"ambient_t": tuple(ambient_t), "ambient_drift_t_per_s": tuple(drift_t_per_s)},
        daq={"rate_hz": 10.0},
    )
    bench = VirtualBench(sc)
    m = bench.truth().matrix_v_per_t
    bench.clock.sleep(100.0)  # drift counts from the bench clock's zero, not from the start
    bench.start_acquisition()
    block = bench.acquire(600)  # one minute
    t = block.times_s()
    assert t[0] == 100.0
    for axis in range(3):
        slope, intercept = np.polyfit(t, block.data_v[axis], 1)
        assert slope == pytest.approx(m[axis] @ drift_t_per_s, rel=1e-6, abs=1e-15)
        assert intercept == pytest.approx(m[axis] @ ambient_t, rel=1e-6, abs=1e-12)
        residual = block.data_v[axis] - (slope * t + intercept)
        assert np.max(np.abs(residual)) < 1e-13  # linear: nothing but rounding left


def test_orientation_in_the_earth_field_follows_m_rt_b() -> None:
    sc = Scenario()  # the paper's sensor, 16-bit DAQ, Earth field (25, 0, -39) uT
    bench = VirtualBench(sc)
    truth = bench.truth()
    bench.start_acquisition()
    n = 300
    tol = _mean_tolerance_v(sc, n)
    for mount in ("upright", "flipped-x", "side-x"):
        for angle_deg in range(0, 360, 30):
            bench.set_orientation(float(angle_deg), site="earth", mount=mount)
            assert bench.orientation() == (float(angle_deg), "earth", mount)
            mean = bench.acquire(n).data_v.mean(axis=1)
            r = rotation(float(angle_deg), mount)
            expected = truth.matrix_v_per_t @ r.T @ truth.earth_field_t + truth.offset_v
            np.testing.assert_array_less(
                np.abs(mean - expected), tol, err_msg=f"{angle_deg} {mount}"
            )
    # Rotation about +z: R^T B at 90 deg turns lab x (25 uT) into the sensor's -y.
    np.testing.assert_allclose(
        rotation(90.0, "upright").T @ [25e-6, 0, 0], [0, -25e-6, 0], atol=1e-20
    )
    np.testing.assert_allclose(rotation(0.0, "flipped-x"), np.diag([1.0, -1.0, -1.0]))
    # side-x is +90 deg about lab x: the sensor's y axis points up, so lab z reads on its +y.
    side = rotation(0.0, "side-x")
    np.testing.assert_allclose(side, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=0)
    np.testing.assert_allclose(side.T @ [0, 0, 1.0], [0, 1.0, 0], atol=0)
    np.testing.assert_allclose(side @ side, rotation(0.0, "flipped-x"), atol=1e-15)


def test_site_coil_ignores_the_earth_field_and_site_earth_ignores_the_coil() -> None:
    sc = noiseless(sensor=IDEAL_SENSOR)
    bench = VirtualBench(sc)
    bench.set_output(0, True)
    bench.set_coil_currents([0.5, 0.0, 0.0])
    bench.start_acquisition()
    np.testing.assert_allclose(_settled_mean(bench, 5), [0.1, 0.0, 0.0], atol=1e-12)
    bench.set_orientation(0.0, site="earth")
    np.testing.assert_allclose(
        bench.acquire(5).data_v.mean(axis=1), [0.05, 0.0, -0.078], rtol=1e-12, atol=1e-15
    )


# -- acquisition: timing, overflow, faults, determinism ---------------------------------------


def test_blocks_are_contiguous_and_timestamped_on_the_bench_clock() -> None:
    bench = VirtualBench(Scenario())
    bench.clock.sleep(2.5)
    bench.start_acquisition(rate_hz=250.0)
    first = bench.acquire(100)
    second = bench.acquire(7)
    assert (first.t0_s, first.first_index, first.n) == (2.5, 0, 100)
    assert (second.t0_s, second.first_index, second.n) == (2.9, 100, 7)
    assert bench.now() == pytest.approx(2.5 + 106 / 250.0)  # free-running: time of last sample
    assert second.rate_hz == 250.0 and bench.lost_samples == 0


def test_same_seed_same_data_other_seed_other_data() -> None:
    def record(seed: int) -> Float64Array:
        bench = VirtualBench(scenario_with(seed=seed))
        bench.start_acquisition()
        return bench.acquire(500).data_v

    np.testing.assert_array_equal(record(5), record(5))
    assert not np.array_equal(record(5), record(6))


def test_lagging_reads_lose_samples_counted_free_running() -> None:
    bench = VirtualBench(Scenario())  # 1000 Hz, 5 s buffer = 5000 samples
    bench.start_acquisition()
    bench.acquire(10)
    bench.clock.sleep(6.0)  # samples 10 .. 6009 (t <= 6.009 s) exist: 6000 unread
    with pytest.raises(DaqOverflowError, match="1000 samples lost"):
        bench.acquire(100)
    assert bench.lost_samples == 1000
    block = bench.acquire(100)  # continues with the oldest sample still in the buffer
    assert block.first_index == 1010
    assert block.t0_s == pytest.approx(1.010)
    assert bench.lost_samples == 1000
    bench.stop_acquisition()
    assert bench.lost_samples == 1000  # still reported after stop, reset by the next start
    bench.start_acquisition()
    assert bench.lost_samples == 0


def test_lagging_reads_lose_samples_counted_on_a_paced_clock() -> None:
    sc = scenario_with(daq={"buffer_s": 1.0})  # 1000 samples at 1000 Hz
    bench = VirtualBench(sc, SimClock(speed=50.0))
    bench.start_acquisition()
    time.sleep(0.1)  # >= 5 bench seconds: >= 5000 samples taken, 1000 fit the buffer
    with pytest.raises(DaqOverflowError) as info:
        bench.acquire(50)
    lost = bench.lost_samples
    assert lost >= 4000
    assert f"{lost} samples lost" in str(info.value)
    # The clock runs on: on a loaded machine the next read may lag again. Whatever happens,
    # every sample is either delivered or counted lost.
    for _ in range(10):
        try:
            block = bench.acquire(50)
            break
        except DaqOverflowError:
            continue
    else:
        pytest.fail("no read caught up with a 20 ms (wall) buffer in 10 tries")
    assert block.first_index == bench.lost_samples


def test_paced_read_times_out_after_the_timeout() -> None:
    bench = VirtualBench(Scenario(), SimClock(speed=1.0))
    bench.start_acquisition()
    wall0 = time.monotonic()
    with pytest.raises(DaqTimeoutError, match=r"within 0\.05 s"):
        bench.acquire(1000, timeout_s=0.05)  # 1 s of samples at real time
    assert 0.05 <= time.monotonic() - wall0 < 0.5


def test_injected_daq_overflow_loses_the_next_read_and_counts_it() -> None:
    bench = VirtualBench(Scenario())
    bench.start_acquisition()
    bench.acquire(20)
    bench.inject_fault("daq-overflow")
    with pytest.raises(DaqOverflowError, match="50 samples lost"):
        bench.acquire(50)
    assert bench.lost_samples == 50
    assert bench.acquire(10).first_index == 70  # one-shot: the next read works
    assert bench.has_fault("daq-overflow")  # still listed as injected
    bench.clear_fault("daq-overflow")
    assert bench.faults == []
    with pytest.raises(ConfigError, match="coil-link-drop"):
        bench.inject_fault("gremlins")


def test_injected_daq_stall_times_a_read_out_then_delivers_every_sample() -> None:
    bench = VirtualBench(Scenario())  # free-running clock: only the stall takes wall time
    bench.stall_s = 0.3
    bench.start_acquisition()
    bench.acquire(20)
    bench.inject_fault("daq-stall")
    wall0 = time.monotonic()
    with pytest.raises(DaqTimeoutError, match="daq-stall"):
        bench.acquire(50, timeout_s=0.1)
    assert 0.1 <= time.monotonic() - wall0 < 0.25  # the read gave up at its timeout
    block = bench.acquire(50, timeout_s=1.0)  # waits out the rest of the stall
    assert 0.3 <= time.monotonic() - wall0 < 0.6
    assert block.first_index == 20 and bench.lost_samples == 0  # nothing lost
    bench.clear_fault("daq-stall")
    assert bench.acquire(10).first_index == 70


def test_reads_need_a_running_acquisition() -> None:
    bench = VirtualBench(Scenario())
    with pytest.raises(DaqError, match="start"):
        bench.acquire(10)
    bench.start_acquisition()
    with pytest.raises(DaqError, match="already running"):
        bench.start_acquisition()
    with pytest.raises(ConfigError, match="n = 0"):
        bench.acquire(0)


def test_a_supply_thread_ramping_on_a_paced_clock_shows_in_the_reads() -> None:
    sc = noiseless(sensor=IDEAL_SENSOR)
    bench = VirtualBench(sc, SimClock(speed=20.0))
    bench.set_output(1, True)
    bench.start_acquisition()

    def ramp() -> None:
        for k in range(1, 21):  # 0 -> 0.5 A in 20 steps of 10 ms bench time
            bench.clock.sleep(0.01)
            bench.set_coil_current(1, 0.025 * k)

    supply = threading.Thread(target=ramp)
    supply.start()
    block = bench.acquire(700)  # 0.7 bench s: the ramp (0.2 s) and its settling
    supply.join()
    y = block.data_v[1]
    assert np.all(np.diff(y) >= -1e-15)  # the current only rises
    assert y[0] == 0.0
    assert y[-1] == pytest.approx(0.2 * 0.5, rel=1e-6)


def test_truth_is_what_the_scenario_says() -> None:
    sc = Scenario()
    truth = VirtualBench(sc).truth()
    np.testing.assert_allclose(truth.matrix_v_per_t, sc.sensor.matrix_v_per_t())
    np.testing.assert_allclose(
        truth.transfer_matrix_t_per_v @ truth.matrix_v_per_t, np.eye(3), atol=1e-12
    )
    np.testing.assert_allclose(
        truth.noise_v_per_rthz,
        np.multiply(sc.sensor.sensitivity_v_per_t, sc.sensor.noise_t_per_rthz),
    )
    assert truth.saturation_t == pytest.approx(250e-6)
    assert truth.time_constant_s == pytest.approx(0.2 / math.log(1e6))
