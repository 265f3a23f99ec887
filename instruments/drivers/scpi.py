"""A small line-protocol link over pyserial: SCPI supplies and the bench turntable share it.

The link writes one command per line, reads one reply line per query, retries only idempotent
queries, and drains a SCPI error queue (``SYST:ERR?`` until ``0,"No error"``). Every failure is
a typed error whose message names the instrument (and axis), the command and the reply. The wire
formats, terminators and timeouts are tabulated in docs/protocols.md.

Synchronisation rules (why the link behaves as it does):
- Before each query the input buffer is discarded, so a stray line can never be taken for the
  answer; empty lines before a reply are skipped (a Kepco BOP on RS-232 may answer a parsed line
  with a bare CR LF).
- After a timeout the link is out of step: a late reply may still be on its way. Before the next
  query it reads and discards until the line has been quiet for one timeout.
- After the transport fails (socket closed, USB adapter unplugged) the next operation closes and
  reopens the port once, so a link that comes back is used again without a new driver.
"""

from __future__ import annotations

import logging
import re
import socket
import string
import threading
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

import serial

from instruments.errors import ConfigError, DeviceError, InstrumentError, LinkError

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_BAUDRATE = 9600
DEFAULT_TIMEOUT_S = 1.0
MAX_ERROR_ENTRIES = 32
"""More entries than this in one drain means the queue is not draining (a stuck device)."""
MAX_EMPTY_LINES = 4
"""Empty lines tolerated before a reply (BOP RS-232 acknowledgements)."""
MAX_RESYNC_LINES = 64
"""Stale lines discarded at most while waiting for a late reply to pass."""

_PRINTABLE = frozenset(string.printable) - frozenset("\x0b\x0c")
_ERROR_ENTRY = re.compile(r'^\s*([+-]?\d+)\s*,\s*"(.*)"\s*$')


class SerialLink(Protocol):
    """The part of a pyserial ``Serial`` object the drivers use (also met by test fakes)."""

    timeout: float | None

    @property
    def is_open(self) -> bool: ...

    def write(self, data: bytes) -> int | None: ...

    def read_until(self, expected: bytes = ..., size: int | None = ...) -> bytes: ...

    def reset_input_buffer(self) -> None: ...

    def flush(self) -> None: ...

    def open(self) -> None: ...

    def close(self) -> None: ...


