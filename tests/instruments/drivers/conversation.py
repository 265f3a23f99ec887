"""Scripted serial conversations: a fake pyserial link that fails on any deviation.

A script is a list of steps. Each step is ``(command, reply)`` for a single-link driver, or
``(link, command, reply)`` when the driver has several links (``links=("x", "y", "z")``):

- ``command``: the exact line the driver must send next (without terminator), or ``REOPEN``
  for the driver closing and reopening the port.
- ``reply``: ``None`` (a command with no reply), a string (one reply line), a list of strings
  (several lines, for example empty acknowledgements before the reply), raw ``bytes`` (sent
  as is, e.g. garbage), ``TIMEOUT`` (nothing comes back) or ``DISCONNECT`` (the next read
  raises SerialException as pyserial does for a closed socket).

On exit the helper fails if a step was not sent, if anything deviated (even when the driver
swallowed the AssertionError), or if a reply line was left unread.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

import serial

T = TypeVar("T")

TIMEOUT = object()
DISCONNECT = object()
REOPEN = "<reopen>"


class FakeClock:
    """A clock whose time moves only when the driver sleeps; records every sleep."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t_s

    def sleep(self, duration_s: float) -> None:
        self.sleeps.append(duration_s)
        if duration_s > 0:
            self.t_s += duration_s


@dataclass
class Conversation:
    """The shared script of one or more fake links, consumed in order."""

    steps: list[tuple[str, str, Any]]
    write_terminator: bytes
    read_terminator: bytes
    position: int = 0
    failures: list[str] = field(default_factory=list)
    sent: list[tuple[str, str]] = field(default_factory=list)

    def fail(self, message: str) -> AssertionError:
        self.failures.append(message)
        return AssertionError(message)

    def next_step(self, link: str, command: str) -> Any:
        self.sent.append((link, command))
        if self.position >= len(self.steps):
            raise self.fail(f"unexpected {command!r} on link {link!r}: the script has ended")
        want_link, want_command, reply = self.steps[self.position]
        if (want_link, want_command) != (link, command):
            raise self.fail(
                f"step {self.position}: expected {want_command!r} on link {want_link!r}, "
                f"got {command!r} on link {link!r}"
            )
        self.position += 1
        return reply


class FakeLink:
    """The pyserial surface the drivers use, answering from a ``Conversation``."""

    def __init__(self, conversation: Conversation, name: str) -> None:
        self._conv = conversation
        self._name = name
        self._input = bytearray()
        self._disconnected = False
        self.is_open = True
        self.timeout: float | None = 1.0
        self.discarded: list[bytes] = []

    def write(self, data: bytes) -> int:
        term = self._conv.write_terminator
        if not self.is_open:
            raise serial.PortNotOpenError()
        if not data.endswith(term) or term in data[: -len(term)]:
            raise self._conv.fail(f"link {self._name!r}: not one terminated line: {data!r}")
        reply = self._conv.next_step(self._name, data[: -len(term)].decode("ascii"))
        if reply is DISCONNECT:
            self._disconnected = True
        elif reply is TIMEOUT or reply is None:
            pass
        elif isinstance(reply, bytes):
            self._input += reply
        elif isinstance(reply, str):
            self._input += reply.encode("ascii") + self._conv.read_terminator
        else:
            for line in reply:
                self._input += line.encode("ascii") + self._conv.read_terminator
        return len(data)

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        if self._disconnected:
            raise serial.SerialException("socket disconnected")
        end = self._input.find(expected)
        if end < 0:  # a timeout: hand over what there is, as pyserial does
            data = bytes(self._input)
            self._input.clear()
            return data
        data = bytes(self._input[: end + len(expected)])
        del self._input[: end + len(expected)]
        return data

    def readline(self) -> bytes:
        return self.read_until(b"\n")

    def reset_input_buffer(self) -> None:
        if self._input:
            self.discarded.append(bytes(self._input))
        self._input.clear()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    def open(self) -> None:
        self._conv.next_step(self._name, REOPEN)
        self._disconnected = False
        self._input.clear()
        self.is_open = True

    def unread(self) -> bytes:
        return bytes(self._input)


@contextmanager
def expect_conversation(
    factory: Callable[..., T],
    script: Sequence[tuple[Any, ...]],
    *,
    links: Sequence[str] | None = None,
    line_end: str = "\n",
    reply_end: str = "\n",
    allow_discard: bool = False,
    **kwargs: Any,
) -> Iterator[T]:
    """Build ``factory(link, **kwargs)`` (or ``factory([links], ...)``) on fake links; check all.

    The driver must send exactly the scripted commands, in order, and read every reply
    (unless ``allow_discard``: a test of stale input being dropped). ``line_end`` is the
    terminator the fake expects on each command, ``reply_end`` the one it puts after replies.
    """
    names = list(links) if links is not None else ["link"]
    steps: list[tuple[str, str, Any]] = []
    for step in script:
        if links is None:
            command, reply = step
            steps.append(("link", command, reply))
        else:
            link, command, reply = step
            steps.append((link, command, reply))
    conv = Conversation(steps, line_end.encode(), reply_end.encode())
    fakes = [FakeLink(conv, name) for name in names]
    driver = factory(fakes if links is not None else fakes[0], **kwargs)
    yield driver
    problems = list(conv.failures)
    if conv.position < len(conv.steps):
        problems.append(f"left unsent: {[s[1] for s in conv.steps[conv.position :]]}")
    for fake in fakes:
        if fake.discarded and not allow_discard:
            problems.append(f"link {fake._name!r}: replies discarded unread: {fake.discarded}")
        if fake.unread():
            problems.append(f"link {fake._name!r}: reply left unread: {fake.unread()!r}")
    assert not problems, "; ".join(problems)
