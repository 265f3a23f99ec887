"""The procedure file: which steps run and with what parameters (TOML, SI units).

Every key is optional; the defaults below are what ``fluxcal calibrate`` uses without
``--procedure``. See ``resources/procedures/default.toml`` for the same defaults with comments.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal, get_args

from instruments.errors import ConfigError
from instruments.interfaces import Mount
from instruments.tomlconfig import build, read_toml, to_plain

STEPS = ("connect", "reference", "orientations", "sweep", "noise", "rotations", "azimuth")
Direction = tuple[float, float, float]
Method = Literal["auto", "paper", "reversal", "lsq", "coil-separation", "scalar", "ellipsoid"]
METHODS: tuple[str, ...] = get_args(Method)
MOUNTS: tuple[str, ...] = get_args(Mount)
# the steps each method needs (connect always runs)
METHOD_STEPS = {
    "auto": ("reference",),
    "paper": ("reference",),
    "reversal": ("reference",),
    "lsq": ("reference",),
    "coil-separation": ("orientations",),
    "scalar": ("rotations",),
    "ellipsoid": ("rotations",),
}


@dataclass(frozen=True)
class ConnectStep:
    enabled: bool = True
    zero_field_s: float = 1.0  # average of the outputs with the coils at zero

    def validate(self) -> None:
        _positive("zero_field_s", self.zero_field_s)


@dataclass(frozen=True)
class ReferenceStep:
    enabled: bool = True
    field_t: float = 50e-6  # magnitude of each reference field
    directions: Literal["axes", "axes+diagonals"] = "axes"  # +/-x, +/-y, +/-z (+ 8 diagonals)
    extra_directions: tuple[Direction, ...] = ()  # more directions, lab frame, any length
    settle_s: float = 1.0  # discarded after each change of field
    average_s: float = 1.0  # averaged per state
    solver: Literal["auto", "reversal", "lsq"] = "auto"  # auto: reversal for +/-axes, else lsq
    interleave_zero: bool = False  # a zero-field state between the states, to remove drift

    def validate(self) -> None:
        _positive("field_t", self.field_t)
        if self.field_t > 1e-3:
            raise ConfigError(f"field_t = {self.field_t} T is above 1 mT; give it in tesla.")
        _positive("average_s", self.average_s)
        _non_negative("settle_s", self.settle_s)
        for d in self.extra_directions:
            if sum(x * x for x in d) < 1e-12:
                raise ConfigError("extra_directions holds a zero vector; give unit directions.")


@dataclass(frozen=True)
class OrientationsStep:
    """+/-B on each coil axis with the sensor in several orientations (coil-error separation).

    Field, settle and averaging times are those of [reference]. A mount change is a re-mount
    that the operator is asked for when the stage cannot do it.
    """

    enabled: bool = False
    orientations: tuple[tuple[float, str], ...] = (
        (0.0, "upright"),
        (90.0, "upright"),
        (180.0, "upright"),
        (270.0, "upright"),
        (0.0, "flipped-x"),
        (0.0, "side-x"),
    )

    def validate(self) -> None:
        if len(self.orientations) < 2:
            raise ConfigError("orientations needs at least two [angle_deg, mount] entries.")
        for angle, mount in self.orientations:
            if mount not in MOUNTS:
                raise ConfigError(f"mount {mount!r}; the mounts are {', '.join(MOUNTS)}.")
            if not -360 <= angle <= 360:
                raise ConfigError(f"angle {angle} deg must be within +/-360.")


@dataclass(frozen=True)
class RotationsStep:
    """Turn the sensor in the Earth's field through many directions (scalar, ellipsoid)."""

    enabled: bool = False
    step_deg: float = 30.0
    mounts: tuple[str, ...] = ("upright", "flipped-x", "side-x")
    settle_s: float = 0.5
    average_s: float = 1.0
    total_field_t: float = 0.0  # |B| at the stage from a reference magnetometer; 0: unknown

    def validate(self) -> None:
        _positive("step_deg", self.step_deg)
        if 360 / self.step_deg < 4:
            raise ConfigError("rotations needs at least 4 angles per mount; lower step_deg.")
        for mount in self.mounts:
            if mount not in MOUNTS:
                raise ConfigError(f"mount {mount!r}; the mounts are {', '.join(MOUNTS)}.")
        _positive("average_s", self.average_s)
        _non_negative("settle_s", self.settle_s)
        _non_negative("total_field_t", self.total_field_t)
        if self.total_field_t > 1e-3:
            raise ConfigError(f"total_field_t = {self.total_field_t} T is above 1 mT; use tesla.")

    def angles_deg(self) -> list[float]:
        """Return the stage angles of one turn, degrees."""
        return [i * self.step_deg for i in range(round(360 / self.step_deg))]


