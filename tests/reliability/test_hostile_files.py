"""Bad, truncated and hostile input files: every loader answers ConfigError, never anything else.

Each file fluxcal reads (scenario, bench file, procedure, calibration.json, session.h5, the four
CSVs) is fuzzed with hypothesis two ways: the shipped or a freshly written valid file, cut short
and with bytes replaced; and documents built from the real schema with values of every wrong
kind (wrong types, NaN and inf, huge and tiny numbers, deep nesting, long strings, control
characters). The loader must either accept the input or raise ConfigError (exit 2) with a
message, within a deadline (no hang), and never raise anything else (a traceback for a user).
The CLI tests at the end check the same through ``fluxcal``: exit 2, the cause named, no
traceback, and control characters from the file escaped on the terminal.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cli import main
from app.exporting import load_calibration
from app.procedure.analysis import analyze_records
from app.procedure.config import Procedure, load_procedure
from app.procedure.csvinput import HEADERS, records_from_csv
from app.procedure.session import SessionError, read_session
from calibration.errors import CalibrationError
from instruments.benchfile import load_bench
from instruments.errors import ConfigError
from instruments.sim.scenario import load_scenario
from tests.reliability.harness import QUICK, REPO

SCENARIO = (REPO / "resources" / "scenarios" / "paper.toml").read_bytes()
PROCEDURE = QUICK.read_bytes()
BENCH = b"""\
name = "lab bench"
[daq]
driver = "nidaqmx"
device = "Dev1"
channels = ["ai0", "ai1", "ai2"]
range_v = "auto"
rate_hz = 1000.0
grpc = "127.0.0.1:31763"
[coil]
driver = "kepco-bop"
links = ["socket://127.0.0.1:5025", "socket://127.0.0.1:5026", "socket://127.0.0.1:5027"]
constant_t_per_a = [1e-4, 1e-4, 1e-4]
max_current_a = 1.0
[turntable]
driver = "bench"
link = "socket://127.0.0.1:5030"
"""
DEADLINE_S = 5.0
"""A loader that takes longer than this on a file of a few kB is taken as hanging."""

FUZZ = settings(
    max_examples=60,
    derandomize=True,
    database=None,
    deadline=None,  # timed by ``accepts_or_config_error`` itself, with a message
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def accepts_or_config_error(load: Callable[[], Any], *also: type[Exception]) -> Any:
    """Run ``load``: its result, or None for a ConfigError with a message; fail otherwise."""
    t0 = time.monotonic()
    try:
        result = load()
    except (ConfigError, *also) as exc:
        assert str(exc).strip(), "an error without a message"
        result = None
    took = time.monotonic() - t0
    assert took < DEADLINE_S, f"the loader took {took:.1f} s"
    return result


# --- mutations of valid files ---------------------------------------------------------------

NASTY_BYTES = [b"\x00", b"\xff", b"\xc3", b'"', b"'", b"[", b"]", b"=", b"\n", b"\\", b"{", b"#"]


@st.composite
def mutated(draw: st.DrawFn, original: bytes) -> bytes:
    """Return ``original`` cut short and/or with a few spans replaced by nasty bytes."""
    data = bytearray(original)
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    for _ in range(draw(st.integers(0, 4))):
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        span = draw(st.integers(0, 8))
        data[at : at + span] = draw(
            st.lists(st.sampled_from(NASTY_BYTES), min_size=0, max_size=4).map(b"".join)
        )
    return bytes(data)


# --- documents built from the schema, with values of every kind -----------------------------

scalars = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e-300, 1e300, 1e-12, 3.0, 0.5]),
    st.booleans(),
    st.text(max_size=20),
    st.sampled_from(["auto", "sim", "kepco-bop", "\x1b[31m", "../../etc/passwd", "x" * 500]),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=12,
)


def toml_value(v: Any) -> str:
    """Write one value as TOML (inline tables and arrays for nesting)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"


