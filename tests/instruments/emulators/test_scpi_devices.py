"""The emulated devices' command parsing, error queues and bench effects, without a transport."""

from __future__ import annotations

import pytest

from instruments.emulators.scpi_servers import (
    ERROR_QUEUE_LENGTH,
    KepcoBopDevice,
    LineServer,
    TriaxisDevice,
    TurntableDevice,
    parse_listen,
)
from instruments.errors import ConfigError
from instruments.sim.bench import VirtualBench

NO_ERROR = '0,"No error"'


def errors(device: KepcoBopDevice | TriaxisDevice) -> list[str]:
    entries = []
    while (entry := device.handle("SYST:ERR?")) != NO_ERROR:
        assert entry is not None
        entries.append(entry)
    return entries


@pytest.fixture
def bench() -> VirtualBench:
    return VirtualBench()


def test_bop_full_configuration_and_readback(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 1)
    assert bop.handle("*IDN?") == "KEPCO,BOP 20-10M EMULATOR,FLUXCAL-Y,1.0"
    for line in ("*CLS", "FUNC:MODE CURR", "VOLT 12.5", "CURR -0.25", "OUTP ON"):
        assert bop.handle(line) is None
    assert errors(bop) == []
    assert bench.coil_setpoints_a()[1] == -0.25 and bench.output_on() == (False, True, False)
    assert bop.handle("CURR?") == "-2.50000E-01"
    assert bop.handle("VOLT?") == "1.25000E+01"
    assert bop.handle("FUNC:MODE?") == "CURR"
    assert bop.handle("OUTP?") == "1"
    bench.clock.sleep(1.0)  # settled
    assert bop.handle("MEAS:CURR?") == "-2.50000E-01"


def test_bop_accepts_long_forms_and_compound_lines(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 0)
    assert bop.handle(":SOURce:FUNCtion:MODE CURRent; :SOUR:CURR:LEV:IMM 0.1; CURR?") == (
        "1.00000E-01"
    )
    assert bop.handle("output:state on;outp?") == "1"
    assert errors(bop) == []


def test_bop_refuses_output_in_voltage_mode(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 0)
    assert bop.handle("OUTP ON") is None
    assert errors(bop) == ['-221,"Settings conflict"']
    assert bench.output_on() == (False, False, False)


@pytest.mark.parametrize(
    ("line", "entry"),
    [
        ("CURR 1.5", '-222,"Data out of range"'),  # beyond the coil's 1 A
        ("VOLT 25", '-222,"Data out of range"'),  # beyond the 20 V rating
        ("CURR abc", '-104,"Data type error"'),
        ("CURR nan", '-104,"Data type error"'),
        ("CURR", '-109,"Missing parameter"'),
        ("CURR 1,2", '-108,"Parameter not allowed"'),
        ("OUTP MAYBE", '-224,"Illegal parameter value"'),
        ("FUNC:MODE RES", '-224,"Illegal parameter value"'),
        ("CURRENTS 0.1", '-113,"Undefined header"'),
        ("*IDN? 3", '-108,"Parameter not allowed"'),
    ],
)
def test_bop_errors(bench: VirtualBench, line: str, entry: str) -> None:
    bop = KepcoBopDevice(bench, 0)
    assert bop.handle(line) is None
    assert errors(bop) == [entry]
    assert bench.coil_setpoints_a()[0] == 0.0


def test_a_failed_query_answers_nothing_and_stops_the_line(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 0)
    assert bop.handle("CURR? 1; CURR 0.5") is None
    assert bench.coil_setpoints_a()[0] == 0.0
    assert errors(bop) == ['-108,"Parameter not allowed"']


def test_error_queue_overflows_to_350(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 0)
    for _ in range(ERROR_QUEUE_LENGTH + 4):
        bop.handle("BOGUS")
    entries = errors(bop)
    assert len(entries) == ERROR_QUEUE_LENGTH
    assert entries[-1] == '-350,"Queue overflow"'
    bop.handle("BOGUS")
    assert bop.handle("*CLS") is None and errors(bop) == []


def test_bop_reset(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 2)
    bop.handle("FUNC:MODE CURR;CURR 0.3;OUTP ON")
    bop.handle("*RST")
    assert bench.output_on() == (False, False, False)
    assert bench.coil_setpoints_a()[2] == 0.0
    assert bop.handle("FUNC:MODE?") == "VOLT"


