"""What a step measured: its raw samples and the states it held, before any analysis.

A ``StepRecord`` is the unit that the session file stores and that the analysis reads, so the
live run and ``fluxcal analyze SESSION.h5`` compute from exactly the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass
class StateRecord:
    """One held state of the bench, and the window of samples averaged for it.

    ``start``/``stop`` index the step's raw samples (``stop`` exclusive). ``field_t`` is the
    applied coil field in the lab frame from the setpoints and the certified coil constants.
    """

    label: str
    start: int
    stop: int
    field_t: Array = field(default_factory=lambda: np.zeros(3))
    setpoint_a: Array = field(default_factory=lambda: np.zeros(3))
    readback_a: Array = field(default_factory=lambda: np.full(3, np.nan))
    angle_deg: float = 0.0
    site: str = "coil"
    mount: str = "upright"


@dataclass
class StepRecord:
    """Everything one step recorded.

    Attributes:
        name: the step ("connect", "reference", "sweep", "noise", "azimuth").
        rate_hz: DAQ sample rate.
        raw_v: (3, N) volts, every sample in order of acquisition.
        t_s: (N,) sample timestamps on the DAQ clock.
        b_t: (3, N) commanded coil field per sample (lab frame), tesla.
        states: the held states with their averaging windows.
        status: "running", "complete", "aborted" or "failed".
        lost_samples: samples the DAQ reported lost during the step.
        attrs: small step facts (sweep axis order, sweep frequency, range used).
    """

    name: str
    rate_hz: float
    raw_v: Array = field(default_factory=lambda: np.zeros((3, 0)))
    t_s: Array = field(default_factory=lambda: np.zeros(0))
    b_t: Array = field(default_factory=lambda: np.zeros((3, 0)))
    states: list[StateRecord] = field(default_factory=list)
    status: str = "running"
    lost_samples: int = 0
    attrs: dict[str, object] = field(default_factory=dict)

    def state_means(self) -> tuple[Array, Array, Array]:
        """Return (fields (3,K), mean outputs (3,K), std of each mean (3,K)) over the states."""
        fields = np.array([s.field_t for s in self.states], dtype=np.float64).T.reshape(3, -1)
        means = np.empty((3, len(self.states)))
        sems = np.empty((3, len(self.states)))
        for k, s in enumerate(self.states):
            window = self.raw_v[:, s.start : s.stop]
            means[:, k] = window.mean(axis=1)
            n = window.shape[1]
            sems[:, k] = window.std(axis=1, ddof=1) / np.sqrt(n) if n > 1 else np.nan
        return fields, means, sems
