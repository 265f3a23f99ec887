"""The bench's instruments as typing.Protocols; the sequencer and the GUI know only these.

Time: every driver takes a ``Clock``. On hardware it is the wall clock; on the in-process virtual
bench it is the bench's own clock, which may run as fast as the CPU allows. Sample timestamps are
seconds on the DAQ's clock. Currents are amperes, fields tesla, voltages volts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

Float64Array = npt.NDArray[np.float64]
Terminal = Literal["differential", "rse", "nrse", "pseudodifferential"]
Site = Literal["coil", "earth"]
"""Where the sensor sits: inside the Helmholtz coil (in the shield) or on the rotation stage in
the Earth's field."""
Mount = Literal["upright", "flipped-x", "side-x"]
"""How the sensor is mounted: as delivered, turned 180 deg about the lab x axis ("flipped-x"), or
turned +90 deg (right-hand) about the lab x axis ("side-x", the sensor's y axis then points up);
the last two are re-mounts a person makes."""


@runtime_checkable
class Clock(Protocol):
    """A source of time: the wall clock, or the virtual bench's clock."""

    def now(self) -> float:
        """Return the current time in seconds (monotonic)."""
        ...

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds of this clock's time."""
        ...


@dataclass(frozen=True)
class Block:
    """One block of continuously acquired samples.

    Attributes:
        t0_s: timestamp of the first sample, seconds on the DAQ clock.
        rate_hz: sample rate; sample k was taken at ``t0_s + k / rate_hz``.
        data_v: (3, N) float64 volts, rows = the three channels in order.
        first_index: index of the first sample since ``start()`` (gaps show lost samples).
    """

    t0_s: float
    rate_hz: float
    data_v: Float64Array
    first_index: int

    @property
    def n(self) -> int:
        """Number of samples in the block."""
        return int(self.data_v.shape[1])

    def times_s(self) -> Float64Array:
        """Return the (N,) sample timestamps in seconds."""
        return self.t0_s + np.arange(self.n, dtype=np.float64) / self.rate_hz


@runtime_checkable
class Daq(Protocol):
    """A three-channel analog-input DAQ with optional hardware-timed analog output."""

    @property
    def channels(self) -> tuple[str, ...]: ...

    @property
    def rate_hz(self) -> float: ...

    @property
    def range_v(self) -> float:
        """The input range in use, +/- volts (after ``auto`` has chosen one)."""
        ...

    @property
    def lost_samples(self) -> int:
        """Samples lost since ``start()`` (overflow); never silently zero."""
        ...

    @property
    def has_ao(self) -> bool:
        """True when the DAQ can output a hardware-timed waveform to drive the coil."""
        ...

    def identify(self) -> str: ...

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
        ...

    def set_ao_waveform(self, waveform_v: Float64Array, rate_hz: float) -> None:
        """Queue a (3, N) AO waveform (volts) that starts together with the next ``start()``."""
        ...

    def start(self) -> None: ...

    def read(self, n: int | None = None, timeout_s: float = 10.0) -> Block:
        """Return the next ``n`` samples (default: the block size), blocking until they exist."""
        ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class CoilSupply(Protocol):
    """The three-axis current supply of the Helmholtz coil."""

    @property
    def max_current_a(self) -> float: ...

    @property
    def max_slew_a_per_s(self) -> float: ...

    def identify(self) -> str: ...

    def clear_errors(self) -> list[str]:
        """Drain the device's error queue and return what was in it."""
        ...

    def set_currents(self, currents_a: Float64Array, *, verify: bool = True) -> None:
        """Set the three axis currents at once (validated against the limits before sending).

        ``verify``: wait for the readback to match (False while stepping a sweep, where only
        the error queue is checked and the readback is left to the held states).
        """
        ...

    def setpoints_a(self) -> Float64Array:
        """Return the (3,) current setpoints last sent."""
        ...

    def read_currents(self) -> Float64Array:
        """Return the (3,) measured output currents in amperes."""
        ...

    def set_output(self, on: bool) -> None:
        """Switch all three outputs on or off."""
        ...

    def output_on(self) -> tuple[bool, bool, bool]: ...

    def ramp_to(self, currents_a: Float64Array, slew_a_per_s: float | None = None) -> None:
        """Move to ``currents_a`` in steps no faster than the slew rate (default: the limit)."""
        ...

    def safe_off(self) -> None:
        """Ramp to zero and switch off; never raises for a fault it can work around."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Turntable(Protocol):
    """Orients the sensor: a motorised stage, or an operator asked to turn or re-mount it."""

    def identify(self) -> str: ...

    def set_orientation(
        self, angle_deg: float, *, site: Site = "coil", mount: Mount = "upright"
    ) -> None:
        """Put the sensor at ``angle_deg`` (right-hand about lab +z) on ``site`` with ``mount``."""
        ...

    def orientation(self) -> tuple[float, Site, Mount]: ...

    def close(self) -> None: ...
