"""Synthetic results of a calibration run on a known sensor, for the plot and report tests.

The sensor is the paper's (Trinh et al., Table 1: S = 2034.9, 1956, 2407 V/T, the printed
direction angles, 36 / 52.5 / 43.2 pT/sqrt(Hz) at 1 Hz), with small offsets and a soft saturation
above ``linear_range_t`` so that the sweep plots have a linear range to mark. The arrays follow
the model ``V = M B + o + n`` with ``B = A (V - o)``, ``A = M^-1``, rows of ``M`` = ``S_i n_i``,
lab frame, (3, N) sample arrays. Everything is seeded, so every call gives the same numbers.

This is not the analysis: it fills ``Figures`` and a calibration.json dict the way the analysis
does (same keys, same units), so the report and the plot builders can be tested on realistic
magnitudes before and independently of the real analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.procedure.figures import (
    AzimuthCurves,
    Figures,
    NoiseSpectrum,
    ReferencePoints,
    SweepCurve,
)
from calibration.geometry import axis_geometry, matrix_from_geometry
from calibration.heading import analyze_azimuth

Array = npt.NDArray[np.float64]
ALL_STEPS = ("reference", "sweep", "noise", "azimuth")


@dataclass(frozen=True)
class KnownSensor:
    """The truth the synthetic results are made from (SI units)."""

    sensitivity_v_per_t: tuple[float, float, float] = (2034.9, 1956.0, 2407.0)
    direction_deg: tuple[tuple[float, float, float], ...] = (
        (178.2, 88.3, 90.5),
        (88.68, 178.3, 91.0),
        (90.3, 92.0, 2.02),
    )
    offset_v: tuple[float, float, float] = (1.5e-3, -0.8e-3, 0.4e-3)
    noise_t_per_rthz: tuple[float, float, float] = (36e-12, 52.5e-12, 43.2e-12)
    noise_corner_hz: float = 0.1  # 1/f corner of the noise power
    linear_range_t: float = 120e-6  # beyond it the response is compressed by 70 %

    def matrix_v_per_t(self) -> Array:
        """Return M (3, 3) V/T, rows S_i n_i (paper eq. 6)."""
        return matrix_from_geometry(self.sensitivity_v_per_t, self.direction_deg)


PAPER_SENSOR = KnownSensor()
EARTH_FIELD_T = np.array([25e-6, 0.0, -39e-6])  # the paper's lab: 25 uT horizontal, -39 uT down


def _compress(b_t: Array, limit_t: float) -> Array:
    """Return the field the sensor responds to: linear within +/- limit, 30 % slope beyond."""
    excess = np.clip(np.abs(b_t) - limit_t, 0.0, None)
    return b_t - np.sign(b_t) * 0.7 * excess


def _rot_z(angle_deg: float) -> Array:
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_sweeps(
    sensor: KnownSensor, rng: np.random.Generator, amplitude_t: float = 150e-6
) -> list[SweepCurve]:
    """Return one SweepCurve per lab axis: 2 periods of 0.125 Hz, decimated to 25 Hz."""
    m = sensor.matrix_v_per_t()
    o = np.asarray(sensor.offset_v)
    t_s = np.arange(0.0, 16.0, 1 / 25)
    b = amplitude_t * np.sin(2 * math.pi * 0.125 * t_s)
    # a 25 Hz point averages 40 samples at 1 kHz: sigma = density * sqrt(500 Hz / 40) * S
    sigma_v = np.asarray(sensor.noise_t_per_rthz) * math.sqrt(500 / 40) * 2500.0
    out = []
    for j, axis in enumerate("xyz"):
        v = m[:, j : j + 1] * _compress(b, sensor.linear_range_t)[None, :] + o[:, None]
        v += rng.normal(0.0, 1.0, v.shape) * sigma_v[:, None]
        inside = np.abs(b) <= sensor.linear_range_t
        slope = np.empty(3)
        intercept = np.empty(3)
        for i in range(3):
            slope[i], intercept[i] = np.polyfit(b[inside], v[i, inside], 1)
        out.append(
            SweepCurve(
                axis=axis,
                field_t=b,
                output_v=v,
                slope_v_per_t=slope,
                intercept_v=intercept,
                linear_range_t=sensor.linear_range_t,
            )
        )
    return out


def make_noise(sensor: KnownSensor, rng: np.random.Generator) -> NoiseSpectrum:
    """Return a Welch-like spectrum: 0 to 50 Hz in 0.05 Hz bins, 11 averages, seeded scatter."""
    f = np.arange(0.0, 50.0 + 1e-9, 0.05)
    averages = 11
    level = np.asarray(sensor.noise_t_per_rthz)[:, None]
    with np.errstate(divide="ignore"):
        shape = np.sqrt(1.0 + sensor.noise_corner_hz / f)
    shape[0] = shape[1]
    # a Welch power estimate of K averages is chi-square with 2K degrees of freedom over 2K
    scatter = np.sqrt(rng.chisquare(2 * averages, (3, f.size)) / (2 * averages))
    return NoiseSpectrum(
        frequency_hz=f, density_t_per_rthz=level * shape[None, :] * scatter, averages=averages
    )


def make_azimuth(sensor: KnownSensor, rng: np.random.Generator, a_t_per_v: Array) -> AzimuthCurves:
    """Return the turn in the Earth's field: 36 angles of 10 deg, right-hand about lab +z."""
    m = sensor.matrix_v_per_t()
    o = np.asarray(sensor.offset_v)
    angles = np.arange(0.0, 360.0, 10.0)
    # the sensor turned by +angle sees the lab field turned by -angle
    b_sensor = np.stack([_rot_z(a).T @ EARTH_FIELD_T for a in angles], axis=1)
    v = m @ b_sensor + o[:, None] + rng.normal(0.0, 2e-6, (3, angles.size))
    before = (v - o[:, None]) / np.diag(m)[:, None]
    after = a_t_per_v @ (v - o[:, None])
    result = analyze_azimuth(angles, before, after)
    return AzimuthCurves(
        angle_deg=angles,
        output_v=v,
        field_before_t=before,
        field_after_t=after,
        heading_before_deg=result.heading_before_deg,
        heading_after_deg=result.heading_after_deg,
    )


