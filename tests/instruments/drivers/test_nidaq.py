"""NiDaq end to end: the real nidaqmx gRPC client against the emulated device server, on loopback.

Every test runs our driver, through the unmodified ``nidaqmx`` library code, over a real TCP socket
to ``serve_nidaqmx`` backed by a ``VirtualBench`` on a free-running clock (time advances only as
samples are asked for), so a second of acquisition costs milliseconds.
"""

from __future__ import annotations

import ctypes.util
import itertools
import math
import socket
import threading
from collections.abc import Iterator

import nidaqmx.errors
import numpy as np
import pytest

from instruments.drivers.nidaq import NiDaq, map_daqmx_error
from instruments.emulators.nidaq_grpc import NiDaqmxServer, serve_nidaqmx
from instruments.errors import (
    ConfigError,
    DaqBusyError,
    DaqError,
    DaqOverflowError,
    DaqTimeoutError,
    DaqUnavailableError,
)
from instruments.interfaces import Daq
from instruments.sim import SimClock, VirtualBench, load_scenario
from instruments.sim.bench import quantum_v

RATE_HZ = 1000.0
CURRENTS_A = np.array([0.10, -0.05, 0.20])


@pytest.fixture
def bench() -> VirtualBench:
    return VirtualBench(load_scenario(), SimClock())


@pytest.fixture
def server(bench: VirtualBench) -> Iterator[NiDaqmxServer]:
    before = set(threading.enumerate())
    srv, port = serve_nidaqmx(bench)
    assert srv.port == port
    yield srv
    srv.stop()
    leftover = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
    assert leftover == [], f"threads left running: {leftover}"
    with socket.socket() as s, pytest.raises(OSError):
        s.connect(("127.0.0.1", port))
    assert srv.servicer.task_names == ()


@pytest.fixture
def daq(server: NiDaqmxServer, bench: VirtualBench) -> Iterator[NiDaq]:
    driver = NiDaq("Dev1", grpc_address=server.address, clock=bench.clock)
    yield driver
    driver.close()
    # close() clears every task it made on the server
    assert server.servicer.task_names == ()


def _energise(bench: VirtualBench, currents_a: np.ndarray) -> None:
    bench.set_coil_currents(currents_a)
    for axis in range(3):
        bench.set_output(axis, True)
    bench.clock.sleep(2.0)  # 10 x settle_s: the first-order step has settled far below 1 ppm


def _expected_v(bench: VirtualBench, currents_a: np.ndarray) -> np.ndarray:
    truth = bench.truth()
    field_t = truth.coil_matrix_t_per_a @ currents_a + truth.ambient_t
    return truth.matrix_v_per_t @ field_t + truth.offset_v


def _sigma_v(bench: VirtualBench, range_v: float) -> np.ndarray:
    """Per-sample noise rms (3,) V: white sensor noise over fs/2, DAQ input noise, quantization."""
    truth = bench.truth()
    assert np.all(truth.noise_corner_hz == 0.0)  # white only: the formula below holds
    sensor_v = truth.noise_v_per_rthz * math.sqrt(RATE_HZ / 2.0)
    q = quantum_v(range_v, truth.bits)
    return np.sqrt(sensor_v**2 + truth.input_noise_v**2 + q**2 / 12.0)


def _assert_within(actual: np.ndarray, expected: np.ndarray, tol: np.ndarray, what: str) -> None:
    """Assert |actual - expected| <= tol per channel (tolerances differ between channels)."""
    err = np.abs(np.asarray(actual) - np.asarray(expected))
    assert np.all(err <= tol), (
        f"{what}: |error| {err} exceeds {tol} (got {actual}, want {expected})"
    )


