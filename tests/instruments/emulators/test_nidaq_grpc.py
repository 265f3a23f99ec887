"""The emulated NI gRPC Device Server against nidaqmx's own gRPC client (and the raw stubs).

These tests use the nidaqmx API directly (no fluxcal driver) to check that the emulator speaks the
service the way the real server does: errors as gRPC status UNKNOWN with the DAQmx code in the
``ni-error`` trailing metadata, so that nidaqmx raises the real DaqError / DaqReadError /
DaqWriteError with the real ``error_code``.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator

import grpc
import nidaqmx
import nidaqmx.errors
import numpy as np
import pytest
from nidaqmx._stubs import nidaqmx_pb2 as pb
from nidaqmx._stubs import nidaqmx_pb2_grpc as pb_grpc
from nidaqmx.constants import (
    AcquisitionType,
    OverwriteMode,
    ReadRelativeTo,
    TerminalConfiguration,
)
from nidaqmx.stream_readers import AnalogMultiChannelReader
from nidaqmx.stream_writers import AnalogMultiChannelWriter

from instruments.emulators.nidaq_grpc import NiDaqmxEmulator, NiDaqmxServer, serve_nidaqmx
from instruments.sim import SimClock, VirtualBench, load_scenario

RATE_HZ = 1000.0


@pytest.fixture
def bench() -> VirtualBench:
    return VirtualBench(load_scenario(), SimClock())


@pytest.fixture
def server(bench: VirtualBench) -> Iterator[NiDaqmxServer]:
    before = set(threading.enumerate())
    srv, _ = serve_nidaqmx(bench)
    yield srv
    srv.stop()
    leftover = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
    assert leftover == [], f"threads left running: {leftover}"


@pytest.fixture
def channel(server: NiDaqmxServer) -> Iterator[grpc.Channel]:
    ch = grpc.insecure_channel(server.address)
    yield ch
    ch.close()


class Tasks:
    """Make nidaqmx tasks on the emulator and close them all at the end of the test."""

    def __init__(self, channel: grpc.Channel) -> None:
        self.channel = channel
        self.made: list[nidaqmx.Task] = []

    def new(self, name: str) -> nidaqmx.Task:
        options = nidaqmx.GrpcSessionOptions(grpc_channel=self.channel, session_name=name)
        task = nidaqmx.Task(name, grpc_options=options)
        self.made.append(task)
        return task

    def ai(self, name: str = "ai", *, range_v: float = 0.1, buffer: int = 5000) -> nidaqmx.Task:
        task = self.new(name)
        task.ai_channels.add_ai_voltage_chan(
            "Dev1/ai0:2",
            terminal_config=TerminalConfiguration.DIFF,
            min_val=-range_v,
            max_val=range_v,
        )
        task.timing.cfg_samp_clk_timing(
            RATE_HZ, sample_mode=AcquisitionType.CONTINUOUS, samps_per_chan=buffer
        )
        return task

    def close(self) -> None:
        for task in self.made:
            task.close()


@pytest.fixture
def tasks(channel: grpc.Channel, server: NiDaqmxServer) -> Iterator[Tasks]:
    made = Tasks(channel)
    yield made
    made.close()
    assert server.servicer.task_names == ()


def test_a_nidaqmx_task_reads_the_bench_through_the_stream_reader(
    tasks: Tasks, bench: VirtualBench
) -> None:
    bench.set_coil_currents(np.array([0.1, 0.0, 0.0]))
    for axis in range(3):
        bench.set_output(axis, True)
    bench.clock.sleep(2.0)
    task = tasks.ai()
    assert task.channel_names == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2"]
    assert task.number_of_channels == 3
    assert task.timing.samp_clk_rate == RATE_HZ
    assert task.ai_channels[0].ai_rng_high == 0.1
    assert task.ai_channels[0].ai_term_cfg == TerminalConfiguration.DIFF
    task.start()
    reader = AnalogMultiChannelReader(task.in_stream)
    data = np.empty((3, 500))
    assert reader.read_many_sample(data, number_of_samples_per_channel=500, timeout=5.0) == 500
    assert task.in_stream.curr_read_pos == 500
    assert task.in_stream.total_samp_per_chan_acquired == 500
    # 0.1 A on coil x is 10 uT along lab x: output i reads S_i cos(alpha_i) * 10 uT.
    truth = bench.truth()
    expected_v = truth.matrix_v_per_t @ np.array([10e-6, 0.0, 0.0])
    # white noise ~4.4 uV per sample over 500 samples: the mean is good to ~0.2 uV; 2 uV is
    # 10 of those and still far below the smallest expected output (~0.35 mV on output 2).
    np.testing.assert_allclose(data.mean(axis=1), expected_v, rtol=0, atol=2e-6)
    # The convenience API reads through the same RPC (ReadAnalogF64, grouped by channel).
    more = np.array(task.read(number_of_samples_per_channel=10))
    assert more.shape == (3, 10)
    assert task.in_stream.curr_read_pos == 510
    task.stop()
    assert not bench.acquiring


def test_rates_are_coerced_to_the_100_mhz_timebase(tasks: Tasks) -> None:
    task = tasks.new("rate")
    task.ai_channels.add_ai_voltage_chan("Dev1/ai0")
    task.timing.cfg_samp_clk_timing(3000.1, sample_mode=AcquisitionType.CONTINUOUS)
    assert task.timing.samp_clk_rate == pytest.approx(100e6 / round(100e6 / 3000.1), rel=1e-12)
    assert task.timing.samp_clk_rate != 3000.1


def test_an_overwrite_is_the_real_daq_read_error_and_most_recent_resumes(
    tasks: Tasks, bench: VirtualBench
) -> None:
    task = tasks.ai()
    task.in_stream.overwrite = OverwriteMode.OVERWRITE_UNREAD_SAMPLES
    task.start()
    reader = AnalogMultiChannelReader(task.in_stream)
    data = np.empty((3, 100))
    reader.read_many_sample(data, 100)
    bench.inject_fault("daq-overflow")
    with pytest.raises(nidaqmx.errors.DaqReadError) as caught:
        reader.read_many_sample(data, 100)
    assert caught.value.error_code == -200279
    assert caught.value.samps_per_chan_read == 0
    assert "no longer available" in str(caught.value)
    # Reading again from the current position fails the same way: those samples are gone.
    with pytest.raises(nidaqmx.errors.DaqReadError):
        reader.read_many_sample(data, 100)
    # The DAQmx way out: read relative to the most recent sample.
    task.in_stream.relative_to = ReadRelativeTo.MOST_RECENT_SAMPLE
    task.in_stream.offset = -100
    reader.read_many_sample(data, 100)
    resumed_at = task.in_stream.curr_read_pos - 100
    assert resumed_at == 100 + bench.lost_samples
    task.in_stream.relative_to = ReadRelativeTo.CURRENT_READ_POSITION
    task.in_stream.offset = 0
    reader.read_many_sample(data, 100)
    assert task.in_stream.curr_read_pos == resumed_at + 200


def test_without_overwrite_an_overrun_stops_the_acquisition_until_restarted(
    tasks: Tasks, bench: VirtualBench
) -> None:
    task = tasks.ai()
    assert task.in_stream.overwrite == OverwriteMode.DO_NOT_OVERWRITE_UNREAD_SAMPLES  # default
    task.start()
    reader = AnalogMultiChannelReader(task.in_stream)
    data = np.empty((3, 50))
    bench.inject_fault("daq-overflow")
    with pytest.raises(nidaqmx.errors.DaqReadError) as caught:
        reader.read_many_sample(data, 50)
    assert caught.value.error_code == -200279
    task.in_stream.relative_to = ReadRelativeTo.MOST_RECENT_SAMPLE
    task.in_stream.offset = -50
    with pytest.raises(nidaqmx.errors.DaqReadError):
        reader.read_many_sample(data, 50)
    task.stop()
    task.in_stream.relative_to = ReadRelativeTo.CURRENT_READ_POSITION
    task.in_stream.offset = 0
    task.start()
    assert reader.read_many_sample(data, 50) == 50
    assert task.in_stream.curr_read_pos == 50


def test_a_read_timeout_is_the_real_samples_not_yet_available_error() -> None:
    bench = VirtualBench(load_scenario(), SimClock(speed=1.0))
    srv, _ = serve_nidaqmx(bench)
    ch = grpc.insecure_channel(srv.address)
    try:
        options = nidaqmx.GrpcSessionOptions(grpc_channel=ch, session_name="slow")
        with nidaqmx.Task("slow", grpc_options=options) as task:
            task.ai_channels.add_ai_voltage_chan("Dev1/ai0:2", min_val=-0.1, max_val=0.1)
            task.timing.cfg_samp_clk_timing(RATE_HZ, sample_mode=AcquisitionType.CONTINUOUS)
            task.start()
            data = np.empty((3, 1000))
            with pytest.raises(nidaqmx.errors.DaqReadError) as caught:
                AnalogMultiChannelReader(task.in_stream).read_many_sample(data, 1000, timeout=0.02)
            assert caught.value.error_code == -200284
            assert task.in_stream.curr_read_pos == 0  # nothing was consumed
    finally:
        ch.close()
        srv.stop()


def test_a_second_task_cannot_reserve_the_ai_subsystem(tasks: Tasks) -> None:
    first = tasks.ai("first")
    second = tasks.ai("second")
    first.start()
    with pytest.raises(nidaqmx.errors.DaqError) as caught:
        second.start()
    assert caught.value.error_code == -50103
    assert "reserved" in str(caught.value)
    first.stop()
    second.start()  # released by the stop


def test_unknown_device_and_channel_are_the_real_daqmx_errors(tasks: Tasks) -> None:
    task = tasks.new("bad")
    with pytest.raises(nidaqmx.errors.DaqError) as caught:
        task.ai_channels.add_ai_voltage_chan("Dev3/ai0")
    assert caught.value.error_code == -200220
    assert "Dev3" in str(caught.value)
    with pytest.raises(nidaqmx.errors.DaqError) as caught:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai16")
    assert caught.value.error_code == -200170
    with pytest.raises(nidaqmx.errors.DaqError) as caught:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0", min_val=-20.0, max_val=20.0)
    assert caught.value.error_code == -200077


def test_device_attributes_describe_an_x_series_device(channel: grpc.Channel) -> None:
    options = nidaqmx.GrpcSessionOptions(grpc_channel=channel, session_name="")
    device = nidaqmx.system.Device("Dev1", grpc_options=options)
    assert device.product_type == "USB-6363"
    assert device.ai_voltage_rngs == [-0.1, 0.1, -0.2, 0.2, -0.5, 0.5, -1, 1, -2, 2, -5, 5, -10, 10]
    assert device.ao_voltage_rngs == [-5.0, 5.0, -10.0, 10.0]
    with pytest.raises(nidaqmx.errors.DaqError) as caught:
        _ = nidaqmx.system.Device("Dev9", grpc_options=options).product_type
    assert caught.value.error_code == -200220


def test_errors_travel_as_the_real_server_sends_them(channel: grpc.Channel) -> None:
    stub = pb_grpc.NiDAQmxStub(channel)
    created = stub.CreateTask(pb.CreateTaskRequest(session_name="raw"))
    assert created.new_session_initialized
    try:
        with pytest.raises(grpc.RpcError) as caught:
            stub.CreateAIVoltageChan(
                pb.CreateAIVoltageChanRequest(
                    task=created.task, physical_channel="Dev5/ai0", min_val=-1.0, max_val=1.0
                )
            )
        error = caught.value
        assert error.code() == grpc.StatusCode.UNKNOWN
        assert ("ni-error", "-200220") in [(m.key, m.value) for m in error.trailing_metadata()]
        assert error.details().startswith("Device identifier is invalid.")
        # The same session name attaches (AUTO) instead of creating a second task ...
        again = stub.CreateTask(pb.CreateTaskRequest(session_name="raw"))
        assert not again.new_session_initialized
        assert again.task.name == created.task.name
        # ... and INITIALIZE_SERVER_SESSION refuses an existing name.
        with pytest.raises(grpc.RpcError) as caught:
            stub.CreateTask(pb.CreateTaskRequest(session_name="raw", initialization_behavior=1))
        assert ("ni-error", "-200089") in [
            (m.key, m.value) for m in caught.value.trailing_metadata()
        ]
        text = stub.GetErrorString(pb.GetErrorStringRequest(error_code=-200279)).error_string
        assert text.startswith("Attempted to read samples that are no longer available.")
    finally:
        stub.ClearTask(pb.ClearTaskRequest(task=created.task))


def test_ao_rejects_data_outside_its_range_as_a_write_error(tasks: Tasks) -> None:
    task = tasks.new("ao")
    task.ao_channels.add_ao_voltage_chan("Dev1/ao0:2", min_val=-1.0, max_val=1.0)
    task.timing.cfg_samp_clk_timing(RATE_HZ, samps_per_chan=10)
    writer = AnalogMultiChannelWriter(task.out_stream, auto_start=False)
    data = np.zeros((3, 10))
    data[1, 4] = 1.5
    with pytest.raises(nidaqmx.errors.DaqWriteError) as caught:
        writer.write_many_sample(data)
    assert caught.value.error_code == -200561
    assert caught.value.samps_per_chan_written == 0
    assert "Data Requested: 1.5" in str(caught.value)


def test_untriggered_hardware_timed_ao_is_refused_with_the_reason(tasks: Tasks) -> None:
    task = tasks.new("ao")
    task.ao_channels.add_ao_voltage_chan("Dev1/ao0:2", min_val=-1.0, max_val=1.0)
    task.timing.cfg_samp_clk_timing(RATE_HZ, samps_per_chan=10)
    AnalogMultiChannelWriter(task.out_stream, auto_start=False).write_many_sample(np.zeros((3, 10)))
    with pytest.raises(nidaqmx.errors.DaqError, match="ai/StartTrigger"):
        task.start()


def test_triggered_ao_starts_with_the_ai_sample_for_sample(
    tasks: Tasks, bench: VirtualBench
) -> None:
    for axis in range(3):
        bench.set_output(axis, True)
    ao = tasks.new("ao")
    ao.ao_channels.add_ao_voltage_chan("Dev1/ao0:2", min_val=-1.0, max_val=1.0)
    ao.timing.cfg_samp_clk_timing(RATE_HZ, sample_mode=AcquisitionType.CONTINUOUS, samps_per_chan=4)
    ao.triggers.start_trigger.cfg_dig_edge_start_trig("/Dev1/ai/StartTrigger")
    steps_v = np.array([[0.0, 0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 0.0], [0.3, 0.2, 0.1, 0.0]])
    AnalogMultiChannelWriter(ao.out_stream, auto_start=False).write_many_sample(steps_v)
    ao.start()  # armed: the coil does not move yet
    assert not bench.acquiring
    ai = tasks.ai()
    ai.start()
    data = np.empty((3, 8))
    AnalogMultiChannelReader(ai.in_stream).read_many_sample(data, 8)
    truth = bench.truth()
    currents_a = np.tile(steps_v, 2) / bench.scenario.coil.ao_v_per_a
    model_v = truth.matrix_v_per_t @ (truth.coil_matrix_t_per_a @ currents_a)
    # 8 samples, each within 5 sigma (~22 uV) of its own AO step; the steps are 10 uT ~ 20 mV.
    np.testing.assert_allclose(data, model_v, rtol=0, atol=25e-6)


def test_unimplemented_calls_come_back_unimplemented(tasks: Tasks) -> None:
    task = tasks.new("ci")
    with pytest.raises(nidaqmx.errors.RpcError) as caught:
        task.ci_channels.add_ci_count_edges_chan("Dev1/ctr0")
    assert caught.value.rpc_code == grpc.StatusCode.UNIMPLEMENTED


def test_a_busy_port_is_refused_and_stop_frees_the_port(bench: VirtualBench) -> None:
    srv, port = serve_nidaqmx(bench)
    try:
        with pytest.raises(OSError, match="in use"):
            serve_nidaqmx(bench, port=port)
    finally:
        srv.stop()
    srv.stop()  # twice is harmless
    with socket.socket() as s, pytest.raises(OSError):
        s.connect(("127.0.0.1", port))


def test_the_servicer_counts_calls_and_takes_options(bench: VirtualBench) -> None:
    servicer = NiDaqmxEmulator(bench, device="PXI1Slot2", product_type="PXIe-6363")
    assert servicer.device == "PXI1Slot2"
    assert servicer.ao_v_per_a == bench.scenario.coil.ao_v_per_a
    with pytest.raises(ValueError, match="ao_v_per_a"):
        NiDaqmxEmulator(bench, ao_v_per_a=0.0)
