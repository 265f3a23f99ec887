"""The bench worker's event plumbing and the file jobs, without threads or windows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.gui.workers import (
    BenchWorker,
    copy_file_job,
    load_calibration_job,
    load_session_job,
    scan_hardware_job,
    write_text_job,
)
from app.procedure.events import Log, Progress, Samples, StepFinished, StepStarted
from instruments.errors import ConfigError
from instruments.interfaces import Block


def test_samples_are_coalesced_without_losing_or_reordering_one(qapp: Any) -> None:
    worker = BenchWorker()
    got: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    worker.samples.connect(lambda t, v, b: got.append((t, v, b)))
    n_blocks, n = 500, 20
    for k in range(n_blocks):
        data = np.vstack([np.arange(k * n, (k + 1) * n, dtype=np.float64)] * 3)
        block = Block(t0_s=k * n / 1000.0, rate_hz=1000.0, data_v=data, first_index=k * n)
        worker._on_event(Samples("sweep", block, np.full((3, n), float(k))))
    worker._on_event(StepFinished("sweep", "complete"))  # flushes what is pending
    # far fewer signals than blocks (500 blocks arrive within a few flush intervals) ...
    assert len(got) < n_blocks / 5
    # ... yet every sample, in order, with its field
    t = np.concatenate([c[0] for c in got])
    v = np.concatenate([c[1] for c in got], axis=1)
    b = np.concatenate([c[2] for c in got], axis=1)
    np.testing.assert_array_equal(v[0], np.arange(n_blocks * n))
    np.testing.assert_allclose(t, np.arange(n_blocks * n) / 1000.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b[1], np.repeat(np.arange(n_blocks, dtype=np.float64), n))


def test_progress_is_throttled_but_the_last_one_arrives(qapp: Any) -> None:
    worker = BenchWorker()
    got: list[tuple[str, float, float, float]] = []
    steps: list[str] = []
    logs: list[tuple[str, str]] = []
    worker.progress.connect(lambda *a: got.append(a))
    worker.step_started.connect(lambda s, i, n: steps.append(s))
    worker.log.connect(lambda level, m: logs.append((level, m)))
    worker._on_event(StepStarted("noise", 3, 5))
    for k in range(1000):
        worker._on_event(Progress("noise", k / 999, 0.5 + k / 2000, 10.0))
    worker._on_event(StepFinished("noise", "complete"))
    worker._on_event(Log("warning", "careful"))
    assert steps == ["noise"] and logs == [("warning", "careful")]
    assert 1 <= len(got) < 100
    assert got[-1][1] == pytest.approx(1.0)  # the final state is never throttled away


def test_file_jobs(tmp_path: Path) -> None:
    p = write_text_job(tmp_path / "sub" / "x.h", "int x;\n")
    assert p.read_text() == "int x;\n"
    assert copy_file_job(p, tmp_path / "y.h").read_text() == "int x;\n"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "fluxcal.calibration/1"}))
    with pytest.raises(ConfigError, match="transfer_matrix_t_per_v"):
        load_calibration_job(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_session_job(tmp_path / "missing.h5")


def test_hardware_scan_says_plainly_what_it_found() -> None:
    scan = scan_hardware_job()
    assert isinstance(scan.serial_ports, list)
    assert scan.ni_message  # never silent
    if not scan.ni_devices:
        assert "NI" in scan.ni_message and (
            "not installed" in scan.ni_message
            or "no NI device" in scan.ni_message
            or "could not" in scan.ni_message
        )
