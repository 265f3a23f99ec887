"""Firmware export: the calibration as a C header, JSON text or CSV text (strings, no file I/O).

Every format carries the same model, ``B = A (V - o)`` (package docstring): ``A`` (3, 3) T/V,
row ``j`` = lab component x, y, z of the field, column ``i`` = sensor output 1, 2, 3; ``o`` (3,)
volts, entry ``i`` = output ``i + 1``; so ``B[j] = sum_i A[j][i] * (V[i] - o[i])``. docs/export.md
describes each format.

Fixed point
-----------
``fixed_point="q15"`` or ``"q31"`` adds integer tables: each table (A, and separately o) is a set
of signed integer mantissas sharing one power-of-two exponent, ``value = mantissa * 2**exponent``
(block floating point). The exponent is the smallest integer for which the table's largest
magnitude fits, ``max|x| <= (2**(bits - 1) - 1) * 2**exponent`` with bits = 16 or 32, so the
mantissas use the full range [-(2**15 - 1), 2**15 - 1] (resp. 2**31 - 1) and never overflow.
Rounding to nearest gives ``|x - mantissa * 2**exponent| <= 2**(exponent - 1)`` per element, less
than ``max|x| / (2**(bits - 1) - 1)``. An all-zero table gets the exponent ``-(bits - 1)``.
Through the model this bounds the field error of the integer tables by

    |dB_j| <= 2**(e_A - 1) * sum_i |V_i - o_i|  +  2**(e_o - 1) * sum_i |A_q[j][i] 2**e_A|

(``fixed_point_error_bound_t``).

Sanitising
----------
Text that reaches the C header or a CSV comment (sensor id, date) is reduced to printable ASCII
letters, digits, space and ``- _ . : , + = @ ( ) [ ] /``; every other character, including ``*``,
quotes, backslashes, ``?`` (trigraphs), control characters and non-ASCII, becomes ``_``, and the
text is cut to 80 characters. So no input can close a comment, end a string literal, continue a
line or inject a directive. The include guard is derived from the sanitised id (upper case,
``[A-Z0-9_]`` only). The JSON keeps the exact strings: ``json`` escapes them.
"""

from __future__ import annotations

import json
import math
import re
import string
from dataclasses import dataclass
from datetime import date, datetime
from typing import Literal

import numpy as np
import numpy.typing as npt

from calibration._checks import as_array, require_finite
from calibration.errors import CalibrationError, IllConditionedError
from calibration.results import FloatArray

FixedPointFormat = Literal["q15", "q31"]
FIXED_POINT_BITS: dict[str, int] = {"q15": 16, "q31": 32}
EXPORT_SCHEMA_JSON = "fluxcal.firmware/1"
EXPORT_SCHEMA_CSV = "fluxcal.firmware-csv/1"
MAX_TEXT_LENGTH = 80
MAX_CONDITION = 1.0e3
"""Largest accepted condition number of A (the solvers' limit for M; cond(A) = cond(M))."""

_SAFE_CHARS = frozenset(string.ascii_letters + string.digits + " -_.:,+=@()[]/")
_MODEL_LINES = (
    "Model: B = A (V - o)",
    "  V  sensor outputs 1, 2, 3, volts",
    "  o  offsets, volts; entry i belongs to output i + 1",
    "  A  transfer matrix, tesla per volt, row-major [row j][column i]:",
    "     row j = lab component x, y, z of B (j = 0, 1, 2), column i = output i + 1",
    "  B  calibrated field, tesla, lab frame x, y, z",
    "  B[j] = sum over i of A[j][i] * (V[i] - o[i])",
)


class ExportInputError(CalibrationError):
    """An export argument (sensor id, date, hash, format) is missing or malformed."""


