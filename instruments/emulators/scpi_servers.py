"""Emulated serial instruments on the virtual bench: Kepco BOPs, a tri-axis supply, the turntable.

Each emulated device parses exactly the protocol in docs/protocols.md and acts on a
``VirtualBench`` (coil setpoints, outputs, orientation); what it reports is what the bench's
physics says now (``MEAS:CURR?`` is the settling coil current), never the bench's truth. A
``LineServer`` serves one device in a thread, on a pty (``serve_pty`` returns the slave path
for ``serial_for_url``) or on a TCP port (``serve_tcp`` returns ``socket://host:port``), one
client at a time (a new connection replaces the old, as a serial-to-Ethernet adapter does).

Faults (the link faults of ``instruments.sim.bench.LINK_FAULTS``), started either by
``LineServer.trigger(name)`` or by ``VirtualBench.inject_fault(name)`` (the server polls the
bench's ``faults`` and starts an episode for each newly listed name; clear and re-inject to
repeat). Durations are wall seconds, as seen by the client on the link:

- ``coil-link-drop``: the connection is closed and new ones are closed at once for ``drop_s``
  (on a pty: input is ignored and nothing answers, a pulled cable), then it accepts again.
- ``coil-garbage``: the next ``garbage_replies`` replies are garbled (non-ASCII bytes).
- ``coil-partial``: the next ``partial_replies`` replies stop half-way, without their
  terminator (a line cut short, e.g. by a buffer overrun in a serial adapter).
- ``coil-error``: one entry ``error`` is put in the error queue.
- ``coil-slow``: for ``slow_s``, every reply comes ``reply_delay_s`` late (``slow_mode =
  "reply"``) or the output slews at ``slow_slew_a_per_s`` of bench time so the readback lags
  (``slow_mode = "slew"``).
- ``coil-stuck``: for ``stuck_s``, the outputs slew at ``slow_slew_a_per_s`` of bench time, so
  the coil does not reach its setpoint (an open circuit, compliance reached) and the readback
  disagrees.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import re
import select
import socket
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, Self

from instruments.errors import ConfigError, InstrumentError
from instruments.sim.bench import LINK_FAULTS, VirtualBench

log = logging.getLogger(__name__)

TICK_S = 0.02
"""The server loop's poll interval: faults, motion and slow slews advance at least this often."""
ERROR_QUEUE_LENGTH = 16
BOP_RATING_V = 20.0
"""The emulated BOP is a 20 V model: compliance settings above it are out of range."""

_XON_XOFF = {0x11, 0x13}
_SCPI_ERRORS = {
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -114: "Header suffix out of range",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
}


@dataclass(frozen=True)
class FaultSettings:
    """How long and how hard each link fault hits (wall seconds; see the module docstring)."""

    drop_s: float = 1.0
    garbage_replies: int = 3
    partial_replies: int = 3
    error: tuple[int, str] = (-300, "Device-specific error")
    slow_s: float = 3.0
    slow_mode: Literal["reply", "slew"] = "reply"
    reply_delay_s: float = 1.5
    slow_slew_a_per_s: float = 0.01
    stuck_s: float = 5.0
    seed: int = 1


class LineDevice(Protocol):
    """A device behind a line protocol: one command line in, at most one reply line out."""

    name: str

    def handle(self, line: str) -> str | None: ...

    def tick(self) -> None: ...

    def push_error(self, code: int, message: str) -> None: ...

    def set_slew_limit(self, slew_a_per_s: float | None) -> None: ...


# --- SCPI parsing ---------------------------------------------------------------------------


class _ScpiError(Exception):
    def __init__(self, code: int, detail: str = "") -> None:
        super().__init__(code, detail)
        self.code = code
        self.detail = detail


def _number(args: str) -> float:
    if not args:
        raise _ScpiError(-109)
    if "," in args or " " in args.strip():
        raise _ScpiError(-108)
    try:
        value = float(args)
    except ValueError:
        raise _ScpiError(-104) from None
    if not math.isfinite(value):
        raise _ScpiError(-104)
    return value


def _no_args(args: str) -> None:
    if args:
        raise _ScpiError(-108)


