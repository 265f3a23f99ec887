"""The sequence under faults that need not stop it: a reader behind, a sensor saturating."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.procedure.events import Event, StepStarted
from app.procedure.sequence import Sequence
from app.procedure.session import SessionWriter
from app.runner import session_meta
from tests.app.procedure.benches import SHORT, rig


def test_a_sweep_read_late_still_labels_each_sample_with_its_own_field(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A paced bench (10 x real time) whose supply sometimes answers 20 ms (0.2 s of bench time)
    # late, as a loaded CPU or a slow link makes it: the reads then lag behind the
    # setpoints, and a sample must still carry the field commanded when it was taken.
    r = rig(speed=10.0)
    # step the supply, as on a bench without hardware-timed AO (fluxcal bench's NI device)
    monkeypatch.setattr(type(r.bench.daq), "has_ao", property(lambda self: False))
    original = r.bench.coil.set_currents
    calls = {"n": 0}

    def slow(currents_a: np.ndarray, *, verify: bool = True) -> None:
        original(currents_a, verify=verify)  # applied at once, then a late answer
        calls["n"] += 1
        if not verify and calls["n"] % 25 == 0:
            time.sleep(0.02)

    r.bench.coil.set_currents = slow  # type: ignore[method-assign]
    procedure = SHORT.with_steps(["reference", "sweep"])
    procedure = replace(procedure, sweep=replace(procedure.sweep, axes=("x",)))
    with SessionWriter(tmp_path / "s.h5", session_meta(procedure, r.bench.meta())) as s:
        result = Sequence(r.bench, procedure, s).run()
    assert result.status == "complete", result.error
    assert calls["n"] > 25  # the sweep stepped, and answered late at least once
    sweep = result.calibration["sweep"]  # type: ignore[index]
    truth = float(np.linalg.norm(r.truth.matrix_v_per_t[0]))
    # the axis holds every sample of its 2 periods, not only those read before the clock ran out
    (state,) = result.records["sweep"].states
    duration_s = procedure.sweep.periods / procedure.sweep.frequency_hz
    assert state.stop - state.start >= duration_s * r.bench.daq.rate_hz
    # Misattributed fields show as scatter about the line. Unhurried, 1 - R^2 is ~5e-6 (the
    # sensor noise); read late with the fields right, ~2e-5 (a sample at each late step meets
    # the coil mid-settling); with each block given the latest setpoint the fit failed outright
    # (the sweep "never leaves the noise"). 1e-3 is fifty times the lagged runs' scatter.
    assert sweep["r_squared"][0] > 1 - 1e-3
    # S_x n_x: the slope seen on output 1 for a field along x is M[0, 0]; 0.2 % is ten times
    # the scatter of the lagged runs
    assert abs(sweep["sensitivity_v_per_t"][0] - r.truth.matrix_v_per_t[0, 0]) < 2e-3 * truth


def test_saturation_in_the_sweep_fails_its_gate_and_keeps_the_reference_result(
    tmp_path: Path,
) -> None:
    r = rig()

    def saturate_in_the_sweep(event: Event) -> None:
        if isinstance(event, StepStarted) and event.step == "sweep":
            r.sim.bench.inject_fault("sensor-saturation")

    procedure = SHORT.with_steps(["reference", "sweep"])
    with SessionWriter(tmp_path / "s.h5", session_meta(procedure, r.bench.meta())) as s:
        result = Sequence(r.bench, procedure, s, on_event=saturate_in_the_sweep).run()
    assert result.status == "complete", result.error
    cal = result.calibration
    assert cal is not None and "transfer_matrix_t_per_v" in cal  # the reference step's result
    assert "sweep" not in cal  # no axis could be fitted
    (gate,) = [g for g in cal["gates"] if g["name"] == "no saturation"]
    assert not gate["passed"] and "sweep step" in gate["reason"]
    assert "lower the fields" in gate["reason"]  # the fix
    assert any("x sweep was not fitted" in n for n in cal["notes"])
