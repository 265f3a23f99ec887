"""What the CLI commands do, headless: calibrate, analyze, export, monitor.

The GUI runs the same ``Sequence`` and writes the same files through ``write_outputs``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from app.procedure.analysis import Analysis, analyze_records, gates_failed
from app.procedure.config import Procedure, load_procedure
from app.procedure.events import Event, Log, Progress, StepFinished, StepStarted
from app.procedure.sequence import RunResult, Sequence
from app.procedure.session import SessionWriter, read_session
from app.version import software_version
from instruments.bench import open_bench, resolve_bench
from instruments.errors import ConfigError, DaqOverflowError, DaqTimeoutError, OperatorAbort
from instruments.guardian import coil_guardian

EXIT_OK, EXIT_USAGE, EXIT_INSTRUMENT, EXIT_GATE, EXIT_ABORTED = 0, 2, 3, 4, 130


def session_meta(procedure: Procedure, bench_meta: dict[str, Any]) -> dict[str, Any]:
    """Return the top-level attributes of a session file."""
    meta = {
        "software_version": software_version(),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "sensor_id": procedure.sensor_id,
        "procedure_json": procedure.to_dict(),
        "bench_json": bench_meta.get("bench", {}),
        "identity_json": bench_meta.get("identity", {}),
    }
    if "scenario" in bench_meta:
        meta["scenario_json"] = bench_meta["scenario"]
    return meta


class ConsolePrinter:
    """Print a sequence's events to a terminal."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self._last = -1.0

    def __call__(self, event: Event) -> None:
        if self.quiet:
            # an error (above all a failed safe_off) is never kept from the operator
            if isinstance(event, Log) and event.level == "error":
                print(f"  error: {event.message}", file=sys.stderr, flush=True)
            return
        if isinstance(event, StepStarted):
            print(f"[{event.index + 1}/{event.total}] {event.step}", flush=True)
        elif isinstance(event, Log):
            print(f"  {event.level}: {event.message}", flush=True)
        elif isinstance(event, Progress):
            pct = round(event.overall_fraction * 100)
            if pct >= self._last + 10:
                left = (
                    ""
                    if event.time_left_s != event.time_left_s
                    else f", {event.time_left_s:.0f} s left"
                )
                print(f"  {pct:3d} % done{left}", flush=True)
                self._last = pct
        elif isinstance(event, StepFinished) and event.status != "complete":
            print(f"  {event.step}: {event.status}", flush=True)


