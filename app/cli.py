"""The ``fluxcal`` command line.

Exit codes: 0 success; 2 bad usage or bad input file; 3 instrument fault; 4 a quality gate
failed. Errors go to stderr in plain sentences; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

from calibration.errors import CalibrationError
from instruments.errors import ConfigError, InstrumentError, OperatorAbort

EXIT_OK, EXIT_USAGE, EXIT_INSTRUMENT, EXIT_GATE = 0, 2, 3, 4
EXIT_ABORTED = 130
EXIT_INTERNAL = 1


class UsageError(Exception):
    """Bad arguments that argparse cannot see (exit code 2)."""


def _add_bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--bench",
        default="sim",
        metavar="sim|BENCH.toml",
        help="the simulated bench (default) or a bench file naming the drivers and their links",
    )
    p.add_argument("--scenario", metavar="FILE.toml", help="the virtual bench's scenario")
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="X",
        help="simulated bench only: X times real time (default: as fast as the CPU allows)",
    )


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``fluxcal`` and its subcommands."""
    parser = argparse.ArgumentParser(
        prog="fluxcal",
        description="Calibrate tri-axis fluxgate magnetometers on a lab bench.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("calibrate", help="run the calibration and write its results")
    _add_bench_args(p)
    p.add_argument("--procedure", metavar="FILE.toml", help="steps and their parameters")
    p.add_argument(
        "--steps",
        metavar="reference,sweep,noise,azimuth",
        help="comma-separated subset of the steps to run (connect always runs)",
    )
    p.add_argument(
        "--method",
        choices=("auto", "paper", "reversal", "lsq", "coil-separation", "scalar", "ellipsoid"),
        default=None,
        help="the solver of A (and the steps it needs); default: the procedure's, auto",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    p.add_argument(
        "--resume",
        metavar="SESSION.h5",
        help="finish an interrupted run: keep its completed steps (its procedure too) and "
        "measure the rest; --out must be a new folder",
    )

    p = sub.add_parser("analyze", help="recompute the results from a session or CSV files")
    p.add_argument("session", nargs="?", metavar="SESSION.h5")
    p.add_argument("--reference-csv", metavar="F")
    p.add_argument("--sweep-csv", metavar="F")
    p.add_argument("--noise-csv", metavar="F")
    p.add_argument("--azimuth-csv", metavar="F")
    p.add_argument("--procedure", metavar="FILE.toml", help="gates and parameters for CSV input")
    p.add_argument("--out", required=True, metavar="DIR")

    p = sub.add_parser("export", help="export a calibration.json for firmware")
    p.add_argument("calibration", metavar="calibration.json")
    p.add_argument("--format", required=True, choices=("c", "json", "csv"))
    p.add_argument("--fixed-point", choices=("q15", "q31"), default=None)
    p.add_argument("--out", required=True, metavar="FILE")

    p = sub.add_parser("monitor", help="print the live field, |B| and heading")
    _add_bench_args(p)
    p.add_argument("--calibration", metavar="calibration.json")
    p.add_argument("--seconds", type=float, default=10.0, metavar="N")
    p.add_argument("--rate", type=float, default=2.0, metavar="HZ", help="lines per second")

    p = sub.add_parser("bench", help="serve the virtual bench over the real instrument protocols")
    p.add_argument("--scenario", metavar="FILE")
    p.add_argument("--coil", choices=("kepco-bop", "triaxis-scpi"), default="kepco-bop")
    p.add_argument("--coil-listen", default="127.0.0.1:0", metavar="HOST:PORT|pty")
    p.add_argument("--daq-listen", default="127.0.0.1:0", metavar="HOST:PORT")
    p.add_argument("--turntable-listen", default="127.0.0.1:0", metavar="HOST:PORT|pty")
    p.add_argument("--speed", type=float, default=1.0, metavar="X")
    p.add_argument("--state-file", metavar="F")
    p.add_argument("--write-bench-file", metavar="F")
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[@SECONDS][:DURATION]",
        help="inject a fault SECONDS of bench time after the first client connects",
    )

    p = sub.add_parser("gui", help="open the desktop app")
    _add_bench_args(p)
    p.add_argument("--autorun", action="store_true", help="start the default calibration")
    p.add_argument("--screenshots", metavar="DIR", help="save a PNG of each main view")
    p.add_argument("--exit-when-done", action="store_true")
    p.add_argument("--out", metavar="DIR", help="where the run's files go")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``fluxcal`` and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.command is None:
        args = parser.parse_args(["gui", "--bench", "sim"])
    commands: dict[str, Callable[[argparse.Namespace], int]] = {
        "calibrate": _calibrate,
        "analyze": _analyze,
        "export": _export,
        "monitor": _monitor,
        "bench": _bench,
        "gui": _gui,
    }
    try:
        return commands[args.command](args)
    except KeyboardInterrupt:
        print("fluxcal: interrupted; the coils were ramped to zero.", file=sys.stderr)
        return EXIT_ABORTED
    except (UsageError, ConfigError, CalibrationError) as exc:
        return _fail(args, exc, EXIT_USAGE)
    except OperatorAbort as exc:
        return _fail(args, exc, EXIT_ABORTED)
    except InstrumentError as exc:
        return _fail(args, exc, EXIT_INSTRUMENT)
    except OSError as exc:
        # a file that cannot be read or written (disk full, no permission, not a file)
        return _fail(args, exc, EXIT_USAGE, _describe_os_error(exc))
    except Exception as exc:  # noqa: BLE001 - a plain sentence, never a traceback (unless --debug)
        return _fail(
            args,
            exc,
            EXIT_INTERNAL,
            f"an internal error stopped fluxcal ({type(exc).__name__}: {exc}); the coils were "
            "ramped to zero. Run again with --debug and report the traceback.",
        )


def _describe_os_error(exc: OSError) -> str:
    where = f" {exc.filename}" if exc.filename else ""
    return (
        f"cannot use{where}: {exc.strerror or exc}. Check the path, its permissions and the "
        "free space on its disk."
    )


_CONTROL = {c: f"\\x{c:02x}" for c in [*range(0x20), *range(0x7F, 0xA0)] if c != 0x0A}


def _fail(
    args: argparse.Namespace, exc: BaseException, code: int, message: str | None = None
) -> int:
    if args.debug:
        traceback.print_exception(exc)
    # A message may quote text from a file: never let it drive the terminal (escape codes).
    text = (str(exc) if message is None else message).translate(_CONTROL)
    print(f"fluxcal {args.command}: {text}", file=sys.stderr)
    return code


def _calibrate(args: argparse.Namespace) -> int:
    from app.runner import calibrate

    return calibrate(
        bench=args.bench,
        scenario=args.scenario,
        procedure=args.procedure,
        steps=args.steps,
        method=args.method,
        out=Path(args.out),
        speed=args.speed,
        quiet=args.quiet,
        resume=args.resume,
    )


def _analyze(args: argparse.Namespace) -> int:
    from app.runner import analyze

    csvs = {
        "reference": args.reference_csv,
        "sweep": args.sweep_csv,
        "noise": args.noise_csv,
        "azimuth": args.azimuth_csv,
    }
    if args.session and any(csvs.values()):
        raise UsageError("give either SESSION.h5 or CSV files, not both.")
    if not args.session and not csvs["reference"]:
        raise UsageError("give SESSION.h5, or at least --reference-csv F.")
    return analyze(args.session, csvs, args.procedure, Path(args.out))


def _export(args: argparse.Namespace) -> int:
    from app.runner import export

    return export(Path(args.calibration), args.format, args.fixed_point, Path(args.out))


def _monitor(args: argparse.Namespace) -> int:
    from app.runner import monitor

    return monitor(args.bench, args.scenario, args.speed, args.calibration, args.seconds, args.rate)


def _bench(args: argparse.Namespace) -> int:
    from instruments.emulators.bench_process import run_bench_process

    return run_bench_process(args)


def _gui(args: argparse.Namespace) -> int:
    from app.gui.main import run_gui

    return run_gui(args)


if __name__ == "__main__":
    sys.exit(main())
