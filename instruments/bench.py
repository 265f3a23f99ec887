"""Open a whole bench (DAQ, coil supply, turntable) from a bench file or the simulated bench.

``open_bench`` is the one place that knows which driver class serves which bench-file entry;
everything above it sees only the Protocols of ``instruments.interfaces``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from instruments.benchfile import SIM_BENCH, BenchConfig, load_bench
from instruments.errors import ConfigError
from instruments.interfaces import Clock, CoilSupply, Daq, Turntable

Prompt = Callable[[str], bool]
"""Asks the operator to do something and blocks until confirmed (True) or declined (False)."""


@dataclass
class Bench:
    """The opened instruments of one bench. Close it (or use ``with``) to make it safe."""

    config: BenchConfig
    daq: Daq
    coil: CoilSupply
    turntable: Turntable
    clock: Clock
    scenario: dict[str, Any] | None = None  # the scenario, when simulated (for the session)
    closers: list[Callable[[], None]] = field(default_factory=list)

    def meta(self) -> dict[str, Any]:
        """Return what a session or report records about the bench."""
        meta: dict[str, Any] = {
            "bench": self.config.to_dict(),
            "identity": {
                "daq": _identify(self.daq),
                "coil": _identify(self.coil),
                "turntable": _identify(self.turntable),
            },
        }
        if self.scenario is not None:
            meta["scenario"] = self.scenario
        return meta

    def close(self) -> None:
        """Switch the coils off, stop the DAQ and close every link (never raises)."""
        with contextlib.suppress(Exception):
            self.coil.safe_off()
        for inst in (self.daq, self.coil, self.turntable):
            with contextlib.suppress(Exception):
                inst.close()
        for closer in reversed(self.closers):
            with contextlib.suppress(Exception):
                closer()

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _identify(inst: Any) -> str:
    try:
        return str(inst.identify())
    except Exception as exc:  # noqa: BLE001 - identity is informative only
        return f"unknown ({exc})"


def resolve_bench(bench: str | Path) -> BenchConfig:
    """Return the bench configuration for ``"sim"`` or a bench file path."""
    if str(bench) == "sim":
        return SIM_BENCH
    return load_bench(bench)


def open_bench(
    config: BenchConfig,
    *,
    scenario: str | Path | None = None,
    speed: float | None = None,
    prompt: Prompt | None = None,
    on_daq_session: Callable[[str], None] | None = None,
) -> Bench:
    """Open every instrument of ``config``; on any failure, close what was opened and raise.

    ``on_daq_session`` hears the name of each task made on an NI gRPC Device Server (the
    guardian clears them should this process die).
    """
    opened: list[Any] = []
    try:
        return _open(config, scenario, speed, prompt, opened, on_daq_session)
    except BaseException:
        for inst in reversed(opened):
            with contextlib.suppress(Exception):
                inst.close()
        raise


def _open(
    config: BenchConfig,
    scenario: str | Path | None,
    speed: float | None,
    prompt: Prompt | None,
    opened: list[Any],
    on_daq_session: Callable[[str], None] | None = None,
) -> Bench:
    from instruments.sim.clock import WallClock

    sim = None
    uses_sim = "sim" in (config.daq.driver, config.coil.driver, config.turntable.driver)
    if scenario is not None and not uses_sim:
        raise ConfigError("--scenario applies to the simulated bench only; drop it or use sim.")
    if speed is not None and not uses_sim:
        raise ConfigError("--speed applies to the simulated bench only.")
    if speed is not None and not speed > 0:
        raise ConfigError(f"--speed {speed} must be positive (or omitted for as fast as possible).")
    if uses_sim:
        from instruments.sim.drivers import make_sim_bench
        from instruments.sim.scenario import load_scenario

        sc = load_scenario(scenario)
        sim = make_sim_bench(sc, speed=math.inf if speed is None else speed)
        sim.coil_limits(config.coil.max_current_a, config.coil.max_slew_a_per_s)
    # Real drivers always time themselves on the wall clock (scaled only for an emulated
    # bench): a simulated DAQ beside a real supply must not make its slew limit instantaneous.
    # The bench's clock is the DAQ's, the one its sample timestamps are on.
    wall: Clock = WallClock(config.time_scale)
    clock: Clock = sim.clock if sim is not None and config.daq.driver == "sim" else wall

    if config.daq.driver == "sim":
        daq: Daq = sim.daq  # type: ignore[union-attr]
    else:
        from instruments.drivers.nidaq import NiDaq

        daq = NiDaq(
            config.daq.device,
            config.daq.channels,
            grpc_address=config.daq.grpc,
            terminal=config.daq.terminal,
            rate_hz=config.daq.rate_hz,
            ao_channels=config.daq.ao_channels,
            clock=wall,
            on_session=on_daq_session,
        )
    opened.append(daq)

    c = config.coil
    if c.driver == "sim":
        coil: CoilSupply = sim.coil  # type: ignore[union-attr]
    else:
        from instruments.drivers.scpi import open_link

        links = [open_link(url, baudrate=c.baudrate, timeout_s=c.timeout_s) for url in c.links]
        opened.extend(links)
        kwargs = dict(
            max_current_a=c.max_current_a,
            max_slew_a_per_s=c.max_slew_a_per_s,
            readback_tolerance_a=c.readback_tolerance_a,
            clock=wall,
        )
        if c.driver == "kepco-bop":
            from instruments.drivers.kepco import KepcoBopSupply

            coil = KepcoBopSupply(links, **kwargs)
        else:
            from instruments.drivers.triaxis import TriaxisSupply

            coil = TriaxisSupply(links[0], **kwargs)
    opened.append(coil)

    t = config.turntable
    if t.driver == "sim":
        table: Turntable = sim.turntable  # type: ignore[union-attr]
    elif t.driver == "bench":
        from instruments.drivers.scpi import open_link
        from instruments.drivers.turntable import BenchTurntable

        table = BenchTurntable(open_link(t.link or "", timeout_s=c.timeout_s), clock=wall)
    else:
        from instruments.drivers.turntable import ManualTurntable

        if prompt is None:
            raise ConfigError("a manual turntable needs an operator prompt (the GUI or CLI).")
        table = ManualTurntable(prompt)
    opened.append(table)

    return Bench(
        config=config,
        daq=daq,
        coil=coil,
        turntable=table,
        clock=clock,
        scenario=None if sim is None else sim.bench.scenario.to_dict(),
    )
