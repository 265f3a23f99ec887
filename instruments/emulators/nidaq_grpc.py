"""An emulated NI gRPC Device Server: the NiDAQmx gRPC service, backed by the virtual bench.

It implements, from the stubs that ship inside nidaqmx (``nidaqmx._stubs.nidaqmx_pb2_grpc``), the
calls the real ``nidaqmx`` client makes when our ``NiDaq`` driver runs a continuous three-channel
AI task and a triggered AO task (the list is in docs/nidaqmx.md), so the unmodified nidaqmx library
code talks to it over a real socket. The emulated device is an X Series multifunction DAQ
(``USB-6363`` by default): AI ranges +/-0.1 .. 10 V, a 100 MHz timebase, ``ai0..ai15``,
``ao0..ao3``.

Wiring: ``ai0``, ``ai1``, ``ai2`` carry the sensor's outputs 1, 2, 3 (the bench's rows); other AI
channels read 0 V. ``ao0``, ``ao1``, ``ao2`` program the coil supply's x, y, z currents at
``1 / ao_v_per_a`` amperes per volt, and only while an acquisition runs (the bench's AO model:
AI sample k sees AO sample k); an AO task must therefore be started by ``/<dev>/ai/StartTrigger``.

Errors go back as the real server sends them: gRPC status UNKNOWN, the DAQmx description as the
details, and the DAQmx status code in the trailing metadata ``ni-error`` (plus
``ni-samps-per-chan-read`` for reads), which nidaqmx's gRPC interpreter turns into the same
``DaqError`` / ``DaqReadError`` with the same ``error_code`` a local driver raises.

Reads are served on demand: a read takes its samples from ``bench.acquire`` (which paces them on
the bench clock); a read relative to the most recent sample first takes the samples it reaches
back over from the bench, so they are the newest the bench has produced.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any, Protocol

import grpc
import numpy as np
from nidaqmx._stubs import nidaqmx_pb2 as pb
from nidaqmx._stubs import nidaqmx_pb2_grpc as pb_grpc
from nidaqmx.utils import flatten_channel_string, unflatten_channel_string

from instruments.errors import (
    CoilLimitError,
    DaqOverflowError,
    DaqTimeoutError,
    InstrumentError,
)
from instruments.interfaces import Block, Float64Array

# -- DAQmx status codes (nidaqmx.error_codes.DAQmxErrors) ----------------------------------------
RESOURCE_RESERVED = -50103
SAMPLES_NO_LONGER_AVAILABLE = -200279
SAMPLES_NOT_YET_AVAILABLE = -200284
INVALID_DEVICE_ID = -200220
PHYSICAL_CHAN_DOES_NOT_EXIST = -200170
INVALID_TASK = -200088
DUPLICATE_TASK = -200089
INVALID_ATTRIBUTE_VALUE = -200077
ATTRIBUTE_NOT_SUPPORTED = -200452
INVALID_AO_DATA_WRITE = -200561
READ_BUFFER_TOO_SMALL = -200229
INVALID_ROUTING_SOURCE = -89120
DEV_CANNOT_BE_ACCESSED = -201003
CAN_NOT_PERFORM_OP_WHEN_NO_CHANS_IN_TASK = -200478
MULTI_CHAN_TYPES_IN_TASK = -200559
OUTPUT_BUFFER_EMPTY = -200462
NEGATIVE_READ_SAMPLE_NUMBER = -200277
CHAN_NOT_IN_TASK = -200486

# -- DAQmx constants (nidaqmx.constants) ---------------------------------------------------------
_TERM_DEFAULT, _TERM_RSE, _TERM_NRSE, _TERM_DIFF, _TERM_PSEUDO = -1, 10083, 10078, 10106, 12529
_CONTINUOUS, _FINITE = 10123, 10178
_REL_FIRST, _REL_CURRENT, _REL_MOST_RECENT = 10424, 10425, 10428
_OVERWRITE, _DO_NOT_OVERWRITE = 10252, 10159
_ALLOW_REGEN = 10097
_GROUP_BY_CHANNEL = 0
_SAMP_CLK_TIMING = 10388
_ON_DEMAND_TIMING = 10390
_TRIG_NONE, _TRIG_DIG_EDGE = 10230, 10150
_EDGE_RISING = 10280
_X_SERIES_DAQ = 15858
_TASK_START, _TASK_STOP, _TASK_ABORT, _TASK_UNRESERVE = 0, 1, 6, 5

_TIMEBASE_HZ = 100e6
_AI_RANGES_V = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
_AO_RANGES_V = (5.0, 10.0)
_AI_MAX_MULTI_CHAN_RATE_HZ = 1e6
_DRIVER_VERSION = (24, 5, 0)

_MESSAGES = {
    RESOURCE_RESERVED: "The specified resource is reserved. The operation could not be completed "
    "as specified.",
    SAMPLES_NO_LONGER_AVAILABLE: "Attempted to read samples that are no longer available. The "
    "requested sample was previously available, but has since been overwritten.\n\nIncreasing "
    "the buffer size, reading the data more frequently, or specifying a fixed number of samples "
    "to read instead of reading all available samples might correct the problem.",
    SAMPLES_NOT_YET_AVAILABLE: "Some or all of the samples requested have not yet been "
    "acquired.\n\nTo wait for the samples to become available use a longer read timeout or read "
    "later in your program. To make the samples available sooner, increase the sample rate. If "
    "your task uses a start trigger, make sure that your start trigger is configured correctly. "
    "It is also possible that you configured the task for external timing, and no clock was "
    "supplied. If this is the case, supply an external clock.",
    INVALID_DEVICE_ID: "Device identifier is invalid.",
    PHYSICAL_CHAN_DOES_NOT_EXIST: "Physical channel specified does not exist on this device.\n\n"
    "Refer to the documentation for channels available on this device.",
    INVALID_TASK: "Task specified is invalid or does not exist.",
    DUPLICATE_TASK: "Task cannot be created because a task with this name already exists.",
    INVALID_ATTRIBUTE_VALUE: "Requested value is not a supported value for this property. The "
    "property value may be invalid because it conflicts with another property.",
    ATTRIBUTE_NOT_SUPPORTED: "Specified property is not supported by the device or is not "
    "applicable to the task.",
    INVALID_AO_DATA_WRITE: "Attempted writing analog data that is too large or too small.",
    READ_BUFFER_TOO_SMALL: "Buffer is too small to fit read data.",
    INVALID_ROUTING_SOURCE: "Source terminal to be routed could not be found on the device.",
    DEV_CANNOT_BE_ACCESSED: "Device cannot be accessed.",
    CAN_NOT_PERFORM_OP_WHEN_NO_CHANS_IN_TASK: "Cannot perform this operation when there are no "
    "channels in the task.",
    MULTI_CHAN_TYPES_IN_TASK: "Different channel types cannot be mixed in the same task.",
    NEGATIVE_READ_SAMPLE_NUMBER: "The sample to read is before the first sample acquired: the "
    "combination of RelativeTo and Offset points before the start of the acquisition.",
}


class Bench(Protocol):
    """What the emulator needs of the virtual bench (``instruments.sim.VirtualBench``)."""

    @property
    def lost_samples(self) -> int: ...

    def start_acquisition(self, rate_hz: float, range_v: float) -> None: ...

    def acquire(self, n: int, timeout_s: float | None = None) -> Block: ...

    def now(self) -> float: ...

    def stop_acquisition(self) -> None: ...

    def set_ao_waveform(self, currents_a: Float64Array, rate_hz: float) -> None: ...


class _Fault(Exception):
    """A DAQmx error to send back; ``samps_read`` / ``samps_written`` add their metadata."""

    def __init__(
        self,
        code: int,
        detail: str = "",
        *,
        samps_read: int | None = None,
        samps_written: int | None = None,
    ) -> None:
        self.code = code
        self.detail = detail
        self.samps_read = samps_read
        self.samps_written = samps_written
        super().__init__(code, detail)


@dataclass
class _Chan:
    name: str  # virtual channel name
    physical: str  # "ai0", "ao2"
    kind: str  # "ai" | "ao"
    min_v: float
    max_v: float
    range_v: float
    terminal: int = _TERM_DIFF


@dataclass
class _Task:
    name: str
    id: int
    chans: list[_Chan] = field(default_factory=list)
    lock: threading.RLock = field(default_factory=threading.RLock)
    timing: int = _ON_DEMAND_TIMING
    rate_hz: float = 1000.0
    sample_mode: int = _FINITE
    samps_per_chan: int = 1000
    buf_size: int | None = None
    trigger_source: str | None = None
    state: str = "idle"  # idle | armed | running
    # read side
    relative_to: int = _REL_CURRENT
    offset: int = 0
    overwrite: int = _DO_NOT_OVERWRITE
    read_pos: int = 0
    acquired: int = 0  # samples per channel the bench has delivered or lost
    pending: Float64Array = field(default_factory=lambda: np.zeros((3, 0)))
    pending_first: int = 0
    lost_seen: int = 0
    dead: bool = False
    t0_s: float | None = None  # bench time of sample 0
    # write side
    regen: int = _ALLOW_REGEN
    ao_data: Float64Array | None = None

    @property
    def kind(self) -> str | None:
        return self.chans[0].kind if self.chans else None


def _enum(request: Any, base: str) -> int:
    """Return the value of a ``<base>`` / ``<base>_raw`` oneof (0 when neither is set)."""
    if f"{base}_enum" not in request.DESCRIPTOR.oneofs_by_name:
        return int(getattr(request, base))
    which = request.WhichOneof(f"{base}_enum")
    return int(getattr(request, which)) if which else 0


def _coerce_range_v(min_v: float, max_v: float, ranges_v: Sequence[float]) -> float | None:
    need = max(abs(min_v), abs(max_v))
    for r in ranges_v:
        if need <= r * (1 + 1e-12):
            return r
    return None


class NiDaqmxEmulator(pb_grpc.NiDAQmxServicer):
    """A servicer of the NiDAQmx gRPC service emulating one NI device on the virtual bench.

    Args:
        bench: the virtual bench that supplies the samples and takes the AO waveform.
        device: the device name clients use ("Dev1").
        product_type: the product the device reports.
        serial_number: the serial number the device reports.
        ao_v_per_a: AO volts per coil ampere of the supply's analog programming input (None:
            the bench scenario's ``coil.ao_v_per_a``).
        ai_wiring: AI physical channel -> bench row (sensor output index).
        ao_wiring: AO physical channel -> coil axis.
    """

    def __init__(
        self,
        bench: Bench,
        *,
        device: str = "Dev1",
        product_type: str = "USB-6363",
        serial_number: int = 0x01F3A9C2,
        ao_v_per_a: float | None = None,
        ai_wiring: dict[str, int] | None = None,
        ao_wiring: dict[str, int] | None = None,
    ) -> None:
        if ao_v_per_a is None:
            scenario = getattr(bench, "scenario", None)
            ao_v_per_a = float(scenario.coil.ao_v_per_a) if scenario is not None else 1.0
        if not (math.isfinite(ao_v_per_a) and ao_v_per_a > 0):
            raise ValueError(f"ao_v_per_a = {ao_v_per_a} must be a positive number of V/A.")
        self._bench = bench
        self.device = device
        self.product_type = product_type
        self.serial_number = serial_number
        self.ao_v_per_a = float(ao_v_per_a)
        self._ai_wiring = dict(ai_wiring or {"ai0": 0, "ai1": 1, "ai2": 2})
        self._ao_wiring = dict(ao_wiring or {"ao0": 0, "ao1": 1, "ao2": 2})
        self._ai_physical = tuple(f"ai{i}" for i in range(16))
        self._ao_physical = tuple(f"ao{i}" for i in range(4))
        self._lock = threading.RLock()
        self._tasks: dict[str, _Task] = {}
        self._ids = itertools.count(1)
        self._unnamed = itertools.count(0)
        self._reserved: dict[str, str] = {}  # subsystem ("ai" | "ao") -> task name
        self.ao_levels_v: dict[str, float] = {}
        """The last on-demand (static) AO level written to each AO channel, volts."""
        self.calls: dict[str, int] = {}
        """How often each RPC was called (for tests and the docs' call list)."""

    # -- plumbing -------------------------------------------------------------------------------
    def _serve(
        self,
        method: str,
        context: grpc.ServicerContext,
        response_type: Callable[[], Any],
        body: Callable[[], Any],
    ) -> Any:
        with self._lock:
            self.calls[method] = self.calls.get(method, 0) + 1
        try:
            return body()
        except _Fault as fault:
            metadata = [("ni-error", str(fault.code))]
            if fault.samps_read is not None:
                metadata.append(("ni-samps-per-chan-read", str(fault.samps_read)))
            if fault.samps_written is not None:
                metadata.append(("ni-samps-per-chan-written", str(fault.samps_written)))
            context.set_trailing_metadata(tuple(metadata))
            context.set_code(grpc.StatusCode.UNKNOWN)
            context.set_details(self._describe(fault))
            return response_type()

    @staticmethod
    def _describe(fault: _Fault) -> str:
        text = _MESSAGES.get(fault.code, "")
        if fault.detail:
            text = f"{text}\n\n{fault.detail}" if text else fault.detail
        return f"{text}\n\nStatus Code: {fault.code}"

    def _task(self, handle: Any) -> _Task:
        with self._lock:
            task = self._tasks.get(handle.name)
            if task is None and handle.id:
                task = next((t for t in self._tasks.values() if t.id == handle.id), None)
        if task is None:
            raise _Fault(INVALID_TASK, f"Task Name: {handle.name or handle.id}")
        return task

    def _check_device(self, name: str) -> None:
        if name != self.device:
            raise _Fault(
                INVALID_DEVICE_ID,
                f"Device Specified: {name}\nSuggested Device(s): {self.device}",
            )

    def _split_physical(self, physical: str, task: _Task) -> list[tuple[str, str]]:
        out = []
        for item in unflatten_channel_string(physical):
            device, _, chan = item.strip().lstrip("/").partition("/")
            self._check_device(device)
            known = self._ai_physical + self._ao_physical
            if chan not in known:
                raise _Fault(
                    PHYSICAL_CHAN_DOES_NOT_EXIST,
                    f"Device: {device}\nPhysical Channel Name: {chan}\n\nTask Name: {task.name}",
                )
            out.append((item.strip(), chan))
        return out

    # -- system and device ----------------------------------------------------------------------
    def GetSystemInfoAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            attribute = _enum(request, "attribute")
            versions = {0x1272: 0, 0x1923: 1, 0x2F22: 2}
            if attribute not in versions:
                raise _Fault(ATTRIBUTE_NOT_SUPPORTED, f"Property: {attribute:#x}")
            return pb.GetSystemInfoAttributeUInt32Response(
                value=_DRIVER_VERSION[versions[attribute]]
            )

        return self._serve(
            "GetSystemInfoAttributeUInt32", context, pb.GetSystemInfoAttributeUInt32Response, body
        )

    def GetSystemInfoAttributeString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            attribute = _enum(request, "attribute")
            if attribute == 0x193B:  # DAQmx_Sys_DevNames
                return pb.GetSystemInfoAttributeStringResponse(value=self.device)
            raise _Fault(ATTRIBUTE_NOT_SUPPORTED, f"Property: {attribute:#x}")

        return self._serve(
            "GetSystemInfoAttributeString", context, pb.GetSystemInfoAttributeStringResponse, body
        )

    def GetErrorString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            return pb.GetErrorStringResponse(error_string=_MESSAGES.get(request.error_code, ""))

        return self._serve("GetErrorString", context, pb.GetErrorStringResponse, body)

    def _device_attribute(self, request: Any) -> tuple[int, Any]:
        self._check_device(request.device_name)
        attribute = _enum(request, "attribute")
        values: dict[int, Any] = {
            0x0631: self.product_type,  # ProductType
            0x0632: self.serial_number,  # SerialNum
            0x29A9: _X_SERIES_DAQ,  # ProductCategory
            0x298C: 2e6,  # AI_MaxSingleChanRate
            0x298D: _AI_MAX_MULTI_CHAN_RATE_HZ,  # AI_MaxMultiChanRate
            0x2997: 2.86e6,  # AO_MaxRate
            0x2990: [v for r in _AI_RANGES_V for v in (-r, r)],  # AI_VoltageRngs
            0x299B: [v for r in _AO_RANGES_V for v in (-r, r)],  # AO_VoltageRngs
            0x231E: flatten_channel_string([f"{self.device}/{c}" for c in self._ai_physical]),
            0x231F: flatten_channel_string([f"{self.device}/{c}" for c in self._ao_physical]),
        }
        if attribute not in values:
            raise _Fault(
                ATTRIBUTE_NOT_SUPPORTED, f"Property: {attribute:#x}\nDevice: {self.device}"
            )
        return attribute, values[attribute]

    def GetDeviceAttributeString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            _, value = self._device_attribute(request)
            return pb.GetDeviceAttributeStringResponse(value=str(value))

        return self._serve(
            "GetDeviceAttributeString", context, pb.GetDeviceAttributeStringResponse, body
        )

    def GetDeviceAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            _, value = self._device_attribute(request)
            return pb.GetDeviceAttributeUInt32Response(value=int(value))

        return self._serve(
            "GetDeviceAttributeUInt32", context, pb.GetDeviceAttributeUInt32Response, body
        )

    def GetDeviceAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            _, value = self._device_attribute(request)
            return pb.GetDeviceAttributeInt32Response(value_raw=int(value))

        return self._serve(
            "GetDeviceAttributeInt32", context, pb.GetDeviceAttributeInt32Response, body
        )

    def GetDeviceAttributeDouble(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            _, value = self._device_attribute(request)
            return pb.GetDeviceAttributeDoubleResponse(value=float(value))

        return self._serve(
            "GetDeviceAttributeDouble", context, pb.GetDeviceAttributeDoubleResponse, body
        )

    def GetDeviceAttributeDoubleArray(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            _, value = self._device_attribute(request)
            return pb.GetDeviceAttributeDoubleArrayResponse(value=list(value))

        return self._serve(
            "GetDeviceAttributeDoubleArray", context, pb.GetDeviceAttributeDoubleArrayResponse, body
        )

    # -- tasks ----------------------------------------------------------------------------------
    def CreateTask(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            behavior = _enum(request, "initialization_behavior")
            with self._lock:
                name = request.session_name or f"_unnamedTask<{next(self._unnamed)}>"
                task = self._tasks.get(name)
                if task is not None:
                    if behavior == 1:  # INITIALIZE_SERVER_SESSION: must be new
                        raise _Fault(DUPLICATE_TASK, f"Task Name: {name}")
                    new = False
                else:
                    if behavior == 2:  # ATTACH_TO_SERVER_SESSION: must exist
                        raise _Fault(INVALID_TASK, f"Task Name: {name}")
                    task = _Task(name=name, id=next(self._ids))
                    self._tasks[name] = task
                    new = True
            response = pb.CreateTaskResponse(new_session_initialized=new)
            # Session is a oneof (name | id): the client hashes and reports tasks by name.
            response.task.name = task.name
            return response

        return self._serve("CreateTask", context, pb.CreateTaskResponse, body)

    def ClearTask(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            with task.lock:
                self._stop(task)
            with self._lock:
                self._tasks.pop(task.name, None)
            return pb.ClearTaskResponse()

        return self._serve("ClearTask", context, pb.ClearTaskResponse, body)

    def _add_chan(self, task: _Task, chan: _Chan) -> None:
        if task.kind is not None and task.kind != chan.kind:
            raise _Fault(MULTI_CHAN_TYPES_IN_TASK, f"Task Name: {task.name}")
        if any(c.name == chan.name for c in task.chans):
            raise _Fault(INVALID_ATTRIBUTE_VALUE, f"Channel Name: {chan.name} is already in use.")
        task.chans.append(chan)

    def CreateAIVoltageChan(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            pairs = self._split_physical(request.physical_channel, task)
            terminal = _enum(request, "terminal_config")
            terminal = _TERM_DIFF if terminal in (_TERM_DEFAULT, 0) else terminal
            if terminal not in (_TERM_DIFF, _TERM_RSE, _TERM_NRSE):
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    f"Property: DAQmx_AI_TermCfg\nRequested Value: {terminal}\n"
                    f"Possible Values: {_TERM_DIFF}, {_TERM_RSE}, {_TERM_NRSE}\n\n"
                    f"Task Name: {task.name}",
                )
            range_v = _coerce_range_v(request.min_val, request.max_val, _AI_RANGES_V)
            if range_v is None or request.min_val >= request.max_val:
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    f"Property: DAQmx_AI_Max\nRequested Value: {request.max_val}\n"
                    f"Maximum Value: {_AI_RANGES_V[-1]}\nMinimum Value: {-_AI_RANGES_V[-1]}\n\n"
                    f"Task Name: {task.name}",
                )
            names = self._virtual_names(request.name_to_assign_to_channel, pairs)
            with task.lock:
                for (_, chan), name in zip(pairs, names, strict=True):
                    if not chan.startswith("ai"):
                        raise _Fault(
                            PHYSICAL_CHAN_DOES_NOT_EXIST,
                            f"Physical Channel Name: {chan} is not an AI channel.\n\n"
                            f"Task Name: {task.name}",
                        )
                    self._add_chan(
                        task,
                        _Chan(
                            name, chan, "ai", request.min_val, request.max_val, range_v, terminal
                        ),
                    )
            return pb.CreateAIVoltageChanResponse()

        return self._serve("CreateAIVoltageChan", context, pb.CreateAIVoltageChanResponse, body)

    def CreateAOVoltageChan(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            pairs = self._split_physical(request.physical_channel, task)
            range_v = _coerce_range_v(request.min_val, request.max_val, _AO_RANGES_V)
            if range_v is None or request.min_val >= request.max_val:
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    f"Property: DAQmx_AO_Max\nRequested Value: {request.max_val}\n"
                    f"Maximum Value: {_AO_RANGES_V[-1]}\n\nTask Name: {task.name}",
                )
            names = self._virtual_names(request.name_to_assign_to_channel, pairs)
            with task.lock:
                for (_, chan), name in zip(pairs, names, strict=True):
                    if not chan.startswith("ao"):
                        raise _Fault(
                            PHYSICAL_CHAN_DOES_NOT_EXIST,
                            f"Physical Channel Name: {chan} is not an AO channel.\n\n"
                            f"Task Name: {task.name}",
                        )
                    self._add_chan(
                        task, _Chan(name, chan, "ao", request.min_val, request.max_val, range_v)
                    )
            return pb.CreateAOVoltageChanResponse()

        return self._serve("CreateAOVoltageChan", context, pb.CreateAOVoltageChanResponse, body)

    @staticmethod
    def _virtual_names(assigned: str, pairs: list[tuple[str, str]]) -> list[str]:
        if not assigned:
            return [full for full, _ in pairs]
        if len(pairs) == 1:
            return [assigned]
        return [f"{assigned}{i}" for i in range(len(pairs))]

    # -- timing and triggering ------------------------------------------------------------------
    def CfgSampClkTiming(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            mode = _enum(request, "sample_mode")
            if mode not in (_CONTINUOUS, _FINITE):
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    f"Property: DAQmx_SampQuant_SampMode\n"
                    f"Requested Value: {mode}\n\nTask Name: {task.name}",
                )
            with task.lock:
                if not task.chans:
                    raise _Fault(
                        CAN_NOT_PERFORM_OP_WHEN_NO_CHANS_IN_TASK, f"Task Name: {task.name}"
                    )
                task.rate_hz = self._coerce_rate(task, request.rate)
                task.sample_mode = mode
                task.samps_per_chan = int(request.samps_per_chan)
                task.timing = _SAMP_CLK_TIMING
            return pb.CfgSampClkTimingResponse()

        return self._serve("CfgSampClkTiming", context, pb.CfgSampClkTimingResponse, body)

    def _coerce_rate(self, task: _Task, rate_hz: float) -> float:
        limit = _AI_MAX_MULTI_CHAN_RATE_HZ / max(1, len(task.chans))
        if task.kind == "ao":
            limit = 2.86e6
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= limit):
            raise _Fault(
                INVALID_ATTRIBUTE_VALUE,
                f"Property: DAQmx_SampClk_Rate\nRequested Value: {rate_hz}\n"
                f"Maximum Value: {limit}\n\nTask Name: {task.name}",
            )
        # The sample clock divides the 100 MHz timebase.
        divisor = max(1, round(_TIMEBASE_HZ / rate_hz))
        return _TIMEBASE_HZ / divisor

    def CfgDigEdgeStartTrig(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            source = request.trigger_source.strip()
            if source.lstrip("/").lower() != f"{self.device}/ai/StartTrigger".lower():
                raise _Fault(
                    INVALID_ROUTING_SOURCE,
                    f"Source Terminal: {source}\nThe emulated {self.product_type} routes only "
                    f"/{self.device}/ai/StartTrigger.\n\nTask Name: {task.name}",
                )
            if _enum(request, "trigger_edge") not in (_EDGE_RISING, 0):
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    f"Property: DAQmx_DigEdge_StartTrig_Edge\n\nTask Name: {task.name}",
                )
            with task.lock:
                task.trigger_source = source
            return pb.CfgDigEdgeStartTrigResponse()

        return self._serve("CfgDigEdgeStartTrig", context, pb.CfgDigEdgeStartTrigResponse, body)

    def DisableStartTrig(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            with task.lock:
                task.trigger_source = None
            return pb.DisableStartTrigResponse()

        return self._serve("DisableStartTrig", context, pb.DisableStartTrigResponse, body)

    # -- start / stop ---------------------------------------------------------------------------
    def StartTask(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            with task.lock:
                self._start(task)
            return pb.StartTaskResponse()

        return self._serve("StartTask", context, pb.StartTaskResponse, body)

    def StopTask(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            with task.lock:
                self._stop(task)
            return pb.StopTaskResponse()

        return self._serve("StopTask", context, pb.StopTaskResponse, body)

    def TaskControl(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            action = _enum(request, "action")
            with task.lock:
                if action == _TASK_START:
                    self._start(task)
                elif action in (_TASK_STOP, _TASK_ABORT, _TASK_UNRESERVE):
                    self._stop(task)
                # verify, commit and reserve change nothing the emulation can observe
            return pb.TaskControlResponse()

        return self._serve("TaskControl", context, pb.TaskControlResponse, body)

    def IsTaskDone(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            return pb.IsTaskDoneResponse(is_task_done=task.state == "idle")

        return self._serve("IsTaskDone", context, pb.IsTaskDoneResponse, body)

    def _reserve(self, task: _Task, subsystem: str) -> None:
        with self._lock:
            owner = self._reserved.get(subsystem)
            if owner is not None and owner != task.name:
                raise _Fault(
                    RESOURCE_RESERVED,
                    f"Device: {self.device}\nThe {subsystem.upper()} subsystem is reserved by "
                    f"task {owner}.\n\nTask Name: {task.name}",
                )
            self._reserved[subsystem] = task.name

    def _release(self, task: _Task) -> None:
        with self._lock:
            for subsystem, owner in list(self._reserved.items()):
                if owner == task.name:
                    del self._reserved[subsystem]

    def _start(self, task: _Task) -> None:
        if task.state != "idle":
            return
        if task.kind is None:
            raise _Fault(CAN_NOT_PERFORM_OP_WHEN_NO_CHANS_IN_TASK, f"Task Name: {task.name}")
        if task.kind == "ai":
            self._start_ai(task)
        else:
            self._start_ao(task)

    def _start_ai(self, task: _Task) -> None:
        if task.timing != _SAMP_CLK_TIMING or task.sample_mode != _CONTINUOUS:
            raise _Fault(
                ATTRIBUTE_NOT_SUPPORTED,
                "The emulated device runs AI with a continuous sample clock only "
                f"(CfgSampClkTiming with CONTINUOUS).\n\nTask Name: {task.name}",
            )
        self._reserve(task, "ai")
        try:
            armed = self._armed_ao()
            if armed is not None:
                self._bench.set_ao_waveform(self._ao_currents_a(armed), armed.rate_hz)
            range_v = max(c.range_v for c in task.chans)
            self._bench.start_acquisition(task.rate_hz, range_v)
        except _Fault:
            self._release(task)
            raise
        except CoilLimitError as exc:
            self._release(task)
            raise _Fault(INVALID_AO_DATA_WRITE, f"{exc}\n\nTask Name: {task.name}") from exc
        except InstrumentError as exc:
            self._release(task)
            raise _Fault(DEV_CANNOT_BE_ACCESSED, f"{exc}\n\nTask Name: {task.name}") from exc
        if armed is not None:
            armed.state = "running"
        task.state = "running"
        task.read_pos = 0
        task.acquired = 0
        task.pending = np.zeros((3, 0))
        task.pending_first = 0
        task.lost_seen = self._bench.lost_samples
        task.dead = False
        task.t0_s = self._bench.now()

    def _armed_ao(self) -> _Task | None:
        with self._lock:
            for t in self._tasks.values():
                if t.kind == "ao" and t.state == "armed":
                    return t
        return None

    def _ao_currents_a(self, task: _Task) -> Float64Array:
        assert task.ao_data is not None
        currents = np.zeros((3, task.ao_data.shape[1]))
        for row, chan in enumerate(task.chans):
            axis = self._ao_wiring.get(chan.physical)
            if axis is not None:
                currents[axis] = task.ao_data[row] / self.ao_v_per_a
        return currents

    def _start_ao(self, task: _Task) -> None:
        if task.timing != _SAMP_CLK_TIMING:
            return  # on-demand: nothing to start
        if task.ao_data is None:
            raise _Fault(
                OUTPUT_BUFFER_EMPTY,
                f"Write data to the output buffer before starting.\n\nTask Name: {task.name}",
            )
        if task.trigger_source is None:
            raise _Fault(
                ATTRIBUTE_NOT_SUPPORTED,
                "The emulated device generates hardware-timed AO only started by "
                f"/{self.device}/ai/StartTrigger (CfgDigEdgeStartTrig), together with the AI."
                f"\n\nTask Name: {task.name}",
            )
        self._reserve(task, "ao")
        with self._lock:
            ai_running = any(t.kind == "ai" and t.state == "running" for t in self._tasks.values())
        if ai_running:
            self._release(task)
            raise _Fault(
                ATTRIBUTE_NOT_SUPPORTED,
                "The AI start trigger has already fired: arm the AO task before starting the AI "
                f"task.\n\nTask Name: {task.name}",
            )
        task.state = "armed"

    def _stop(self, task: _Task) -> None:
        if task.state == "idle":
            return
        if task.kind == "ai":
            self._bench.stop_acquisition()
        # A stopped AO task leaves the bench's AO running until its acquisition stops: the bench
        # drives the coil from AO only while it acquires (see the module docstring).
        task.state = "idle"
        self._release(task)

    # -- attributes -----------------------------------------------------------------------------
    def _task_attr(self, request: Any) -> tuple[_Task, int]:
        return self._task(request.task), _enum(request, "attribute")

    @staticmethod
    def _unsupported(task: _Task, attribute: int) -> _Fault:
        return _Fault(
            ATTRIBUTE_NOT_SUPPORTED, f"Property: {attribute:#x}\n\nTask Name: {task.name}"
        )

    def GetTaskAttributeString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            values = {
                0x1276: task.name,
                0x1273: flatten_channel_string([c.name for c in task.chans]),
                0x230E: self.device if task.chans else "",
            }
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetTaskAttributeStringResponse(value=values[attribute])

        return self._serve(
            "GetTaskAttributeString", context, pb.GetTaskAttributeStringResponse, body
        )

    def GetTaskAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            values = {0x2181: len(task.chans), 0x29BA: 1 if task.chans else 0}
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetTaskAttributeUInt32Response(value=values[attribute])

        return self._serve(
            "GetTaskAttributeUInt32", context, pb.GetTaskAttributeUInt32Response, body
        )

    def GetTaskAttributeBool(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1274:  # Task_Complete
                raise self._unsupported(task, attribute)
            return pb.GetTaskAttributeBoolResponse(value=task.state == "idle")

        return self._serve("GetTaskAttributeBool", context, pb.GetTaskAttributeBoolResponse, body)

    def _chans(self, task: _Task, channel: str) -> list[_Chan]:
        if not channel:
            return task.chans
        wanted = unflatten_channel_string(channel)
        found = [c for c in task.chans if c.name in wanted]
        if not found:
            raise _Fault(CHAN_NOT_IN_TASK, f"Channel Name: {channel}\n\nTask Name: {task.name}")
        return found

    def GetChanAttributeDouble(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            chan = self._chans(task, request.channel)[0]
            values = {
                0x17DD: chan.max_v,  # AI_Max
                0x17DE: chan.min_v,  # AI_Min
                0x1815: chan.range_v,  # AI_Rng_High
                0x1816: -chan.range_v,  # AI_Rng_Low
                0x1186: chan.max_v,  # AO_Max
                0x1187: chan.min_v,  # AO_Min
                0x182E: chan.range_v,  # AO_DAC_Rng_High
            }
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetChanAttributeDoubleResponse(value=values[attribute])

        return self._serve(
            "GetChanAttributeDouble", context, pb.GetChanAttributeDoubleResponse, body
        )

    def GetChanAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            chan = self._chans(task, request.channel)[0]
            values = {
                0x187F: 10100 if chan.kind == "ai" else 10102,  # ChanType: AI | AO
                0x0695: 10322,  # AI_MeasType: voltage
                0x1108: 10322,  # AO_OutputType: voltage
                0x1097: chan.terminal,  # AI_TermCfg
            }
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetChanAttributeInt32Response(value_raw=values[attribute])

        return self._serve("GetChanAttributeInt32", context, pb.GetChanAttributeInt32Response, body)

    def GetTimingAttributeDouble(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1344:  # SampClk_Rate
                raise self._unsupported(task, attribute)
            return pb.GetTimingAttributeDoubleResponse(value=task.rate_hz)

        return self._serve(
            "GetTimingAttributeDouble", context, pb.GetTimingAttributeDoubleResponse, body
        )

    def SetTimingAttributeDouble(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1344:
                raise self._unsupported(task, attribute)
            with task.lock:
                task.rate_hz = self._coerce_rate(task, request.value)
            return pb.SetTimingAttributeDoubleResponse()

        return self._serve(
            "SetTimingAttributeDouble", context, pb.SetTimingAttributeDoubleResponse, body
        )

    def GetTimingAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            values = {0x1300: task.sample_mode, 0x1347: task.timing}
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetTimingAttributeInt32Response(value_raw=values[attribute])

        return self._serve(
            "GetTimingAttributeInt32", context, pb.GetTimingAttributeInt32Response, body
        )

    def GetTimingAttributeUInt64(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1310:  # SampQuant_SampPerChan
                raise self._unsupported(task, attribute)
            return pb.GetTimingAttributeUInt64Response(value=task.samps_per_chan)

        return self._serve(
            "GetTimingAttributeUInt64", context, pb.GetTimingAttributeUInt64Response, body
        )

    def GetTrigAttributeString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1407:  # DigEdge_StartTrig_Src
                raise self._unsupported(task, attribute)
            return pb.GetTrigAttributeStringResponse(value=task.trigger_source or "")

        return self._serve(
            "GetTrigAttributeString", context, pb.GetTrigAttributeStringResponse, body
        )

    def GetTrigAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1393:  # StartTrig_Type
                raise self._unsupported(task, attribute)
            kind = _TRIG_NONE if task.trigger_source is None else _TRIG_DIG_EDGE
            return pb.GetTrigAttributeInt32Response(value_raw=kind)

        return self._serve("GetTrigAttributeInt32", context, pb.GetTrigAttributeInt32Response, body)

    def _buffer_size(self, task: _Task) -> int:
        if task.buf_size is not None:
            return task.buf_size
        if task.kind == "ao" and task.ao_data is not None:
            return int(task.ao_data.shape[1])
        # DAQmx's default for a continuous task: by rate, at least samps_per_chan.
        r = task.rate_hz
        default = (
            1000 if r <= 100 else 10_000 if r <= 10_000 else 100_000 if r <= 1e6 else 1_000_000
        )
        return max(default, task.samps_per_chan)

    def GetBufferAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute not in (0x186C, 0x186D):  # Buf_Input_BufSize, Buf_Output_BufSize
                raise self._unsupported(task, attribute)
            return pb.GetBufferAttributeUInt32Response(value=self._buffer_size(task))

        return self._serve(
            "GetBufferAttributeUInt32", context, pb.GetBufferAttributeUInt32Response, body
        )

    def SetBufferAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute not in (0x186C, 0x186D):
                raise self._unsupported(task, attribute)
            with task.lock:
                task.buf_size = int(request.value)
            return pb.SetBufferAttributeUInt32Response()

        return self._serve(
            "SetBufferAttributeUInt32", context, pb.SetBufferAttributeUInt32Response, body
        )

    def GetReadAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            values = {0x190A: task.relative_to, 0x190B: task.offset, 0x1211: task.overwrite}
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetReadAttributeInt32Response(value_raw=values[attribute])

        return self._serve("GetReadAttributeInt32", context, pb.GetReadAttributeInt32Response, body)

    def SetReadAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            value = _enum(request, "value")
            with task.lock:
                if attribute == 0x190A:  # Read_RelativeTo
                    if value not in (_REL_FIRST, _REL_CURRENT, _REL_MOST_RECENT):
                        raise _Fault(
                            INVALID_ATTRIBUTE_VALUE,
                            f"Property: DAQmx_Read_RelativeTo"
                            f"\nRequested Value: {value}\n\nTask Name: {task.name}",
                        )
                    task.relative_to = value
                elif attribute == 0x190B:  # Read_Offset
                    task.offset = value
                elif attribute == 0x1211:  # Read_OverWrite
                    if value not in (_OVERWRITE, _DO_NOT_OVERWRITE):
                        raise _Fault(
                            INVALID_ATTRIBUTE_VALUE,
                            f"Property: DAQmx_Read_OverWrite"
                            f"\nRequested Value: {value}\n\nTask Name: {task.name}",
                        )
                    task.overwrite = value
                else:
                    raise self._unsupported(task, attribute)
            return pb.SetReadAttributeInt32Response()

        return self._serve("SetReadAttributeInt32", context, pb.SetReadAttributeInt32Response, body)

    def GetReadAttributeString(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1823:  # Read_ChannelsToRead: every channel of the task
                raise self._unsupported(task, attribute)
            names = flatten_channel_string([c.name for c in task.chans])
            return pb.GetReadAttributeStringResponse(value=names)

        return self._serve(
            "GetReadAttributeString", context, pb.GetReadAttributeStringResponse, body
        )

    def GetReadAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            with task.lock:
                values = {
                    0x217B: len(task.chans),  # Read_NumChans
                    0x1223: max(0, self._taken(task) - task.read_pos),  # Read_AvailSampPerChan
                }
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetReadAttributeUInt32Response(value=values[attribute])

        return self._serve(
            "GetReadAttributeUInt32", context, pb.GetReadAttributeUInt32Response, body
        )

    def GetReadAttributeUInt64(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            with task.lock:
                values = {0x1221: task.read_pos, 0x192A: self._taken(task)}
            if attribute not in values:
                raise self._unsupported(task, attribute)
            return pb.GetReadAttributeUInt64Response(value=values[attribute])

        return self._serve(
            "GetReadAttributeUInt64", context, pb.GetReadAttributeUInt64Response, body
        )

    def GetWriteAttributeUInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x217E:  # Write_NumChans
                raise self._unsupported(task, attribute)
            return pb.GetWriteAttributeUInt32Response(value=len(task.chans))

        return self._serve(
            "GetWriteAttributeUInt32", context, pb.GetWriteAttributeUInt32Response, body
        )

    def GetWriteAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1453:  # Write_RegenMode
                raise self._unsupported(task, attribute)
            return pb.GetWriteAttributeInt32Response(value_raw=task.regen)

        return self._serve(
            "GetWriteAttributeInt32", context, pb.GetWriteAttributeInt32Response, body
        )

    def SetWriteAttributeInt32(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task, attribute = self._task_attr(request)
            if attribute != 0x1453:
                raise self._unsupported(task, attribute)
            value = _enum(request, "value")
            if value != _ALLOW_REGEN:
                raise _Fault(
                    INVALID_ATTRIBUTE_VALUE,
                    "The emulated device regenerates the AO buffer only "
                    f"(DAQmx_Write_RegenMode = {_ALLOW_REGEN}).\n\nTask Name: {task.name}",
                )
            task.regen = value
            return pb.SetWriteAttributeInt32Response()

        return self._serve(
            "SetWriteAttributeInt32", context, pb.SetWriteAttributeInt32Response, body
        )

    # -- data -----------------------------------------------------------------------------------
    def ReadAnalogF64(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            with task.lock:
                data = self._read(task, int(request.num_samps_per_chan), float(request.timeout))
                if data.size > request.array_size_in_samps:
                    raise _Fault(
                        READ_BUFFER_TOO_SMALL,
                        f"Required Buffer Size in Samples: {data.size}\nBuffer Size in Samples: "
                        f"{request.array_size_in_samps}\n\nTask Name: {task.name}",
                        samps_read=0,
                    )
                if _enum(request, "fill_mode") != _GROUP_BY_CHANNEL:
                    data = data.T
                return pb.ReadAnalogF64Response(
                    read_array=data.ravel().tolist(),
                    samps_per_chan_read=data.size // len(task.chans),
                )

        return self._serve("ReadAnalogF64", context, pb.ReadAnalogF64Response, body)

    def _read(self, task: _Task, n: int, timeout_s: float) -> Float64Array:
        """Return the (n_chans, n) volts the read asks for, per RelativeTo and Offset."""
        if task.kind != "ai":
            raise _Fault(
                ATTRIBUTE_NOT_SUPPORTED, f"Read needs an AI task.\n\nTask Name: {task.name}"
            )
        if task.state != "running":
            self._start(task)  # DAQmx starts a measurement task a read finds stopped
        if n < 0:
            n = max(0, self._taken(task) - task.read_pos)  # DAQmx_Val_Auto: all available
        detail = (
            f"Property: DAQmx_Read_RelativeTo\nCorresponding Value: {task.relative_to}\n"
            f"Property: DAQmx_Read_Offset\nCorresponding Value: {task.offset}\n\n"
            f"Task Name: {task.name}"
        )
        if task.dead:
            raise _Fault(SAMPLES_NO_LONGER_AVAILABLE, detail, samps_read=0)
        if task.relative_to == _REL_MOST_RECENT:
            return self._read_most_recent(task, n, timeout_s, detail)
        if task.relative_to == _REL_FIRST:
            start = task.offset
        else:
            start = task.read_pos + task.offset
        return self._read_from(task, start, n, timeout_s, detail)

    _MOST_RECENT_ATTEMPTS = 5

    def _read_most_recent(self, task: _Task, n: int, timeout_s: float, detail: str) -> Float64Array:
        """Read the newest samples taken by now, never older than the oldest one buffered.

        On a free-running clock the newest are the ones the bench produces next. The newest
        samples cannot have been overwritten, so when the bench moves on while they are being
        fetched (a loaded machine), the read starts again from the new newest ones.
        """
        for attempt in range(self._MOST_RECENT_ATTEMPTS):
            start = max(self._taken(task) + task.offset, task.pending_first)
            if start > task.acquired:
                self._skip_to(task, start, timeout_s, detail)
                start = max(start, task.acquired)
            try:
                return self._read_from(task, start, n, timeout_s, detail)
            except _Fault as fault:
                if fault.code != SAMPLES_NO_LONGER_AVAILABLE or task.dead:
                    raise
                if attempt == self._MOST_RECENT_ATTEMPTS - 1:
                    raise
        raise AssertionError("unreachable")

    def _read_from(
        self, task: _Task, start: int, n: int, timeout_s: float, detail: str
    ) -> Float64Array:
        """Return samples start .. start + n of the acquisition (they must still exist)."""
        if start < 0:
            raise _Fault(NEGATIVE_READ_SAMPLE_NUMBER, detail, samps_read=0)
        if start < task.pending_first:
            raise _Fault(SAMPLES_NO_LONGER_AVAILABLE, detail, samps_read=0)
        if start > task.acquired:
            self._skip_to(task, start, timeout_s, detail)
        self._fetch(task, start + n, timeout_s, detail)
        lo = start - task.pending_first
        rows = task.pending[:, lo : lo + n]
        task.read_pos = start + n
        keep = task.read_pos - task.pending_first
        task.pending = task.pending[:, keep:]
        task.pending_first = task.read_pos
        out = np.zeros((len(task.chans), n))
        for i, chan in enumerate(task.chans):
            row = self._ai_wiring.get(chan.physical)
            if row is not None:
                out[i] = np.clip(rows[row], -chan.range_v, chan.range_v)
        return out

    def _taken(self, task: _Task) -> int:
        """Return how many samples per channel the device has taken by now (bench time)."""
        if task.t0_s is None:
            return task.acquired
        elapsed_s = self._bench.now() - task.t0_s
        existing = 0 if elapsed_s < 0 else math.floor(elapsed_s * task.rate_hz + 1e-9) + 1
        return max(existing, task.acquired)

    def _note_loss(self, task: _Task) -> None:
        """Account the samples the bench reports lost: taken, overwritten, never to be read."""
        lost = max(1, self._bench.lost_samples - task.lost_seen)
        task.lost_seen = self._bench.lost_samples
        task.acquired += lost
        task.pending = np.zeros((3, 0))
        task.pending_first = task.acquired

    def _take(self, task: _Task, n: int, timeout_s: float, detail: str) -> Block:
        try:
            block = self._bench.acquire(n, None if timeout_s < 0 else timeout_s)
        except DaqTimeoutError as exc:
            raise _Fault(SAMPLES_NOT_YET_AVAILABLE, detail, samps_read=0) from exc
        except DaqOverflowError:
            raise
        except InstrumentError as exc:
            raise _Fault(DEV_CANNOT_BE_ACCESSED, f"{exc}\n\n{detail}", samps_read=0) from exc
        if block.first_index != task.acquired:
            raise _Fault(
                DEV_CANNOT_BE_ACCESSED,
                f"The bench delivered sample {block.first_index}, expected {task.acquired}."
                f"\n\n{detail}",
                samps_read=0,
            )
        task.t0_s = block.t0_s - block.first_index / block.rate_hz
        return block

    def _skip_to(self, task: _Task, until: int, timeout_s: float, detail: str) -> None:
        """Take and drop samples until ``acquired >= until`` (a loss on the way is no error)."""
        while task.acquired < until:
            try:
                block = self._take(task, until - task.acquired, timeout_s, detail)
            except DaqOverflowError:
                self._note_loss(task)
                continue
            task.acquired += block.n
        task.pending = np.zeros((3, 0))
        task.pending_first = task.acquired

    def _fetch(self, task: _Task, until: int, timeout_s: float, detail: str) -> None:
        """Take samples from the bench until ``acquired >= until`` (loss or timeout: _Fault)."""
        while task.acquired < until:
            try:
                block = self._take(task, until - task.acquired, timeout_s, detail)
            except DaqOverflowError as exc:
                self._note_loss(task)
                if task.overwrite == _DO_NOT_OVERWRITE:
                    task.dead = True  # the acquisition stopped at the overrun
                raise _Fault(
                    SAMPLES_NO_LONGER_AVAILABLE, f"{detail}\n\n({exc})", samps_read=0
                ) from exc
            if task.pending.shape[1] == 0:
                task.pending_first = block.first_index
            task.pending = np.concatenate([task.pending, block.data_v], axis=1)
            task.acquired += block.n

    def WriteAnalogF64(self, request: Any, context: Any) -> Any:
        def body() -> Any:
            task = self._task(request.task)
            n = int(request.num_samps_per_chan)
            with task.lock:
                if task.kind != "ao":
                    raise _Fault(
                        ATTRIBUTE_NOT_SUPPORTED,
                        f"Write needs an AO task.\n\nTask Name: {task.name}",
                        samps_written=0,
                    )
                values = np.asarray(request.write_array, dtype=np.float64)
                n_chans = len(task.chans)
                if n < 1 or values.size < n * n_chans:
                    raise _Fault(
                        INVALID_AO_DATA_WRITE,
                        f"Number of samples per channel: {n}; array holds {values.size} values "
                        f"for {n_chans} channels.\n\nTask Name: {task.name}",
                        samps_written=0,
                    )
                values = values[: n * n_chans]
                if _enum(request, "data_layout") == _GROUP_BY_CHANNEL:
                    data = values.reshape(n_chans, n)
                else:
                    data = values.reshape(n, n_chans).T
                for row, chan in enumerate(task.chans):
                    bad = (data[row] > chan.max_v) | (data[row] < chan.min_v)
                    if np.any(bad):
                        k = int(np.argmax(bad))
                        raise _Fault(
                            INVALID_AO_DATA_WRITE,
                            f"Channel Name: {chan.name}\nData Requested: {data[row, k]}\n"
                            f"Sample Index: {k}\nMinimum Data Allowed: {chan.min_v}\n"
                            f"Maximum Data Allowed: {chan.max_v}\n\nTask Name: {task.name}",
                            samps_written=0,
                        )
                if task.timing == _SAMP_CLK_TIMING:
                    task.ao_data = np.array(data)
                    if request.auto_start:
                        self._start(task)
                else:
                    # On demand: the level is kept; the bench takes AO only while it acquires.
                    with self._lock:
                        for row, chan in enumerate(task.chans):
                            self.ao_levels_v[chan.physical] = float(data[row, -1])
            return pb.WriteAnalogF64Response(samps_per_chan_written=n)

        return self._serve("WriteAnalogF64", context, pb.WriteAnalogF64Response, body)

    # -- lifetime -------------------------------------------------------------------------------
    def close_all(self) -> None:
        """Stop and clear every task (the server is going away)."""
        with self._lock:
            tasks = list(self._tasks.values())
            self._tasks.clear()
        for task in tasks:
            with task.lock:
                self._stop(task)

    @property
    def task_names(self) -> tuple[str, ...]:
        """Names of the tasks that exist on the emulated server."""
        with self._lock:
            return tuple(self._tasks)


class NiDaqmxServer:
    """A running emulated NI gRPC Device Server: the grpc.Server, its port and its servicer."""

    def __init__(
        self,
        server: grpc.Server,
        port: int,
        servicer: NiDaqmxEmulator,
        executor: futures.ThreadPoolExecutor,
        host: str,
    ) -> None:
        self.grpc_server = server
        self.port = port
        self.host = host
        self.servicer = servicer
        self._executor = executor
        self._stopped = False

    @property
    def address(self) -> str:
        """Return "host:port" for ``NiDaq(grpc_address=...)``."""
        return f"{self.host}:{self.port}"

    def stop(self, grace_s: float | None = 0.5) -> None:
        """Stop serving, clear the emulated tasks and join the worker threads."""
        if self._stopped:
            return
        self._stopped = True
        self.grpc_server.stop(grace_s).wait()
        # With a grace period grpc cancels leftover calls from a helper thread that ends as soon
        # as the shutdown is complete: join it, so that nothing of ours outlives stop().
        for thread in threading.enumerate():
            if thread.name.endswith("(cancel_all_calls_after_grace)"):
                thread.join(timeout=5.0)
        self.servicer.close_all()
        self._executor.shutdown(wait=True)

    def wait_for_termination(self, timeout_s: float | None = None) -> bool:
        """Block until the server stops (True) or ``timeout_s`` passes (False)."""
        return bool(self.grpc_server.wait_for_termination(timeout_s))

    def __enter__(self) -> NiDaqmxServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_nidaqmx(
    bench: Bench, host: str = "127.0.0.1", port: int = 0, **emulator_options: Any
) -> tuple[NiDaqmxServer, int]:
    """Serve the emulated NiDAQmx service for ``bench`` on host:port (0: a free port)."""
    servicer = NiDaqmxEmulator(bench, **emulator_options)
    executor = futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="nidaqmx-emulator")
    server = grpc.server(
        executor,
        options=[
            ("grpc.max_receive_message_length", 256 * 1024 * 1024),
            ("grpc.max_send_message_length", 256 * 1024 * 1024),
            ("grpc.so_reuseport", 0),
        ],
    )
    pb_grpc.add_NiDAQmxServicer_to_server(servicer, server)
    try:
        bound = server.add_insecure_port(f"{host}:{port}")
    except RuntimeError as exc:  # grpc reports a failed bind this way
        bound = 0
        cause: Exception | None = exc
    else:
        cause = None
    if bound == 0:
        executor.shutdown(wait=False)
        raise OSError(
            f"cannot listen on {host}:{port} for the emulated NI gRPC Device Server (is the port "
            "in use?); choose another port, or 0 for a free one"
        ) from cause
    server.start()
    handle = NiDaqmxServer(server, bound, servicer, executor, host)
    return handle, bound
