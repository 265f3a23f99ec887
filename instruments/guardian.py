"""A watchdog process that switches the coils off if the process driving them dies.

It also clears the dead process's DAQ tasks on an NI gRPC Device Server: the server keeps a
task whose client died, holding the device (DAQmx -50103), so without that no run could start
again until the server was restarted.

``safe_off`` runs in ``finally`` on every abort, error and exit, but nothing runs in a process
killed with SIGKILL (or by the kernel's OOM killer, or a crash in a C library): its coils stay
energised at whatever field they held. The guardian closes that gap. ``coil_guardian(config)``
starts ``python -m instruments.guardian`` beside the process that opens the bench; it gets the
bench file's coil section on a pipe and then waits for that pipe to end:

- the parent says ``done`` and closes the pipe: it made the coils safe itself; the guardian
  exits without touching anything;
- the pipe ends without ``done``: the parent is gone (the kernel closes a dead process's pipes at
  once), so the guardian opens the coil supply's links itself and runs ``safe_off`` (ramp to
  zero at the slew limit, outputs off, retrying a link that comes back), then clears the DAQ
  tasks the parent named on the pipe (``daq-session NAME`` lines), then exits.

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
DAQ_SESSION = "daq-session "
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


def release_daq_sessions(config: BenchConfig, names: list[str]) -> list[str]:
    """Clear the named tasks on the bench's NI gRPC Device Server; return what failed."""
    if config.daq.driver != "nidaqmx" or not config.daq.grpc or not names:
        return []
    import grpc
    import nidaqmx

    failures = []
    channel = grpc.insecure_channel(config.daq.grpc)
    try:
        for name in names:
            options = nidaqmx.GrpcSessionOptions(
                grpc_channel=channel,
                session_name=name,
                initialization_behavior=nidaqmx.SessionInitializationBehavior.ATTACH_TO_SERVER_SESSION,
            )
            try:
                nidaqmx.Task(name, grpc_options=options).close()
            except (nidaqmx.errors.Error, nidaqmx.errors.RpcError) as exc:
                # cleared already (the parent got that far), or the server is gone
                failures.append(f"{name}: {str(exc).strip().splitlines()[0]}")
    finally:
        channel.close()
    return failures


def guards(config: BenchConfig) -> bool:
    """True when ``config`` has something the guardian must make safe after a crash."""
    return config.coil.driver != "sim" or (
        config.daq.driver == "nidaqmx" and config.daq.grpc is not None
    )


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
    import nidaqmx  # noqa: F401

    import instruments.drivers.kepco
    import instruments.drivers.triaxis  # noqa: F401

    last = ""
    sessions: list[str] = []
    for line in stdin:
        last = line.strip()
        if last.startswith(DAQ_SESSION):
            sessions.append(last[len(DAQ_SESSION) :])
    if last == DONE:
        return 0
    started = dt.datetime.now(dt.UTC)
    code = 0
    if config.coil.driver != "sim":
        try:
            make_coils_safe(config)
        except (InstrumentError, OSError) as exc:
            _note(log, log_path, f"the process driving the coils died; COILS MAY BE ON: {exc}")
            code = 3
        else:
            took_s = (dt.datetime.now(dt.UTC) - started).total_seconds()
            _note(
                log,
                log_path,
                f"the process driving the coils died; they were ramped to zero and switched off "
                f"({took_s:.2f} s).",
            )
    failed = release_daq_sessions(config, sessions)
    if sessions:
        cleared = len(sessions) - len(failed)
        note = f"cleared {cleared} of its {len(sessions)} DAQ task(s) on {config.daq.grpc}"
        _note(log, log_path, note + (f" ({'; '.join(failed)})" if failed else "") + ".")
    return code


def _note(log: TextIO, log_path: Path | None, message: str) -> None:
    stamp = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    print(f"fluxcal guardian: {message}", file=log, flush=True)
    if log_path is not None:
        with contextlib.suppress(OSError), log_path.open("a", encoding="utf-8") as f:
            f.write(f"{stamp} {message}\n")


class Guard:
    """The parent's end of the pipe: names DAQ tasks for the guardian to clear after a crash."""

    def __init__(self, pipe: TextIO | None) -> None:
        self._pipe = pipe

    def daq_session(self, name: str) -> None:
        """Tell the guardian about a DAQ task on the gRPC server (``open_bench`` calls it)."""
        if self._pipe is not None and "\n" not in name:
            self._pipe.write(DAQ_SESSION + name + "\n")
            self._pipe.flush()


@contextlib.contextmanager
def coil_guardian(config: BenchConfig, log_path: Path | None = None) -> Iterator[Guard]:
    """Guard the coils (and gRPC DAQ tasks) of ``config`` while the block runs.

    A no-op for a bench with nothing to guard (a simulated coil and no gRPC DAQ).
    """
    if not guards(config):
        yield Guard(None)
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
        yield Guard(proc.stdin)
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
