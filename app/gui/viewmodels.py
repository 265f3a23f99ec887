"""The window's logic without pixels: settings forms, run progress, result rows, live statistics.

Everything here is plain Python and numpy (no Qt), so tests drive it directly; the widgets only
show what these objects compute. Values are SI inside; conversion to uT, ms or pT happens in the
``display`` helpers, at the edge where a person reads them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from app.procedure.config import METHOD_STEPS, METHODS, STEPS, Procedure
from calibration.errors import CalibrationError
from instruments.errors import (
    CoilLimitError,
    ConfigError,
    DaqBusyError,
    DaqError,
    DaqOverflowError,
    DaqTimeoutError,
    DaqUnavailableError,
    DeviceError,
    InstrumentError,
    LinkError,
    OperatorAbort,
    ReadbackError,
)

Array = npt.NDArray[np.float64]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INSTRUMENT, EXIT_GATE, EXIT_ABORTED = 0, 1, 2, 3, 4, 130

SPEEDS: tuple[tuple[str, float | None], ...] = (
    ("As fast as possible", None),
    ("10x real time", 10.0),
    ("Real time", 1.0),
)
"""Speed choices of the simulated bench: (label, bench seconds per wall second; None = as fast
as the CPU allows)."""

_STEP_TITLES = {
    "connect": "Connect and self-check",
    "reference": "Reference fields (+/-B per axis)",
    "orientations": "Reference fields in several orientations",
    "sweep": "Sensitivity sweep (sine)",
    "noise": "Noise capture (coils off)",
    "rotations": "Rotations in the Earth's field",
    "azimuth": "Azimuth response (Earth's field)",
}


_METHOD_TITLES = {
    "auto": "auto: +/-B per axis, reversal solve",
    "paper": "paper: three-field method (eq. 2-4)",
    "reversal": "reversal of +/-B per axis",
    "lsq": "least squares over all reference fields",
    "coil-separation": "coil separation (several orientations)",
    "scalar": "scalar: |B| constant over rotations",
    "ellipsoid": "ellipsoid fit over rotations",
}


def method_title(method: str) -> str:
    """Return the settings' title of a calibration method."""
    return _METHOD_TITLES.get(method, method)


def method_choices() -> list[tuple[str, str]]:
    """Return (method, title) for every method the procedure knows."""
    return [(m, method_title(m)) for m in METHODS]


def steps_for_method(method: str) -> tuple[str, ...]:
    """Return the steps ``method`` needs (connect always runs)."""
    return tuple(METHOD_STEPS.get(method, ()))


def step_title(step: str) -> str:
    """Return the checklist title of a procedure step."""
    return _STEP_TITLES.get(step, step.replace("_", " ").capitalize())


# ------------------------------------------------------------------------------- text


