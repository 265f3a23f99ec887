"""Shared pytest options: hardware tests are opt-in with ``--hardware BENCH_FILE``."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--hardware",
        metavar="BENCH_FILE",
        default=None,
        help="run the tests marked 'hardware' against the bench described by BENCH_FILE",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="hardware test: run with --hardware BENCH_FILE")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