def test_satisfies_the_daq_protocol_and_identifies(daq: NiDaq) -> None:
    assert isinstance(daq, Daq)
    assert daq.identify().startswith("NI USB-6363 Dev1 (serial 0x")
    assert "gRPC Device Server at 127.0.0.1:" in daq.identify()
    assert daq.ai_ranges_v == (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
    assert daq.channels == ("ai0", "ai1", "ai2")
    assert not daq.has_ao


@pytest.mark.parametrize(
    ("expected_max_v", "range_v"),
    [(0.05, 0.1), (0.1, 0.1), (0.1001, 0.2), (3.0, 5.0), (None, 10.0)],
)
def test_auto_range_is_the_smallest_ni_range_holding_the_signal(
    daq: NiDaq, expected_max_v: float | None, range_v: float
) -> None:
    daq.configure(rate_hz=RATE_HZ, range_v="auto", expected_max_v=expected_max_v)
    assert daq.range_v == range_v  # read back from the device (AI_Rng_High), not assumed


def test_range_and_settings_outside_the_device_are_refused(daq: NiDaq) -> None:
    with pytest.raises(ConfigError, match=r"expected_max_v = 12.0 V exceeds .* \+/-10.0 V"):
        daq.configure(rate_hz=RATE_HZ, expected_max_v=12.0)
    with pytest.raises(ConfigError, match="range_v = 20"):
        daq.configure(rate_hz=RATE_HZ, range_v=20.0)
    with pytest.raises(ConfigError, match="rate_hz = -1"):
        daq.configure(rate_hz=-1.0)
    with pytest.raises(ConfigError, match="terminal"):
        daq.configure(rate_hz=RATE_HZ, terminal="floating")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="block_size"):
        daq.configure(rate_hz=RATE_HZ, block_size=0)


def test_device_rejections_come_back_as_daqmx_errors(daq: NiDaq) -> None:
    # The emulated X Series device has no pseudodifferential AI: DAQmx -200077 from the server.
    with pytest.raises(DaqError, match="-200077"):
        daq.configure(rate_hz=RATE_HZ, terminal="pseudodifferential")
    # 3 channels share the 1 MS/s converter: 400 kS/s each is refused by the device.
    with pytest.raises(DaqError, match="-200077"):
        daq.configure(rate_hz=400e3)


def test_blocks_match_the_scenario_field_and_noise(daq: NiDaq, bench: VirtualBench) -> None:
    _energise(bench, CURRENTS_A)
    expected_v = _expected_v(bench, CURRENTS_A)
    daq.configure(rate_hz=RATE_HZ, expected_max_v=float(np.max(np.abs(expected_v))) * 1.5)
    assert daq.range_v == 0.1
    daq.start()
    blocks = [daq.read() for _ in range(50)]
    daq.stop()
    data_v = np.concatenate([b.data_v for b in blocks], axis=1)
    n = data_v.shape[1]
    assert data_v.shape == (3, 50 * daq.block_size) == (3, 5000)
    sigma_v = _sigma_v(bench, daq.range_v)
    # Mean: the white noise averages down to sigma / sqrt(n); 5 of those is a 1-in-1e6 miss.
    # Quantization is dithered by noise of about 1.4 codes, so its bias is far below that.
    _assert_within(data_v.mean(axis=1), expected_v, 5 * sigma_v / math.sqrt(n), "mean V")
    # Std: the sample std of n Gaussian samples scatters by sigma / sqrt(2 (n - 1)), 5 of those.
    std_tol_v = 5 * sigma_v / math.sqrt(2 * (n - 1))
    _assert_within(data_v.std(axis=1, ddof=1), sigma_v, std_tol_v, "noise std V")
    assert daq.lost_samples == 0


def test_timestamps_are_contiguous_and_on_the_daq_clock(daq: NiDaq, bench: VirtualBench) -> None:
    daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05, block_size=250)
    t_before_s = bench.clock.now()
    daq.start()
    blocks = [daq.read() for _ in range(4)] + [daq.read(37), daq.read(1000)]
    for prev, nxt in itertools.pairwise(blocks):
        assert nxt.first_index == prev.first_index + prev.n
        assert nxt.t0_s == pytest.approx(prev.t0_s + prev.n / RATE_HZ, abs=1e-9)
    assert blocks[0].first_index == 0
    assert blocks[0].t0_s == pytest.approx(t_before_s, abs=1e-9)  # free-running: no time passed
    # The bench jumped its clock to the last sample it delivered: our last stamp is that time.
    assert blocks[-1].times_s()[-1] == pytest.approx(bench.clock.now(), abs=1e-9)
    assert all(b.rate_hz == RATE_HZ for b in blocks)


