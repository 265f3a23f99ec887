"""``fluxcal bench``: the virtual bench as its own process, behind the real instrument protocols.

It serves the coil supply (three Kepco BOPs on consecutive ports, or one tri-axis driver) over
TCP or ptys, an emulated NI gRPC Device Server for the DAQ, and the motorised rotation stage, all
backed by one ``VirtualBench`` whose clock is paced at ``--speed`` times real time. Once it
listens it prints the addresses and writes a ready-to-use bench file; it keeps a JSON state
file current (coil currents, outputs, injected faults) and stops cleanly on SIGINT/SIGTERM.

Faults (``--fault NAME[@SECONDS][:DURATION]``) are injected SECONDS of bench time after the
first client connection (default 2 s). DURATION, wall seconds, sets how long an episode of
``coil-link-drop``, ``coil-slow``, ``coil-stuck`` or ``daq-stall`` lasts (their defaults are in
``FaultSettings`` and ``instruments.sim.bench.DAQ_STALL_S``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from instruments.benchfile import HARD_MAX_CURRENT_A
from instruments.emulators.scpi_servers import FaultSettings
from instruments.errors import ConfigError
from instruments.sim.bench import FAULTS, VirtualBench
from instruments.sim.clock import SimClock
from instruments.sim.scenario import load_scenario

DEFAULT_FAULT_DELAY_S = 2.0
STATE_PERIOD_S = 0.1


DURATION_FIELDS = {
    "coil-link-drop": "drop_s",
    "coil-slow": "slow_s",
    "coil-stuck": "stuck_s",
    "daq-stall": "stall_s",
}
"""The faults whose episode length ``:DURATION`` sets, and the setting it goes to."""
_FAULT_SPEC = re.compile(r"(?P<name>[^@:]*)(?:@(?P<at>[^:]*))?(?::(?P<duration>.*))?")


@dataclass(frozen=True)
class FaultPlan:
    name: str
    at_s: float  # bench seconds after the first client connection
    duration_s: float | None = None  # wall seconds the episode lasts (None: the default)


def parse_fault(text: str) -> FaultPlan:
    """Parse ``NAME[@SECONDS][:DURATION]``."""
    match = _FAULT_SPEC.fullmatch(text)
    assert match is not None  # every string matches: each part may be empty
    name, at, duration = match.group("name", "at", "duration")
    if name not in FAULTS:
        raise ConfigError(f"unknown fault {name!r}; the faults are {', '.join(sorted(FAULTS))}.")
    try:
        at_s = float(at) if at else DEFAULT_FAULT_DELAY_S
    except ValueError:
        raise ConfigError(f"--fault {text}: SECONDS must be a number, e.g. {name}@5.") from None
    if not (math.isfinite(at_s) and at_s >= 0):
        raise ConfigError(f"--fault {text}: SECONDS must be >= 0.")
    if duration is None:
        return FaultPlan(name, at_s)
    if name not in DURATION_FIELDS:
        raise ConfigError(
            f"--fault {text}: {name} has no duration; only "
            f"{', '.join(DURATION_FIELDS)} take :DURATION."
        )
    try:
        duration_s = float(duration)
    except ValueError:
        duration_s = math.nan
    if not (math.isfinite(duration_s) and 0 < duration_s <= 3600):
        raise ConfigError(
            f"--fault {text}: DURATION must be a number of seconds in (0, 3600], e.g. {name}@5:3."
        )
    return FaultPlan(name, at_s, duration_s)


def fault_settings(plans: list[FaultPlan]) -> FaultSettings:
    """Return the serial emulators' fault settings with the plans' durations (last one wins)."""
    changes = {
        DURATION_FIELDS[p.name]: p.duration_s
        for p in plans
        if p.duration_s is not None and p.name != "daq-stall"
    }
    return FaultSettings(**changes)  # type: ignore[arg-type]


def certificate_constant(k_t_per_a: float) -> float:
    """Round a coil constant to 3 significant figures, as a coil's certificate states it."""
    return float(f"{k_t_per_a:.3g}")


