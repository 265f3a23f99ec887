"""Opt-in checks of the real serial instruments named in a bench file (``--hardware FILE``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from instruments.benchfile import BenchConfig, load_bench
from instruments.drivers.kepco import KepcoBopSupply
from instruments.drivers.supply import ThreeAxisSupply
from instruments.drivers.triaxis import TriaxisSupply
from instruments.drivers.turntable import BenchTurntable

pytestmark = pytest.mark.hardware


@pytest.fixture
def bench_config(request: pytest.FixtureRequest) -> BenchConfig:
    return load_bench(Path(request.config.getoption("--hardware")))


def open_coil(config: BenchConfig) -> ThreeAxisSupply:
    c = config.coil
    options = {
        "baudrate": c.baudrate,
        "timeout_s": c.timeout_s,
        "max_current_a": c.max_current_a,
        "max_slew_a_per_s": c.max_slew_a_per_s,
        "readback_tolerance_a": c.readback_tolerance_a,
    }
    if c.driver == "kepco-bop":
        return KepcoBopSupply.open(c.links, **options)
    return TriaxisSupply.open(c.links[0], **options)


def test_coil_supply_round_trip(bench_config: BenchConfig) -> None:
    if bench_config.coil.driver not in ("kepco-bop", "triaxis-scpi"):
        pytest.skip(f"the bench file's coil driver is {bench_config.coil.driver!r}, not serial")
    coil = open_coil(bench_config)
    try:
        assert coil.identify()
        coil.clear_errors()
        # 5 % of the limit on each axis in turn: small enough for any coil, large enough to
        # read back against the 2 mA default tolerance.
        coil.set_output(True)
        for axis in range(3):
            target = np.zeros(3)
            target[axis] = 0.05 * coil.max_current_a
            coil.ramp_to(target)  # verifies the readback itself
            np.testing.assert_allclose(
                coil.read_currents(), target, atol=bench_config.coil.readback_tolerance_a
            )
    finally:
        coil.safe_off()
        coil.close()
    assert coil.output_on() == (False, False, False)


def test_bench_turntable_reports_its_position(bench_config: BenchConfig) -> None:
    t = bench_config.turntable
    if t.driver != "bench" or not t.link:
        pytest.skip(f"the bench file's turntable driver is {t.driver!r}, not the bench stage")
    stage = BenchTurntable.open(t.link, timeout_s=bench_config.coil.timeout_s)
    try:
        assert stage.identify()
        angle_deg, site, mount = stage.orientation()
        assert 0.0 <= angle_deg < 360.0 and site in ("coil", "earth")
        assert mount in ("upright", "flipped-x")
    finally:
        stage.close()
