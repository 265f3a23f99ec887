"""Safety by construction: limits checked before anything moves and out of every file's reach,
no pickle, eval or shell in the code, and exports that keep text from a file in its place."""

from __future__ import annotations

import ast
import csv
import io
import json
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import main
from app.procedure.sequence import Sequence
from app.procedure.session import SessionWriter
from app.runner import session_meta
from instruments.bench import open_bench
from instruments.benchfile import (
    HARD_MAX_CURRENT_A,
    HARD_MAX_SLEW_A_PER_S,
    SIM_BENCH,
    parse_bench,
)
from instruments.drivers.kepco import KepcoBopSupply
from instruments.emulators.bench_process import bench_file_text
from instruments.errors import CoilLimitError, ConfigError
from instruments.sim.scenario import parse_scenario
from tests.app.procedure.benches import SHORT, rig
from tests.instruments.drivers.conversation import expect_conversation
from tests.reliability.harness import REPO

SOURCE_PACKAGES = ("app", "instruments", "calibration", "resources")
LOADERS = (
    "instruments/tomlconfig.py",
    "instruments/benchfile.py",
    "instruments/sim/scenario.py",
    "app/procedure/config.py",
    "app/procedure/session.py",
    "app/procedure/csvinput.py",
    "app/exporting.py",
)
"""The modules that turn a file's bytes into fluxcal's objects."""


# --- no pickle, no eval, no shell -------------------------------------------------------------


def sources() -> list[Path]:
    return sorted(p for pkg in SOURCE_PACKAGES for p in (REPO / pkg).rglob("*.py"))


def offences(tree: ast.AST, loader: bool) -> list[str]:
    """Return the unsafe constructs in one module's syntax tree."""
    banned_modules = {"pickle", "cPickle", "dill", "marshal", "shelve", "jsonpickle", "yaml"}
    if loader:
        banned_modules |= {"subprocess", "pty", "ctypes"}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names.append(node.module)
            found += [f"import {n}" for n in names if n.split(".")[0] in banned_modules]
        elif isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id in {"eval", "exec", "compile", "__import__"}:
                found.append(f"{f.id}()")
            if isinstance(f, ast.Attribute) and f.attr in {"system", "popen", "spawnl", "execv"}:
                if isinstance(f.value, ast.Name) and f.value.id == "os":
                    found.append(f"os.{f.attr}()")
            if isinstance(f, ast.Attribute) and f.attr in {"load", "loads"}:
                if isinstance(f.value, ast.Name) and f.value.id in {"pickle", "yaml", "marshal"}:
                    found.append(f"{f.value.id}.{f.attr}()")
            for kw in node.keywords:
                if kw.arg == "shell" and not (
                    isinstance(kw.value, ast.Constant) and kw.value.value is False
                ):
                    found.append("shell=...")
                if kw.arg == "allow_pickle" and not (
                    isinstance(kw.value, ast.Constant) and kw.value.value is False
                ):
                    found.append("allow_pickle=...")
    return found


def test_the_checker_sees_what_it_looks_for() -> None:
    bad = (
        "import pickle\nfrom yaml import load\nimport subprocess\neval('1')\nexec('x=1')\n"
        "os.system('ls')\nsubprocess.run('ls', shell=True)\nnp.load('f', allow_pickle=True)\n"
    )
    found = offences(ast.parse(bad), loader=True)
    for what in ("import pickle", "import yaml", "import subprocess", "eval()", "exec()"):
        assert what in found
    assert {"os.system()", "shell=...", "allow_pickle=..."} <= set(found)
    assert offences(ast.parse("loop.exec()\nre.compile('x')\n"), loader=True) == []


KNOWN_OFFENCES: dict[str, list[str]] = {}  # none: any offence makes this test fail


def test_no_pickle_eval_or_shell_anywhere_and_no_subprocess_in_a_loader() -> None:
    files = sources()
    assert len(files) > 30 and all(f.exists() for f in (REPO / p for p in LOADERS))
    found = {}
    for path in files:
        rel = path.relative_to(REPO).as_posix()
        bad = offences(ast.parse(path.read_text(encoding="utf-8")), loader=rel in LOADERS)
        if bad:
            found[rel] = bad
    assert found == KNOWN_OFFENCES


