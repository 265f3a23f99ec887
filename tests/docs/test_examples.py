"""The documented example runs: the real drivers, a bench file, and `fluxcal bench`."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from instruments.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_drive_bench_example_reads_what_the_scenario_says(tmp_path: Path) -> None:
    bench_file = tmp_path / "bench.toml"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "bench",
            "--speed",
            "5",
            "--write-bench-file",
            str(bench_file),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not bench_file.exists():
            assert time.monotonic() < deadline, "fluxcal bench wrote no bench file"
            time.sleep(0.05)
        out = subprocess.run(
            [sys.executable, str(ROOT / "docs" / "examples" / "drive_bench.py"), str(bench_file)],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        server.send_signal(signal.SIGINT)
        server.communicate(timeout=30)
    assert out.returncode == 0, out.stderr
    rows = re.findall(r"B = \[(.*?)\] uT .* V = \[(.*?)\] mV", out.stdout)
    assert len(rows) == 4, out.stdout
    m = load_scenario().sensor.matrix_v_per_t()
    for b_text, v_text in rows:
        b_t = np.array(b_text.split(), dtype=float) * 1e-6
        v_v = np.array(v_text.split(), dtype=float) * 1e-3
        # printed to 1 uV; a 16-bit +/-0.5 V DAQ has a 15 uV step, so 3 steps cover the
        # quantization bias and the rounding of the printout
        np.testing.assert_allclose(v_v, m @ b_t, atol=45e-6)
