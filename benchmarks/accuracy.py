"""How close each calibration method gets to the truth, and to what the noise allows.

Monte Carlo over seeded virtual benches: for every scenario and seed one calibration run records
the reference states, the coil-separation orientations, the rotations in the Earth's field and
the azimuth turn; every method then analyses the same records. Printed per scenario and method:

- angle error: mean |theta_ij - truth| over seeds and the three pairs, arcseconds (and the max);
- sensitivity error: mean |S_i / truth - 1|, ppm;
- heading error after calibration over the turn, degrees (mean over seeds);
- scatter / noise limit: the std over seeds of theta_ij - truth against
  sigma_theta = sqrt(3) e / (B sqrt(T)) (e the sensor's noise density, B the reference field,
  T the method's total averaging time; for scalar and ellipsoid B is |B| at the stage);
- reported / scatter: the mean reported 1-sigma of theta_ij against that scatter.

The DAQ here is 24-bit with 0.1 uV of input noise, so the sensor's own noise is the limit (the
paper scenario's 16-bit DAQ at +/-0.5 V has a 15 uV step, whose bias in a mean then dominates).

    python benchmarks/accuracy.py [--seeds N] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.procedure.analysis import analyze_records
from app.procedure.config import (
    AzimuthStep,
    ConnectStep,
    OrientationsStep,
    Procedure,
    ReferenceStep,
    RotationsStep,
)
from app.procedure.sequence import Sequence
from app.procedure.session import SessionWriter
from app.runner import session_meta
from calibration.geometry import axis_geometry
from instruments.bench import Bench
from instruments.benchfile import SIM_BENCH
from instruments.sim.drivers import make_sim_bench
from instruments.sim.scenario import parse_scenario

METHODS = ("paper", "reversal", "lsq", "coil-separation", "scalar", "ellipsoid")
DAQ = "[daq]\nbits = 24\ninput_noise_v = 1e-7\n"
COIL_ERRORS = """[coil]
constant_t_per_a = [1.001e-4, 0.999e-4, 1.001e-4]
axis_direction_deg = [[0.05, 89.95, 90.0], [90.0, 0.05, 89.95], [89.95, 90.0, 0.05]]
"""
AMBIENT = """[environment]
ambient_t = [30e-9, -20e-9, 10e-9]
ambient_drift_t_per_s = [1.667e-11, -1.667e-11, 0.833e-11]
"""
SCENARIOS = {
    "ideal coil": DAQ,
    "coil 0.05 deg, 0.1 %": DAQ + COIL_ERRORS,
    "30 nT ambient, 1 nT/min drift": DAQ + AMBIENT,
    "coil errors + ambient drift": DAQ + COIL_ERRORS + AMBIENT,
    "1/f noise (0.5 Hz corner)": DAQ + "[sensor]\nnoise_corner_hz = [0.5, 0.5, 0.5]\n",
}
AVERAGE_S = 1.0
REFERENCE_FIELD_T = 50e-6

PROCEDURE = Procedure(
    method="coil-separation",
    connect=ConnectStep(zero_field_s=0.5),
    reference=ReferenceStep(settle_s=0.5, average_s=AVERAGE_S, interleave_zero=True),
    orientations=OrientationsStep(enabled=True),
    rotations=RotationsStep(enabled=True, settle_s=0.2, average_s=AVERAGE_S),
    azimuth=AzimuthStep(step_deg=30.0, settle_s=0.2, average_s=AVERAGE_S),
).with_steps(["reference", "orientations", "rotations", "azimuth"])


def averaging_s(method: str, procedure: Procedure) -> float:
    """Total averaging time of the states that give A, seconds."""
    if method == "coil-separation":
        return 6 * len(procedure.orientations.orientations) * AVERAGE_S
    if method in ("scalar", "ellipsoid"):
        return len(procedure.rotations.angles_deg()) * len(procedure.rotations.mounts) * AVERAGE_S
    return (3 if method == "paper" else 6) * AVERAGE_S


def run_once(text: str, seed: int, workdir: Path) -> dict[str, dict[str, float]]:
    """Calibrate one seeded bench and analyse it with every method."""
    scenario = parse_scenario(f"seed = {seed}\n" + text)
    sim = make_sim_bench(scenario)
    truth = sim.bench.truth()  # the benchmark's reference; the sequence never sees it
    bench = Bench(SIM_BENCH, sim.daq, sim.coil, sim.turntable, sim.clock, scenario.to_dict())
    total_t = float(np.linalg.norm(truth.earth_field_t))
    proc = replace(PROCEDURE, rotations=replace(PROCEDURE.rotations, total_field_t=total_t))
    with SessionWriter(workdir / f"s{seed}.h5", session_meta(proc, bench.meta())) as session:
        result = Sequence(bench, proc, session).run()
    if result.status != "complete":
        raise RuntimeError(f"seed {seed}: the run {result.status}: {result.error}")
    true_geo = axis_geometry(truth.matrix_v_per_t)
    e_rms = float(np.sqrt(np.mean(truth.noise_t_per_rthz**2)))
    out: dict[str, dict[str, float]] = {}
    for method in METHODS:
        cal = analyze_records(result.records, replace(proc, method=method), bench.meta())
        cal = cal.calibration
        thetas = np.array(list(cal["axis_angles_deg"].values()))
        sig = cal["uncertainty"].get("axis_angles_deg")
        field_t = total_t if method in ("scalar", "ellipsoid") else REFERENCE_FIELD_T
        limit_rad = math.sqrt(3) * e_rms / (field_t * math.sqrt(averaging_s(method, proc)))
        out[method] = {
            "dtheta_arcsec": ((thetas - true_geo.inter_axis_angles_deg) * 3600).tolist(),
            "dS_ppm": (
                (np.array(cal["sensitivity_v_per_t"]) / true_geo.sensitivity - 1) * 1e6
            ).tolist(),
            "heading_deg": cal["azimuth"]["heading_error_deg"]["after"],
            "sigma_arcsec": None if sig is None else (np.array(list(sig.values())) * 3600).tolist(),
            "limit_arcsec": math.degrees(limit_rad) * 3600,
        }
    sim.close()
    return out


def noise_check(text: str, workdir: Path, duration_s: float = 600.0) -> dict[str, object]:
    """A 10-minute coils-off capture: the density at 1 Hz against the scenario's (issue 6)."""
    from app.procedure.config import NoiseStep

    scenario = parse_scenario("seed = 11\n" + text)
    sim = make_sim_bench(scenario)
    truth = sim.bench.truth()
    bench = Bench(SIM_BENCH, sim.daq, sim.coil, sim.turntable, sim.clock, scenario.to_dict())
    proc = replace(
        PROCEDURE.with_steps(["reference", "noise"]),
        method="auto",
        noise=NoiseStep(duration_s=duration_s, resolution_hz=0.05),
    )
    with SessionWriter(workdir / "noise.h5", session_meta(proc, bench.meta())) as session:
        result = Sequence(bench, proc, session).run()
    sim.close()
    if result.calibration is None:
        raise RuntimeError(f"the noise run {result.status}: {result.error}")
    got = np.asarray(result.calibration["noise"]["density_t_per_rthz_at_1hz"])
    # the DAQ's floor at the output, referred to the field: input noise (white) over fs / 2
    daq = truth.input_noise_v / math.sqrt(scenario.daq.rate_hz / 2) / truth.sensitivity_v_per_t
    expected = np.hypot(truth.noise_t_per_rthz, daq)
    return {
        "duration_s": duration_s,
        "density_at_1hz_t_per_rthz": got.tolist(),
        "expected_t_per_rthz": expected.tolist(),
        "ratio": (got / expected).tolist(),
        "relative_sigma": result.calibration["noise"]["relative_sigma_at_1hz"],
    }


