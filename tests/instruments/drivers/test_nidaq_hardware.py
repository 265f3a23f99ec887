"""Opt-in checks of the real NI DAQ named in a bench file (``--hardware FILE``).

They need the device (locally, or behind the NI gRPC Device Server the file names) and touch no
coil: the AO check generates 0 V only.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from instruments.benchfile import BenchConfig, load_bench
from instruments.drivers.nidaq import NiDaq

pytestmark = pytest.mark.hardware


@pytest.fixture
def bench_config(request: pytest.FixtureRequest) -> BenchConfig:
    config = load_bench(Path(request.config.getoption("--hardware")))
    if config.daq.driver != "nidaqmx":
        pytest.skip(f"the bench file's DAQ driver is {config.daq.driver!r}, not nidaqmx")
    return config


def test_continuous_blocks_are_contiguous_and_within_range(bench_config: BenchConfig) -> None:
    d = bench_config.daq
    with NiDaq(d.device, d.channels, grpc_address=d.grpc, terminal=d.terminal) as daq:
        assert d.device in daq.identify()
        block_size = max(1, round(d.rate_hz * d.block_s))
        daq.configure(rate_hz=d.rate_hz, range_v=d.range_v, block_size=block_size)
        assert daq.rate_hz == pytest.approx(d.rate_hz, rel=1e-3)
        daq.start()
        blocks = [daq.read() for _ in range(10)]
        daq.stop()
        for prev, nxt in itertools.pairwise(blocks):
            assert nxt.first_index == prev.first_index + prev.n
        data_v = np.concatenate([b.data_v for b in blocks], axis=1)
        assert data_v.shape == (3, 10 * block_size)
        assert np.all(np.isfinite(data_v))
        assert np.all(np.abs(data_v) <= daq.range_v * 1.01)  # DAQmx may overrange by a code
        assert daq.lost_samples == 0


def test_triggered_ao_of_zero_volts_runs_with_the_ai(bench_config: BenchConfig) -> None:
    d = bench_config.daq
    if d.ao_channels is None:
        pytest.skip("the bench file names no ao_channels")
    with NiDaq(d.device, d.channels, grpc_address=d.grpc, ao_channels=d.ao_channels) as daq:
        daq.configure(rate_hz=d.rate_hz, range_v=d.range_v)
        daq.set_ao_waveform(np.zeros((len(d.ao_channels), 100)), d.rate_hz)
        daq.start()
        assert daq.read().first_index == 0
        daq.stop()
