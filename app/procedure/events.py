"""What a running sequence reports: the CLI prints these, the GUI turns them into signals."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from instruments.interfaces import Block


@dataclass(frozen=True)
class StepStarted:
    step: str
    index: int  # 0-based among the steps that run
    total: int


@dataclass(frozen=True)
class Progress:
    step: str
    step_fraction: float  # 0..1 of the current step
    overall_fraction: float  # 0..1 of the whole run
    time_left_s: float  # wall-clock estimate for the whole run


@dataclass(frozen=True)
class Log:
    level: str  # "info", "warning" or "error"
    message: str


@dataclass(frozen=True)
class Samples:
    """A block just acquired, with the commanded coil field for each sample (for live views)."""

    step: str
    block: Block
    field_t: npt.NDArray[np.float64]  # (3, N)


@dataclass(frozen=True)
class StepFinished:
    step: str
    status: str  # "complete", "aborted", "failed"


@dataclass(frozen=True)
class Finished:
    status: str  # "complete", "aborted", "failed"
    calibration: dict[str, Any] | None
    error: str | None = None


Event = StepStarted | Progress | Log | Samples | StepFinished | Finished
