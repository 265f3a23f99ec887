"""Workers that own the instruments and the files, each on its own QThread.

The GUI thread never touches an instrument and never waits on one. ``BenchWorker`` lives on the
bench thread and is the only code that calls the bench's Protocols: it connects, monitors (one
DAQ block per timer tick, so queued commands run between blocks), runs the calibration
``Sequence`` (the same code as ``fluxcal calibrate``) and switches the coils off. Commands arrive
as queued signals; the two that must work while a run blocks the thread, abort and the answer to
an operator prompt, are plain thread-safe method calls (a ``threading.Event``).

Results leave through signals carrying numpy arrays and frozen dataclasses; samples are
coalesced to at most ``SAMPLE_FLUSH_S`` apart so a free-running simulated bench cannot flood the
GUI's event queue, and no sample is ever dropped on the way.

``FileWorker`` runs file jobs (read a calibration, open a session and re-analyse it, write an
export, copy a session, list ports and NI devices) off the GUI thread.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from PySide6.QtCore import QObject, QTimer, Signal, Slot

from app.gui.outputs import OutputError, write_outputs_in_child
from app.gui.viewmodels import exit_code, what_to_check
from app.procedure.analysis import Analysis, gates_failed
from app.procedure.config import Procedure
from app.procedure.events import Event, Log, Progress, Samples, StepFinished, StepStarted
from app.procedure.sequence import EARTH_FIELD_BOUND_T, Sequence
from app.procedure.session import SessionWriter
from instruments.bench import Bench, open_bench, resolve_bench
from instruments.errors import DaqOverflowError, InstrumentError
from instruments.guardian import coil_guardian

Array = npt.NDArray[np.float64]

SAMPLE_FLUSH_S = 0.015
"""Wall seconds between two ``samples`` signals at least (at most ~67 per second): shorter
than a monitoring block, so each block reaches the charts on its own, without waiting."""
PROGRESS_EVERY_S = 0.05
"""Wall seconds between two ``progress`` signals at most."""
MONITOR_BLOCK_S = 0.025
"""Length of one monitoring block, bench seconds: 40 blocks a second, at least as many as the
Live view draws frames, so every frame has new samples (50 ms blocks held it at 20 a second)."""
COIL_STATE_EVERY_S = 0.5
"""Wall seconds between two coil read-backs while monitoring."""


@dataclass(frozen=True)
class ConnectRequest:
    """What to connect: ``bench`` is "sim" or a bench file; speed None = as fast as possible."""

    bench: str = "sim"
    scenario: str | None = None
    speed: float | None = None
    datasheet_sensitivity_v_per_t: float = 3000.0


@dataclass(frozen=True)
class BenchInfo:
    """What the status bar and the Bench tab show about a connected bench."""

    name: str
    simulated: bool
    identity: dict[str, str]
    rate_hz: float
    speed: float | None
    stage_control: bool  # a motorised (or simulated) stage the Compass tab may turn


@dataclass(frozen=True)
class RunRequest:
    procedure: Procedure
    out_dir: Path


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended, and what it wrote."""

    status: str  # complete, aborted, failed
    exit_code: int
    out_dir: Path
    session_path: Path
    calibration: dict[str, Any] | None = None
    calibration_text: str | None = None
    analysis: Analysis | None = None
    error: str | None = None
    hint: str | None = None
    error_type: str | None = None
    coils_safe: bool = True


@dataclass
class _Pending:
    t: list[Array] = field(default_factory=list)
    v: list[Array] = field(default_factory=list)
    b: list[Array] = field(default_factory=list)

    def add(self, t: Array, v: Array, b: Array) -> None:
        self.t.append(t)
        self.v.append(v)
        self.b.append(b)

    def take(self) -> tuple[Array, Array, Array] | None:
        if not self.t:
            return None
        out = (
            np.concatenate(self.t),
            np.concatenate(self.v, axis=1),
            np.concatenate(self.b, axis=1),
        )
        self.t, self.v, self.b = [], [], []
        return out


