"""The live transform: B = A (V - o), |B|, heading and inclination, and the monitor's line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.live import UNCALIBRATED_NOTE, LiveField, heading_of, inclination_of
from calibration.errors import CalibrationError
from instruments.errors import ConfigError
from instruments.interfaces import Block
from instruments.sim.scenario import SensorSpec

EARTH_T = np.array([25e-6, 0.0, -39e-6])  # the default scenario's field: north and down
M = SensorSpec().matrix_v_per_t()  # the paper's sensor, V/T
OFFSET_V = np.array([0.012, -0.004, 0.021])


def _calibration(m: np.ndarray = M, o: np.ndarray = OFFSET_V) -> dict[str, object]:
    return {
        "schema": "fluxcal.calibration/1",
        "sensor_id": "unit-test",
        "created": "2026-01-01T00:00:00+00:00",
        "transfer_matrix_t_per_v": np.linalg.inv(m).tolist(),
        "offset_v": o.tolist(),
    }


def _rz(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]])


def test_field_is_a_times_v_minus_o() -> None:
    rng = np.random.default_rng(5)
    b = rng.normal(0.0, 50e-6, (3, 200))
    v = M @ b + OFFSET_V[:, None]
    live = LiveField(_calibration())
    # exact linear algebra: the error is float rounding, |A| |V| eps ~ 1e-18 T
    np.testing.assert_allclose(live.field_t(v), b, rtol=0, atol=1e-15)
    assert live.calibrated


@pytest.mark.parametrize("stage_deg", [0.0, 30.0, 90.0, 135.0, 180.0, 250.0, 350.0])
def test_heading_falls_as_the_stage_turns_right_handed(stage_deg: float) -> None:
    # the sensor turned by +theta about lab +z sees R^T B; its x axis then points at -theta
    b_sensor = _rz(stage_deg).T @ EARTH_T
    v = M @ b_sensor + OFFSET_V
    reading = LiveField(_calibration()).read(np.repeat(v[:, None], 10, axis=1))
    expected = (-stage_deg) % 360.0
    assert abs((reading.heading_deg - expected + 180.0) % 360.0 - 180.0) < 1e-9
    # inclination: positive down; atan2(39, 25) for the default field at every heading
    assert reading.inclination_deg == pytest.approx(math.degrees(math.atan2(39, 25)), abs=1e-9)
    assert reading.magnitude_t == pytest.approx(float(np.linalg.norm(EARTH_T)), rel=1e-12)


def test_heading_and_inclination_of_special_fields() -> None:
    assert heading_of([0.0, 1e-6, 0.0]) == pytest.approx(90.0)  # field along +y: x points west
    assert math.isnan(heading_of([0.0, 0.0, -40e-6]))  # vertical field: no heading
    assert math.isnan(heading_of([math.nan, 0.0, 0.0]))
    assert inclination_of([20e-6, 0.0, 20e-6]) == pytest.approx(-45.0)  # field pointing up
    assert math.isnan(inclination_of([0.0, 0.0, 0.0]))


def test_format_line_with_a_calibration_names_field_heading_and_dip() -> None:
    v = M @ EARTH_T + OFFSET_V
    block = Block(t0_s=12.5, rate_hz=1000.0, data_v=np.repeat(v[:, None], 5, 1), first_index=0)
    line = LiveField(_calibration()).format_line(block)
    assert "Bx =   +25.000 uT" in line
    assert "Bz =   -39.000 uT" in line
    assert "|B| =   46.325 uT" in line
    assert "heading    0.0 deg" in line
    assert "inclination +57.3 deg" in line
    assert "12.50 s" in line


def test_without_a_calibration_raw_volts_are_shown_and_said_so() -> None:
    live = LiveField(None)
    v = np.array([[0.1], [-0.2], [0.3]])
    line = live.format_line(Block(0.0, 1000.0, v, 0))
    assert "V1 = +0.100000 V" in line and "V3 = +0.300000 V" in line
    assert UNCALIBRATED_NOTE in line
    r = live.read(v)
    assert r.field_t is None and math.isnan(r.heading_deg) and math.isnan(r.magnitude_t)
    with pytest.raises(CalibrationError, match="no calibration is loaded"):
        live.field_t(v)


def test_a_calibration_without_offsets_is_refused_by_name() -> None:
    cal = _calibration()
    del cal["offset_v"]
    with pytest.raises(ConfigError, match="offset_v"):
        LiveField(cal)
    cal = _calibration()
    cal["schema"] = "something/else"
    with pytest.raises(ConfigError, match="schema"):
        LiveField(cal)
