"""The virtual bench: a physics model of coil, shield, sensor, rotation stage and DAQ, configured
by a scenario TOML file, with its own clock and in-process drivers for the instrument Protocols.

``make_sim_bench()`` returns a ready bench (the paper's sensor) with its ``SimDaq``,
``SimCoilSupply`` and ``SimTurntable``; ``docs/virtual-bench.md`` describes the physics chain.
"""

from instruments.sim.bench import BenchTruth, VirtualBench
from instruments.sim.clock import SimClock, WallClock
from instruments.sim.drivers import SimBench, SimCoilSupply, SimDaq, SimTurntable, make_sim_bench
from instruments.sim.scenario import (
    CoilSpec,
    DaqSpec,
    EnvironmentSpec,
    Scenario,
    SensorSpec,
    load_scenario,
    parse_scenario,
)

__all__ = [
    "BenchTruth",
    "CoilSpec",
    "DaqSpec",
    "EnvironmentSpec",
    "Scenario",
    "SensorSpec",
    "SimBench",
    "SimClock",
    "SimCoilSupply",
    "SimDaq",
    "SimTurntable",
    "VirtualBench",
    "WallClock",
    "load_scenario",
    "make_sim_bench",
    "parse_scenario",
]