def schema_keys(kind: str) -> dict[str, list[str]]:
    """Return {section: [keys]} of a file kind ("" is the top level)."""
    import dataclasses

    from instruments.benchfile import BenchConfig
    from instruments.sim.scenario import Scenario

    cls = {"scenario": Scenario, "bench": BenchConfig, "procedure": Procedure}[kind]
    out: dict[str, list[str]] = {"": []}
    for f in dataclasses.fields(cls):
        sub = getattr(cls(), f.name)
        if dataclasses.is_dataclass(sub):
            out[f.name] = [g.name for g in dataclasses.fields(sub)]
        else:
            out[""].append(f.name)
    return out


@st.composite
def documents(draw: st.DrawFn, kind: str) -> bytes:
    """Return a TOML document of ``kind``'s keys (and a stranger) with drawn values."""
    keys = schema_keys(kind)
    lines: list[str] = []
    for key in draw(st.lists(st.sampled_from(keys[""] or ["x"]), max_size=3, unique=True)):
        lines.append(f"{key} = {toml_value(draw(values))}")
    sections = [s for s in keys if s]
    for section in draw(st.lists(st.sampled_from(sections), max_size=4, unique=True)):
        lines.append(f"[{section}]")
        pool = [*keys[section], "unknown_key"]
        for key in draw(st.lists(st.sampled_from(pool), min_size=1, max_size=4, unique=True)):
            lines.append(f"{key} = {toml_value(draw(values))}")
    return ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")


TOML_LOADERS: dict[str, tuple[bytes, Callable[[Path], Any]]] = {
    "scenario": (SCENARIO, load_scenario),
    "bench": (BENCH, load_bench),
    "procedure": (PROCEDURE, load_procedure),
}


@pytest.mark.parametrize("kind", list(TOML_LOADERS))
def test_valid_files_load(kind: str, tmp_path: Path) -> None:
    original, load = TOML_LOADERS[kind]
    path = tmp_path / f"{kind}.toml"
    path.write_bytes(original)
    assert load(path) is not None


@pytest.mark.parametrize("kind", list(TOML_LOADERS))
@FUZZ
@given(data=st.data())
def test_mutated_toml_files_are_config_errors(kind: str, tmp_path: Path, data: Any) -> None:
    original, load = TOML_LOADERS[kind]
    path = tmp_path / f"{kind}.toml"
    path.write_bytes(data.draw(mutated(original)))
    accepts_or_config_error(lambda: load(path))


@pytest.mark.parametrize("kind", list(TOML_LOADERS))
@FUZZ
@given(data=st.data())
def test_schema_documents_with_wrong_values_are_config_errors(
    kind: str, tmp_path: Path, data: Any
) -> None:
    _, load = TOML_LOADERS[kind]
    path = tmp_path / f"{kind}.toml"
    path.write_bytes(data.draw(documents(kind)))
    accepts_or_config_error(lambda: load(path))


# --- calibration.json -------------------------------------------------------------------------


def calibration_text() -> bytes:
    cal = {
        "schema": "fluxcal.calibration/1",
        "sensor_id": "FG-1",
        "created": "2026-01-01T00:00:00+00:00",
        "transfer_matrix_t_per_v": np.diag([1 / 2000, 1 / 2100, 1 / 2200]).tolist(),
        "offset_v": [0.001, -0.002, 0.0],
    }
    return json.dumps(cal, indent=1).encode()


json_values = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(10**30), 10**30),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(max_size=10),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=10,
)


@FUZZ
@given(data=st.data())
def test_mutated_calibration_files_are_config_errors(tmp_path: Path, data: Any) -> None:
    path = tmp_path / "calibration.json"
    path.write_bytes(data.draw(mutated(calibration_text())))
    accepts_or_config_error(lambda: load_calibration(path))


@FUZZ
@given(
    key=st.sampled_from(["schema", "transfer_matrix_t_per_v", "offset_v", "sensor_id"]),
    value=json_values,
)
def test_calibration_keys_with_wrong_values_are_config_errors(
    tmp_path: Path, key: str, value: Any
) -> None:
    cal = json.loads(calibration_text())
    cal[key] = value
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    accepts_or_config_error(lambda: load_calibration(path))


