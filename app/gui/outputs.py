"""Write a run's files (``app.runner.write_outputs``, the CLI's code) in a child process.

``write_outputs`` renders the report's plots with Qt widgets, which must happen on the thread
that owns a QApplication. In the GUI that is the GUI thread, and rendering takes about a second:
long enough to freeze the window. A short-lived child process (``python -m app.gui.outputs``)
has its own offscreen QApplication, so the GUI thread stays free. The child gets only the
run's session file and analyses it exactly as ``fluxcal analyze SESSION.h5`` does (the tests
show that this gives the run's own numbers), so nothing but HDF5 and JSON crosses over.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

OUTPUT_TIMEOUT_S = 300.0


class OutputError(RuntimeError):
    """Writing calibration.json, the report or the firmware files failed."""


def write_outputs_in_child(
    session_path: Path, out: Path, timeout_s: float = OUTPUT_TIMEOUT_S
) -> None:
    """Analyse ``session_path`` and write its files into ``out`` in a child process.

    Raises:
        OutputError: the child failed (its last error line is in the message) or took longer
            than ``timeout_s``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root = str(Path(__file__).resolve().parents[2])  # the folder that holds the app package
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    try:
        done = subprocess.run(
            [sys.executable, "-m", "app.gui.outputs", str(session_path), str(out)],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise OutputError(
            f"writing the run's files into {out} took over {timeout_s:g} s."
        ) from None
    if done.returncode != 0:
        lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit status {done.returncode}"
        raise OutputError(f"writing the run's files into {out} failed: {last}")


def _main(argv: list[str]) -> int:
    """Child side: analyse the session and write the files (exit 1 on failure)."""
    session, out = argv
    from app.procedure.analysis import analyze_records
    from app.procedure.config import parse_procedure
    from app.procedure.session import read_session
    from app.runner import write_outputs

    try:
        data = read_session(session)
        proc = parse_procedure(data.meta.get("procedure_json", {}), f"{session} (procedure)")
        meta = {
            "bench": data.meta.get("bench_json", {}),
            "identity": data.meta.get("identity_json", {}),
        }
        complete = {k: v for k, v in data.steps.items() if v.status == "complete"}
        analysis = analyze_records(complete, proc, meta)
        if data.results and "created" in data.results:
            analysis.calibration["created"] = data.results["created"]  # the run's own files
        write_outputs(analysis, Path(out))
    except Exception as exc:  # noqa: BLE001 - one plain line for the parent
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
