"""A three-channel coil driver on one SCPI link (``triaxis-scpi``).

Channels are named by SCPI numeric suffixes, one per command, so every command stands alone:
``SOUR2:CURR 0.250000`` sets channel 2 (lab y), ``MEAS2:CURR?`` reads it, ``OUTP2 ON`` switches
it. There is no selected-channel state (no ``INST:NSEL``) that a lost reply or a reconnect could
leave pointing at the wrong coil; docs/protocols.md has the table and
docs/decisions/triaxis-channel-syntax.md the reasons. Channel n = 1, 2, 3 drives lab x, y, z.
The three channels share one error queue.
"""

from __future__ import annotations

import math
from typing import Any

from instruments.drivers.kepco import DEFAULT_COMPLIANCE_V, format_current, format_voltage
from instruments.drivers.scpi import (
    DEFAULT_BAUDRATE,
    DEFAULT_TIMEOUT_S,
    ScpiLink,
    SerialLink,
    open_link,
    parse_bool,
    parse_float,
)
from instruments.drivers.supply import AXES, DEFAULT_MAX_CURRENT_A, ThreeAxisSupply
from instruments.errors import CoilLimitError, ConfigError
from instruments.interfaces import Clock


def _identity(reply: str) -> str:
    if not reply:
        raise ValueError("empty identity")
    return reply


class TriaxisChannel:
    """One channel (1, 2, 3 = lab x, y, z) of the tri-axis driver, on the shared link.

    Args:
        link: the driver's shared ``ScpiLink``.
        channel: 1, 2 or 3.
        max_current_a: software current limit, checked before anything is sent.
        compliance_v: the channel's voltage limit, volts.
    """

    def __init__(
        self,
        link: ScpiLink,
        channel: int,
        *,
        max_current_a: float = DEFAULT_MAX_CURRENT_A,
        compliance_v: float = DEFAULT_COMPLIANCE_V,
    ) -> None:
        if channel not in (1, 2, 3):
            raise ConfigError(f"channel = {channel} must be 1, 2 or 3 (lab x, y, z).")
        if not (math.isfinite(max_current_a) and max_current_a > 0):
            raise ConfigError(f"channel {channel}: max_current_a = {max_current_a} must be > 0 A.")
        if not (math.isfinite(compliance_v) and compliance_v > 0):
            raise ConfigError(f"channel {channel}: compliance_v = {compliance_v} must be > 0 V.")
        self._link = link
        self._n = channel
        self._axis = AXES[channel - 1]
        self._who = f"tri-axis channel {channel} (axis {self._axis})"
        self._max_current_a = float(max_current_a)
        self._compliance_v = float(compliance_v)
        self._setpoint_a = 0.0
        self._output_on = False

    @property
    def axis(self) -> str:
        """Return the lab axis this channel drives."""
        return self._axis

    @property
    def channel(self) -> int:
        """Return the SCPI channel number, 1 to 3."""
        return self._n

    @property
    def compliance_v(self) -> float:
        """Return the compliance voltage in volts."""
        return self._compliance_v

    @property
    def measure_command(self) -> str:
        """Return the query that reads the output current."""
        return f"MEAS{self._n}:CURR?"

    def identify(self) -> str:
        """Return the driver's ``*IDN?`` string (shared by the three channels)."""
        return self._link.query("*IDN?", idempotent=True, parse=_identity, who=self._who)

    def configure(self) -> None:
        """Select current mode, set the compliance; learn setpoint and output state."""
        mode = f"SOUR{self._n}:FUNC:MODE CURR"
        volt = f"SOUR{self._n}:VOLT {format_voltage(self._compliance_v)}"
        with self._link.lock:
            self._link.write(mode)
            self._link.write(volt)
            self._link.check_errors(f"{mode}; {volt}", who=self._who)
            self.query_setpoint_a()
            self._output_on = self._link.query(
                f"OUTP{self._n}?", idempotent=True, parse=parse_bool, who=self._who
            )

    def clear_errors(self) -> list[str]:
        """Drain the shared error queue and return its entries."""
        return self._link.drain_errors(who=self._who)

    def set_current(self, current_a: float) -> None:
        """Set the channel's current in amperes, strictly within +/- max_current_a."""
        if not abs(current_a) <= self._max_current_a:
            raise CoilLimitError(
                f"{self._who}: {current_a:+.6f} A is outside +/-{self._max_current_a} A. "
                "Nothing was sent."
            )
        command = f"SOUR{self._n}:CURR {format_current(current_a)}"
        with self._link.lock:
            self._link.write(command)
            self._link.check_errors(command, who=self._who)
        self._setpoint_a = float(format_current(current_a))

    def setpoint_a(self) -> float:
        """Return the setpoint last accepted, amperes."""
        return self._setpoint_a

    def query_setpoint_a(self) -> float:
        """Ask for the channel's setpoint (``SOURn:CURR?``), amperes, and remember it."""
        self._setpoint_a = self._link.query(
            f"SOUR{self._n}:CURR?", idempotent=True, parse=parse_float, who=self._who
        )
        return self._setpoint_a

    def read_current(self) -> float:
        """Return the channel's measured current (``MEASn:CURR?``), amperes."""
        return self._link.query(
            self.measure_command, idempotent=True, parse=parse_float, who=self._who
        )

    def set_output(self, on: bool) -> None:
        """Switch the channel's output on or off and check the error queue."""
        command = f"OUTP{self._n} {'ON' if on else 'OFF'}"
        with self._link.lock:
            self._link.write(command)
            self._link.check_errors(command, who=self._who)
        self._output_on = bool(on)

    def output_on(self) -> bool:
        """Return the output state as last set or read."""
        return self._output_on

    def close(self) -> None:
        """Do nothing: the supply closes the shared link once."""


