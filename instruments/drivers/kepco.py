"""Kepco BOP bipolar supplies in current mode, one per coil axis, over RS-232 or a socket.

The SCPI subset used, its terminators and timeouts are in docs/protocols.md (section "Kepco
BOP"). The BOP's RS-232 defaults are 8N1 with XON/XOFF; the baud rate must be set on the front
panel (it ships switched off) and given here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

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

DEFAULT_COMPLIANCE_V = 10.0


def format_current(current_a: float) -> str:
    """Format a current in amperes for the wire: 6 decimals (1 uA), never ``-0.000000``."""
    return f"{round(current_a, 6) + 0.0:.6f}"


def format_voltage(voltage_v: float) -> str:
    """Format a voltage in volts for the wire: 3 decimals (1 mV)."""
    return f"{round(voltage_v, 3) + 0.0:.3f}"


def _printable(reply: str) -> str:
    if not reply:
        raise ValueError("empty identity")
    return reply


class KepcoBop:
    """One Kepco BOP bipolar supply in current mode, driving one coil axis.

    Args:
        link: an open serial link (``open_link``: real port, pty, or socket:// URL); owned.
        axis: the lab axis it drives, "x", "y" or "z" (named in every message).
        max_current_a: software current limit, checked before anything is sent.
        compliance_v: the voltage limit set with ``VOLT`` in current mode.
        write_terminator, read_terminator: line ends (the BOP parses at CR or LF, ends replies
            with CR LF).
        timeout_s: read timeout in seconds (None: the link's own).
        retries: extra attempts for idempotent queries.
    """

    def __init__(
        self,
        link: SerialLink,
        *,
        axis: str = "x",
        max_current_a: float = DEFAULT_MAX_CURRENT_A,
        compliance_v: float = DEFAULT_COMPLIANCE_V,
        write_terminator: str = "\n",
        read_terminator: str = "\n",
        timeout_s: float | None = None,
        retries: int = 2,
    ) -> None:
        if axis not in AXES:
            raise ConfigError(f"axis = {axis!r} must be one of {AXES}.")
        if not (math.isfinite(max_current_a) and max_current_a > 0):
            raise ConfigError(f"axis {axis}: max_current_a = {max_current_a} must be > 0 A.")
        if not (math.isfinite(compliance_v) and compliance_v > 0):
            raise ConfigError(f"axis {axis}: compliance_v = {compliance_v} must be > 0 V.")
        self._axis = axis
        self._who = f"Kepco BOP axis {axis}"
        self._link = ScpiLink(
            link,
            name=self._who,
            write_terminator=write_terminator,
            read_terminator=read_terminator,
            timeout_s=timeout_s,
            retries=retries,
        )
        self._max_current_a = float(max_current_a)
        self._compliance_v = float(compliance_v)
        self._setpoint_a = 0.0
        self._output_on = False

    @property
    def axis(self) -> str:
        """Return the lab axis this supply drives."""
        return self._axis

    @property
    def compliance_v(self) -> float:
        """Return the compliance voltage in volts."""
        return self._compliance_v

    @property
    def measure_command(self) -> str:
        """Return the query that reads the output current."""
        return "MEAS:CURR?"

    def identify(self) -> str:
        """Return the ``*IDN?`` string (manufacturer, model, serial, firmware)."""
        return self._link.query("*IDN?", idempotent=True, parse=_printable)

    def configure(self) -> None:
        """Clear status, select current mode, set the compliance; learn setpoint and output."""
        volt = f"VOLT {format_voltage(self._compliance_v)}"
        with self._link.lock:
            self._link.write("*CLS")
            self._link.write("FUNC:MODE CURR")
            self._link.write(volt)
            self._link.check_errors("*CLS; FUNC:MODE CURR; " + volt)
            self.query_setpoint_a()
            self._output_on = self._link.query("OUTP?", idempotent=True, parse=parse_bool)

    def clear_errors(self) -> list[str]:
        """Drain the error queue (``SYST:ERR?``) and return its entries."""
        return self._link.drain_errors()

    def set_current(self, current_a: float) -> None:
        """Set the output current in amperes, strictly within +/- max_current_a."""
        if not abs(current_a) <= self._max_current_a:
            raise CoilLimitError(
                f"{self._who}: {current_a:+.6f} A is outside +/-{self._max_current_a} A. "
                "Nothing was sent."
            )
        command = f"CURR {format_current(current_a)}"
        with self._link.lock:
            self._link.write(command)
            self._link.check_errors(command)
        self._setpoint_a = float(format_current(current_a))

    def setpoint_a(self) -> float:
        """Return the setpoint last accepted, amperes."""
        return self._setpoint_a

    def query_setpoint_a(self) -> float:
        """Ask the supply for its setpoint (``CURR?``), amperes, and remember it."""
        self._setpoint_a = self._link.query("CURR?", idempotent=True, parse=parse_float)
        return self._setpoint_a

    def read_current(self) -> float:
        """Return the measured output current (``MEAS:CURR?``), amperes."""
        return self._link.query("MEAS:CURR?", idempotent=True, parse=parse_float)

    def set_output(self, on: bool) -> None:
        """Switch the output on or off and check the error queue."""
        command = "OUTP ON" if on else "OUTP OFF"
        with self._link.lock:
            self._link.write(command)
            self._link.check_errors(command)
        self._output_on = bool(on)

    def output_on(self) -> bool:
        """Return the output state as last set or read."""
        return self._output_on

    def close(self) -> None:
        """Close the link."""
        self._link.close()


class KepcoBopSupply(ThreeAxisSupply):
    """Three Kepco BOPs (lab x, y, z, one link each) as one ``CoilSupply``.

    Args:
        links: three open serial links, x, y, z; owned.
        max_current_a: software current limit per axis, amperes.
        compliance_v: compliance voltage of every BOP, volts.
        write_terminator, read_terminator, timeout_s, retries: as for ``KepcoBop``.
        configure: configure at once (``configure()``: current mode, compliance, and the
            present setpoints and output states read back), so the supply is ready to use.
        **supply: ``ThreeAxisSupply`` options (max_slew_a_per_s, readback_tolerance_a,
            settle_s, readback_timeout_s, poll_s, ramp_step_s, clock).
    """

    def __init__(
        self,
        links: Sequence[SerialLink],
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
        if len(links) != 3:
            raise ConfigError(f"kepco-bop needs 3 links (x, y, z), got {len(links)}.")
        bops = [
            KepcoBop(
                link,
                axis=axis,
                max_current_a=max_current_a,
                compliance_v=compliance_v,
                write_terminator=write_terminator,
                read_terminator=read_terminator,
                timeout_s=timeout_s,
                retries=retries,
            )
            for link, axis in zip(links, AXES, strict=True)
        ]
        super().__init__(bops, max_current_a=max_current_a, clock=clock, name="kepco-bop", **supply)
        if configure:
            self.configure()

    @classmethod
    def open(
        cls,
        urls: Sequence[str],
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        xonxoff: bool = True,
        configure: bool = True,
        **options: Any,
    ) -> KepcoBopSupply:
        """Open the three links (x, y, z URLs) and build (and configure) the supply."""
        if len(urls) != 3:
            raise ConfigError(f"kepco-bop needs 3 links (x, y, z), got {len(urls)}: {urls}.")
        links: list[Any] = []
        try:
            for url in urls:
                links.append(
                    open_link(url, baudrate=baudrate, timeout_s=timeout_s, xonxoff=xonxoff)
                )
            supply = cls(links, configure=configure, **options)
        except BaseException:
            for link in links:
                link.close()
            raise
        return supply
