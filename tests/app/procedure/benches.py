"""Simulated benches for the sequence tests, with the truth kept on the side for assertions."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from app.procedure.config import (
    AzimuthStep,
    ConnectStep,
    NoiseStep,
    Procedure,
    ReferenceStep,
    SweepStep,
)
from instruments.bench import Bench
from instruments.benchfile import SIM_BENCH
from instruments.sim.bench import BenchTruth
from instruments.sim.drivers import SimBench, make_sim_bench
from instruments.sim.scenario import Scenario, load_scenario, parse_scenario

# A short procedure: every step, but brief, so a full run takes well under a second of CPU.
SHORT = Procedure(
    connect=ConnectStep(zero_field_s=0.5),
    reference=ReferenceStep(settle_s=0.2, average_s=1.0),
    sweep=SweepStep(periods=2.0, frequency_hz=0.5, amplitude_t=50e-6),
    noise=NoiseStep(duration_s=40.0, resolution_hz=0.1),
    azimuth=AzimuthStep(step_deg=30.0, settle_s=0.1, average_s=0.5),
)

OTHER_SENSOR = """
seed = 7
[sensor]
sensitivity_v_per_t = [1500.0, 3100.0, 2200.0]
direction_deg = [[1.5, 88.0, 89.0], [91.0, 2.5, 88.5], [89.2, 90.7, 1.0]]
offset_v = [0.012, -0.004, 0.021]
[daq]
bits = 24
input_noise_v = 1e-6
"""


@dataclass
class SimRig:
    """A bench opened on the virtual bench, plus its truth (for assertions only)."""

    bench: Bench
    sim: SimBench

    @property
    def truth(self) -> BenchTruth:
        return self.sim.bench.truth()


def rig(scenario: Scenario | str | Path | None = None, speed: float = math.inf) -> SimRig:
    """Open a simulated bench the way open_bench does, keeping the truth reachable."""
    if isinstance(scenario, str) and "\n" in scenario:
        scenario = parse_scenario(scenario)
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sim = make_sim_bench(sc, speed=speed)
    bench = Bench(
        config=SIM_BENCH,
        daq=sim.daq,
        coil=sim.coil,
        turntable=sim.turntable,
        clock=sim.clock,
        scenario=sc.to_dict(),
    )
    return SimRig(bench, sim)