@dataclass(frozen=True)
class Systematics:
    """The systematic uncertainties the operator declares (coil certificate, stage), 1-sigma."""

    coil_constant_rel: float = 0.0  # relative error of each coil constant
    coil_axis_deg: float = 0.0  # tilt of each coil axis
    ambient_field_t: float = 0.0  # residual field inside the shield left in the offsets
    ambient_drift_t_per_s: float = 0.0  # its drift
    stage_angle_deg: float = 0.0  # error of a stage angle
    field_magnitude_rel: float = 0.0  # of the known |B| (scalar, ellipsoid)

    def validate(self) -> None:
        for f in fields(self):
            _non_negative(f.name, getattr(self, f.name))


@dataclass(frozen=True)
class SweepStep:
    enabled: bool = True
    frequency_hz: float = 0.125  # the paper's sweep frequency
    amplitude_t: float = 90e-6  # peak field of the sine (0.9 A at 1e-4 T/A: room below 1 A)
    periods: float = 2.0
    setpoint_rate_hz: float = 50.0  # supply steps per second when there is no hardware AO
    settle_s: float = 0.5  # at zero field before each axis, so earlier steps have decayed
    drive: Literal["auto", "ao", "steps"] = "auto"  # auto: the DAQ's AO where the bench has it
    axes: tuple[str, ...] = ("x", "y", "z")

    def validate(self) -> None:
        _positive("frequency_hz", self.frequency_hz)
        _positive("amplitude_t", self.amplitude_t)
        if self.amplitude_t > 1e-3:
            raise ConfigError(f"amplitude_t = {self.amplitude_t} T is above 1 mT; use tesla.")
        _non_negative("settle_s", self.settle_s)
        if self.periods < 2:
            raise ConfigError(f"periods = {self.periods}; the sweep needs at least 2 periods.")
        if self.setpoint_rate_hz < 40:
            raise ConfigError(
                f"setpoint_rate_hz = {self.setpoint_rate_hz}; step the supply at >= 40 per second."
            )
        for a in self.axes:
            if a not in ("x", "y", "z"):
                raise ConfigError(f'axes holds {a!r}; use "x", "y" and "z".')


@dataclass(frozen=True)
class NoiseStep:
    enabled: bool = True
    duration_s: float = 120.0
    resolution_hz: float = 0.05  # Welch bin width; 1 Hz is averaged over 0.9-1.1 Hz

    def validate(self) -> None:
        _positive("duration_s", self.duration_s)
        _positive("resolution_hz", self.resolution_hz)
        if self.duration_s * self.resolution_hz < 2:
            raise ConfigError(
                f"duration_s = {self.duration_s} s is too short for resolution_hz = "
                f"{self.resolution_hz}; record at least {2 / self.resolution_hz:g} s."
            )


@dataclass(frozen=True)
class AzimuthStep:
    enabled: bool = True
    step_deg: float = 10.0
    span_deg: float = 360.0
    settle_s: float = 0.5
    average_s: float = 1.0

    def validate(self) -> None:
        _positive("step_deg", self.step_deg)
        if not 0 < self.span_deg <= 360:
            raise ConfigError(f"span_deg = {self.span_deg} must be in (0, 360].")
        if self.span_deg / self.step_deg < 4:
            raise ConfigError("the azimuth step needs at least 4 angles; lower step_deg.")
        _positive("average_s", self.average_s)
        _non_negative("settle_s", self.settle_s)

    def angles_deg(self) -> list[float]:
        """Return the stage angles in degrees; a full turn does not repeat 360 = 0."""
        n = round(self.span_deg / self.step_deg)
        if self.span_deg < 360:
            n += 1
        return [i * self.step_deg for i in range(n)]


