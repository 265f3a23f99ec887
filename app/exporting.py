"""Read a calibration.json safely and turn it into firmware files (C header, JSON, CSV)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from instruments.errors import ConfigError
from instruments.tomlconfig import read_input_file

CALIBRATION_SCHEMA = "fluxcal.calibration/1"
MAX_CALIBRATION_BYTES = 10_000_000


def load_calibration(path: Path) -> tuple[dict[str, Any], str]:
    """Load and check a calibration.json; return (the dict, its exact text for hashing)."""
    raw = read_input_file(path, "calibration", MAX_CALIBRATION_BYTES)
    try:
        text = raw.decode("utf-8")
        data = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{path} is not valid JSON ({exc}); give the calibration.json "
            "that fluxcal calibrate wrote."
        ) from None
    except RecursionError:
        raise ConfigError(
            f"{path} nests its JSON too deeply to read; give the calibration.json that "
            "fluxcal calibrate wrote."
        ) from None
    check_calibration(data, str(path))
    return data, text


def check_calibration(data: Any, source: str) -> None:
    """Raise ConfigError unless ``data`` is a usable calibration (schema, A, offset)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a calibration is a JSON object, not {type(data).__name__}.")
    if data.get("schema") != CALIBRATION_SCHEMA:
        raise ConfigError(
            f"{source}: schema is {data.get('schema')!r}, expected {CALIBRATION_SCHEMA!r}."
        )
    a = _matrix(data, "transfer_matrix_t_per_v", (3, 3), source)
    _matrix(data, "offset_v", (3,), source)
    if abs(np.linalg.det(a)) == 0:
        raise ConfigError(f"{source}: transfer_matrix_t_per_v is singular.")


def _matrix(data: dict[str, Any], key: str, shape: tuple[int, ...], source: str) -> np.ndarray:
    if key not in data:
        raise ConfigError(f"{source}: the key {key!r} is missing.")
    try:
        arr = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: {key} must be numbers of shape {shape}.") from None
    if arr.shape != shape or not all(math.isfinite(x) for x in arr.ravel()):
        raise ConfigError(f"{source}: {key} must be finite numbers of shape {shape}.")
    return arr


def export_text(
    calibration: dict[str, Any], fmt: str, fixed_point: str | None, source_text: str
) -> str:
    """Return the firmware export of ``calibration`` in ``fmt`` ("c", "json", "csv")."""
    from calibration import export

    a = np.asarray(calibration["transfer_matrix_t_per_v"], dtype=np.float64)
    o = np.asarray(calibration["offset_v"], dtype=np.float64)
    meta = dict(
        sensor_id=str(calibration.get("sensor_id", "")),
        created=str(calibration.get("created", "")),
        source_sha256=hashlib.sha256(source_text.encode()).hexdigest(),
    )
    if fmt == "c":
        return export.to_c_header(a, o, fixed_point=fixed_point, **meta)
    if fixed_point is not None:
        raise ConfigError("--fixed-point applies to the C header (--format c) only.")
    if fmt == "json":
        return export.to_json_text(a, o, **meta)
    if fmt == "csv":
        return export.to_csv_text(a, o, **meta)
    raise ConfigError(f"unknown export format {fmt!r}; use c, json or csv.")
