"""Scenario files: the shipped ones load, defaults are the paper's, bad keys are named."""

from __future__ import annotations

import json
import tomllib
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from instruments.errors import ConfigError
from instruments.sim import Scenario, load_scenario, parse_scenario
from resources import resource_path


def test_default_scenario_is_the_shipped_paper_toml_and_lists_every_key() -> None:
    assert load_scenario() == Scenario()
    data = tomllib.loads(resource_path("scenarios", "paper.toml").read_text())
    defaults = Scenario()
    for section in fields(Scenario):
        if section.name == "seed":
            assert "seed" in data
            continue
        spec = getattr(defaults, section.name)
        assert set(data[section.name]) == {f.name for f in fields(spec)}, section.name


def test_paper_sensor_matrix_follows_eq6() -> None:
    m = Scenario().sensor.matrix_v_per_t()
    # Row 1: S_1 (cos 178.2, cos 88.3, cos 90.5), normalised (the cosines' norm is 0.99999).
    cosines = np.cos(np.radians([178.2, 88.3, 90.5]))
    np.testing.assert_allclose(m[0], 2034.9 * cosines / np.linalg.norm(cosines), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), [2034.9, 1956.0, 2407.0], rtol=1e-12)


@pytest.mark.parametrize("name", ["paper", "ideal", "coil-errors"])
def test_shipped_scenarios_load_and_round_trip_through_json(name: str) -> None:
    sc = load_scenario(resource_path("scenarios", f"{name}.toml"))
    again = Scenario.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert again == sc


def test_coil_errors_scenario_has_the_errors_it_promises() -> None:
    sc = load_scenario(resource_path("scenarios", "coil-errors.toml"))
    c = sc.coil.matrix_t_per_a()
    np.testing.assert_allclose(np.linalg.norm(c, axis=0) / 1e-4, [1.001, 0.999, 1.001])
    axes = sc.coil.axes()
    tilt_deg = np.degrees(np.arccos(np.clip(np.diag(axes), -1, 1)))
    np.testing.assert_allclose(tilt_deg, 0.05, rtol=1e-6)
    assert np.linalg.norm(sc.environment.ambient_t) == pytest.approx(30e-9, rel=1e-9)
    drift_nt_per_min = np.linalg.norm(sc.environment.ambient_drift_t_per_s) * 60 / 1e-9
    assert drift_nt_per_min == pytest.approx(1.0, rel=1e-3)


def test_empty_scenario_is_all_defaults() -> None:
    assert parse_scenario("") == Scenario()


def test_coil_matrix_columns_are_constant_times_axis() -> None:
    sc = parse_scenario(
        "[coil]\nconstant_t_per_a = [1e-4, 2e-4, 3e-4]\n"
        "axis_direction_deg = [[0, 90, 90], [90, 0, 90], [90, 90, 180]]\n"
    )
    # cos(90 deg) is 6.1e-17 in floating point: off-diagonal terms of order 1e-20 T/A remain.
    np.testing.assert_allclose(sc.coil.matrix_t_per_a(), np.diag([1e-4, 2e-4, -3e-4]), atol=1e-19)


@pytest.mark.parametrize(
    ("text", "must_name"),
    [
        ("[sensor]\nnoise = 1", ["sensor.noise", "noise_t_per_rthz", "linear_range_t"]),
        ("[shield]\nx = 1", ["shield", "environment", "daq"]),
        ("[daq]\nrate_hz = 'fast'", ["daq.rate_hz", "number", "fast"]),
        ("[daq]\nrate_hz = 0", ["rate_hz", "0", "> 0"]),
        ("[daq]\nrate_hz = -5.0", ["rate_hz", "-5.0"]),
        ("[daq]\nbits = 40", ["bits", "40", "0 (no quantization) or 1 to 32"]),
        ("[daq]\nbits = 12.5", ["daq.bits", "whole number"]),
        ("[daq]\nrange_v = -1.0", ["range_v", "-1.0", "auto"]),
        ("[daq]\nrange_v = 'max'", ["range_v", "'max'", "auto"]),
        ("[daq]\ninput_noise_v = -1e-6", ["input_noise_v", "-1e-06", ">= 0"]),
        ("[sensor]\nnoise_t_per_rthz = [1e-12, -1e-12, 0]", ["noise_t_per_rthz[1]", "-1e-12"]),
        ("[sensor]\nnoise_corner_hz = [0, 0, -1]", ["noise_corner_hz[2]", "-1"]),
        ("[sensor]\nsensitivity_v_per_t = [2000, 0, 2000]", ["sensitivity_v_per_t[1]", "> 0"]),
        ("[sensor]\noffset_v = [0, 0]", ["sensor.offset_v", "3 entries"]),
        ("[sensor]\nlinear_range_t = 0", ["linear_range_t", "> 0"]),
        (
            "[sensor]\ndirection_deg = [[90, 90, 90], [90, 0, 90], [90, 90, 0]]",
            ["direction_deg[0]", "[90.0, 90.0, 90.0]", "no direction"],
        ),
        (
            "[coil]\naxis_direction_deg = [[0, 90, 90], [0, 90, 90], [90, 90, 0]]",
            ["axis_direction_deg", "coplanar"],
        ),
        ("[coil]\nconstant_t_per_a = [1e-4, 1e-4, 0]", ["constant_t_per_a[2]", "> 0"]),
        ("[coil]\nsettle_s = -0.1", ["settle_s", "-0.1", ">= 0"]),
        ("[coil]\nmax_current_a = 0", ["max_current_a", "> 0"]),
        ("[environment]\nambient_t = [0, 0, true]", ["environment.ambient_t[2]", "number"]),
        ("[environment]\nearth_field_t = [0, 0, inf]", ["earth_field_t[2]", "finite"]),
        ("seed = -1", ["seed", "-1", ">= 0"]),
        ("seed = 'one'", ["seed", "whole number"]),
        ("sensor = 3", ["sensor", "table"]),
        ("[daq\nrate_hz = 1", ["not valid TOML"]),
    ],
)
def test_bad_scenarios_raise_config_error_naming_the_key(text: str, must_name: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text, source="bad.toml")
    message = str(info.value)
    assert "bad.toml" in message
    for part in must_name:
        assert part in message, (part, message)


def test_missing_scenario_file_names_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=r"nope\.toml"):
        load_scenario(missing)


def test_scenario_file_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('seed = 9\n[daq]\nrange_v = "auto"\n')
    sc = load_scenario(path)
    assert sc.seed == 9 and sc.daq.range_v == "auto"
    assert sc.sensor == Scenario().sensor


def test_settle_time_constant_is_one_ppm_in_settle_s() -> None:
    coil = Scenario().coil
    assert np.exp(-coil.settle_s / coil.time_constant_s) == pytest.approx(1e-6, rel=1e-12)
