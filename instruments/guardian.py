"""A watchdog process that switches the coils off if the process driving them dies.

``safe_off`` runs in ``finally`` on every abort, error and exit, but nothing runs in a process
killed with SIGKILL (or by the kernel's OOM killer, or a crash in a C library): its coils stay
energised at whatever field they held. The guardian closes that gap. ``coil_guardian(config)``
starts ``python -m instruments.guardian`` beside the process that opens the bench; it gets the
bench file's coil section on a pipe and then waits for that pipe to end:

- the parent says ``done`` and closes the pipe: it made the coils safe itself; the guardian
  exits without touching anything;
- the pipe ends without ``done``: the parent is gone (the kernel closes a dead process's pipes at
  once), so the guardian opens the coil supply's links itself and runs ``safe_off`` (ramp to
  zero at the slew limit, outputs off, retrying a link that comes back), then exits.

It runs in its own session, so a Ctrl+C meant for the parent (an orderly abort) does not stop
it, and it never opens a link while the parent lives (serial ports are exclusive). The
simulated bench needs no guardian: its coils die with the process. No shell: the child is this
module run by the same interpreter, and its input is JSON checked by ``parse_bench``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from instruments.benchfile import BenchConfig, parse_bench
from instruments.errors import ConfigError, InstrumentError

DONE = "done"
STOP_TIMEOUT_S = 10.0
"""How long the parent waits for an idle guardian to exit after ``done``."""


def make_coils_safe(config: BenchConfig) -> None:
    """Open the bench's coil supply and run ``safe_off`` on it (raises InstrumentError)."""
    from instruments.drivers.scpi import open_link

    c = config.coil
    if c.driver == "sim":
        return
    links = []
    try:
        for url in c.links:
            links.append(open_link(url, baudrate=c.baudrate, timeout_s=c.timeout_s))
        options: dict[str, Any] = dict(
            max_current_a=c.max_current_a,
            max_slew_a_per_s=c.max_slew_a_per_s,
            readback_tolerance_a=c.readback_tolerance_a,
            configure=False,  # safe_off reads what it needs; change nothing else
        )
        if c.driver == "kepco-bop":
            from instruments.drivers.kepco import KepcoBopSupply

            coil: Any = KepcoBopSupply(links, **options)
        else:
            from instruments.drivers.triaxis import TriaxisSupply

            coil = TriaxisSupply(links[0], **options)
        links = []  # the supply owns them now
        try:
            coil.safe_off()
        finally:
            coil.close()
    finally:
        for link in links:
            with contextlib.suppress(Exception):
                link.close()


def run_guardian(stdin: TextIO, log: TextIO) -> int:
    """Serve as the guardian: read the bench from ``stdin``, wait for its end; return the code."""
    try:
        header = json.loads(stdin.readline())
        config = parse_bench(header["bench"], "guardian input")
        log_path = Path(header["log"]) if header.get("log") else None
    except (ValueError, KeyError, TypeError) as exc:
        print(f"fluxcal guardian: bad input ({exc}); not guarding.", file=log, flush=True)
        return 2
    # import the drivers now, so that nothing slow stands between the parent's death and safe_off
    import instruments.drivers.kepco
    import instruments.drivers.triaxis  # noqa: F401

    last = ""
    for line in stdin:
        last = line.strip()
    if last == DONE:
        return 0
    started = dt.datetime.now(dt.UTC)
    try:
        make_coils_safe(config)
    except (InstrumentError, OSError) as exc:
        _note(log, log_path, f"the process driving the coils died; COILS MAY BE ON: {exc}")
        return 3
    took_s = (dt.datetime.now(dt.UTC) - started).total_seconds()
    _note(
        log,
        log_path,
        f"the process driving the coils died; they were ramped to zero and switched off "
        f"({took_s:.2f} s).",
    )
    return 0


def _note(log: TextIO, log_path: Path | None, message: str) -> None:
    stamp = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    print(f"fluxcal guardian: {message}", file=log, flush=True)
    if log_path is not None:
        with contextlib.suppress(OSError), log_path.open("a", encoding="utf-8") as f:
            f.write(f"{stamp} {message}\n")


@contextlib.contextmanager
def coil_guardian(config: BenchConfig, log_path: Path | None = None) -> Iterator[None]:
    """Guard the coils of ``config`` while the block runs (no-op for a simulated coil)."""
    if config.coil.driver == "sim":
        yield
        return
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "instruments.guardian"],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
            start_new_session=True,  # a Ctrl+C for the parent is not for the guardian
        )
    except OSError as exc:
        raise ConfigError(f"could not start the coil guardian process: {exc}.") from exc
    assert proc.stdin is not None
    header = {"bench": config.to_dict(), "log": None if log_path is None else str(log_path)}
    proc.stdin.write(json.dumps(header) + "\n")
    proc.stdin.flush()
    try:
        yield
    finally:
        try:
            proc.stdin.write(DONE + "\n")
            proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


if __name__ == "__main__":
    sys.exit(run_guardian(sys.stdin, sys.stderr))
