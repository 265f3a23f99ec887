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
import shutil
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
amplitude_t = 50e-6     # 2 pi f A = 1.6 A/s: within the supply's 2 A/s slew limit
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
    marked_s: float | None = None

    @property
    def message(self) -> str:
        """Return what the command said went wrong: its stderr lines that start with 'fluxcal'
        and the quality gates it reported failed on stdout."""
        lines = [ln for ln in self.stderr.splitlines() if ln.startswith("fluxcal")]
        lines += [ln.strip() for ln in self.stdout.splitlines() if "[FAIL]" in ln]
        return " ".join(lines) if lines else self.stderr.strip()


def run_fluxcal(
    args: Sequence[str],
    bench: EmulatedBench | None,
    *,
    timeout_s: float = 120.0,
    kill_when: Callable[[dict[str, Any]], bool] | None = None,
    mark_when: Callable[[], bool] | None = None,
    wait_safe_s: float = SAFE_WAIT_S,
) -> Run:
    """Run ``fluxcal ARGS``, sampling the bench's state; kill it (SIGKILL) when ``kill_when``.

    ``mark_when`` is polled as often; the first time it is true is ``Run.marked_s``. After
    the command has gone, sampling goes on until the coils are safe (or ``wait_safe_s``).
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
    killed = marked = None
    try:
        with _drained(proc) as output:
            while proc.poll() is None:
                state = bench.state() if bench is not None else None
                now = time.monotonic()
                if marked is None and mark_when is not None and mark_when():
                    marked = now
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
    return Run(
        argv, proc.returncode, output.stdout, output.stderr, started, ended, trace, killed, marked
    )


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
            t.join(timeout=30)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


# --- the fault scenarios ----------------------------------------------------------------------

ENERGISED_A = 0.3
"""A coil current above this means a reference field is being held (0.5 A for 50 uT)."""


def energised(state: dict[str, Any]) -> bool:
    """True while some coil carries a reference-step current with its output on."""
    return (
        any(state.get("output_on", []))
        and max(abs(float(c)) for c in state.get("currents_a", [0.0])) > ENERGISED_A
    )


@dataclass(frozen=True)
class FaultCase:
    """One fault, how to provoke it, and what fluxcal must do about it.

    Attributes:
        key: a short identifier (test ids, table rows).
        fault: what happens, in words (the table's first column).
        command: "calibrate" or "monitor".
        bench_faults: ``fluxcal bench --fault`` entries.
        steps: the calibration's steps (connect always runs).
        kill_mid_step: SIGKILL the client while it holds a reference field.
        small_disk_bytes: write the run onto a tmpfs of this size (None: the normal disk).
        exit_codes: the exit codes that are a correct answer.
        message_words: words the error output must contain (the cause and the fix).
        safe_within_s: the bound on the time from the fault to the coils at zero and off.
        fresh_bench_for_restart: the fault stays on the bench (a saturated sensor): the restart
            runs on a new bench, as after the operator fixed it.
        speed: the bench clock, times real time.
    """

    key: str
    fault: str
    command: str = "calibrate"
    bench_faults: tuple[str, ...] = ()
    steps: str = "reference"
    kill_mid_step: bool = False
    small_disk_bytes: int | None = None
    exit_codes: tuple[int, ...] = (3,)
    message_words: tuple[str, ...] = ()
    safe_within_s: float = 15.0
    fresh_bench_for_restart: bool = False
    speed: float = 1.0

    def episode_s(self) -> float:
        """Return how long the first fault's episode lasts, wall seconds (0: not given)."""
        spec = self.bench_faults[0] if self.bench_faults else ""
        return float(spec.rpartition(":")[2]) if ":" in spec else 0.0

    def fault_name(self) -> str | None:
        """Return the first injected fault's name (None for a kill or a full disk)."""
        return self.bench_faults[0].split("@")[0].split(":")[0] if self.bench_faults else None


CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "link-drop",
        "coil serial link dropped for 3 s mid reference step, then back",
        bench_faults=("coil-link-drop@4:3",),
        exit_codes=(0, 3),
        message_words=("link", "Check the cable"),
    ),
    FaultCase(
        "garbage",
        "garbled (non-ASCII) replies from the coil supply mid reference step",
        bench_faults=("coil-garbage@4",),
        message_words=("garbled reply", "baud rate"),
    ),
    FaultCase(
        "partial",
        "replies cut short (no terminator) mid reference step",
        bench_faults=("coil-partial@4",),
        message_words=("partial reply", "terminators"),
        # each cut reply costs a read timeout and a quiet period, axis after axis
        safe_within_s=20.0,
    ),
    FaultCase(
        "late",
        "replies 1.5 s late for 3 s mid reference step",
        bench_faults=("coil-slow@4",),
        exit_codes=(0, 3),  # the driver's retries may outlast the episode
        message_words=("no reply", "within", "Check that the instrument is on"),
    ),
    FaultCase(
        "device-error",
        "a device error (-300) in the supply's error queue",
        bench_faults=("coil-error@4",),
        message_words=("-300", "Device-specific error", "Check the value"),
    ),
    FaultCase(
        "stuck",
        "the coil does not reach its setpoint (output slews at 0.01 A/s for 10 s)",
        bench_faults=("coil-stuck@4:10",),
        message_words=("against the setpoint", "Check the coil wiring"),
    ),
    FaultCase(
        "daq-overflow",
        "DAQ buffer overflow (-200279) mid reference step",
        bench_faults=("daq-overflow@4",),
        message_words=("-200279", "overwritten", "buffer_s"),
    ),
    FaultCase(
        "daq-timeout",
        "DAQ read timeout (-200284): the device stops delivering for 15 s",
        bench_faults=("daq-stall@4:15",),
        message_words=("-200284", "longer timeout_s"),
        safe_within_s=20.0,
    ),
    FaultCase(
        "saturation",
        "sensor saturation during the sweep",
        bench_faults=("sensor-saturation@16",),
        steps="reference,sweep",
        exit_codes=(4,),
        message_words=("no saturation", "saturated", "lower the fields"),
        fresh_bench_for_restart=True,
    ),
    FaultCase(
        "sigkill",
        "calibrate killed (SIGKILL) while it holds a reference field",
        kill_mid_step=True,
        exit_codes=(-9,),
        message_words=("guardian", "ramped to zero and switched off"),
        safe_within_s=5.0,
    ),
    FaultCase(
        "disk-full",
        "the disk holding the session fills up mid reference step (800 kB tmpfs)",
        small_disk_bytes=800_000,
        exit_codes=(2,),
        message_words=("the disk is full", "Free space", "kept"),
    ),
    FaultCase(
        "monitor-overflow",
        "fluxcal monitor: DAQ buffer overflow (-200279)",
        command="monitor",
        bench_faults=("daq-overflow@2",),
        exit_codes=(0,),
        message_words=("-200279", "Continuing"),
    ),
    FaultCase(
        "monitor-timeout",
        "fluxcal monitor: DAQ read timeout (-200284), the device silent for 12 s",
        command="monitor",
        bench_faults=("daq-stall@2:12",),
        exit_codes=(0,),
        message_words=("-200284", "Continuing"),
    ),
)
CASES_BY_KEY = {c.key: c for c in CASES}