def test_injected_overflow_raises_with_the_lost_samples_counted(
    daq: NiDaq, bench: VirtualBench
) -> None:
    daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05)
    daq.start()
    first = daq.read()
    bench.inject_fault("daq-overflow")
    with pytest.raises(DaqOverflowError, match="-200279") as caught:
        daq.read()
    assert bench.lost_samples > 0
    assert daq.lost_samples == bench.lost_samples
    assert f"{daq.lost_samples} samples per channel lost" in str(caught.value)
    resumed = daq.read()
    # The gap in the sample index is exactly the loss; the samples after it are real data.
    assert resumed.first_index == first.first_index + first.n + daq.lost_samples
    assert resumed.t0_s == pytest.approx(
        first.t0_s + (first.n + daq.lost_samples) / RATE_HZ, abs=1e-9
    )
    after = daq.read()
    assert after.first_index == resumed.first_index + resumed.n
    assert daq.lost_samples == bench.lost_samples  # nothing lost after the recovery


def test_a_reader_that_lags_behind_the_buffer_loses_counted_samples() -> None:
    # A paced clock at 50x: sleeping 7 bench-seconds (140 ms) leaves >= 7000 unread samples,
    # more than the bench buffer's buffer_s = 5 s holds, so >= 2000 of them are overwritten.
    # (The buffer is then 100 ms of wall time: a loaded machine must not stall the reads
    # after the resume that long, or they overflow again, as they would on hardware.)
    bench = VirtualBench(load_scenario(), SimClock(speed=50.0))
    assert bench.scenario.daq.buffer_s == 5.0  # the derivation below depends on it
    srv, _ = serve_nidaqmx(bench)
    daq = NiDaq("Dev1", grpc_address=srv.address, clock=bench.clock)
    try:
        daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05)
        daq.start()
        first = daq.read()  # samples 0..99
        bench.clock.sleep(7.0)
        with pytest.raises(DaqOverflowError, match="overwritten"):
            daq.read()
        resumed = daq.read()
        t_now_s = bench.clock.now()
        # The bench lost what lay beyond its buffer: >= 7000 unread - 5000 buffered (- rounding).
        assert bench.lost_samples >= 1990
        # The driver resumed at the most recent samples (DAQmx RelativeTo = MostRecentSamp), so
        # it skipped the buffered ones too: every sample between the two blocks is counted lost.
        assert resumed.first_index == first.n + daq.lost_samples
        assert daq.lost_samples >= bench.lost_samples
        # ... and no more than were taken by now: the resumed block ends no later than now.
        assert resumed.times_s()[-1] <= t_now_s + 1e-9
        assert daq.lost_samples >= 7000 - first.n  # the sleep alone left 7000 unread
        nxt = daq.read()
        assert nxt.first_index == resumed.first_index + resumed.n
    finally:
        daq.close()
        srv.stop()


def test_a_read_that_times_out_raises_and_loses_nothing() -> None:
    bench = VirtualBench(load_scenario(), SimClock(speed=1.0))
    srv, _ = serve_nidaqmx(bench)
    daq = NiDaq("Dev1", grpc_address=srv.address, clock=bench.clock)
    try:
        daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05, block_size=20)
        daq.start()
        # 2000 samples need 2 s of acquisition; the read may wait 0.05 s.
        with pytest.raises(DaqTimeoutError, match="-200284"):
            daq.read(2000, timeout_s=0.05)
        block = daq.read()  # 20 samples: 20 ms
        assert block.first_index == 0
        assert daq.lost_samples == 0
    finally:
        daq.close()
        srv.stop()


def test_a_second_task_on_the_same_device_is_busy(server: NiDaqmxServer, daq: NiDaq) -> None:
    daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05)
    daq.start()
    other = NiDaq("Dev1", grpc_address=server.address)
    try:
        other.configure(rate_hz=RATE_HZ, expected_max_v=0.05)
        with pytest.raises(DaqBusyError, match="-50103"):
            other.start()
        assert daq.read().n == daq.block_size  # the first one is unaffected
        daq.stop()
        other.start()  # released
        assert other.read().first_index == 0
    finally:
        other.close()


def test_an_unknown_device_is_the_daqmx_device_not_found_error(server: NiDaqmxServer) -> None:
    with pytest.raises(DaqError, match="-200220"):
        NiDaq("Dev7", grpc_address=server.address)


