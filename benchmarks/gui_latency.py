"""Event-loop latency of the desktop app during a full simulated calibration with live charts.

A probe timer asks to fire every ``--probe-ms``; how late each firing is, is how long the GUI
thread was busy (or starved) when it should have answered. The calibration runs on the
simulated bench (as fast as the CPU allows unless ``--speed``) with the Live tab in front, so
the strip charts redraw at 30 Hz from the ring buffers the whole time. Prints the lateness
percentiles and the maximum; the target is a maximum below 50 ms.

    .venv/bin/python benchmarks/gui_latency.py [--speed X] [--procedure FILE.toml]

Runs offscreen unless a display is available and ``--show`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

TARGET_MS = 50.0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; return 0 (a benchmark does not fail)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speed", type=float, default=None, help="simulated bench speed (default: inf)")
    p.add_argument("--procedure", default=None, help="procedure TOML (default: the defaults)")
    p.add_argument("--probe-ms", type=float, default=5.0, help="probe timer interval")
    p.add_argument("--show", action="store_true", help="use the real display if there is one")
    args = p.parse_args(argv)
    if not args.show:
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

    import numpy as np
    from PySide6.QtCore import QElapsedTimer, QEventLoop, QSettings, Qt, QTimer
    from PySide6.QtWidgets import QApplication

    from app.gui.window import TABS, MainWindow
    from app.gui.workers import ConnectRequest
    from app.procedure.config import load_procedure

    app = QApplication.instance() or QApplication(sys.argv[:1])
    with tempfile.TemporaryDirectory() as tmp:
        settings = QSettings(str(Path(tmp) / "settings.ini"), QSettings.Format.IniFormat)
        window = MainWindow(settings=settings, data_dir=Path(tmp), unattended=True)
        window.resize(1280, 800)
        window.show()
        window.set_procedure(load_procedure(args.procedure))
        window.tabs.setCurrentIndex(TABS.index("live"))

        loop = QEventLoop()
        window.bench_connected.connect(lambda info: loop.quit())
        window.connect_bench(ConnectRequest("sim", None, args.speed))
        loop.exec()
        if window.bench_info is None:
            print("the simulated bench did not connect", file=sys.stderr)
            return 1

        # lateness per phase: "run" until the worker reports the end of the run, then
        # "results" while the window shows them (tables at once, plots one per turn)
        lateness_ms: dict[str, list[float]] = {"run": [], "results": []}
        phase = ["run"]
        clock = QElapsedTimer()
        clock.start()
        probe = QTimer()
        probe.setTimerType(Qt.TimerType.PreciseTimer)
        probe.setSingleShot(True)
        due = [0.0]

        def fire() -> None:
            now = clock.nsecsElapsed() / 1e6
            lateness_ms[phase[0]].append(max(0.0, now - due[0]))
            due[0] = clock.nsecsElapsed() / 1e6 + args.probe_ms
            probe.start(round(args.probe_ms))

        probe.timeout.connect(fire)
        outcome: list[object] = []
        done = QEventLoop()
        window.worker.run_finished.connect(lambda o: phase.__setitem__(0, "results"))
        window.results_view.plots_done.connect(lambda: QTimer.singleShot(500, done.quit))

        def finished(o: object) -> None:
            outcome.append(o)
            if getattr(o, "calibration", None) is None:  # failed or aborted: no results to draw
                QTimer.singleShot(500, done.quit)

        window.run_finished.connect(finished)
        frames0, samples0 = window.live_view.frames, window.streams.received
        wall0 = time.perf_counter()
        due[0] = clock.nsecsElapsed() / 1e6 + args.probe_ms
        probe.start(round(args.probe_ms))
        window.start_run()
        done.exec()
        probe.stop()
        wall = time.perf_counter() - wall0
        frames = window.live_view.frames - frames0
        samples = window.streams.received - samples0

        window.close()
        closing = QEventLoop()
        window.shutdown_complete.connect(closing.quit)
        if not window.closed:
            closing.exec()

    status = getattr(outcome[0], "status", "?") if outcome else "?"
    if outcome and getattr(outcome[0], "error", None):
        print(f"the run did not complete: {outcome[0].error}")  # type: ignore[attr-defined]
    speed = "as fast as possible" if args.speed is None else f"{args.speed:g}x"
    print(f"full simulated calibration ({speed}): {status}, {wall:.1f} s of wall time")
    print(f"live charts: {frames} redraws ({frames / wall:.1f} per second), {samples} samples")
    for name, values in lateness_ms.items():
        late = np.asarray(values)
        if late.size == 0:
            continue
        what = "during the run" if name == "run" else "while the results are drawn"
        print(f"event-loop lateness of a {args.probe_ms:g} ms timer {what} ({late.size} firings):")
        print("  " + "  ".join(f"p{q:g} {np.percentile(late, q):.1f} ms" for q in (50, 90, 99)))
        verdict = "met" if late.max() < TARGET_MS else "NOT met"
        print(f"  max {late.max():.1f} ms (target < {TARGET_MS:g} ms: {verdict})")
    del app
    return 0


if __name__ == "__main__":
    sys.exit(main())
