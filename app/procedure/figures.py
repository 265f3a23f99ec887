"""The arrays behind the result plots (sweep fits, noise spectrum, azimuth response).

The analysis fills a ``Figures`` next to calibration.json; the report and the GUI draw from it.
Everything SI: tesla, volts, hertz, degrees for angles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass
class SweepCurve:
    """One sweep axis: the applied field and the three outputs, and the fitted lines."""

    axis: str  # "x", "y" or "z"
    field_t: Array  # (N,) applied field along the axis (decimated for plotting)
    output_v: Array  # (3, N)
    slope_v_per_t: Array  # (3,) fitted slope of each output
    intercept_v: Array  # (3,)
    linear_range_t: float  # |field| within which the fit was made


@dataclass
class NoiseSpectrum:
    frequency_hz: Array  # (F,)
    density_t_per_rthz: Array  # (3, F)
    averages: int


@dataclass
class AzimuthCurves:
    angle_deg: Array  # (K,) stage angles
    output_v: Array  # (3, K) raw means (paper Fig. 3a, b)
    field_before_t: Array  # (3, K) offsets removed, divided by the sweep sensitivities
    field_after_t: Array  # (3, K) calibrated, B = A (V - o) (paper Fig. 3c, d)
    heading_before_deg: Array  # (K,)
    heading_after_deg: Array  # (K,)


@dataclass
class ReferencePoints:
    labels: list[str]
    field_t: Array  # (3, K) applied
    output_v: Array  # (3, K) state means
    residual_v: Array  # (3, K) of the fit


@dataclass
class Figures:
    sweep: list[SweepCurve] = field(default_factory=list)
    noise: NoiseSpectrum | None = None
    azimuth: AzimuthCurves | None = None
    reference: ReferencePoints | None = None
