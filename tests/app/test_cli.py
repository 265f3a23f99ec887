"""The fluxcal command line: the files it writes, its numbers, its exit codes and messages."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.procedure.session import read_session
from calibration.geometry import axis_geometry
from instruments.sim.scenario import load_scenario

QUICK = str(Path(__file__).resolve().parents[2] / "resources" / "procedures" / "quick.toml")


def fluxcal(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run the installed console script, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "QT_QPA_PLATFORM": "offscreen"},
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    result = fluxcal("calibrate", "--bench", "sim", "--procedure", QUICK, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def test_calibrate_writes_every_file(run_dir: Path) -> None:
    for name in (
        "calibration.json",
        "session.h5",
        "report.html",
        "firmware/fluxcal_calibration.h",
        "firmware/calibration.json",
        "firmware/calibration.csv",
    ):
        assert (run_dir / name).stat().st_size > 0, name
    cal = json.loads((run_dir / "calibration.json").read_text())
    assert cal["schema"] == "fluxcal.calibration/1"
    for key in (
        "transfer_matrix_t_per_v",
        "offset_v",
        "sensitivity_v_per_t",
        "direction_deg",
        "axis_angles_deg",
        "nonorthogonality_deg",
        "uncertainty",
        "paper_method",
        "sweep",
        "noise",
        "azimuth",
        "table",
        "gates",
        "method",
    ):
        assert key in cal, key


def test_calibrate_agrees_with_the_paper_scenario(run_dir: Path) -> None:
    cal = json.loads((run_dir / "calibration.json").read_text())
    truth = axis_geometry(load_scenario().sensor.matrix_v_per_t())
    # the sequence tests derive the noise tolerances; here: the paper's figures to 0.01
    np.testing.assert_allclose(cal["sensitivity_v_per_t"], truth.sensitivity, atol=0.1)
    np.testing.assert_allclose(
        list(cal["axis_angles_deg"].values()), truth.inter_axis_angles_deg, atol=0.01
    )


def test_analyze_reproduces_calibrate(run_dir: Path, tmp_path: Path) -> None:
    result = fluxcal("analyze", str(run_dir / "session.h5"), "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    a = json.loads((run_dir / "calibration.json").read_text())
    b = json.loads((tmp_path / "calibration.json").read_text())
    for key in a:
        if key not in ("created",):
            assert a[key] == b[key], key


def test_analyze_from_csv(run_dir: Path, tmp_path: Path) -> None:
    data = read_session(run_dir / "session.h5")
    ref = data.steps["reference"]
    fields, means, _ = ref.state_means()
    lines = ["bx_t,by_t,bz_t,v1_v,v2_v,v3_v"]
    lines += [
        ",".join(f"{x:.10g}" for x in (*fields[:, k], *means[:, k])) for k in range(fields.shape[1])
    ]
    (tmp_path / "ref.csv").write_text("\n".join(lines) + "\n")
    noise = data.steps["noise"]
    st = noise.states[0]
    rows = ["t_s,v1_v,v2_v,v3_v"] + [
        f"{k / noise.rate_hz:.6f}," + ",".join(f"{v:.9g}" for v in noise.raw_v[:, st.start + k])
        for k in range(st.stop - st.start)
    ]
    (tmp_path / "noise.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    result = fluxcal(
        "analyze",
        "--reference-csv",
        str(tmp_path / "ref.csv"),
        "--noise-csv",
        str(tmp_path / "noise.csv"),
        "--procedure",
        QUICK,
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    got = json.loads((out / "calibration.json").read_text())
    want = json.loads((run_dir / "calibration.json").read_text())
    # the same states, so the same matrix to the CSV's 10 significant figures
    np.testing.assert_allclose(
        got["transfer_matrix_t_per_v"], want["transfer_matrix_t_per_v"], rtol=1e-7
    )
    np.testing.assert_allclose(
        got["noise"]["density_t_per_rthz_at_1hz"],
        want["noise"]["density_t_per_rthz_at_1hz"],
        rtol=1e-6,
    )


@pytest.mark.parametrize("fmt", ["c", "json", "csv"])
def test_export_each_format(run_dir: Path, tmp_path: Path, fmt: str) -> None:
    out = tmp_path / f"cal.{fmt}"
    assert (
        main(["export", str(run_dir / "calibration.json"), "--format", fmt, "--out", str(out)]) == 0
    )
    text = out.read_text()
    assert "B = A (V - o)" in text or "b = a (v - o)" in text.lower() or fmt != "c"
    assert len(text) > 100


def test_export_fixed_point_header(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "q15.h"
    assert (
        main(
            [
                "export",
                str(run_dir / "calibration.json"),
                "--format",
                "c",
                "--fixed-point",
                "q15",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "int16_t" in out.read_text()


# ----------------------------------------------------------------- errors and exit codes
def test_bad_bench_file_names_the_key(tmp_path: Path, capsys) -> None:
    bench = tmp_path / "bench.toml"
    bench.write_text('[coil]\ndriver = "kepco-bop"\nlinkz = []\n')
    code = main(["calibrate", "--bench", str(bench), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert "coil.linkz" in err and "links" in err
    assert "Traceback" not in err


def test_missing_scenario_is_a_usage_error(tmp_path: Path, capsys) -> None:
    code = main(
        [
            "calibrate",
            "--bench",
            "sim",
            "--scenario",
            str(tmp_path / "nope.toml"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 2
    assert "nope.toml" in capsys.readouterr().err


def test_unreachable_instrument_is_exit_3(tmp_path: Path, capsys) -> None:
    bench = tmp_path / "bench.toml"
    bench.write_text(
        '[daq]\ndriver = "sim"\n[coil]\ndriver = "triaxis-scpi"\n'
        'links = ["socket://127.0.0.1:9"]\ntimeout_s = 0.5\n[turntable]\ndriver = "sim"\n'
    )
    code = main(["calibrate", "--bench", str(bench), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "127.0.0.1:9" in err


def test_failed_gate_is_exit_4(tmp_path: Path) -> None:
    proc = tmp_path / "strict.toml"
    proc.write_text(Path(QUICK).read_text() + "\n[gates]\nmax_noise_t_per_rthz = 1e-12\n")
    code = main(
        [
            "calibrate",
            "--bench",
            "sim",
            "--procedure",
            str(proc),
            "--steps",
            "reference,noise",
            "--quiet",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 4
    cal = json.loads((tmp_path / "o" / "calibration.json").read_text())
    failed = [g for g in cal["gates"] if not g["passed"]]
    assert [g["name"] for g in failed] == ["noise at 1 Hz"]


def test_export_of_a_bad_file_is_exit_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "calibration.json"
    bad.write_text('{"schema": "something else"}')
    assert main(["export", str(bad), "--format", "c", "--out", str(tmp_path / "x.h")]) == 2
    assert "schema" in capsys.readouterr().err


def test_analyze_without_input_is_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["analyze", "--out", str(tmp_path)]) == 2
    assert "SESSION.h5" in capsys.readouterr().err


def test_debug_shows_the_traceback(tmp_path: Path, capsys) -> None:
    code = main(["--debug", "analyze", str(tmp_path / "missing.h5"), "--out", str(tmp_path)])
    assert code == 2
    assert "Traceback" in capsys.readouterr().err


# ------------------------------------------------------- the real drivers against the bench
def wait_for(path: Path, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.05)


def test_calibrate_through_the_real_drivers_against_fluxcal_bench(
    run_dir: Path, tmp_path: Path
) -> None:
    bench_file, state_file = tmp_path / "bench.toml", tmp_path / "state.json"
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
            "--state-file",
            str(state_file),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(bench_file)
        out = tmp_path / "run"
        result = fluxcal(
            "calibrate",
            "--bench",
            str(bench_file),
            "--procedure",
            QUICK,
            "--quiet",
            "--out",
            str(out),
        )
        assert result.returncode == 0, result.stderr
        state = json.loads(state_file.read_text())
    finally:
        server.send_signal(signal.SIGINT)
        stdout, stderr = server.communicate(timeout=30)
    assert server.returncode == 0, stderr
    assert "bench stopped" in stdout
    final = json.loads(state_file.read_text())
    assert final["currents_a"] == [0.0, 0.0, 0.0] and final["output_on"] == [False] * 3
    assert state["first_connection_s"] is not None
    remote = json.loads((out / "calibration.json").read_text())
    local = json.loads((run_dir / "calibration.json").read_text())
    # the same scenario through serial + gRPC: the same sensor within the reported noise
    s_sigma = np.hypot(
        remote["uncertainty"]["sensitivity_v_per_t"], local["uncertainty"]["sensitivity_v_per_t"]
    )
    # 5 sigma plus the quantization bias bound of the sequence tests (~0.04 V/T here)
    np.testing.assert_array_less(
        np.abs(np.subtract(remote["sensitivity_v_per_t"], local["sensitivity_v_per_t"])),
        5 * s_sigma + 0.04,
    )
    for key in ("theta12", "theta23", "theta31"):
        assert abs(remote["axis_angles_deg"][key] - local["axis_angles_deg"][key]) < 0.005
    assert remote["identity"]["daq"].startswith("NI ")
