"""The simulated drivers satisfy the instrument Protocols exactly and check limits first."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from instruments.errors import CoilLimitError, ConfigError, DaqError, LinkError
from instruments.interfaces import CoilSupply, Daq, Turntable
from instruments.sim import SimBench, SimCoilSupply, SimDaq, SimTurntable, make_sim_bench
from resources import resource_path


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


class _Recorder:
    """Wraps a bench's set_coil_currents to record (bench time, setpoints) of every call."""

    def __init__(self, sim: SimBench) -> None:
        self.calls: list[tuple[float, np.ndarray]] = []
        self._set = sim.bench.set_coil_currents
        self._clock = sim.clock
        sim.bench.set_coil_currents = self  # type: ignore[method-assign]

    def __call__(self, currents_a: np.ndarray) -> None:
        self.calls.append((self._clock.now(), np.array(currents_a, dtype=np.float64)))
        self._set(currents_a)


def test_ramp_steps_no_faster_than_the_slew_rate_sleeping_on_the_clock() -> None:
    sim = make_sim_bench()
    sim.coil.set_output(True)
    recorder = _Recorder(sim)
    target = np.array([0.5, -0.3, 0.05])
    sim.coil.ramp_to(target, slew_a_per_s=1.0)
    times = np.array([t for t, _ in recorder.calls])
    values = np.array([c for _, c in recorder.calls])
    np.testing.assert_array_equal(values[-1], target)
    # 0.5 A at 1 A/s in steps of 10 ms: 50 steps, 0.5 s of bench time, none faster than 1 A/s.
    assert sim.clock.now() == pytest.approx(0.5)
    step_rates = np.abs(np.diff(values, axis=0)).max(axis=1) / np.maximum(np.diff(times), 1e-300)
    moving = np.abs(np.diff(values, axis=0)).max(axis=1) > 0
    assert np.all(step_rates[moving] <= 1.0 * (1 + 1e-9))
    assert np.all(np.abs(np.diff(values, axis=0)) <= 0.01 + 1e-12)
    with pytest.raises(CoilLimitError, match="slew"):
        sim.coil.ramp_to(np.zeros(3), slew_a_per_s=5.0)  # beyond max_slew_a_per_s = 2 A/s
    np.testing.assert_array_equal(sim.coil.setpoints_a(), target)
    sim.close()


def test_safe_off_ramps_to_zero_and_switches_off_even_when_closed() -> None:
    sim = make_sim_bench()
    sim.coil.set_output(True)
    sim.coil.ramp_to(np.array([0.4, 0.4, -0.4]))
    t0 = sim.clock.now()
    sim.coil.safe_off()
    assert sim.clock.now() - t0 == pytest.approx(0.4 / sim.coil.max_slew_a_per_s)
    np.testing.assert_array_equal(sim.coil.setpoints_a(), np.zeros(3))
    assert sim.coil.output_on() == (False, False, False)
    np.testing.assert_array_equal(sim.bench.coil_currents_a(), np.zeros(3))
    sim.coil.set_output(True)
    sim.coil.set_currents(np.array([0.2, 0.0, 0.0]))
    sim.coil.close()
    sim.coil.safe_off()  # the ramp fails on a closed supply; the fallback still zeroes it
    assert sim.bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(sim.bench.coil_setpoints_a(), np.zeros(3))


def test_software_limit_below_the_supply_limit_is_enforced() -> None:
    sim = make_sim_bench()
    coil = SimCoilSupply(sim.bench, max_current_a=0.25)
    with pytest.raises(CoilLimitError, match=r"axis 0: \+0\.3 A is outside \+/-0\.25 A"):
        coil.set_currents(np.array([0.3, 0.0, 0.0]))
    with pytest.raises(ConfigError, match="max_current_a"):
        SimCoilSupply(sim.bench, max_current_a=2.0)  # above the scenario's 1 A supply


def test_sim_daq_configures_reads_and_drives_ao_in_volts() -> None:
    sim = make_sim_bench(resource_path("scenarios", "ideal.toml"))
    daq = sim.daq
    assert daq.channels == ("ai0", "ai1", "ai2") and daq.has_ao
    daq.configure(rate_hz=500.0, range_v="auto", expected_max_v=0.15, block_size=50)
    assert (daq.rate_hz, daq.range_v, daq.block_size) == (500.0, 0.2, 50)
    daq.configure(rate_hz=500.0, range_v=0.3)  # coerced up to a real range, as DAQmx does
    assert daq.range_v == 0.5
    with pytest.raises(ConfigError, match="range_v"):
        daq.configure(rate_hz=500.0, range_v=20.0)
    sim.coil.set_output(True)
    n = 100
    wave_v = np.vstack([np.linspace(-0.5, 0.5, n), np.zeros(n), np.full(n, 0.25)])
    daq.set_ao_waveform(wave_v, 500.0)  # ao_v_per_a = 1 V/A: the same numbers in amperes
    daq.start()
    block = daq.read()
    assert block.n == 50 and block.rate_hz == 500.0
    # ideal sensor: 2000 V/T * 1e-4 T/A = 0.2 V per ampere
    np.testing.assert_allclose(block.data_v, 0.2 * wave_v[:, :50], rtol=1e-12, atol=1e-15)
    assert daq.lost_samples == 0
    with pytest.raises(DaqError, match="stop"):
        daq.configure(rate_hz=100.0)
    with pytest.raises(ConfigError, match="10"):
        daq.set_ao_waveform(np.full((3, 4), 11.0), 500.0)
    daq.close()
    with pytest.raises(LinkError):
        daq.start()
    assert not sim.bench.acquiring


def test_turntable_places_the_sensor() -> None:
    sim = make_sim_bench()
    sim.turntable.set_orientation(120.0, site="earth", mount="flipped-x")
    assert sim.turntable.orientation() == (120.0, "earth", "flipped-x")
    assert sim.bench.orientation() == (120.0, "earth", "flipped-x")
    with pytest.raises(ConfigError, match="site"):
        sim.turntable.set_orientation(0.0, site="roof")  # type: ignore[arg-type]
    assert "simulated" in sim.turntable.identify()
    sim.close()


def test_sim_bench_is_a_context_manager_that_leaves_the_coil_off() -> None:
    with make_sim_bench(speed=100.0) as sim:
        assert sim.clock.speed == 100.0
        sim.coil.set_output(True)
        sim.coil.set_currents(np.array([0.01, 0.0, 0.0]))
        bench = sim.bench
    assert bench.output_on() == (False, False, False)
    np.testing.assert_array_equal(bench.coil_setpoints_a(), np.zeros(3))


def test_coil_limits_from_a_bench_file_replace_the_coil_driver() -> None:
    sim = make_sim_bench()
    sim.coil_limits(0.5, 1.0)
    assert (sim.coil.max_current_a, sim.coil.max_slew_a_per_s) == (0.5, 1.0)
    with pytest.raises(CoilLimitError, match="axis 2"):
        sim.coil.set_currents(np.array([0.0, 0.0, 0.6]))
    sim.coil_limits(5.0, 2.0)  # more than the 1 A supply can do: capped at its rating
    assert sim.coil.max_current_a == 1.0
    with pytest.raises(ConfigError, match="max_slew_a_per_s"):
        sim.coil_limits(1.0, 0.0)
    sim.close()
