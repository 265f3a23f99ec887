"""Scenario builders shared by the virtual bench's tests."""

from __future__ import annotations

import dataclasses
from typing import Any

from instruments.sim import Scenario


def scenario_with(base: Scenario | None = None, **sections: dict[str, Any]) -> Scenario:
    """Return ``base`` (default: the paper's) with keys replaced, e.g. ``daq={"bits": 0}``."""
    sc = Scenario() if base is None else base
    changes: dict[str, Any] = {}
    for name, keys in sections.items():
        if name == "seed":
            changes["seed"] = keys
            continue
        changes[name] = dataclasses.replace(getattr(sc, name), **keys)
    out = dataclasses.replace(sc, **changes)
    # Run the same validation a file would get.
    return Scenario.from_dict(out.to_dict(), "test")


def noiseless(base: Scenario | None = None, **sections: dict[str, Any]) -> Scenario:
    """Return a scenario with every noise source and the quantization switched off."""
    sensor = {"noise_t_per_rthz": (0.0, 0.0, 0.0), **sections.pop("sensor", {})}
    daq = {"bits": 0, "input_noise_v": 0.0, **sections.pop("daq", {})}
    return scenario_with(base, sensor=sensor, daq=daq, **sections)
