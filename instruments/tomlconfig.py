"""Load TOML configuration into frozen dataclasses, naming the key on every error.

A section is a frozen dataclass whose fields carry defaults; a field may hold a nested section
dataclass, a number, a bool, a string, a ``Literal``, a fixed-length tuple of numbers, a tuple of
such tuples, or a union such as ``float | Literal["auto"]``. Unknown keys, wrong types and values
that fail a section's ``validate()`` raise ``ConfigError`` with the dotted key path and the fix.
No eval, no pickle: TOML is parsed by ``tomllib`` and only these types are built.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from instruments.errors import ConfigError

T = TypeVar("T")

MAX_CONFIG_BYTES = 1_000_000


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read and parse a TOML file; errors name the file and say what to fix."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} file {path} does not exist; check the path.") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} file {path}: {exc.strerror}.") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{what} file {path} is {len(raw)} bytes; a {what} file is small TOML.")
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{what} file {path} is not UTF-8 text; save it as UTF-8 TOML.") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file {path} is not valid TOML: {exc}.") from None


def build(cls: type[T], data: Any, where: str) -> T:
    """Build dataclass ``cls`` from a parsed TOML table, validating every key under ``where``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'the file'} must be a table of keys, not {_kind(data)}.")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        section = f"[{where}]" if where else "the top level"
        raise ConfigError(
            f"unknown key {_join(where, unknown[0])}; the keys of {section} are: "
            f"{', '.join(sorted(fields))}."
        )
    values = {}
    for name, value in data.items():
        values[name] = _coerce(hints[name], value, _join(where, name))
    obj = cls(**values)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError as exc:
            raise ConfigError(f"[{where}] {exc}" if where else str(exc)) from None
    return obj


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in get_args(hint):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(option, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where} = {value!r} is not valid: " + " or ".join(errors))
    if origin is Literal:
        allowed = get_args(hint)
        if value not in allowed:
            raise ConfigError(
                f"{where} = {value!r}; it must be one of {', '.join(map(repr, allowed))}."
            )
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, not {_kind(value)}.")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must have {len(args)} entries, not {len(value)}.")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in pairs)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, not {_kind(value)}.")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be a whole number, not {_kind(value)}.")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, not {_kind(value)}.")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, not {value}.")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, not {_kind(value)}.")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {where}")  # a programming error


def to_plain(obj: Any) -> Any:
    """Return a dataclass section as plain dicts, lists and numbers (for JSON and sessions)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    return obj


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _kind(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    return f"{type(value).__name__} {value!r}"