class BenchWorker(QObject):
    """Own one bench on the bench thread; see the module docstring."""

    connected = Signal(object)  # BenchInfo
    disconnected = Signal()
    connect_failed = Signal(str, str, int)  # what happened, what to check, exit code
    samples = Signal(object, object, object)  # t_s (N,), raw_v (3, N), field_t (3, N)
    step_started = Signal(str, int, int)
    progress = Signal(str, float, float, float)  # step, step fraction, overall, time left s
    step_finished = Signal(str, str)
    log = Signal(str, str)  # level, message
    run_started = Signal(object)  # RunRequest
    run_finished = Signal(object)  # RunOutcome
    prompt = Signal(str)  # the operator must do this and confirm
    prompt_closed = Signal()
    coil_state = Signal(object, object)  # currents_a (3,), outputs on (3 bools)
    stage = Signal(float, str)  # angle_deg, site
    fault = Signal(str, str)  # an instrument fault outside a run: what happened, what to check
    shut_down = Signal()

    def __init__(self) -> None:
        super().__init__()
        self._bench: Bench | None = None
        self._request: ConnectRequest | None = None
        self._abort = threading.Event()
        self._prompt_done = threading.Event()
        self._prompt_answer = False
        self._running = threading.Event()
        self._monitoring = True
        self._daq_started = False
        self._pending = _Pending()
        self._last_flush = 0.0
        self._last_progress = 0.0
        self._progress_pending: Progress | None = None
        self._last_coil_state = -math.inf
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._monitor_tick)

    # ------------------------------------------------------------- thread-safe calls
    def request_abort(self) -> None:
        """Ask a running sequence to stop at its next block (callable from any thread)."""
        self._abort.set()
        self._prompt_answer = False
        self._prompt_done.set()

    def answer_prompt(self, confirmed: bool) -> None:
        """Answer the pending operator prompt (callable from any thread)."""
        self._prompt_answer = bool(confirmed)
        self._prompt_done.set()

    @property
    def bench(self) -> Bench | None:
        """Return the open bench, for tests and diagnostics: its methods belong to the bench
        thread (the simulated bench alone is safe to read from another thread)."""
        return self._bench

    @property
    def running(self) -> bool:
        """True while a calibration runs."""
        return self._running.is_set()

    # ------------------------------------------------------------------ slots (bench thread)
    @Slot(object)
    def connect_bench(self, request: ConnectRequest) -> None:
        """Open the bench of ``request`` (closing any open one first)."""
        if self._running.is_set():
            return
        self._close_bench()
        try:
            config = resolve_bench(request.bench)
            bench = open_bench(
                config, scenario=request.scenario, speed=request.speed, prompt=self._ask
            )
        except Exception as exc:  # noqa: BLE001 - every failure must reach the operator
            self.connect_failed.emit(
                _plain(exc), what_to_check(exc), exit_code("failed", exc, False)
            )
            return
        self._bench = bench
        self._request = request
        meta = bench.meta()
        info = BenchInfo(
            name=config.name,
            simulated=config.simulated,
            identity={k: str(v) for k, v in meta.get("identity", {}).items()},
            rate_hz=float(config.daq.rate_hz),
            speed=request.speed,
            stage_control=config.turntable.driver in ("sim", "bench"),
        )
        self.log.emit("info", f"connected: {config.name}")
        for role, ident in info.identity.items():
            self.log.emit("info", f"  {role}: {ident}")
        self.connected.emit(info)
        self._emit_coil_state()
        self._emit_stage()
        self._schedule(0)

    @Slot()
    def disconnect_bench(self) -> None:
        """Switch the coils off and close the bench."""
        if self._running.is_set():
            return
        if self._close_bench():
            self.log.emit("info", "disconnected; coils ramped to zero and switched off")
        self.disconnected.emit()

    @Slot(bool)
    def set_monitoring(self, on: bool) -> None:
        """Acquire continuously between runs (for the Live and Compass tabs) or not."""
        self._monitoring = bool(on)
        if on:
            self._schedule(0)
        else:
            self._stop_daq()

    @Slot()
    def coils_off(self) -> None:
        """Ramp the coils to zero and switch them off (after the run, if one is running)."""
        if self._bench is None:
            self.log.emit("warning", "coils off: no bench is connected")
            return
        try:
            self._bench.coil.safe_off()
            self.log.emit("info", "coils ramped to zero and switched off")
        except InstrumentError as exc:
            self.log.emit("error", f"COILS MAY BE ON: switching them off failed: {exc}")
            self.fault.emit(
                f"Switching the coils off failed: {_plain(exc)}",
                "Switch the coil supply's outputs off at its front panel. " + what_to_check(exc),
            )
        self._emit_coil_state()

    @Slot(float)
    def set_stage(self, angle_deg: float) -> None:
        """Turn the (simulated or motorised) stage to ``angle_deg`` in the Earth's field."""
        if self._bench is None or self._running.is_set():
            return
        try:
            self._bench.turntable.set_orientation(float(angle_deg), site="earth", mount="upright")
        except InstrumentError as exc:
            self._fault("turning the stage", exc)
            return
        self._emit_stage()

    @Slot(object)
    def start_run(self, request: RunRequest) -> None:
        """Run the calibration ``request`` on the connected bench (blocks this thread)."""
        if self._bench is None:
            self.log.emit("error", "start: connect a bench first")
            return
        if self._running.is_set():
            return
        self._running.set()
        self._abort.clear()
        self._stop_daq()
        self.run_started.emit(request)
        try:
            outcome = self._run(self._bench, request)
        finally:
            self._running.clear()
        self.run_finished.emit(outcome)
        self._schedule(0)

    @Slot()
    def shutdown(self) -> None:
        """Make everything safe and close it; emits ``shut_down`` when done."""
        self._timer.stop()
        self._close_bench()
        self.shut_down.emit()

    # ------------------------------------------------------------------------- the run
    def _run(self, bench: Bench, request: RunRequest) -> RunOutcome:
        out = Path(request.out_dir)
        session_path = out / "session.h5"
        from app.runner import session_meta

        error: BaseException | None = None
        status = "failed"
        calibration = None
        analysis = None
        text = None
        sequence_safe = True
        try:
            out.mkdir(parents=True, exist_ok=True)
            meta = session_meta(request.procedure, bench.meta())
            # as fluxcal calibrate: a guardian process switches the coils off should this
            # process die in the middle of the run (a real coil supply only)
            with (
                coil_guardian(bench.config, out / "guardian.log"),
                SessionWriter(session_path, meta) as session,
            ):
                result = Sequence(
                    bench, request.procedure, session, on_event=self._on_event, abort=self._abort
                ).run()
            status, error = result.status, result.error
            sequence_safe = result.coils_safe
            analysis = result.analysis
            calibration = result.calibration
            if status == "complete" and session.error is not None:
                # the run was whole, but the session file could not be finished
                status, error = "failed", session.error
        except Exception as exc:  # noqa: BLE001 - reported to the operator below
            error = exc
        finally:
            self._flush(force=True)
        coils_safe = self._make_safe(bench) and sequence_safe
        if analysis is not None and status == "complete":
            try:
                self.log.emit("info", f"writing calibration.json, report.html, firmware/ to {out}")
                write_outputs_in_child(session_path, out)
                text = (out / "calibration.json").read_text()
            except (OutputError, OSError) as exc:  # the run's data are safe in the session
                status, error = "failed", exc
        if error is not None and status != "aborted":
            self.log.emit("error", f"run failed: {_plain(error)}")
            if not isinstance(error, InstrumentError):
                self.log.emit("error", "".join(traceback.format_exception(error)).rstrip())
        elif status == "aborted":
            self.log.emit("warning", f"aborted; coils at zero; session kept in {session_path}")
        failed = gates_failed(calibration) if calibration is not None else []
        return RunOutcome(
            status=status,
            exit_code=exit_code(status, error if status != "aborted" else None, bool(failed)),
            out_dir=out,
            session_path=session_path,
            calibration=calibration,
            calibration_text=text,
            analysis=analysis,
            error=None if error is None else _plain(error),
            hint=None if error is None else what_to_check(error),
            error_type=None if error is None else type(error).__name__,
            coils_safe=coils_safe,
        )

    def _make_safe(self, bench: Bench) -> bool:
        """Switch the coils off once more (the sequence already did in ``finally``)."""
        try:
            bench.coil.safe_off()
            on = bench.coil.output_on()
            currents = np.asarray(bench.coil.read_currents(), dtype=np.float64)
        except InstrumentError as exc:
            self.log.emit("error", f"COILS MAY BE ON: safe_off after the run failed: {exc}")
            return False
        self.coil_state.emit(currents, tuple(on))
        return not any(on)

    def _on_event(self, event: Event) -> None:
        """Turn a sequence event into signals (called on this thread, inside the run)."""
        if isinstance(event, Samples):
            block = event.block
            self._pending.add(block.times_s(), block.data_v, event.field_t)
            self._flush()
        elif isinstance(event, Progress):
            self._progress_pending = event
            now = time.monotonic()
            if now - self._last_progress >= PROGRESS_EVERY_S:
                self._emit_progress()
        elif isinstance(event, StepStarted):
            self._flush(force=True)
            self.step_started.emit(event.step, event.index, event.total)
        elif isinstance(event, StepFinished):
            self._flush(force=True)
            self._emit_progress()
            self.step_finished.emit(event.step, event.status)
        elif isinstance(event, Log):
            self.log.emit(event.level, event.message)

    def _emit_progress(self) -> None:
        p = self._progress_pending
        if p is None:
            return
        self._progress_pending = None
        self._last_progress = time.monotonic()
        self.progress.emit(p.step, p.step_fraction, p.overall_fraction, p.time_left_s)

    def _flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_flush < SAMPLE_FLUSH_S:
            return
        self._last_flush = now
        chunk = self._pending.take()
        if chunk is not None:
            self.samples.emit(*chunk)

    # ------------------------------------------------------------------ operator prompt
    def _ask(self, message: str) -> bool:
        """Show ``message`` to the operator and block this thread until it is answered."""
        self._prompt_done.clear()
        self._prompt_answer = False
        self.prompt.emit(message)
        self.log.emit("info", f"operator: {message}")
        try:
            while not self._prompt_done.wait(0.05):
                if self._abort.is_set():
                    return False
            return self._prompt_answer and not self._abort.is_set()
        finally:
            self.prompt_closed.emit()

    # ------------------------------------------------------------------------ monitoring
    def _schedule(self, delay_ms: int) -> None:
        if self._bench is not None and self._monitoring and not self._running.is_set():
            self._timer.start(max(0, int(delay_ms)))

    def _monitor_tick(self) -> None:
        bench = self._bench
        if bench is None or not self._monitoring or self._running.is_set():
            return
        t0 = time.monotonic()
        try:
            if not self._daq_started:
                self._start_daq(bench)
            block = bench.daq.read()
        except DaqOverflowError as exc:
            self.log.emit("warning", f"live view: {exc}")
            self._schedule(0)
            return
        except InstrumentError as exc:
            self._fault("monitoring", exc)
            return
        self._pending.add(block.times_s(), block.data_v, np.zeros_like(block.data_v))
        self._flush()
        if t0 - self._last_coil_state >= COIL_STATE_EVERY_S:
            self._emit_coil_state()
        # a free-running simulated clock would race ahead: pace the live view at real time
        clock = bench.clock
        delay_s = 0.0
        if getattr(clock, "free_running", False):
            delay_s = block.n / block.rate_hz - (time.monotonic() - t0)
        self._schedule(round(delay_s * 1e3))

    def _start_daq(self, bench: Bench) -> None:
        d = bench.config.daq
        sens = 3000.0 if self._request is None else self._request.datasheet_sensitivity_v_per_t
        bench.daq.configure(
            rate_hz=d.rate_hz,
            range_v=d.range_v,
            expected_max_v=1.5 * sens * EARTH_FIELD_BOUND_T,
            terminal=d.terminal,
            block_size=max(1, round(d.rate_hz * MONITOR_BLOCK_S)),
        )
        bench.daq.start()
        self._daq_started = True

    def _stop_daq(self) -> None:
        self._timer.stop()
        self._flush(force=True)
        if self._bench is not None and self._daq_started:
            with contextlib.suppress(InstrumentError):
                self._bench.daq.stop()
        self._daq_started = False

    def _emit_coil_state(self) -> None:
        if self._bench is None:
            return
        self._last_coil_state = time.monotonic()
        try:
            currents = np.asarray(self._bench.coil.read_currents(), dtype=np.float64)
            on = tuple(bool(x) for x in self._bench.coil.output_on())
        except InstrumentError as exc:
            self.log.emit("warning", f"coil read-back failed: {exc}")
            return
        self.coil_state.emit(currents, on)

    def _emit_stage(self) -> None:
        if self._bench is None:
            return
        try:
            angle, site, _ = self._bench.turntable.orientation()
        except (InstrumentError, NotImplementedError):
            return
        self.stage.emit(float(angle), str(site))

    def _fault(self, doing: str, exc: InstrumentError) -> None:
        """Stop monitoring, make the coils safe, then tell the operator."""
        self._stop_daq()
        self._monitoring = False
        if self._bench is not None:
            try:
                self._bench.coil.safe_off()
            except InstrumentError as off_exc:
                self.log.emit("error", f"COILS MAY BE ON: {off_exc}")
        self.log.emit("error", f"{doing}: {exc}")
        self._emit_coil_state()
        self.fault.emit(f"An instrument fault stopped {doing}: {_plain(exc)}", what_to_check(exc))

    def _close_bench(self) -> bool:
        self._stop_daq()
        bench, self._bench = self._bench, None
        if bench is None:
            return False
        bench.close()
        return True