def bench_file_text(
    coil_driver: str,
    coil_urls: list[str],
    daq_address: str,
    turntable_url: str,
    constants_t_per_a: list[float],
    max_current_a: float,
    rate_hz: float,
    speed: float,
) -> str:
    """Return a bench file that points fluxcal's real drivers at this process."""
    links = ", ".join(json.dumps(u) for u in coil_urls)
    k = ", ".join(f"{certificate_constant(c):.6g}" for c in constants_t_per_a)
    return (
        "# Written by `fluxcal bench`: the real drivers, pointed at the emulated bench.\n"
        f'name = "emulated bench"\n'
        f"time_scale = {speed:g}  # the emulated bench runs this many times real time\n\n"
        "[daq]\n"
        'driver = "nidaqmx"\n'
        'device = "Dev1"\n'
        f"rate_hz = {rate_hz:g}\n"
        'range_v = "auto"\n'
        f"grpc = {json.dumps(daq_address)}\n\n"
        "[coil]\n"
        f"driver = {json.dumps(coil_driver)}\n"
        f"links = [{links}]\n"
        f"constant_t_per_a = [{k}]  # as the coil's certificate states them (3 figures)\n"
        # the supply's rating, within the software ceiling a bench file may not exceed
        f"max_current_a = {min(max_current_a, HARD_MAX_CURRENT_A):g}\n\n"
        "[turntable]\n"
        'driver = "bench"\n'
        f"link = {json.dumps(turntable_url)}\n"
    )


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class BenchProcess:
    """The running servers of one emulated bench."""

    def __init__(
        self,
        scenario: str | None,
        coil: str,
        coil_listen: str,
        daq_listen: str,
        turntable_listen: str,
        speed: float,
        faults: list[FaultPlan],
    ) -> None:
        from instruments.emulators.nidaq_grpc import serve_nidaqmx
        from instruments.emulators.scpi_servers import parse_listen, serve_coil, serve_turntable

        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"--speed {speed} must be a positive number (1 = real time).")
        daq_address = parse_listen(daq_listen)
        if daq_address is None:
            raise ConfigError("--daq-listen needs HOST:PORT; the NI gRPC server is TCP only.")
        self.scenario = load_scenario(scenario)
        self.speed = speed
        self.bench = VirtualBench(self.scenario, SimClock(speed=speed))
        for plan in faults:
            if plan.name == "daq-stall" and plan.duration_s is not None:
                self.bench.stall_s = plan.duration_s
        self.faults = sorted(faults, key=lambda f: f.at_s)
        self._daq_first_s: float | None = None
        self._stop = threading.Event()
        self._started: list[Any] = []
        try:
            self.coil = serve_coil(
                self.bench,
                coil,  # type: ignore[arg-type]
                coil_listen,
                faults=fault_settings(faults),
            )
            self._started.append(self.coil)
            self.turntable = serve_turntable(self.bench, turntable_listen)
            self._started.append(self.turntable)
            self.daq, _ = serve_nidaqmx(self.bench, daq_address[0], daq_address[1])
            self._started.append(self.daq)
        except BaseException:
            self.stop()
            raise
        self.coil_driver = coil

    def first_connection_s(self) -> float | None:
        """Return the bench time of the first client contact on any link."""
        times = [
            t
            for t in (self.coil.first_connection_s, self.turntable.first_connection_s)
            if t is not None
        ]
        calls = getattr(self.daq.servicer, "calls", None)
        if calls and not times and self._daq_first_s is None:
            self._daq_first_s = self.bench.now()  # latched: the first time a DAQ call was seen
        if self._daq_first_s is not None:
            times.append(self._daq_first_s)
        return min(times) if times else None

    def bench_file(self) -> str:
        sc = self.scenario
        return bench_file_text(
            self.coil_driver,
            self.coil.urls,
            self.daq.address,
            self.turntable.urls[0],
            list(sc.coil.constant_t_per_a),
            sc.coil.max_current_a,
            sc.daq.rate_hz,
            self.speed,
        )

    def state(self) -> dict[str, Any]:
        """Return what the state file holds."""
        angle, site, mount = self.bench.orientation()
        return {
            "time_s": self.bench.now(),
            "currents_a": [float(x) for x in self.bench.coil_currents_a()],
            "setpoints_a": [float(x) for x in self.bench.coil_setpoints_a()],
            "output_on": list(self.bench.output_on()),
            "faults": list(self.bench.faults),
            "orientation": {"angle_deg": angle, "site": site, "mount": mount},
            "first_connection_s": self.first_connection_s(),
        }

    def run(self, state_file: Path | None) -> None:
        """Inject the planned faults and keep the state file current until stopped."""
        pending = list(self.faults)
        while not self._stop.wait(STATE_PERIOD_S):
            first = self.first_connection_s()
            while pending and first is not None and self.bench.now() >= first + pending[0].at_s:
                fault = pending.pop(0)
                self.bench.inject_fault(fault.name)
                print(
                    f"fault injected: {fault.name} at bench time {self.bench.now():.2f} s",
                    flush=True,
                )
            if state_file is not None:
                write_atomically(state_file, json.dumps(self.state(), indent=1) + "\n")

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        """Stop every server (idempotent)."""
        self._stop.set()
        for server in reversed(self._started):
            try:
                server.stop()
            except Exception as exc:  # noqa: BLE001 - stop the others regardless
                print(f"fluxcal bench: stopping a server failed: {exc}", file=sys.stderr)
        self._started.clear()


def run_bench_process(args: argparse.Namespace) -> int:
    """Run ``fluxcal bench`` until SIGINT or SIGTERM; return the exit code."""
    faults = [parse_fault(f) for f in args.fault]
    proc = BenchProcess(
        args.scenario,
        args.coil,
        args.coil_listen,
        args.daq_listen,
        args.turntable_listen,
        args.speed,
        faults,
    )
    old = {
        s: signal.signal(s, lambda *_: proc.request_stop()) for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        print(f"coil supply ({args.coil}): {' '.join(proc.coil.urls)}")
        print(f"NI gRPC device server: {proc.daq.address} (device Dev1)")
        print(f"turntable: {proc.turntable.urls[0]}")
        print(f"bench clock: {args.speed:g} x real time")
        if args.write_bench_file:
            path = Path(args.write_bench_file)
            write_atomically(path, proc.bench_file())
            print(f"bench file: {path}")
        state = Path(args.state_file) if args.state_file else None
        if state is not None:
            write_atomically(state, json.dumps(proc.state(), indent=1) + "\n")
        print("ready; Ctrl+C stops", flush=True)
        proc.run(state)
    finally:
        proc.stop()
        for s, h in old.items():
            signal.signal(s, h)
        if args.state_file:
            write_atomically(Path(args.state_file), json.dumps(proc.state(), indent=1) + "\n")
    print("bench stopped", flush=True)
    return 0
