"""Heading and the azimuth response of a rotation about z (paper section 3.2, Fig. 3).

Frame convention (docs/conventions.md, "Heading and azimuth")
-------------------------------------------------------------
- Lab frame: x points to magnetic north when the rotation stage is at 0 deg, z points up, and
  y = z cross x points west. In the northern hemisphere the Earth's field therefore has
  ``B_z < 0``; the default scenario's field is (25e-6, 0, -39e-6) T.
- Sensor frame: the calibrated field ``B = A (V - o)`` is given in the sensor's own (virtual,
  orthogonal) x, y, z axes, which coincide with the lab axes at stage angle 0.
- Stage angles are right-hand rotations of the sensor about lab +z: +theta turns the sensor's
  x axis counter-clockwise seen from above, from north towards west.
- Heading is the compass heading of the sensor's x axis: degrees clockwise from magnetic north
  (east = 90), in [0, 360). For a level sensor with field ``b`` in its frame,
  ``heading = atan2(b_y, b_x)``: the x axis at heading psi lies along (cos psi, -sin psi, 0) in
  the lab, so ``b_x = B_h cos psi`` and ``b_y = B_h sin psi`` with B_h the horizontal field.
  Turning the stage by +theta therefore changes the heading by -theta.

Tilt compensation
-----------------
An accelerometer at rest measures the specific force, which points up: ``(0, 0, +g)`` for a level
sensor. The sensor's attitude is ``R = R_z(yaw) R_y(pitch) R_x(roll)`` (sensor to level frame,
all right-hand rotations), so the specific force in the sensor frame is
``f = g (-sin pitch, sin roll cos pitch, cos roll cos pitch)`` and

    roll  = atan2(f_y, f_z)                    positive roll lifts the sensor's y axis,
    pitch = atan2(-f_x, sqrt(f_y^2 + f_z^2))   positive pitch tips the sensor's x axis down.

The field is levelled with ``h = R_y(pitch) R_x(roll) b`` and the heading is
``atan2(h_y, h_x)``: the compass heading of the horizontal projection of the sensor's x axis
(defined while the x axis is not vertical).

Azimuth analysis
----------------
At each stage step k the heading change implied by the stage is ``-angle_k``; the deviation
``d_k = heading_k + angle_k`` (wrapped) is constant for a perfect magnetometer and equals the
mounting offset. The offset is the circular mean of ``d_k``; the heading error is the largest
``|d_k - offset|`` (wrapped to +/-180 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from calibration._checks import (
    LAB_LABELS,
    as_array,
    require_finite,
    require_same_columns,
    shape_of,
)
from calibration.errors import CalibrationError, ShapeError, SignalTooSmallError
from calibration.results import FloatArray, JsonResult

MIN_HORIZONTAL_FRACTION = 1e-6
"""A field whose horizontal part is below this fraction of its magnitude has no heading."""
MIN_STEPS = 3
"""Fewest stage steps an azimuth analysis accepts."""


def _as_columns(value: npt.ArrayLike, name: str) -> tuple[FloatArray, bool]:
    """Return value as (3, N) and whether it was a single (3,) vector."""
    shape = shape_of(value)
    if shape is not None and len(shape) == 1:
        return as_array(value, name, (3,))[:, None], True
    return as_array(value, name, (3, None)), False


def _wrap180(angle_deg: FloatArray) -> FloatArray:
    """Return angles wrapped to [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


def roll_pitch_deg(specific_force_m_per_s2: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Return (roll, pitch) in degrees, each (N,) or (), from the (3, N) or (3,) specific force.

    The specific force is the accelerometer reading at rest in the sensor frame, m/s^2, pointing
    up: (0, 0, +g) when level. Signs as in the module docstring.
    """
    f, single = _as_columns(specific_force_m_per_s2, "specific_force_m_per_s2")
    require_finite(f, "specific_force_m_per_s2", LAB_LABELS)
    norm = np.linalg.norm(f, axis=0)
    if np.any(norm == 0.0):
        k = int(np.flatnonzero(norm == 0.0)[0])
        raise SignalTooSmallError(
            f"the specific force is zero at sample {k}: no gravity reference (free fall or a "
            "dead accelerometer); pass the accelerometer reading at rest"
        )
    roll = np.degrees(np.arctan2(f[1], f[2]))
    pitch = np.degrees(np.arctan2(-f[0], np.hypot(f[1], f[2])))
    if single:
        return roll[0], pitch[0]
    return roll, pitch


def level_field_t(field_t: npt.ArrayLike, specific_force_m_per_s2: npt.ArrayLike) -> FloatArray:
    """Return the (3, N) field rotated into the level frame that keeps the sensor's yaw.

    ``field_t`` and ``specific_force_m_per_s2`` are (3, N) (or both (3,)) in the sensor frame;
    the result is ``R_y(pitch) R_x(roll) b`` (module docstring).
    """
    b, single = _as_columns(field_t, "field_t")
    f, _ = _as_columns(specific_force_m_per_s2, "specific_force_m_per_s2")
    require_same_columns(b, "field_t", f, "specific_force_m_per_s2")
    require_finite(b, "field_t", LAB_LABELS)
    roll, pitch = (np.radians(a) for a in roll_pitch_deg(f))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    # R_x(roll) b
    y1 = cr * b[1] - sr * b[2]
    z1 = sr * b[1] + cr * b[2]
    # R_y(pitch) (b_x, y1, z1)
    h = np.stack([cp * b[0] + sp * z1, y1, -sp * b[0] + cp * z1])
    return h[:, 0] if single else h


def heading_deg(
    field_t: npt.ArrayLike, specific_force_m_per_s2: npt.ArrayLike | None = None
) -> FloatArray:
    """Return the compass heading of the sensor's x axis, degrees in [0, 360).

    Args:
        field_t: (3, N) or (3,) field in the sensor frame, tesla (z up when level).
        specific_force_m_per_s2: optional accelerometer reading of the same shape, m/s^2; when
            given, the heading is tilt-compensated.

    Returns an (N,) array, or a 0-d array for a single vector.

    Raises:
        ShapeError, NonFiniteError: bad arrays.
        SignalTooSmallError: a field with (almost) no horizontal part, or a zero specific force.
    """
    b, single = _as_columns(field_t, "field_t")
    require_finite(b, "field_t", LAB_LABELS)
    if specific_force_m_per_s2 is not None:
        f, _ = _as_columns(specific_force_m_per_s2, "specific_force_m_per_s2")
        b = level_field_t(b, f)
    horizontal = np.hypot(b[0], b[1])
    magnitude = np.linalg.norm(b, axis=0)
    flat = ~(horizontal > MIN_HORIZONTAL_FRACTION * magnitude)
    if np.any(flat):
        k = int(np.flatnonzero(flat)[0])
        raise SignalTooSmallError(
            f"the field at sample {k} ({', '.join(f'{x:.4g}' for x in b[:, k])} T) has "
            f"{'no' if magnitude[k] == 0 else 'almost no'} horizontal component, so it defines "
            "no heading: check the field record (and the accelerometer, if tilted)"
        )
    psi = np.degrees(np.arctan2(b[1], b[0])) % 360.0
    # % can return 360.0 for tiny negative angles; keep the documented half-open range.
    psi = np.where(psi >= 360.0, 0.0, psi)
    return psi[0] if single else psi


def field_before_t(
    v_v: npt.ArrayLike, offset_v: npt.ArrayLike, sweep_sensitivity_v_per_t: npt.ArrayLike
) -> FloatArray:
    """Return the uncalibrated (3, N) field, tesla: (V_i - o_i) / S_i for each output i.

    ``v_v`` (3, N) raw outputs, volts; ``offset_v`` (3,) volts; ``sweep_sensitivity_v_per_t``
    (3,) the signed sweep slope of each output along its own axis (output 1 for x, 2 for y,
    3 for z), V/T. This is the "before calibration" field: orthogonal axes and no cross-talk
    are assumed.
    """
    v = as_array(v_v, "v_v", (3, None))
    require_finite(v, "v_v")
    o = as_array(offset_v, "offset_v", (3,))
    require_finite(o, "offset_v")
    s = as_array(sweep_sensitivity_v_per_t, "sweep_sensitivity_v_per_t", (3,))
    bad = [i + 1 for i in range(3) if not (np.isfinite(s[i]) and s[i] != 0.0)]
    if bad:
        raise CalibrationError(
            f"sweep_sensitivity_v_per_t of output(s) {bad} is zero or not finite "
            f"({s.tolist()}): pass each output's signed sweep slope along its own axis, V/T"
        )
    return (v - o[:, None]) / s[:, None]


@dataclass(frozen=True, eq=False)
class AzimuthResult(JsonResult):
    """Heading and |B| over a rotation about z, before and after calibration (paper Fig. 3).

    Attributes:
        angle_deg: (K,) stage angles, right-hand about lab +z.
        step_deg: the median stage step, degrees.
        field_before_t, field_after_t: (3, K) fields per step, tesla; rows 0, 1 are the x-y data
            of the polar plots (Fig. 3 b, d), all three rows the component plots (Fig. 3 a, c).
        heading_before_deg, heading_after_deg: (K,) headings in [0, 360).
        mounting_offset_before_deg, mounting_offset_after_deg: circular mean of heading + angle.
        heading_deviation_before_deg, heading_deviation_after_deg: (K,) heading + angle - offset,
            wrapped to [-180, 180).
        heading_error_before_deg, heading_error_after_deg: largest |deviation|.
        field_magnitude_before_t, field_magnitude_after_t: (K,) |B| per step, tesla.
        field_magnitude_before_mean_t, field_magnitude_before_std_t: mean and sample standard
            deviation (ddof = 1) of |B| before.
        field_magnitude_after_mean_t, field_magnitude_after_std_t: the same after.
    """

    SCHEMA: ClassVar[str] = "fluxcal.azimuth/1"

    angle_deg: FloatArray
    step_deg: float
    field_before_t: FloatArray
    field_after_t: FloatArray
    heading_before_deg: FloatArray
    heading_after_deg: FloatArray
    mounting_offset_before_deg: float
    mounting_offset_after_deg: float
    heading_deviation_before_deg: FloatArray
    heading_deviation_after_deg: FloatArray
    heading_error_before_deg: float
    heading_error_after_deg: float
    field_magnitude_before_t: FloatArray
    field_magnitude_after_t: FloatArray
    field_magnitude_before_mean_t: float
    field_magnitude_before_std_t: float
    field_magnitude_after_mean_t: float
    field_magnitude_after_std_t: float

    @property
    def polar_before_t(self) -> FloatArray:
        """Return the (2, K) x-y field before calibration (paper Fig. 3 b), tesla."""
        return self.field_before_t[:2]

    @property
    def polar_after_t(self) -> FloatArray:
        """Return the (2, K) x-y field after calibration (paper Fig. 3 d), tesla."""
        return self.field_after_t[:2]


def _heading_error(heading: FloatArray, angle: FloatArray, label: str) -> tuple[float, FloatArray]:
    """Return (mounting offset, deviations) in degrees; raise if the rotation sense is reversed."""
    d = np.radians(heading + angle)
    resultant = complex(np.mean(np.exp(1j * d)))
    # The opposite sense (heading turning with the stage) points at a convention mismatch.
    opposite = abs(complex(np.mean(np.exp(1j * np.radians(heading - angle)))))
    if abs(resultant) < 0.5 and opposite > 0.9:
        raise CalibrationError(
            f"the {label} heading turns the same way as the stage (heading - angle is nearly "
            f"constant, resultant {opposite:.3f}; heading + angle is not, {abs(resultant):.3f}): "
            "stage angles must be right-hand rotations of the sensor about lab +z (up), which "
            "lower the heading; negate the angles or check that z points up"
        )
    offset = math.degrees(math.atan2(resultant.imag, resultant.real)) % 360.0
    return offset, _wrap180(np.degrees(d) - offset)


def analyze_azimuth(
    angle_deg: npt.ArrayLike,
    field_before_t: npt.ArrayLike,
    field_after_t: npt.ArrayLike,
    *,
    specific_force_m_per_s2: npt.ArrayLike | None = None,
) -> AzimuthResult:
    """Analyse a rotation about z: heading error and |B| before and after calibration.

    Args:
        angle_deg: (K,) stage angles, degrees, right-hand about lab +z.
        field_before_t: (3, K) field before calibration (see ``field_before_t()``), tesla.
        field_after_t: (3, K) calibrated field ``A (V - o)``, tesla.
        specific_force_m_per_s2: optional (3, K) accelerometer readings for tilt compensation.

    Raises:
        ShapeError: wrong shapes or fewer than 3 steps.
        NonFiniteError: NaN or inf.
        SignalTooSmallError: a step whose field has no horizontal component.
        CalibrationError: the heading turns with the stage instead of against it (the angle
            sign convention is reversed).
    """
    angle = as_array(angle_deg, "angle_deg", (None,))
    require_finite(angle, "angle_deg")
    before = as_array(field_before_t, "field_before_t", (3, None))
    after = as_array(field_after_t, "field_after_t", (3, None))
    require_same_columns(angle, "angle_deg", before, "field_before_t")
    require_same_columns(angle, "angle_deg", after, "field_after_t")
    require_finite(before, "field_before_t", LAB_LABELS)
    require_finite(after, "field_after_t", LAB_LABELS)
    k = angle.size
    if k < MIN_STEPS:
        raise ShapeError(
            f"the azimuth record holds {k} step(s) but at least {MIN_STEPS} are needed; "
            "rotate in steps over the full circle (default 10 deg over 360 deg)"
        )
    heading_before = heading_deg(before, specific_force_m_per_s2)
    heading_after = heading_deg(after, specific_force_m_per_s2)
    offset_before, dev_before = _heading_error(heading_before, angle, "before-calibration")
    offset_after, dev_after = _heading_error(heading_after, angle, "calibrated")
    steps = np.abs(_wrap180(np.diff(angle)))
    mag_before = np.linalg.norm(before, axis=0)
    mag_after = np.linalg.norm(after, axis=0)
    return AzimuthResult(
        angle_deg=angle,
        step_deg=float(np.median(steps)),
        field_before_t=before,
        field_after_t=after,
        heading_before_deg=heading_before,
        heading_after_deg=heading_after,
        mounting_offset_before_deg=offset_before,
        mounting_offset_after_deg=offset_after,
        heading_deviation_before_deg=dev_before,
        heading_deviation_after_deg=dev_after,
        heading_error_before_deg=float(np.max(np.abs(dev_before))),
        heading_error_after_deg=float(np.max(np.abs(dev_after))),
        field_magnitude_before_t=mag_before,
        field_magnitude_after_t=mag_after,
        field_magnitude_before_mean_t=float(mag_before.mean()),
        field_magnitude_before_std_t=float(mag_before.std(ddof=1)),
        field_magnitude_after_mean_t=float(mag_after.mean()),
        field_magnitude_after_std_t=float(mag_after.std(ddof=1)),
    )
