"""The NI-DAQmx DAQ driver: three-channel continuous AI, optional hardware-timed AO, over nidaqmx.

It runs on a local NI-DAQmx driver or, through the ``grpc`` extra of nidaqmx, against an NI gRPC
Device Server (a real one next to the hardware, or the emulated one in
``instruments.emulators.nidaq_grpc``). The wire calls, the error mapping and how to point it at a
server are in docs/nidaqmx.md.

Acquisition: one AI task, continuous sample clock, a PC buffer of ``buffer_s`` seconds in
"overwrite unread samples" mode so that an overrun is counted and the acquisition goes on. Each
block is read with ``AnalogMultiChannelReader.read_many_sample`` into a freshly allocated (3, n)
float64 array that the returned ``Block`` then owns. Sample ``k`` (counted from ``start()``) is
stamped ``t_start + k / rate_hz``: the sample clock fixes the spacing, and ``t_start`` is the
injected clock's reading at the middle of the AI StartTask call.

AO: an AO task armed with a digital start trigger on ``/<device>/ai/StartTrigger``, so that the
waveform's first sample and the first AI sample share one hardware edge; ``stop()`` writes 0 V on
every AO channel before it returns.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from typing import Any, Literal, NoReturn

import grpc
import nidaqmx
import nidaqmx.errors
import numpy as np
from nidaqmx.constants import (
    AcquisitionType,
    Edge,
    OverwriteMode,
    ReadRelativeTo,
    RegenerationMode,
    TerminalConfiguration,
)
from nidaqmx.stream_readers import AnalogMultiChannelReader
from nidaqmx.stream_writers import AnalogMultiChannelWriter

from instruments.errors import (
    ConfigError,
    DaqBusyError,
    DaqError,
    DaqOverflowError,
    DaqTimeoutError,
    DaqUnavailableError,
)
from instruments.interfaces import Block, Clock, Float64Array, Terminal

# DAQmx status codes this driver treats specially (nidaqmx.error_codes.DAQmxErrors).
SAMPLES_NO_LONGER_AVAILABLE = -200279
INPUT_FIFO_OVERFLOW = -200010
INPUT_FIFO_OVERFLOW_2 = -200361
SAMPLES_NOT_YET_AVAILABLE = -200284
RESOURCE_RESERVED = -50103
OVERFLOW_CODES = frozenset(
    {SAMPLES_NO_LONGER_AVAILABLE, INPUT_FIFO_OVERFLOW, INPUT_FIFO_OVERFLOW_2}
)

_TERMINALS: dict[str, TerminalConfiguration] = {
    "differential": TerminalConfiguration.DIFF,
    "rse": TerminalConfiguration.RSE,
    "nrse": TerminalConfiguration.NRSE,
    "pseudodifferential": TerminalConfiguration.PSEUDO_DIFF,
}
_SIM_HINT = "or use the simulated bench instead (--bench sim)"
_DEFAULT_BLOCK_S = 0.1
# gRPC's 4 MB default would cap a read at about 170 k samples on three channels.
_MAX_MESSAGE_BYTES = 256 * 1024 * 1024


class _MonotonicClock:
    """The host's monotonic clock, the default time base of a real DAQ."""

    def now(self) -> float:
        """Return seconds from an arbitrary origin (monotonic)."""
        return time.monotonic()

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds."""
        time.sleep(max(0.0, duration_s))


class NiDaqmxLink:
    """The way to NI-DAQmx: the local driver, or an NI gRPC Device Server at ``grpc_address``.

    Args:
        grpc_address: ``host:port`` of an NI gRPC Device Server; None uses the local driver.
        on_session: called with the name of every task created on a gRPC server (a server
            keeps a task whose client died; whoever knows its name can clear it).
    """

    def __init__(
        self, grpc_address: str | None = None, on_session: Callable[[str], None] | None = None
    ) -> None:
        self.grpc_address = grpc_address
        self._on_session = on_session
        self._channel: grpc.Channel | None = None
        if grpc_address is not None:
            if not grpc_address or ":" not in grpc_address:
                raise ConfigError(
                    f"grpc_address = {grpc_address!r} must be 'host:port' of an NI gRPC Device "
                    "Server, for example '127.0.0.1:31763'."
                )
            self._channel = grpc.insecure_channel(
                grpc_address,
                options=[
                    ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
                    ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
                ],
            )

    def describe(self) -> str:
        """Return where the driver talks to NI-DAQmx, for messages."""
        if self.grpc_address is None:
            return "the local NI-DAQmx driver"
        return f"the NI gRPC Device Server at {self.grpc_address}"

    def _options(self, session_name: str) -> nidaqmx.GrpcSessionOptions | None:
        if self._channel is None:
            return None
        return nidaqmx.GrpcSessionOptions(grpc_channel=self._channel, session_name=session_name)

    def new_task(self, role: str) -> nidaqmx.Task:
        """Create a DAQmx task with a unique name (its gRPC session name, too)."""
        if self.grpc_address is not None and self._channel is None:
            raise DaqError(f"the link to {self.describe()} is closed; create a new NiDaq.")
        # A unique name: with a shared session name a second task would attach to the first.
        name = f"fluxcal-{role}-{uuid.uuid4().hex[:8]}"
        if self._channel is not None and self._on_session is not None:
            self._on_session(name)  # before it exists: a death right after leaves no orphan
        return nidaqmx.Task(name, grpc_options=self._options(name))

    def device(self, name: str) -> nidaqmx.system.Device:
        """Return the nidaqmx Device object for ``name`` on this link."""
        return nidaqmx.system.Device(name, grpc_options=self._options(""))

    def close(self) -> None:
        """Close the gRPC channel (if any)."""
        if self._channel is not None:
            self._channel.close()
            self._channel = None


def map_daqmx_error(exc: BaseException, *, doing: str, where: str) -> DaqError:
    """Translate a nidaqmx exception into the matching fluxcal DaqError (message says what to do).

    Overflow (-200279, -200361, -200010) is mapped to DaqOverflowError here without a sample
    count; ``NiDaq.read`` counts the lost samples itself before it raises.
    """
    if isinstance(exc, DaqError):
        return exc
    if isinstance(exc, nidaqmx.errors.DaqNotFoundError | nidaqmx.errors.DaqNotSupportedError):
        return DaqUnavailableError(
            f"Cannot {doing}: there is no NI-DAQmx driver on this machine ({exc}) and no NI gRPC "
            "Device Server was given. Install NI-DAQmx, give the address of a server (grpc_address,"
            ' or grpc = "host:port" in the [daq] section of the bench file), '
            f"{_SIM_HINT}."
        )
    if isinstance(exc, nidaqmx.errors.RpcError):
        if exc.rpc_code == grpc.StatusCode.UNAVAILABLE:
            return DaqUnavailableError(
                f"Cannot {doing}: {where} does not answer ({exc.description}). Start the server "
                "(fluxcal bench --daq-listen HOST:PORT serves an emulated one), check the address, "
                f"{_SIM_HINT}."
            )
        return DaqError(f"Cannot {doing}: {where} failed the call: {exc}")
    if isinstance(exc, nidaqmx.errors.DaqError):
        code = exc.error_code
        text = f"Cannot {doing} on {where}: DAQmx error {code}: {_first_line(str(exc))}"
        if code in OVERFLOW_CODES:
            return DaqOverflowError(text + " Raise buffer_s, or read more often.")
        if code == SAMPLES_NOT_YET_AVAILABLE:
            return DaqTimeoutError(
                text + " Give the read a longer timeout_s, or check the sample clock and trigger."
            )
        if code == RESOURCE_RESERVED:
            return DaqBusyError(
                text + " Another task or program holds the device; stop it (NI MAX, another "
                "fluxcal) and try again."
            )
        return DaqError(text + f"\nFull DAQmx message:\n{exc}")
    return DaqError(f"Cannot {doing} on {where}: {type(exc).__name__}: {exc}")


def _first_line(message: str) -> str:
    return message.strip().splitlines()[0] if message.strip() else "(no message)"


class NiDaq:
    """A three-channel NI-DAQmx DAQ (continuous AI) with optional hardware-timed AO.

    Args:
        device: the NI device name, for example "Dev1".
        channels: the three AI physical channels on ``device``, in sensor-output order.
        grpc_address: "host:port" of an NI gRPC Device Server; None uses the local driver.
        terminal: AI terminal configuration.
        rate_hz: default sample rate until ``configure`` says otherwise.
        range_v: default input range, +/- volts, or "auto".
        expected_max_v: the largest |V| expected, for ``range_v="auto"``.
        buffer_s: PC buffer length in seconds of acquisition.
        block_size: default samples per ``read``; None gives 0.1 s of samples.
        ao_channels: AO physical channels (one per coil axis), or None for no AO.
        ao_range_v: AO output range, +/- volts.
        clock: the time base for sample timestamps (default: the host's monotonic clock).
        link: an open NiDaqmxLink; built from ``grpc_address`` when None.
        on_session: see ``NiDaqmxLink`` (used when ``link`` is None).
    """

    def __init__(
        self,
        device: str = "Dev1",
        channels: tuple[str, ...] = ("ai0", "ai1", "ai2"),
        *,
        grpc_address: str | None = None,
        terminal: Terminal = "differential",
        rate_hz: float = 1000.0,
        range_v: float | Literal["auto"] = "auto",
        expected_max_v: float | None = None,
        buffer_s: float = 10.0,
        block_size: int | None = None,
        ao_channels: tuple[str, ...] | None = None,
        ao_range_v: float = 10.0,
        clock: Clock | None = None,
        link: NiDaqmxLink | None = None,
        on_session: Callable[[str], None] | None = None,
    ) -> None:
        if not device or "/" in device:
            raise ConfigError(f"device = {device!r} must be an NI device name such as 'Dev1'.")
        channels = tuple(channels)
        if len(channels) != 3 or len(set(channels)) != 3 or not all(channels):
            raise ConfigError(
                f"channels = {channels!r} must name three different AI channels, e.g. "
                "('ai0', 'ai1', 'ai2')."
            )
        if not (math.isfinite(buffer_s) and buffer_s >= 1.0):
            raise ConfigError(f"buffer_s = {buffer_s} must be at least 1 s of acquisition.")
        if ao_channels is not None:
            ao_channels = tuple(ao_channels)
            if not ao_channels or len(set(ao_channels)) != len(ao_channels):
                raise ConfigError(f"ao_channels = {ao_channels!r} must name distinct AO channels.")
        if not (math.isfinite(ao_range_v) and ao_range_v > 0):
            raise ConfigError(f"ao_range_v = {ao_range_v} must be a positive number of volts.")
        self._device = device
        self._channels = channels
        self._ao_channels = ao_channels
        self._ao_range_v = float(ao_range_v)
        self._buffer_s = float(buffer_s)
        self._clock: Clock = clock if clock is not None else _MonotonicClock()
        self._link = link if link is not None else NiDaqmxLink(grpc_address, on_session)
        self._where = self._link.describe()

        self._defaults: dict[str, Any] = {
            "rate_hz": rate_hz,
            "range_v": range_v,
            "expected_max_v": expected_max_v,
            "terminal": terminal,
            "block_size": block_size,
        }
        self._rate_hz = float(rate_hz)
        self._range_v = float("nan")
        self._terminal: Terminal = terminal
        self._block_size = 0
        self._ai_task: nidaqmx.Task | None = None
        self._reader: AnalogMultiChannelReader | None = None
        self._ao_task: nidaqmx.Task | None = None
        self._ao_pending: tuple[Float64Array, float] | None = None
        self._running = False
        self._closed = False
        self._broken: str | None = None
        self._t_start_s = 0.0
        self._next_index = 0
        self._lost = 0
        self._carry: tuple[int, Float64Array] | None = None
        self._ai_ranges_v: tuple[float, ...] = ()
        self._identity = ""
        try:
            self._probe_device()
        except BaseException:
            self._link.close()
            raise

    # -- properties of the Daq Protocol ---------------------------------------------------------
    @property
    def channels(self) -> tuple[str, ...]:
        """The three AI physical channels, in the order of the block's rows."""
        return self._channels

    @property
    def rate_hz(self) -> float:
        """The sample rate in use (as the device coerced it), samples per second per channel."""
        return self._rate_hz

    @property
    def range_v(self) -> float:
        """The input range in use, +/- volts (NaN before ``configure``)."""
        return self._range_v

    @property
    def terminal(self) -> Terminal:
        """The AI terminal configuration in use."""
        return self._terminal

    @property
    def block_size(self) -> int:
        """Samples per channel a ``read()`` returns by default."""
        return self._block_size

    @property
    def lost_samples(self) -> int:
        """Samples per channel lost since ``start()`` (overwritten, overflowed or timed out)."""
        return self._lost

    @property
    def has_ao(self) -> bool:
        """True when AO channels were given, so ``set_ao_waveform`` can drive the coil."""
        return self._ao_channels is not None

    @property
    def ai_ranges_v(self) -> tuple[float, ...]:
        """The device's AI input ranges, +/- volts, ascending."""
        return self._ai_ranges_v

    def identify(self) -> str:
        """Return the device's product type, name and serial number and how it is reached."""
        return self._identity

    # -- configuration --------------------------------------------------------------------------
    def _call(self, doing: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (nidaqmx.errors.Error, nidaqmx.errors.RpcError) as exc:
            raise map_daqmx_error(exc, doing=doing, where=self._where) from exc

    def _probe_device(self) -> None:
        device = self._call(f"open the NI device {self._device!r}", self._link.device, self._device)
        doing = f"query the NI device {self._device!r}"
        product = self._call(doing, lambda: device.product_type)
        serial = self._call(doing, lambda: device.serial_num)
        pairs = self._call(doing, lambda: list(device.ai_voltage_rngs))
        ranges = sorted({abs(float(v)) for v in pairs[1::2] if float(v) > 0})
        if not ranges:
            raise DaqError(f"{self._device} on {self._where} reports no AI voltage ranges.")
        self._ai_ranges_v = tuple(ranges)
        self._identity = f"NI {product} {self._device} (serial {serial:#010x}) via {self._where}"

    def choose_range_v(self, expected_max_v: float | None) -> float:
        """Return the smallest AI range (+/- V) of the device that holds ``expected_max_v``."""
        if expected_max_v is None:
            return self._ai_ranges_v[-1]
        if not (math.isfinite(expected_max_v) and expected_max_v >= 0):
            raise ConfigError(f"expected_max_v = {expected_max_v} must be a finite value >= 0 V.")
        for r in self._ai_ranges_v:
            if expected_max_v <= r:
                return r
        raise ConfigError(
            f"expected_max_v = {expected_max_v} V exceeds the largest AI range "
            f"+/-{self._ai_ranges_v[-1]} V of {self._device}; attenuate the signal."
        )

    def configure(
        self,
        *,
        rate_hz: float,
        range_v: float | Literal["auto"] = "auto",
        expected_max_v: float | None = None,
        terminal: Terminal = "differential",
        block_size: int | None = None,
    ) -> None:
        """Configure the acquisition; ``auto`` picks the smallest range above ``expected_max_v``."""
        self._check_open()
        if self._running:
            raise DaqError(f"{self._device} is acquiring; stop() before configure().")
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz = {rate_hz} must be a positive number of samples/s.")
        if terminal not in _TERMINALS:
            raise ConfigError(f"terminal = {terminal!r} must be one of {sorted(_TERMINALS)}.")
        if range_v == "auto":
            chosen_v = self.choose_range_v(expected_max_v)
        elif isinstance(range_v, int | float) and math.isfinite(range_v) and range_v > 0:
            chosen_v = float(range_v)
            if chosen_v > self._ai_ranges_v[-1]:
                raise ConfigError(
                    f"range_v = {range_v} V exceeds the largest AI range "
                    f"+/-{self._ai_ranges_v[-1]} V of {self._device}."
                )
        else:
            raise ConfigError(
                f'range_v = {range_v!r} must be a positive number of volts or "auto".'
            )
        if block_size is None:
            block_size = max(1, round(rate_hz * _DEFAULT_BLOCK_S))
        if not (isinstance(block_size, int) and block_size > 0):
            raise ConfigError(f"block_size = {block_size!r} must be a positive integer.")
        buffer_samples = max(math.ceil(self._buffer_s * rate_hz), 2 * block_size)

        self._clear_ai_task()
        doing = f"configure AI on {self._device}"
        task = self._call(doing, self._link.new_task, "ai")
        try:
            for ch in self._channels:
                self._call(
                    doing,
                    task.ai_channels.add_ai_voltage_chan,
                    self._physical(ch),
                    terminal_config=_TERMINALS[terminal],
                    min_val=-chosen_v,
                    max_val=chosen_v,
                )
            self._call(
                doing,
                task.timing.cfg_samp_clk_timing,
                float(rate_hz),
                sample_mode=AcquisitionType.CONTINUOUS,
                samps_per_chan=buffer_samples,
            )
            stream = task.in_stream
            self._call(doing, setattr, stream, "input_buf_size", buffer_samples)
            # Overwrite mode keeps the acquisition running through an overrun; read() then
            # counts what was overwritten and resumes at the most recent samples.
            self._call(doing, setattr, stream, "overwrite", OverwriteMode.OVERWRITE_UNREAD_SAMPLES)
            actual_rate_hz = float(self._call(doing, lambda: task.timing.samp_clk_rate))
            actual_range_v = float(self._call(doing, lambda: task.ai_channels[0].ai_rng_high))
        except BaseException:
            self._close_task_quietly(task)
            raise
        self._ai_task = task
        self._reader = AnalogMultiChannelReader(stream)
        self._rate_hz = actual_rate_hz
        self._range_v = actual_range_v
        self._terminal = terminal
        self._block_size = block_size

    def _physical(self, channel: str) -> str:
        return channel if "/" in channel else f"{self._device}/{channel}"

    def set_ao_waveform(self, waveform_v: Float64Array, rate_hz: float) -> None:
        """Queue a (n_ao, N) AO waveform (volts) that starts together with the next ``start()``."""
        self._check_open()
        if self._ao_channels is None:
            raise ConfigError(
                f"{self._device} was opened without ao_channels; give ao_channels=('ao0', 'ao1', "
                "'ao2') to drive the coil from the DAQ."
            )
        wave = np.array(waveform_v, dtype=np.float64, copy=True)
        n_ao = len(self._ao_channels)
        if wave.ndim != 2 or wave.shape[0] != n_ao or wave.shape[1] < 2:
            raise ConfigError(
                f"waveform_v has shape {wave.shape}; it must be ({n_ao}, N >= 2), one row per AO "
                f"channel {self._ao_channels}."
            )
        if not np.all(np.isfinite(wave)):
            raise ConfigError("waveform_v contains NaN or inf; every AO sample must be finite.")
        peak = float(np.max(np.abs(wave)))
        if peak > self._ao_range_v:
            raise ConfigError(
                f"waveform_v reaches {peak:.4g} V, outside the AO range +/-{self._ao_range_v} V."
            )
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz = {rate_hz} must be a positive AO sample rate.")
        if self._running:
            raise DaqError(f"{self._device} is acquiring; set the AO waveform before start().")
        self._ao_pending = (np.ascontiguousarray(wave), float(rate_hz))

    # -- acquisition ----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the acquisition (and the queued AO waveform on the same start trigger)."""
        self._check_open()
        if self._running:
            raise DaqError(f"{self._device} is already acquiring; stop() first.")
        if self._ai_task is None:
            self.configure(**self._defaults)
        assert self._ai_task is not None
        self._lost = 0
        self._next_index = 0
        self._carry = None
        self._broken = None
        if self._ao_pending is not None:
            self._arm_ao(*self._ao_pending)
            self._ao_pending = None
        try:
            self._call(f"start AI on {self._device}", self._ai_task.start)
        except BaseException:
            self._stop_ao()
            raise
        # Sample 0 was taken while StartTask ran, so its end bounds the start from above; the
        # reads lower that bound (``_refine_start``): a sample cannot be read before it exists.
        self._t_start_s = self._clock.now()
        self._running = True

    def _arm_ao(self, wave: Float64Array, rate_hz: float) -> None:
        assert self._ao_channels is not None
        doing = f"arm the AO waveform on {self._device}"
        task = self._call(doing, self._link.new_task, "ao")
        self._ao_task = task
        try:
            for ch in self._ao_channels:
                self._call(
                    doing,
                    task.ao_channels.add_ao_voltage_chan,
                    self._physical(ch),
                    min_val=-self._ao_range_v,
                    max_val=self._ao_range_v,
                )
            self._call(
                doing,
                task.timing.cfg_samp_clk_timing,
                rate_hz,
                sample_mode=AcquisitionType.CONTINUOUS,
                samps_per_chan=wave.shape[1],
            )
            self._call(
                doing, setattr, task.out_stream, "regen_mode", RegenerationMode.ALLOW_REGENERATION
            )
            self._call(
                doing,
                task.triggers.start_trigger.cfg_dig_edge_start_trig,
                f"/{self._device}/ai/StartTrigger",
                trigger_edge=Edge.RISING,
            )
            writer = AnalogMultiChannelWriter(task.out_stream, auto_start=False)
            self._call(doing, writer.write_many_sample, wave)
            self._call(doing, task.start)  # armed: waits for the AI start trigger
        except BaseException:
            self._stop_ao()
            raise

    def read(self, n: int | None = None, timeout_s: float = 10.0) -> Block:
        """Return the next ``n`` samples (default: the block size), blocking until they exist."""
        self._check_open()
        if not self._running:
            raise DaqError(f"{self._device} is not acquiring; call start() before read().")
        if n is None:
            n = self._block_size
        if not (isinstance(n, int) and n > 0):
            raise ConfigError(f"n = {n!r} must be a positive number of samples.")
        if not (math.isfinite(timeout_s) and timeout_s >= 0):
            raise ConfigError(f"timeout_s = {timeout_s} must be a finite number of seconds >= 0.")
        if self._broken is not None:
            raise DaqOverflowError(self._broken)

        parts: list[Float64Array] = []
        first_index: int | None = None
        if self._carry is not None:
            carry_first, carry = self._carry
            take = min(n, carry.shape[1])
            parts.append(carry[:, :take])
            first_index = carry_first
            self._carry = (carry_first + take, carry[:, take:]) if take < carry.shape[1] else None
        missing = n - sum(p.shape[1] for p in parts)
        if missing:
            index, data = self._read_task(missing, timeout_s)
            self._refine_start(index + missing - 1)
            if first_index is None:
                first_index = index
            parts.append(data)
        data_v = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        assert first_index is not None
        return Block(
            t0_s=self._t_start_s + first_index / self._rate_hz,
            rate_hz=self._rate_hz,
            data_v=np.ascontiguousarray(data_v),
            first_index=first_index,
        )

    def _refine_start(self, last_index: int) -> None:
        """Move the start time earlier when a read proves sample ``last_index`` already existed.

        The start is only estimated (during a slow StartTask call on a loaded machine, or over
        a network, the estimate can be late by the call's duration). Sample k was taken at
        t_start + k / rate, and it is in our hands by now, so t_start <= now - k / rate: each
        read bounds the start from above, and a blocking read that returns as its last sample
        arrives bounds it to within the read's latency.
        """
        bound = self._clock.now() - last_index / self._rate_hz
        if bound < self._t_start_s:
            self._t_start_s = bound

    def _read_task(self, n: int, timeout_s: float) -> tuple[int, Float64Array]:
        assert self._reader is not None
        # Each block owns its array: a consumer on another thread never sees it overwritten.
        data = np.empty((3, n), dtype=np.float64)
        try:
            self._reader.read_many_sample(data, number_of_samples_per_channel=n, timeout=timeout_s)
        except nidaqmx.errors.DaqError as exc:
            code = exc.error_code
            if code == SAMPLES_NO_LONGER_AVAILABLE:
                self._resume_after_overwrite(n, timeout_s, exc)
            if code in (INPUT_FIFO_OVERFLOW, INPUT_FIFO_OVERFLOW_2):
                self._fail_on_fifo_overflow(exc)
            if code == SAMPLES_NOT_YET_AVAILABLE:
                self._account_partial_read()
            raise map_daqmx_error(
                exc, doing=f"read AI on {self._device}", where=self._where
            ) from exc
        except nidaqmx.errors.RpcError as exc:
            raise map_daqmx_error(
                exc, doing=f"read AI on {self._device}", where=self._where
            ) from exc
        index = self._next_index
        self._next_index += n
        return index, data

    def _resume_after_overwrite(self, n: int, timeout_s: float, exc: Exception) -> NoReturn:
        """Count the overwritten samples, resume at the most recent ones, raise DaqOverflowError."""
        assert self._ai_task is not None and self._reader is not None
        stream = self._ai_task.in_stream
        data = np.empty((3, n), dtype=np.float64)
        try:
            try:
                stream.relative_to = ReadRelativeTo.MOST_RECENT_SAMPLE
                stream.offset = -n
                self._reader.read_many_sample(
                    data, number_of_samples_per_channel=n, timeout=timeout_s
                )
                position = int(stream.curr_read_pos)
            finally:
                stream.relative_to = ReadRelativeTo.CURRENT_READ_POSITION
                stream.offset = 0
        except (nidaqmx.errors.Error, nidaqmx.errors.RpcError) as again:
            self._fail_on_fifo_overflow(exc, also=again)
        first = position - n
        lost = first - self._next_index
        if lost <= 0:
            # Cannot tell how many: never report zero for an overwrite.
            lost = max(1, self._estimated_missing())
        old = self._next_index
        self._lost += lost
        # The recovered samples are real data: the next read() returns them.
        self._carry = (first, data)
        self._next_index = position
        raise DaqOverflowError(
            f"{self._device} on {self._where}: DAQmx error {SAMPLES_NO_LONGER_AVAILABLE}: samples "
            f"{old}..{first - 1} were overwritten before they were read ({lost} samples per "
            f"channel lost, {self._lost} since start); reading resumes at sample {first}. Raise "
            f"buffer_s (now {self._buffer_s} s) or read more often."
        ) from exc

    def _estimated_missing(self) -> int:
        elapsed_s = self._clock.now() - self._t_start_s
        return round(elapsed_s * self._rate_hz) - self._next_index

    def _fail_on_fifo_overflow(self, exc: Exception, also: Exception | None = None) -> NoReturn:
        lost = max(1, self._estimated_missing())
        self._lost += lost
        detail = f"{_first_line(str(exc))}" + (f"; resuming failed: {also}" if also else "")
        self._broken = (
            f"{self._device} on {self._where} overflowed and stopped acquiring "
            f"(DAQmx error {getattr(exc, 'error_code', '?')}: {detail}). About {lost} samples per "
            f"channel are lost, estimated from the clock; stop() and start() again, and lower "
            "the sample rate or the load on the bus."
        )
        raise DaqOverflowError(self._broken) from exc

    def _account_partial_read(self) -> None:
        """After a timeout, count any samples the driver consumed but could not return."""
        assert self._ai_task is not None
        try:
            position = int(self._ai_task.in_stream.curr_read_pos)
        except (nidaqmx.errors.Error, nidaqmx.errors.RpcError):
            return
        if position > self._next_index:
            self._lost += position - self._next_index
            self._next_index = position

    def stop(self) -> None:
        """Stop the acquisition and the AO, and leave every AO channel at 0 V."""
        if self._closed:
            return
        errors: list[BaseException] = []
        if self._ai_task is not None and self._running:
            try:
                self._call(f"stop AI on {self._device}", self._ai_task.stop)
            except DaqError as exc:
                errors.append(exc)
        self._running = False
        try:
            self._stop_ao()
        except DaqError as exc:
            errors.append(exc)
        if errors:
            raise errors[0]

    def _stop_ao(self) -> None:
        task, self._ao_task = self._ao_task, None
        if task is None:
            return
        try:
            self._close_task_quietly(task)
        finally:
            self._zero_ao()

    def _zero_ao(self) -> None:
        """Write 0 V to every AO channel (an on-demand write), so the coil current returns to 0."""
        assert self._ao_channels is not None
        doing = f"set the AO channels of {self._device} to 0 V"
        task = self._call(doing, self._link.new_task, "ao-zero")
        try:
            for ch in self._ao_channels:
                self._call(
                    doing,
                    task.ao_channels.add_ao_voltage_chan,
                    self._physical(ch),
                    min_val=-self._ao_range_v,
                    max_val=self._ao_range_v,
                )
            writer = AnalogMultiChannelWriter(task.out_stream, auto_start=True)
            self._call(doing, writer.write_one_sample, np.zeros(len(self._ao_channels)))
        finally:
            self._close_task_quietly(task)

    @staticmethod
    def _close_task_quietly(task: nidaqmx.Task) -> None:
        try:
            task.close()
        except (nidaqmx.errors.Error, nidaqmx.errors.RpcError):
            pass

    def _clear_ai_task(self) -> None:
        task, self._ai_task, self._reader = self._ai_task, None, None
        if task is not None:
            self._close_task_quietly(task)

    def close(self) -> None:
        """Stop, release the tasks and close the link; safe to call twice."""
        if self._closed:
            return
        try:
            self.stop()
        finally:
            self._clear_ai_task()
            self._closed = True
            self._link.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DaqError(f"{self._device} driver is closed; create a new NiDaq.")

    def __enter__(self) -> NiDaq:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