def test_an_unknown_channel_is_refused_by_the_device(daq: NiDaq, server: NiDaqmxServer) -> None:
    bad = NiDaq("Dev1", ("ai0", "ai1", "ai99"), grpc_address=server.address)
    try:
        with pytest.raises(DaqError, match="-200170"):
            bad.configure(rate_hz=RATE_HZ)
    finally:
        bad.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_no_server_is_unavailable_with_what_to_do() -> None:
    address = f"127.0.0.1:{_free_port()}"
    with pytest.raises(DaqUnavailableError) as caught:
        NiDaq("Dev1", grpc_address=address)
    message = str(caught.value)
    assert address in message
    assert "does not answer" in message
    assert "--bench sim" in message


@pytest.mark.skipif(
    ctypes.util.find_library("nidaqmx") is not None,
    reason="NI-DAQmx is installed here: the no-driver path cannot be exercised",
)
def test_no_local_driver_and_no_server_is_unavailable_with_what_to_do() -> None:
    with pytest.raises(DaqUnavailableError) as caught:
        NiDaq("Dev1")
    message = str(caught.value)
    assert "no NI-DAQmx driver on this machine" in message
    assert "grpc" in message
    assert "--bench sim" in message


def test_ao_waveform_drives_the_coil_from_the_ai_start_trigger(
    server: NiDaqmxServer, bench: VirtualBench
) -> None:
    for axis in range(3):
        bench.set_output(axis, True)
    bench.clock.sleep(1.0)
    daq = NiDaq(
        "Dev1", grpc_address=server.address, clock=bench.clock, ao_channels=("ao0", "ao1", "ao2")
    )
    try:
        assert daq.has_ao
        n_wave = 400
        k = np.arange(n_wave)
        # three different tones (1 V = 1 A with the scenario's ao_v_per_a): 2.5, 5, 7.5 Hz
        wave_v = np.vstack([0.2 * np.sin(2 * np.pi * m * k / n_wave) for m in (1, 2, 3)])
        daq.set_ao_waveform(wave_v, RATE_HZ)
        daq.configure(rate_hz=RATE_HZ, expected_max_v=0.05, block_size=n_wave)
        daq.start()
        blocks = [daq.read() for _ in range(3)]
        # The bench's coil now carries the AO sample of the current bench time.
        t_now_s = bench.clock.now()
        j = round((t_now_s - blocks[0].t0_s) * RATE_HZ) % n_wave
        ao_v_per_a = bench.scenario.coil.ao_v_per_a
        np.testing.assert_allclose(bench.coil_currents_a(), wave_v[:, j] / ao_v_per_a, atol=1e-12)
        # AI sample k saw AO sample k (same start trigger): compare with the model, within noise.
        truth = bench.truth()
        data_v = np.concatenate([b.data_v for b in blocks], axis=1)
        currents_a = np.tile(wave_v, 3) / bench.scenario.coil.ao_v_per_a
        field_t = truth.coil_matrix_t_per_a @ currents_a + truth.ambient_t[:, None]
        model_v = truth.matrix_v_per_t @ field_t + truth.offset_v[:, None]
        residual_v = data_v - model_v
        sigma_v = _sigma_v(bench, daq.range_v)
        # Residuals are the noise alone: their rms is sigma within 5 sigma / sqrt(2 n), n = 1200.
        n = data_v.shape[1]
        _assert_within(residual_v.std(axis=1), sigma_v, 5 * sigma_v / math.sqrt(2 * n), "rms")
        # and a one-sample shift of the waveform would leave residuals of ~0.5 mV >> sigma
        shifted_v = data_v - np.roll(model_v, 1, axis=1)
        assert np.all(shifted_v.std(axis=1) > 20 * sigma_v)
        daq.stop()
        # stop() wrote 0 V on every AO channel (an on-demand write) before returning
        assert server.servicer.calls["WriteAnalogF64"] == 2  # the waveform, then the zeros
        assert server.servicer.ao_levels_v == {"ao0": 0.0, "ao1": 0.0, "ao2": 0.0}
        assert not bench.acquiring
        # The AO has stopped with the acquisition: the supply settles back to its 0 A setpoints.
        bench.clock.sleep(2.0)
        np.testing.assert_allclose(bench.coil_currents_a(), [0.0, 0.0, 0.0], atol=1e-9)
    finally:
        daq.close()


