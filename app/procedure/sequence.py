"""Drive the bench through the calibration steps, recording every sample as it comes.

The sequence knows the instruments only through their Protocols. It never reads the virtual
bench's truth: on a simulated bench it runs exactly the code it runs on hardware, with the
bench's clock. Time inside a step is measured on the DAQ's sample timestamps, so settling and
averaging windows mean the same on a fast simulated clock and on a real bench.

Safety: whatever happens (abort, instrument fault, bad analysis, KeyboardInterrupt), ``run``
ramps the coils to zero and switches them off in ``finally`` before it returns or raises, and
every completed step is already flushed to the session file.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.procedure.analysis import Analysis, analyze_records
from app.procedure.config import Procedure
from app.procedure.events import (
    Event,
    Finished,
    Log,
    Progress,
    Samples,
    StepFinished,
    StepStarted,
)
from app.procedure.recording import StateRecord, StepRecord
from app.procedure.session import SessionWriter
from instruments.bench import Bench
from instruments.errors import CoilLimitError, ConfigError, InstrumentError

AXES = {"x": 0, "y": 1, "z": 2}
EARTH_FIELD_BOUND_T = 70e-6  # the largest geomagnetic field anywhere on Earth, with margin


class Aborted(Exception):
    """The operator aborted the run."""


class _SetpointHistory:
    """The fields commanded while stepping the supply, by the clock time each was applied."""

    def __init__(self) -> None:
        self._t_s: list[float] = []
        self._fields_t: list[np.ndarray] = []

    def add(self, t_s: float, field_t: np.ndarray) -> None:
        """Record that (3,) ``field_t`` tesla was commanded at clock time ``t_s``."""
        self._t_s.append(t_s)
        self._fields_t.append(np.asarray(field_t, dtype=np.float64))

    def at(self, times_s: np.ndarray) -> np.ndarray:
        """Return the (3, N) field commanded at each of the (N,) sample times (0 before any)."""
        k = np.searchsorted(np.asarray(self._t_s), times_s, side="right") - 1
        fields = np.vstack([np.zeros(3), *self._fields_t])  # row 0: before the first setpoint
        return np.ascontiguousarray(fields[k + 1].T)


@dataclass
class RunResult:
    status: str  # "complete", "aborted", "failed"
    records: dict[str, StepRecord]
    calibration: dict[str, Any] | None
    error: BaseException | None = None
    analysis: Analysis | None = None
    coils_safe: bool = True  # False: safe_off could not confirm every axis at 0 A and off


def axis_directions() -> list[tuple[str, np.ndarray]]:
    """Return (label, unit vector) of +x, -x, +y, -y, +z, -z."""
    out: list[tuple[str, np.ndarray]] = []
    for name, j in AXES.items():
        for sign, s in (("+", 1.0), ("-", -1.0)):
            d = np.zeros(3)
            d[j] = s
            out.append((f"{sign}{name}", d))
    return out


def reference_directions(procedure: Procedure) -> list[tuple[str, np.ndarray]]:
    """Return (label, unit vector) of every reference state, in the order they are applied."""
    out = axis_directions()
    if procedure.reference.directions == "axes+diagonals":
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    d = np.array([sx, sy, sz], dtype=np.float64) / math.sqrt(3)
                    label = "".join("+" if v > 0 else "-" for v in (sx, sy, sz)) + "xyz"
                    out.append((label, d))
    for k, d in enumerate(procedure.reference.extra_directions):
        v = np.asarray(d, dtype=np.float64)
        out.append((f"extra{k}", v / np.linalg.norm(v)))
    return out


class Sequence:
    """One calibration run on one bench.

    Args:
        bench: the opened instruments.
        procedure: what to run.
        session: where every sample goes as it is acquired.
        on_event: called (from the running thread) with each Event.
        abort: set it from any thread to abort at the next block.
        analyze: turns the records into an Analysis (default: the standard analysis).
        reuse: complete steps of an earlier session of this procedure to keep instead of
            measuring them again (``fluxcal calibrate --resume``); connect always runs, as it
            checks the instruments and measures the zero-field outputs now.
    """

    def __init__(
        self,
        bench: Bench,
        procedure: Procedure,
        session: SessionWriter,
        on_event: Callable[[Event], None] | None = None,
        abort: threading.Event | None = None,
        analyze: Callable[[dict[str, StepRecord], Procedure, dict[str, Any]], Analysis]
        | None = None,
        reuse: dict[str, StepRecord] | None = None,
    ) -> None:
        self.bench = bench
        self._reuse = {k: v for k, v in (reuse or {}).items() if k != "connect"}
        self.procedure = procedure
        self.session = session
        self.abort = abort or threading.Event()
        self._on_event = on_event or (lambda event: None)
        self._analyze = analyze or analyze_records
        self._k = np.asarray(bench.config.coil.constant_t_per_a, dtype=np.float64)
        self.records: dict[str, StepRecord] = {}
        self._steps = procedure.enabled_steps()
        self._planned = {s: self._planned_s(s) for s in self._steps}
        self._done_s = 0.0
        self._wall0 = time.monotonic()

    # ----------------------------------------------------------------- public
    def run(self) -> RunResult:
        """Run every enabled step, analyse, and return; the coils are off when it returns."""
        status, error, analysis = "complete", None, None
        try:
            self.procedure.validate()
            self._check_limits()
            self._configure_daq()
            for index, step in enumerate(self._steps):
                self._emit(StepStarted(step, index, len(self._steps)))
                if step in self._reuse:
                    self._keep(self._reuse[step])
                else:
                    getattr(self, f"_step_{step}")()
                self._done_s += self._planned[step]
            self._log("info", "all steps recorded; analysing")
            analysis = self._analyze(self.records, self.procedure, self.bench.meta())
            self.session.write_results(analysis.calibration)
        except Aborted as exc:
            status, error = "aborted", exc
        except BaseException as exc:  # noqa: BLE001 - every failure must reach finally and report
            status, error = "failed", exc
        finally:
            self._shutdown()
        calibration = None if analysis is None else analysis.calibration
        self._emit(Finished(status, calibration, None if error is None else str(error)))
        if status == "failed" and not isinstance(error, Exception):
            raise error  # KeyboardInterrupt, SystemExit: coils are already off
        return RunResult(status, self.records, calibration, error, analysis, self._coils_safe)

    # ------------------------------------------------------------------ steps
    def _step_connect(self) -> None:
        b = self.bench
        for role, inst in (("DAQ", b.daq), ("coil supply", b.coil), ("turntable", b.turntable)):
            self._log("info", f"{role}: {inst.identify()}")
        for err in b.coil.clear_errors():
            self._log("warning", f"coil supply had a queued error, now cleared: {err}")
        self._orient(0.0, "coil", "upright")
        b.coil.ramp_to(np.zeros(3))
        b.coil.set_output(True)
        rec = self._begin("connect")
        self._hold(rec, "zero", np.zeros(3), self.procedure.connect.zero_field_s, settle_s=0.2)
        self._end(rec)
        _, mean, _ = rec.state_means()
        self._log(
            "info", "zero-field outputs: " + ", ".join(f"{v * 1e3:+.3f} mV" for v in mean[:, 0])
        )

    def _step_reference(self) -> None:
        cfg = self.procedure.reference
        rec = self._begin("reference")
        self.bench.coil.set_output(True)
        dirs = reference_directions(self.procedure)
        rec.attrs["field_t"] = cfg.field_t
        rec.attrs["solver"] = cfg.solver
        for k, (label, d) in enumerate(dirs):
            if cfg.interleave_zero:
                self._hold(rec, f"zero{k}", np.zeros(3), cfg.average_s, cfg.settle_s, k / len(dirs))
            self._hold(rec, label, cfg.field_t * d, cfg.average_s, cfg.settle_s, k / len(dirs))
        if cfg.interleave_zero:
            self._hold(rec, f"zero{len(dirs)}", np.zeros(3), cfg.average_s, cfg.settle_s, 1.0)
        self.bench.coil.ramp_to(np.zeros(3))
        self._end(rec)

    def _step_orientations(self) -> None:
        cfg, ref = self.procedure.orientations, self.procedure.reference
        coil = self.bench.coil
        coil.set_output(True)
        rec = self._begin("orientations")
        rec.attrs["field_t"] = ref.field_t
        axes = axis_directions()
        n = len(cfg.orientations) * len(axes)
        for i, (angle, mount) in enumerate(cfg.orientations):
            coil.ramp_to(np.zeros(3))
            self._orient(angle, "coil", mount)
            for j, (label, d) in enumerate(axes):
                k = i * len(axes) + j
                self._hold(
                    rec,
                    f"{label}@{angle:g}/{mount}",
                    ref.field_t * d,
                    ref.average_s,
                    ref.settle_s,
                    k / n,
                    angle,
                )
                rec.states[-1].mount = mount
        coil.ramp_to(np.zeros(3))
        self._orient(0.0, "coil", "upright")
        self._end(rec)

    def _step_rotations(self) -> None:
        cfg = self.procedure.rotations
        coil = self.bench.coil
        coil.ramp_to(np.zeros(3))
        coil.set_output(False)
        rec = self._begin("rotations")
        rec.attrs["total_field_t"] = cfg.total_field_t
        angles = cfg.angles_deg()
        n = len(angles) * len(cfg.mounts)
        for i, mount in enumerate(cfg.mounts):
            for j, angle in enumerate(angles):
                self._orient(angle, "earth", mount)
                self._hold(
                    rec,
                    f"{angle:g}/{mount}",
                    None,
                    cfg.average_s,
                    cfg.settle_s,
                    (i * len(angles) + j) / n,
                    angle,
                )
                rec.states[-1].site = "earth"
                rec.states[-1].mount = mount
        self._orient(0.0, "earth", "upright")
        self._end(rec)

    def _step_sweep(self) -> None:
        cfg = self.procedure.sweep
        rec = self._begin("sweep")
        rec.attrs.update(
            frequency_hz=cfg.frequency_hz,
            amplitude_t=cfg.amplitude_t,
            periods=cfg.periods,
            axes=list(cfg.axes),
        )
        coil, clock = self.bench.coil, self.bench.clock
        coil.ramp_to(np.zeros(3))
        coil.set_output(True)
        duration = cfg.periods / cfg.frequency_hz
        per_setpoint = max(1, round(self.bench.daq.rate_hz / cfg.setpoint_rate_hz))
        use_ao = cfg.drive == "ao" or (cfg.drive == "auto" and self.bench.daq.has_ao)
        rec.attrs["drive"] = "ao" if use_ao else "steps"
        self._log(
            "info",
            "sweep driven by "
            + (
                "the DAQ's hardware-timed AO"
                if use_ao
                else f"stepping the supply {cfg.setpoint_rate_hz:g} times a second"
            ),
        )
        for n, axis in enumerate(cfg.axes):
            j = AXES[axis]
            self._last_field = np.zeros(3)
            self._wait(rec, clock.now() + cfg.settle_s, n / len(cfg.axes))
            if use_ao:
                self._sweep_ao(rec, axis, n / len(cfg.axes), 1 / len(cfg.axes))
                continue
            start = self._samples(rec)
            t0 = clock.now()
            setpoint = np.zeros(3)
            applied = _SetpointHistory()
            backlog = 0
            while True:
                t = clock.now() - t0
                if t < duration:
                    field = np.zeros(3)
                    field[j] = cfg.amplitude_t * math.sin(2 * math.pi * cfg.frequency_hz * t)
                    setpoint = field / self._k
                    applied.add(clock.now(), field)
                    coil.set_currents(setpoint, verify=False)
                # Each sample gets the field commanded when it was taken, and the axis ends
                # with the samples, not the clock: a reader that fell behind (a loaded CPU, a
                # slow link) reads samples older than the latest setpoint.
                frac = (n + min(t / duration, 1.0)) / len(cfg.axes)
                block = self._read(rec, per_setpoint + backlog, applied, frac)
                end_s = block.t0_s + block.n / block.rate_hz
                if end_s >= t0 + duration:
                    break
                # behind by more than two setpoints: catch up in one read, not one per setpoint
                lag = round((clock.now() - end_s) * block.rate_hz)
                backlog = lag if lag > 2 * per_setpoint else 0
            rec.states.append(
                StateRecord(label=axis, start=start, stop=self._samples(rec), setpoint_a=setpoint)
            )
            coil.ramp_to(np.zeros(3))
        self._end(rec)

    def _sweep_ao(self, rec: StepRecord, axis: str, frac0: float, span: float) -> None:
        """One axis of the sweep from a hardware-timed AO waveform started with the input.

        AO sample k and AI sample k share the sample clock and the start trigger, so the field
        of every sample is known exactly. The AO feeds the supply's analog programming inputs
        (``ao_v_per_a`` volts per ampere, from the bench file); the supply's own setpoint is 0.
        """
        cfg, daq = self.procedure.sweep, self.bench.daq
        j = AXES[axis]
        rate = daq.rate_hz
        n = round(cfg.periods / cfg.frequency_hz * rate)
        t = np.arange(n) / rate
        field = np.zeros((3, n))
        field[j] = cfg.amplitude_t * np.sin(2 * math.pi * cfg.frequency_hz * t)
        currents = field / self._k[:, None]
        if np.max(np.abs(currents)) > self.bench.coil.max_current_a:
            raise CoilLimitError(
                f"the AO sweep needs {np.max(np.abs(currents)):.3f} A, above the supply limit "
                f"{self.bench.coil.max_current_a} A; lower sweep.amplitude_t."
            )
        daq.stop()
        daq.set_ao_waveform(currents * self.bench.config.daq.ao_v_per_a, rate)
        daq.start()
        start = self._samples(rec)
        block = max(1, round(rate * self.bench.config.daq.block_s))
        got = 0
        while got < n:
            m = min(block, n - got)
            self._read(rec, m, field[:, got : got + m], frac0 + span * got / n)
            got += m
        daq.stop()  # the AO stops with it (and returns to 0 V)
        daq.start()
        rec.states.append(StateRecord(label=axis, start=start, stop=self._samples(rec)))

    def _step_noise(self) -> None:
        cfg = self.procedure.noise
        coil = self.bench.coil
        coil.ramp_to(np.zeros(3))
        coil.set_output(False)
        # With the coils off the outputs sit near their offsets: an automatic range narrows to
        # hold just those, so the DAQ's quantization adds as little as it can to the noise.
        zero = self.records.get("connect")
        rerange = self.bench.config.daq.range_v == "auto" and zero is not None and zero.states
        if rerange:
            level_v = float(np.max(np.abs(zero.state_means()[1])))
            self.bench.daq.stop()
            self._configure_daq(expected_max_v=2 * level_v + 0.01)
        rec = self._begin("noise")
        rec.attrs["resolution_hz"] = cfg.resolution_hz
        self._hold(rec, "coils-off", None, cfg.duration_s, settle_s=0.5)
        self._end(rec)
        if rerange:
            self.bench.daq.stop()
            self._configure_daq()

    def _step_azimuth(self) -> None:
        cfg = self.procedure.azimuth
        coil = self.bench.coil
        coil.ramp_to(np.zeros(3))
        coil.set_output(False)
        rec = self._begin("azimuth")
        rec.attrs["step_deg"] = cfg.step_deg
        angles = cfg.angles_deg()
        for k, angle in enumerate(angles):
            self._orient(angle, "earth", "upright")
            self._hold(
                rec, f"{angle:g}deg", None, cfg.average_s, cfg.settle_s, k / len(angles), angle
            )
            rec.states[-1].site = "earth"
        self._end(rec)

    def _keep(self, record: StepRecord) -> None:
        """Keep a complete step of an earlier session: into the records and this session."""
        if record.status != "complete":
            raise ValueError(f"only a complete step can be kept, not {record.status!r}")
        self.records[record.name] = record
        self.session.write_step(record)
        self._log(
            "info",
            f"{record.name}: kept from the earlier session ({record.raw_v.shape[1]} samples)",
        )
        self._emit(StepFinished(record.name, "complete"))

    # ---------------------------------------------------------------- helpers
    def _orient(self, angle_deg: float, site: str, mount: str) -> None:
        """Move the sensor with the acquisition paused.

        A manual stage waits for the operator as long as they take; a DAQ left running would
        overflow its buffer meanwhile. Nothing recorded during a move is averaged anyway: the
        next state settles on fresh samples.
        """
        daq = self.bench.daq
        if self._daq_running:
            daq.stop()
        self.bench.turntable.set_orientation(angle_deg, site=site, mount=mount)  # type: ignore[arg-type]
        if self._daq_running:
            daq.start()

    _daq_running = False

    def _fields_used(self) -> dict[str, float]:
        """Return the largest field each enabled step applies or meets, tesla."""
        cfg = self.procedure
        used = {
            "reference": cfg.reference.field_t if cfg.reference.enabled else 0.0,
            "orientations": cfg.reference.field_t if cfg.orientations.enabled else 0.0,
            "sweep": cfg.sweep.amplitude_t if cfg.sweep.enabled else 0.0,
            "rotations": EARTH_FIELD_BOUND_T if cfg.rotations.enabled else 0.0,
            "azimuth": EARTH_FIELD_BOUND_T if cfg.azimuth.enabled else 0.0,
        }
        return used

    def _check_limits(self) -> None:
        """Refuse, before anything moves, a procedure the supply's limits cannot carry."""
        cfg = self.procedure
        kmin = float(self._k.min())
        coil = self.bench.coil
        for step in ("reference", "orientations", "sweep"):
            field = self._fields_used()[step]
            if field / kmin > coil.max_current_a:
                raise ConfigError(
                    f"the {step} step needs {field / kmin:.3f} A for {field * 1e6:g} uT, above "
                    f"the supply limit {coil.max_current_a} A; lower the field in the procedure."
                )
        if cfg.sweep.enabled:
            # the sine's steepest slope, 2 pi f A, must stay within the supply's slew limit
            slew = 2 * math.pi * cfg.sweep.frequency_hz * cfg.sweep.amplitude_t / kmin
            if slew > coil.max_slew_a_per_s:
                raise ConfigError(
                    f"the sweep ({cfg.sweep.amplitude_t * 1e6:g} uT at "
                    f"{cfg.sweep.frequency_hz:g} Hz) slews {slew:.2f} A/s, above the supply's "
                    f"{coil.max_slew_a_per_s:g} A/s; lower sweep.frequency_hz or amplitude_t."
                )

    def _expected_max_v(self, field_t: float) -> float:
        return 1.5 * self.procedure.datasheet_sensitivity_v_per_t * field_t

    def _configure_daq(self, expected_max_v: float | None = None) -> None:
        """Configure and start the DAQ for the largest field of the run (or ``expected_max_v``)."""
        if expected_max_v is None:
            expected_max_v = self._expected_max_v(max(self._fields_used().values()))
        d = self.bench.config.daq
        self.bench.daq.configure(
            rate_hz=d.rate_hz,
            range_v=d.range_v,
            expected_max_v=expected_max_v,
            terminal=d.terminal,
            block_size=max(1, round(d.rate_hz * d.block_s)),
        )
        self.bench.daq.start()
        self._daq_running = True
        self._log(
            "info", f"DAQ at {self.bench.daq.rate_hz:g} Hz, range +/-{self.bench.daq.range_v:g} V"
        )

    def _begin(self, name: str) -> StepRecord:
        rec = StepRecord(name=name, rate_hz=self.bench.daq.rate_hz)
        rec.attrs["range_v"] = self.bench.daq.range_v
        self._lost0 = self.bench.daq.lost_samples
        self.records[name] = rec
        self.session.begin_step(rec)
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._count = 0
        return rec

    def _end(self, rec: StepRecord, status: str = "complete") -> None:
        self._consolidate(rec)
        rec.status = status
        rec.lost_samples = self.bench.daq.lost_samples - self._lost0
        self.session.end_step(rec)
        self._emit(StepFinished(rec.name, status))

    def _consolidate(self, rec: StepRecord) -> None:
        if self._chunks:
            rec.raw_v = np.concatenate([rec.raw_v, *[c[0] for c in self._chunks]], axis=1)
            rec.b_t = np.concatenate([rec.b_t, *[c[1] for c in self._chunks]], axis=1)
            rec.t_s = np.concatenate([rec.t_s, *[c[2] for c in self._chunks]])
            self._chunks = []

    def _samples(self, rec: StepRecord) -> int:
        return self._count

    def _read(
        self,
        rec: StepRecord,
        n: int | None,
        field_t: np.ndarray | _SetpointHistory | None,
        frac: float,
    ) -> Any:
        if self.abort.is_set():
            raise Aborted("aborted by the operator")
        block = self.bench.daq.read(n)
        if field_t is None:
            b = np.zeros((3, block.n))
        elif isinstance(field_t, _SetpointHistory):
            b = field_t.at(block.times_s())
        elif field_t.ndim == 2:  # a field per sample (the AO sweep)
            b = field_t[:, : block.n]
        else:
            b = np.repeat(field_t[:, None], block.n, 1)
        self.session.append(block, b)
        self._chunks.append((block.data_v, b, block.times_s()))
        self._count += block.n
        self._emit(Samples(rec.name, block, b))
        self._progress(rec.name, frac)
        return block

    def _wait(self, rec: StepRecord, t_ready_s: float, frac: float) -> None:
        """Read and record (as settling) until the samples reach ``t_ready_s``."""
        while True:
            block = self._read(rec, None, self._last_field, frac)
            if block.t0_s + block.n / block.rate_hz >= t_ready_s:
                return

    _last_field: np.ndarray | None = None

    def _hold(
        self,
        rec: StepRecord,
        label: str,
        field_t: np.ndarray | None,
        average_s: float,
        settle_s: float,
        frac0: float = 0.0,
        angle_deg: float = 0.0,
    ) -> None:
        """Apply ``field_t`` (None: leave the coils), settle, then average ``average_s``."""
        coil = self.bench.coil
        setpoint = np.zeros(3)
        if field_t is not None:
            setpoint = field_t / self._k
            coil.ramp_to(setpoint)
        self._last_field = None if field_t is None else np.asarray(field_t, dtype=np.float64)
        t_ready = self.bench.clock.now() + settle_s
        planned = self._planned_state_s(rec.name)
        self._wait(rec, t_ready, frac0)  # recorded, but outside the averaging window
        self._consolidate(rec)
        t = rec.t_s
        start = int(np.searchsorted(t, t_ready))
        need = start + max(2, round(average_s * rec.rate_hz))
        while self._count < need:
            done = (self._count - start) / max(1, need - start)
            self._read(rec, None, self._last_field, frac0 + done * planned)
        self._consolidate(rec)
        readback = coil.read_currents() if field_t is not None else np.zeros(3)
        rec.states.append(
            StateRecord(
                label=label,
                start=start,
                stop=need,
                field_t=np.zeros(3) if field_t is None else np.asarray(field_t, dtype=np.float64),
                setpoint_a=setpoint,
                readback_a=np.asarray(readback, dtype=np.float64),
                angle_deg=angle_deg,
            )
        )

    def _planned_state_s(self, step: str) -> float:
        """Fraction of a step that one held state takes (for progress)."""
        p = self.procedure
        if step == "reference":
            return 1.0 / (len(reference_directions(p)) * (2 if p.reference.interleave_zero else 1))
        if step == "orientations":
            return 1.0 / (6 * len(p.orientations.orientations))
        if step == "rotations":
            return 1.0 / (len(p.rotations.angles_deg()) * len(p.rotations.mounts))
        if step == "azimuth":
            return 1.0 / len(self.procedure.azimuth.angles_deg())
        return 1.0

    def _planned_s(self, step: str) -> float:
        p = self.procedure
        if step == "connect":
            return p.connect.zero_field_s + 0.2
        if step == "reference":
            n = len(reference_directions(p)) * (2 if p.reference.interleave_zero else 1)
            return n * (p.reference.settle_s + p.reference.average_s + 0.5)
        if step == "orientations":
            n = 6 * len(p.orientations.orientations)
            return n * (p.reference.settle_s + p.reference.average_s + 0.5)
        if step == "rotations":
            n = len(p.rotations.angles_deg()) * len(p.rotations.mounts)
            return n * (p.rotations.settle_s + p.rotations.average_s)
        if step == "sweep":
            return len(p.sweep.axes) * (p.sweep.periods / p.sweep.frequency_hz + p.sweep.settle_s)
        if step == "noise":
            return p.noise.duration_s + 0.5
        if step == "azimuth":
            return len(p.azimuth.angles_deg()) * (p.azimuth.settle_s + p.azimuth.average_s)
        raise ValueError(step)

    def _progress(self, step: str, frac: float) -> None:
        frac = min(max(frac, 0.0), 1.0)
        total = sum(self._planned.values())
        overall = (self._done_s + frac * self._planned[step]) / total
        wall = time.monotonic() - self._wall0
        left = wall / overall * (1 - overall) if overall > 1e-3 else math.nan
        self._emit(Progress(step, frac, overall, left))

    _coils_safe = True

    def _shutdown(self) -> None:
        """Make the coils safe and stop the DAQ; keep what was recorded."""
        for name, rec in self.records.items():
            if rec.status == "running":
                self._consolidate(rec)
                rec.status = "aborted"
                try:
                    self.session.end_step(rec)
                except Exception as exc:  # noqa: BLE001 - the coils matter more than the file
                    self._log("error", f"could not finish step {name} in the session: {exc}")
        try:
            self.bench.coil.safe_off()
        except Exception as exc:  # noqa: BLE001 - whatever it was, say so and stop the DAQ
            self._coils_safe = False
            self._log("error", f"COILS MAY BE ON: safe_off failed: {exc}")
        try:
            self.bench.daq.stop()
        except InstrumentError as exc:
            self._log("warning", f"DAQ stop failed: {exc}")

    def _log(self, level: str, message: str) -> None:
        self._emit(Log(level, message))

    def _emit(self, event: Event) -> None:
        self._on_event(event)