def summarise(runs: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float | None]]:
    """Pool the seeds of one scenario, per method."""
    summary: dict[str, dict[str, float | None]] = {}
    for method in METHODS:
        d = np.array([r[method]["dtheta_arcsec"] for r in runs])
        s = np.array([r[method]["dS_ppm"] for r in runs])
        sig = [r[method]["sigma_arcsec"] for r in runs]
        # scatter about each angle's mean error (the bias is in the angle error column): three
        # means removed from the pooled values
        resid = d - d.mean(axis=0)
        scatter = float(np.sqrt(np.sum(resid**2) / (resid.size - 3))) if len(runs) > 1 else math.nan
        limit = float(np.mean([r[method]["limit_arcsec"] for r in runs]))
        reported = float(np.mean(sig)) if all(x is not None for x in sig) else math.nan
        summary[method] = {
            "angle_error_arcsec": float(np.mean(np.abs(d))),
            "angle_error_max_arcsec": float(np.max(np.abs(d))),
            "sensitivity_error_ppm": float(np.mean(np.abs(s))),
            "heading_error_deg": float(np.mean([r[method]["heading_deg"] for r in runs])),
            "scatter_arcsec": scatter,
            "noise_limit_arcsec": limit,
            "scatter_over_limit": scatter / limit if limit > 0 else math.nan,
            "reported_over_scatter": reported / scatter if scatter > 0 else math.nan,
        }
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="Monte Carlo runs per scenario")
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    parser.add_argument("--scenarios", default=None, help="comma-separated subset (by number)")
    args = parser.parse_args(argv)
    names = list(SCENARIOS)
    if args.scenarios:
        names = [names[int(i)] for i in args.scenarios.split(",")]
    results: dict[str, dict[str, dict[str, float | None]]] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            runs = [run_once(SCENARIOS[name], seed, Path(tmp)) for seed in range(1, args.seeds + 1)]
            results[name] = summarise(runs)
            print(f"\n{name}  ({args.seeds} seeds; angle errors in arcsec)")
            print(
                f"  {'method':16s} {'angle err':>11s} {'max':>8s} {'S err ppm':>10s} "
                f"{'heading deg':>12s} {'scatter/limit':>14s} {'reported/scatter':>17s}"
            )
            for method, row in results[name].items():
                print(
                    f"  {method:16s} {row['angle_error_arcsec']:11.3f} "
                    f"{row['angle_error_max_arcsec']:8.3f} {row['sensitivity_error_ppm']:10.1f} "
                    f"{row['heading_error_deg']:12.5f} {row['scatter_over_limit']:14.2f} "
                    f"{row['reported_over_scatter']:17.2f}"
                )
        noise = noise_check(SCENARIOS["1/f noise (0.5 Hz corner)"], Path(tmp))
    ratio = ", ".join(f"{x:.3f}" for x in noise["ratio"])  # type: ignore[attr-defined]
    print(
        f"\nnoise at 1 Hz, 10-minute capture, 1/f scenario: measured / truth = {ratio} "
        f"(1-sigma {noise['relative_sigma']:.3f})"
    )
    print(f"\n{time.monotonic() - t0:.0f} s", file=sys.stderr)
    if args.json:
        print(json.dumps({"seeds": args.seeds, "scenarios": results, "noise": noise}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