def _on_off(args: str) -> bool:
    word = args.strip().upper()
    if word in ("ON", "1"):
        return True
    if word in ("OFF", "0"):
        return False
    if not word:
        raise _ScpiError(-109)
    raise _ScpiError(-224)


def _fmt(value: float) -> str:
    return f"{value + 0.0:.5E}"


class _Channel:
    """One bipolar output on the bench: mode, compliance, setpoint, output, optional slow slew."""

    def __init__(self, bench: VirtualBench, axis: int, rating_a: float) -> None:
        self.bench = bench
        self.axis = axis
        self.rating_a = rating_a
        self.mode = "VOLT"  # a BOP powers up in voltage mode
        self.compliance_v = BOP_RATING_V
        self.target_a = float(bench.coil_setpoints_a()[axis])
        self._slew_a_per_s: float | None = None
        self._last_tick_s = bench.now()

    def reset(self) -> None:
        self.mode = "VOLT"
        self.compliance_v = BOP_RATING_V
        self.set_output(False)
        self.set_current(0.0)

    def set_mode(self, args: str) -> None:
        word = args.strip().upper()
        if word in ("CURR", "CURRENT"):
            self.mode = "CURR"
        elif word in ("VOLT", "VOLTAGE"):
            if self.bench.output_on()[self.axis]:
                raise _ScpiError(-221, "output on")
            self.mode = "VOLT"
        elif not word:
            raise _ScpiError(-109)
        else:
            raise _ScpiError(-224)

    def set_compliance(self, args: str) -> None:
        value = _number(args)
        if not 0 <= value <= BOP_RATING_V:
            raise _ScpiError(-222)
        self.compliance_v = value

    def set_current(self, current_a: float) -> None:
        if not abs(current_a) <= self.rating_a:
            raise _ScpiError(-222)
        self.target_a = current_a
        if self._slew_a_per_s is None:
            self._apply(current_a)

    def set_output(self, on: bool) -> None:
        if on and self.mode != "CURR":
            raise _ScpiError(-221, "the emulator models current mode only: FUNC:MODE CURR first")
        self.bench.set_output(self.axis, on)

    def output_on(self) -> bool:
        return self.bench.output_on()[self.axis]

    def measured_a(self) -> float:
        return float(self.bench.coil_currents_a()[self.axis])

    def set_slew_limit(self, slew_a_per_s: float | None) -> None:
        self._last_tick_s = self.bench.now()
        self._slew_a_per_s = slew_a_per_s
        if slew_a_per_s is None:
            self._apply(self.target_a)

    def tick(self) -> None:
        now_s = self.bench.now()
        dt_s, self._last_tick_s = now_s - self._last_tick_s, now_s
        if self._slew_a_per_s is None:
            return
        applied_a = float(self.bench.coil_setpoints_a()[self.axis])
        step_a = self._slew_a_per_s * max(dt_s, 0.0)
        if applied_a != self.target_a and step_a > 0:
            delta = self.target_a - applied_a
            self._apply(applied_a + math.copysign(min(abs(delta), step_a), delta))

    def _apply(self, current_a: float) -> None:
        try:
            self.bench.set_coil_current(self.axis, current_a)
        except InstrumentError as exc:
            raise _ScpiError(-222, str(exc)) from None


_SOUR = r"(?:SOUR(?:CE)?{n}:)"
_LEVEL = r"(?::LEV(?:EL)?(?::IMM(?:EDIATE)?)?)?"


def _headers(suffix: str, optional_source: bool) -> dict[str, re.Pattern[str]]:
    sour = _SOUR.format(n=suffix) + ("?" if optional_source else "")
    table = {
        "mode": sour + r"FUNC(?:TION)?:MODE",
        "curr": sour + r"CURR(?:ENT)?" + _LEVEL,
        "volt": sour + r"VOLT(?:AGE)?" + _LEVEL,
        "meas": r"MEAS(?:URE)?" + suffix + r":CURR(?:ENT)?",
        "outp": r"OUTP(?:UT)?" + suffix + r"(?::STAT(?:E)?)?",
    }
    return {key: re.compile(pattern) for key, pattern in table.items()}