# --- session.h5 -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A real session of a short simulated run (reference and noise steps)."""
    out = tmp_path_factory.mktemp("session")
    code = main(
        [
            "calibrate",
            "--bench",
            "sim",
            "--procedure",
            str(QUICK),
            "--steps",
            "reference",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return (out / "session.h5").read_bytes()


def read_and_analyse(path: Path) -> None:
    """What ``fluxcal analyze SESSION.h5`` does, short of writing the report."""
    from app.procedure.config import parse_procedure

    data = read_session(path)
    procedure = parse_procedure(data.meta.get("procedure_json", {}), "session")
    complete = {k: v for k, v in data.steps.items() if v.status == "complete"}
    if complete:
        analyze_records(complete, procedure, {"bench": data.meta.get("bench_json", {})})


@settings(FUZZ, max_examples=40)
@given(
    cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), min_size=1, max_size=30),
)
def test_mutated_session_files_are_config_errors(
    session_bytes: bytes, tmp_path: Path, cut: float | None, flips: list[tuple[float, int]]
) -> None:
    path = tmp_path / "session.h5"
    raw = bytearray(session_bytes)
    if cut is not None:
        raw = raw[: int(cut * len(raw))]
    for where, byte in flips:
        if raw:
            raw[min(int(where * len(raw)), len(raw) - 1)] = byte
    path.write_bytes(bytes(raw))
    accepts_or_config_error(lambda: read_and_analyse(path), CalibrationError)


def _edit(path: Path, edit: Callable[[h5py.File], None]) -> None:
    with h5py.File(path, "r+") as f:
        edit(f)


def _step(f: h5py.File, name: str) -> h5py.Group:
    return next(f["steps"][k] for k in f["steps"] if f["steps"][k].attrs["name"] == name)


def _replace(group: h5py.Group, name: str, data: Any) -> None:
    del group[name]
    group[name] = data


STRUCTURAL_EDITS: dict[str, Callable[[h5py.File], None]] = {
    "schema-missing": lambda f: f.attrs.__delitem__("schema"),
    "schema-wrong": lambda f: f.attrs.__setitem__("schema", "pickle/1"),
    "steps-a-dataset": lambda f: (f.__delitem__("steps"), f.create_dataset("steps", data=[1])),
    "raw-missing": lambda f: _step(f, "reference").__delitem__("raw_v"),
    "raw-wrong-shape": lambda f: _replace(_step(f, "reference"), "raw_v", np.zeros((2, 5))),
    "raw-strings": lambda f: _replace(_step(f, "reference"), "raw_v", np.array([b"a", b"b"])),
    "raw-nan": lambda f: _replace(
        _step(f, "reference"), "raw_v", np.full_like(_step(f, "reference")["raw_v"][...], np.nan)
    ),
    "t-short": lambda f: _replace(_step(f, "reference"), "t_s", np.zeros(3)),
    "rate-string": lambda f: _step(f, "reference").attrs.__setitem__("rate_hz", "fast"),
    "rate-negative": lambda f: _step(f, "reference").attrs.__setitem__("rate_hz", -5.0),
    "attrs-not-json": lambda f: _step(f, "reference").attrs.__setitem__("attrs_json", "{oops"),
    "attrs-a-list": lambda f: _step(f, "reference").attrs.__setitem__("attrs_json", "[1, 2]"),
    "attrs-range-string": lambda f: _step(f, "reference").attrs.__setitem__(
        "attrs_json", json.dumps({"range_v": "wide", "field_t": 5e-5})
    ),
    "states-start-beyond": lambda f: _replace(
        _step(f, "reference")["states"], "start", np.full(6, 10**9, dtype="i8")
    ),
    "states-stop-before-start": lambda f: _replace(
        _step(f, "reference")["states"], "stop", np.zeros(6, dtype="i8")
    ),
    "states-ragged": lambda f: _replace(_step(f, "reference")["states"], "label", [b"a"]),
    "states-labels-not-text": lambda f: _replace(
        _step(f, "reference")["states"], "label", np.arange(6)
    ),
    "states-field-wrong-shape": lambda f: _replace(
        _step(f, "reference")["states"], "field_t", np.zeros((6, 2))
    ),
    "results-not-json": lambda f: f.require_group("results").attrs.__setitem__(
        "calibration_json", "{"
    ),
    "procedure-hostile": lambda f: f.attrs.__setitem__(
        "procedure_json", json.dumps({"reference": {"field_t": 1.0}})
    ),
    "procedure-not-a-table": lambda f: f.attrs.__setitem__("procedure_json", "[1]"),
    "external-link": lambda f: f["steps"].__setitem__(
        "99_noise", h5py.ExternalLink("/etc/passwd", "/")
    ),
    "huge-declared-dataset": lambda f: (
        _step(f, "reference").__delitem__("raw_v"),
        _step(f, "reference").create_dataset(
            "raw_v", shape=(3, 10**12), maxshape=(3, None), chunks=(3, 8192), dtype="f8"
        ),
    ),
}