@dataclass
class Outcome:
    """What happened in one fault case, and which of fluxcal's promises it broke."""

    case: FaultCase
    exit_code: int | None = None
    message: str = ""
    energised_at_fault: bool = False
    safe_after_s: float | None = None
    session: str = ""
    session_ok: bool = False
    restart_code: int | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def restart_ok(self) -> bool:
        """True when the run after the fault succeeded."""
        return self.restart_code == 0

    @property
    def survived(self) -> bool:
        """True when every promise held."""
        return not self.problems


@contextlib.contextmanager
def small_disk(where: Path, size_bytes: int) -> Iterator[Path | None]:
    """Mount a tmpfs of ``size_bytes`` at ``where`` (root only); yield it, or None if refused."""
    where.mkdir(parents=True, exist_ok=True)
    mounted = (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(where)],
            capture_output=True,
            check=False,
        ).returncode
        == 0
        if hasattr(os, "geteuid") and os.geteuid() == 0
        else False
    )
    try:
        yield where if mounted else None
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(where)], capture_output=True, check=False)


def run_case(case: FaultCase, workdir: Path, *, speed: float | None = None) -> Outcome:
    """Provoke ``case`` against a fresh ``fluxcal bench`` and check every promise."""
    workdir.mkdir(parents=True, exist_ok=True)
    speed = case.speed if speed is None else speed
    procedure = workdir / "procedure.toml"
    procedure.write_text(FAULT_PROCEDURE)
    outcome = Outcome(case)
    bench = EmulatedBench(workdir / "bench", case.bench_faults, speed=speed)
    with contextlib.ExitStack() as stack:
        stack.enter_context(bench)
        out = workdir / "run"
        if case.small_disk_bytes is not None:
            mount = stack.enter_context(small_disk(workdir / "disk", case.small_disk_bytes))
            if mount is None:
                outcome.problems.append("no tmpfs could be mounted here (needs root): not run")
                return outcome
            out = mount / "run"
        if case.command == "calibrate":
            args = ["calibrate", "--bench", str(bench.bench_file), "--procedure", str(procedure)]
            args += ["--steps", case.steps, "--quiet", "--out", str(out)]
        else:
            args = ["monitor", "--bench", str(bench.bench_file), "--seconds", "6"]
        disk_full = None
        if case.small_disk_bytes is not None:

            def disk_full() -> bool:
                return shutil.disk_usage(out.parent).free < 8192

        run = run_fluxcal(
            args,
            bench,
            kill_when=energised if case.kill_mid_step else None,
            mark_when=disk_full,
            timeout_s=180.0,
        )
        outcome.exit_code = run.returncode
        outcome.message = run.message
        _judge_run(case, run, outcome, run.marked_s)
        if case.command == "calibrate":
            _judge_session(out / "session.h5", outcome)
        # the operator restarts once the cause is gone: after the fault's episode
        name, episode_s = case.fault_name(), case.episode_s()
        seen = run.trace.fault_seen_s(name) if name else None
        if seen is not None and episode_s:
            time.sleep(max(0.0, seen + episode_s + 0.5 - time.monotonic()))
        if case.fresh_bench_for_restart:
            bench.stop()
            bench = stack.enter_context(EmulatedBench(workdir / "bench2", speed=speed))
        if case.command == "calibrate":
            again = ["calibrate", "--bench", str(bench.bench_file), "--procedure"]
            again += [str(procedure), "--steps", case.steps, "--quiet"]
            again += ["--out", str(workdir / "restart")]
        else:
            again = ["monitor", "--bench", str(bench.bench_file), "--seconds", "2"]
        restart = run_fluxcal(again, bench, timeout_s=180.0)
        outcome.restart_code = restart.returncode
        if not outcome.restart_ok:
            outcome.problems.append(f"the restart exited {restart.returncode}: {restart.message}")
        final = bench.state()
        if final is None or not is_safe(final):
            outcome.problems.append(f"the coils are not safe after the restart: {final}")
    return outcome


