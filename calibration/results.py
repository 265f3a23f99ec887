"""A small JSON base for the calibration core's result types.

A result type is a frozen dataclass that mixes in :class:`JsonResult` and names its schema::

    @dataclass(frozen=True, eq=False)
    class SweepResult(JsonResult):
        SCHEMA: ClassVar[str] = "fluxcal.sweep/1"

        slope_v_per_t: FloatArray
        r_squared: float
        note: str | None = None

What the mixin gives:

- ``to_dict()``: a plain dict with ``"schema"`` first and one key per field. Arrays become nested
  lists, tuples lists, nested ``JsonResult`` fields dicts. Non-finite floats become the strings
  ``"nan"``, ``"inf"``, ``"-inf"``, so ``json.dumps(d, allow_nan=False)`` always works (the output
  is strict JSON that any parser reads).
- ``from_dict(d)``: checks the schema string and the keys (``SchemaError`` otherwise), and
  rebuilds each field from its type annotation: ``FloatArray`` (or ``X | None``) becomes a float64
  array again, a ``JsonResult`` subclass is rebuilt with its own ``from_dict``, ``tuple[...]``
  becomes a tuple, ``float`` accepts the non-finite strings, a ``Literal`` must be one of its
  values.
- ``to_json()`` / ``from_json(text)``: the same through ``json`` text (no file I/O here).
- ``__post_init__`` copies every array field to a read-only float64 array, so a frozen result
  really cannot change. A subclass that defines its own ``__post_init__`` must call
  ``super().__post_init__()``.
- ``__eq__`` compares the serialised form exactly, so ``from_dict(r.to_dict()) == r``.
  Declare the dataclass with ``eq=False`` so that this ``__eq__`` is not replaced by the dataclass
  one (which cannot compare arrays).

Bump the number after the slash in ``SCHEMA`` whenever a field changes meaning or is removed; an
old reader then refuses the new data with a clear message instead of misreading it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, ClassVar, Self

import numpy as np
import numpy.typing as npt

from calibration.errors import SchemaError

FloatArray = npt.NDArray[np.float64]
"""The array annotation result fields use; ``from_dict`` turns such fields back into arrays."""

_NONFINITE_TO_TEXT = {math.inf: "inf", -math.inf: "-inf"}
_TEXT_TO_NONFINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def encode_float(x: float) -> float | str:
    """Return ``x`` as a JSON-safe value: itself if finite, else "nan", "inf" or "-inf"."""
    x = float(x)
    if math.isnan(x):
        return "nan"
    return _NONFINITE_TO_TEXT.get(x, x)


def decode_float(value: object, where: str) -> float:
    """Return the float that ``encode_float`` wrote; ``where`` names the field for errors."""
    if isinstance(value, str):
        if value in _TEXT_TO_NONFINITE:
            return _TEXT_TO_NONFINITE[value]
        raise SchemaError(f"{where}: expected a number, got the string {value!r}")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SchemaError(f"{where}: expected a number, got {type(value).__name__}")
    return float(value)


def encode_array(a: npt.ArrayLike) -> Any:
    """Return an array as nested lists of JSON-safe floats (non-finite entries as strings)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0:
        return encode_float(float(arr))
    return [encode_array(row) for row in arr]


def decode_array(value: object, where: str) -> FloatArray:
    """Return the float64 array that ``encode_array`` wrote; ``where`` names the field."""

    def walk(v: object) -> Any:
        if isinstance(v, list):
            return [walk(x) for x in v]
        return decode_float(v, where)

    try:
        arr = np.array(walk(value), dtype=np.float64)
    except ValueError as exc:  # ragged nesting
        raise SchemaError(f"{where}: not a rectangular array of numbers ({exc})") from None
    return arr


def _encode(value: object) -> Any:
    if isinstance(value, JsonResult):
        return value.to_dict()
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, bool | str) or value is None:
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return encode_float(float(value))
    if isinstance(value, tuple | list):
        return [_encode(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _encode(v) for k, v in value.items()}
    raise TypeError(f"cannot serialise {type(value).__name__} in a result")


def _is_array_hint(hint: object) -> bool:
    return hint is np.ndarray or typing.get_origin(hint) is np.ndarray


def _decode(hint: object, value: object, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return _decode(rest[0], value, where)
        return value  # a union of plain JSON types: take the value as it is
    if _is_array_hint(hint):
        return decode_array(value, where)
    if isinstance(hint, type) and issubclass(hint, JsonResult):
        if not isinstance(value, dict):
            raise SchemaError(f"{where}: expected an object, got {type(value).__name__}")
        return hint.from_dict(value)
    if hint is float:
        return decode_float(value, where)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{where}: expected an integer, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise SchemaError(f"{where}: expected a list, got {type(value).__name__}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise SchemaError(f"{where}: expected {len(args)} entries, got {len(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_decode(a, v, f"{where}[{i}]") for i, (a, v) in pairs)
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise SchemaError(f"{where}: {value!r} is not one of {list(allowed)}")
        return value
    return value  # str, bool, dict of plain values


class JsonResult:
    """Mixin for frozen result dataclasses: strict-JSON round trip with a schema string."""

    SCHEMA: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                arr = np.array(value, dtype=np.float64, copy=True)
                arr.flags.writeable = False
                object.__setattr__(self, f.name, arr)

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-safe dict: ``"schema"`` first, then one key per field."""
        out: dict[str, Any] = {"schema": self.SCHEMA}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            out[f.name] = _encode(getattr(self, f.name))
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Rebuild a result from ``to_dict`` output; raise SchemaError on a wrong schema or keys."""
        if not isinstance(data, dict):
            raise SchemaError(f"{cls.__name__}: expected a dict, got {type(data).__name__}")
        schema = data.get("schema")
        if schema != cls.SCHEMA:
            raise SchemaError(
                f"{cls.__name__} reads schema {cls.SCHEMA!r} but the data says {schema!r}: "
                "it was written by another fluxcal version or is another kind of result; "
                "load it with the matching fluxcal version or recompute it from the raw data"
            )
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(fields) - {"schema"})
        if unknown:
            raise SchemaError(
                f"{cls.__name__} ({cls.SCHEMA}) has no field(s) {unknown}: the data does not "
                "match its schema; check that it was written by the same fluxcal version"
            )
        missing = [
            name
            for name, f in fields.items()
            if name not in data
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ]
        if missing:
            raise SchemaError(
                f"{cls.__name__} ({cls.SCHEMA}) is missing field(s) {missing}; "
                "the data is truncated or was edited by hand"
            )
        kwargs = {
            name: _decode(hints[name], data[name], f"{cls.__name__}.{name}")
            for name in fields
            if name in data
        }
        return cls(**kwargs)

    def to_json(self, indent: int | None = None) -> str:
        """Return the result as strict JSON text (no NaN tokens)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> Self:
        """Rebuild a result from ``to_json`` text; raise SchemaError on a wrong schema."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SchemaError(f"{cls.__name__}: not JSON text ({exc})") from None
        return cls.from_dict(data)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        assert isinstance(other, JsonResult)
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]