# --- limits out of every file's reach ---------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("max_current_a", HARD_MAX_CURRENT_A * 1.01),
        ("max_current_a", float("inf")),
        ("max_slew_a_per_s", HARD_MAX_SLEW_A_PER_S * 1.01),
        ("max_current_a", 0.0),
    ],
)
def test_no_bench_file_can_raise_the_hard_ceiling(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=key):
        parse_bench({"coil": {key: value}}, "bench file")


def test_no_driver_built_in_code_can_raise_the_hard_ceiling() -> None:
    for options in ({"max_current_a": 11.0}, {"max_slew_a_per_s": 11.0}):
        with (
            pytest.raises(ConfigError, match="ceiling"),
            expect_conversation(KepcoBopSupply, [], links=("x", "y", "z"), **options),
        ):
            pass


def test_a_scenario_rates_the_simulated_supply_but_cannot_raise_the_bench_limits(
    tmp_path: Path,
) -> None:
    text = "[coil]\nmax_current_a = 500.0\n"
    parse_scenario(text)  # a simulated supply may be rated 500 A
    path = tmp_path / "scenario-500a.toml"
    path.write_text(text)
    with open_bench(SIM_BENCH, scenario=path) as bench:
        assert bench.coil.max_current_a == SIM_BENCH.coil.max_current_a == 1.0
        with pytest.raises(CoilLimitError, match="outside"):
            bench.coil.set_currents(np.array([1.5, 0.0, 0.0]))
        np.testing.assert_array_equal(bench.coil.setpoints_a(), np.zeros(3))
    # the bench file `fluxcal bench` writes for it stays within the ceiling, so it loads
    text = bench_file_text(
        "kepco-bop", ["socket://h:1", "socket://h:2", "socket://h:3"], "h:4", "socket://h:5",
        [1e-4] * 3, 500.0, 1000.0, 1.0,
    )  # fmt: skip
    config = parse_bench(tomllib.loads(text), "written")
    assert config.coil.max_current_a == HARD_MAX_CURRENT_A


class RecordingCoil:
    """A coil supply that records every call that could move or switch a coil."""

    MOVES = ("set_currents", "ramp_to", "set_output", "safe_off")

    def __init__(self, coil: Any) -> None:
        self._coil = coil
        self.calls: list[str] = []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._coil, name)
        if name in self.MOVES:

            def record(*args: Any, **kwargs: Any) -> Any:
                self.calls.append(name)
                return attr(*args, **kwargs)

            return record
        return attr


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda p: replace(p, reference=replace(p.reference, field_t=200e-6)), "2.000 A"),
        (lambda p: replace(p, sweep=replace(p.sweep, frequency_hz=5.0)), "slews"),
    ],
    ids=["current", "slew"],
)
def test_a_procedure_beyond_the_limits_is_refused_before_anything_moves(
    change: Any, words: str, tmp_path: Path
) -> None:
    r = rig()
    coil = RecordingCoil(r.bench.coil)
    r.bench.coil = coil  # type: ignore[assignment]
    procedure = change(SHORT)
    with SessionWriter(tmp_path / "s.h5", session_meta(procedure, r.bench.meta())) as s:
        result = Sequence(r.bench, procedure, s).run()
    assert isinstance(result.error, ConfigError | CoilLimitError)
    assert words in str(result.error) and "lower" in str(result.error)
    assert coil.calls == ["safe_off"]  # nothing was sent but the shutdown's safe_off
    assert r.sim.bench.output_on() == (False, False, False)