class _ScpiDevice:
    """The shared part of the SCPI emulators: parsing, error queue, common commands."""

    name = "SCPI device"
    idn = ""

    def __init__(self, channels: Sequence[_Channel]) -> None:
        self._channels = list(channels)
        self._queue: list[tuple[int, str]] = []

    def push_error(self, code: int, message: str) -> None:
        """Append an entry to the error queue (the last slot becomes -350 when it is full)."""
        if len(self._queue) >= ERROR_QUEUE_LENGTH:
            self._queue[-1] = (-350, _SCPI_ERRORS[-350])
            return
        self._queue.append((code, message))

    def set_slew_limit(self, slew_a_per_s: float | None) -> None:
        """Slew every output at ``slew_a_per_s`` A/s of bench time (None: follow at once)."""
        for channel in self._channels:
            channel.set_slew_limit(slew_a_per_s)

    def tick(self) -> None:
        """Advance slow slews."""
        for channel in self._channels:
            channel.tick()

    def handle(self, line: str) -> str | None:
        """Execute one line (commands separated by ';'); return the joined query replies."""
        replies: list[str] = []
        for unit in line.split(";"):
            unit = unit.strip()
            if not unit:
                continue
            header, _, args = unit.partition(" ")
            header = header.upper().lstrip(":")
            try:
                reply = self._execute(header, args.strip())
            except _ScpiError as exc:
                self.push_error(exc.code, _SCPI_ERRORS.get(exc.code, "Error"))
                log.info("%s: %r -> %d %s", self.name, unit, exc.code, exc.detail)
                break  # SCPI: the rest of the line is discarded, a failed query answers nothing
            if reply is not None:
                replies.append(reply)
        return ";".join(replies) if replies else None

    def _execute(self, header: str, args: str) -> str | None:
        if header == "*IDN?":
            _no_args(args)
            return self.idn
        if header == "*CLS":
            _no_args(args)
            self._queue.clear()
            return None
        if header == "*RST":
            _no_args(args)
            for channel in self._channels:
                channel.reset()
            return None
        if re.fullmatch(r"SYST(?:EM)?:ERR(?:OR)?(?::NEXT)?\?", header):
            _no_args(args)
            code, message = self._queue.pop(0) if self._queue else (0, "No error")
            return f'{code},"{message}"'
        query = header.endswith("?")
        bare = header[:-1] if query else header
        for key, pattern in self._patterns.items():
            match = pattern.fullmatch(bare)
            if match is not None:
                return self._channel_command(key, self._channel_of(match), query, args)
        raise _ScpiError(-113, header)

    @property
    def _patterns(self) -> dict[str, re.Pattern[str]]:
        raise NotImplementedError

    def _channel_of(self, match: re.Match[str]) -> _Channel:
        raise NotImplementedError

    def _channel_command(self, key: str, ch: _Channel, query: bool, args: str) -> str | None:
        if query:
            _no_args(args)
            if key == "mode":
                return ch.mode
            if key == "curr":
                return _fmt(ch.target_a)
            if key == "volt":
                return _fmt(ch.compliance_v)
            if key == "meas":
                return _fmt(ch.measured_a())
            return "1" if ch.output_on() else "0"
        if key == "mode":
            ch.set_mode(args)
        elif key == "curr":
            ch.set_current(_number(args))
        elif key == "volt":
            ch.set_compliance(args)
        elif key == "outp":
            ch.set_output(_on_off(args))
        else:
            raise _ScpiError(-113, "MEAS is a query")
        return None


class KepcoBopDevice(_ScpiDevice):
    """One emulated Kepco BOP 20-10M driving coil axis ``axis`` (0, 1, 2 = x, y, z) of the bench.

    Args:
        bench: the virtual bench.
        axis: the coil axis, 0 (x), 1 (y) or 2 (z).
        rating_a: the largest |current| accepted (default: the scenario's max_current_a).
    """

    _PATTERNS = _headers("", optional_source=True)

    def __init__(self, bench: VirtualBench, axis: int, *, rating_a: float | None = None) -> None:
        if axis not in (0, 1, 2):
            raise ConfigError(f"axis = {axis} must be 0 (x), 1 (y) or 2 (z).")
        rating = bench.scenario.coil.max_current_a if rating_a is None else rating_a
        super().__init__([_Channel(bench, axis, rating)])
        letter = "xyz"[axis]
        self.name = f"Kepco BOP emulator axis {letter}"
        self.idn = f"KEPCO,BOP 20-10M EMULATOR,FLUXCAL-{letter.upper()},1.0"

    @property
    def _patterns(self) -> dict[str, re.Pattern[str]]:
        return self._PATTERNS

    def _channel_of(self, match: re.Match[str]) -> _Channel:
        return self._channels[0]


