"""Sensor orientation: the bench's motorised stage over a line protocol, or the operator.

The stage's line protocol (``ROT``, ``SITE``, ``MOUNT``, ``POS?``, ``*IDN?``, replies ``OK`` or
``ERR <code> <text>``) is tabulated in docs/protocols.md. Angles are degrees, right-handed about
lab +z; a site is "coil" (inside the Helmholtz coil) or "earth" (the stage outside the shield);
a mount is "upright", "flipped-x" (turned 180 deg about lab x) or "side-x" (+90 deg about lab x).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast, get_args

from instruments.drivers.scpi import (
    DEFAULT_BAUDRATE,
    DEFAULT_TIMEOUT_S,
    ScpiLink,
    SerialLink,
    open_link,
)
from instruments.errors import ConfigError, DeviceError, OperatorAbort, ReadbackError
from instruments.interfaces import Clock, Mount, Site
from instruments.sim.clock import WallClock

SITES: tuple[Site, ...] = ("coil", "earth")
MOUNTS: tuple[Mount, ...] = get_args(Mount)
STATES = ("IDLE", "MOVING")


def angle_difference_deg(a_deg: float, b_deg: float) -> float:
    """Return ``a - b`` wrapped into [-180, 180) degrees."""
    return (a_deg - b_deg + 180.0) % 360.0 - 180.0


def _check_orientation(angle_deg: float, site: str, mount: str) -> None:
    if not math.isfinite(angle_deg):
        raise ConfigError(f"angle_deg = {angle_deg} must be a finite number of degrees.")
    if site not in SITES:
        raise ConfigError(f"site = {site!r} must be one of {SITES}.")
    if mount not in MOUNTS:
        raise ConfigError(f"mount = {mount!r} must be one of {MOUNTS}.")


def parse_position(reply: str) -> tuple[float, Site, Mount, str]:
    """Parse ``POS?``'s reply ``90.000 coil upright IDLE`` into (angle_deg, site, mount, state)."""
    words = reply.split()
    if len(words) != 4:
        raise ValueError(f"expected '<angle_deg> <site> <mount> <state>', got {reply!r}")
    angle_deg = float(words[0])
    if not math.isfinite(angle_deg):
        raise ValueError(f"angle {words[0]!r} is not finite")
    site, mount, state = words[1], words[2], words[3]
    if site not in SITES or mount not in MOUNTS or state not in STATES:
        raise ValueError(f"unknown site, mount or state in {reply!r}")
    return angle_deg, cast(Site, site), cast(Mount, mount), state


class _Acknowledge:
    """Parse an ``OK`` / ``ERR <code> <text>`` reply; ERR raises DeviceError naming the command."""

    def __init__(self, who: str, command: str) -> None:
        self._who = who
        self._command = command

    def __call__(self, reply: str) -> None:
        if reply == "OK":
            return
        if reply.startswith("ERR"):
            raise DeviceError(
                f"{self._who}: refused {self._command!r}: {reply!r}. See the turntable's "
                "error codes in docs/protocols.md."
            )
        raise ValueError("expected OK or ERR <code> <text>")