@pytest.mark.parametrize("edit", list(STRUCTURAL_EDITS))
def test_structurally_hostile_sessions_are_config_errors(
    session_bytes: bytes, tmp_path: Path, edit: str
) -> None:
    path = tmp_path / "session.h5"
    path.write_bytes(session_bytes)
    _edit(path, STRUCTURAL_EDITS[edit])
    accepts_or_config_error(lambda: read_and_analyse(path), CalibrationError)


def test_external_storage_is_not_followed(session_bytes: bytes, tmp_path: Path) -> None:
    # A dataset whose bytes live in another file (HDF5 "external storage") would make a session
    # read any file on the machine: the reader refuses it.
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(24, dtype="f8").tobytes())
    path = tmp_path / "session.h5"
    path.write_bytes(session_bytes)

    def edit(f: h5py.File) -> None:
        g = _step(f, "reference")
        del g["t_s"]
        g.create_dataset("t_s", shape=(24,), dtype="f8", external=[(str(secret), 0, 192)])

    _edit(path, edit)
    with pytest.raises(SessionError, match="outside the session file"):
        read_session(path)


# --- CSV --------------------------------------------------------------------------------------

CSV_ROWS = {
    "reference": [
        [f"{b:g}" for b in row] + ["0.1", "0.2", "0.3"]
        for row in np.vstack([np.eye(3), -np.eye(3)]) * 5e-5
    ],
    "sweep": [[f"{k * 0.01:.2f}", "x", f"{k * 1e-6:g}", "0.1", "0.2", "0.3"] for k in range(20)],
    "noise": [[f"{k * 0.001:.3f}", "0.1", "0.2", "0.3"] for k in range(50)],
    "azimuth": [[f"{a}", "0.1", "0.2", "0.3"] for a in range(0, 360, 30)],
}


def csv_text(kind: str) -> bytes:
    lines = [",".join(HEADERS[kind])] + [",".join(r) for r in CSV_ROWS[kind]]
    return ("\n".join(lines) + "\n").encode()


@pytest.mark.parametrize("kind", list(HEADERS))
@FUZZ
@given(data=st.data())
def test_mutated_csv_files_are_config_errors(kind: str, tmp_path: Path, data: Any) -> None:
    path = tmp_path / f"{kind}.csv"
    path.write_bytes(data.draw(mutated(csv_text(kind))))
    accepts_or_config_error(lambda: records_from_csv({kind: str(path)}))


cells = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "1e999", "", " ", "x", "y", "z", "0x10", "1_0"]),
    st.floats().map(repr),
    st.text(max_size=8),
)