def format_duration(seconds: float) -> str:
    """Return '1 min 05 s' style text for a duration in seconds ('--' when unknown)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "--"
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    minutes, s = divmod(s, 60)
    if minutes < 60:
        return f"{minutes} min {s:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def compass_point(heading_deg: float) -> str:
    """Return the 16-point compass name (N, NNE, ..., NNW) of a heading in degrees."""
    if not math.isfinite(heading_deg):
        return "--"
    names = (
        "N", "NNE", "NE", "ENE", "E", "ESE", "SE", "SSE",
        "S", "SSW", "SW", "WSW", "W", "WNW", "NW", "NNW",
    )  # fmt: skip
    return names[round((heading_deg % 360.0) / 22.5) % 16]


# ------------------------------------------------------------------------ procedure settings


_DEFAULT = Procedure()


@dataclass
class ProcedureForm:
    """The Calibrate tab's settings, in the units a person types (uT, s, Hz, deg)."""

    sensor_id: str = _DEFAULT.sensor_id
    method: str = str(_DEFAULT.method)
    steps: dict[str, bool] = field(
        default_factory=lambda: {s: bool(getattr(_DEFAULT, s).enabled) for s in STEPS}
    )
    reference_field_ut: float = _DEFAULT.reference.field_t * 1e6
    reference_settle_s: float = _DEFAULT.reference.settle_s
    reference_average_s: float = _DEFAULT.reference.average_s
    sweep_amplitude_ut: float = _DEFAULT.sweep.amplitude_t * 1e6
    sweep_periods: float = _DEFAULT.sweep.periods
    sweep_frequency_hz: float = _DEFAULT.sweep.frequency_hz
    noise_duration_s: float = _DEFAULT.noise.duration_s
    azimuth_step_deg: float = _DEFAULT.azimuth.step_deg
    azimuth_settle_s: float = _DEFAULT.azimuth.settle_s
    azimuth_average_s: float = _DEFAULT.azimuth.average_s

    @classmethod
    def from_procedure(cls, p: Procedure) -> ProcedureForm:
        """Return the form showing procedure ``p``."""
        return cls(
            sensor_id=p.sensor_id,
            method=str(p.method),
            steps={s: bool(getattr(p, s).enabled) for s in STEPS},
            reference_field_ut=p.reference.field_t * 1e6,
            reference_settle_s=p.reference.settle_s,
            reference_average_s=p.reference.average_s,
            sweep_amplitude_ut=p.sweep.amplitude_t * 1e6,
            sweep_periods=p.sweep.periods,
            sweep_frequency_hz=p.sweep.frequency_hz,
            noise_duration_s=p.noise.duration_s,
            azimuth_step_deg=p.azimuth.step_deg,
            azimuth_settle_s=p.azimuth.settle_s,
            azimuth_average_s=p.azimuth.average_s,
        )

    def to_procedure(self, base: Procedure | None = None) -> Procedure:
        """Return ``base`` (default: the defaults) with this form's values, validated.

        Raises:
            ConfigError: a value is out of range or the method lacks a step it needs; the
                message names the setting.
        """
        p = base or Procedure()
        out = replace(
            p,
            sensor_id=self.sensor_id.strip() or "fluxgate",
            reference=replace(
                p.reference,
                field_t=self.reference_field_ut * 1e-6,
                settle_s=self.reference_settle_s,
                average_s=self.reference_average_s,
            ),
            sweep=replace(
                p.sweep,
                amplitude_t=self.sweep_amplitude_ut * 1e-6,
                periods=self.sweep_periods,
                frequency_hz=self.sweep_frequency_hz,
            ),
            noise=replace(p.noise, duration_s=self.noise_duration_s),
            azimuth=replace(
                p.azimuth,
                step_deg=self.azimuth_step_deg,
                settle_s=self.azimuth_settle_s,
                average_s=self.azimuth_average_s,
            ),
        )
        enabled = {s: bool(self.steps.get(s, getattr(p, s).enabled)) for s in STEPS}
        enabled["connect"] = True  # the self-check always runs
        out = replace(out, **{s: replace(getattr(out, s), enabled=enabled[s]) for s in STEPS})
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; the methods are {METHODS}.")
        out = replace(out, method=self.method)  # type: ignore[arg-type]
        if not any(enabled[s] for s in STEPS if s != "connect"):
            raise ConfigError("no step is ticked besides the self-check; tick the steps to run.")
        out.validate()
        for s in STEPS:
            getattr(out, s).validate()
        out.gates.validate()
        return out

    def to_settings(self) -> dict[str, Any]:
        """Return the form as flat settings (for QSettings)."""
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k != "steps"}
        for s, on in self.steps.items():
            d[f"step_{s}"] = bool(on)
        return d

    @classmethod
    def from_settings(cls, values: Mapping[str, Any]) -> ProcedureForm:
        """Return a form from flat settings; unknown or unreadable values keep the default."""
        form = cls()
        for name, default in form.__dict__.items():
            if name == "steps" or name not in values:
                continue
            raw = values[name]
            try:
                value = str(raw) if isinstance(default, str) else float(raw)
            except (TypeError, ValueError):
                continue
            if isinstance(value, float) and not math.isfinite(value):
                continue
            if name == "method" and value not in METHODS:
                continue
            setattr(form, name, value)
        for s in STEPS:
            key = f"step_{s}"
            if key in values:
                form.steps[s] = _as_bool(values[key])
        return form