def _plain(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text[0].upper() + text[1:] if text else text


# ----------------------------------------------------------------------------- file jobs


@dataclass(frozen=True)
class Job:
    """A function to run on the file thread; ``token`` says what the result is for."""

    token: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()


class FileWorker(QObject):
    """Run file jobs off the GUI thread, one at a time, in order."""

    done = Signal(str, object)  # token, result
    failed = Signal(str, str, str)  # token, what happened, what to check

    @Slot(object)
    def run_job(self, job: Job) -> None:
        """Run ``job`` and emit ``done`` or ``failed``."""
        try:
            result = job.fn(*job.args)
        except Exception as exc:  # noqa: BLE001 - reported to the operator
            self.failed.emit(job.token, _plain(exc), what_to_check(exc))
            return
        self.done.emit(job.token, result)


# the jobs themselves: plain functions, testable without Qt


@dataclass(frozen=True)
class LoadedSession:
    path: Path
    calibration: dict[str, Any] | None
    calibration_text: str | None
    analysis: Analysis | None
    steps: dict[str, str]  # step -> status
    note: str


def load_session_job(path: Path) -> LoadedSession:
    """Read a session file and re-analyse its completed steps (as ``fluxcal analyze``)."""
    import json

    from app.procedure.analysis import analyze_records
    from app.procedure.config import parse_procedure
    from app.procedure.session import read_session

    data = read_session(path)
    steps = {name: rec.status for name, rec in data.steps.items()}
    proc = parse_procedure(data.meta.get("procedure_json", {}) or {}, f"{path} (procedure)")
    complete = {k: v for k, v in data.steps.items() if v.status == "complete"}
    analysis = None
    note = ""
    if "reference" in complete:
        meta = {
            "bench": data.meta.get("bench_json", {}),
            "identity": data.meta.get("identity_json", {}),
        }
        analysis = analyze_records(complete, proc, meta)
    else:
        note = "the session holds no completed reference step, so there is no calibration"
    calibration = data.results
    if calibration is None and analysis is not None:
        calibration = analysis.calibration
        note = "recomputed from the session (the run did not finish its analysis)"
    text = None if calibration is None else json.dumps(calibration, indent=2) + "\n"
    return LoadedSession(Path(path), calibration, text, analysis, steps, note)


def load_calibration_job(path: Path) -> tuple[dict[str, Any], str]:
    """Load and check a calibration.json; return (dict, exact text)."""
    from app.exporting import load_calibration

    return load_calibration(Path(path))


def write_text_job(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (creating its folder); return the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def copy_file_job(src: Path, dst: Path) -> Path:
    """Copy ``src`` to ``dst``; return ``dst``."""
    if Path(src).resolve() == Path(dst).resolve():
        return Path(dst)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return Path(dst)


@dataclass(frozen=True)
class HardwareScan:
    serial_ports: list[str]
    ni_devices: list[str]
    ni_message: str


def scan_hardware_job() -> HardwareScan:
    """List serial ports and NI-DAQmx devices; say plainly when the NI driver is missing."""
    ports: list[str] = []
    try:
        from serial.tools import list_ports

        for p in sorted(list_ports.comports(), key=lambda p: p.device):
            desc = f" - {p.description}" if p.description and p.description != "n/a" else ""
            ports.append(f"{p.device}{desc}")
    except Exception as exc:  # noqa: BLE001 - a listing is informative only
        ports = [f"(could not list serial ports: {exc})"]
    devices: list[str] = []
    message = ""
    try:
        import nidaqmx.system

        for dev in nidaqmx.system.System.local().devices:
            devices.append(f"{dev.name} - {dev.product_type}")
        message = f"{len(devices)} NI device(s) found" if devices else "no NI device found"
    except Exception as exc:  # noqa: BLE001 - the driver is missing on most machines
        name = type(exc).__name__
        if "NotFound" in name or isinstance(exc, OSError | ImportError):
            message = (
                "The NI-DAQmx driver is not installed on this computer, so no NI device can be "
                "listed. Install NI-DAQmx to use an NI DAQ; the simulated bench needs no driver."
            )
        else:
            message = f"NI-DAQmx could not list devices: {_plain(exc)}"
    return HardwareScan(ports, devices, message)