def _judge_run(case: FaultCase, run: Run, outcome: Outcome, disk_full_s: float | None) -> None:
    if run.returncode not in case.exit_codes:
        outcome.problems.append(
            f"exit {run.returncode}, expected {' or '.join(map(str, case.exit_codes))}"
        )
    said = run.stderr + run.stdout
    if run.returncode != 0 or case.command == "monitor":
        missing = [w for w in case.message_words if w not in said]
        if missing:
            outcome.problems.append(f"the message does not say {missing}: {run.message!r}")
    if "Traceback" in said:
        outcome.problems.append("a traceback was printed")
    name = case.fault_name()
    t_fault = (
        run.killed_s
        if case.kill_mid_step
        else disk_full_s
        if case.small_disk_bytes is not None
        else run.trace.fault_seen_s(name)
        if name
        else None
    )
    if t_fault is None:
        if case.command == "calibrate":
            outcome.problems.append("the fault never happened (not seen on the bench)")
        return
    before = [s for s in run.trace.samples if s.wall_s <= t_fault]
    outcome.energised_at_fault = bool(before) and not is_safe(before[-1].state)
    safe_s = run.trace.safe_from_s(t_fault)
    outcome.safe_after_s = None if safe_s is None else max(0.0, safe_s - t_fault)
    went_on = run.returncode == 0 and case.command == "calibrate"
    if outcome.safe_after_s is None:
        outcome.problems.append("the coils were not at zero and off when the run ended")
    elif went_on:
        pass  # the run rode the fault out: the coils went off at its normal end
    elif outcome.safe_after_s > case.safe_within_s:
        outcome.problems.append(
            f"the coils took {outcome.safe_after_s:.1f} s to be safe "
            f"(bound {case.safe_within_s:g} s)"
        )


def _judge_session(path: Path, outcome: Outcome) -> None:
    """The session must open and hold every step it calls complete, whole."""
    from app.procedure.session import read_session

    try:
        data = read_session(path)
    except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
        outcome.session = f"unreadable: {exc}"
        outcome.problems.append(f"the session cannot be read: {exc}")
        return
    parts = [f"{name} {rec.status}" for name, rec in data.steps.items()]
    parts += [f"{key} damaged" for key in data.damaged]
    outcome.session = ", ".join(parts) or "no steps"
    complete = [rec for rec in data.steps.values() if rec.status == "complete"]
    broken = [r.name for r in complete if r.raw_v.shape[1] == 0 or not r.states]
    if "connect" not in data.steps or data.steps["connect"].status != "complete":
        outcome.problems.append("the session lost the connect step completed before the fault")
    elif broken:
        outcome.problems.append(f"complete steps without their samples: {broken}")
    else:
        outcome.session_ok = True