@contextlib.contextmanager
def abort_on_signals(abort: threading.Event) -> Iterator[None]:
    """Turn SIGINT and SIGTERM into an orderly abort (coils to zero, session kept)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        abort.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def console_prompt(message: str) -> bool:
    """Ask the operator on the terminal; Enter confirms, 'q' declines."""
    if not sys.stdin or not sys.stdin.isatty():
        raise OperatorAbort(
            f"the bench needs the operator ({message}) but there is no terminal; "
            'use a motorised turntable (driver "bench" or "sim") for unattended runs.'
        )
    print(f"\n>>> {message}, then press Enter (q to abort) ", end="", flush=True)
    return input().strip().lower() != "q"


def calibrate(
    *,
    bench: str,
    scenario: str | None,
    procedure: str | None,
    steps: str | None,
    out: Path,
    speed: float | None,
    method: str | None = None,
    quiet: bool = False,
    resume: str | None = None,
) -> int:
    """Run the calibration on a bench and write calibration.json, session.h5, the report and
    the firmware exports into ``out``; return the exit code.

    ``resume``: the session of an interrupted run; its complete steps are kept and its
    procedure is used (validated as a file's, and checked against this bench's limits).
    """
    reuse: dict[str, Any] = {}
    if resume is not None:
        proc, reuse = _resumable(Path(resume), out, procedure, steps, method)
    else:
        proc = load_procedure(procedure)
    if steps:
        proc = proc.with_steps([s.strip() for s in steps.split(",") if s.strip()])
    if method:
        proc = proc.with_method(method)
    proc.validate()  # the choices of --steps and --method, before anything moves
    config = resolve_bench(bench)
    out.mkdir(parents=True, exist_ok=True)
    abort = threading.Event()
    printer = ConsolePrinter(quiet)
    # the guardian switches the coils off should this process die without its finally blocks
    with (
        coil_guardian(config, out / "guardian.log") as guard,
        open_bench(
            config,
            scenario=scenario,
            speed=speed,
            prompt=console_prompt,
            on_daq_session=guard.daq_session,
        ) as b,
    ):
        with SessionWriter(out / "session.h5", session_meta(proc, b.meta())) as session:
            with abort_on_signals(abort):
                result = Sequence(
                    b, proc, session, on_event=printer, abort=abort, reuse=reuse
                ).run()
    if result.status == "aborted":
        coils = "coils at zero" if result.coils_safe else COILS_MAYBE_ON
        print(
            f"fluxcal calibrate: aborted; {coils}; session kept in {out / 'session.h5'}.",
            file=sys.stderr,
        )
        return EXIT_ABORTED
    if result.error is not None:
        _explain_failure(result, session)
        raise result.error
    if session.error is not None:
        raise session.error  # the run was whole, but the file could not be finished
    assert result.analysis is not None
    write_outputs(result.analysis, out)
    code = _summarise(result.analysis.calibration, out)
    if not result.coils_safe:
        print(f"fluxcal calibrate: {COILS_MAYBE_ON}.", file=sys.stderr)
        return EXIT_INSTRUMENT
    return code


def _resumable(
    session: Path, out: Path, procedure: str | None, steps: str | None, method: str | None
) -> tuple[Procedure, dict[str, Any]]:
    """Return the procedure and the complete steps of an interrupted run's session."""
    from app.procedure.config import parse_procedure

    if procedure or steps or method:
        raise ConfigError(
            "--resume runs the interrupted session's own procedure; drop --procedure, --steps "
            "and --method (or start a new run without --resume)."
        )
    target = out / "session.h5"
    if target.exists() and target.resolve() == session.resolve():
        raise ConfigError(
            f"--out {out} holds the session being resumed; give a new folder for the new run."
        )
    data = read_session(session)
    proc = parse_procedure(data.meta.get("procedure_json", {}), f"{session} (procedure)")
    kept = {k: v for k, v in data.steps.items() if v.status == "complete" and k != "connect"}
    kept = {k: v for k, v in kept.items() if k in proc.enabled_steps()}
    print(
        f"resuming {session}: keeping {', '.join(kept) or 'no step'}; "
        f"measuring {', '.join(s for s in proc.enabled_steps() if s not in kept)}",
        flush=True,
    )
    return proc, kept


COILS_MAYBE_ON = (
    "THE COILS MAY STILL BE ON: switch the supply's outputs off by hand and check its link"
)


def _explain_failure(result: RunResult, session: SessionWriter) -> None:
    """Say on stderr where a failed run stopped, whether the coils are safe, what was kept."""
    stopped = [name for name, rec in result.records.items() if rec.status != "complete"]
    where = f" in the {stopped[-1]} step" if stopped else ""
    if not result.records:
        where, done = " before the first step", "the coils were not driven"
    else:
        done = "the coils were ramped to zero and switched off"
    coils = done if result.coils_safe else COILS_MAYBE_ON
    kept = ", ".join(session.completed_steps) or "none"
    again = "run the same command again"
    if set(session.completed_steps) - {"connect"}:
        again += f" (or add --resume {session.path} and a new --out to keep them)"
    print(
        f"fluxcal calibrate: stopped{where}; {coils}; the completed steps ({kept}) are kept in "
        f"{session.path}. Fix the cause below, then {again}.",
        file=sys.stderr,
    )


def analyze(
    session: str | None, csvs: dict[str, str | None], procedure: str | None, out: Path
) -> int:
    """Recompute the calibration offline from a session file or CSV files."""
    out.mkdir(parents=True, exist_ok=True)
    if session:
        data = read_session(session)
        for key, why in data.damaged.items():
            print(
                f"fluxcal analyze: step {key} of {session} could not be read ({why}); it was "
                "cut short when the run died, and is left out.",
                file=sys.stderr,
            )
        proc_dict = data.meta.get("procedure_json", {})
        from app.procedure.config import parse_procedure

        proc = (
            parse_procedure(proc_dict, f"{session} (procedure)")
            if procedure is None
            else load_procedure(procedure)
        )
        meta = {
            "bench": data.meta.get("bench_json", {}),
            "identity": data.meta.get("identity_json", {}),
        }
        complete = {k: v for k, v in data.steps.items() if v.status == "complete"}
        if not complete:
            raise ConfigError(f"{session} holds no completed step to analyse.")
        analysis = analyze_records(complete, proc, meta)
    else:
        from app.procedure.csvinput import records_from_csv

        proc = load_procedure(procedure)
        records = records_from_csv(csvs)
        analysis = analyze_records(records, proc, {"bench": {"name": "CSV data"}})
    write_outputs(analysis, out)
    return _summarise(analysis.calibration, out)


