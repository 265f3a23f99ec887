"""The virtual bench: one physics model of coil, shield, sensor, rotation stage and DAQ.

The chain, evaluated at every sample time ``t`` of the continuous acquisition:

1. Coil currents ``I(t)`` (3,) A. Each setpoint change (or output switch) starts a first-order
   segment ``I = T + (I0 - T) exp(-(t - t_e) / tau)`` towards the target ``T`` (the setpoint, or
   0 for an output that is off), with ``tau = settle_s / ln(1 / SETTLE_FRACTION)``: a step has
   settled to 1 ppm of its size ``settle_s`` after it. Switching an output off drops its current
   to zero at once (the supply opens its output). While an AO waveform runs (started with the
   acquisition) it drives the currents directly, sample-synchronous: AI sample ``k`` sees AO
   sample ``k`` (zero-order hold, regenerated cyclically), times the output states.
2. Lab field ``B(t)``: at site ``"coil"`` ``B = C I + ambient + drift * t`` (``t`` bench seconds
   since the bench's clock started; column ``j`` of ``C`` is ``constant_j`` times coil axis
   ``j``); at site ``"earth"`` ``B = earth_field_t`` (outside the coil and its shield).
3. Sensor frame: the sensor turned by ``R = Rz(angle) @ R_mount`` (``R_mount`` = identity for
   ``"upright"``, ``diag(1, -1, -1)`` = 180 deg about lab x for ``"flipped-x"``, ``Rx(+90 deg)``
   for ``"side-x"``) sees ``R^T B``.
4. Sensor: field-equivalent ``u_i = n_i . (R^T B) + noise_i`` (tesla; noise white + 1/f, see
   ``instruments.sim.noise``), then the smooth saturation ``sat(u)`` (``saturate_t``), then
   ``V_i = S_i sat(u_i) + o_i``: inside the linear range this is ``V = M R^T B + o + S n``.
5. DAQ: ``+ N(0, input_noise_v^2)``, clipped to the input range, quantized to ``bits`` over
   ``+/- range_v`` (codes ``-2^(bits-1) .. 2^(bits-1) - 1`` times ``2 range_v / 2^bits``).

Reads and time: the acquisition starts at ``t0`` = the clock's time at ``start_acquisition``;
sample ``k`` is taken at ``t0 + k / rate``. ``acquire(n)`` returns the next ``n`` samples: it
first waits on the clock until the last one exists (free-running clock: time jumps there). The
DAQ's buffer holds ``buffer_s`` seconds: when a read finds more unread samples than that (the
reader lagged, on either clock), the oldest are lost, counted in ``lost_samples``, skipped (the
block's ``first_index`` shows the gap) and the read raises ``DaqOverflowError`` with the count,
as DAQmx does with -200279; the next read continues with the oldest sample still buffered.

``truth()`` returns what the bench was built from. It exists for tests; nothing downstream (the
sequencer, the GUI, the emulators' answers) may read it: they use the Protocol drivers only.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from instruments.errors import (
    CoilLimitError,
    ConfigError,
    DaqError,
    DaqOverflowError,
    DaqTimeoutError,
)
from instruments.interfaces import Block, Clock, Mount, Site
from instruments.sim.clock import SimClock
from instruments.sim.noise import ColoredNoise
from instruments.sim.scenario import Scenario, load_scenario

Float64Array = npt.NDArray[np.float64]

NI_RANGES_V = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
"""The input ranges (+/- V) ``range_v = "auto"`` chooses from, like an NI multifunction DAQ."""

SATURATION_KNEE_FRACTION = 0.25
"""Soft-saturation width as a fraction of linear_range_t: the output tends to 1.25 x the range."""

AUTO_RANGE_NOISE_SIGMAS = 5.0
"""``auto`` leaves room for this many standard deviations of noise above the largest signal."""

BENCH_FAULTS = ("sensor-saturation", "daq-overflow", "daq-stall")
"""Faults the bench itself acts on."""

LINK_FAULTS = (
    "coil-link-drop",
    "coil-garbage",
    "coil-partial",
    "coil-error",
    "coil-slow",
    "coil-stuck",
)
"""Faults the serial emulators act on; the bench only records them in ``faults``."""

FAULTS = BENCH_FAULTS + LINK_FAULTS

DAQ_STALL_S = 5.0
"""Wall seconds a ``daq-stall`` keeps the DAQ from delivering (a USB transfer that hangs)."""

_SITES = ("coil", "earth")
_MOUNTS = ("upright", "flipped-x", "side-x")
_EPS = 1e-9


def saturate_t(u_t: Float64Array, linear_range_t: float) -> Float64Array:
    """Return the sensor's saturation curve applied to field-equivalents ``u_t`` (T, any shape).

    Linear (identity) for ``|u| <= L``; beyond, ``sign(u) (L + w tanh((|u| - L) / w))`` with
    ``w = SATURATION_KNEE_FRACTION * L``: continuous with a continuous slope at ``L`` and tending
    to the saturation level ``L + w``.
    """
    u = np.array(u_t, dtype=np.float64)
    knee_t = SATURATION_KNEE_FRACTION * linear_range_t
    over = np.abs(u) > linear_range_t
    if np.any(over):
        excess = np.abs(u[over]) - linear_range_t
        u[over] = np.sign(u[over]) * (linear_range_t + knee_t * np.tanh(excess / knee_t))
    return u


def saturation_level_t(linear_range_t: float) -> float:
    """Return the field-equivalent the saturated sensor tends to, ``L (1 + knee fraction)``, T."""
    return linear_range_t * (1.0 + SATURATION_KNEE_FRACTION)


def quantum_v(range_v: float, bits: int) -> float:
    """Return the quantization step ``2 range_v / 2^bits`` in volts (0 for bits = 0)."""
    return 0.0 if bits == 0 else 2.0 * range_v / 2.0**bits


def digitize_v(v: Float64Array, range_v: float, bits: int) -> Float64Array:
    """Return volts ``v`` clipped to ``+/- range_v`` and quantized to ``bits`` (0: clip only)."""
    clipped = np.clip(np.asarray(v, dtype=np.float64), -range_v, range_v)
    if bits == 0:
        return clipped
    q = quantum_v(range_v, bits)
    half = 2.0 ** (bits - 1)
    codes = np.clip(np.round(clipped / q), -half, half - 1.0)
    return codes * q


def choose_range_v(expected_max_v: float) -> float:
    """Return the smallest NI range (+/- V) that holds ``expected_max_v`` (10 V if none does)."""
    if not math.isfinite(expected_max_v) or expected_max_v < 0:
        raise ConfigError(
            f"expected_max_v = {expected_max_v} V must be a finite number >= 0 for range 'auto'."
        )
    for r in NI_RANGES_V:
        if expected_max_v <= r:
            return r
    return NI_RANGES_V[-1]


def rotation(angle_deg: float, mount: Mount) -> Float64Array:
    """Return R (3, 3) = Rz(angle_deg) @ R_mount: the sensor's orientation in the lab frame.

    R_mount is the identity ("upright"), 180 deg about lab x ("flipped-x") or +90 deg about lab x
    ("side-x": the sensor's y axis along lab +z, its z axis along lab -y).
    """
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if mount == "flipped-x":
        r_mount = np.diag([1.0, -1.0, -1.0])
    elif mount == "side-x":
        r_mount = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    else:
        r_mount = np.eye(3)
    return rz @ r_mount


@dataclass(frozen=True)
class BenchTruth:
    """What the bench was built from. FOR TESTS ONLY: nothing downstream may read it.

    Attributes (SI, lab frame):
        matrix_v_per_t: M (3, 3), row i = S_i n_i.
        offset_v: o (3,).
        coil_matrix_t_per_a: C (3, 3), column j = constant_j times unit coil axis j.
        noise_t_per_rthz, noise_corner_hz: (3,) sensor noise density at 1 Hz and 1/f corner.
        noise_v_per_rthz: (3,) the same density at the output, S_i e_i.
        ambient_t, ambient_drift_t_per_s, earth_field_t: (3,) fields and drift.
        linear_range_t, saturation_t: linear range and saturation level (field-equivalent).
        time_constant_s: the coil current's first-order time constant.
        input_noise_v, bits: the DAQ's input noise (rms) and resolution.
    """

    matrix_v_per_t: Float64Array
    offset_v: Float64Array
    coil_matrix_t_per_a: Float64Array
    sensitivity_v_per_t: Float64Array
    directions: Float64Array
    noise_t_per_rthz: Float64Array
    noise_corner_hz: Float64Array
    noise_v_per_rthz: Float64Array
    ambient_t: Float64Array
    ambient_drift_t_per_s: Float64Array
    earth_field_t: Float64Array
    linear_range_t: float
    saturation_t: float
    time_constant_s: float
    input_noise_v: float
    bits: int

    @property
    def transfer_matrix_t_per_v(self) -> Float64Array:
        """Return A = M^-1 (3, 3) T/V, the matrix a calibration should find (paper eq. 1)."""
        return np.linalg.inv(self.matrix_v_per_t)


@dataclass
class _CoilSegment:
    t_s: float
    start_a: Float64Array  # (3,) current at t_s
    target_a: Float64Array  # (3,) setpoint times output state
    on: tuple[bool, bool, bool]


@dataclass
class _Placement:
    t_s: float
    angle_deg: float
    site: Site
    mount: Mount
    rotation: Float64Array


@dataclass
class _Acquisition:
    t0_s: float
    rate_hz: float
    range_v: float
    buffer_samples: int
    noise: ColoredNoise
    ao_currents_a: Float64Array | None
    ao_rate_hz: float
    cursor: int = 0
    lost: int = 0


class VirtualBench:
    """The whole calibration bench as a physics model; thread-safe (one lock).

    Args:
        scenario: the truth to simulate (None: the shipped paper scenario).
        clock: the bench's clock (None: a free-running ``SimClock``).
    """

    def __init__(self, scenario: Scenario | None = None, clock: Clock | None = None) -> None:
        self._scenario = load_scenario() if scenario is None else scenario
        self._clock: Clock = SimClock() if clock is None else clock
        self._lock = threading.RLock()
        sc = self._scenario
        self._m = sc.sensor.matrix_v_per_t()
        self._s = np.asarray(sc.sensor.sensitivity_v_per_t, dtype=np.float64)
        self._n = sc.sensor.directions()
        self._o = np.asarray(sc.sensor.offset_v, dtype=np.float64)
        self._c = sc.coil.matrix_t_per_a()
        self._tau_s = sc.coil.time_constant_s
        self._ambient_t = np.asarray(sc.environment.ambient_t, dtype=np.float64)
        self._drift_t_per_s = np.asarray(sc.environment.ambient_drift_t_per_s, dtype=np.float64)
        self._earth_t = np.asarray(sc.environment.earth_field_t, dtype=np.float64)
        seeds = np.random.SeedSequence(sc.seed).spawn(2)
        self._sensor_rng = np.random.Generator(np.random.PCG64(seeds[0]))
        self._daq_rng = np.random.Generator(np.random.PCG64(seeds[1]))
        t = self._clock.now()
        self._setpoints_a = np.zeros(3)
        self._on = (False, False, False)
        self._segments = [_CoilSegment(t, np.zeros(3), np.zeros(3), self._on)]
        self._placements = [_Placement(t, 0.0, "coil", "upright", np.eye(3))]
        self._acq: _Acquisition | None = None
        self._last_rate_hz = sc.daq.rate_hz
        self._last_range_v = self._resolve_range(sc.daq.range_v)
        self._last_lost = 0
        self._ao_pending: tuple[Float64Array, float] | None = None
        self._overflow_pending = False
        self._stall_until_wall_s = 0.0
        self.stall_s = DAQ_STALL_S
        """How long the next ``daq-stall`` lasts, wall seconds."""
        self.faults: list[str] = []
        """Faults injected so far (names from ``FAULTS``); emulators may append link faults."""

    # -- identity and time -------------------------------------------------------------------

    @property
    def scenario(self) -> Scenario:
        """Return the scenario the bench simulates."""
        return self._scenario

    @property
    def clock(self) -> Clock:
        """Return the bench's clock."""
        return self._clock

    def now(self) -> float:
        """Return the bench time in seconds."""
        return self._clock.now()

    # -- coil side ---------------------------------------------------------------------------

    def set_coil_current(self, axis: int, current_a: float) -> None:
        """Set one axis's current setpoint in amperes (checked against max_current_a first)."""
        self._check_axis(axis)
        with self._lock:
            currents = self._setpoints_a.copy()
            currents[axis] = current_a
            self.set_coil_currents(currents)

    def set_coil_currents(self, currents_a: Sequence[float] | Float64Array) -> None:
        """Set the three current setpoints (3,) A; out-of-limit values raise, nothing applied."""
        currents = self._check_currents(currents_a)
        with self._lock:
            self._setpoints_a = currents
            self._push_coil_event()

    def coil_setpoints_a(self) -> Float64Array:
        """Return the (3,) current setpoints in amperes."""
        with self._lock:
            return self._setpoints_a.copy()

    def coil_currents_a(self) -> Float64Array:
        """Return the (3,) actual coil currents now, in amperes (settling, AO, outputs)."""
        with self._lock:
            return self._currents_at(np.array([self._clock.now()]))[:, 0]

    def set_output(self, axis: int, on: bool) -> None:
        """Switch one axis's output on or off (off: its current drops to zero at once)."""
        self._check_axis(axis)
        with self._lock:
            states = list(self._on)
            states[axis] = bool(on)
            self._on = (states[0], states[1], states[2])
            self._push_coil_event()

    def output_on(self) -> tuple[bool, bool, bool]:
        """Return the three output states."""
        with self._lock:
            return self._on

    def set_ao_waveform(self, currents_a: Float64Array, rate_hz: float) -> None:
        """Queue a (3, N) coil-current waveform (A) at ``rate_hz`` for the next acquisition."""
        wave = np.array(currents_a, dtype=np.float64)
        if wave.ndim != 2 or wave.shape[0] != 3 or wave.shape[1] < 1:
            raise ConfigError(
                f"AO waveform has shape {wave.shape}; it must be (3, N) amperes with N >= 1."
            )
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"AO rate_hz = {rate_hz} must be > 0.")
        if not np.all(np.isfinite(wave)):
            raise ConfigError("AO waveform contains NaN or inf; give finite currents.")
        limit = self._scenario.coil.max_current_a
        peak = np.max(np.abs(wave), axis=1)
        for axis, p in enumerate(peak):
            if p > limit * (1 + 1e-12):
                raise CoilLimitError(
                    f"AO waveform axis {axis} peaks at {p:.6g} A, beyond the coil's "
                    f"max_current_a = {limit} A; scale the waveform down."
                )
        with self._lock:
            self._ao_pending = (wave, float(rate_hz))

    def clear_ao_waveform(self) -> None:
        """Drop a queued AO waveform."""
        with self._lock:
            self._ao_pending = None

    # -- placement ---------------------------------------------------------------------------

    def set_orientation(
        self, angle_deg: float, site: Site = "coil", mount: Mount = "upright"
    ) -> None:
        """Place the sensor at ``angle_deg`` about lab +z on ``site`` with ``mount``."""
        if not math.isfinite(angle_deg):
            raise ConfigError(f"orientation angle_deg = {angle_deg} must be finite.")
        if site not in _SITES:
            raise ConfigError(f"site = {site!r}; it must be one of {', '.join(_SITES)}.")
        if mount not in _MOUNTS:
            raise ConfigError(f"mount = {mount!r}; it must be one of {', '.join(_MOUNTS)}.")
        with self._lock:
            t = self._clock.now()
            placement = _Placement(t, float(angle_deg), site, mount, rotation(angle_deg, mount))
            if self._placements[-1].t_s >= t:
                self._placements[-1] = placement
            else:
                self._placements.append(placement)
            self._prune()

    def orientation(self) -> tuple[float, Site, Mount]:
        """Return the sensor's (angle_deg, site, mount)."""
        with self._lock:
            p = self._placements[-1]
            return p.angle_deg, p.site, p.mount

    # -- DAQ side ----------------------------------------------------------------------------

    @property
    def acquiring(self) -> bool:
        """True while an acquisition runs."""
        with self._lock:
            return self._acq is not None

    @property
    def rate_hz(self) -> float:
        """Return the sample rate of the running (or last) acquisition, Hz."""
        with self._lock:
            return self._acq.rate_hz if self._acq is not None else self._last_rate_hz

    @property
    def range_v(self) -> float:
        """Return the input range (+/- V) of the running (or last, or default) acquisition."""
        with self._lock:
            return self._acq.range_v if self._acq is not None else self._last_range_v

    @property
    def lost_samples(self) -> int:
        """Return the samples lost since the acquisition started (overflow)."""
        with self._lock:
            return self._acq.lost if self._acq is not None else self._last_lost

    def expected_max_v(self) -> float:
        """Return the largest |output| (V) the scenario can produce: the basis of ``auto``."""
        sc = self._scenario
        imax = sc.coil.max_current_a
        coil_t = imax * np.abs(self._n @ self._c).sum(axis=1) + np.abs(self._n @ self._ambient_t)
        earth_t = np.full(3, float(np.linalg.norm(self._earth_t)))
        field_t = np.minimum(
            np.maximum(coil_t, earth_t), saturation_level_t(sc.sensor.linear_range_t)
        )
        e = np.asarray(sc.sensor.noise_t_per_rthz, dtype=np.float64)
        fc = np.asarray(sc.sensor.noise_corner_hz, dtype=np.float64)
        white_rms_v = self._s * e * np.sqrt(sc.daq.rate_hz / 2.0 / (1.0 + fc))
        noise_v = np.hypot(white_rms_v, sc.daq.input_noise_v)
        peak = self._s * field_t + np.abs(self._o) + AUTO_RANGE_NOISE_SIGMAS * noise_v
        return float(np.max(peak))

    def start_acquisition(
        self, rate_hz: float | None = None, range_v: float | str | None = None
    ) -> None:
        """Start continuous acquisition (None: the scenario's rate and range; "auto" allowed)."""
        daq = self._scenario.daq
        rate = daq.rate_hz if rate_hz is None else float(rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"rate_hz = {rate_hz} must be > 0 samples/s.")
        chosen_range = self._resolve_range(daq.range_v if range_v is None else range_v)
        buffer_samples = max(1, round(daq.buffer_s * rate))
        with self._lock:
            if self._acq is not None:
                raise DaqError("virtual DAQ: the acquisition is already running; stop it first.")
            t0 = self._clock.now()
            noise = ColoredNoise(
                np.asarray(self._scenario.sensor.noise_t_per_rthz),
                np.asarray(self._scenario.sensor.noise_corner_hz),
                rate,
                self._sensor_rng,
            )
            ao, ao_rate = (None, 0.0) if self._ao_pending is None else self._ao_pending
            self._ao_pending = None
            self._acq = _Acquisition(t0, rate, chosen_range, buffer_samples, noise, ao, ao_rate)
            self._last_rate_hz = rate
            self._last_range_v = chosen_range
            self._last_lost = 0

    def stop_acquisition(self) -> None:
        """Stop the acquisition (and its AO); unread samples are discarded."""
        with self._lock:
            acq = self._acq
            if acq is None:
                return
            if acq.ao_currents_a is not None:
                # The AO stops: the supply goes back to its own setpoints from where the AO left it.
                t = self._clock.now()
                start = self._currents_at(np.array([t]))[:, 0]
                self._acq = None
                self._push_coil_event(start_a=start, t_s=t)
            self._acq = None
            self._last_lost = acq.lost
            self._prune()

    def acquire(self, n: int, timeout_s: float | None = None) -> Block:
        """Return the next ``n`` samples (3, n) V, waiting on the clock until they exist.

        Raises DaqOverflowError (samples lost, counted) when more than the buffer lay unread,
        and DaqTimeoutError when the samples would take longer than ``timeout_s`` wall seconds.
        """
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ConfigError(f"acquire n = {n!r}; ask for a whole number of samples >= 1.")
        n = int(n)
        with self._lock:
            acq = self._require_acq()
            self._check_overflow(acq)
            t_last = acq.t0_s + (acq.cursor + n - 1) / acq.rate_hz
        self._wait_out_stall(timeout_s, n, acq.rate_hz)
        self._wait_until(t_last, timeout_s, n, acq.rate_hz)
        with self._lock:
            if self._acq is not acq:
                raise DaqError("virtual DAQ: the acquisition was stopped during the read.")
            if self._overflow_pending:
                # The injected fault: these samples were overwritten before the read got them.
                self._overflow_pending = False
                lost = max(0, self._samples_existing(acq) - acq.cursor)
                self._lose(acq, lost, "injected fault 'daq-overflow'")
            first = acq.cursor
            data = self._generate(acq, first, n)
            acq.cursor += n
            self._prune()
            return Block(
                t0_s=acq.t0_s + first / acq.rate_hz,
                rate_hz=acq.rate_hz,
                data_v=data,
                first_index=first,
            )

    # -- faults ------------------------------------------------------------------------------

    def inject_fault(self, name: str) -> None:
        """Inject a fault from ``FAULTS`` (bench faults act at once; link faults are recorded)."""
        if name not in FAULTS:
            raise ConfigError(f"unknown fault {name!r}; the known faults are: {', '.join(FAULTS)}.")
        with self._lock:
            if name not in self.faults:
                self.faults.append(name)
            if name == "daq-overflow":
                self._overflow_pending = True
            if name == "daq-stall":
                self._stall_until_wall_s = time.monotonic() + self.stall_s

    def clear_fault(self, name: str) -> None:
        """Clear an injected fault (no error if it was not active)."""
        with self._lock:
            while name in self.faults:
                self.faults.remove(name)
            if name == "daq-overflow":
                self._overflow_pending = False
            if name == "daq-stall":
                self._stall_until_wall_s = 0.0

    def has_fault(self, name: str) -> bool:
        """True when fault ``name`` is active."""
        with self._lock:
            return name in self.faults

    # -- truth (tests only) ------------------------------------------------------------------

    def truth(self) -> BenchTruth:
        """Return the bench's truth. FOR TESTS ONLY: the sequencer and GUI must never call it."""
        sc = self._scenario
        e = np.asarray(sc.sensor.noise_t_per_rthz, dtype=np.float64)
        return BenchTruth(
            matrix_v_per_t=self._m.copy(),
            offset_v=self._o.copy(),
            coil_matrix_t_per_a=self._c.copy(),
            sensitivity_v_per_t=self._s.copy(),
            directions=self._n.copy(),
            noise_t_per_rthz=e,
            noise_corner_hz=np.asarray(sc.sensor.noise_corner_hz, dtype=np.float64),
            noise_v_per_rthz=self._s * e,
            ambient_t=self._ambient_t.copy(),
            ambient_drift_t_per_s=self._drift_t_per_s.copy(),
            earth_field_t=self._earth_t.copy(),
            linear_range_t=sc.sensor.linear_range_t,
            saturation_t=saturation_level_t(sc.sensor.linear_range_t),
            time_constant_s=self._tau_s,
            input_noise_v=sc.daq.input_noise_v,
            bits=sc.daq.bits,
        )

    # -- internals ---------------------------------------------------------------------------

    def _check_axis(self, axis: int) -> None:
        if isinstance(axis, bool) or not isinstance(axis, int | np.integer) or not 0 <= axis < 3:
            raise ConfigError(f"coil axis = {axis!r}; it must be 0 (x), 1 (y) or 2 (z).")

    def _check_currents(self, currents_a: Sequence[float] | Float64Array) -> Float64Array:
        currents = np.array(currents_a, dtype=np.float64).reshape(-1)
        if currents.shape != (3,):
            raise ConfigError(f"coil currents have shape {currents.shape}; give three amperes.")
        limit = self._scenario.coil.max_current_a
        for axis, c in enumerate(currents):
            if not math.isfinite(c):
                raise CoilLimitError(f"coil axis {axis} current {c} A is not finite.")
            if abs(c) > limit * (1 + 1e-12):
                raise CoilLimitError(
                    f"coil axis {axis}: {c:+.6g} A is outside the supply's +/-{limit} A "
                    "(scenario coil.max_current_a); nothing was applied."
                )
        return currents

    def _resolve_range(self, range_v: float | str) -> float:
        if range_v == "auto":
            return choose_range_v(self.expected_max_v())
        if isinstance(range_v, bool) or not isinstance(range_v, int | float):
            raise ConfigError(f'range_v = {range_v!r}; give a positive number of volts or "auto".')
        if not (math.isfinite(range_v) and range_v > 0):
            raise ConfigError(f'range_v = {range_v} V must be a positive number or "auto".')
        return float(range_v)

    def _push_coil_event(
        self, start_a: Float64Array | None = None, t_s: float | None = None
    ) -> None:
        """Start a new settling segment now from the present current towards the setpoints."""
        t = self._clock.now() if t_s is None else t_s
        on = np.array(self._on)
        last = self._segments[-1]
        if start_a is None:
            start_a = last.start_a if last.t_s >= t else self._currents_at(np.array([t]))[:, 0]
        start = np.where(on, start_a, 0.0)
        segment = _CoilSegment(t, start, np.where(on, self._setpoints_a, 0.0), self._on)
        if last.t_s >= t:
            self._segments[-1] = segment
        else:
            self._segments.append(segment)
        self._prune()

    @staticmethod
    def _spans(starts_s: list[float], t: Float64Array) -> list[tuple[int, int, int]]:
        """Return (item, i0, i1): samples ``t[i0:i1]`` (sorted times) fall in history item."""
        edges = np.searchsorted(t, np.asarray(starts_s[1:]), side="right")
        bounds = [0, *(int(e) for e in edges), t.size]
        return [
            (k, bounds[k], bounds[k + 1]) for k in range(len(starts_s)) if bounds[k + 1] > bounds[k]
        ]

    def _currents_at(self, t: Float64Array) -> Float64Array:
        """Return the (3, n) coil currents at sorted bench times ``t`` (n,)."""
        out = np.empty((3, t.size))
        on_mask = np.empty((3, t.size), dtype=bool)
        for k, i0, i1 in self._spans([seg.t_s for seg in self._segments], t):
            seg = self._segments[k]
            if self._tau_s > 0:
                decay = np.exp(-np.maximum(t[i0:i1] - seg.t_s, 0.0) / self._tau_s)
            else:
                decay = np.zeros(i1 - i0)
            out[:, i0:i1] = seg.target_a[:, None] + (seg.start_a - seg.target_a)[:, None] * decay
            on_mask[:, i0:i1] = np.array(seg.on)[:, None]
        acq = self._acq
        if acq is not None and acq.ao_currents_a is not None:
            wave = acq.ao_currents_a
            j = np.floor((t - acq.t0_s) * acq.ao_rate_hz + _EPS).astype(np.int64)
            running = j >= 0
            values = wave[:, np.mod(j, wave.shape[1])]
            out = np.where(running[None, :], values * on_mask, out)
        return out

    def _field_in_sensor_frame(self, t: Float64Array, currents: Float64Array) -> Float64Array:
        """Return the (3, n) field (T) the sensor sees at sorted times ``t`` (n,)."""
        b_sensor = np.empty((3, t.size))
        for k, i0, i1 in self._spans([p.t_s for p in self._placements], t):
            p = self._placements[k]
            if p.site == "coil":
                b_lab = (
                    self._c @ currents[:, i0:i1]
                    + self._ambient_t[:, None]
                    + self._drift_t_per_s[:, None] * t[None, i0:i1]
                )
                b_sensor[:, i0:i1] = p.rotation.T @ b_lab
            else:
                b_sensor[:, i0:i1] = (p.rotation.T @ self._earth_t)[:, None]
        return b_sensor

    def _generate(self, acq: _Acquisition, first: int, n: int) -> Float64Array:
        """Return the (3, n) volts of samples ``first .. first + n - 1``."""
        sc = self._scenario
        t = acq.t0_s + (first + np.arange(n, dtype=np.float64)) / acq.rate_hz
        currents = self._currents_at(t)
        b_sensor = self._field_in_sensor_frame(t, currents)
        u_t = self._n @ b_sensor + acq.noise.generate(n)
        if "sensor-saturation" in self.faults:
            u_t = np.full_like(u_t, saturation_level_t(sc.sensor.linear_range_t))
        else:
            u_t = saturate_t(u_t, sc.sensor.linear_range_t)
        v = self._s[:, None] * u_t + self._o[:, None]
        if sc.daq.input_noise_v > 0:
            v = v + sc.daq.input_noise_v * self._daq_rng.standard_normal((n, 3)).T
        return np.ascontiguousarray(digitize_v(v, acq.range_v, sc.daq.bits))

    def _require_acq(self) -> _Acquisition:
        if self._acq is None:
            raise DaqError("virtual DAQ: no acquisition is running; call start first.")
        return self._acq

    def _samples_existing(self, acq: _Acquisition) -> int:
        """Return how many samples have been taken by now (those with t <= now)."""
        elapsed = self._clock.now() - acq.t0_s
        return 0 if elapsed < 0 else math.floor(elapsed * acq.rate_hz + _EPS) + 1

    def _check_overflow(self, acq: _Acquisition) -> None:
        unread = self._samples_existing(acq) - acq.cursor
        if unread > acq.buffer_samples:
            self._lose(acq, unread - acq.buffer_samples, "the reads lagged behind the clock")

    def _lose(self, acq: _Acquisition, lost: int, why: str) -> None:
        if lost <= 0:
            lost = 1  # an overflow always loses at least one sample
        acq.noise.skip(lost)
        acq.cursor += lost
        acq.lost += lost
        self._prune()
        raise DaqOverflowError(
            f"virtual DAQ: {lost} samples lost ({acq.lost} since start; {why}); the buffer "
            f"holds {acq.buffer_samples} samples ({acq.buffer_samples / acq.rate_hz:g} s): read "
            "more often or in larger blocks (like DAQmx error -200279)."
        )

    def _wait_out_stall(self, timeout_s: float | None, n: int, rate_hz: float) -> None:
        """Block while an injected ``daq-stall`` lasts; past ``timeout_s`` (wall): time out."""
        left_s = self._stall_until_wall_s - time.monotonic()
        if left_s <= 0:
            return
        if timeout_s is not None and left_s > timeout_s:
            time.sleep(timeout_s)
            raise DaqTimeoutError(
                f"virtual DAQ: {n} samples at {rate_hz:g} Hz did not arrive within {timeout_s:g} s "
                "(injected fault 'daq-stall': the device stopped delivering); check its cable "
                "and power, or give a longer timeout."
            )
        time.sleep(left_s)

    def _wait_until(self, t_s: float, timeout_s: float | None, n: int, rate_hz: float) -> None:
        clock = self._clock
        remaining_s = t_s - clock.now()
        if remaining_s <= 0:
            return
        if isinstance(clock, SimClock):
            wall_s = 0.0 if clock.free_running else remaining_s / clock.speed
            if timeout_s is not None and wall_s > timeout_s:
                clock.sleep(timeout_s * clock.speed)
                raise DaqTimeoutError(
                    f"virtual DAQ: {n} samples at {rate_hz:g} Hz did not arrive within "
                    f"{timeout_s:g} s; read fewer samples or give a longer timeout."
                )
            clock.sleep_until(t_s)
            return
        if timeout_s is not None and remaining_s > timeout_s:
            clock.sleep(timeout_s)
            raise DaqTimeoutError(
                f"virtual DAQ: {n} samples at {rate_hz:g} Hz did not arrive within "
                f"{timeout_s:g} s; read fewer samples or give a longer timeout."
            )
        while (left := t_s - clock.now()) > 0:
            clock.sleep(left)

    def _prune(self) -> None:
        """Drop history no future sample can need (before the read cursor, or before now)."""
        acq = self._acq
        now = self._clock.now()
        if acq is not None:
            # Samples older than the buffer will be lost, not generated: their history can go.
            oldest_kept_s = now - (acq.buffer_samples + 2) / acq.rate_hz
            horizon = max(acq.t0_s + acq.cursor / acq.rate_hz, oldest_kept_s)
        else:
            horizon = now
        for history in (self._segments, self._placements):
            keep = 0
            for i, item in enumerate(history):
                if item.t_s <= horizon:
                    keep = i
                else:
                    break
            if keep:
                del history[:keep]
