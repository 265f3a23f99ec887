"""In-process simulated drivers: the Daq, CoilSupply and Turntable Protocols on a VirtualBench.

They behave like the real drivers at the Protocol boundary (limits checked before anything is
applied, ramps at a bounded slew rate sleeping on the clock, ``safe_off`` that never gives up)
and read nothing of the bench's truth: only what a real instrument would report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from instruments.errors import CoilLimitError, ConfigError, DaqError, InstrumentError, LinkError
from instruments.interfaces import Block, Clock, Mount, Site, Terminal
from instruments.sim.bench import NI_RANGES_V, VirtualBench, choose_range_v
from instruments.sim.clock import SimClock
from instruments.sim.scenario import Scenario, load_scenario

Float64Array = npt.NDArray[np.float64]

AO_RANGE_V = 10.0
"""The simulated DAQ's analog outputs swing +/- this many volts."""

DEFAULT_MAX_SLEW_A_PER_S = 2.0
DEFAULT_RAMP_STEP_S = 0.01
_TERMINALS = ("differential", "rse", "nrse", "pseudodifferential")


def _is_positive_number(value: object) -> bool:
    """True for a finite int or float > 0 (bool excluded)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return math.isfinite(value) and value > 0


class SimDaq:
    """The virtual bench's DAQ: three AI channels, continuous, with hardware-timed AO.

    Args:
        bench: the virtual bench to read.
    """

    def __init__(self, bench: VirtualBench) -> None:
        self._bench = bench
        daq = bench.scenario.daq
        self._rate_hz = daq.rate_hz
        self._range_v = bench.range_v
        self._terminal: Terminal = "differential"
        self._block_size = max(1, round(self._rate_hz / 10))
        self._closed = False

    @property
    def channels(self) -> tuple[str, ...]:
        """Return the channel names, in the order of the rows of each block."""
        return ("ai0", "ai1", "ai2")

    @property
    def rate_hz(self) -> float:
        """Return the configured sample rate, Hz."""
        return self._rate_hz

    @property
    def range_v(self) -> float:
        """Return the input range in use, +/- volts."""
        return self._range_v

    @property
    def terminal(self) -> Terminal:
        """Return the terminal configuration (recorded; it changes nothing in the model)."""
        return self._terminal

    @property
    def block_size(self) -> int:
        """Return the default number of samples per read."""
        return self._block_size

    @property
    def lost_samples(self) -> int:
        """Return the samples lost since ``start()``."""
        return self._bench.lost_samples

    @property
    def has_ao(self) -> bool:
        """True: the virtual DAQ drives the coil through its analog outputs."""
        return True

    def identify(self) -> str:
        """Return a one-line identification."""
        return f"fluxcal virtual DAQ (simulated; scenario seed {self._bench.scenario.seed})"

    def configure(
        self,
        *,
        rate_hz: float,
        range_v: float | Literal["auto"] = "auto",
        expected_max_v: float | None = None,
        terminal: Terminal = "differential",
        block_size: int | None = None,
    ) -> None:
        """Configure rate (Hz), range (+/- V, or auto from expected_max_v) and block size."""
        self._check_open()
        if self._bench.acquiring:
            raise DaqError("virtual DAQ: stop the acquisition before configuring it.")
        if not _is_positive_number(rate_hz):
            raise ConfigError(f"rate_hz = {rate_hz!r} must be a positive number of samples/s.")
        if terminal not in _TERMINALS:
            raise ConfigError(
                f"terminal = {terminal!r}; it must be one of {', '.join(_TERMINALS)}."
            )
        if range_v == "auto":
            expected = self._bench.expected_max_v() if expected_max_v is None else expected_max_v
            chosen = choose_range_v(float(expected))
        else:
            if isinstance(range_v, bool) or not isinstance(range_v, int | float):
                raise ConfigError(f'range_v = {range_v!r}; give +/- volts or "auto".')
            if not 0 < range_v <= NI_RANGES_V[-1]:
                raise ConfigError(
                    f"range_v = {range_v} V is outside the DAQ's ranges (0, {NI_RANGES_V[-1]}] V."
                )
            chosen = choose_range_v(float(range_v))  # coerced up to a real range, as DAQmx does
        if block_size is None:
            size = max(1, round(rate_hz / 10))
        elif isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
            raise ConfigError(f"block_size = {block_size!r} must be a whole number >= 1.")
        else:
            size = block_size
        self._rate_hz = float(rate_hz)
        self._range_v = chosen
        self._terminal = terminal
        self._block_size = size

    def set_ao_waveform(self, waveform_v: Float64Array, rate_hz: float) -> None:
        """Queue a (3, N) AO waveform in volts (coil supply programming inputs) for ``start()``."""
        self._check_open()
        wave = np.asarray(waveform_v, dtype=np.float64)
        if wave.ndim != 2 or wave.shape[0] != 3:
            raise ConfigError(f"AO waveform has shape {wave.shape}; it must be (3, N) volts.")
        peak = float(np.max(np.abs(wave))) if wave.size else 0.0
        if not peak <= AO_RANGE_V:
            raise ConfigError(
                f"AO waveform peaks at {peak:.6g} V, outside the outputs' +/-{AO_RANGE_V} V."
            )
        self._bench.set_ao_waveform(wave / self._bench.scenario.coil.ao_v_per_a, rate_hz)

    def start(self) -> None:
        """Start the continuous acquisition (and a queued AO waveform with it)."""
        self._check_open()
        self._bench.start_acquisition(self._rate_hz, self._range_v)

    def read(self, n: int | None = None, timeout_s: float = 10.0) -> Block:
        """Return the next ``n`` samples (default: the block size) as a (3, n) volt Block."""
        self._check_open()
        return self._bench.acquire(self._block_size if n is None else n, timeout_s)

    def stop(self) -> None:
        """Stop the acquisition; unread samples are discarded."""
        self._bench.stop_acquisition()

    def close(self) -> None:
        """Stop and release the DAQ; later calls raise LinkError."""
        if not self._closed:
            self._bench.stop_acquisition()
            self._closed = True

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError("virtual DAQ: it was closed; open a new one.")


class SimCoilSupply:
    """The virtual bench's three-axis coil supply.

    Args:
        bench: the virtual bench whose coil it drives.
        max_current_a: software current limit per axis (default and ceiling: the scenario's).
        max_slew_a_per_s: the fastest ``ramp_to`` may move, A/s.
        clock: the clock ramps sleep on (default: the bench's).
        ramp_step_s: time between ramp steps, s.
    """

    def __init__(
        self,
        bench: VirtualBench,
        max_current_a: float | None = None,
        max_slew_a_per_s: float = DEFAULT_MAX_SLEW_A_PER_S,
        clock: Clock | None = None,
        ramp_step_s: float = DEFAULT_RAMP_STEP_S,
    ) -> None:
        ceiling = bench.scenario.coil.max_current_a
        limit = ceiling if max_current_a is None else max_current_a
        if not (_is_positive_number(limit) and limit <= ceiling):
            raise ConfigError(
                f"max_current_a = {max_current_a!r} must be in (0, {ceiling}] A (the scenario's "
                "coil.max_current_a)."
            )
        if not _is_positive_number(max_slew_a_per_s):
            raise ConfigError(f"max_slew_a_per_s = {max_slew_a_per_s!r} must be > 0 A/s.")
        if not _is_positive_number(ramp_step_s):
            raise ConfigError(f"ramp_step_s = {ramp_step_s!r} must be > 0 s.")
        self._bench = bench
        self._limit_a = float(limit)
        self._slew_a_per_s = float(max_slew_a_per_s)
        self._clock = bench.clock if clock is None else clock
        self._step_s = float(ramp_step_s)
        self._closed = False

    @property
    def max_current_a(self) -> float:
        """Return the software current limit per axis, A."""
        return self._limit_a

    @property
    def max_slew_a_per_s(self) -> float:
        """Return the slew-rate limit of ``ramp_to``, A/s."""
        return self._slew_a_per_s

    def identify(self) -> str:
        """Return a one-line identification."""
        return f"fluxcal virtual coil supply (simulated; 3 axes, +/-{self._limit_a:g} A)"

    def clear_errors(self) -> list[str]:
        """Return the error queue's contents: the simulated supply never queues errors."""
        self._check_open()
        return []

    def set_currents(self, currents_a: Float64Array, *, verify: bool = True) -> None:
        """Set the three axis currents (3,) A at once, after checking every limit.

        The simulated supply always reaches its setpoint, so ``verify`` changes nothing.
        """
        self._check_open()
        self._bench.set_coil_currents(self._checked(currents_a))

    def setpoints_a(self) -> Float64Array:
        """Return the (3,) current setpoints, A."""
        return self._bench.coil_setpoints_a()

    def read_currents(self) -> Float64Array:
        """Return the (3,) measured output currents, A."""
        self._check_open()
        return self._bench.coil_currents_a()

    def set_output(self, on: bool) -> None:
        """Switch all three outputs on or off."""
        self._check_open()
        for axis in range(3):
            self._bench.set_output(axis, bool(on))

    def output_on(self) -> tuple[bool, bool, bool]:
        """Return the three output states."""
        return self._bench.output_on()

    def ramp_to(self, currents_a: Float64Array, slew_a_per_s: float | None = None) -> None:
        """Move to ``currents_a`` (3,) A in steps no faster than the slew rate (A/s)."""
        self._check_open()
        target = self._checked(currents_a)
        slew = self._slew_a_per_s if slew_a_per_s is None else slew_a_per_s
        if not _is_positive_number(slew):
            raise CoilLimitError(f"slew rate {slew!r} A/s must be > 0; nothing was applied.")
        if slew > self._slew_a_per_s * (1 + 1e-12):
            raise CoilLimitError(
                f"slew rate {slew:g} A/s exceeds the limit {self._slew_a_per_s:g} A/s; "
                "nothing was applied."
            )
        start = self._bench.coil_setpoints_a()
        delta = target - start
        steps = math.ceil(float(np.max(np.abs(delta))) / (slew * self._step_s) - 1e-9)
        for k in range(1, steps + 1):
            self._clock.sleep(self._step_s)
            self._bench.set_coil_currents(start + delta * (k / steps))
        self._bench.set_coil_currents(target)

    def safe_off(self) -> None:
        """Ramp to zero and switch off; fall back to a direct zero if the ramp fails."""
        try:
            self.ramp_to(np.zeros(3))
        except InstrumentError:
            try:
                self._bench.set_coil_currents(np.zeros(3))
            except InstrumentError:
                pass
        finally:
            for axis in range(3):
                self._bench.set_output(axis, False)

    def close(self) -> None:
        """Release the supply (outputs are left as they are: call ``safe_off`` first)."""
        self._closed = True

    def _checked(self, currents_a: Float64Array) -> Float64Array:
        currents = np.array(currents_a, dtype=np.float64)
        if currents.shape != (3,):
            raise CoilLimitError(
                f"currents have shape {currents.shape}; give three amperes (x, y, z); "
                "nothing was applied."
            )
        for axis, c in enumerate(currents):
            if not (math.isfinite(c) and abs(c) <= self._limit_a * (1 + 1e-12)):
                raise CoilLimitError(
                    f"coil axis {axis}: {c:+.6g} A is outside +/-{self._limit_a:g} A; "
                    "nothing was applied."
                )
        return currents

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError("virtual coil supply: it was closed; open a new one.")


class SimTurntable:
    """The virtual bench's motorised rotation stage (and re-mount), acting at once.

    Args:
        bench: the virtual bench whose sensor it turns.
    """

    def __init__(self, bench: VirtualBench) -> None:
        self._bench = bench
        self._closed = False

    def identify(self) -> str:
        """Return a one-line identification."""
        return "fluxcal virtual rotation stage (simulated)"

    def set_orientation(
        self, angle_deg: float, *, site: Site = "coil", mount: Mount = "upright"
    ) -> None:
        """Put the sensor at ``angle_deg`` (right-hand about lab +z) on ``site`` with ``mount``."""
        if self._closed:
            raise LinkError("virtual rotation stage: it was closed; open a new one.")
        self._bench.set_orientation(angle_deg, site, mount)

    def orientation(self) -> tuple[float, Site, Mount]:
        """Return (angle_deg, site, mount)."""
        return self._bench.orientation()

    def close(self) -> None:
        """Release the stage."""
        self._closed = True


@dataclass
class SimBench:
    """A virtual bench with its clock and its three simulated drivers."""

    bench: VirtualBench
    clock: SimClock
    daq: SimDaq
    coil: SimCoilSupply
    turntable: SimTurntable

    def coil_limits(self, max_current_a: float, max_slew_a_per_s: float) -> None:
        """Replace the coil driver by one with these software limits (A, A/s).

        The current limit is capped at the scenario's supply rating (``coil.max_current_a``):
        a bench file may ask for less than the supply can do, never for more.
        """
        ceiling = self.bench.scenario.coil.max_current_a
        self.coil = SimCoilSupply(
            self.bench,
            max_current_a=min(max_current_a, ceiling),
            max_slew_a_per_s=max_slew_a_per_s,
            clock=self.clock,
        )

    def close(self) -> None:
        """Switch the coil off safely and release every driver."""
        try:
            self.coil.safe_off()
        finally:
            self.daq.close()
            self.coil.close()
            self.turntable.close()

    def __enter__(self) -> SimBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_sim_bench(
    scenario: Scenario | str | Path | None = None, speed: float = math.inf
) -> SimBench:
    """Return a virtual bench (a Scenario, a scenario file, or None for paper.toml) and drivers."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    clock = SimClock(speed)
    bench = VirtualBench(scenario, clock)
    return SimBench(bench, clock, SimDaq(bench), SimCoilSupply(bench), SimTurntable(bench))
