"""Result types round-trip through strict JSON text with their schema, and refuse a wrong one."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest

from calibration.errors import CalibrationError, SchemaError
from calibration.geometry import AxisGeometry, axis_geometry
from calibration.results import FloatArray, JsonResult
from calibration.solvers import TransferResult, least_squares, paper_three_field


@dataclass(frozen=True, eq=False)
class Inner(JsonResult):
    SCHEMA: ClassVar[str] = "fluxcal.test-inner/1"

    values_v: FloatArray
    label: str


@dataclass(frozen=True, eq=False)
class Outer(JsonResult):
    SCHEMA: ClassVar[str] = "fluxcal.test-outer/2"

    matrix: FloatArray
    maybe: FloatArray | None
    ratio: float
    count: int
    inner: Inner
    pair: tuple[float, float]
    names: tuple[str, ...]
    note: str | None = None


def _outer() -> Outer:
    return Outer(
        matrix=np.array([[1.0, np.nan], [np.inf, -np.inf]]),
        maybe=None,
        ratio=float("nan"),
        count=3,
        inner=Inner(values_v=np.array([0.1, 1e-300, -2.5e12]), label="x"),
        pair=(1.5, float("inf")),
        names=("a", "b"),
    )


def test_round_trip_through_strict_json_text() -> None:
    original = _outer()
    text = json.dumps(original.to_dict(), allow_nan=False)  # strict JSON: no NaN tokens
    assert "NaN" not in text and "Infinity" not in text
    back = Outer.from_dict(json.loads(text))
    assert back == original
    assert isinstance(back.matrix, np.ndarray) and back.matrix.dtype == np.float64
    np.testing.assert_array_equal(back.matrix, original.matrix)  # NaN and inf kept
    assert back.maybe is None and np.isnan(back.ratio) and back.count == 3
    assert isinstance(back.inner, Inner) and back.inner.label == "x"
    np.testing.assert_array_equal(back.inner.values_v, original.inner.values_v)  # bit-exact
    assert back.pair == (1.5, float("inf")) and back.names == ("a", "b") and back.note is None
    assert Outer.from_json(original.to_json()) == original
    assert next(iter(original.to_dict())) == "schema"
    assert original.to_dict()["schema"] == "fluxcal.test-outer/2"


def test_equality_sees_a_changed_value() -> None:
    a = _outer()
    b = Outer(**{**a.__dict__, "count": 4})
    assert a != b
    assert a != "not a result"


def test_arrays_are_copied_and_read_only() -> None:
    source = np.array([1.0, 2.0, 3.0])
    inner = Inner(values_v=source, label="y")
    source[0] = 99.0
    assert inner.values_v[0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        inner.values_v[1] = 5.0


def test_wrong_schema_is_refused_with_both_names() -> None:
    data = _outer().to_dict()
    data["schema"] = "fluxcal.test-outer/3"
    with pytest.raises(SchemaError) as info:
        Outer.from_dict(data)
    text = str(info.value)
    assert "'fluxcal.test-outer/2'" in text and "'fluxcal.test-outer/3'" in text
    assert "recompute" in text
    assert issubclass(SchemaError, CalibrationError)
    with pytest.raises(SchemaError, match="None"):
        Outer.from_dict({k: v for k, v in _outer().to_dict().items() if k != "schema"})


def test_missing_unknown_and_malformed_keys_are_refused() -> None:
    data = _outer().to_dict()
    del data["count"]
    with pytest.raises(SchemaError, match=r"missing field\(s\) \['count'\]"):
        Outer.from_dict(data)
    data = _outer().to_dict()
    data["extra"] = 1
    with pytest.raises(SchemaError, match=r"no field\(s\) \['extra'\]"):
        Outer.from_dict(data)
    data = _outer().to_dict()
    data["matrix"] = [[1.0, "abc"], [0.0, 0.0]]
    with pytest.raises(SchemaError, match=r"Outer.matrix: expected a number, got the string 'abc'"):
        Outer.from_dict(data)
    data = _outer().to_dict()
    data["matrix"] = [[1.0], [0.0, 0.0]]
    with pytest.raises(SchemaError, match="not a rectangular array"):
        Outer.from_dict(data)
    data = _outer().to_dict()
    data["count"] = 2.5
    with pytest.raises(SchemaError, match="expected an integer"):
        Outer.from_dict(data)
    with pytest.raises(SchemaError, match="not JSON text"):
        Outer.from_json("{not json")
    with pytest.raises(SchemaError, match="expected a dict"):
        Outer.from_dict([1, 2])  # type: ignore[arg-type]


def _lsq_result() -> TransferResult:
    rng = np.random.default_rng(11)
    m = np.array([[2000.0, 30.0, -10.0], [20.0, -1900.0, 40.0], [5.0, 60.0, 2400.0]])
    b = rng.normal(0.0, 50e-6, (3, 10))
    v = m @ b + 0.01 + rng.normal(0.0, 1e-5, (3, 10))
    return least_squares(b, v, sigma_v=[1e-5] * 3)


def test_transfer_result_round_trips_and_keeps_working() -> None:
    for result in (_lsq_result(), paper_three_field([5e-5] * 3, np.diag([0.1, 0.09, 0.12]))):
        back = TransferResult.from_json(result.to_json())
        assert back == result
        assert back.method == result.method and back.noise_source == result.noise_source
        np.testing.assert_array_equal(back.transfer_matrix_t_per_v, result.transfer_matrix_t_per_v)
        if result.parameter_covariance is None:
            assert back.parameter_covariance is None and back.sensitivity_sigma_v_per_t is None
        else:
            assert back.parameter_covariance is not None
            assert back.parameter_covariance.shape == (12, 12)
        v = np.array([[0.1], [0.2], [0.3]])
        np.testing.assert_array_equal(back.calibrate(v), result.calibrate(v))
    assert _lsq_result().to_dict()["schema"] == "fluxcal.transfer/1"
    data = _lsq_result().to_dict()
    data["method"] = "magic"
    with pytest.raises(SchemaError, match=r"TransferResult.method: 'magic' is not one of"):
        TransferResult.from_dict(data)


def test_axis_geometry_round_trips_and_schemas_do_not_mix() -> None:
    result = _lsq_result()
    geo = axis_geometry(result.sensitivity_matrix_v_per_t, result.parameter_covariance)
    back = AxisGeometry.from_json(geo.to_json())
    assert back == geo
    assert back.max_non_orthogonality_sigma_deg == geo.max_non_orthogonality_sigma_deg
    assert geo.to_dict()["schema"] == "fluxcal.axes/1"
    with pytest.raises(SchemaError, match=r"reads schema 'fluxcal.transfer/1'.*'fluxcal.axes/1'"):
        TransferResult.from_dict(geo.to_dict())
    with pytest.raises(SchemaError, match=r"reads schema 'fluxcal.axes/1'"):
        AxisGeometry.from_dict(result.to_dict())