def make_reference(sensor: KnownSensor, rng: np.random.Generator) -> ReferencePoints:
    """Return the six +/-50 uT reference states along the coil axes and their fit residuals."""
    m = sensor.matrix_v_per_t()
    o = np.asarray(sensor.offset_v)
    labels = ["+x", "-x", "+y", "-y", "+z", "-z"]
    field = np.zeros((3, 6))
    for k in range(6):
        field[k // 2, k] = 50e-6 if k % 2 == 0 else -50e-6
    residual = rng.normal(0.0, 1.5e-6, (3, 6))
    return ReferencePoints(
        labels=labels,
        field_t=field,
        output_v=m @ field + o[:, None] + residual,
        residual_v=residual,
    )


def make_figures(
    sensor: KnownSensor = PAPER_SENSOR, steps: tuple[str, ...] = ALL_STEPS, seed: int = 20190510
) -> Figures:
    """Return the Figures of a run of ``steps`` on ``sensor`` (seeded)."""
    rng = np.random.default_rng(seed)
    a = np.linalg.inv(sensor.matrix_v_per_t())
    return Figures(
        sweep=make_sweeps(sensor, rng) if "sweep" in steps else [],
        noise=make_noise(sensor, rng) if "noise" in steps else None,
        azimuth=make_azimuth(sensor, rng, a) if "azimuth" in steps else None,
        reference=make_reference(sensor, rng) if "reference" in steps else None,
    )


def density_at(spectrum: NoiseSpectrum, frequency_hz: float) -> Array:
    """Return the (3,) mean density over +/-10 % around ``frequency_hz``, T/sqrt(Hz)."""
    f = spectrum.frequency_hz
    band = (f >= 0.9 * frequency_hz) & (f <= 1.1 * frequency_hz)
    return np.asarray(spectrum.density_t_per_rthz[:, band].mean(axis=1))


def _gate(name: str, passed: bool, value: Any, limit: Any, reason: str) -> dict[str, Any]:
    return {"name": name, "passed": passed, "value": value, "limit": limit, "reason": reason}


def make_calibration(
    figures: Figures,
    sensor: KnownSensor = PAPER_SENSOR,
    steps: tuple[str, ...] = ALL_STEPS,
    sensor_id: str = "FG3D-0042",
    failing_gate: bool = False,
) -> dict[str, Any]:
    """Return a calibration.json dict (schema fluxcal.calibration/1) consistent with ``figures``."""
    m = sensor.matrix_v_per_t()
    a = np.linalg.inv(m)
    geo = axis_geometry(m)
    theta = geo.inter_axis_angles_deg
    cal: dict[str, Any] = {
        "schema": "fluxcal.calibration/1",
        "sensor_id": sensor_id,
        "created": "2019-05-10T09:30:00+00:00",
        "software_version": "0.1.0",
        "method": "reversal",
        "bench": {
            "name": "simulated bench",
            "daq": {"driver": "sim", "rate_hz": 1000.0, "channels": ["ai0", "ai1", "ai2"]},
            "coil": {"driver": "sim", "constant_t_per_a": [1e-4, 1e-4, 1e-4]},
        },
        "identity": {
            "daq": "fluxcal virtual DAQ 0.1",
            "coil": "fluxcal virtual coil supply 0.1",
            "turntable": "fluxcal virtual turntable 0.1",
        },
        "transfer_matrix_t_per_v": a.tolist(),
        "offset_v": list(sensor.offset_v),
        "sensitivity_v_per_t": geo.sensitivity.tolist(),
        "direction_deg": geo.direction_angles_deg.tolist(),
        "axis_angles_deg": {"theta12": theta[0], "theta23": theta[1], "theta31": theta[2]},
        "nonorthogonality_deg": {"before": geo.max_non_orthogonality_deg, "after": 0.012},
    }
    rows = [
        {
            "quantity": "Sensitivities X/Y/Z",
            "before": ", ".join(f"{abs(x):.0f} V/T" for x in np.diag(m)),
            "after": ", ".join(f"{x:.1f} V/T" for x in geo.sensitivity),
        },
        {"quantity": "Actual angle between X & Y", "before": f"{theta[0]:.2f}°", "after": 90.0},
    ]
    if "reference" in steps:
        cal["uncertainty"] = {
            "sensitivity_v_per_t": [0.21, 0.19, 0.25],
            "axis_angles_deg": {"theta12": 0.004, "theta23": 0.005, "theta31": 0.004},
        }
        paper_a = a * (1 + 1e-4 * np.arange(9).reshape(3, 3))
        paper_geo = axis_geometry(np.linalg.inv(paper_a))
        pt = paper_geo.inter_axis_angles_deg
        cal["paper_method"] = {
            "transfer_matrix_t_per_v": paper_a.tolist(),
            "axis_angles_deg": {"theta12": pt[0], "theta23": pt[1], "theta31": pt[2]},
        }
    if "sweep" in steps:
        slopes = np.array([c.slope_v_per_t[k] for k, c in enumerate(figures.sweep)])
        cal["sweep"] = {
            "frequency_hz": 0.125,
            "sensitivity_v_per_t": slopes.tolist(),
            "r_squared": [0.99998, 0.99997, 0.99998],
            "nonlinearity_pct": [0.011, 0.014, 0.012],
        }
    if "noise" in steps:
        assert figures.noise is not None
        cal["noise"] = {
            "density_t_per_rthz_at_1hz": density_at(figures.noise, 1.0).tolist(),
            "density_t_per_rthz_at_0p1hz": density_at(figures.noise, 0.1).tolist(),
            "capture_s": 120.0,
        }
    if "azimuth" in steps:
        az = figures.azimuth
        assert az is not None
        result = analyze_azimuth(az.angle_deg, az.field_before_t, az.field_after_t)
        cal["azimuth"] = {
            "step_deg": result.step_deg,
            "heading_error_deg": {
                "before": result.heading_error_before_deg,
                "after": result.heading_error_after_deg,
            },
            "field_magnitude_t": {
                "before_mean": result.field_magnitude_before_mean_t,
                "before_std": result.field_magnitude_before_std_t,
                "after_mean": result.field_magnitude_after_mean_t,
                "after_std": result.field_magnitude_after_std_t,
            },
        }
        peak = np.abs(az.output_v - np.asarray(sensor.offset_v)[:, None]).max(axis=1)
        rows += [
            {
                "quantity": "Maximum response to the X-component of Earth's field",
                "before": f"{peak[0]:.4f} V",
                "after": f"{np.abs(az.field_after_t[0]).max() * 1e6:.1f} uT",
            },
            {
                "quantity": "Maximum response to the Y-component of Earth's field",
                "before": f"{peak[1]:.4f} V",
                "after": f"{np.abs(az.field_after_t[1]).max() * 1e6:.1f} uT",
            },
            {
                "quantity": "Averaged response to the Z-component of Earth's field",
                "before": f"{np.abs(az.output_v[2].mean()):.4f} V",
                "after": f"{np.abs(az.field_after_t[2].mean()) * 1e6:.1f} uT",
            },
        ]
    cal["table"] = rows
    gates = [
        _gate("condition number", True, 1.07, 100.0, "1.07 is below 100"),
        _gate("residuals", True, 1.1, 5.0, "fit residual rms is 1.1 x the noise of a state mean"),
        _gate("saturation", True, 0.41, 0.98, "largest output is 41 % of the DAQ range"),
    ]
    if "noise" in steps:
        gates.append(
            _gate(
                "noise at 1 Hz",
                not failing_gate,
                "5.3e-11",
                2e-11 if failing_gate else 2e-10,
                "axis 2 has 53 pT/sqrt(Hz), above the 20 pT/sqrt(Hz) limit; check the shield"
                if failing_gate
                else "every axis is below 200 pT/sqrt(Hz)",
            )
        )
    cal["gates"] = gates
    return cal


def make_results(
    steps: tuple[str, ...] = ALL_STEPS, sensor_id: str = "FG3D-0042", failing_gate: bool = False
) -> tuple[dict[str, Any], Figures]:
    """Return (calibration dict, Figures) of a run of ``steps`` on the paper's sensor."""
    figures = make_figures(steps=steps)
    return make_calibration(figures, steps=steps, sensor_id=sensor_id, failing_gate=failing_gate), (
        figures
    )