def test_ao_waveform_is_validated_before_anything_is_sent(
    server: NiDaqmxServer, bench: VirtualBench
) -> None:
    daq = NiDaq("Dev1", grpc_address=server.address, ao_channels=("ao0", "ao1", "ao2"))
    try:
        with pytest.raises(ConfigError, match=r"shape \(2, 10\)"):
            daq.set_ao_waveform(np.zeros((2, 10)), RATE_HZ)
        with pytest.raises(ConfigError, match="outside the AO range"):
            daq.set_ao_waveform(np.full((3, 10), 11.0), RATE_HZ)
        with pytest.raises(ConfigError, match="NaN"):
            daq.set_ao_waveform(np.full((3, 10), np.nan), RATE_HZ)
        assert server.servicer.calls.get("CreateAOVoltageChan", 0) == 0
    finally:
        daq.close()
    plain = NiDaq("Dev1", grpc_address=server.address)
    try:
        with pytest.raises(ConfigError, match="without ao_channels"):
            plain.set_ao_waveform(np.zeros((3, 10)), RATE_HZ)
    finally:
        plain.close()


def test_read_before_start_and_after_close_say_what_to_do(daq: NiDaq) -> None:
    with pytest.raises(DaqError, match=r"call start\(\) before read\(\)"):
        daq.read()
    daq.start()  # the constructor's defaults: 1 kHz, auto range
    assert daq.read(10).n == 10
    with pytest.raises(DaqError, match="already acquiring"):
        daq.start()
    with pytest.raises(DaqError, match=r"stop\(\) before configure\(\)"):
        daq.configure(rate_hz=RATE_HZ)
    daq.close()
    daq.close()  # twice is fine
    with pytest.raises(DaqError, match="closed"):
        daq.start()


def test_constructor_checks_its_arguments() -> None:
    with pytest.raises(ConfigError, match="three different AI channels"):
        NiDaq("Dev1", ("ai0", "ai1"), grpc_address="127.0.0.1:1")
    with pytest.raises(ConfigError, match="buffer_s"):
        NiDaq("Dev1", grpc_address="127.0.0.1:1", buffer_s=0.1)
    with pytest.raises(ConfigError, match="host:port"):
        NiDaq("Dev1", grpc_address="localhost")
    with pytest.raises(ConfigError, match="device"):
        NiDaq("Dev1/ai0", grpc_address="127.0.0.1:1")


@pytest.mark.parametrize(
    ("code", "expected"),
    [
        (-200279, DaqOverflowError),
        (-200361, DaqOverflowError),
        (-200010, DaqOverflowError),
        (-200284, DaqTimeoutError),
        (-50103, DaqBusyError),
        (-200220, DaqError),
    ],
)
def test_daqmx_codes_map_to_our_errors(code: int, expected: type[DaqError]) -> None:
    exc = nidaqmx.errors.DaqError("the DAQmx text", code)
    mapped = map_daqmx_error(exc, doing="read AI", where="the local NI-DAQmx driver")
    assert type(mapped) is expected
    assert str(code) in str(mapped)
    assert "the DAQmx text" in str(mapped)


def test_missing_driver_and_rpc_failures_map_to_unavailable() -> None:
    missing = map_daqmx_error(
        nidaqmx.errors.DaqNotFoundError("Could not find an installation of NI-DAQmx."),
        doing="open Dev1",
        where="the local NI-DAQmx driver",
    )
    assert type(missing) is DaqUnavailableError
    assert "Could not find an installation of NI-DAQmx" in str(missing)
    import grpc

    down = map_daqmx_error(
        nidaqmx.errors.RpcError(grpc.StatusCode.UNAVAILABLE, "Failed to connect to server"),
        doing="open Dev1",
        where="the NI gRPC Device Server at 10.0.0.5:31763",
    )
    assert type(down) is DaqUnavailableError
    assert "10.0.0.5:31763" in str(down)
    other = map_daqmx_error(
        nidaqmx.errors.RpcError(grpc.StatusCode.UNIMPLEMENTED, "not supported"),
        doing="read AI",
        where="the NI gRPC Device Server at 10.0.0.5:31763",
    )
    assert type(other) is DaqError