class TriaxisDevice(_ScpiDevice):
    """An emulated three-channel coil driver: channel n = 1, 2, 3 drives bench axis n - 1.

    Args:
        bench: the virtual bench.
        rating_a: the largest |current| per channel (default: the scenario's max_current_a).
    """

    _PATTERNS = _headers(r"(?P<n>\d*)", optional_source=False)

    def __init__(self, bench: VirtualBench, *, rating_a: float | None = None) -> None:
        rating = bench.scenario.coil.max_current_a if rating_a is None else rating_a
        super().__init__([_Channel(bench, axis, rating) for axis in range(3)])
        self.name = "tri-axis emulator"
        self.idn = "FLUXCAL,TRIAXIS-3 EMULATOR,0,1.0"

    @property
    def _patterns(self) -> dict[str, re.Pattern[str]]:
        return self._PATTERNS

    def _channel_of(self, match: re.Match[str]) -> _Channel:
        suffix = match.group("n")
        if suffix not in ("1", "2", "3"):  # no default channel: a missing suffix is an error
            raise _ScpiError(-114, f"channel {suffix!r}")
        return self._channels[int(suffix) - 1]


class TurntableDevice:
    """The bench's motorised rotation stage (``ROT``, ``SITE``, ``MOUNT``, ``POS?``, ``*IDN?``).

    Args:
        bench: the virtual bench whose orientation it sets.
        speed_deg_per_s: rotation speed in bench time (None: moves complete at once).
    """

    name = "turntable emulator"
    idn = "FLUXCAL,BENCH-TURNTABLE EMULATOR,0,1.0"

    def __init__(self, bench: VirtualBench, *, speed_deg_per_s: float | None = None) -> None:
        if speed_deg_per_s is not None and not speed_deg_per_s > 0:
            raise ConfigError(f"speed_deg_per_s = {speed_deg_per_s} must be > 0 or None.")
        self._bench = bench
        self._speed = speed_deg_per_s
        self._motion: tuple[float, float, float] | None = None  # (t0_s, from_deg, to_deg)

    def push_error(self, code: int, message: str) -> None:
        """Do nothing: the stage has no error queue (errors are ERR replies)."""

    def set_slew_limit(self, slew_a_per_s: float | None) -> None:
        """Do nothing: the stage drives no coil."""

    def tick(self) -> None:
        """Advance a motion in progress on the bench's clock."""
        if self._motion is None:
            return
        t0_s, from_deg, to_deg = self._motion
        assert self._speed is not None
        travelled_deg = self._speed * (self._bench.now() - t0_s)
        _, site, mount = self._bench.orientation()
        if travelled_deg >= abs(to_deg - from_deg):
            self._bench.set_orientation(to_deg, site, mount)
            self._motion = None
        else:
            now_deg = from_deg + math.copysign(travelled_deg, to_deg - from_deg)
            self._bench.set_orientation(now_deg, site, mount)

    def handle(self, line: str) -> str | None:
        """Execute one command line; every command answers OK, ERR or a value."""
        command, _, args = line.strip().partition(" ")
        command = command.upper()
        args = args.strip()
        self.tick()
        angle_deg, site, mount = self._bench.orientation()
        if command == "*IDN?":
            return self.idn
        if command == "POS?":
            state = "MOVING" if self._motion is not None else "IDLE"
            return f"{angle_deg % 360.0:.3f} {site} {mount} {state}"
        if command not in ("ROT", "SITE", "MOUNT"):
            return f"ERR 1 unknown command {command!r}"
        if self._motion is not None:
            return "ERR 3 busy: the stage is moving"
        if command == "ROT":
            try:
                target_deg = float(args)
            except ValueError:
                return f"ERR 2 bad argument {args!r}: give degrees"
            if not math.isfinite(target_deg):
                return f"ERR 2 bad argument {args!r}: give degrees"
            target_deg %= 360.0
            if self._speed is None:
                self._bench.set_orientation(target_deg, site, mount)
            else:
                self._motion = (self._bench.now(), angle_deg % 360.0, target_deg)
            return "OK"
        if command == "SITE":
            if args not in ("coil", "earth"):
                return f"ERR 2 bad argument {args!r}: coil or earth"
            self._bench.set_orientation(angle_deg, args, mount)  # type: ignore[arg-type]
            return "OK"
        if args not in ("upright", "flipped-x", "side-x"):
            return f"ERR 2 bad argument {args!r}: upright, flipped-x or side-x"
        self._bench.set_orientation(angle_deg, site, args)  # type: ignore[arg-type]
        return "OK"


