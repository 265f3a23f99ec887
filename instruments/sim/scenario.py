"""The virtual bench's scenario: the truth it is built from, read from a TOML file (SI units).

Every key is optional; the defaults are the paper's sensor (Trinh et al., Table 1 and section 3.1)
in an ideal coil and shield. ``resources/scenarios/paper.toml`` lists every key with its unit;
``docs/virtual-bench.md`` explains how each one enters the physics chain.

Conventions (as in ``calibration``): lab frame = the coil's nominal x, y, z axes. Row ``i`` of the
sensor matrix ``M`` is ``S_i n_i`` with ``n_i`` the normalised direction cosines of
``direction_deg[i]``; column ``j`` of the coil matrix ``C`` is ``constant_t_per_a[j]`` times the
unit vector of ``axis_direction_deg[j]``, so the coil field is ``B = C I``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from instruments.errors import ConfigError
from instruments.tomlconfig import build, parse_toml_text, read_toml, to_plain

Float64Array = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

SETTLE_FRACTION = 1e-6
"""A current step has settled to this fraction of its size ``settle_s`` after the step."""

MIN_DIRECTION_NORM = 1e-3
"""Direction cosines shorter than this (all three angles near 90 deg) name no direction."""

MIN_AXES_DETERMINANT = 1e-3
"""The determinant of three unit axes below which they are taken as coplanar."""


def _unit_rows(angles_deg: Mat3, key: str) -> Float64Array:
    """Return the (3, 3) normalised direction cosines of three (alpha, beta, gamma) rows."""
    cosines = np.cos(np.radians(np.asarray(angles_deg, dtype=np.float64)))
    norms = np.linalg.norm(cosines, axis=1)
    for i, norm in enumerate(norms):
        if norm < MIN_DIRECTION_NORM:
            raise ConfigError(
                f"{key}[{i}] = {list(angles_deg[i])} deg names no direction (its direction "
                f"cosines have length {norm:.2g}); give the angles of axis {i} against lab "
                "x, y and z, for example [0, 90, 90] for +x."
            )
    units = cosines / norms[:, np.newaxis]
    det = float(np.linalg.det(units))
    if abs(det) < MIN_AXES_DETERMINANT:
        raise ConfigError(
            f"{key} = {[list(r) for r in angles_deg]} deg: the three axes are (nearly) coplanar "
            f"(determinant {det:.2g}); they must span three dimensions."
        )
    return units


def _check_vec(key: str, values: Vec3, *, positive: bool = False, unit: str = "") -> None:
    for i, v in enumerate(values):
        if positive and not v > 0:
            raise ConfigError(f"{key}[{i}] = {v} {unit} must be > 0.")
        if not positive and v < 0:
            raise ConfigError(f"{key}[{i}] = {v} {unit} is negative; it must be >= 0.")


@dataclass(frozen=True)
class SensorSpec:
    """The fluxgate: sensitivities, sensing directions, offsets, noise and linear range."""

    sensitivity_v_per_t: Vec3 = (2034.9, 1956.0, 2407.0)
    direction_deg: Mat3 = (
        (178.2, 88.3, 90.5),
        (88.68, 178.3, 91.0),
        (90.3, 92.0, 2.02),
    )
    offset_v: Vec3 = (0.0, 0.0, 0.0)
    noise_t_per_rthz: Vec3 = (36e-12, 52.5e-12, 43.2e-12)
    noise_corner_hz: Vec3 = (0.0, 0.0, 0.0)
    linear_range_t: float = 200e-6

    def validate(self) -> None:
        """Raise ConfigError naming the key for an impossible value."""
        for i, s in enumerate(self.sensitivity_v_per_t):
            if not s > 0:
                raise ConfigError(
                    f"sensitivity_v_per_t[{i}] = {s} V/T must be > 0; a reversed axis is "
                    "written in direction_deg (an angle near 180 deg), not as a negative S."
                )
        _unit_rows(self.direction_deg, "direction_deg")
        _check_vec("noise_t_per_rthz", self.noise_t_per_rthz, unit="T/sqrt(Hz)")
        _check_vec("noise_corner_hz", self.noise_corner_hz, unit="Hz")
        if not self.linear_range_t > 0:
            raise ConfigError(f"linear_range_t = {self.linear_range_t} T must be > 0.")

    def directions(self) -> Float64Array:
        """Return the (3, 3) unit sensing directions, row i = n_i in the lab frame."""
        return _unit_rows(self.direction_deg, "direction_deg")

    def matrix_v_per_t(self) -> Float64Array:
        """Return M (3, 3) V/T: row i = S_i n_i (paper eq. 6)."""
        return np.asarray(self.sensitivity_v_per_t, dtype=np.float64)[:, None] * self.directions()


@dataclass(frozen=True)
class CoilSpec:
    """The tri-axis Helmholtz coil and its supply: true constants, true axes, settling."""

    constant_t_per_a: Vec3 = (1e-4, 1e-4, 1e-4)
    axis_direction_deg: Mat3 = ((0.0, 90.0, 90.0), (90.0, 0.0, 90.0), (90.0, 90.0, 0.0))
    max_current_a: float = 1.0
    settle_s: float = 0.2
    ao_v_per_a: float = 1.0

    def validate(self) -> None:
        """Raise ConfigError naming the key for an impossible value."""
        _check_vec("constant_t_per_a", self.constant_t_per_a, positive=True, unit="T/A")
        _unit_rows(self.axis_direction_deg, "axis_direction_deg")
        if not self.max_current_a > 0:
            raise ConfigError(f"max_current_a = {self.max_current_a} A must be > 0.")
        if self.settle_s < 0:
            raise ConfigError(f"settle_s = {self.settle_s} s is negative; it must be >= 0.")
        if not self.ao_v_per_a > 0:
            raise ConfigError(f"ao_v_per_a = {self.ao_v_per_a} V/A must be > 0.")

    @property
    def time_constant_s(self) -> float:
        """Return the first-order time constant tau = settle_s / ln(1 / SETTLE_FRACTION), s."""
        return self.settle_s / math.log(1.0 / SETTLE_FRACTION)

    def axes(self) -> Float64Array:
        """Return the (3, 3) unit coil axes, row j = axis j in the lab frame."""
        return _unit_rows(self.axis_direction_deg, "axis_direction_deg")

    def matrix_t_per_a(self) -> Float64Array:
        """Return C (3, 3) T/A: column j = constant_j times unit axis j, so B = C I."""
        return self.axes().T * np.asarray(self.constant_t_per_a, dtype=np.float64)[None, :]


@dataclass(frozen=True)
class EnvironmentSpec:
    """The residual field in the shield, its drift, and the Earth's field at the stage."""

    ambient_t: Vec3 = (0.0, 0.0, 0.0)
    ambient_drift_t_per_s: Vec3 = (0.0, 0.0, 0.0)
    earth_field_t: Vec3 = (25e-6, 0.0, -39e-6)

    def validate(self) -> None:
        """Nothing to check beyond finiteness (any field vector is possible)."""