def _as_bool(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return bool(value)


# ------------------------------------------------------------------------------ run progress


@dataclass
class StepState:
    name: str
    enabled: bool = True
    status: str = "pending"  # pending, running, complete, aborted, failed, skipped
    fraction: float = 0.0


class RunProgress:
    """What the Calibrate tab shows of a run: each step's state and the overall progress."""

    def __init__(self, enabled: Mapping[str, bool] | None = None) -> None:
        self.steps: dict[str, StepState] = {}
        self.overall = 0.0
        self.time_left_s = math.nan
        self.running = False
        self.reset(enabled or dict.fromkeys(STEPS, True))

    def reset(self, enabled: Mapping[str, bool]) -> None:
        """Start over with the steps in ``enabled`` (False: skipped)."""
        self.steps = {
            s: StepState(
                s, bool(enabled.get(s, True)), "pending" if enabled.get(s, True) else "skipped"
            )
            for s in STEPS
        }
        self.overall = 0.0
        self.time_left_s = math.nan

    def step_started(self, step: str) -> None:
        """Mark ``step`` running."""
        self.running = True
        st = self.steps[step]
        st.status, st.fraction = "running", 0.0

    def progress(self, step: str, step_fraction: float, overall: float, left_s: float) -> None:
        """Record a Progress event."""
        self.steps[step].fraction = min(max(step_fraction, 0.0), 1.0)
        self.overall = min(max(overall, 0.0), 1.0)
        self.time_left_s = left_s

    def step_finished(self, step: str, status: str) -> None:
        """Mark ``step`` finished with ``status`` (complete, aborted, failed)."""
        st = self.steps[step]
        st.status = status
        if status == "complete":
            st.fraction = 1.0

    def finished(self, status: str) -> None:
        """Mark the run finished; running steps take ``status``."""
        self.running = False
        for st in self.steps.values():
            if st.status == "running":
                st.status = status
        if status == "complete":
            self.overall = 1.0
            self.time_left_s = 0.0

    def current(self) -> str | None:
        """Return the running step, if any."""
        return next((s for s, st in self.steps.items() if st.status == "running"), None)

    def time_left_text(self) -> str:
        """Return the time left as text."""
        if not self.running:
            return "done" if self.overall >= 1.0 else "--"
        return f"{format_duration(self.time_left_s)} left"


# -------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class GateRow:
    name: str
    passed: bool
    value: str
    limit: str
    reason: str


@dataclass(frozen=True)
class ResultsModel:
    """The rows the Results tab shows, computed from a calibration.json dict."""

    calibration: Mapping[str, Any]

    def table_rows(self) -> list[tuple[str, str, str]]:
        """Return the before/after table (paper Table 1) as (quantity, before, after)."""
        return [
            (str(r.get("quantity", "")), _text(r.get("before")), _text(r.get("after")))
            for r in self.calibration.get("table", [])
        ]

    def direction_rows(self) -> list[list[str]]:
        """Return the 3x3 direction angles (alpha, beta, gamma per axis), degrees, as text."""
        d = self.calibration.get("direction_deg")
        s = self.calibration.get("uncertainty", {}).get("direction_deg")
        if d is None:
            return []
        return [
            [_pm(d[i][j], None if s is None else s[i][j], 3) for j in range(3)] for i in range(3)
        ]

    def angle_rows(self) -> list[tuple[str, str]]:
        """Return (name, 'value +/- 1 sigma deg') for theta12, theta23, theta31."""
        angles = self.calibration.get("axis_angles_deg", {})
        sig = self.calibration.get("uncertainty", {}).get("axis_angles_deg", {})
        return [
            (k, _pm(angles[k], sig.get(k), 4) + " deg")
            for k in ("theta12", "theta23", "theta31")
            if k in angles
        ]

    def paper_angle_rows(self) -> list[tuple[str, str]]:
        """Return (name, value deg) of the paper's three-field method, if it ran."""
        angles = self.calibration.get("paper_method", {}).get("axis_angles_deg", {})
        return [
            (k, f"{angles[k]:.4f} deg") for k in ("theta12", "theta23", "theta31") if k in angles
        ]

    def nonorthogonality(self) -> tuple[str, str]:
        """Return the maximum non-orthogonality (before, after) as text in degrees."""
        n = self.calibration.get("nonorthogonality_deg", {})
        return _deg(n.get("before")), _deg(n.get("after"))

    def sensitivity_rows(self) -> list[tuple[str, str]]:
        """Return (output, 'S +/- sigma V/T') for the three outputs."""
        s = self.calibration.get("sensitivity_v_per_t")
        sig = self.calibration.get("uncertainty", {}).get("sensitivity_v_per_t")
        if s is None:
            return []
        return [
            (f"S{i + 1}", _pm(s[i], None if sig is None else sig[i], 2) + " V/T") for i in range(3)
        ]

    def gates(self) -> list[GateRow]:
        """Return the quality gates with their verdicts and reasons."""
        rows = []
        for g in self.calibration.get("gates", []):
            rows.append(
                GateRow(
                    str(g.get("name", "")),
                    bool(g.get("passed")),
                    _num_text(g.get("value")),
                    _num_text(g.get("limit")),
                    str(g.get("reason", "")),
                )
            )
        return rows

    def verdict(self) -> str:
        """Return a one-line verdict: how many gates passed."""
        gates = self.gates()
        if not gates:
            return "no quality gates were evaluated"
        failed = [g.name for g in gates if not g.passed]
        if not failed:
            return f"all {len(gates)} quality gates passed"
        return f"{len(failed)} of {len(gates)} quality gates FAILED: {', '.join(failed)}"


def _text(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _pm(value: float, sigma: float | None, digits: int) -> str:
    """Return 'value +/- sigma' with sigma to two significant digits (at least ``digits``)."""
    if sigma is None or not math.isfinite(float(sigma)) or sigma <= 0:
        return f"{value:.{digits}f}"
    decimals = min(8, max(digits, 1 - math.floor(math.log10(float(sigma)))))
    return f"{value:.{decimals}f} \u00b1 {sigma:.{decimals}f}"


def _deg(value: Any) -> str:
    return "n/a" if value is None else f"{float(value):.4f} deg"


def _num_text(value: Any) -> str:
    return "n/a" if value is None else f"{float(value):.4g}"


# --------------------------------------------------------------------------- live statistics


@dataclass(frozen=True)
class ChannelStats:
    name: str
    mean: float
    std: float
    peak_to_peak: float
    n: int


def window_stats(names: Sequence[str], data: npt.ArrayLike) -> list[ChannelStats]:
    """Return mean, standard deviation (ddof=1) and peak-to-peak of each row of (C, N) data."""
    d = np.asarray(data, dtype=np.float64)
    out = []
    for name, row in zip(names, d, strict=True):
        n = int(row.size)
        if n == 0:
            out.append(ChannelStats(name, math.nan, math.nan, math.nan, 0))
            continue
        std = float(row.std(ddof=1)) if n > 1 else math.nan
        out.append(ChannelStats(name, float(row.mean()), std, float(np.ptp(row)), n))
    return out


# ------------------------------------------------------------------------- errors and exits


def exit_code(status: str, error: BaseException | None, gates_failed: bool) -> int:
    """Return fluxcal's exit code for a finished run (as ``fluxcal calibrate`` does)."""
    if status == "aborted" or isinstance(error, OperatorAbort):
        return EXIT_ABORTED
    if error is not None:
        if isinstance(error, ConfigError | CalibrationError):
            return EXIT_USAGE
        if isinstance(error, InstrumentError):
            return EXIT_INSTRUMENT
        return EXIT_FAILED
    return EXIT_GATE if gates_failed else EXIT_OK


def what_to_check(error: BaseException) -> str:
    """Return what the operator should check after ``error`` (one or two sentences)."""
    hints: list[tuple[type[BaseException], str]] = [
        (OperatorAbort, "The operator declined a prompt; start again when the stage is ready."),
        (
            CoilLimitError,
            "Lower the reference field or sweep amplitude in the settings, or check "
            "max_current_a and the coil constants in the bench file against the coil's rating.",
        ),
        (
            ReadbackError,
            "Check the coil cables and connectors, and that the supply is not in "
            "current or voltage limit (its front panel shows it).",
        ),
        (
            DeviceError,
            "Read the error on the supply's front panel and in its manual, then clear "
            "it and reconnect.",
        ),
        (
            DaqOverflowError,
            "The computer did not read the DAQ fast enough: close other programs, "
            "lower the sample rate or raise block_s in the bench file.",
        ),
        (
            DaqTimeoutError,
            "Check that the DAQ is connected and powered and that its sample clock is running.",
        ),
        (
            DaqBusyError,
            "Another program or task holds the NI device: close NI MAX test panels "
            "and other DAQ programs.",
        ),
        (
            DaqUnavailableError,
            "Install the NI-DAQmx driver, or give the gRPC address of an NI "
            "device server in the bench file.",
        ),
        (DaqError, "Check the DAQ device name and channels in the bench file and the wiring."),
        (
            LinkError,
            "Check the cable, that the instrument is powered, and the port or socket "
            "address in the bench file.",
        ),
        (ConfigError, "Correct the file or setting the message names."),
        (
            CalibrationError,
            "The measured data do not support a calibration: check the "
            "procedure settings (reference field, sweep amplitude and frequency), the coil "
            "constants and the sensor's wiring, then run again.",
        ),
        (InstrumentError, "Check the instrument the message names, then reconnect."),
    ]
    for kind, hint in hints:
        if isinstance(error, kind):
            return hint
    return "This is a fluxcal fault, not the bench's: the log panel has the details."
