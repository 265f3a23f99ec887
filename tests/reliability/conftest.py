"""The reliability suite: faults injected into the real drivers, hostile files, safety limits.

Every test here is marked ``reliability``, so the suite also runs on its own:
``pytest -m reliability`` (or ``pytest tests/reliability``). ``benchmarks/faults.py`` runs
every fault scenario of ``harness`` and writes docs/reliability.md.
"""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.reliability)