@dataclass(frozen=True)
class Gates:
    max_condition_number: float = 100.0  # of the reference fields' design
    max_residual_ratio: float = 5.0  # fit residual rms against the noise of a state mean
    max_noise_t_per_rthz: float = 200e-12  # at 1 Hz, each axis
    max_field_spread_pct: float = 0.5  # std of |B| over the turn, % of its mean
    max_readback_error_a: float = 5e-3  # |readback - setpoint| of the coil currents
    max_heading_error_deg: float = 1.0  # after calibration, over the turn
    saturation_margin: float = 0.98  # fraction of the DAQ range that counts as clipped

    def validate(self) -> None:
        for name in (
            "max_condition_number",
            "max_residual_ratio",
            "max_noise_t_per_rthz",
            "max_field_spread_pct",
            "max_readback_error_a",
            "max_heading_error_deg",
        ):
            _positive(name, getattr(self, name))
        if not 0 < self.saturation_margin <= 1:
            raise ConfigError(f"saturation_margin = {self.saturation_margin} must be in (0, 1].")


@dataclass(frozen=True)
class Procedure:
    """The whole procedure."""

    sensor_id: str = "fluxgate"
    datasheet_sensitivity_v_per_t: float = 3000.0  # only to choose the DAQ input range
    method: Method = "auto"  # which solver gives A; see METHOD_STEPS for the steps each needs
    connect: ConnectStep = field(default_factory=ConnectStep)
    reference: ReferenceStep = field(default_factory=ReferenceStep)
    orientations: OrientationsStep = field(default_factory=OrientationsStep)
    sweep: SweepStep = field(default_factory=SweepStep)
    noise: NoiseStep = field(default_factory=NoiseStep)
    rotations: RotationsStep = field(default_factory=RotationsStep)
    azimuth: AzimuthStep = field(default_factory=AzimuthStep)
    gates: Gates = field(default_factory=Gates)
    systematics: Systematics = field(default_factory=Systematics)

    def validate(self) -> None:
        _positive("datasheet_sensitivity_v_per_t", self.datasheet_sensitivity_v_per_t)
        for step in METHOD_STEPS[self.method]:
            if not getattr(self, step).enabled:
                raise ConfigError(
                    f"method {self.method!r} needs the {step} step; enable [{step}] or "
                    "choose another method."
                )
        if len(self.sensor_id) > 200:
            raise ConfigError("sensor_id is longer than 200 characters.")
        if self.method in ("scalar", "ellipsoid") and not self.rotations.total_field_t > 0:
            raise ConfigError(
                f"method {self.method!r} needs |B| at the stage: set [rotations] total_field_t "
                "(tesla) from a reference magnetometer or your site's geomagnetic model."
            )
        if self.method == "paper" and not (self.connect.enabled or self.reference.interleave_zero):
            raise ConfigError(
                "the paper's method needs the offsets measured at zero field: enable [connect] "
                "or set [reference] interleave_zero = true."
            )

    def enabled_steps(self) -> list[str]:
        """Return the names of the steps that run, in order."""
        return [s for s in STEPS if getattr(self, s).enabled]

    def with_steps(self, steps: list[str]) -> Procedure:
        """Return a copy in which only ``steps`` (and connect) are enabled."""
        unknown = [s for s in steps if s not in STEPS]
        if unknown:
            raise ConfigError(f"unknown step {unknown[0]!r}; the steps are {', '.join(STEPS)}.")
        keep = {*steps, "connect"}
        changes = {s: replace(getattr(self, s), enabled=s in keep) for s in STEPS}
        return replace(self, **changes)

    def with_method(self, method: str) -> Procedure:
        """Return a copy that uses ``method`` and runs the steps it needs (others unchanged)."""
        if method not in METHODS:
            raise ConfigError(f"unknown method {method!r}; the methods are {', '.join(METHODS)}.")
        changes = {s: replace(getattr(self, s), enabled=True) for s in METHOD_STEPS[method]}
        return replace(self, method=method, **changes)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, object]:
        """Return the procedure as plain data."""
        return to_plain(self)  # type: ignore[no-any-return]


def parse_procedure(data: dict[str, object], source: str = "procedure") -> Procedure:
    """Validate a parsed procedure table; errors name the key."""
    try:
        return build(Procedure, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_procedure(path: str | Path | None) -> Procedure:
    """Load a procedure TOML file (None: all defaults)."""
    if path is None:
        return Procedure()
    return parse_procedure(read_toml(path, "procedure"), str(path))


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"{name} = {value} must be positive.")


def _non_negative(name: str, value: float) -> None:
    if not value >= 0:
        raise ConfigError(f"{name} = {value} must not be negative.")