def test_triaxis_channels_drive_their_axes(bench: VirtualBench) -> None:
    tri = TriaxisDevice(bench)
    for n, current in ((1, 0.1), (2, -0.2), (3, 0.3)):
        tri.handle(f"SOUR{n}:FUNC:MODE CURR;SOUR{n}:VOLT 5;SOUR{n}:CURR {current};OUTP{n} ON")
    assert errors(tri) == []
    assert list(bench.coil_setpoints_a()) == [0.1, -0.2, 0.3]
    assert bench.output_on() == (True, True, True)
    assert tri.handle("SOUR2:CURR?") == "-2.00000E-01"
    assert tri.handle("OUTP3?") == "1"
    assert tri.handle("OUTP3 OFF;OUTP3?") == "0"


@pytest.mark.parametrize(
    ("line", "entry"),
    [
        ("SOUR:CURR 0.1", '-114,"Header suffix out of range"'),  # no default channel
        ("SOUR4:CURR 0.1", '-114,"Header suffix out of range"'),
        ("MEAS0:CURR?", '-114,"Header suffix out of range"'),
        ("CURR 0.1", '-113,"Undefined header"'),  # the Kepco form is not tri-axis syntax
        ("MEAS2:CURR 0.1", '-113,"Undefined header"'),
    ],
)
def test_triaxis_errors(bench: VirtualBench, line: str, entry: str) -> None:
    tri = TriaxisDevice(bench)
    assert tri.handle(line) is None
    assert errors(tri) == [entry]
    assert list(bench.coil_setpoints_a()) == [0.0, 0.0, 0.0]


def test_slow_slew_follows_bench_time(bench: VirtualBench) -> None:
    bop = KepcoBopDevice(bench, 0)
    bop.set_slew_limit(0.1)
    bop.handle("FUNC:MODE CURR;CURR 0.5")
    assert bench.coil_setpoints_a()[0] == 0.0
    bench.clock.sleep(2.0)
    bop.tick()
    assert bench.coil_setpoints_a()[0] == pytest.approx(0.2, abs=1e-12)  # 0.1 A/s x 2 s
    assert bop.handle("CURR?") == "5.00000E-01"  # the setpoint is what was commanded
    bop.set_slew_limit(None)
    assert bench.coil_setpoints_a()[0] == 0.5


def test_turntable_commands(bench: VirtualBench) -> None:
    stage = TurntableDevice(bench)
    assert stage.handle("POS?") == "0.000 coil upright IDLE"
    assert stage.handle("SITE earth") == "OK"
    assert stage.handle("MOUNT flipped-x") == "OK"
    assert stage.handle("ROT -30") == "OK"
    assert stage.handle("POS?") == "330.000 earth flipped-x IDLE"
    assert bench.orientation() == (330.0, "earth", "flipped-x")


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        ("SPIN 3", "ERR 1 unknown command 'SPIN'"),
        ("ROT", "ERR 2 bad argument '': give degrees"),
        ("ROT inf", "ERR 2 bad argument 'inf': give degrees"),
        ("SITE moon", "ERR 2 bad argument 'moon': coil or earth"),
        ("MOUNT sideways", "ERR 2 bad argument 'sideways': upright, flipped-x or side-x"),
    ],
)
def test_turntable_errors(bench: VirtualBench, line: str, reply: str) -> None:
    assert TurntableDevice(bench).handle(line) == reply
    assert bench.orientation() == (0.0, "coil", "upright")


def test_turntable_motion_in_bench_time(bench: VirtualBench) -> None:
    stage = TurntableDevice(bench, speed_deg_per_s=10.0)
    assert stage.handle("ROT 40") == "OK"
    bench.clock.sleep(1.0)
    assert stage.handle("POS?") == "10.000 coil upright MOVING"
    assert stage.handle("MOUNT flipped-x").startswith("ERR 3 busy")
    bench.clock.sleep(3.0)
    assert stage.handle("POS?") == "40.000 coil upright IDLE"


def test_unknown_fault_name_is_refused(bench: VirtualBench) -> None:
    server = LineServer(TurntableDevice(bench), bench, fault_names=())
    with pytest.raises(ConfigError, match="coil-garbage"):
        server.trigger("coil-garbage")


@pytest.mark.parametrize("listen", ["5025", "host:", ":5025", "127.0.0.1:70000", "a:b"])
def test_parse_listen_rejects_bad_addresses(listen: str) -> None:
    with pytest.raises(ConfigError, match="HOST:PORT"):
        parse_listen(listen)


def test_parse_listen() -> None:
    assert parse_listen("pty") is None
    assert parse_listen("127.0.0.1:5025") == ("127.0.0.1", 5025)