def write_outputs(analysis: Analysis, out: Path) -> None:
    """Write calibration.json, report.html and firmware/ (C header, JSON, CSV) into ``out``."""
    calibration = analysis.calibration
    text = json.dumps(calibration, indent=2) + "\n"
    (out / "calibration.json").write_text(text)  # the header carries the hash of these bytes
    fw = out / "firmware"
    fw.mkdir(exist_ok=True)
    from app.exporting import export_text

    for fmt, name in (
        ("c", "fluxcal_calibration.h"),
        ("json", "calibration.json"),
        ("csv", "calibration.csv"),
    ):
        (fw / name).write_text(export_text(calibration, fmt, None, text))
    (fw / "fluxcal_calibration_q31.h").write_text(export_text(calibration, "c", "q31", text))
    from app.report import write_report

    write_report(calibration, analysis.figures, out / "report.html")


def export(calibration_path: Path, fmt: str, fixed_point: str | None, out: Path) -> int:
    """Export one calibration.json in one firmware format."""
    from app.exporting import export_text, load_calibration

    calibration, text = load_calibration(calibration_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(export_text(calibration, fmt, fixed_point, text))
    print(f"wrote {out}")
    return EXIT_OK


MONITOR_FAULTS_IN_A_ROW = 3
"""DAQ overflows or timeouts in a row after which ``monitor`` gives up (exit 3)."""


def monitor(
    bench: str,
    scenario: str | None,
    speed: float | None,
    calibration_path: str | None,
    seconds: float,
    rate_hz: float,
) -> int:
    """Print the live field, |B| and heading, one line per update."""
    from app.exporting import load_calibration
    from app.live import LiveField

    cal = load_calibration(Path(calibration_path))[0] if calibration_path else None
    config = resolve_bench(bench)
    # a live view of a simulated bench is only useful in real time
    with (
        coil_guardian(config) as guard,
        open_bench(
            config,
            scenario=scenario,
            speed=1.0 if speed is None and config.simulated else speed,
            prompt=console_prompt,
            on_daq_session=guard.daq_session,
        ) as b,
    ):
        live = LiveField(cal)
        if config.turntable.driver == "sim":
            # the virtual sensor starts inside the shielded coil; monitor it in the Earth's field
            b.turntable.set_orientation(0.0, site="earth", mount="upright")
        b.daq.configure(
            rate_hz=config.daq.rate_hz,
            range_v=config.daq.range_v,
            expected_max_v=0.3,
            terminal=config.daq.terminal,
            block_size=max(1, round(config.daq.rate_hz / rate_hz)),
        )
        b.daq.start()
        abort = threading.Event()
        t_end = None
        try:
            with abort_on_signals(abort):
                faults = 0
                while not abort.is_set():
                    try:
                        block = b.daq.read()
                    except (DaqOverflowError, DaqTimeoutError) as exc:
                        # a live view loses a moment and goes on; a DAQ that keeps failing
                        # (or that stopped acquiring) ends it as an instrument fault
                        faults += 1
                        if faults >= MONITOR_FAULTS_IN_A_ROW:
                            raise
                        print(f"fluxcal monitor: {exc} Continuing.", file=sys.stderr, flush=True)
                        continue
                    faults = 0
                    t_end = t_end or block.t0_s + seconds
                    print(live.format_line(block), flush=True)
                    if block.t0_s >= t_end:
                        break
        finally:
            b.daq.stop()
    return EXIT_OK


def _summarise(calibration: dict[str, Any], out: Path) -> int:
    a = np.asarray(calibration["transfer_matrix_t_per_v"])
    print("transfer matrix A (T/V), B = A (V - offset):")
    for row in a:
        print("   " + "  ".join(f"{x:+.6e}" for x in row))
    angles = calibration.get("axis_angles_deg", {})
    if angles:
        print("axis angles: " + ", ".join(f"{k} = {v:.4f} deg" for k, v in angles.items()))
    failed = gates_failed(calibration)
    for g in calibration.get("gates", []):
        mark = "pass" if g["passed"] else "FAIL"
        print(f"  [{mark}] {g['name']}: {g['reason']}")
    print(f"wrote {out / 'calibration.json'}, session.h5, report.html, firmware/")
    return EXIT_GATE if failed else EXIT_OK