def test_a_session_cannot_carry_a_procedure_beyond_the_limits(tmp_path: Path, capsys) -> None:
    # analyze takes the procedure from the session: it is validated like a file's
    import h5py

    out = tmp_path / "run"
    assert main(["calibrate", "--bench", "sim", "--procedure", str(REPO / "resources" /
                 "procedures" / "quick.toml"), "--steps", "reference", "--quiet",
                 "--out", str(out)]) == 0  # fmt: skip
    with h5py.File(out / "session.h5", "r+") as f:
        f.attrs["procedure_json"] = json.dumps({"reference": {"field_t": 0.5}})
    capsys.readouterr()
    assert main(["analyze", str(out / "session.h5"), "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "field_t" in err and "above 1 mT" in err


# --- exports keep text from a file in its place ------------------------------------------------

NASTY = ['"', ",", "\n", "\r", "\\", "*/", "#", "{", "}", "\x00", "\x1b[2J", "é", "'", ";"]
sensor_ids = st.one_of(
    st.text(min_size=1, max_size=40),
    st.lists(st.sampled_from([*NASTY, "FG", "7"]), min_size=1, max_size=12).map("".join),
).filter(lambda s: s.strip() != "")


def write_calibration(path: Path, sensor_id: str, created: str) -> None:
    path.write_text(
        json.dumps(
            {
                "schema": "fluxcal.calibration/1",
                "sensor_id": sensor_id,
                "created": created,
                "transfer_matrix_t_per_v": np.diag([1 / 2000, 1 / 2100, 1 / 2200]).tolist(),
                "offset_v": [0.001, -0.002, 0.003],
            }
        )
    )


def export(tmp_path: Path, fmt: str, sensor_id: str, created: str = "2026-01-01") -> str:
    cal = tmp_path / "calibration.json"
    write_calibration(cal, sensor_id, created)
    out = tmp_path / f"out.{fmt}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("sys.stdout", io.StringIO())
        assert main(["export", str(cal), "--format", fmt, "--out", str(out)]) == 0
    return out.read_text(encoding="utf-8")


@settings(max_examples=60, derandomize=True, database=None, deadline=None)
@given(sensor_id=sensor_ids, created=sensor_ids)
def test_a_csv_export_keeps_its_shape_whatever_the_ids(
    tmp_path_factory: pytest.TempPathFactory, sensor_id: str, created: str
) -> None:
    tmp = tmp_path_factory.mktemp("csv")
    reference = export(tmp, "csv", "REF")
    text = export(tmp, "csv", sensor_id, created)
    assert text.count("\n") == reference.count("\n")  # no line injected
    data = [ln for ln in text.splitlines() if not ln.startswith("#")]
    ref = [ln for ln in reference.splitlines() if not ln.startswith("#")]
    assert data == ref  # the numbers and the header row are untouched
    rows = list(csv.reader(io.StringIO("\n".join(data))))
    assert len({len(r) for r in rows}) == 1  # every row has the same columns
    assert "\x1b" not in text and "\x00" not in text


@settings(max_examples=60, derandomize=True, database=None, deadline=None)
@given(sensor_id=sensor_ids, created=sensor_ids)
def test_a_json_export_carries_the_ids_exactly_and_nothing_else(
    tmp_path_factory: pytest.TempPathFactory, sensor_id: str, created: str
) -> None:
    tmp = tmp_path_factory.mktemp("json")
    reference = json.loads(export(tmp, "json", "REF"))
    doc = json.loads(export(tmp, "json", sensor_id, created))
    assert doc["sensor_id"] == sensor_id and doc["created"] == created  # exact, escaped
    assert set(doc) == set(reference)  # no key injected
    for key in ("transfer_matrix_t_per_v", "offset_v"):
        assert doc[key] == reference[key]


@settings(max_examples=40, derandomize=True, database=None, deadline=None)
@given(sensor_id=sensor_ids)
def test_a_c_header_export_keeps_its_lines_whatever_the_id(
    tmp_path_factory: pytest.TempPathFactory, sensor_id: str
) -> None:
    tmp = tmp_path_factory.mktemp("c")
    reference = export(tmp, "c", "REF")
    text = export(tmp, "c", sensor_id)
    assert text.isascii() and text.count("\n") == reference.count("\n")
    assert text.count('"') == reference.count('"') and text.count("*/") == reference.count("*/")
