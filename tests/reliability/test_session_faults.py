"""The session file survives its writer being killed and its disk filling up."""

from __future__ import annotations

import errno
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app.procedure.session as session_module
from app.procedure.recording import StateRecord, StepRecord
from app.procedure.session import SessionWriteError, SessionWriter, read_session
from instruments.interfaces import Block
from tests.reliability.harness import REPO, child_env

# A writer that completes two steps, starts a third and keeps appending to it until killed.
WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from app.procedure.recording import StateRecord, StepRecord
    from app.procedure.session import SessionWriter
    from instruments.interfaces import Block

    def block(k, value):
        return Block(k / 100.0, 100.0, np.full((3, 100), value), k)

    with SessionWriter(sys.argv[1], {"sensor_id": "killed"}) as s:
        for n, name in enumerate(("connect", "reference")):
            rec = StepRecord(name, 100.0)
            s.begin_step(rec)
            for k in range(0, 5000, 100):
                s.append(block(k, n + 1.0), np.zeros((3, 100)))
            rec.states.append(StateRecord("all", 0, 5000))
            rec.status = "complete"
            s.end_step(rec)
        s.begin_step(StepRecord("sweep", 100.0))
        k = 0
        while True:
            s.append(block(k, 9.0), np.zeros((3, 100)))
            k += 100
            if k == 20000:
                print("ready", flush=True)
    """
)


@pytest.mark.parametrize("run", range(3))
def test_a_writer_killed_mid_step_leaves_every_completed_step_readable(
    tmp_path: Path, run: int
) -> None:
    path = tmp_path / "session.h5"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=child_env(),
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.05 * run)  # kill at a different moment of the appending each run
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
    data = read_session(path)
    assert data.meta["sensor_id"] == "killed"
    for n, name in enumerate(("connect", "reference")):
        step = data.steps[name]
        assert step.status == "complete"
        np.testing.assert_array_equal(step.raw_v, np.full((3, 5000), n + 1.0))
        assert [(s.start, s.stop) for s in step.states] == [(0, 5000)]
    # the step in progress is marked as such (its samples up to the last flush, or none)
    assert data.steps["sweep"].status == "running"
    assert np.all(data.steps["sweep"].raw_v == 9.0)


def _disk_fills_at(monkeypatch: pytest.MonkeyPatch, limit_bytes: int) -> None:
    """Make the session's disk full at ``limit_bytes``: a partial write, then ENOSPC."""
    real = session_module._disk_write

    def write(disk: Any, data: memoryview) -> int:
        room = limit_bytes - disk.tell()
        if room >= len(data):
            return real(disk, data)
        if room > 0:
            real(disk, data[:room])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(session_module, "_disk_write", write)


def _complete_step(writer: SessionWriter, name: str, value: float) -> None:
    rec = StepRecord(name, 100.0)
    writer.begin_step(rec)
    writer.append(Block(0.0, 100.0, np.full((3, 100), value), 0), np.zeros((3, 100)))
    rec.states.append(StateRecord("all", 0, 100))
    rec.status = "complete"
    writer.end_step(rec)


@pytest.mark.parametrize("room_bytes", [0, 1000, 100_000, 1_000_000])
def test_a_full_disk_is_a_session_error_that_keeps_the_completed_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, room_bytes: int
) -> None:
    path = tmp_path / "session.h5"
    writer = SessionWriter(path, {"sensor_id": "full"})
    with writer:
        _complete_step(writer, "connect", 1.0)
        _complete_step(writer, "reference", 2.0)
        _disk_fills_at(monkeypatch, path.stat().st_size + room_bytes)
        with pytest.raises(SessionWriteError) as info:
            writer.begin_step(StepRecord("sweep", 100.0))
            for k in range(0, 10_000_000, 8192):
                writer.append(Block(k / 100, 100.0, np.ones((3, 8192)), k), np.zeros((3, 8192)))
        # every later call says the same and writes nothing
        with pytest.raises(SessionWriteError):
            writer.end_step(StepRecord("sweep", 100.0))
    monkeypatch.undo()
    message = str(info.value)
    assert "No space left on device: the disk is full" in message
    assert "Free space" in message and "(connect, reference) are kept" in message
    assert writer.error is not None  # close() kept it and did not raise
    data = read_session(path)
    assert [data.steps[n].status for n in ("connect", "reference")] == ["complete"] * 2
    np.testing.assert_array_equal(data.steps["reference"].raw_v, np.full((3, 100), 2.0))
    # the step the disk filled in is either cut short or named as damaged, never complete
    assert "sweep" not in data.steps or data.steps["sweep"].status == "running"
    assert "sweep" in data.steps or list(data.damaged) == ["03_sweep"]


def test_a_disk_that_fails_while_closing_leaves_the_error_for_the_caller(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "session.h5"
    writer = SessionWriter(path, {"sensor_id": "gone"})
    _complete_step(writer, "connect", 1.0)
    writer.begin_step(StepRecord("reference", 100.0))
    writer.append(Block(0.0, 100.0, np.ones((3, 20000)), 0), np.zeros((3, 20000)))

    def write(disk: Any, data: memoryview) -> int:
        raise OSError(errno.EIO, "Input/output error")  # the medium is gone

    monkeypatch.setattr(session_module, "_disk_write", write)
    writer.close()  # never raises
    monkeypatch.undo()
    assert isinstance(writer.error, SessionWriteError)
    assert "Input/output error" in str(writer.error) and "(connect) are kept" in str(writer.error)
    assert read_session(path).steps["connect"].status == "complete"
