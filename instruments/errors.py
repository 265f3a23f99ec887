"""Typed instrument errors. Every message names the instrument, what happened and what to check."""


class InstrumentError(RuntimeError):
    """Base of every instrument fault (CLI exit code 3)."""


class ConfigError(InstrumentError, ValueError):
    """A bench or scenario file, or a driver argument, is invalid (CLI exit code 2)."""


class LinkError(InstrumentError):
    """The link to an instrument failed: closed, timed out, or it answered garbage."""


class DeviceError(InstrumentError):
    """The instrument reported an error in its error queue."""


class ReadbackError(InstrumentError):
    """A readback disagrees with its setpoint beyond the configured tolerance."""


class CoilLimitError(InstrumentError, ValueError):
    """A requested current, slew rate or field is outside the software limits; nothing was sent."""


class DaqError(InstrumentError):
    """A DAQ fault."""


class DaqOverflowError(DaqError):
    """Samples were lost: the buffer overflowed (DAQmx -200279, -200361, -200010)."""


class DaqTimeoutError(DaqError):
    """A read did not complete in time (DAQmx -200284)."""


class DaqBusyError(DaqError):
    """The device is reserved by another task or process (DAQmx -50103)."""


class DaqUnavailableError(DaqError):
    """No NI-DAQmx driver or gRPC device server can be reached."""


class OperatorAbort(InstrumentError):
    """The operator declined a prompt (a manual rotation or re-mount)."""
