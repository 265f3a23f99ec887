"""Turn step records into calibration.json and the arrays behind its plots.

This is the one analysis: the live run and ``fluxcal analyze`` (session file or CSV) both call
``analyze_records``, so they give the same numbers. It uses only the calibration core and the
records; it knows nothing of the instruments that made them.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.signal import lfilter

from app.procedure.config import Procedure
from app.procedure.figures import (
    AzimuthCurves,
    Figures,
    NoiseSpectrum,
    ReferencePoints,
    SweepCurve,
)
from app.procedure.recording import StepRecord
from app.version import software_version
from calibration import geometry, heading, noise, solvers, sweep
from calibration.errors import CalibrationError

SCHEMA = "fluxcal.calibration/1"
AXIS_NAMES = ("x", "y", "z")
PLOT_POINTS = 2000  # samples per sweep axis kept for the plots


@dataclass
class Analysis:
    """calibration.json's content and the arrays behind the plots."""

    calibration: dict[str, Any]
    figures: Figures = field(default_factory=Figures)


def gates_failed(calibration: dict[str, Any]) -> list[str]:
    """Return the names of the quality gates that failed."""
    return [g["name"] for g in calibration.get("gates", []) if not g["passed"]]


def _gate(name: str, passed: bool, value: float, limit: float, reason: str) -> dict[str, Any]:
    return {
        "name": name,
        "passed": bool(passed),
        "value": _num(value),
        "limit": _num(limit),
        "reason": reason,
    }


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _list(a: np.ndarray) -> list[Any]:
    return np.asarray(a, dtype=np.float64).tolist()


def _angles_dict(thetas: np.ndarray) -> dict[str, float]:
    return {"theta12": float(thetas[0]), "theta23": float(thetas[1]), "theta31": float(thetas[2])}


