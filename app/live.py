"""The live transform shared by the desktop app and ``fluxcal monitor``: raw volts to field.

With a calibration, ``B = A (V - o)`` (paper eq. 1) gives the field in the sensor's calibrated
(orthogonal) x, y, z axes, tesla; without one the raw outputs are shown as volts and every line
says so. Heading and inclination follow ``calibration.heading``: lab x = magnetic north at stage
0, z up, y west; the heading is the compass heading of the sensor's x axis, degrees clockwise
from north in [0, 360), ``atan2(B_y, B_x)`` for a level sensor; the inclination is the dip of
the field below the horizontal, positive downwards (``atan2(-B_z, hypot(B_x, B_y))``), so the
northern hemisphere reads positive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.exporting import check_calibration
from calibration.errors import CalibrationError
from calibration.heading import heading_deg as _core_heading_deg
from instruments.interfaces import Block

Array = npt.NDArray[np.float64]

UNCALIBRATED_NOTE = "raw volts, no calibration; a calibration.json gives field and heading"


@dataclass(frozen=True)
class Reading:
    """One summary of a stretch of samples (the mean over it).

    Attributes:
        raw_v: (3,) mean raw outputs, volts.
        field_t: (3,) mean calibrated field, tesla; None without a calibration.
        magnitude_t: |B| of ``field_t``, tesla (NaN without a calibration).
        heading_deg: compass heading of the sensor x axis, [0, 360) (NaN if undefined).
        inclination_deg: dip below horizontal, positive down (NaN if undefined).
    """

    raw_v: Array
    field_t: Array | None
    magnitude_t: float
    heading_deg: float
    inclination_deg: float


def heading_of(field_t: npt.ArrayLike) -> float:
    """Return the heading, degrees in [0, 360), of one (3,) field (NaN: no horizontal part)."""
    b = np.asarray(field_t, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(b)):
        return math.nan
    try:
        return float(_core_heading_deg(b))
    except CalibrationError:
        return math.nan


def inclination_of(field_t: npt.ArrayLike) -> float:
    """Return the inclination in degrees of one (3,) field (positive down), NaN for zero field."""
    b = np.asarray(field_t, dtype=np.float64).reshape(3)
    horizontal = math.hypot(b[0], b[1])
    if not (horizontal > 0 or b[2] != 0) or not np.all(np.isfinite(b)):
        return math.nan
    return math.degrees(math.atan2(-b[2], horizontal))


class LiveField:
    """Turn raw DAQ blocks into the calibrated field, |B|, heading and inclination.

    Args:
        calibration: a calibration.json dict (needs ``transfer_matrix_t_per_v`` and
            ``offset_v``), or None to show raw volts only.

    Raises:
        ConfigError: the calibration lacks A or the offsets, or they are malformed.
    """

    def __init__(self, calibration: Mapping[str, Any] | None) -> None:
        self.calibration = None if calibration is None else dict(calibration)
        if self.calibration is None:
            self.transfer_matrix_t_per_v: Array | None = None
            self.offset_v: Array | None = None
            self.sensor_id = ""
            return
        check_calibration(self.calibration, "calibration")
        self.transfer_matrix_t_per_v = np.asarray(
            self.calibration["transfer_matrix_t_per_v"], dtype=np.float64
        )
        self.offset_v = np.asarray(self.calibration["offset_v"], dtype=np.float64)
        self.sensor_id = str(self.calibration.get("sensor_id", ""))

    @property
    def calibrated(self) -> bool:
        """True when a calibration is loaded (fields in tesla), False for raw volts."""
        return self.transfer_matrix_t_per_v is not None

    def field_t(self, raw_v: npt.ArrayLike) -> Array:
        """Return the (3, N) calibrated field in tesla from (3, N) raw volts: B = A (V - o).

        Raises:
            CalibrationError: no calibration is loaded.
        """
        if self.transfer_matrix_t_per_v is None or self.offset_v is None:
            raise CalibrationError(
                "no calibration is loaded, so volts cannot become tesla; "
                "load a calibration.json or run the calibration first"
            )
        v = np.asarray(raw_v, dtype=np.float64)
        return self.transfer_matrix_t_per_v @ (v - self.offset_v[:, None])

    def read(self, raw_v: npt.ArrayLike) -> Reading:
        """Return the Reading of the mean of (3, N) raw volts."""
        v = np.asarray(raw_v, dtype=np.float64).reshape(3, -1)
        mean_v = v.mean(axis=1)
        if not self.calibrated:
            return Reading(mean_v, None, math.nan, math.nan, math.nan)
        b = self.field_t(mean_v[:, None])[:, 0]
        return Reading(mean_v, b, float(np.linalg.norm(b)), heading_of(b), inclination_of(b))

    def format_line(self, block: Block) -> str:
        """Return one terminal line for a block: time, field (or volts), |B|, heading, dip."""
        r = self.read(block.data_v)
        head = f"t = {block.t0_s:9.2f} s"
        if r.field_t is None:
            volts = "  ".join(f"V{i + 1} = {v:+.6f} V" for i, v in enumerate(r.raw_v))
            return f"{head}  {volts}  ({UNCALIBRATED_NOTE})"
        b_ut = r.field_t * 1e6
        comps = "  ".join(f"B{c} = {v:+9.3f} uT" for c, v in zip("xyz", b_ut, strict=True))
        heading = "   ---  " if math.isnan(r.heading_deg) else f"{r.heading_deg:6.1f} deg"
        incl = "  ---  " if math.isnan(r.inclination_deg) else f"{r.inclination_deg:+5.1f} deg"
        return (
            f"{head}  {comps}  |B| = {r.magnitude_t * 1e6:8.3f} uT  "
            f"heading {heading}  inclination {incl}"
        )
