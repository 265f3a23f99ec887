"""Read measurements made elsewhere (CSV) into the same step records the bench produces.

Headers (SI units, one header line, comma-separated, ``#`` comment lines allowed):

- reference: ``bx_t,by_t,bz_t,v1_v,v2_v,v3_v``; one row per sample or per averaged state, the
  applied coil field in tesla. Consecutive rows with the same field form one state.
- sweep: ``t_s,axis,b_t,v1_v,v2_v,v3_v``; axis is x, y or z.
- noise: ``t_s,v1_v,v2_v,v3_v``; uniformly sampled.
- azimuth: ``angle_deg,v1_v,v2_v,v3_v``; consecutive rows at the same angle form one state.
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np

from app.procedure.recording import StateRecord, StepRecord
from instruments.errors import ConfigError
from instruments.tomlconfig import check_input_file

HEADERS = {
    "reference": ["bx_t", "by_t", "bz_t", "v1_v", "v2_v", "v3_v"],
    "sweep": ["t_s", "axis", "b_t", "v1_v", "v2_v", "v3_v"],
    "noise": ["t_s", "v1_v", "v2_v", "v3_v"],
    "azimuth": ["angle_deg", "v1_v", "v2_v", "v3_v"],
}
MAX_ROWS = 20_000_000


def read_rows(path: str | Path, kind: str) -> list[list[str]]:
    """Read a CSV file of ``kind`` and check its header; return the data rows as strings."""
    path = Path(path)
    check_input_file(path, f"{kind} CSV")  # no FIFO, device or directory
    try:
        handle = path.open(newline="", encoding="utf-8-sig")  # spreadsheets write a BOM
    except OSError as exc:
        raise ConfigError(f"cannot read {kind} CSV {path}: {exc.strerror}.") from None
    with handle:
        lines = (line for line in handle if not line.lstrip().startswith("#"))
        reader = csv.reader(lines)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ConfigError(f"{kind} CSV {path} is empty.") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ConfigError(f"{kind} CSV {path} is not readable CSV text: {exc}.") from None
        if header != HEADERS[kind]:
            raise ConfigError(
                f"{kind} CSV {path} has the header {','.join(header)!r}; it must be "
                f"{','.join(HEADERS[kind])!r} (SI units: tesla, volts, seconds, degrees)."
            )
        rows = []
        try:
            for row in reader:
                if not row:
                    continue
                if len(row) != len(header):
                    raise ConfigError(
                        f"{kind} CSV {path} line {reader.line_num}: {len(row)} columns, "
                        f"expected {len(header)}."
                    )
                rows.append(row)
                if len(rows) > MAX_ROWS:
                    raise ConfigError(f"{kind} CSV {path} has more than {MAX_ROWS} rows.")
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ConfigError(f"{kind} CSV {path} is not readable CSV text: {exc}.") from None
    if not rows:
        raise ConfigError(f"{kind} CSV {path} has a header but no data rows.")
    return rows


def _floats(rows: list[list[str]], cols: list[int], path: str | Path, kind: str) -> np.ndarray:
    try:
        arr = np.array([[float(r[c]) for c in cols] for r in rows], dtype=np.float64)
    except ValueError as exc:
        raise ConfigError(f"{kind} CSV {path}: a value is not a number ({exc}).") from None
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0]) + 2
        raise ConfigError(f"{kind} CSV {path}: NaN or inf in data row near line {bad}.")
    return arr


def _runs(keys: np.ndarray) -> list[tuple[int, int]]:
    """Return (start, stop) of runs of identical consecutive rows of ``keys``."""
    change = np.any(np.diff(keys, axis=0) != 0, axis=1)
    edges = [0, *(np.flatnonzero(change) + 1).tolist(), len(keys)]
    return list(itertools.pairwise(edges))


def state_label(field_t: np.ndarray, k: int) -> str:
    """Name a reference state by its field: "+x" .. "-z" on an axis, "zero<k>" at zero field.

    The analysis recognises +/-axes sets (the reversal and the paper's method) and zero-field
    states (the drift correction) by these names, as it does for the bench's own records.
    """
    magnitude = float(np.linalg.norm(field_t))
    if magnitude == 0.0:
        return f"zero{k}"
    j = int(np.argmax(np.abs(field_t)))
    if abs(field_t[j]) >= magnitude * (1 - 1e-9):
        return ("+" if field_t[j] > 0 else "-") + "xyz"[j]
    return f"dir{k}"


def records_from_csv(csvs: dict[str, str | None]) -> dict[str, StepRecord]:
    """Build step records from the CSV files given (reference at least)."""
    records: dict[str, StepRecord] = {}
    if path := csvs.get("reference"):
        rows = read_rows(path, "reference")
        data = _floats(rows, list(range(6)), path, "reference")
        rec = StepRecord(
            "reference",
            rate_hz=1.0,
            raw_v=data[:, 3:].T.copy(),
            b_t=data[:, :3].T.copy(),
            t_s=np.arange(len(data), dtype=np.float64),
        )
        for k, (a, b) in enumerate(_runs(data[:, :3])):
            label = state_label(data[a, :3], k)
            rec.states.append(StateRecord(label, a, b, field_t=data[a, :3].copy()))
        rec.status = "complete"
        records["reference"] = rec
    if path := csvs.get("sweep"):
        rows = read_rows(path, "sweep")
        axes = [r[1].strip().lower() for r in rows]
        for a in set(axes) - {"x", "y", "z"}:
            raise ConfigError(f"sweep CSV {path}: axis {a!r}; use x, y or z.")
        data = _floats(rows, [0, 2, 3, 4, 5], path, "sweep")
        codes = np.array([[("x", "y", "z").index(a)] for a in axes], dtype=np.float64)
        b = np.zeros((3, len(rows)))
        b[codes[:, 0].astype(int), np.arange(len(rows))] = data[:, 1]
        rec = StepRecord(
            "sweep",
            rate_hz=_rate(data[:, 0], path, "sweep"),
            raw_v=data[:, 2:].T.copy(),
            b_t=b,
            t_s=data[:, 0].copy(),
        )
        for a, z in _runs(codes):
            rec.states.append(StateRecord(axes[a], a, z))
        rec.attrs["axes"] = [s.label for s in rec.states]
        rec.status = "complete"
        records["sweep"] = rec
    if path := csvs.get("noise"):
        rows = read_rows(path, "noise")
        data = _floats(rows, [0, 1, 2, 3], path, "noise")
        rate = _rate(data[:, 0], path, "noise", strict=True)
        rec = StepRecord(
            "noise",
            rate_hz=rate,
            raw_v=data[:, 1:].T.copy(),
            t_s=data[:, 0].copy(),
            b_t=np.zeros((3, len(rows))),
        )
        rec.states.append(StateRecord("coils-off", 0, len(rows)))
        rec.status = "complete"
        records["noise"] = rec
    if path := csvs.get("azimuth"):
        rows = read_rows(path, "azimuth")
        data = _floats(rows, [0, 1, 2, 3], path, "azimuth")
        rec = StepRecord(
            "azimuth",
            rate_hz=1.0,
            raw_v=data[:, 1:].T.copy(),
            t_s=np.arange(len(rows), dtype=np.float64),
            b_t=np.zeros((3, len(rows))),
        )
        for a, z in _runs(data[:, :1]):
            rec.states.append(
                StateRecord(f"{data[a, 0]:g}deg", a, z, angle_deg=float(data[a, 0]), site="earth")
            )
        rec.status = "complete"
        records["azimuth"] = rec
    return records


def _rate(t: np.ndarray, path: str | Path, kind: str, strict: bool = False) -> float:
    if len(t) < 2:
        raise ConfigError(f"{kind} CSV {path} needs at least two samples.")
    dt = np.diff(t)
    step = float(np.median(dt))
    if not step > 0:
        raise ConfigError(f"{kind} CSV {path}: t_s must increase.")
    if strict and np.max(np.abs(dt - step)) > 1e-3 * step:
        raise ConfigError(
            f"{kind} CSV {path} is not uniformly sampled (steps from {dt.min():g} to "
            f"{dt.max():g} s); resample it at a constant rate."
        )
    return 1.0 / step if math.isfinite(step) else 1.0
