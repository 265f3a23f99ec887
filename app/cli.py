"""The ``fluxcal`` command line."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``fluxcal`` and its subcommands."""
    parser = argparse.ArgumentParser(
        prog="fluxcal",
        description="Calibrate tri-axis fluxgate magnetometers on a lab bench.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``fluxcal`` and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        print(
            "fluxcal: the desktop app is not built yet; it will open here on the simulated bench."
        )
        return 0
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