def open_link(
    url: str,
    *,
    baudrate: int = DEFAULT_BAUDRATE,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    write_timeout_s: float | None = None,
    xonxoff: bool = True,
) -> Any:
    """Open ``url`` (/dev/ttyUSB0, COM3, a pty path, socket://host:port) as a pyserial link.

    8 data bits, no parity, 1 stop bit; XON/XOFF on by default as on the Kepco BOP's RS-232 port.
    ``timeout_s`` bounds each read in seconds; ``write_timeout_s`` defaults to ``timeout_s``.
    """
    if not timeout_s > 0:
        raise ConfigError(f"timeout_s = {timeout_s} must be > 0 seconds.")
    if not baudrate > 0:
        raise ConfigError(f"baudrate = {baudrate} must be > 0.")
    try:
        port = serial.serial_for_url(
            url,
            baudrate=baudrate,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=timeout_s,
            write_timeout=timeout_s if write_timeout_s is None else write_timeout_s,
            xonxoff=xonxoff,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise LinkError(
            f"could not open the link {url!r}: {exc}. Check the port name (/dev/ttyUSB0, COM3) "
            "or, for socket://HOST:PORT, that the instrument or emulator is listening."
        ) from exc
    tune_socket(port)
    return port


def tune_socket(port: object) -> None:
    """Switch Nagle's algorithm off on a socket:// link (a no-op for serial ports).

    A command without a reply followed at once by a query is two small writes; with Nagle on,
    the second waits for the peer's delayed ACK (about 40 ms on Linux) on every setpoint.
    """
    sock = getattr(port, "_socket", None)
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:
            log.debug("TCP_NODELAY not set: %s", exc)


def parse_error_entry(reply: str) -> tuple[int, str]:
    """Parse one ``SYST:ERR?`` reply, ``-222,"Data out of range"``, into (code, message)."""
    match = _ERROR_ENTRY.match(reply)
    if match is None:
        raise ValueError(f"not an error-queue entry: {reply!r}")
    return int(match.group(1)), match.group(2)


def parse_float(reply: str) -> float:
    """Parse a numeric reply such as ``0.250000`` or ``+2.50000E-01``; finite only."""
    value = float(reply)
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError(f"not a finite number: {reply!r}")
    return value


def parse_bool(reply: str) -> bool:
    """Parse an on/off reply: ``1``/``0`` or ``ON``/``OFF``."""
    word = reply.strip().upper()
    if word in ("1", "ON"):
        return True
    if word in ("0", "OFF"):
        return False
    raise ValueError(f"not an on/off reply: {reply!r}")


class ScpiLink:
    """One instrument's line-oriented command link over an open pyserial object.

    Args:
        port: an open pyserial object (``open_link`` or ``serial.serial_for_url``); owned from
            now on, closed by ``close()``.
        name: who is on the other end, for messages ("Kepco BOP axis x").
        write_terminator: appended to every command.
        read_terminator: ends every reply line; surrounding whitespace (a CR) is stripped.
        timeout_s: read timeout in seconds, set on the port; None keeps the port's own.
        retries: extra attempts for an idempotent query after a timeout, a garbled reply or a
            lost link; commands and non-idempotent queries are never repeated.
    """

    def __init__(
        self,
        port: SerialLink,
        *,
        name: str,
        write_terminator: str = "\n",
        read_terminator: str = "\n",
        timeout_s: float | None = None,
        retries: int = 2,
    ) -> None:
        if not write_terminator or not read_terminator:
            raise ConfigError(f"{name}: the write and read terminators must not be empty.")
        if retries < 0:
            raise ConfigError(f"{name}: retries = {retries} must be >= 0.")
        if timeout_s is not None:
            if not timeout_s > 0:
                raise ConfigError(f"{name}: timeout_s = {timeout_s} must be > 0 seconds.")
            port.timeout = timeout_s
        self._port = port
        self._name = name
        self._write_term = write_terminator.encode("ascii")
        self._read_term = read_terminator.encode("ascii")
        self._retries = retries
        self._broken = False
        self._desync = False
        self.lock = threading.RLock()
        """Held by every exchange; hold it across a command and its error check."""

    @property
    def name(self) -> str:
        """Return the instrument's name used in messages."""
        return self._name

    @property
    def timeout_s(self) -> float | None:
        """Return the read timeout in seconds."""
        return self._port.timeout

    def write(self, command: str) -> None:
        """Send one command line that has no reply; never repeated."""
        with self.lock:
            self._ensure_open(command)
            self._send(command)

    def query(
        self,
        command: str,
        *,
        idempotent: bool,
        parse: Callable[[str], T],
        who: str | None = None,
    ) -> T:
        """Send ``command``, read one reply line and return ``parse(reply)``.

        ``parse`` raising ValueError marks the reply garbled. Only an idempotent query is
        retried (up to ``retries`` more times); the last failure raises LinkError.
        """
        with self.lock:
            return self._query(command, idempotent, parse, who or self._name)

    def _query(self, command: str, idempotent: bool, parse: Callable[[str], T], who: str) -> T:
        attempts = 1 + (self._retries if idempotent else 0)
        failure: LinkError | None = None
        for attempt in range(attempts):
            if attempt:
                log.warning("%s: retrying %r (%s)", who, command, failure)
            try:
                self._ensure_open(command)
                self._discard_stale_input()
                self._send(command)
                reply = self._read_reply(command, who)
            except LinkError as exc:
                failure = exc
                continue
            try:
                return parse(reply)
            except ValueError as exc:
                if isinstance(exc, InstrumentError):
                    raise
                failure = LinkError(
                    f"{who}: garbled reply {reply!r} to {command!r} ({exc}). Check the baud "
                    "rate and the terminators, and that nothing else talks on this link."
                )
        assert failure is not None
        if attempts > 1:
            raise LinkError(f"{failure} (failed {attempts} times)") from failure
        raise failure

    def drain_errors(self, *, who: str | None = None) -> list[str]:
        """Read ``SYST:ERR?`` until ``0,"No error"``; return the entries, oldest first."""
        who = who or self._name
        entries: list[str] = []
        with self.lock:
            return self._drain(entries, who)

    def _drain(self, entries: list[str], who: str) -> list[str]:
        for _ in range(MAX_ERROR_ENTRIES):
            # SYST:ERR? pops the queue, so a retry could lose an entry: never retried.
            code, _message, reply = self.query(
                "SYST:ERR?", idempotent=False, parse=_parse_entry_with_reply, who=who
            )
            if code == 0:
                return entries
            entries.append(reply)
            log.warning("%s: error queue: %s", who, reply)
        raise DeviceError(
            f"{who}: the error queue still had entries after {MAX_ERROR_ENTRIES} reads of "
            f"'SYST:ERR?' (last {entries[-1]!r}); the device is not draining it. Power-cycle it."
        )

    def check_errors(self, after: str, *, who: str | None = None) -> None:
        """Drain the error queue after ``after``; raise DeviceError if it held anything."""
        who = who or self._name
        entries = self.drain_errors(who=who)
        if entries:
            raise DeviceError(
                f"{who}: the device reported {', '.join(entries)} after {after!r}. Check the "
                "value against the device's range and mode; the error queue is now empty."
            )

    def close(self) -> None:
        """Close the port (idempotent)."""
        if self._release_socket():
            # pyserial's socket:// close() would sleep 0.3 s "for quick reconnects"; a final
            # close needs no pause.
            self._port.is_open = False  # type: ignore[misc]
            return
        try:
            self._port.close()
        except (serial.SerialException, OSError) as exc:
            log.warning("%s: closing the link failed: %s", self._name, exc)

    def _release_socket(self) -> bool:
        """Close a socket:// link's socket; True if there was one.

        pyserial skips ``socket.close()`` when ``shutdown()`` fails (the peer already hung up),
        leaking the socket, so the link closes it itself.
        """
        sock = getattr(self._port, "_socket", None)
        if not isinstance(sock, socket.socket):
            return False
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()
        self._port._socket = None  # type: ignore[attr-defined]
        return True

    def _ensure_open(self, command: str) -> None:
        if not self._broken and self._port.is_open:
            return
        log.warning("%s: link lost, reopening it before %r", self._name, command)
        self._release_socket()
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass
        try:
            self._port.open()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(
                f"{self._name}: the link is down and reopening it failed ({exc}) before "
                f"{command!r}. Check the cable, the power and the port."
            ) from exc
        tune_socket(self._port)
        self._broken = False
        self._desync = False

    def _send(self, command: str) -> None:
        try:
            data = command.encode("ascii") + self._write_term
        except UnicodeEncodeError as exc:
            raise ConfigError(f"{self._name}: command {command!r} is not ASCII.") from exc
        try:
            self._port.write(data)
            self._port.flush()
        except (serial.SerialException, OSError) as exc:
            self._broken = True
            raise LinkError(
                f"{self._name}: sending {command!r} failed ({exc}). Check the cable and that "
                "the instrument is on; the link will be reopened on the next command."
            ) from exc

    def _read_line(self, command: str, who: str) -> bytes:
        try:
            return self._port.read_until(self._read_term)
        except (serial.SerialException, OSError) as exc:
            self._broken = True
            raise LinkError(
                f"{who}: the link failed while waiting for the reply to {command!r} ({exc}). "
                "Check the cable and that the instrument is on."
            ) from exc

    def _read_reply(self, command: str, who: str) -> str:
        for _ in range(MAX_EMPTY_LINES + 1):
            raw = self._read_line(command, who)
            if not raw.endswith(self._read_term):
                self._desync = True
                what = "no reply" if not raw else f"only a partial reply {raw!r}"
                raise LinkError(
                    f"{who}: {what} to {command!r} within {self._port.timeout} s. Check that "
                    "the instrument is on and connected, and its baud rate and terminators."
                )
            try:
                text = raw[: -len(self._read_term)].decode("ascii")
            except UnicodeDecodeError:
                raise LinkError(
                    f"{who}: garbled reply {raw!r} to {command!r} (not ASCII). Check the baud "
                    "rate and that nothing else talks on this link."
                ) from None
            line = text.strip()
            if not all(ch in _PRINTABLE for ch in line):
                raise LinkError(
                    f"{who}: garbled reply {raw!r} to {command!r} (control characters). Check "
                    "the baud rate and that nothing else talks on this link."
                )
            if line:
                return line
        raise LinkError(
            f"{who}: only empty lines in reply to {command!r}; check the terminators "
            f"(reading up to {self._read_term!r})."
        )

    def _discard_stale_input(self) -> None:
        try:
            if self._desync:
                # A late reply may still arrive: wait for one quiet timeout, dropping lines.
                for _ in range(MAX_RESYNC_LINES):
                    stale = self._port.read_until(self._read_term)
                    if not stale:
                        break
                    log.warning("%s: discarding stale input %r", self._name, stale)
                self._desync = False
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            self._broken = True
            raise LinkError(
                f"{self._name}: the link failed while resynchronising ({exc})."
            ) from exc


def _parse_entry_with_reply(reply: str) -> tuple[int, str, str]:
    code, message = parse_error_entry(reply)
    return code, message, reply