class BenchTurntable:
    """The bench's motorised rotation stage over its line protocol.

    Args:
        link: an open serial link (``open_link``: a pty, socket:// URL or serial port); owned.
        clock: time source for the motion polls (default: the wall clock).
        move_timeout_s: how long a motion may take before it counts as stuck.
        poll_s: interval between ``POS?`` polls while the stage moves.
        angle_tolerance_deg: |reported - requested| allowed once the stage is idle.
        write_terminator, read_terminator, timeout_s, retries: as for ``ScpiLink``.
    """

    def __init__(
        self,
        link: SerialLink,
        *,
        clock: Clock | None = None,
        move_timeout_s: float = 60.0,
        poll_s: float = 0.1,
        angle_tolerance_deg: float = 0.05,
        write_terminator: str = "\n",
        read_terminator: str = "\n",
        timeout_s: float | None = None,
        retries: int = 2,
    ) -> None:
        for key, value in (
            ("move_timeout_s", move_timeout_s),
            ("poll_s", poll_s),
            ("angle_tolerance_deg", angle_tolerance_deg),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"turntable: {key} = {value} must be a finite number > 0.")
        self._who = "bench turntable"
        self._link = ScpiLink(
            link,
            name=self._who,
            write_terminator=write_terminator,
            read_terminator=read_terminator,
            timeout_s=timeout_s,
            retries=retries,
        )
        self._clock: Clock = clock if clock is not None else WallClock()
        self._move_timeout_s = float(move_timeout_s)
        self._poll_s = float(poll_s)
        self._tolerance_deg = float(angle_tolerance_deg)

    @classmethod
    def open(
        cls,
        url: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        **options: Any,
    ) -> BenchTurntable:
        """Open the stage's link at ``url`` (no flow control) and build the driver."""
        link = open_link(url, baudrate=baudrate, timeout_s=timeout_s, xonxoff=False)
        try:
            return cls(link, **options)
        except BaseException:
            link.close()
            raise

    def identify(self) -> str:
        """Return the stage's ``*IDN?`` string."""
        return self._link.query("*IDN?", idempotent=True, parse=_identity)

    def set_orientation(
        self, angle_deg: float, *, site: Site = "coil", mount: Mount = "upright"
    ) -> None:
        """Move to ``site`` and ``mount``, turn to ``angle_deg`` about lab +z; wait until idle."""
        _check_orientation(angle_deg, site, mount)
        with self._link.lock:
            for command in (f"SITE {site}", f"MOUNT {mount}", f"ROT {angle_deg:.3f}"):
                # An absolute move is harmless to repeat, but a lost OK cannot tell a refused
                # move from an accepted one: these commands are not retried.
                ack = _Acknowledge(self._who, command)
                self._link.query(command, idempotent=False, parse=ack)
        deadline_s = self._clock.now() + self._move_timeout_s
        while True:
            now_angle_deg, now_site, now_mount, state = self._position()
            if state == "IDLE":
                break
            if self._clock.now() >= deadline_s:
                raise DeviceError(
                    f"{self._who}: still MOVING {self._move_timeout_s} s after 'ROT "
                    f"{angle_deg:.3f}' (at {now_angle_deg:.3f} deg). Check that nothing blocks "
                    "the stage."
                )
            self._clock.sleep(self._poll_s)
        error_deg = angle_difference_deg(now_angle_deg, angle_deg)
        if abs(error_deg) > self._tolerance_deg or now_site != site or now_mount != mount:
            raise ReadbackError(
                f"{self._who}: asked for {angle_deg:.3f} deg, {site}, {mount}; 'POS?' reports "
                f"{now_angle_deg:.3f} deg, {now_site}, {now_mount} (angle tolerance "
                f"{self._tolerance_deg} deg). Check the stage's homing and its mount."
            )

    def orientation(self) -> tuple[float, Site, Mount]:
        """Return (angle_deg, site, mount) as the stage reports it (``POS?``)."""
        angle_deg, site, mount, _ = self._position()
        return angle_deg, site, mount

    def close(self) -> None:
        """Close the link."""
        self._link.close()

    def _position(self) -> tuple[float, Site, Mount, str]:
        return self._link.query("POS?", idempotent=True, parse=parse_position)


def _identity(reply: str) -> str:
    if not reply:
        raise ValueError("empty identity")
    return reply


def _describe(site: Site, mount: Mount) -> str:
    where = "inside the Helmholtz coil" if site == "coil" else "on the Earth-field stage"
    how = "upright" if mount == "upright" else "flipped 180 deg about lab x"
    return f"{where}, mounted {how}"


class ManualTurntable:
    """The operator turns or re-mounts the sensor when asked (the GUI or CLI supplies the prompt).

    Args:
        prompt: shows the message and blocks until the operator answers; True = done,
            False = decline (raises OperatorAbort).
        initial: the orientation at the start, (angle_deg, site, mount).
    """

    def __init__(
        self,
        prompt: Callable[[str], bool],
        *,
        initial: tuple[float, Site, Mount] = (0.0, "coil", "upright"),
    ) -> None:
        _check_orientation(*initial)
        self._prompt = prompt
        self._orientation: tuple[float, Site, Mount] = (float(initial[0]), initial[1], initial[2])

    def identify(self) -> str:
        """Return a description of this turntable."""
        return "manual turntable (the operator turns the sensor when asked)"

    def set_orientation(
        self, angle_deg: float, *, site: Site = "coil", mount: Mount = "upright"
    ) -> None:
        """Ask the operator to put the sensor at ``angle_deg`` on ``site`` with ``mount``."""
        _check_orientation(angle_deg, site, mount)
        old_angle_deg, old_site, old_mount = self._orientation
        if (
            old_site == site
            and old_mount == mount
            and angle_difference_deg(angle_deg, old_angle_deg) == 0.0
        ):
            return
        steps = []
        if old_site != site or old_mount != mount:
            steps.append(f"put the sensor {_describe(site, mount)}")
        steps.append(f"turn it to {angle_deg:.1f} deg about lab +z (right-handed, seen from above)")
        message = (
            f"Please {' and '.join(steps)}. It is now at {old_angle_deg:.1f} deg, "
            f"{_describe(old_site, old_mount)}. Confirm when it is in place."
        )
        if not self._prompt(message):
            raise OperatorAbort(
                f"the operator declined: {message!r}. The sensor stays at {old_angle_deg:.1f} "
                f"deg, {old_site}, {old_mount}."
            )
        self._orientation = (float(angle_deg), site, mount)

    def orientation(self) -> tuple[float, Site, Mount]:
        """Return the orientation the operator last confirmed, (angle_deg, site, mount)."""
        return self._orientation

    def close(self) -> None:
        """Do nothing: there is no link."""