@dataclass(frozen=True, eq=False)
class FixedPointTable:
    """Integer mantissas sharing one power-of-two exponent: value = mantissa * 2**exponent.

    Attributes:
        fmt: "q15" (int16 mantissas) or "q31" (int32 mantissas).
        mantissa: integer array of the table's shape.
        exponent: the shared power-of-two exponent.
    """

    fmt: str
    mantissa: npt.NDArray[np.int64]
    exponent: int

    @property
    def bits(self) -> int:
        """Return the mantissa width in bits (16 or 32)."""
        return FIXED_POINT_BITS[self.fmt]

    @property
    def scale(self) -> float:
        """Return 2**exponent, the value of one mantissa step."""
        return math.ldexp(1.0, self.exponent)

    @property
    def max_error(self) -> float:
        """Return the largest rounding error per element, 2**(exponent - 1)."""
        return math.ldexp(1.0, self.exponent - 1)

    def values(self) -> FloatArray:
        """Return the dequantised table, mantissa * 2**exponent, as float64."""
        return np.ldexp(self.mantissa.astype(np.float64), self.exponent)


def to_fixed_point(values: npt.ArrayLike, fmt: FixedPointFormat) -> FixedPointTable:
    """Return ``values`` (any shape, finite) as integer mantissas with one shared exponent."""
    if fmt not in FIXED_POINT_BITS:
        raise ExportInputError(f"fixed_point must be None, 'q15' or 'q31', got {fmt!r}")
    x = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise ExportInputError("a fixed-point table must hold finite values only")
    limit = 2 ** (FIXED_POINT_BITS[fmt] - 1) - 1
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak == 0.0:
        exponent = -(FIXED_POINT_BITS[fmt] - 1)
    else:
        exponent = math.ceil(math.log2(peak / limit))
        # log2 is inexact: settle on the smallest exponent that fits, by exact comparisons.
        while peak > math.ldexp(limit, exponent):
            exponent += 1
        while peak <= math.ldexp(limit, exponent - 1):
            exponent -= 1
    mantissa = np.rint(np.ldexp(x, -exponent)).astype(np.int64)
    return FixedPointTable(fmt=fmt, mantissa=mantissa, exponent=exponent)


def fixed_point_error_bound_t(
    a_table: FixedPointTable, offset_table: FixedPointTable, v_v: npt.ArrayLike
) -> FloatArray:
    """Return the (3, N) bound on |B_exact - B_tables| in tesla for (3, N) outputs ``v_v`` volts.

    B_exact uses the matrix and offsets before quantisation; B_tables the dequantised tables
    (both in exact arithmetic): ``2**(e_A-1) sum_i |V_i - o_i| + 2**(e_o-1) sum_i |A_q 2**e_A|``.
    The exact offsets are within ``offset_table.max_error`` of the table values, which the bound
    uses for ``|V_i - o_i|``.
    """
    v = as_array(v_v, "v_v", (3, None))
    o = offset_table.values()
    a = a_table.values()
    d = np.abs(v - o[:, None]) + offset_table.max_error
    return (
        a_table.max_error * d.sum(axis=0)[None, :]
        + offset_table.max_error * np.sum(np.abs(a), axis=1)[:, None]
    )


def sanitize_text(text: str, max_length: int = MAX_TEXT_LENGTH) -> str:
    """Return ``text`` reduced to the safe ASCII set (others become '_'), cut to max_length."""
    clean = "".join(c if c in _SAFE_CHARS else "_" for c in text).strip()
    if len(clean) > max_length:
        clean = clean[: max_length - 3].rstrip() + "..."
    return clean


def c_identifier_part(text: str, max_length: int = 40) -> str:
    """Return ``text`` as an upper-case [A-Z0-9_] fragment without '__' (for include guards)."""
    ident = re.sub(r"[^A-Z0-9]+", "_", text.upper()).strip("_")
    return ident[:max_length].rstrip("_") or "UNNAMED"


def _metadata(sensor_id: object, created: object, source_sha256: object) -> tuple[str, str, str]:
    """Return (sensor_id, created, sha256) as checked strings (not yet sanitised)."""
    if not isinstance(sensor_id, str) or not sensor_id.strip():
        raise ExportInputError(
            f"sensor_id must be a non-empty string, got {sensor_id!r}; pass the sensor's serial"
        )
    if isinstance(created, datetime | date):
        created = created.isoformat()
    if not isinstance(created, str) or not created.strip():
        raise ExportInputError(
            f"created must be a non-empty date string (ISO 8601) or a datetime, got {created!r}"
        )
    if not isinstance(source_sha256, str) or not re.fullmatch(r"[0-9a-fA-F]{64}", source_sha256):
        raise ExportInputError(
            f"source_sha256 must be the 64 hex digits of the calibration.json's SHA-256, got "
            f"{source_sha256!r}; compute it with hashlib.sha256(file_bytes).hexdigest()"
        )
    return sensor_id, created, source_sha256.lower()


