"""Run fluxcal's own processes against ``fluxcal bench`` with faults, and measure what happens.

Everything here goes through the real command line: ``fluxcal bench`` serves the virtual bench
behind the real protocols (Kepco BOPs over TCP, the NI gRPC device server, the turntable), and
``fluxcal calibrate`` / ``fluxcal monitor`` reach it through the real drivers. While a command
runs, the bench's state file (coil currents, output states, injected faults; rewritten every
0.1 s) is sampled, so the time from a fault to the coils being at zero and off is measured on
the bench's side, where a coil would be energised, not inferred from the client's logs.

Used by ``tests/reliability`` (a representative subset) and ``benchmarks/faults.py`` (all of
them, written to docs/reliability.md). No pytest here: plain functions and data.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
QUICK = REPO / "resources" / "procedures" / "quick.toml"

SAFE_CURRENT_A = 1e-6
"""|I| at or below this counts as zero (the emulated BOP reports its current to 1 uA)."""
STATE_POLL_S = 0.02
"""How often the state file is sampled (the bench rewrites it every 0.1 s)."""
SAFE_WAIT_S = 20.0
"""How long after the client has gone the coils may take to become safe before it counts as
never (the guardian's patience plus its ramp, with margin)."""

# A calibration that is short but has every kind of step the faults need: the reference step
# (held fields, readbacks) and the sweep (stepped setpoints), at most a few bench seconds each.
FAULT_PROCEDURE = """\
# Written by the reliability harness: short steps, so a fault lands in a known step.
sensor_id = "reliability"

[connect]
zero_field_s = 0.5

[reference]
settle_s = 0.3
average_s = 1.0

[sweep]
frequency_hz = 0.5
periods = 2.0
axes = ["x"]

[noise]
enabled = false

[azimuth]
enabled = false
"""


def fluxcal_argv(*args: str) -> list[str]:
    """Return the argv that runs ``fluxcal ARGS`` with this interpreter (no shell)."""
    return [sys.executable, "-m", "app.cli", *args]


def child_env() -> dict[str, str]:
    """Return the environment of the child processes (offscreen Qt, no user site)."""
    return {**os.environ, "QT_QPA_PLATFORM": "offscreen", "PYTHONNOUSERSITE": "1"}


def is_safe(state: dict[str, Any]) -> bool:
    """True when every coil current is zero and every output off in a bench state."""
    currents = state.get("currents_a", [1.0])
    return all(abs(float(c)) <= SAFE_CURRENT_A for c in currents) and not any(
        state.get("output_on", [True])
    )


@dataclass
class Sample:
    """One reading of the bench's state file."""

    wall_s: float
    state: dict[str, Any]


@dataclass
class Trace:
    """The bench's state over a run, sampled at ``STATE_POLL_S``."""

    samples: list[Sample] = field(default_factory=list)

    def first(self, predicate: Callable[[dict[str, Any]], bool]) -> float | None:
        """Return the wall time of the first sample matching ``predicate``."""
        for s in self.samples:
            if predicate(s.state):
                return s.wall_s
        return None

    def fault_seen_s(self, name: str) -> float | None:
        """Return the wall time the state file first listed fault ``name``."""
        return self.first(lambda st: name in st.get("faults", []))

    def safe_from_s(self, since_s: float) -> float | None:
        """Return the earliest wall time >= since_s from which every sample is safe."""
        tail = [s for s in self.samples if s.wall_s >= since_s]
        if not tail or not is_safe(tail[-1].state):
            return None
        start = tail[-1].wall_s
        for s in reversed(tail):
            if not is_safe(s.state):
                break
            start = s.wall_s
        return start

    def was_energised(self) -> bool:
        """True when some output was on with a current at some point."""
        return any(not is_safe(s.state) for s in self.samples)


class EmulatedBench:
    """``fluxcal bench`` as a subprocess: started, waited for, stopped (never left behind).

    Args:
        workdir: where its bench file and state file go.
        faults: ``NAME[@SECONDS]`` entries for ``--fault``.
        speed: the bench clock, times real time.
        coil: "kepco-bop" or "triaxis-scpi".
    """

    def __init__(
        self,
        workdir: Path,
        faults: Sequence[str] = (),
        *,
        speed: float = 5.0,
        coil: str = "kepco-bop",
    ) -> None:
        self.workdir = workdir
        self.bench_file = workdir / "bench.toml"
        self.state_file = workdir / "bench-state.json"
        self.faults = list(faults)
        self.speed = speed
        self.coil = coil
        self.proc: subprocess.Popen[str] | None = None
        self.stdout = ""
        self.stderr = ""

    def start(self, timeout_s: float = 30.0) -> EmulatedBench:
        """Start the bench and wait until its bench file exists."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        for path in (self.bench_file, self.state_file):
            path.unlink(missing_ok=True)
        argv = fluxcal_argv(
            "bench",
            "--speed",
            f"{self.speed:g}",
            "--coil",
            self.coil,
            "--write-bench-file",
            str(self.bench_file),
            "--state-file",
            str(self.state_file),
            *[a for f in self.faults for a in ("--fault", f)],
        )
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=child_env(),
            cwd=REPO,
        )
        deadline = time.monotonic() + timeout_s
        while not (self.bench_file.exists() and self.state_file.exists()):
            if self.proc.poll() is not None:
                self.stop()
                raise RuntimeError(f"fluxcal bench exited at start: {self.stderr}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError("fluxcal bench did not write its bench file")
            time.sleep(0.02)
        return self

    def state(self) -> dict[str, Any] | None:
        """Return the current state file (None if it cannot be read right now)."""
        try:
            return json.loads(self.state_file.read_text())  # type: ignore[no-any-return]
        except (OSError, ValueError):
            return None

    def stop(self) -> int | None:
        """Stop the bench (SIGINT, then SIGKILL after 20 s); return its exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        self.stdout += out
        self.stderr += err
        return proc.returncode

    def __enter__(self) -> EmulatedBench:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass
class Run:
    """One fluxcal command against the bench, with the bench's state while it ran."""

    argv: list[str]
    returncode: int | None
    stdout: str
    stderr: str
    started_s: float
    ended_s: float
    trace: Trace
    killed_s: float | None = None

    @property
    def message(self) -> str:
        """Return the command's error message: its stderr lines that start with 'fluxcal'."""
        lines = [ln for ln in self.stderr.splitlines() if ln.startswith("fluxcal")]
        return " ".join(lines) if lines else self.stderr.strip()


def run_fluxcal(
    args: Sequence[str],
    bench: EmulatedBench | None,
    *,
    timeout_s: float = 120.0,
    kill_when: Callable[[dict[str, Any]], bool] | None = None,
    wait_safe_s: float = SAFE_WAIT_S,
) -> Run:
    """Run ``fluxcal ARGS``, sampling the bench's state; kill it (SIGKILL) when ``kill_when``.

    After the command has gone, sampling goes on until the coils are safe (or ``wait_safe_s``).
    """
    argv = fluxcal_argv(*args)
    trace = Trace()
    started = time.monotonic()
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
        cwd=REPO,
    )
    killed = None
    try:
        with _drained(proc) as output:
            while proc.poll() is None:
                state = bench.state() if bench is not None else None
                now = time.monotonic()
                if state is not None:
                    trace.samples.append(Sample(now, state))
                    if killed is None and kill_when is not None and kill_when(state):
                        proc.kill()
                        killed = now
                if now - started > timeout_s:
                    proc.kill()
                    break
                time.sleep(STATE_POLL_S)
            proc.wait(timeout=30)
        ended = time.monotonic()
        if bench is not None:
            deadline = ended + wait_safe_s
            while time.monotonic() < deadline:
                state = bench.state()
                if state is not None:
                    trace.samples.append(Sample(time.monotonic(), state))
                    if is_safe(state) and time.monotonic() - ended > 0.3:
                        break  # safe, and seen so for three state-file periods
                time.sleep(STATE_POLL_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return Run(argv, proc.returncode, output.stdout, output.stderr, started, ended, trace, killed)


@dataclass
class _Output:
    stdout: str = ""
    stderr: str = ""


@contextlib.contextmanager
def _drained(proc: subprocess.Popen[str]) -> Iterator[_Output]:
    """Read a child's stdout and stderr in threads so a full pipe can never block it."""
    import threading

    out = _Output()

    def pump(stream: Any, attr: str) -> None:
        chunks = []
        for line in stream:
            chunks.append(line)
        setattr(out, attr, "".join(chunks))

    threads = [
        threading.Thread(target=pump, args=(proc.stdout, "stdout"), daemon=True),
        threading.Thread(target=pump, args=(proc.stderr, "stderr"), daemon=True),
    ]
    for t in threads:
        t.start()
    try:
        yield out
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for t in threads:
            t.join(timeout=10)