def analyze_records(
    records: dict[str, StepRecord], procedure: Procedure, meta: dict[str, Any]
) -> Analysis:
    """Analyse every recorded step; return calibration.json's dict and the plot data."""
    cal: dict[str, Any] = {
        "schema": SCHEMA,
        "sensor_id": procedure.sensor_id,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "software_version": software_version(),
    }
    figures = Figures()
    gates: list[dict[str, Any]] = []
    table: list[dict[str, Any]] = []
    g = procedure.gates

    ref = records.get("reference")
    zero = records.get("connect")
    zero_v = zero.state_means()[1][:, 0] if zero is not None and zero.states else None
    method = procedure.method
    refsol = _reference_solution(ref, procedure) if ref is not None and ref.states else None
    if method in ("auto", "reversal", "lsq", "paper") and refsol is None:
        raise CalibrationError(
            "no reference step was recorded, so there is no transfer matrix; run the reference "
            "step (--steps reference,...) or choose a method whose steps ran."
        )
    if method in ("auto", "reversal", "lsq"):
        assert refsol is not None
        primary = refsol.primary
    elif method == "paper":
        assert refsol is not None
        primary = _paper_primary(refsol, zero_v)
    else:
        primary = _other_primary(method, records, procedure, cal)
    cal["method"] = primary.method
    a, o, m = primary.a, primary.o, primary.m
    geo = geometry.axis_geometry(m, primary.covariance)
    cal["transfer_matrix_t_per_v"] = _list(a)
    cal["offset_v"] = _list(o)
    cal["sensitivity_v_per_t"] = _list(geo.sensitivity)
    cal["direction_deg"] = _list(geo.direction_angles_deg)
    cal["axis_angles_deg"] = _angles_dict(geo.inter_axis_angles_deg)
    unc: dict[str, Any] = {}
    if geo.sensitivity_sigma is not None:
        unc["sensitivity_v_per_t"] = _list(geo.sensitivity_sigma)
        unc["axis_angles_deg"] = _angles_dict(geo.inter_axis_angles_sigma_deg)
        unc["direction_deg"] = _list(geo.direction_angles_sigma_deg)
        if primary.transfer_sigma is not None:
            unc["transfer_matrix_t_per_v"] = _list(primary.transfer_sigma)
        if primary.offset_sigma is not None:
            unc["offset_v"] = _list(primary.offset_sigma)
        unc["source"] = primary.noise_source
    cal["uncertainty"] = unc
    cal["condition_number"] = float(primary.condition_number)
    cal.update(primary.extra)

    # the paper's three-field method on the same data (+x, +y, +z; offsets from zero field)
    if refsol is not None and refsol.is_axes:
        paper = _paper_primary(refsol, zero_v)
        paper_geo = geometry.axis_geometry(paper.m)
        cal["paper_method"] = {
            "transfer_matrix_t_per_v": _list(paper.a),
            "offset_v": _list(paper.o),
            "axis_angles_deg": _angles_dict(paper_geo.inter_axis_angles_deg),
        }

    gates.append(
        _gate(
            "condition number",
            primary.condition_number <= g.max_condition_number,
            primary.condition_number,
            g.max_condition_number,
            f"cond(M) = {primary.condition_number:.3g} (limit {g.max_condition_number:g}); a "
            "large value means a weak or dead axis or nearly parallel axes",
        )
    )
    if refsol is not None:
        fields, means, sigma = refsol.fields, refsol.means, refsol.sigma
        residual = means - (m @ fields + o[:, None])
        figures.reference = ReferencePoints(refsol.labels, fields, means, residual)
        gates.append(_residual_gate(fields, means, sigma, g.max_residual_ratio))
    gates.append(_readback_gate(records, g.max_readback_error_a))
    gates.append(_saturation_gate(records, g.saturation_margin))

    sweep_sens = None
    srec = records.get("sweep")
    results: dict[str, Any] = {}
    check_b: list[np.ndarray] = []
    check_v: list[np.ndarray] = []
    taus: dict[str, float] = {}
    if srec is not None and srec.states:
        for st in srec.states:
            j = AXIS_NAMES.index(st.label)
            v = srec.raw_v[:, st.start : st.stop]
            commanded = srec.b_t[j, st.start : st.stop]
            clipped = _reaches_range(v, srec.attrs.get("range_v"), g.saturation_margin)
            try:
                # outputs pinned at the range are constant: no warning for their zero variance
                with np.errstate(invalid="ignore" if clipped else "warn"):
                    tau = estimate_tau_s(commanded, v, srec.rate_hz)
                b_axis = coil_response(commanded, tau, srec.rate_hz)
                r = sweep.analyze_sweep(
                    b_axis,
                    v,
                    st.label,
                    frequency_hz=float(
                        srec.attrs.get("frequency_hz", procedure.sweep.frequency_hz)
                    ),
                )
            except CalibrationError as exc:
                # Outputs pinned at the DAQ's range cannot be fitted; that is the saturation
                # gate's failure to report (with the reference results), not a bad input file.
                if not clipped:
                    raise
                cal.setdefault("notes", []).append(
                    f"the {st.label} sweep was not fitted: its outputs reached the DAQ range "
                    f"(saturated; see the gate 'no saturation'): {exc}"
                )
                continue
            taus[st.label] = tau
            seen = np.zeros((3, b_axis.size))
            seen[j] = b_axis
            check_b.append(seen)
            check_v.append(v)
            results[st.label] = r
            step = max(1, b_axis.size // PLOT_POINTS)
            lo, hi = r.linear_range_t
            figures.sweep.append(
                SweepCurve(
                    st.label,
                    b_axis[::step].copy(),
                    v[:, ::step].copy(),
                    np.asarray(r.slope_v_per_t),
                    np.asarray(r.intercept_v),
                    float(min(abs(lo), abs(hi))),
                )
            )
    if results:
        linear_limit = min(min(abs(x) for x in r.linear_range_t) for r in results.values())
        if set(results) == set(AXIS_NAMES):
            sweep_sens = np.array([results[a].slope_v_per_t[i] for i, a in enumerate(AXIS_NAMES)])
        cal["sweep"] = {
            "frequency_hz": float(srec.attrs.get("frequency_hz", procedure.sweep.frequency_hz)),
            "axes": list(results),
            "sensitivity_v_per_t": [
                float(results[a].slope_v_per_t[AXIS_NAMES.index(a)]) for a in results
            ],
            "r_squared": [float(results[a].r_squared[AXIS_NAMES.index(a)]) for a in results],
            "nonlinearity_pct": [
                float(results[a].nonlinearity_pct[AXIS_NAMES.index(a)]) for a in results
            ],
            "linear_range_t": [list(map(float, results[a].linear_range_t)) for a in results],
            "saturated": [bool(results[a].saturated) for a in results],
            "coil_time_constant_s": [taus[a] for a in results],
        }

    # virtual (calibrated) axes, on data not used to find A: the sweeps, within their linear
    # range, with the coil's settling accounted for
    before_nonorth = float(geo.max_non_orthogonality_deg)
    after_geo = None
    if srec is not None and check_b:
        b_all, v_all = np.concatenate(check_b, axis=1), np.concatenate(check_v, axis=1)
        keep = np.linalg.norm(b_all, axis=0) <= linear_limit
        try:
            after_geo = geometry.virtual_axes(a, o, b_all[:, keep], v_all[:, keep])
        except CalibrationError as exc:
            after_geo = None
            cal.setdefault("notes", []).append(f"no after-calibration axes: {exc}")
    cal["nonorthogonality_deg"] = {
        "before": before_nonorth,
        "after": None if after_geo is None else float(after_geo.max_non_orthogonality_deg),
    }

    nrec = records.get("noise")
    if nrec is not None and nrec.states:
        st = nrec.states[0]
        v = nrec.raw_v[:, st.start : st.stop]
        nres = noise.noise_density(
            v,
            nrec.rate_hz,
            np.abs(geo.sensitivity),
            resolution_hz=float(nrec.attrs.get("resolution_hz", procedure.noise.resolution_hz)),
        )
        cal["noise"] = {
            "density_t_per_rthz_at_1hz": _list(nres.density_t_per_rthz_at_1hz),
            "density_t_per_rthz_at_0p1hz": _maybe_list(nres.at_0p1hz.density_t_per_rthz),
            "density_t_per_rthz_at_10hz": _maybe_list(nres.at_10hz.density_t_per_rthz),
            "capture_s": float(nres.capture_s),
            "averages": int(nres.n_averages),
            "relative_sigma_at_1hz": _num(nres.at_1hz.relative_sigma or math.nan),
        }
        figures.noise = NoiseSpectrum(
            np.asarray(nres.frequency_hz), np.asarray(nres.density_t_per_rthz), int(nres.n_averages)
        )
        worst = float(np.max(nres.density_t_per_rthz_at_1hz))
        gates.append(
            _gate(
                "noise at 1 Hz",
                worst <= g.max_noise_t_per_rthz,
                worst,
                g.max_noise_t_per_rthz,
                f"worst axis {worst * 1e12:.1f} pT/sqrt(Hz) at 1 Hz "
                f"(limit {g.max_noise_t_per_rthz * 1e12:.0f})",
            )
        )

    arec = records.get("azimuth")
    if arec is not None and arec.states:
        _, amean, _ = arec.state_means()
        angles = np.array([s.angle_deg for s in arec.states])
        before_scale = sweep_sens if sweep_sens is not None else np.diag(m)
        b_before = heading.field_before_t(amean, o, before_scale)
        b_after = a @ (amean - o[:, None])
        az = heading.analyze_azimuth(angles, b_before, b_after)
        cal["azimuth"] = {
            "step_deg": float(arec.attrs.get("step_deg", np.median(np.diff(angles)))),
            "heading_error_deg": {
                "before": float(az.heading_error_before_deg),
                "after": float(az.heading_error_after_deg),
            },
            "field_magnitude_t": {
                "before_mean": float(az.field_magnitude_before_mean_t),
                "before_std": float(az.field_magnitude_before_std_t),
                "after_mean": float(az.field_magnitude_after_mean_t),
                "after_std": float(az.field_magnitude_after_std_t),
            },
        }
        figures.azimuth = AzimuthCurves(
            angles,
            amean,
            b_before,
            b_after,
            np.asarray(az.heading_before_deg),
            np.asarray(az.heading_after_deg),
        )
        spread = 100 * az.field_magnitude_after_std_t / az.field_magnitude_after_mean_t
        gates.append(
            _gate(
                "|B| constant over the turn",
                spread <= g.max_field_spread_pct,
                spread,
                g.max_field_spread_pct,
                f"|B| varies by {spread:.3f} % (std/mean) over {len(angles)} angles "
                f"(limit {g.max_field_spread_pct:g} %)",
            )
        )
        herr = float(az.heading_error_after_deg)
        gates.append(
            _gate(
                "heading error",
                herr <= g.max_heading_error_deg,
                herr,
                g.max_heading_error_deg,
                f"calibrated heading deviates by at most {herr:.3f} deg from the stage "
                f"(limit {g.max_heading_error_deg:g} deg)",
            )
        )
        table += [
            _row(
                "Maximum response to the X-component of Earth's field",
                f"{np.max(np.abs(amean[0])):.4f} V",
                f"{np.max(np.abs(b_after[0])) * 1e6:.2f} uT",
            ),
            _row(
                "Maximum response to the Y-component of Earth's field",
                f"{np.max(np.abs(amean[1])):.4f} V",
                f"{np.max(np.abs(b_after[1])) * 1e6:.2f} uT",
            ),
            _row(
                "Averaged response to the Z-component of Earth's field",
                f"{np.mean(amean[2]):.4f} V",
                f"{np.mean(b_after[2]) * 1e6:.2f} uT",
            ),
        ]

    sens_before = (
        "n/a (no sweep)"
        if sweep_sens is None
        else ", ".join(f"{abs(s):.1f}" for s in sweep_sens) + " V/T"
    )
    table.insert(
        0,
        _row(
            "Sensitivities X/Y/Z",
            sens_before,
            ", ".join(f"{s:.1f}" for s in geo.sensitivity) + " V/T",
        ),
    )
    theta12 = float(geo.inter_axis_angles_deg[0])
    after_12 = "n/a" if after_geo is None else f"{after_geo.inter_axis_angles_deg[0]:.3f} deg"
    table.append(_row("Actual angle between X & Y", f"{theta12:.3f} deg", after_12))
    table.append(
        _row(
            "Maximum non-orthogonality",
            f"{before_nonorth:.3f} deg",
            "n/a" if after_geo is None else f"{after_geo.max_non_orthogonality_deg:.4f} deg",
        )
    )
    cal["table"] = table
    budget = _budget(primary, refsol, records, procedure, cal, figures)
    if budget is not None:
        total = budget.total
        unc["sensitivity_v_per_t"] = _list(total.sensitivity_v_per_t)
        unc["axis_angles_deg"] = _angles_dict(np.asarray(total.inter_axis_angles_deg))
        unc["direction_deg"] = _list(total.direction_angles_deg)
        unc["transfer_matrix_t_per_v"] = _list(total.transfer_matrix_t_per_v)
        if total.heading_deg is not None:
            unc["heading_deg"] = float(total.heading_deg)
        unc["source"] = f"budget: noise ({primary.noise_source}) and declared systematics"
        unc["budget"] = budget.to_dict()
    cal["gates"] = gates
    for key in ("bench", "identity"):
        if key in meta:
            cal[key] = meta[key]
    return Analysis(cal, figures)


MAX_TAU_S = 0.2


def coil_response(b: np.ndarray, tau_s: float, rate_hz: float) -> np.ndarray:
    """Return the field the sensor sees when the commanded ``b`` passes a first-order lag.

    The supply and the coil's inductance make the current follow each setpoint step as
    1 - exp(-t / tau); setpoints change on sample boundaries, so the discrete recursion
    y[k] = y[k-1] + (1 - exp(-dt / tau)) (u[k] - y[k-1]) is exact.
    """
    if tau_s <= 0:
        return b.copy()
    alpha = math.exp(-1.0 / (rate_hz * tau_s))
    return lfilter([1.0 - alpha], [1.0, -alpha], b, zi=[alpha * b[0]])[0]


def estimate_tau_s(b: np.ndarray, v: np.ndarray, rate_hz: float) -> float:
    """Return the coil's settling time constant seen in a sweep, seconds (0 to MAX_TAU_S).

    Without it the commanded field leads what the sensor sees, which opens the V-B line into
    a thin ellipse (read as nonlinearity) and biases the slope. The time constant that
    minimises the straight-line residual of the most responsive output is found on a grid,
    refined four times.
    """
    if b.size < 100 or not np.ptp(b) > 0:
        return 0.0
    row = v[int(np.argmax(np.abs(np.corrcoef(np.vstack([b, v]))[0, 1:])))]

    def cost(tau: float) -> float:
        x = coil_response(b, tau, rate_hz)
        design = np.vstack([x, np.ones_like(x)]).T
        res = row - design @ np.linalg.lstsq(design, row, rcond=None)[0]
        return float(res @ res)

    step = MAX_TAU_S / 40
    grid = np.arange(0.0, MAX_TAU_S + step / 2, step)
    for _ in range(4):  # each pass narrows the bracket 20-fold
        best = float(grid[int(np.argmin([cost(g) for g in grid]))])
        grid = np.linspace(max(0.0, best - step), best + step, 41)
        step = grid[1] - grid[0]
    return best


@dataclass
class Primary:
    """The transfer matrix a method gives, with what the rest of the analysis needs."""

    method: str
    a: np.ndarray  # (3, 3) T/V
    o: np.ndarray  # (3,) V
    m: np.ndarray  # (3, 3) V/T, A^-1
    covariance: np.ndarray | None  # (12, 12) of [M | o] row-major
    condition_number: float
    transfer_sigma: np.ndarray | None = None
    offset_sigma: np.ndarray | None = None
    noise_source: str = "none"
    extra: dict[str, Any] = field(default_factory=dict)  # more calibration.json sections
    budget_kwargs: dict[str, Any] = field(default_factory=dict)  # the method's own Jacobians


def _from_transfer(tr: solvers.TransferResult) -> Primary:
    return Primary(
        tr.method,
        np.asarray(tr.transfer_matrix_t_per_v),
        np.asarray(tr.offset_v),
        np.asarray(tr.sensitivity_matrix_v_per_t),
        None if tr.parameter_covariance is None else np.asarray(tr.parameter_covariance),
        float(tr.condition_number),
        None if tr.transfer_sigma_t_per_v is None else np.asarray(tr.transfer_sigma_t_per_v),
        None if tr.offset_sigma_v is None else np.asarray(tr.offset_sigma_v),
        tr.noise_source,
    )


@dataclass
class ReferenceSolution:
    """The reference step's states (drift removed) and the reversal or lsq solution."""

    record: StepRecord
    labels: list[str]
    fields: np.ndarray  # (3, K) applied, zero-field states left out
    means: np.ndarray  # (3, K)
    sigma: np.ndarray | None  # (3, K)
    counts: np.ndarray  # (K,) samples averaged per state
    is_axes: bool
    primary: Primary
    zero_level_v: np.ndarray | None  # (3,) mean of the interleaved zero-field states


def _mid_times(rec: StepRecord) -> np.ndarray:
    return np.array([rec.t_s[(s.start + s.stop - 1) // 2] for s in rec.states])


def _reference_solution(ref: StepRecord, procedure: Procedure) -> ReferenceSolution:
    """Solve the reference step with reversal or least squares, drift removed if measured.

    Interleaved zero-field states give the zero level (offset plus ambient) over time; it is
    interpolated to each state's mid-time and subtracted, so a drifting ambient field or
    offset does not leak into M. The offset is then the mean zero level.
    """
    fields, means, sems = ref.state_means()
    labels = [s.label for s in ref.states]
    zeros = [k for k, lab in enumerate(labels) if lab.startswith("zero")]
    keep = [k for k in range(len(labels)) if k not in zeros]
    zero_level = None
    if len(zeros) >= 2:
        t = _mid_times(ref)
        level = np.stack([np.interp(t[keep], t[zeros], means[i, zeros]) for i in range(3)])
        zero_level = means[:, zeros].mean(axis=1)
        means = means.copy()
        means[:, keep] = means[:, keep] - level + zero_level[:, None]
        # the level interpolated halfway between two zero states carries sigma / sqrt(2) of
        # their noise, so each corrected mean has sqrt(1 + 1/2) of its own
        sems = sems * math.sqrt(1.5)
    fields, means, sems = fields[:, keep], means[:, keep], sems[:, keep]
    counts = np.array([ref.states[k].stop - ref.states[k].start for k in keep], dtype=np.float64)
    labels = [labels[k] for k in keep]
    sigma = _state_sigma(ref, sems, counts)
    solver = procedure.reference.solver if procedure.method == "auto" else procedure.method
    is_axes = _is_plus_minus_axes(labels)
    if solver in ("auto", "paper", "coil-separation", "scalar", "ellipsoid"):
        solver = "reversal" if is_axes else "lsq"
    if solver == "reversal":
        if not is_axes:
            raise CalibrationError(
                "the reversal solver needs exactly the +/-x, +/-y, +/-z states; "
                'use solver = "lsq" for other direction sets.'
            )
        ip = [labels.index(f"+{a}") for a in AXIS_NAMES]
        im = [labels.index(f"-{a}") for a in AXIS_NAMES]
        sig = None if sigma is None else np.concatenate([sigma[:, ip], sigma[:, im]], axis=1)
        tr = solvers.reversal(fields[:, ip], means[:, ip], fields[:, im], means[:, im], sigma_v=sig)
    else:
        tr = solvers.least_squares(fields, means, sigma_v=sigma)
    return ReferenceSolution(
        ref, labels, fields, means, sigma, counts, is_axes, _from_transfer(tr), zero_level
    )


def _paper_primary(refsol: ReferenceSolution, zero_v: np.ndarray | None) -> Primary:
    """The paper's three-field method (eq. 2-4) on the +x, +y, +z states."""
    if not refsol.is_axes:
        raise CalibrationError(
            'the paper\'s method needs the +x, +y, +z reference states; use directions = "axes".'
        )
    plus = [refsol.labels.index(f"+{a}") for a in AXIS_NAMES]
    b_ref = np.array([refsol.fields[j, plus[j]] for j in range(3)])
    offset = refsol.zero_level_v if refsol.zero_level_v is not None else zero_v
    sig = None if refsol.sigma is None else refsol.sigma[:, plus]
    return _from_transfer(
        solvers.paper_three_field(b_ref, refsol.means[:, plus], offset_v=offset, sigma_v=sig)
    )


def _step_states(records: dict[str, StepRecord], step: str, method: str) -> StepRecord:
    rec = records.get(step)
    if rec is None or not rec.states:
        raise CalibrationError(
            f"method {method!r} needs the {step} step, which was not recorded; run it "
            f"(--method {method} enables it)."
        )
    return rec


def _sigma_blocks(cov: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(3, 3) and (3,) 1-sigma of A and o from the (12, 12) covariance of [A | o] row-major."""
    if cov is None:
        return None, None
    sig = np.sqrt(np.clip(np.diag(cov), 0, None)).reshape(3, 4)
    return sig[:, :3], sig[:, 3]


def _rotate_covariance(cov: np.ndarray | None, u: np.ndarray) -> np.ndarray | None:
    """Covariance of [M U^T | o] from that of [M | o] (row-major), U taken as exact."""
    if cov is None:
        return None
    block = np.eye(4)
    block[:3, :3] = u
    t = np.kron(np.eye(3), block)
    return t @ cov @ t.T


def _signed_permutations() -> list[np.ndarray]:
    """The 24 rotations that map the axes onto the axes: the starts of the frame alignment."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            q = np.zeros((3, 3))
            q[range(3), perm] = signs
            if np.linalg.det(q) > 0:
                out.append(q)
    return out


def _align_to_stage(a: np.ndarray, o: np.ndarray, v: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Return U that turns a magnitude-only calibration's frame into the lab (stage) frame.

    A scalar or ellipsoid fit knows |B| but not the frame: any rotation U of A fits as well.
    The stage does know it: in orientation k the sensor sees R_k^T b for one field b. So
    alternate: b = mean_k R_k U c_k for the calibrated vectors c_k = A (v_k - o), then U by
    orthogonal Procrustes of c_k onto R_k^T b, until U settles. With mounts beyond turns
    about z, b and U are both determined (b's horizontal part fixes lab x as it points).
    The alternation can settle in a wrong local optimum (a half turn away, say), so it starts
    from each of the 24 axis-to-axis rotations and keeps the best fit.
    """
    c = a @ (v - o[:, None])
    best, best_cost = np.eye(3), math.inf
    for start in _signed_permutations():
        u = start
        for _ in range(200):
            b = np.mean(np.einsum("kij,jk->ik", rot, u @ c), axis=1)
            target = np.einsum("kji,j->ik", rot, b)
            w, _, vt = np.linalg.svd(target @ c.T)
            new = w @ np.diag([1.0, 1.0, np.sign(np.linalg.det(w @ vt))]) @ vt
            done = np.allclose(new, u, atol=1e-13)
            u = new
            if done:
                break
        b = np.mean(np.einsum("kij,jk->ik", rot, u @ c), axis=1)
        cost = float(np.sum((u @ c - np.einsum("kji,j->ik", rot, b)) ** 2))
        if cost < best_cost:
            best, best_cost = u, cost
    return best


def _other_primary(
    method: str, records: dict[str, StepRecord], procedure: Procedure, cal: dict[str, Any]
) -> Primary:
    """Coil separation (orientations step), scalar or ellipsoid (rotations step)."""
    from calibration.coilsep import separate_coil_errors, stage_rotations

    if method == "coil-separation":
        rec = _step_states(records, "orientations", method)
        fields, means, sems = rec.state_means()
        currents = np.array([s.setpoint_a for s in rec.states]).T
        # the certificate's constants, as the sequence used them: field / current per axis
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(currents != 0, fields / currents, np.nan)
        nominal = np.diag(np.nanmedian(ratio, axis=1))
        rot = stage_rotations([s.angle_deg for s in rec.states], [s.mount for s in rec.states])
        res = separate_coil_errors(
            rot,
            currents,
            means,
            nominal_coil_t_per_a=nominal,
            sigma_v=_state_sigma(rec, sems, _counts(rec)),
            times_s=_mid_times(rec),
        )
        a_sig, o_sig = _sigma_blocks(np.asarray(res.transfer_covariance))
        coil = res.coil_axes
        extra = {
            "coil": {
                "constant_t_per_a": _list(coil.sensitivity),
                "constant_sigma_t_per_a": _maybe_list(coil.sensitivity_sigma),
                "axis_angles_deg": _angles_dict(coil.inter_axis_angles_deg),
                "nonorthogonality_deg": float(coil.max_non_orthogonality_deg),
                "ambient_t": _list(res.ambient_t),
                "ambient_drift_t_per_s": _maybe_list(res.ambient_drift_t_per_s),
                "gauge": res.gauge,
                "orientations": int(res.n_orientations),
            }
        }
        return Primary(
            method,
            np.asarray(res.transfer_matrix_t_per_v),
            np.asarray(res.offset_v),
            np.asarray(res.sensitivity_matrix_v_per_t),
            np.asarray(res.sensor_covariance),
            float(res.condition_number),
            a_sig,
            o_sig,
            res.noise_source,
            extra,
            {
                "stage_angle_jacobian": np.asarray(res.stage_angle_jacobian),
                "drift_jacobian": None
                if res.drift_jacobian is None
                else np.asarray(res.drift_jacobian),
            },
        )

    from calibration.ellipsoid import ellipsoid_calibration
    from calibration.scalar import scalar_calibration

    rec = _step_states(records, "rotations", method)
    total = float(rec.attrs.get("total_field_t", procedure.rotations.total_field_t))
    if not total > 0:
        raise CalibrationError(
            f"the {method} calibration needs |B| at the stage: set [rotations] total_field_t "
            "from a reference magnetometer (or your site's geomagnetic model) in tesla."
        )
    _, means, sems = rec.state_means()
    sigma = _state_sigma(rec, sems, _counts(rec))
    if method == "scalar":
        res = scalar_calibration(means, total, sigma_v=sigma)
        a0 = np.asarray(res.transfer_matrix_t_per_v)
        details = {
            "gains_v_per_t": _list(res.gains_v_per_t),
            "non_orthogonality_deg": _list(res.non_orthogonality_deg),
            "frame": res.frame,
        }
    else:
        res = ellipsoid_calibration(means, total, sigma_v=sigma)
        a0 = np.asarray(res.transfer_matrix)
        details = {"undetermined": list(res.undetermined)}
    o = np.asarray(res.offset_v)
    rot = stage_rotations([s.angle_deg for s in rec.states], [s.mount for s in rec.states])
    u = _align_to_stage(a0, o, means, rot)
    a = u @ a0
    m = np.linalg.inv(a)
    cov = _rotate_covariance(
        None if res.sensor_covariance is None else np.asarray(res.sensor_covariance), u
    )
    details.update(
        residual_rms_t=float(res.residual_rms_t if method == "scalar" else res.residual_rms),
        coverage=res.coverage.to_dict(),
        frame_alignment="rotated into the lab frame from the stage orientations",
        total_field_t=total,
    )
    a_sig, o_sig = _sigma_blocks(solvers._transfer_covariance(a, cov))
    return Primary(
        method,
        a,
        o,
        m,
        cov,
        float(np.linalg.cond(m)),
        a_sig,
        o_sig,
        res.noise_source,
        {method: details},
    )


def _budget(
    primary: Primary,
    refsol: ReferenceSolution | None,
    records: dict[str, StepRecord],
    procedure: Procedure,
    cal: dict[str, Any],
    figures: Figures,
) -> Any:
    """The itemised uncertainty of every figure: noise and the declared systematics."""
    from calibration.uncertainty import SystematicSpec, uncertainty_budget

    sy = procedure.systematics
    spec = SystematicSpec(
        coil_constant_rel=sy.coil_constant_rel,
        coil_axis_deg=sy.coil_axis_deg,
        ambient_field_t=sy.ambient_field_t,
        ambient_drift_t_per_s=sy.ambient_drift_t_per_s,
        stage_angle_deg=sy.stage_angle_deg,
        field_magnitude_rel=sy.field_magnitude_rel,
    )
    step = {"coil-separation": "orientations", "scalar": "rotations", "ellipsoid": "rotations"}
    rec = records.get(step.get(primary.method, "reference"))
    if rec is None or not rec.states:
        return None
    # the averaging time of the states that give A: not the zero-field states, and for the
    # paper's method only its three +B states
    used = [st for st in rec.states if not st.label.startswith("zero")]
    if primary.method == "paper":
        used = [st for st in used if st.label in ("+x", "+y", "+z")]
    duration_s = sum(st.stop - st.start for st in used) / rec.rate_hz
    field_t = procedure.reference.field_t
    if primary.method in ("scalar", "ellipsoid"):
        field_t = procedure.rotations.total_field_t or field_t
    kwargs: dict[str, Any] = dict(primary.budget_kwargs)
    if refsol is not None and primary.method in ("paper", "reversal", "lsq"):
        keep = [k for k, s in enumerate(refsol.record.states) if not s.label.startswith("zero")]
        kwargs.update(fields_t=refsol.fields, times_s=_mid_times(refsol.record)[keep])
    if figures.azimuth is not None:
        kwargs["earth_field_t"] = figures.azimuth.field_after_t[:, 0]
    noise = cal.get("noise", {}).get("density_t_per_rthz_at_1hz")
    if noise is not None:
        kwargs["noise_density_t_per_rthz"] = np.asarray(noise)
    try:
        return uncertainty_budget(
            primary.m,
            primary.covariance,
            spec,
            reference_field_t=field_t,
            duration_s=duration_s,
            method=primary.method,  # type: ignore[arg-type]
            **kwargs,
        )
    except CalibrationError as exc:
        cal.setdefault("notes", []).append(f"no uncertainty budget: {exc}")
        return None


def _row(quantity: str, before: str, after: str) -> dict[str, str]:
    return {"quantity": quantity, "before": before, "after": after}


def _maybe_list(x: Any) -> list[float] | None:
    return None if x is None else _list(np.asarray(x))


def _is_plus_minus_axes(labels: list[str]) -> bool:
    return sorted(labels) == sorted(f"{s}{a}" for a in AXIS_NAMES for s in "+-")


def _state_sigma(rec: StepRecord, sems: np.ndarray, counts: np.ndarray) -> np.ndarray | None:
    """Per-state 1-sigma of the means, the quantizer's floor included (None for CSV rows).

    The floor is what averaging cannot remove; counting it here makes every reported
    uncertainty honest on a coarse DAQ, where it dominates the noise of a mean.
    """
    if not np.all(np.isfinite(sems)) or not np.all(sems > 0):
        return None
    floor = quantization_floor_v(rec, sems, counts)
    return np.sqrt(sems**2 + floor[:, None] ** 2)


def _counts(rec: StepRecord) -> np.ndarray:
    return np.array([s.stop - s.start for s in rec.states], dtype=np.float64)


def quantization_floor_v(rec: StepRecord, sems: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Return (3,) the rms bias a quantizer can leave in a state mean despite the averaging.

    With per-sample noise sigma on a quantizer of step q, the mean's error is periodic in the
    input with amplitude (q / pi) exp(-2 pi^2 sigma^2 / q^2) (the first Fourier term); it does
    not shrink with more samples. q is read off the data (the step between output levels), and
    sigma is the sample scatter less the quantizer's own q^2 / 12 (Sheppard's correction).
    """
    q = sweep.output_quantum_v(rec.raw_v)
    scatter = np.median(sems * np.sqrt(counts)[None, :], axis=1)
    sigma = np.sqrt(np.clip(scatter**2 - q**2 / 12, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        amplitude = q / math.pi * np.exp(-2 * math.pi**2 * sigma**2 / q**2)
    # the input's phase within a quantizer step is unknown: the rms of the bias over it
    return np.where(q > 0, amplitude / math.sqrt(2), 0.0)


def _residual_gate(
    fields: np.ndarray,
    means: np.ndarray,
    sigma: np.ndarray | None,
    limit: float,
) -> dict[str, Any]:
    name = "fit residuals against the noise"
    if fields.shape[1] < 5:
        return _gate(name, True, math.nan, limit, "too few states to test residuals")
    fit = solvers.least_squares(fields, means)
    res = np.asarray(fit.residual_rms_v)
    if sigma is None:
        return _gate(
            name,
            True,
            math.nan,
            limit,
            f"residual rms {np.max(res) * 1e6:.2f} uV; no noise estimate to compare",
        )
    noise_v = np.sqrt(np.mean(sigma**2, axis=1))
    # the rms residual of an N-state fit with 4 parameters is sqrt((N-4)/N) of the noise
    dof_scale = math.sqrt((fields.shape[1] - 4) / fields.shape[1])
    ratio = float(np.max(res / (noise_v * dof_scale)))
    return _gate(
        name,
        ratio <= limit,
        ratio,
        limit,
        f"worst axis residual is {ratio:.2f} x the noise of a state mean, quantization "
        f"included (limit {limit:g}); "
        "more means a nonlinear sensor, a moving field or a wrong coil constant",
    )


def _readback_gate(records: dict[str, StepRecord], limit: float) -> dict[str, Any]:
    errs = [
        float(np.max(np.abs(s.readback_a - s.setpoint_a)))
        for r in records.values()
        for s in r.states
        if np.all(np.isfinite(s.readback_a)) and np.any(s.setpoint_a != 0)
    ]
    if not errs:
        return _gate("coil readback", True, math.nan, limit, "no readbacks recorded")
    worst = max(errs)
    return _gate(
        "coil readback",
        worst <= limit,
        worst,
        limit,
        f"largest |readback - setpoint| {worst * 1e3:.3f} mA (limit {limit * 1e3:g} mA)",
    )


def _saturation_gate(records: dict[str, StepRecord], margin: float) -> dict[str, Any]:
    worst_frac, where = 0.0, ""
    for r in records.values():
        range_v = r.attrs.get("range_v")
        if not range_v or r.raw_v.size == 0:
            continue
        frac = float(np.max(np.abs(r.raw_v)) / float(range_v))
        if frac > worst_frac:
            worst_frac, where = frac, r.name
    if not where:
        return _gate("no saturation", True, math.nan, margin, "no DAQ range recorded")
    fix = (
        ""
        if worst_frac < margin
        else ": the sensor or the DAQ input saturated; lower the fields (reference field_t, "
        "sweep amplitude_t) or check the sensor, its range and range_v"
    )
    return _gate(
        "no saturation",
        worst_frac < margin,
        worst_frac,
        margin,
        f"largest output reached {worst_frac * 100:.1f} % of the DAQ range in the {where} step"
        f" (limit {margin * 100:.0f} %){fix}",
    )


def _reaches_range(v: np.ndarray, range_v: Any, margin: float) -> bool:
    """True when (3, N) volts ``v`` reach ``margin`` of the DAQ range ``range_v`` (if known)."""
    try:
        limit = margin * float(range_v)
    except (TypeError, ValueError):
        return False
    return bool(v.size) and float(np.max(np.abs(v))) >= limit