def _checked_model(
    a_t_per_v: npt.ArrayLike, offset_v: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Return (A, o) checked for shape, finiteness and conditioning."""
    a = as_array(a_t_per_v, "a_t_per_v", (3, 3))
    require_finite(a, "a_t_per_v", ("row x", "row y", "row z"))
    o = as_array(offset_v, "offset_v", (3,))
    require_finite(o, "offset_v")
    s = np.linalg.svd(a, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if not cond <= MAX_CONDITION:
        raise IllConditionedError(
            f"a_t_per_v has condition number {cond:.3g} > {MAX_CONDITION:g} (threshold): it is "
            "not the transfer matrix of a working tri-axis sensor; export only a matrix that "
            "passed the calibration's checks"
        )
    return a, o


def _fixed_tables(
    a: FloatArray, o: FloatArray, fixed_point: str | None
) -> tuple[FixedPointTable, FixedPointTable] | None:
    if fixed_point is None:
        return None
    if fixed_point not in FIXED_POINT_BITS:
        raise ExportInputError(f"fixed_point must be None, 'q15' or 'q31', got {fixed_point!r}")
    return to_fixed_point(a, fixed_point), to_fixed_point(o, fixed_point)  # type: ignore[arg-type]


def _c_float(x: float) -> str:
    """Return a C float literal that denotes exactly float32(x)."""
    return np.format_float_scientific(np.float32(x), unique=True, exp_digits=2) + "f"


def _c_pow2(exponent: int) -> str:
    """Return a C float literal for 2**exponent (exact: the decimal rounds to it in float)."""
    return repr(math.ldexp(1.0, exponent)) + "f"


def to_c_header(
    a_t_per_v: npt.ArrayLike,
    offset_v: npt.ArrayLike,
    *,
    sensor_id: str,
    created: str | datetime | date,
    source_sha256: str,
    fixed_point: FixedPointFormat | None = None,
) -> str:
    """Return a C99 header with A (3, 3) T/V, o (3,) V and ``fluxcal_apply`` (docs/export.md).

    Raises:
        ShapeError, NonFiniteError, IllConditionedError: a bad matrix or offset.
        ExportInputError: an empty sensor id or date, a malformed hash, an unknown format.
    """
    a, o = _checked_model(a_t_per_v, offset_v)
    sid, when, sha = _metadata(sensor_id, created, source_sha256)
    tables = _fixed_tables(a, o, fixed_point)
    sid_text, when_text = sanitize_text(sid), sanitize_text(when)
    guard = f"FLUXCAL_{c_identifier_part(sid_text)}_CALIBRATION_H"

    def comment(lines: list[str] | tuple[str, ...]) -> list[str]:
        return ["/*"] + [f" * {line}".rstrip() for line in lines] + [" */"]

    head = [
        f"fluxcal calibration of sensor {sid_text}",
        "",
        *_MODEL_LINES,
        "",
        f"sensor id:  {sid_text}",
        f"created:    {when_text}",
        f"source:     calibration.json, SHA-256 {sha}",
        "Generated by fluxcal; do not edit. Needs C99 (static inline).",
    ]
    out: list[str] = comment(head)
    out += [f"#ifndef {guard}", f"#define {guard}", ""]
    if tables is not None:
        out += ["#include <stdint.h>", ""]
    out += [
        f'#define FLUXCAL_SENSOR_ID "{sid_text}"',
        f'#define FLUXCAL_CREATED "{when_text}"',
        f'#define FLUXCAL_SOURCE_SHA256 "{sha}"',
        "",
        "/* A, tesla per volt: [row j = lab x, y, z][column i = output 1, 2, 3] */",
        "static const float fluxcal_a_t_per_v[3][3] = {",
    ]
    for j, name in enumerate("xyz"):
        row = ", ".join(_c_float(x) for x in a[j])
        out.append(f"    {{{row}}}{',' if j < 2 else ''} /* {name} */")
    out += [
        "};",
        "",
        "/* o, volts: [i] = offset of output i + 1 */",
        f"static const float fluxcal_offset_v[3] = {{{', '.join(_c_float(x) for x in o)}}};",
        "",
        "/* Apply the calibration: v[3] raw outputs 1, 2, 3 in volts -> b[3] field in tesla,",
        " * lab x, y, z. b may be the same array as v. */",
        "static inline void fluxcal_apply(const float v[3], float b[3])",
        "{",
        "    const float d0 = v[0] - fluxcal_offset_v[0];",
        "    const float d1 = v[1] - fluxcal_offset_v[1];",
        "    const float d2 = v[2] - fluxcal_offset_v[2];",
    ]
    for j in range(3):
        out.append(
            f"    b[{j}] = fluxcal_a_t_per_v[{j}][0] * d0 + fluxcal_a_t_per_v[{j}][1] * d1"
            f" + fluxcal_a_t_per_v[{j}][2] * d2;"
        )
    out.append("}")
    if tables is not None:
        out += ["", *_c_fixed_point(*tables)]
    out += ["", f"#endif /* {guard} */", ""]
    return "\n".join(out)


def _c_fixed_point(ta: FixedPointTable, to: FixedPointTable) -> list[str]:
    """Return the header lines of the integer tables and their reference apply function."""
    q = ta.fmt
    ctype = f"int{ta.bits}_t"
    a_name, o_name = f"fluxcal_a_{q}", f"fluxcal_offset_{q}"
    a_scale, o_scale = f"FLUXCAL_A_{q.upper()}_SCALE_T_PER_V", f"FLUXCAL_OFFSET_{q.upper()}_SCALE_V"
    lines = [
        "/*",
        f" * Fixed point ({q}): {ctype} mantissas, one power-of-two exponent per table,",
        f" *   A[j][i] = {a_name}[j][i] * 2^{ta.exponent} T/V, |error| <= 2^{ta.exponent - 1}"
        f" = {ta.max_error:.6g} T/V",
        f" *   o[i] = {o_name}[i] * 2^{to.exponent} V, |error| <= 2^{to.exponent - 1}"
        f" = {to.max_error:.6g} V",
        " * Each exponent is the smallest that fits the table's largest magnitude in",
        f" * +/-{2 ** (ta.bits - 1) - 1}. Field error of the tables, per component j:",
        f" *   |dB_j| <= 2^{ta.exponent - 1} * sum_i |V_i - o_i|"
        f" + 2^{to.exponent - 1} * sum_i |{a_name}[j][i] * 2^{ta.exponent}|",
        " */",
        f"#define FLUXCAL_A_{q.upper()}_EXPONENT ({ta.exponent})",
        f"#define FLUXCAL_OFFSET_{q.upper()}_EXPONENT ({to.exponent})",
        f"#define {a_scale} ({_c_pow2(ta.exponent)})",
        f"#define {o_scale} ({_c_pow2(to.exponent)})",
        "",
        f"static const {ctype} {a_name}[3][3] = {{",
    ]
    for j, name in enumerate("xyz"):
        row = ", ".join(str(int(m)) for m in ta.mantissa[j])
        lines.append(f"    {{{row}}}{',' if j < 2 else ''} /* {name} */")
    lines += [
        "};",
        f"static const {ctype} {o_name}[3] = {{{', '.join(str(int(m)) for m in to.mantissa)}}};",
        "",
        f"/* Reference use of the {q} tables (dequantised in float): v[3] volts -> b[3] tesla. */",
        f"static inline void fluxcal_apply_{q}(const float v[3], float b[3])",
        "{",
    ]
    for i in range(3):
        lines.append(f"    const float d{i} = v[{i}] - (float){o_name}[{i}] * {o_scale};")
    for j in range(3):
        lines.append(
            f"    b[{j}] = ((float){a_name}[{j}][0] * d0 + (float){a_name}[{j}][1] * d1"
            f" + (float){a_name}[{j}][2] * d2) * {a_scale};"
        )
    lines.append("}")
    return lines


def to_json_text(
    a_t_per_v: npt.ArrayLike,
    offset_v: npt.ArrayLike,
    *,
    sensor_id: str,
    created: str | datetime | date,
    source_sha256: str,
    fixed_point: FixedPointFormat | None = None,
) -> str:
    """Return the calibration as JSON text (schema "fluxcal.firmware/1", docs/export.md)."""
    a, o = _checked_model(a_t_per_v, offset_v)
    sid, when, sha = _metadata(sensor_id, created, source_sha256)
    tables = _fixed_tables(a, o, fixed_point)
    doc: dict[str, object] = {
        "schema": EXPORT_SCHEMA_JSON,
        "model": "B = A (V - o)",
        "layout": (
            "transfer_matrix_t_per_v[j][i]: row j = lab component x, y, z of B; column i = "
            "sensor output i + 1; offset_v[i] = offset of output i + 1; "
            "B[j] = sum_i A[j][i] * (V[i] - offset_v[i])"
        ),
        "units": {"transfer_matrix": "T/V", "offset": "V", "outputs": "V", "field": "T"},
        "sensor_id": sid,
        "created": when,
        "source_sha256": sha,
        "transfer_matrix_t_per_v": a.tolist(),
        "offset_v": o.tolist(),
    }
    if tables is not None:
        ta, to = tables
        doc["fixed_point"] = {
            "format": ta.fmt,
            "rule": "value = mantissa * 2**exponent",
            "transfer_matrix_mantissa": ta.mantissa.tolist(),
            "transfer_matrix_exponent": ta.exponent,
            "offset_mantissa": to.mantissa.tolist(),
            "offset_exponent": to.exponent,
        }
    return json.dumps(doc, indent=2, ensure_ascii=True, allow_nan=False) + "\n"


def to_csv_text(
    a_t_per_v: npt.ArrayLike,
    offset_v: npt.ArrayLike,
    *,
    sensor_id: str,
    created: str | datetime | date,
    source_sha256: str,
    fixed_point: FixedPointFormat | None = None,
) -> str:
    """Return the calibration as CSV text: '#' comment lines, then a 4-column table.

    Columns ``quantity,v1,v2,v3`` (outputs 1, 2, 3); rows ``a_x_t_per_v``, ``a_y_t_per_v``,
    ``a_z_t_per_v`` (the rows of A) and ``offset_v``; with fixed point also the mantissa rows and
    the exponent rows (the exponent repeated in each column). See docs/export.md.
    """
    a, o = _checked_model(a_t_per_v, offset_v)
    sid, when, sha = _metadata(sensor_id, created, source_sha256)
    tables = _fixed_tables(a, o, fixed_point)
    lines = [
        f"# fluxcal calibration export, schema {EXPORT_SCHEMA_CSV}",
        "# model: B = A (V - o); B[j] = sum_i A[j][i] * (V[i] - o[i])",
        "# columns v1, v2, v3 = sensor outputs 1, 2, 3; rows a_x, a_y, a_z = the rows of A",
        "# (lab components x, y, z of B) in T/V; row offset_v = o of each output in V",
        f"# sensor_id: {sanitize_text(sid)}",
        f"# created: {sanitize_text(when)}",
        f"# source_sha256: {sha}",
    ]
    if tables is not None:
        q = tables[0].fmt
        lines.append(
            f"# fixed point {q}: value = mantissa * 2**exponent; rows a_*_{q} and offset_{q} "
            f"are mantissas, rows a_{q}_exponent and offset_{q}_exponent the exponents"
        )
    lines.append("quantity,v1,v2,v3")
    for j, name in enumerate("xyz"):
        lines.append(f"a_{name}_t_per_v," + ",".join(repr(float(x)) for x in a[j]))
    lines.append("offset_v," + ",".join(repr(float(x)) for x in o))
    if tables is not None:
        ta, to = tables
        q = ta.fmt
        for j, name in enumerate("xyz"):
            lines.append(f"a_{name}_{q}," + ",".join(str(int(m)) for m in ta.mantissa[j]))
        lines.append(f"offset_{q}," + ",".join(str(int(m)) for m in to.mantissa))
        lines.append(f"a_{q}_exponent," + ",".join([str(ta.exponent)] * 3))
        lines.append(f"offset_{q}_exponent," + ",".join([str(to.exponent)] * 3))
    return "\n".join(lines) + "\n"
