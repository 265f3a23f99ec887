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
import os
import stat
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from instruments.errors import ConfigError

T = TypeVar("T")

MAX_CONFIG_BYTES = 1_000_000


def _open_regular(path: Path, what: str) -> int:
    """Open ``path`` for reading and return the descriptor, if it is a regular file.

    Opened without blocking and checked on the open descriptor, so a FIFO (which would wait for
    a writer), a device (/dev/zero never ends) or a directory is refused, not read.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        raise ConfigError(f"{what} file {path} does not exist; check the path.") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} file {path}: {exc.strerror}.") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ConfigError(
            f"{what} file {path} is not a regular file (a directory, a device or a pipe); "
            f"give the path of the {what} file."
        )
    return fd


def check_input_file(path: str | Path, what: str) -> int:
    """Raise ConfigError unless ``path`` is a readable regular file; return its size in bytes."""
    fd = _open_regular(Path(path), what)
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def read_input_file(path: str | Path, what: str, max_bytes: int) -> bytes:
    """Read a small input file whole; refuse what is not a regular file or exceeds max_bytes."""
    path = Path(path)
    fd = _open_regular(path, what)
    try:
        with os.fdopen(fd, "rb") as f:
            raw = f.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"cannot read {what} file {path}: {exc.strerror}.") from None
    if len(raw) > max_bytes:
        raise ConfigError(
            f"{what} file {path} is larger than {max_bytes} bytes; that is not a {what} file."
        )
    return raw


def parse_toml_text(text: str, what: str, source: str | Path) -> dict[str, Any]:
    """Parse TOML text; errors name the source and say what to fix."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file {source} is not valid TOML: {exc}.") from None
    except RecursionError:
        raise ConfigError(
            f"{what} file {source} nests arrays or tables too deeply to read; a {what} file "
            "needs at most a few levels."
        ) from None


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read and parse a TOML file; errors name the file and say what to fix."""
    path = Path(path)
    raw = read_input_file(path, what, MAX_CONFIG_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{what} file {path} is not UTF-8 text; save it as UTF-8 TOML.") from None
    return parse_toml_text(text, what, path)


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
