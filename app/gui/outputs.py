"""Write a run's files (``app.runner.write_outputs``, the CLI's code) in a child process.

``write_outputs`` renders the report's plots with Qt widgets, which must happen on the thread
that owns a QApplication. In the GUI that is the GUI thread, and rendering takes about a second:
long enough to freeze the window. A short-lived child process has its own (offscreen)
QApplication, so the GUI thread stays free and the files are exactly the CLI's.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

OUTPUT_TIMEOUT_S = 300.0


class OutputError(RuntimeError):
    """Writing calibration.json, the report or the firmware files failed."""


def _child(conn: Connection, analysis: Any, out: str) -> None:
    os.environ["QT_QPA_PLATFORM"] = "offscreen"
    try:
        from app.runner import write_outputs

        write_outputs(analysis, Path(out))
    except BaseException as exc:  # noqa: BLE001 - sent back to the parent as text
        conn.send(f"{type(exc).__name__}: {exc}")
    else:
        conn.send("")
    finally:
        conn.close()


def write_outputs_in_child(analysis: Any, out: Path, timeout_s: float = OUTPUT_TIMEOUT_S) -> None:
    """Run ``write_outputs(analysis, out)`` in a child process and wait for it.

    Raises:
        OutputError: the child reported an error, died, or took longer than ``timeout_s``.
    """
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, analysis, str(out)), name="fluxcal-outputs")
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout_s):
            proc.kill()
            raise OutputError(f"writing the run's files into {out} took over {timeout_s:g} s.")
        try:
            message = parent.recv()
        except EOFError:
            message = "the process writing the files ended without a word"
    finally:
        parent.close()
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
    if message:
        raise OutputError(f"writing the run's files into {out} failed: {message}")
    if proc.exitcode not in (0, None):
        raise OutputError(f"the process writing the files into {out} exited with {proc.exitcode}.")