@pytest.mark.parametrize("kind", list(HEADERS))
@FUZZ
@given(data=st.data())
def test_csv_cells_of_every_kind_are_config_errors(kind: str, tmp_path: Path, data: Any) -> None:
    rows = [list(r) for r in CSV_ROWS[kind]]
    for _ in range(data.draw(st.integers(1, 5))):
        r = data.draw(st.integers(0, len(rows) - 1))
        c = data.draw(st.integers(0, len(rows[r]) - 1))
        rows[r][c] = data.draw(cells).replace(",", ";").replace("\n", " ").replace("\r", " ")
    path = tmp_path / f"{kind}.csv"
    path.write_text("\n".join([",".join(HEADERS[kind])] + [",".join(r) for r in rows]) + "\n")
    records = accepts_or_config_error(lambda: records_from_csv({kind: str(path)}))
    if records is not None and kind == "reference":
        # what was accepted must also analyse, or fail as bad input (exit 2)
        accepts_or_config_error(lambda: analyze_records(records, Procedure(), {}), CalibrationError)


# --- files that are not files -----------------------------------------------------------------

SPECIALS = ["directory", "fifo", "dev-zero", "missing", "unreadable"]


def special_path(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / "special"
    if kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)  # opening it for reading would wait for a writer forever
    elif kind == "dev-zero":
        return Path("/dev/zero")  # reading it never ends
    elif kind == "unreadable":
        path.write_bytes(b"x = 1\n")
        path.chmod(0)
    return path


LOADERS: dict[str, Callable[[Path], Any]] = {
    "scenario": load_scenario,
    "bench": load_bench,
    "procedure": load_procedure,
    "calibration": load_calibration,
    "session": read_session,
    "csv": lambda p: records_from_csv({"reference": str(p)}),
}


@pytest.mark.parametrize("special", SPECIALS)
@pytest.mark.parametrize("kind", list(LOADERS))
def test_paths_that_are_not_regular_files_are_config_errors(
    kind: str, special: str, tmp_path: Path
) -> None:
    path = special_path(tmp_path, special)
    if special == "unreadable" and os.geteuid() == 0:
        path.write_bytes(b"\x00garbage")  # root reads anything: make it garbage instead
    with pytest.raises(ConfigError) as info:
        accepts_or_config_error(lambda: LOADERS[kind](path)) or LOADERS[kind](path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("kind", ["scenario", "bench", "procedure"])
def test_deeply_nested_toml_is_a_config_error(kind: str, tmp_path: Path) -> None:
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="nest"):
        LOADERS[kind](path)


def test_deeply_nested_json_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="nest"):
        load_calibration(path)


# --- through the command line -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "path_name", "content", "cause"),
    [
        (["calibrate", "--bench", "{p}", "--out", "{o}"], "b.toml", b"[coil\n", "not valid TOML"),
        (
            ["calibrate", "--bench", "sim", "--scenario", "{p}", "--out", "{o}"],
            "s.toml",
            b'[sensor]\n"\\u001b[2Jlinear" = 1\n',
            "unknown key",
        ),
        (
            ["calibrate", "--bench", "sim", "--procedure", "{p}", "--out", "{o}"],
            "p.toml",
            b"[noise]\nduration_s = -1\n",
            "duration_s",
        ),
        (["analyze", "{p}", "--out", "{o}"], "session.h5", b"\x89HDF\r\n\x1a\n" + b"\0" * 64, ""),
        (["analyze", "--reference-csv", "{p}", "--out", "{o}"], "r.csv", b"bx_t\n1\n", "header"),
        (["export", "{p}", "--format", "c", "--out", "{o}/x.h"], "c.json", b"{", "JSON"),
        (["monitor", "--calibration", "{p}", "--seconds", "1"], "c.json", b"[]", "object"),
    ],
)
def test_the_cli_answers_a_bad_file_with_exit_2_and_no_traceback(
    argv: list[str],
    path_name: str,
    content: bytes,
    cause: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = tmp_path / path_name
    path.write_bytes(content)
    args = [a.format(p=path, o=tmp_path / "out") for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fluxcal {argv[0]}: ") and cause in err
    assert str(path) in err
    assert "Traceback" not in err
    assert "\x1b" not in err  # an escape sequence from the file is shown, not obeyed
