"""The three-axis coil supply built from three single-axis channels (shared by the SCPI drivers).

A channel (``CoilAxis``) speaks to one output: a Kepco BOP on its own link, or one channel of a
tri-axis driver on a shared link. ``ThreeAxisSupply`` turns three of them into the ``CoilSupply``
protocol: limits checked for all three axes before anything is sent, the readback verified after
settling, bounded-slew ramps timed on an injected clock, and a ``safe_off`` that works axis by
axis so one failed link cannot leave the other coils energised.

Axis order is lab x, y, z: ``currents_a[j]`` drives the coil pair whose nominal axis is lab axis
``j``. Currents are amperes, positive as the supply defines it; slew rates A/s; times seconds.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import Protocol, Self

import numpy as np

from instruments.benchfile import HARD_MAX_CURRENT_A, HARD_MAX_SLEW_A_PER_S
from instruments.errors import CoilLimitError, ConfigError, InstrumentError, ReadbackError
from instruments.interfaces import Clock, Float64Array
from instruments.sim.clock import WallClock

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")
DEFAULT_MAX_CURRENT_A = 1.0
DEFAULT_MAX_SLEW_A_PER_S = 2.0
DEFAULT_READBACK_TOLERANCE_A = 2e-3
DEFAULT_SETTLE_S = 0.2
DEFAULT_READBACK_TIMEOUT_S = 2.0
DEFAULT_POLL_S = 0.05
DEFAULT_RAMP_STEP_S = 0.05
SAFE_OFF_ATTEMPTS = 3
"""How often safe_off sends 0 A and output-off to an axis whose confirmation failed."""
DEFAULT_SAFE_OFF_PATIENCE_S = 10.0
"""Wall seconds safe_off keeps retrying an axis it could not confirm (a link coming back)."""
SAFE_OFF_RETRY_S = 0.25
"""Wall seconds between those retries."""


class CoilAxis(Protocol):
    """One output channel of a coil supply (the per-axis half of a driver)."""

    @property
    def axis(self) -> str:
        """Return the lab axis this channel drives: "x", "y" or "z"."""
        ...

    @property
    def compliance_v(self) -> float: ...

    @property
    def measure_command(self) -> str:
        """Return the query that reads the output current (named in readback errors)."""
        ...

    def identify(self) -> str: ...

    def configure(self) -> None:
        """Put the channel in current mode with its compliance; learn setpoint and output state."""
        ...

    def clear_errors(self) -> list[str]: ...

    def set_current(self, current_a: float) -> None:
        """Send the setpoint in amperes and check the error queue."""
        ...

    def setpoint_a(self) -> float:
        """Return the setpoint last accepted by the device, amperes."""
        ...

    def query_setpoint_a(self) -> float:
        """Ask the device for its setpoint, amperes (and remember it)."""
        ...

    def read_current(self) -> float:
        """Return the measured output current in amperes."""
        ...

    def set_output(self, on: bool) -> None: ...

    def output_on(self) -> bool: ...

    def close(self) -> None: ...


def _check_positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} = {value} must be a finite number > 0.")
    return float(value)


class ThreeAxisSupply:
    """Three coil channels (x, y, z) as one ``CoilSupply``.

    Args:
        axes: the x, y and z channels, in that order.
        max_current_a: software limit on every axis, |I| <= max_current_a.
        max_slew_a_per_s: the fastest ramp ``ramp_to`` allows.
        readback_tolerance_a: |measured - setpoint| allowed after settling.
        settle_s: wait after a setpoint change before the readback is compared.
        readback_timeout_s: how long past ``settle_s`` a lagging readback may take to agree.
        poll_s: interval between readback polls.
        ramp_step_s: nominal interval between ramp steps.
        clock: time source for every wait (default: the wall clock).
        safe_off_patience_s: wall seconds ``safe_off`` goes on retrying an axis it could not
            confirm at 0 A and off, for a link that drops out and comes back (0: no retries).
        wall_clock: the wall clock those retries are timed on (a link comes back in wall
            time, also when ``clock`` is an emulated bench's faster clock).
        name: the supply's name in messages.
    """

    def __init__(
        self,
        axes: Sequence[CoilAxis],
        *,
        max_current_a: float = DEFAULT_MAX_CURRENT_A,
        max_slew_a_per_s: float = DEFAULT_MAX_SLEW_A_PER_S,
        readback_tolerance_a: float = DEFAULT_READBACK_TOLERANCE_A,
        settle_s: float = DEFAULT_SETTLE_S,
        readback_timeout_s: float = DEFAULT_READBACK_TIMEOUT_S,
        poll_s: float = DEFAULT_POLL_S,
        ramp_step_s: float = DEFAULT_RAMP_STEP_S,
        clock: Clock | None = None,
        safe_off_patience_s: float = DEFAULT_SAFE_OFF_PATIENCE_S,
        wall_clock: Clock | None = None,
        name: str = "coil supply",
    ) -> None:
        if len(axes) != 3:
            raise ConfigError(f"{name}: needs exactly 3 axes (x, y, z), got {len(axes)}.")
        self._axes = tuple(axes)
        self._max_current_a = _check_positive("max_current_a", max_current_a)
        self._max_slew = _check_positive("max_slew_a_per_s", max_slew_a_per_s)
        # the same ceiling as the bench file's, for a driver built in code
        if self._max_current_a > HARD_MAX_CURRENT_A:
            raise ConfigError(
                f"{name}: max_current_a = {max_current_a} A is above fluxcal's ceiling "
                f"{HARD_MAX_CURRENT_A} A; no file or option can raise it."
            )
        if self._max_slew > HARD_MAX_SLEW_A_PER_S:
            raise ConfigError(
                f"{name}: max_slew_a_per_s = {max_slew_a_per_s} A/s is above fluxcal's ceiling "
                f"{HARD_MAX_SLEW_A_PER_S} A/s; no file or option can raise it."
            )
        self._tolerance_a = _check_positive("readback_tolerance_a", readback_tolerance_a)
        self._settle_s = _check_positive("settle_s", settle_s)
        self._readback_timeout_s = _check_positive("readback_timeout_s", readback_timeout_s)
        self._poll_s = _check_positive("poll_s", poll_s)
        self._ramp_step_s = _check_positive("ramp_step_s", ramp_step_s)
        self._clock: Clock = clock if clock is not None else WallClock()
        if not (math.isfinite(safe_off_patience_s) and safe_off_patience_s >= 0):
            raise ConfigError(
                f"safe_off_patience_s = {safe_off_patience_s} must be a finite number >= 0."
            )
        self._patience_s = float(safe_off_patience_s)
        self._wall: Clock = wall_clock if wall_clock is not None else WallClock()
        self._name = name

    # --- CoilSupply -------------------------------------------------------------------------

    @property
    def max_current_a(self) -> float:
        """Return the software current limit per axis, amperes."""
        return self._max_current_a

    @property
    def max_slew_a_per_s(self) -> float:
        """Return the fastest slew rate ``ramp_to`` allows, A/s."""
        return self._max_slew

    @property
    def axes(self) -> tuple[CoilAxis, ...]:
        """Return the x, y, z channels."""
        return self._axes

    def identify(self) -> str:
        """Return the three channels' identities, "x: ...; y: ...; z: ..."."""
        return "; ".join(f"{ax.axis}: {ax.identify()}" for ax in self._axes)

    def configure(self) -> None:
        """Configure every channel (current mode, compliance) and learn its state."""
        for ax in self._axes:
            ax.configure()

    def clear_errors(self) -> list[str]:
        """Drain every channel's error queue; return the entries prefixed with the axis."""
        entries: list[str] = []
        for ax in self._axes:
            entries.extend(f"{ax.axis}: {entry}" for entry in ax.clear_errors())
        return entries

    def set_currents(self, currents_a: Float64Array, *, verify: bool = True) -> None:
        """Step the (3,) currents in amperes at once; with ``verify``, check the readback.

        Without ``verify`` (stepping a sweep) an axis whose setpoint does not change is not
        sent again, so a sweep along one axis costs one command and its error-queue check per
        step; with it every axis is sent, whatever the driver last remembers.
        """
        target = self._check_currents(currents_a)
        for ax, value in zip(self._axes, target, strict=True):
            if verify or round(float(value), 6) + 0.0 != ax.setpoint_a():
                ax.set_current(float(value))
        if verify:
            self._verify_readback()

    def setpoints_a(self) -> Float64Array:
        """Return the (3,) setpoints last accepted by the device, amperes."""
        return np.array([ax.setpoint_a() for ax in self._axes], dtype=np.float64)

    def read_currents(self) -> Float64Array:
        """Return the (3,) measured output currents, amperes."""
        return np.array([ax.read_current() for ax in self._axes], dtype=np.float64)

    def set_output(self, on: bool) -> None:
        """Switch all three outputs on or off (error queue checked after each)."""
        for ax in self._axes:
            ax.set_output(on)

    def output_on(self) -> tuple[bool, bool, bool]:
        """Return the three output states as last set."""
        x, y, z = (ax.output_on() for ax in self._axes)
        return (x, y, z)

    def ramp_to(self, currents_a: Float64Array, slew_a_per_s: float | None = None) -> None:
        """Ramp linearly to the (3,) currents in amperes, no axis faster than ``slew_a_per_s``."""
        target = self._check_currents(currents_a)
        slew = self._check_slew(slew_a_per_s)
        self._ramp(target, slew, keep_going=False)
        self._verify_readback()

    def safe_off(self) -> None:
        """Ramp every axis to 0 A and switch it off, axis by axis, working around failures.

        A failed ramp step is followed by a direct step to 0 A; 0 A and output-off are sent up
        to ``SAFE_OFF_ATTEMPTS`` times, then retried every ``SAFE_OFF_RETRY_S`` for up to
        ``safe_off_patience_s`` wall seconds while the axis stays unconfirmed. Faults it worked
        around are logged; it raises InstrumentError, naming each axis and its state, only for
        an axis it could not confirm both at 0 A and off.
        """
        notes: dict[str, list[str]] = {ax.axis: [] for ax in self._axes}
        for ax in self._axes:
            # Stale entries would be blamed on the first ramp step; a fresh setpoint beats the
            # cache, which misses a command whose error check was lost with the link.
            try:
                for entry in ax.clear_errors():
                    notes[ax.axis].append(f"{entry} was queued before safe_off")
                ax.query_setpoint_a()
            except Exception as exc:  # noqa: BLE001 - the other axes must still be made safe
                notes[ax.axis].append(f"before the ramp: {exc}")
        failed = self._ramp(np.zeros(3), self._max_slew, keep_going=True)
        zeroed: dict[str, bool] = {}
        off: dict[str, bool] = {}
        for ax in self._axes:
            zeroed[ax.axis] = ax.axis not in failed
            if not zeroed[ax.axis]:
                notes[ax.axis].append(f"ramp: {failed[ax.axis]}")
                # A step to zero beats a coil left energised; an absolute setpoint is safe to
                # send again when its confirmation was lost.
                zeroed[ax.axis] = self._attempt(
                    partial(ax.set_current, 0.0), "step to 0 A", notes[ax.axis]
                )
            off[ax.axis] = self._attempt(
                partial(ax.set_output, False), "output off", notes[ax.axis]
            )
        self._retry_until_safe(zeroed, off, notes)
        stuck: list[str] = []
        for ax in self._axes:
            for note in notes[ax.axis]:
                log.warning("%s: safe_off axis %s: %s", self._name, ax.axis, note)
            if not (zeroed[ax.axis] and off[ax.axis]):
                current = "at 0 A" if zeroed[ax.axis] else "current unknown"
                state = f"{current}, output {'off' if off[ax.axis] else 'maybe on'}"
                stuck.append(f"axis {ax.axis} ({state}): {'; '.join(notes[ax.axis])}")
        if stuck:
            raise InstrumentError(
                f"{self._name}: safe_off could not make every axis safe: {' | '.join(stuck)}. "
                "Switch those outputs off at the supply by hand, then check the link. The "
                "other axes are at 0 A and off."
            )

    def _retry_until_safe(
        self, zeroed: dict[str, bool], off: dict[str, bool], notes: dict[str, list[str]]
    ) -> None:
        """Retry 0 A and output-off on unconfirmed axes for up to the patience, wall time."""
        start_s = self._wall.now()
        while not all(zeroed[a] and off[a] for a in zeroed):
            if self._wall.now() - start_s + SAFE_OFF_RETRY_S > self._patience_s:
                break
            self._wall.sleep(SAFE_OFF_RETRY_S)
            for ax in self._axes:
                a = ax.axis
                if zeroed[a] and off[a]:
                    continue
                last: list[str] = []
                if not zeroed[a]:
                    zeroed[a] = self._attempt(partial(ax.set_current, 0.0), "step to 0 A", last, 1)
                if zeroed[a] and not off[a]:
                    off[a] = self._attempt(partial(ax.set_output, False), "output off", last, 1)
                if zeroed[a] and off[a]:
                    waited_s = self._wall.now() - start_s
                    notes[a].append(f"confirmed at 0 A and off after {waited_s:.2f} s of retries")
                elif self._wall.now() - start_s + SAFE_OFF_RETRY_S > self._patience_s:
                    notes[a].append(f"still failing after {self._patience_s:g} s: {last[-1]}")

    @staticmethod
    def _attempt(
        action: Callable[[], None], what: str, notes: list[str], attempts: int = SAFE_OFF_ATTEMPTS
    ) -> bool:
        for attempt in range(1, attempts + 1):
            try:
                action()
                return True
            except Exception as exc:  # noqa: BLE001 - keep going, report in safe_off
                notes.append(f"{what} (attempt {attempt}): {exc}")
        return False

    def close(self) -> None:
        """Close every channel's link (does not switch anything off; call safe_off first)."""
        for ax in self._axes:
            ax.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.safe_off()
        finally:
            self.close()

    # --- internals --------------------------------------------------------------------------

    def _check_currents(self, currents_a: Float64Array) -> Float64Array:
        values = np.asarray(currents_a, dtype=np.float64)
        if values.shape != (3,):
            raise CoilLimitError(
                f"{self._name}: currents_a has shape {values.shape}; give three currents "
                "(x, y, z) in amperes. Nothing was sent."
            )
        for ax, value in zip(self._axes, values, strict=True):
            if not abs(value) <= self._max_current_a:
                raise CoilLimitError(
                    f"{self._name}: axis {ax.axis} current {value:+.6f} A is outside the limit "
                    f"+/-{self._max_current_a} A. Nothing was sent."
                )
        return values

    def _check_slew(self, slew_a_per_s: float | None) -> float:
        if slew_a_per_s is None:
            return self._max_slew
        if not 0 < slew_a_per_s <= self._max_slew:
            raise CoilLimitError(
                f"{self._name}: slew rate {slew_a_per_s} A/s must be in (0, {self._max_slew}] "
                "A/s. Nothing was sent."
            )
        return float(slew_a_per_s)

    def _ramp(self, target: Float64Array, slew: float, *, keep_going: bool) -> dict[str, str]:
        """Step from the setpoints to ``target``; never ahead of the line of slope ``slew``."""
        start = self.setpoints_a()
        delta = target - start
        largest_a = float(np.max(np.abs(delta)))
        failed: dict[str, str] = {}
        if largest_a == 0.0:
            return failed
        duration_s = largest_a / slew
        n_steps = max(1, math.ceil(duration_s / self._ramp_step_s - 1e-9))
        step_s = duration_s / n_steps
        t0_s = self._clock.now()
        moving = [i for i in range(3) if delta[i] != 0.0]
        for k in range(1, n_steps + 1):
            # Step k's value lies on the line at t0 + k*step_s and is sent no earlier, so the
            # setpoint never runs ahead of the bounded-slew trajectory even when the link is slow.
            wait_s = t0_s + k * step_s - self._clock.now()
            if wait_s > 0:
                self._clock.sleep(wait_s)
            values = target if k == n_steps else start + delta * (k / n_steps)
            for i in moving:
                ax = self._axes[i]
                if ax.axis in failed:
                    continue
                try:
                    ax.set_current(float(values[i]))
                except Exception as exc:
                    if not keep_going:
                        raise
                    failed[ax.axis] = str(exc)
        return failed

    def _verify_readback(self) -> None:
        """Wait ``settle_s``, then poll until each powered axis reads its setpoint."""
        powered = [ax for ax in self._axes if ax.output_on()]
        if not powered:
            return
        self._clock.sleep(self._settle_s)
        deadline_s = self._clock.now() + self._readback_timeout_s
        for ax in powered:
            setpoint_a = ax.setpoint_a()
            while True:
                reading_a = ax.read_current()
                if abs(reading_a - setpoint_a) <= self._tolerance_a:
                    break
                if self._clock.now() >= deadline_s:
                    raise ReadbackError(
                        f"{self._name}: axis {ax.axis} reads {reading_a:+.6f} A against the "
                        f"setpoint {setpoint_a:+.6f} A (tolerance {self._tolerance_a} A) "
                        f"{self._settle_s + self._readback_timeout_s:.3g} s after the change "
                        f"({ax.measure_command!r}). Check the coil wiring (open circuit?), "
                        f"the compliance voltage ({ax.compliance_v} V) and the coil's resistance."
                    )
                self._clock.sleep(self._poll_s)
