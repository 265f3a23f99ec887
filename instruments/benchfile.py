"""The bench file: which drivers the bench uses and how to reach them (TOML, SI units).

```toml
[daq]
driver = "nidaqmx"            # or "sim"
device = "Dev1"
channels = ["ai0", "ai1", "ai2"]
range_v = "auto"
rate_hz = 1000.0
grpc = "127.0.0.1:31763"      # optional: an NI gRPC Device Server
[coil]
driver = "kepco-bop"          # or "triaxis-scpi", "sim"
links = ["socket://127.0.0.1:5025", "socket://127.0.0.1:5026", "socket://127.0.0.1:5027"]
constant_t_per_a = [1e-4, 1e-4, 1e-4]   # from the coil's certificate
max_current_a = 1.0
[turntable]
driver = "manual"             # or "sim", or "bench" with link = "socket://127.0.0.1:5030"
```

The coil constants here are what the operator knows (the certificate); on the simulated bench the
scenario holds the truth, which may differ, exactly as a real coil differs from its certificate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from instruments.errors import ConfigError
from instruments.tomlconfig import build, read_toml, to_plain

# The safety ceiling no file can raise: a bench file may lower these, never exceed them.
HARD_MAX_CURRENT_A = 10.0
HARD_MAX_SLEW_A_PER_S = 10.0


@dataclass(frozen=True)
class DaqSection:
    driver: Literal["nidaqmx", "sim"] = "sim"
    device: str = "Dev1"
    channels: tuple[str, str, str] = ("ai0", "ai1", "ai2")
    range_v: float | Literal["auto"] = "auto"
    rate_hz: float = 1000.0
    terminal: Literal["differential", "rse", "nrse", "pseudodifferential"] = "differential"
    grpc: str | None = None
    ao_channels: tuple[str, str, str] | None = None
    ao_v_per_a: float = 1.0
    block_s: float = 0.1

    def validate(self) -> None:
        if not 0 < self.rate_hz <= 2.5e6:
            raise ConfigError(f"rate_hz = {self.rate_hz} must be in (0, 2.5e6] samples/s.")
        if self.range_v != "auto" and not 0 < float(self.range_v) <= 10.0:
            raise ConfigError(f'range_v = {self.range_v} must be in (0, 10] V or "auto".')
        if not 0.001 <= self.block_s <= 5.0:
            raise ConfigError(f"block_s = {self.block_s} must be between 0.001 and 5 s.")
        if self.driver == "nidaqmx" and not self.device:
            raise ConfigError('device must name the NI device, for example "Dev1".')
        if not self.ao_v_per_a > 0:
            raise ConfigError(f"ao_v_per_a = {self.ao_v_per_a} must be positive.")


@dataclass(frozen=True)
class CoilSection:
    driver: Literal["kepco-bop", "triaxis-scpi", "sim"] = "sim"
    links: tuple[str, ...] = ()
    constant_t_per_a: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    max_current_a: float = 1.0
    max_slew_a_per_s: float = 2.0
    readback_tolerance_a: float = 2e-3
    baudrate: int = 9600
    timeout_s: float = 1.0

    def validate(self) -> None:
        if not 0 < self.max_current_a <= HARD_MAX_CURRENT_A:
            raise ConfigError(
                f"max_current_a = {self.max_current_a} must be in (0, {HARD_MAX_CURRENT_A}] A."
            )
        if not 0 < self.max_slew_a_per_s <= HARD_MAX_SLEW_A_PER_S:
            raise ConfigError(
                f"max_slew_a_per_s = {self.max_slew_a_per_s} must be in "
                f"(0, {HARD_MAX_SLEW_A_PER_S}] A/s."
            )
        for i, k in enumerate(self.constant_t_per_a):
            if not 1e-7 <= k <= 1e-1:
                raise ConfigError(
                    f"constant_t_per_a[{i}] = {k} T/A is implausible for a Helmholtz coil "
                    "(expected 1e-7 to 1e-1); copy it from the coil's certificate."
                )
        need = {"kepco-bop": 3, "triaxis-scpi": 1, "sim": 0}[self.driver]
        if len(self.links) != need:
            raise ConfigError(
                f"driver {self.driver!r} needs {need} link(s) in links, not {len(self.links)} "
                "(a serial port such as /dev/ttyUSB0 or COM3, or socket://HOST:PORT)."
            )
        if not self.readback_tolerance_a > 0:
            raise ConfigError(f"readback_tolerance_a = {self.readback_tolerance_a} must be > 0.")
        if not 0 < self.timeout_s <= 60:
            raise ConfigError(f"timeout_s = {self.timeout_s} must be in (0, 60] s.")


@dataclass(frozen=True)
class TurntableSection:
    driver: Literal["manual", "sim", "bench"] = "sim"
    link: str | None = None

    def validate(self) -> None:
        if self.driver == "bench" and not self.link:
            raise ConfigError('driver "bench" needs link = "socket://HOST:PORT" or a port.')


@dataclass(frozen=True)
class BenchConfig:
    """A whole bench: DAQ, coil supply and turntable."""

    daq: DaqSection = field(default_factory=DaqSection)
    coil: CoilSection = field(default_factory=CoilSection)
    turntable: TurntableSection = field(default_factory=TurntableSection)
    name: str = "bench"
    time_scale: float = 1.0  # 1 for real hardware; X for an emulated bench run at X times real time

    def validate(self) -> None:
        if not 0 < self.time_scale <= 1000:
            raise ConfigError(
                f"time_scale = {self.time_scale} must be in (0, 1000]; use 1 for real hardware."
            )
        if self.time_scale != 1:
            links = [*self.coil.links, *([self.turntable.link] if self.turntable.link else [])]
            remote = [u for u in links if not _is_loopback(u)]
            if self.daq.grpc and not _is_loopback("socket://" + self.daq.grpc):
                remote.append(self.daq.grpc)
            if self.daq.driver == "nidaqmx" and not self.daq.grpc:
                remote.append(f"local NI device {self.daq.device}")
            if remote:
                raise ConfigError(
                    f"time_scale = {self.time_scale} speeds up the drivers' clocks, which is for "
                    f"an emulated bench on this machine only, but {remote[0]} is real hardware: "
                    "set time_scale = 1 (it would otherwise slew the coils faster than allowed)."
                )

    @property
    def simulated(self) -> bool:
        """True when every instrument is the in-process virtual bench."""
        return self.daq.driver == "sim" and self.coil.driver == "sim"

    def to_dict(self) -> dict[str, object]:
        """Return the configuration as plain data (for sessions and reports)."""
        return to_plain(self)  # type: ignore[no-any-return]


SIM_BENCH = BenchConfig(name="simulated bench")


def _is_loopback(url: str) -> bool:
    """True for socket://127.x.x.x:PORT, socket://localhost:PORT and pseudo-terminals."""
    if url.startswith("/dev/pts/"):
        return True
    host = url.removeprefix("socket://").rpartition(":")[0]
    return url.startswith("socket://") and (host.startswith("127.") or host == "localhost")


def parse_bench(data: dict[str, object], source: str = "bench file") -> BenchConfig:
    """Validate a parsed bench table; errors name the key."""
    try:
        return build(BenchConfig, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_bench(path: str | Path) -> BenchConfig:
    """Load and validate a bench TOML file."""
    return parse_bench(read_toml(path, "bench"), str(path))