@dataclass(frozen=True)
class DaqSpec:
    """The DAQ's defaults: sample rate, input range, resolution, input noise and buffer."""

    rate_hz: float = 1000.0
    range_v: float | Literal["auto"] = 0.5
    bits: int = 16
    input_noise_v: float = 4e-6
    buffer_s: float = 5.0

    def validate(self) -> None:
        """Raise ConfigError naming the key for an impossible value."""
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz = {self.rate_hz} Hz must be > 0.")
        if self.range_v != "auto" and not float(self.range_v) > 0:
            raise ConfigError(
                f'range_v = {self.range_v} V must be a positive number of volts or "auto".'
            )
        if not 0 <= self.bits <= 32:
            raise ConfigError(f"bits = {self.bits} must be 0 (no quantization) or 1 to 32.")
        if self.input_noise_v < 0:
            raise ConfigError(f"input_noise_v = {self.input_noise_v} V is negative; use >= 0.")
        if not self.buffer_s > 0:
            raise ConfigError(f"buffer_s = {self.buffer_s} s must be > 0.")
        if self.buffer_s * self.rate_hz < 1:
            raise ConfigError(
                f"buffer_s = {self.buffer_s} s holds less than one sample at rate_hz = "
                f"{self.rate_hz}; make it at least {1 / self.rate_hz:g} s."
            )


@dataclass(frozen=True)
class Scenario:
    """One virtual bench: sensor, coil, environment and DAQ, and the seed of every random draw."""

    seed: int = 1
    sensor: SensorSpec = field(default_factory=SensorSpec)
    coil: CoilSpec = field(default_factory=CoilSpec)
    environment: EnvironmentSpec = field(default_factory=EnvironmentSpec)
    daq: DaqSpec = field(default_factory=DaqSpec)

    def validate(self) -> None:
        """Raise ConfigError for a seed numpy cannot use."""
        if self.seed < 0:
            raise ConfigError(f"seed = {self.seed} must be a whole number >= 0.")

    def to_dict(self) -> dict[str, Any]:
        """Return the scenario as plain dicts, lists and numbers (for sessions and JSON)."""
        return to_plain(self)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> Scenario:
        """Build and validate a scenario from plain data (the inverse of ``to_dict``)."""
        try:
            return build(cls, data, "")
        except ConfigError as exc:
            raise ConfigError(f"scenario {source}: {exc}") from None


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text; errors name the source and the key."""
    return Scenario.from_dict(parse_toml_text(text, "scenario", source), source)


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and validate a scenario file (None: the shipped ``scenarios/paper.toml``)."""
    if path is None:
        from resources import resource_path

        path = resource_path("scenarios", "paper.toml")
    return Scenario.from_dict(read_toml(path, "scenario"), str(path))