# --- serving --------------------------------------------------------------------------------


class LineServer:
    """Serve one ``LineDevice`` over a pty or a loopback TCP port, in a thread.

    Args:
        device: the emulated device.
        bench: the virtual bench (its ``faults`` are polled; its clock times first contact).
        reply_terminator: appended to every reply (a BOP ends replies with CR LF).
        faults: the fault settings; ``fault_names`` the faults this server acts on.
    """

    def __init__(
        self,
        device: LineDevice,
        bench: VirtualBench,
        *,
        reply_terminator: bytes = b"\n",
        faults: FaultSettings | None = None,
        fault_names: Sequence[str] = LINK_FAULTS,
    ) -> None:
        self.device = device
        self._bench = bench
        self._term = reply_terminator
        self._settings = faults or FaultSettings()
        self._fault_names = tuple(fault_names)
        self._rng = random.Random(self._settings.seed)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._url = ""
        self._buffer = bytearray()
        self._listed: set[str] = set()
        self._pending: list[str] = []
        self._drop_until = 0.0
        self._garbage_left = 0
        self._partial_left = 0
        self._slow_until = 0.0
        self._slew_until = 0.0
        self._slewing = False
        self.first_connection_s: float | None = None
        """Bench time of the first client contact (None until then)."""
        self.episodes: list[str] = []
        """The fault episodes started, in order (for tests and the state file)."""

    @property
    def url(self) -> str:
        """Return the address a driver opens: a pty path or ``socket://host:port``."""
        return self._url

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Listen on ``host:port`` (0: the OS picks) and return ``socket://host:port``."""
        self._require_idle()
        try:
            listener = socket.create_server((host, port))
        except OSError as exc:
            raise ConfigError(
                f"{self.device.name}: cannot listen on {host}:{port} ({exc}); choose another "
                "port or stop whatever uses it."
            ) from exc
        self._listener = listener
        self._url = f"socket://{host}:{listener.getsockname()[1]}"
        self._start()
        return self._url

    def serve_pty(self) -> str:
        """Open a pseudo-terminal and return its slave path (e.g. /dev/pts/5) for the driver."""
        self._require_idle()
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: a plain serial line
        self._master, self._slave = master, slave
        self._url = os.ttyname(slave)
        self._start()
        return self._url

    def trigger(self, name: str) -> None:
        """Start a fault episode (one of ``fault_names``) before the next line is handled."""
        if name not in self._fault_names:
            raise ConfigError(
                f"{self.device.name}: fault {name!r} is not one this server acts on "
                f"({', '.join(self._fault_names) or 'none'})."
            )
        with self._lock:
            self._pending.append(name)  # the server thread owns the sockets: it starts it

    def stop(self) -> None:
        """Stop the thread and close the port or pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.error("%s: the server thread did not stop", self.device.name)
            self._thread = None
        self._close_all()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # --- the loop -------------------------------------------------------------------------

    def _require_idle(self) -> None:
        if self._thread is not None:
            raise ConfigError(f"{self.device.name}: already serving on {self._url}.")

    def _start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"emulator {self.device.name}", daemon=True
        )
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self._lock:
                    self._poll_faults()
                    self.device.tick()
                readable = [
                    s for s in (self._listener, self._client, self._master) if s is not None
                ]
                ready, _, _ = select.select(readable, [], [], TICK_S)
                if self._listener is not None and self._listener in ready:
                    self._accept()
                if self._client is not None and self._client in ready:
                    self._receive_socket()
                if self._master is not None and self._master in ready:
                    self._receive_pty()
        except Exception:  # a dying emulator must say why, then stop cleanly
            log.exception("%s: emulator thread failed", self.device.name)
        finally:
            self._close_all()

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            conn, _ = self._listener.accept()
        except OSError:
            return
        if time.monotonic() < self._drop_until:
            _close_socket(conn)  # the link is down: refuse by hanging up at once
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._client is not None:
            _close_socket(self._client)
        self._client = conn
        self._buffer.clear()
        self._mark_contact()

    def _receive_socket(self) -> None:
        assert self._client is not None
        try:
            data = self._client.recv(4096)
        except OSError:
            data = b""
        if not data:
            _close_socket(self._client)
            self._client = None
            self._buffer.clear()
            return
        self._feed(data)

    def _receive_pty(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except OSError:
            return
        self._mark_contact()
        self._feed(data)

    def _mark_contact(self) -> None:
        if self.first_connection_s is None:
            self.first_connection_s = self._bench.now()

    def _feed(self, data: bytes) -> None:
        if time.monotonic() < self._drop_until:
            return  # a pulled cable: nothing arrives
        self._buffer += data
        while True:
            cut = [i for i in (self._buffer.find(b"\n"), self._buffer.find(b"\r")) if i >= 0]
            if not cut:
                return
            end = min(cut)
            raw = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if not raw.strip():
                continue
            with self._lock:
                self._poll_faults()
                if time.monotonic() < self._drop_until:
                    self._buffer.clear()
                    return
                self.device.tick()
                try:
                    line = raw.decode("ascii")
                except UnicodeDecodeError:
                    self.device.push_error(-102, _SCPI_ERRORS[-102])
                    continue
                reply = self.device.handle(line)
            if reply is not None:
                self._send_reply(reply)
            if time.monotonic() < self._drop_until:
                return

    def _send_reply(self, reply: str) -> None:
        with self._lock:
            data = reply.encode("ascii") + self._term
            if self._garbage_left > 0:
                self._garbage_left -= 1
                data = self._garbage() + self._term
            elif self._partial_left > 0:
                self._partial_left -= 1
                data = data[: max(1, len(reply) // 2)]  # cut short: no terminator
            slow = time.monotonic() < self._slow_until and self._settings.slow_mode == "reply"
        if slow and self._stop.wait(self._settings.reply_delay_s):
            return
        if time.monotonic() < self._drop_until:
            return
        try:
            if self._client is not None:
                self._client.sendall(data)
            elif self._master is not None:
                os.write(self._master, data)
        except OSError:
            if self._client is not None:
                _close_socket(self._client)
                self._client = None

    def _garbage(self) -> bytes:
        # High bytes make it certainly non-ASCII; no terminators, no XON/XOFF (a pty eats them).
        pool = [b for b in range(0x21, 0x100) if b not in _XON_XOFF and b != 0x7F]
        body = bytes(self._rng.choice(pool) for _ in range(self._rng.randint(6, 12)))
        return body[:2] + bytes([self._rng.randint(0x80, 0xFF)]) + body[2:]

    # --- faults ---------------------------------------------------------------------------

    def _poll_faults(self) -> None:
        # Edge-triggered: a name newly listed in the bench's faults starts one episode.
        listed = {name for name in self._fault_names if self._bench.has_fault(name)}
        for name in [*self._pending, *sorted(listed - self._listed)]:
            self._start_episode(name)
        self._pending.clear()
        self._listed = listed
        if self._slewing and time.monotonic() >= self._slew_until:
            self._slewing = False
            self.device.set_slew_limit(None)

    def _start_episode(self, name: str) -> None:
        s = self._settings
        self.episodes.append(name)
        log.warning("%s: fault %s", self.device.name, name)
        if name == "coil-link-drop":
            self._drop_until = time.monotonic() + s.drop_s
            self._buffer.clear()
            if self._client is not None:
                _close_socket(self._client)
                self._client = None
        elif name == "coil-garbage":
            self._garbage_left = s.garbage_replies
        elif name == "coil-partial":
            self._partial_left = s.partial_replies
        elif name == "coil-error":
            self.device.push_error(*s.error)
        elif name == "coil-slow":
            self._slow_until = time.monotonic() + s.slow_s
            if s.slow_mode == "slew":
                self._slew_for(s.slow_s)
        elif name == "coil-stuck":
            self._slew_for(s.stuck_s)

    def _slew_for(self, duration_s: float) -> None:
        self._slew_until = max(self._slew_until, time.monotonic() + duration_s)
        self._slewing = True
        self.device.set_slew_limit(self._settings.slow_slew_a_per_s)

    def _close_all(self) -> None:
        with self._lock:
            if self._client is not None:
                _close_socket(self._client)
                self._client = None
            if self._listener is not None:
                self._listener.close()
                self._listener = None
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None


def _close_socket(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()


# --- groups ---------------------------------------------------------------------------------


class EmulatorGroup:
    """Several servers started and stopped together (three BOPs, or one device)."""

    def __init__(self, servers: Sequence[LineServer]) -> None:
        self.servers = list(servers)

    @property
    def urls(self) -> list[str]:
        """Return the servers' addresses, in order (x, y, z for the BOPs)."""
        return [server.url for server in self.servers]

    @property
    def first_connection_s(self) -> float | None:
        """Return the bench time of the first client contact on any server (None until then)."""
        times = [s.first_connection_s for s in self.servers if s.first_connection_s is not None]
        return min(times) if times else None

    def trigger(self, name: str) -> None:
        """Start fault ``name`` on every server of the group."""
        for server in self.servers:
            server.trigger(name)

    def stop(self) -> None:
        """Stop every server."""
        for server in self.servers:
            server.stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def parse_listen(listen: str) -> tuple[str, int] | None:
    """Parse ``pty`` (None) or ``HOST:PORT`` (port 0: the OS picks) into (host, port)."""
    if listen == "pty":
        return None
    host, sep, port = listen.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"listen = {listen!r}: give HOST:PORT (e.g. 127.0.0.1:5025) or pty.")
    return host, int(port)