class TriaxisSupply(ThreeAxisSupply):
    """A three-channel coil driver on one link as one ``CoilSupply``.

    Args:
        link: the open serial link; owned.
        max_current_a: software current limit per channel, amperes.
        compliance_v: compliance voltage of every channel, volts.
        write_terminator, read_terminator, timeout_s, retries: as for ``ScpiLink``.
        configure: configure at once (``configure()``: current mode, compliance, and the
            present setpoints and output states read back), so the supply is ready to use.
        **supply: ``ThreeAxisSupply`` options (max_slew_a_per_s, readback_tolerance_a,
            settle_s, readback_timeout_s, poll_s, ramp_step_s).
    """

    def __init__(
        self,
        link: SerialLink,
        *,
        max_current_a: float = DEFAULT_MAX_CURRENT_A,
        compliance_v: float = DEFAULT_COMPLIANCE_V,
        write_terminator: str = "\n",
        read_terminator: str = "\n",
        timeout_s: float | None = None,
        retries: int = 2,
        clock: Clock | None = None,
        configure: bool = True,
        **supply: Any,
    ) -> None:
        self._link = ScpiLink(
            link,
            name="tri-axis supply",
            write_terminator=write_terminator,
            read_terminator=read_terminator,
            timeout_s=timeout_s,
            retries=retries,
        )
        channels = [
            TriaxisChannel(self._link, n, max_current_a=max_current_a, compliance_v=compliance_v)
            for n in (1, 2, 3)
        ]
        super().__init__(
            channels, max_current_a=max_current_a, clock=clock, name="triaxis-scpi", **supply
        )
        if configure:
            self.configure()

    def identify(self) -> str:
        """Return the driver's ``*IDN?`` string."""
        return self._link.query("*IDN?", idempotent=True, parse=_identity)

    def configure(self) -> None:
        """Clear status once (``*CLS``), then configure the three channels."""
        with self._link.lock:
            self._link.write("*CLS")
            super().configure()

    def clear_errors(self) -> list[str]:
        """Drain the shared error queue and return its entries."""
        return self._link.drain_errors()

    def close(self) -> None:
        """Close the shared link."""
        self._link.close()

    @classmethod
    def open(
        cls,
        url: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        xonxoff: bool = True,
        configure: bool = True,
        **options: Any,
    ) -> TriaxisSupply:
        """Open the link at ``url`` and build (and configure) the supply."""
        link = open_link(url, baudrate=baudrate, timeout_s=timeout_s, xonxoff=xonxoff)
        try:
            supply = cls(link, configure=configure, **options)
        except BaseException:
            link.close()
            raise
        return supply
