"""Write a run's files (``app.runner.write_outputs``, the CLI's code) in a child process.

``write_outputs`` renders the report's plots with Qt widgets, which must happen on the thread
that owns a QApplication. In the GUI that is the GUI thread, and rendering takes about a second:
long enough to freeze the window. A short-lived child process (``python -m app.gui.outputs``)
has its own offscreen QApplication, so the GUI thread stays free and the files are exactly the
CLI's. The Analysis goes to the child as a pickle in a private temporary file.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

OUTPUT_TIMEOUT_S = 300.0


class OutputError(RuntimeError):
    """Writing calibration.json, the report or the firmware files failed."""


def write_outputs_in_child(analysis: Any, out: Path, timeout_s: float = OUTPUT_TIMEOUT_S) -> None:
    """Run ``write_outputs(analysis, out)`` in a child Python process and wait for it.

    Raises:
        OutputError: the child failed (its last error line is in the message) or took longer
            than ``timeout_s``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    root = str(Path(__file__).resolve().parents[2])  # the folder that holds the app package
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    fd, name = tempfile.mkstemp(prefix="fluxcal-analysis-", suffix=".pickle")
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(analysis, f, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            done = subprocess.run(
                [sys.executable, "-m", "app.gui.outputs", name, str(out)],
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
    finally:
        Path(name).unlink(missing_ok=True)
    if done.returncode != 0:
        lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit status {done.returncode}"
        raise OutputError(f"writing the run's files into {out} failed: {last}")


def _main(argv: list[str]) -> int:
    """Child side: load the pickled Analysis and write the files (exit 1 on failure)."""
    pickle_path, out = argv
    with open(pickle_path, "rb") as f:
        analysis = pickle.load(f)
    from app.runner import write_outputs

    try:
        write_outputs(analysis, Path(out))
    except Exception as exc:  # noqa: BLE001 - one plain line for the parent
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