def _serve(make: Callable[[], LineServer], count: int, listen: str) -> EmulatorGroup:
    address = parse_listen(listen)
    servers: list[LineServer] = []
    try:
        for i in range(count):
            server = make()
            servers.append(server)
            if address is None:
                server.serve_pty()
            else:
                host, port = address
                server.serve_tcp(host, port + i if port else 0)
    except BaseException:
        for server in servers:
            server.stop()
        raise
    return EmulatorGroup(servers)


def serve_coil(
    bench: VirtualBench,
    driver: Literal["kepco-bop", "triaxis-scpi"] = "kepco-bop",
    listen: str = "127.0.0.1:0",
    *,
    faults: FaultSettings | None = None,
) -> EmulatorGroup:
    """Serve the coil supply: three BOPs on consecutive ports (or ptys), or one tri-axis driver."""
    if driver == "kepco-bop":
        axes = iter(range(3))
        return _serve(
            lambda: LineServer(
                KepcoBopDevice(bench, next(axes)), bench, reply_terminator=b"\r\n", faults=faults
            ),
            3,
            listen,
        )
    if driver == "triaxis-scpi":
        return _serve(lambda: LineServer(TriaxisDevice(bench), bench, faults=faults), 1, listen)
    raise ConfigError(f"coil driver = {driver!r} must be 'kepco-bop' or 'triaxis-scpi'.")


def serve_turntable(
    bench: VirtualBench, listen: str = "127.0.0.1:0", *, speed_deg_per_s: float | None = None
) -> EmulatorGroup:
    """Serve the bench's rotation stage (it acts on no coil fault)."""
    return _serve(
        lambda: LineServer(
            TurntableDevice(bench, speed_deg_per_s=speed_deg_per_s), bench, fault_names=()
        ),
        1,
        listen,
    )
