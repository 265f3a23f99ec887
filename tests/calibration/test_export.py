"""Tests of calibration.export: the C header compiles and agrees with numpy, JSON and CSV map back
to B = A (V - o), fixed-point tables stay within their documented error, no text breaks out."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibration.errors import IllConditionedError, NonFiniteError, ShapeError
from calibration.export import (
    ExportInputError,
    c_identifier_part,
    fixed_point_error_bound_t,
    sanitize_text,
    to_c_header,
    to_csv_text,
    to_fixed_point,
    to_json_text,
)

CC = shutil.which("cc")
SHA = "0123456789abcdef" * 4
U32 = float(np.finfo(np.float32).eps) / 2  # unit roundoff of float32, 2^-24
needs_cc = pytest.mark.skipif(CC is None, reason="no system C compiler (cc) on PATH")

C_MAIN = r"""
#include <stdio.h>
#include "fluxcal_cal.h"

int main(void)
{
    double x0, x1, x2;
    while (scanf("%lf %lf %lf", &x0, &x1, &x2) == 3) {
        float v[3] = {(float)x0, (float)x1, (float)x2};
        float b[3];
        fluxcal_apply(v, b);
        printf("%.9e %.9e %.9e", (double)b[0], (double)b[1], (double)b[2]);
#ifdef FIXED
        FIXED(v, b);
        printf(" %.9e %.9e %.9e", (double)b[0], (double)b[1], (double)b[2]);
#endif
        printf("\n");
    }
    return 0;
}
"""
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion"]


def random_sensor(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Return (M V/T, o V) of a plausible sensor: 1000-3000 V/T, axes a few degrees off, signs."""
    n = np.eye(3) + rng.normal(0.0, 0.05, (3, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sign = rng.choice([-1.0, 1.0], 3)
    m = (sign * rng.uniform(1000.0, 3000.0, 3))[:, None] * n
    return m, rng.uniform(-0.05, 0.05, 3)


def compile_and_run(tmp_path: Path, header: str, v: np.ndarray, fixed: str | None) -> np.ndarray:
    """Compile the header into C_MAIN, feed it the (3, N) volts, return (3 or 6, N) results."""
    (tmp_path / "fluxcal_cal.h").write_text(header, encoding="ascii")
    (tmp_path / "main.c").write_text(C_MAIN, encoding="ascii")
    exe = tmp_path / "main"
    flags = CFLAGS + ([f"-DFIXED=fluxcal_apply_{fixed}"] if fixed else [])
    assert CC is not None
    subprocess.run(
        [CC, *flags, "-o", str(exe), str(tmp_path / "main.c")],
        check=True,
        capture_output=True,
        text=True,
    )
    text_in = "\n".join(" ".join(repr(float(x)) for x in col) for col in v.T) + "\n"
    res = subprocess.run([str(exe)], input=text_in, check=True, capture_output=True, text=True)
    return np.array([[float(x) for x in line.split()] for line in res.stdout.splitlines()]).T


def float_apply_bound(a: np.ndarray, o: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return the (3, N) bound on |C float result - A (v - o)| (derivation in the comment).

    In float32 with unit roundoff u = 2^-24: A, v and o are each rounded once (relative u), the
    subtraction d = v - o adds u |d|, so |d_hat - d| <= (2u + u^2)(|v| + |o|); the length-3 dot
    product adds gamma_3 = 3u / (1 - 3u) relative to sum |A| |d|; the printout with 10 digits
    reads back exactly. Together (1 + u)(1 + gamma_3)(1 + 2u + u^2) - 1 < 6.01 u, so
    |dB_j| <= 6.01 u sum_i |A_ji| (|v_i| + |o_i|); we use 7 u to cover the float64 reference.
    Normwise this is <= 7 u ||A|| (||v|| + ||o||), i.e. about 7 u cond(A) ||B|| for |v| >> |o|.
    """
    return 7.0 * U32 * np.abs(a) @ (np.abs(v) + np.abs(o)[:, None])


@needs_cc
def test_c_header_matches_numpy_to_float32_precision(tmp_path: Path) -> None:
    rng = np.random.default_rng(20240611)
    m, o = random_sensor(rng)
    a = np.linalg.inv(m)
    # Earth-scale fields through the sensor, plus raw volts across a +/-10 V input range.
    b_true = rng.normal(0.0, 50e-6, (3, 300))
    v = np.concatenate([m @ b_true + o[:, None], rng.uniform(-10.0, 10.0, (3, 300))], axis=1)
    header = to_c_header(a, o, sensor_id="FG-0042", created="2026-03-01", source_sha256=SHA)
    got = compile_and_run(tmp_path, header, v, None)
    want = a @ (v - o[:, None])
    err = np.abs(got - want)
    bound = float_apply_bound(a, o, v)
    assert np.all(err <= bound), float(np.max(err / bound))
    # The C side really computes in float32: its error is far above float64 rounding.
    assert float(np.max(err / np.abs(want))) > 1e-9


@needs_cc
@pytest.mark.parametrize("fmt", ["q15", "q31"])
def test_fixed_point_header_within_documented_quantisation_error(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(7 if fmt == "q15" else 8)
    m, o = random_sensor(rng)
    a = np.linalg.inv(m)
    v = m @ rng.normal(0.0, 50e-6, (3, 500)) + o[:, None]
    header = to_c_header(
        a, o, sensor_id="FG-7", created="2026-03-01", source_sha256=SHA, fixed_point=fmt
    )
    got = compile_and_run(tmp_path, header, v, fmt)
    assert got.shape == (6, 500)
    ta, to = to_fixed_point(a, fmt), to_fixed_point(o, fmt)  # type: ignore[arg-type]
    want = a @ (v - o[:, None])
    # Documented quantisation bound of the tables, plus float32 evaluation of the dequantised
    # tables (the same derivation as float_apply_bound, with the table values as A and o).
    quant = fixed_point_error_bound_t(ta, to, v)
    bound = quant + float_apply_bound(ta.values(), to.values(), v)
    err = np.abs(got[3:] - want)
    assert np.all(err <= bound), float(np.max(err / bound))
    # The float variant of the same header is unaffected by the tables.
    assert np.all(np.abs(got[:3] - want) <= float_apply_bound(a, o, v))
    if fmt == "q15":
        # Quantisation really happened and the bound is not vacuous: the worst of 500 random
        # vectors reaches a sizeable fraction of the worst case (uniform rounding errors).
        assert float(np.max(err / quant)) > 0.05


@needs_cc
def test_header_compiles_as_cpp_and_with_b_aliasing_v(tmp_path: Path) -> None:
    cxx = shutil.which("c++")
    m, o = random_sensor(np.random.default_rng(3))
    a = np.linalg.inv(m)
    header = to_c_header(
        a, o, sensor_id="x", created="2026-03-01", source_sha256=SHA, fixed_point="q31"
    )
    (tmp_path / "fluxcal_cal.h").write_text(header, encoding="ascii")
    src = tmp_path / "alias.c"
    src.write_text(
        '#include <stdio.h>\n#include "fluxcal_cal.h"\n'
        "int main(void) { float v[3] = {0.5f, -0.25f, 0.125f}; fluxcal_apply(v, v);\n"
        ' printf("%.9e %.9e %.9e\\n", (double)v[0], (double)v[1], (double)v[2]); return 0; }\n',
        encoding="ascii",
    )
    assert CC is not None
    subprocess.run(
        [CC, *CFLAGS, "-o", str(tmp_path / "alias"), str(src)], check=True, capture_output=True
    )
    out = subprocess.run([str(tmp_path / "alias")], check=True, capture_output=True, text=True)
    got = np.array([float(x) for x in out.stdout.split()])
    vin = np.array([0.5, -0.25, 0.125])
    want = a @ (vin - o)
    assert np.all(np.abs(got - want) <= float_apply_bound(a, o, vin[:, None])[:, 0])
    if cxx is not None:  # C++ firmware (Arduino, mbed) includes the same header
        subprocess.run(
            [
                cxx,
                "-x",
                "c++",
                "-std=c++11",
                "-Wall",
                "-Wextra",
                "-Werror",
                "-pedantic",
                "-o",
                str(tmp_path / "alias_cpp"),
                str(src),
            ],
            check=True,
            capture_output=True,
        )


def test_header_states_model_units_and_metadata() -> None:
    m, o = random_sensor(np.random.default_rng(4))
    header = to_c_header(
        np.linalg.inv(m),
        o,
        sensor_id="FG-0042",
        created="2026-03-01T10:00:00Z",
        source_sha256=SHA.upper(),
        fixed_point="q15",
    )
    assert "B = A (V - o)" in header
    assert "B[j] = sum over i of A[j][i] * (V[i] - o[i])" in header
    assert "tesla per volt" in header and "volts" in header
    assert '#define FLUXCAL_SENSOR_ID "FG-0042"' in header
    assert '#define FLUXCAL_CREATED "2026-03-01T10:00:00Z"' in header
    assert f'#define FLUXCAL_SOURCE_SHA256 "{SHA}"' in header  # normalised to lower case
    assert "static inline void fluxcal_apply(const float v[3], float b[3])" in header
    assert "static const float fluxcal_a_t_per_v[3][3]" in header
    assert "static const int16_t fluxcal_a_q15[3][3]" in header
    assert "#ifndef FLUXCAL_FG_0042_CALIBRATION_H" in header
    assert header.isascii()


NASTY = ["*/", "/*", "\n", "\r", '"', "'", "\\", "??/", "#define X", "é", "µ", "\x00", "\t", "*"]
sensor_ids = st.one_of(
    st.text(min_size=1, max_size=120),
    st.lists(st.sampled_from([*NASTY, "FG", "-", " ", "1"]), min_size=1, max_size=30).map("".join),
).filter(lambda s: s.strip() != "")


@settings(max_examples=300, derandomize=True, database=None)
@given(sensor_id=sensor_ids, created=sensor_ids)
def test_any_text_keeps_the_header_structure(sensor_id: str, created: str) -> None:
    a = np.diag([1 / 2000.0, -1 / 2500.0, 1 / 3000.0])
    ref = to_c_header(a, np.zeros(3), sensor_id="REF", created="2026", source_sha256=SHA)
    got = to_c_header(a, np.zeros(3), sensor_id=sensor_id, created=created, source_sha256=SHA)
    assert got.isascii()
    assert got.count("\n") == ref.count("\n")  # no line injected
    assert got.count("*/") == ref.count("*/") and got.count("/*") == ref.count("/*")
    assert got.count('"') == ref.count('"')
    assert "\\" not in got and "??" not in got
    assert got.count("#") == ref.count("#")
    clean = sanitize_text(sensor_id)
    assert f'#define FLUXCAL_SENSOR_ID "{clean}"' in got
    assert len(clean) <= 80
    ident = c_identifier_part(clean)
    assert ident and all(c.isascii() and (c.isupper() or c.isdigit() or c == "_") for c in ident)
    assert "__" not in ident and not ident.startswith("_") and not ident.endswith("_")


@needs_cc
@settings(
    max_examples=25,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(sensor_id=sensor_ids)
def test_any_sensor_id_compiles_and_reads_back_sanitised(tmp_path: Path, sensor_id: str) -> None:
    a = np.diag([1 / 2000.0, -1 / 2500.0, 1 / 3000.0])
    header = to_c_header(
        a,
        np.zeros(3),
        sensor_id=sensor_id,
        created="2026-03-01",
        source_sha256=SHA,
        fixed_point="q15",
    )
    (tmp_path / "fluxcal_cal.h").write_text(header, encoding="ascii")
    src = tmp_path / "probe.c"
    src.write_text(
        '#include "fluxcal_cal.h"\nconst char *probe = FLUXCAL_SENSOR_ID;\n', encoding="ascii"
    )
    assert CC is not None
    subprocess.run([CC, *CFLAGS, "-fsyntax-only", str(src)], check=True, capture_output=True)
    pre = subprocess.run([CC, "-E", "-P", str(src)], check=True, capture_output=True, text=True)
    line = next(s for s in pre.stdout.splitlines() if s.startswith("const char *probe"))
    assert line == f'const char *probe = "{sanitize_text(sensor_id)}";'


@settings(max_examples=200, derandomize=True, database=None)
@given(
    values=st.lists(
        st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_subnormal=False),
        min_size=1,
        max_size=9,
    ),
    fmt=st.sampled_from(["q15", "q31"]),
)
def test_fixed_point_uses_smallest_exponent_that_fits(values: list[float], fmt: str) -> None:
    x = np.array(values)
    t = to_fixed_point(x, fmt)  # type: ignore[arg-type]
    limit = 2 ** (t.bits - 1) - 1
    assert np.all(np.abs(t.mantissa) <= limit)
    assert np.all(np.abs(t.values() - x) <= t.max_error)
    peak = float(np.max(np.abs(x)))
    if peak > 0:
        assert peak <= limit * 2.0**t.exponent
        assert peak > limit * 2.0 ** (t.exponent - 1)  # one exponent lower would overflow
        assert t.max_error < peak / limit
    else:
        assert t.exponent == -(t.bits - 1) and np.all(t.mantissa == 0)


def test_json_text_maps_back_to_the_model() -> None:
    rng = np.random.default_rng(11)
    m, o = random_sensor(rng)
    a = np.linalg.inv(m)
    sid = 'FG "7" \\ é */'
    doc = json.loads(
        to_json_text(
            a, o, sensor_id=sid, created="2026-03-01", source_sha256=SHA, fixed_point="q31"
        )
    )
    assert doc["schema"] == "fluxcal.firmware/1"
    assert doc["sensor_id"] == sid  # JSON keeps the exact id, escaped
    assert doc["source_sha256"] == SHA
    a_back = np.array(doc["transfer_matrix_t_per_v"])
    o_back = np.array(doc["offset_v"])
    assert np.array_equal(a_back, a) and np.array_equal(o_back, o)  # full double precision
    v = m @ rng.normal(0, 50e-6, (3, 10)) + o[:, None]
    np.testing.assert_allclose(
        a_back @ (v - o_back[:, None]), np.linalg.solve(m, v - o[:, None]), rtol=1e-12, atol=1e-18
    )
    fp = doc["fixed_point"]
    assert fp["format"] == "q31"
    a_q = np.ldexp(
        np.array(fp["transfer_matrix_mantissa"], dtype=float), fp["transfer_matrix_exponent"]
    )
    assert np.all(np.abs(a_q - a) <= 2.0 ** (fp["transfer_matrix_exponent"] - 1))
    o_q = np.ldexp(np.array(fp["offset_mantissa"], dtype=float), fp["offset_exponent"])
    assert np.all(np.abs(o_q - o) <= 2.0 ** (fp["offset_exponent"] - 1))


def test_csv_text_maps_back_to_the_model() -> None:
    rng = np.random.default_rng(12)
    m, o = random_sensor(rng)
    a = np.linalg.inv(m)
    text = to_csv_text(
        a, o, sensor_id="FG\n7,8", created="2026-03-01", source_sha256=SHA, fixed_point="q15"
    )
    comments = [line for line in text.splitlines() if line.startswith("#")]
    assert any(line == "# sensor_id: FG_7,8" for line in comments)
    rows = list(
        csv.reader(
            io.StringIO("\n".join(line for line in text.splitlines() if not line.startswith("#")))
        )
    )
    assert rows[0] == ["quantity", "v1", "v2", "v3"]
    table = {r[0]: r[1:] for r in rows[1:]}
    assert all(len(r) == 4 for r in rows)
    a_back = np.array([[float(x) for x in table[f"a_{c}_t_per_v"]] for c in "xyz"])
    o_back = np.array([float(x) for x in table["offset_v"]])
    assert np.array_equal(a_back, a) and np.array_equal(o_back, o)
    e_a = int(table["a_q15_exponent"][0])
    e_o = int(table["offset_q15_exponent"][0])
    a_q = np.array([[int(x) for x in table[f"a_{c}_q15"]] for c in "xyz"]) * 2.0**e_a
    o_q = np.array([int(x) for x in table["offset_q15"]]) * 2.0**e_o
    assert np.all(np.abs(a_q - a) <= 2.0 ** (e_a - 1))
    assert np.all(np.abs(o_q - o) <= 2.0 ** (e_o - 1))


@pytest.mark.parametrize("export", [to_c_header, to_json_text, to_csv_text])
def test_bad_input_raises_typed_errors(export) -> None:  # type: ignore[no-untyped-def]
    a = np.diag([1 / 2000.0, 1 / 2500.0, 1 / 3000.0])
    ok = {"sensor_id": "FG", "created": "2026-03-01", "source_sha256": SHA}
    with pytest.raises(ExportInputError, match="64 hex digits"):
        export(a, np.zeros(3), **{**ok, "source_sha256": "abc"})
    with pytest.raises(ExportInputError, match="sensor_id"):
        export(a, np.zeros(3), **{**ok, "sensor_id": "  "})
    with pytest.raises(ExportInputError, match="created"):
        export(a, np.zeros(3), **{**ok, "created": ""})
    with pytest.raises(ExportInputError, match="q15"):
        export(a, np.zeros(3), **ok, fixed_point="q7")
    with pytest.raises(ShapeError, match=r"\(3, 3\)"):
        export(a[:2], np.zeros(3), **ok)
    with pytest.raises(ShapeError, match="offset_v"):
        export(a, np.zeros(4), **ok)
    with pytest.raises(NonFiniteError, match="a_t_per_v"):
        export(np.where(np.eye(3) > 0, np.nan, 0.0), np.zeros(3), **ok)
    with pytest.raises(IllConditionedError, match="condition number"):
        export(np.diag([1e-3, 1e-3, 1e-9]), np.zeros(3), **ok)
