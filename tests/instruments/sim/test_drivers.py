"""The simulated drivers satisfy the instrument Protocols exactly and check limits first."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from instruments.errors import CoilLimitError
from instruments.interfaces import CoilSupply, Daq, Turntable
from instruments.sim import SimCoilSupply, SimDaq, SimTurntable, make_sim_bench


def _protocol_members(protocol: type) -> list[str]:
    return [
        name
        for name in vars(protocol)
        if not name.startswith("_")
        and (callable(vars(protocol)[name]) or isinstance(vars(protocol)[name], property))
    ]


@pytest.mark.parametrize(
    ("protocol", "cls"), [(Daq, SimDaq), (CoilSupply, SimCoilSupply), (Turntable, SimTurntable)]
)
def test_sim_drivers_satisfy_protocols_with_identical_signatures(protocol: type, cls: type) -> None:
    sim = make_sim_bench()
    instance = {SimDaq: sim.daq, SimCoilSupply: sim.coil, SimTurntable: sim.turntable}[cls]
    assert isinstance(instance, protocol)
    members = _protocol_members(protocol)
    assert members, protocol
    for name in members:
        expected = vars(protocol)[name]
        actual = inspect.getattr_static(cls, name)
        if isinstance(expected, property):
            assert isinstance(actual, property), f"{cls.__name__}.{name} must be a property"
            continue
        assert inspect.signature(actual) == inspect.signature(expected), (cls.__name__, name)
    sim.close()


def test_out_of_limit_currents_are_refused_with_nothing_applied() -> None:
    sim = make_sim_bench()
    sim.coil.set_output(True)
    sim.coil.set_currents(np.array([0.1, 0.2, 0.3]))
    t_before = sim.clock.now()
    for bad in ([1.5, 0.0, 0.0], [0.0, -1.01, 0.0], [0.0, 0.0, np.nan]):
        with pytest.raises(CoilLimitError, match="axis"):
            sim.coil.set_currents(np.array(bad))
        with pytest.raises(CoilLimitError, match="axis"):
            sim.coil.ramp_to(np.array(bad))
    np.testing.assert_array_equal(sim.bench.coil_setpoints_a(), [0.1, 0.2, 0.3])
    assert sim.clock.now() == t_before  # a refused ramp did not even start sleeping
    sim.close()
