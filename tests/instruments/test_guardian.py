"""The coil guardian: idle while its parent lives and finishes, safe_off when the parent dies."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from instruments.benchfile import SIM_BENCH, BenchConfig, parse_bench
from instruments.drivers.kepco import KepcoBopSupply
from instruments.emulators.scpi_servers import EmulatorGroup, serve_coil
from instruments.guardian import DONE, coil_guardian, run_guardian
from instruments.sim.bench import VirtualBench
from instruments.sim.scenario import load_scenario
from tests.instruments.emulators.scpi_helpers import wait_for_threads


@pytest.fixture
def energised() -> Iterator[tuple[VirtualBench, EmulatorGroup, BenchConfig]]:
    """Three emulated BOPs left at 0.4 A with their outputs on, by a driver now gone."""
    baseline = threading.active_count()
    bench = VirtualBench(load_scenario())
    group = serve_coil(bench, "kepco-bop", "127.0.0.1:0")
    try:
        coil = KepcoBopSupply.open(group.urls, timeout_s=0.5, clock=bench.clock)
        coil.set_output(True)
        coil.set_currents(np.full(3, 0.4))
        coil.close()  # the process died: its links closed, its coils still on
        config = parse_bench(
            {"coil": {"driver": "kepco-bop", "links": group.urls, "timeout_s": 0.5}}, "test"
        )
        yield bench, group, config
    finally:
        group.stop()
        assert wait_for_threads(baseline) == baseline


def header(config: BenchConfig, log: Path | None = None) -> str:
    return json.dumps({"bench": config.to_dict(), "log": None if log is None else str(log)})


def test_a_parent_that_finishes_leaves_the_coils_to_itself(energised) -> None:
    bench, _, config = energised
    log = io.StringIO()
    assert run_guardian(io.StringIO(header(config) + "\n" + DONE + "\n"), log) == 0
    assert bench.output_on() == (True, True, True)  # untouched: the parent made them safe
    assert log.getvalue() == ""


def test_a_parent_that_dies_gets_its_coils_switched_off(energised, tmp_path: Path) -> None:
    bench, _, config = energised
    log = io.StringIO()
    # the pipe ends without "done": the parent was killed
    assert run_guardian(io.StringIO(header(config, tmp_path / "g.log") + "\n"), log) == 0
    assert bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), np.zeros(3))
    assert "ramped to zero and switched off" in log.getvalue()
    assert "ramped to zero and switched off" in (tmp_path / "g.log").read_text()


def test_a_guardian_that_cannot_reach_the_coils_says_they_may_be_on(energised) -> None:
    _, group, config = energised
    group.stop()  # the supply is unreachable
    dead = parse_bench(
        {"coil": {"driver": "kepco-bop", "links": config.coil.links, "timeout_s": 0.2}}, "t"
    )
    log = io.StringIO()
    assert run_guardian(io.StringIO(header(dead) + "\n"), log) == 3
    assert "COILS MAY BE ON" in log.getvalue()


def test_bad_input_is_refused_without_touching_anything() -> None:
    log = io.StringIO()
    assert run_guardian(io.StringIO('{"bench": {"coil": {"drvr": 1}}}\n'), log) == 2
    assert "coil.drvr" in log.getvalue()


def test_a_simulated_coil_needs_no_guardian() -> None:
    before = _children()
    with coil_guardian(SIM_BENCH):
        assert _children() == before


def test_the_guardian_process_exits_when_told_done(energised) -> None:
    bench, _, config = energised
    t0 = time.monotonic()
    with coil_guardian(config):
        (child,) = _children()
    assert time.monotonic() - t0 < 10
    assert child not in _children()
    assert bench.output_on() == (True, True, True)  # done: the guardian left them alone


def _children() -> set[int]:
    """Return the pids of this process's live guardian children."""
    out = subprocess.run(
        ["ps", "-o", "pid=,args=", "--ppid", str(os.getpid())],
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    return {int(ln.split()[0]) for ln in out.splitlines() if "instruments.guardian" in ln}


def test_guardian_runs_as_a_module() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "instruments.guardian"],
        input="not json\n",
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "bad input" in result.stderr


def test_a_dead_parents_daq_task_is_cleared_from_the_grpc_server() -> None:
    from instruments.drivers.nidaq import NiDaq
    from instruments.emulators.nidaq_grpc import serve_nidaqmx
    from instruments.errors import DaqBusyError

    bench = VirtualBench(load_scenario())
    server, _ = serve_nidaqmx(bench)
    named: list[str] = []
    try:
        config = parse_bench({"daq": {"driver": "nidaqmx", "grpc": server.address}}, "test")
        dead = NiDaq(grpc_address=server.address, on_session=named.append)
        dead.configure(rate_hz=1000.0, range_v=1.0)
        dead.start()  # the task holds the AI subsystem; then its process dies
        other = NiDaq(grpc_address=server.address)
        other.configure(rate_hz=1000.0, range_v=1.0)
        with pytest.raises(DaqBusyError):
            other.start()
        pipe = header(config) + "\n" + "".join(f"daq-session {n}\n" for n in named)
        log = io.StringIO()
        assert run_guardian(io.StringIO(pipe), log) == 0
        assert f"cleared 1 of its 1 DAQ task(s) on {server.address}" in log.getvalue()
        other.start()  # the device is free again
        assert other.read(10).n == 10
        other.close()
        dead._link.close()
    finally:
        server.stop()
    assert len(named) == 1 and named[0].startswith("fluxcal-ai-")
