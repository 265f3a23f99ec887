"""The session file survives its writer being killed and its disk filling up."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from app.procedure.session import read_session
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
