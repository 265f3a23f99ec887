"""Live throughput of the desktop app: DAQ blocks to calibrated field to pixels, at the DAQ's limit.

The whole live path of the app runs as a person uses it: the main window with the Live tab in
front (offscreen unless ``--show``), its bench worker on its own thread reading the virtual
DAQ's blocks, the GUI thread appending them to the ring buffers through ``LiveStreams`` /
``LiveField`` (``B = A (V - o)``, |B|) and the Live view redrawing its seven strip charts from
its own timer. The virtual bench is paced at real time (``SimClock`` speed 1), so its DAQ
produces samples at the real rate; each aggregate rate (three channels) runs for ``--seconds``
of wall time after a warm-up.

Per rate it reports:

- lost: samples the DAQ lost (its ``lost_samples``, overflow of its buffer) plus samples read
  from the DAQ that never reached the ring buffers (counted by a thin counting wrapper around
  the DAQ driver, against ``LiveStreams.received`` after the bench is closed and flushed);
- fps: frames drawn per wall second, a frame being a redraw with new samples that was painted;
- latency, block to pixels: for every block, the wall time at which the first paint of a frame
  holding the block's last sample had finished (a zero-delay timer posted from that paint
  event, so the whole window repaint is included), minus the wall time of the block's last
  sample on the bench clock (the bench clock runs at 1 x wall time; its offset is read once).
  A block exists only when its last sample was taken, so this is the delay the app adds;
  the block's first sample is older by one block length (``MONITOR_BLOCK_S`` in the worker);
- CPU: process CPU time over wall time (100 % = one core), and split by thread: the GUI thread,
  the bench thread, and of the bench thread the part spent inside ``Daq.read``, which on the
  virtual bench is the simulator computing its samples (a real DAQ's driver costs far less);
  The worst block is split into: until ``read`` returned, until the GUI thread had appended
  it, and until its frame was painted;
- GUI stall: the largest lateness of a ``--probe-ms`` single-shot timer on the GUI thread,
  split by the thread's schedstat into time on a CPU (the app's own work) and time runnable
  but waiting for a core (other threads or processes held both cores);
- behind: how far the newest sample in the ring buffer lags the bench clock at the end (a
  pipeline that does not keep up grows this even while the DAQ's 5 s buffer hides losses).

A rate is *sustained* when nothing was lost and the pipeline kept up (behind < 0.25 s).
Targets (issue 7): 250 kS/s sustained, >= 30 fps, latency < 50 ms (maximum over the blocks),
GUI thread never blocked > 50 ms.

    .venv/bin/python benchmarks/live_throughput.py [--rates 3000,30000,100000,250000]
        [--seconds 5] [--span 60] [--calibration calibration.json] [--json]
        [--profile out.prof] [--screenshots DIR]

Without ``--calibration`` it first runs ``fluxcal calibrate --bench sim`` with the quick
procedure into a temporary folder and monitors with that calibration. docs/performance.md
has the figures of this machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RATES = (3_000.0, 30_000.0, 100_000.0, 250_000.0)
TARGET_RATE = 250_000.0
TARGET_FPS = 30.0
TARGET_LATENCY_MS = 50.0
TARGET_STALL_MS = 50.0
KEEPS_UP_S = 0.25
CHANNELS = 3


@dataclass
class RateResult:
    """The figures measured at one aggregate rate."""

    aggregate_samples_per_s: float
    per_channel_hz: float
    seconds: float
    samples_read: int
    daq_lost_samples: int
    pipeline_dropped_samples: int
    dropped_samples: int
    fps: float
    paints_per_s: float
    latency_ms_p50: float
    latency_ms_p95: float
    latency_ms_max: float
    latency_worst_read_ms: float
    latency_worst_to_gui_ms: float
    latency_worst_to_pixels_ms: float
    blocks_measured: int
    blocks_not_drawn: int
    gui_stall_ms_max: float
    gui_stall_worst_on_cpu_ms: float
    gui_stall_worst_waiting_for_core_ms: float
    gui_waiting_for_core_percent: float
    gui_stall_ms_p99: float
    cpu_percent: float
    cpu_gui_percent: float
    cpu_bench_percent: float
    cpu_simulator_percent: float
    behind_ms: float
    sustained: bool
    targets_met: bool


class CountingDaq:
    """Wrap a Daq: delegate everything, and record each block ``read`` returns.

    ``blocks`` holds (last-sample time on the DAQ clock s, wall time the read returned s, n);
    ``read_cpu_s`` the CPU time of the reading thread spent inside ``read``.
    """

    def __init__(self, daq: Any) -> None:
        self._daq = daq
        self._lock = threading.Lock()
        self.blocks: list[tuple[float, float, int]] = []
        self.read_cpu_s = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._daq, name)

    def read(self, n: int | None = None, timeout_s: float = 10.0) -> Any:
        """Read from the wrapped DAQ and record the block."""
        c0 = time.thread_time()
        try:
            block = self._daq.read(n, timeout_s)
        finally:
            spent = time.thread_time() - c0
            with self._lock:
                self.read_cpu_s += spent
        last = block.t0_s + (block.n - 1) / block.rate_hz
        with self._lock:
            self.blocks.append((last, time.monotonic(), block.n))
        return block

    def snapshot(self) -> tuple[list[tuple[float, float, int]], float]:
        """Return a copy of the blocks so far and the read CPU seconds."""
        with self._lock:
            return list(self.blocks), self.read_cpu_s


def thread_cpu_s() -> dict[str, float]:
    """Return CPU seconds (user + system) per thread of this process, keyed 'name/tid'."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            comm = (task / "comm").read_text().strip()
            stat = (task / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        out[f"{comm}/{task.name}"] = (int(fields[11]) + int(fields[12])) / tick
    return out


def write_bench_files(folder: Path, per_channel_hz: float) -> tuple[Path, Path]:
    """Write a simulated bench file and a scenario that both sample at ``per_channel_hz``."""
    scenario = folder / f"scenario-{per_channel_hz:.0f}.toml"
    scenario.write_text(f"[daq]\nrate_hz = {per_channel_hz!r}\n")
    bench = folder / f"bench-{per_channel_hz:.0f}.toml"
    bench.write_text(
        f'name = "simulated bench, {per_channel_hz:.0f} Hz per channel"\n'
        f'[daq]\ndriver = "sim"\nrate_hz = {per_channel_hz!r}\n'
        '[coil]\ndriver = "sim"\n[turntable]\ndriver = "sim"\n'
    )
    return bench, scenario


def make_calibration(folder: Path) -> Path:
    """Run the quick calibration on the simulated bench; return its calibration.json."""
    out = folder / "calibration-run"
    cmd = [
        sys.executable,
        "-m",
        "app.cli",
        "calibrate",
        "--bench",
        "sim",
        "--procedure",
        str(ROOT / "resources" / "procedures" / "quick.toml"),
        "--out",
        str(out),
    ]
    subprocess.run(cmd, cwd=ROOT, check=False, capture_output=True)
    path = out / "calibration.json"
    if not path.is_file():
        raise SystemExit(f"the quick calibration wrote no {path}; run it by hand: {' '.join(cmd)}")
    return path


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print its table (and JSON with --json); return 0."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--rates",
        default=",".join(f"{r:g}" for r in DEFAULT_RATES),
        help="aggregate sample rates to run, samples/s over the three channels, comma-separated",
    )
    p.add_argument("--seconds", type=float, default=5.0, help="wall seconds measured per rate")
    p.add_argument(
        "--warmup",
        type=float,
        default=None,
        help="wall seconds before measuring (default: the visible window + 1 s, so it is full)",
    )
    p.add_argument(
        "--span", type=float, default=None, help="the Live view's window, s (default: its own)"
    )
    p.add_argument("--calibration", default=None, help="calibration.json to monitor with")
    p.add_argument("--probe-ms", type=float, default=5.0, help="GUI-thread probe timer interval")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--profile", default=None, help="write a cProfile of the GUI thread here")
    p.add_argument("--screenshots", default=None, help="save a PNG of the window per rate here")
    p.add_argument("--show", action="store_true", help="use the real display if there is one")
    args = p.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    if not args.show:
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    sys.path.insert(0, str(ROOT))

    import numpy as np
    from PySide6.QtCore import (
        QElapsedTimer,
        QEvent,
        QEventLoop,
        QObject,
        QSettings,
        Qt,
        QTimer,
        Slot,
    )
    from PySide6.QtWidgets import QApplication

    import app.gui.workers as workers
    from app.gui.live_view import REDRAW_HZ
    from app.gui.window import TABS, MainWindow
    from app.gui.workers import MONITOR_BLOCK_S, ConnectRequest

    qapp = QApplication.instance() or QApplication(sys.argv[:1])
    results: list[RateResult] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cal_path = Path(args.calibration) if args.calibration else make_calibration(tmp)

        # count every block the worker reads: wrap the DAQ of each bench the worker opens
        wrapped: list[CountingDaq] = []
        real_open_bench = workers.open_bench

        def counting_open_bench(*a: Any, **kw: Any) -> Any:
            bench = real_open_bench(*a, **kw)
            bench.daq = CountingDaq(bench.daq)
            wrapped.append(bench.daq)
            return bench

        workers.open_bench = counting_open_bench  # type: ignore[assignment]

        settings = QSettings(str(tmp / "settings.ini"), QSettings.Format.IniFormat)
        window = MainWindow(settings=settings, data_dir=tmp, unattended=True)
        window.resize(1280, 800)
        window.show()
        window.tabs.setCurrentIndex(TABS.index("live"))
        view = window.live_view
        if args.span is not None:
            index = view.span.findData(args.span)
            if index < 0:
                choices = ", ".join(f"{view.span.itemData(i):g}" for i in range(view.span.count()))
                print(f"--span {args.span:g}: the Live view offers {choices} s", file=sys.stderr)
                return 2
            view.span.setCurrentIndex(index)

        def spin(seconds: float, until: Any = None) -> bool:
            """Run the event loop for ``seconds`` or until ``until()`` is true."""
            deadline = time.monotonic() + seconds
            loop = QEventLoop()
            while time.monotonic() < deadline:
                if until is not None and until():
                    return True
                QTimer.singleShot(10 if until is not None else 50, loop.quit)
                loop.exec()
            return until() if until is not None else True

        window.load_calibration(cal_path)
        if not spin(10.0, lambda: window.streams.live.calibrated):
            print(f"could not load the calibration {cal_path}", file=sys.stderr)
            return 1

        # frames: after each redraw with new samples, note the newest sample it holds; when
        # the charts are next painted, the frame is on the pixels once that event is done
        frames: list[tuple[float, float]] = []  # (newest sample drawn, bench s; wall s)
        pending: list[float] = []
        paint_posted = [False]
        last_frames = [view.frames]
        paints = [0]

        def after_redraw() -> None:
            if view.frames != last_frames[0]:
                last_frames[0] = view.frames
                pending[:] = [window.streams.raw.latest_time()]

        def frame_done() -> None:
            paint_posted[0] = False
            if pending:
                frames.append((pending[0], time.monotonic()))
                pending.clear()

        class PaintWatch(QObject):
            def eventFilter(self, obj: QObject, event: QEvent) -> bool:
                if event.type() == QEvent.Type.Paint:
                    paints[0] += 1
                    if pending and not paint_posted[0]:
                        paint_posted[0] = True
                        QTimer.singleShot(0, frame_done)
                return False

        # when each chunk of samples had been appended on the GUI thread: a slot connected
        # after the window's own, queued like it, runs right after it
        arrivals: list[tuple[float, float]] = []  # (newest sample, bench s; wall s)

        class ArrivalWatch(QObject):
            @Slot(object, object, object)
            def got(self, t: Any, v: Any, b: Any) -> None:
                if len(t):
                    arrivals.append((float(t[-1]), time.monotonic()))

        arrival_watch = ArrivalWatch()
        window.worker.samples.connect(arrival_watch.got)

        watch = PaintWatch()
        for g in (view.raw_graphics, view.field_graphics):
            g.viewport().installEventFilter(watch)
        span_s = view.span_s
        view.timer.timeout.connect(after_redraw)  # connected after redraw: runs after it

        # GUI-thread stall probe; the kernel's schedstat of the GUI thread tells, for the
        # interval before each firing, how long the thread ran and how long it was runnable
        # but waited for a core (taken by another thread or process)
        lateness_ms: list[float] = []
        sched: list[tuple[float, float]] = []  # (on-CPU ms, waiting-for-a-core ms) per firing
        clock = QElapsedTimer()
        clock.start()
        probe = QTimer()
        probe.setTimerType(Qt.TimerType.PreciseTimer)
        probe.setSingleShot(True)
        due = [0.0]
        sched_fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        last_sched = [0.0, 0.0]

        def read_sched() -> tuple[float, float]:
            run_ns, wait_ns, _ = os.pread(sched_fd, 128, 0).split()
            return int(run_ns) / 1e6, int(wait_ns) / 1e6

        def fire() -> None:
            now = clock.nsecsElapsed() / 1e6
            run_ms, wait_ms = read_sched()
            lateness_ms.append(max(0.0, now - due[0]))
            sched.append((run_ms - last_sched[0], wait_ms - last_sched[1]))
            last_sched[:] = [run_ms, wait_ms]
            due[0] = clock.nsecsElapsed() / 1e6 + args.probe_ms
            probe.start(round(args.probe_ms))

        probe.timeout.connect(fire)

        profiler = None
        if args.profile:
            import cProfile

            profiler = cProfile.Profile()

        worst_blocks: list[str] = []
        infos: list[Any] = []  # what bench_connected said last
        window.bench_connected.connect(infos.append)
        for rate in rates:
            per_channel = rate / CHANNELS
            bench_path, scenario_path = write_bench_files(tmp, per_channel)
            infos.clear()
            window.connect_bench(ConnectRequest(str(bench_path), str(scenario_path), 1.0))
            ok = spin(30.0, lambda: bool(infos))
            if not ok or infos[0] is None or window.worker.bench is None:
                print(f"the simulated bench at {rate:g} S/s did not connect", file=sys.stderr)
                return 1
            daq = wrapped[-1]
            sim_clock = window.worker.bench.clock
            offset_s = min(time.monotonic() - sim_clock.now() for _ in range(5))
            spin(view.span_s + 1.0 if args.warmup is None else args.warmup)

            frames.clear()
            arrivals.clear()
            lateness_ms.clear()
            sched.clear()
            last_sched[:] = read_sched()
            paints0 = paints[0]
            cpu0 = time.process_time()
            threads0 = thread_cpu_s()
            _, read_cpu0 = daq.snapshot()
            wall0 = time.monotonic()
            due[0] = clock.nsecsElapsed() / 1e6 + args.probe_ms
            probe.start(round(args.probe_ms))
            if profiler is not None:
                profiler.enable()
            spin(args.seconds)
            if profiler is not None:
                profiler.disable()
            probe.stop()
            wall1 = time.monotonic()
            cpu1 = time.process_time()
            threads1 = thread_cpu_s()
            blocks, read_cpu1 = daq.snapshot()
            behind_s = sim_clock.now() - window.streams.raw.latest_time()
            paints_measured = paints[0] - paints0
            lateness = np.asarray(lateness_ms) if lateness_ms else np.zeros(1)
            worst = int(np.argmax(lateness))
            worst_run_ms, worst_wait_ms = sched[worst] if sched else (0.0, 0.0)
            spin(0.2)  # the frames of the last blocks read
            frames_all = list(frames)
            frames_measured = [f for f in frames_all if f[1] < wall1]
            if args.screenshots:
                Path(args.screenshots).mkdir(parents=True, exist_ok=True)
                window.grab().save(str(Path(args.screenshots) / f"live-{rate:.0f}.png"))

            # close the bench: the worker flushes what it read before it says so
            infos.clear()
            window.disconnect_bench()
            spin(30.0, lambda: bool(infos))
            spin(0.2)
            blocks_all, _ = daq.snapshot()
            read = sum(b[2] for b in blocks_all)
            received = window.streams.received
            lost = int(daq.lost_samples)

            wall = wall1 - wall0
            gui_cpu = sum(
                v - threads0.get(k, 0.0)
                for k, v in threads1.items()
                if k.endswith(f"/{os.getpid()}")
            )
            bench_cpu = sum(
                v - threads0.get(k, 0.0) for k, v in threads1.items() if "fluxcal-bench" in k
            )
            parts = _latencies_ms(blocks, list(arrivals), frames_all, offset_s, wall0, wall1)
            latencies = [p[0] for p in parts]
            drawn = np.asarray([x for x in latencies if math.isfinite(x)])
            if drawn.size == 0:
                drawn = np.asarray([math.inf])
            worst_parts = max(parts, key=lambda p: p[0]) if parts else (math.inf,) * 4
            fps = len(frames_measured) / wall
            dropped = lost + (read - received)
            sustained = dropped == 0 and behind_s < KEEPS_UP_S
            r = RateResult(
                aggregate_samples_per_s=rate,
                per_channel_hz=per_channel,
                seconds=wall,
                samples_read=read,
                daq_lost_samples=lost,
                pipeline_dropped_samples=read - received,
                dropped_samples=dropped,
                fps=fps,
                paints_per_s=paints_measured / wall,
                latency_ms_p50=float(np.percentile(drawn, 50)),
                latency_ms_p95=float(np.percentile(drawn, 95)),
                latency_ms_max=float(drawn.max()),
                latency_worst_read_ms=worst_parts[1],
                latency_worst_to_gui_ms=worst_parts[2],
                latency_worst_to_pixels_ms=worst_parts[3],
                blocks_measured=len(latencies),
                blocks_not_drawn=sum(1 for x in latencies if not math.isfinite(x)),
                gui_stall_ms_max=float(lateness.max()),
                gui_stall_worst_on_cpu_ms=worst_run_ms,
                gui_stall_worst_waiting_for_core_ms=worst_wait_ms,
                gui_waiting_for_core_percent=100.0 * sum(w for _, w in sched) / 1e3 / wall,
                gui_stall_ms_p99=float(np.percentile(lateness, 99)),
                cpu_percent=100.0 * (cpu1 - cpu0) / wall,
                cpu_gui_percent=100.0 * gui_cpu / wall,
                cpu_bench_percent=100.0 * bench_cpu / wall,
                cpu_simulator_percent=100.0 * (read_cpu1 - read_cpu0) / wall,
                behind_ms=1e3 * behind_s,
                sustained=sustained,
                targets_met=False,
            )
            r.targets_met = (
                sustained
                and r.fps >= TARGET_FPS
                and r.latency_ms_max < TARGET_LATENCY_MS
                and r.blocks_not_drawn == 0
                and r.gui_stall_ms_max < TARGET_STALL_MS
            )
            results.append(r)
            print(_row(r), file=sys.stderr if args.json else sys.stdout, flush=True)
            worst_blocks.append(
                f"{rate:,.0f} S/s: worst block {r.latency_ms_max:.0f} ms = DAQ read "
                f"{r.latency_worst_read_ms:.1f} + to the GUI thread {r.latency_worst_to_gui_ms:.1f}"
                f" + appended to painted {r.latency_worst_to_pixels_ms:.1f} ms; GUI thread "
                f"waited {r.gui_waiting_for_core_percent:.1f} % of the time for a core"
            )

        window.close()
        closing = QEventLoop()
        window.shutdown_complete.connect(closing.quit)
        if not window.closed:
            closing.exec()
        workers.open_bench = real_open_bench  # type: ignore[assignment]
        os.close(sched_fd)
        if profiler is not None:
            profiler.dump_stats(args.profile)
    del qapp

    out = sys.stdout
    print(file=out)
    load = os.getloadavg()
    print(
        f"Live path, virtual bench at real time, {args.seconds:g} s per rate; redraw timer "
        f"{REDRAW_HZ:g} Hz, DAQ blocks of {MONITOR_BLOCK_S * 1e3:g} ms, window {span_s:g} s; "
        f"{os.cpu_count()} cores, "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (other processes share them)",
        file=out,
    )
    for line in table(results):
        print(line, file=out)
    for line in worst_blocks:
        print(line, file=out)
    summary = _summary(results)
    summary["load_average"] = list(load)
    print(
        f"max sustained: {summary['max_sustained_samples_per_s']:g} S/s aggregate; "
        f"every target met up to {summary['all_targets_met_up_to_samples_per_s']:g} S/s",
        file=out,
    )
    if args.json:
        print(json.dumps(summary), file=out)
    return 0


def _latencies_ms(
    blocks: list[tuple[float, float, int]],
    arrivals: list[tuple[float, float]],
    frames: list[tuple[float, float]],
    offset_s: float,
    wall0: float,
    wall1: float,
) -> list[tuple[float, float, float, float]]:
    """Return per block read in [wall0, wall1): ms from its last sample to its first frame.

    Each entry is (total, until the read returned, then until the GUI thread had appended
    it, then until the frame holding it was painted); inf when no frame held it.
    """
    out: list[tuple[float, float, float, float]] = []
    j = a = 0
    for last_s, read_wall, _ in blocks:
        if not wall0 <= read_wall < wall1:
            continue
        while j < len(frames) and frames[j][0] < last_s - 1e-9:
            j += 1
        while a < len(arrivals) and arrivals[a][0] < last_s - 1e-9:
            a += 1
        acquired = last_s + offset_s
        if j == len(frames) or a == len(arrivals):
            out.append((math.inf, math.inf, math.inf, math.inf))
            continue
        painted, appended = frames[j][1], arrivals[a][1]
        out.append(
            (
                1e3 * (painted - acquired),
                1e3 * (read_wall - acquired),
                1e3 * (appended - read_wall),
                1e3 * (painted - appended),
            )
        )
    return out


HEADER = (
    "| aggregate S/s | per channel Hz | lost (DAQ + pipeline) | fps | latency p50 / p95 / max ms "
    "| GUI stall max ms (on CPU / waiting for a core) "
    "| CPU % (GUI / bench, of it simulator) | behind ms | targets |"
)


def _row(r: RateResult) -> str:
    return (
        f"| {r.aggregate_samples_per_s:,.0f} | {r.per_channel_hz:,.0f} | "
        f"{r.dropped_samples} ({r.daq_lost_samples} + {r.pipeline_dropped_samples}) | "
        f"{r.fps:.1f} | {r.latency_ms_p50:.0f} / {r.latency_ms_p95:.0f} / "
        f"{r.latency_ms_max:.0f} | {r.gui_stall_ms_max:.0f} "
        f"({r.gui_stall_worst_on_cpu_ms:.0f} / {r.gui_stall_worst_waiting_for_core_ms:.0f}) | "
        f"{r.cpu_percent:.0f} ({r.cpu_gui_percent:.0f} / {r.cpu_bench_percent:.0f}, "
        f"{r.cpu_simulator_percent:.0f}) | {r.behind_ms:.0f} | "
        f"{'met' if r.targets_met else 'missed'} |"
    )


def table(results: list[RateResult]) -> list[str]:
    """Return the Markdown table of the results."""
    rule = "|" + "|".join("---" for _ in range(HEADER.count("|") - 1)) + "|"
    return [HEADER, rule, *map(_row, results)]


def _summary(results: list[RateResult]) -> dict[str, Any]:
    sustained = [r for r in results if r.sustained]
    best = max(sustained, key=lambda r: r.aggregate_samples_per_s) if sustained else None
    met_up_to = 0.0
    for r in sorted(results, key=lambda r: r.aggregate_samples_per_s):
        if not r.targets_met:
            break
        met_up_to = r.aggregate_samples_per_s
    ref = best if best is not None else (results[0] if results else None)
    return {
        "max_sustained_samples_per_s": best.aggregate_samples_per_s if best else 0.0,
        "dropped_samples": ref.dropped_samples if ref else None,
        "fps": ref.fps if ref else None,
        "latency_ms_max": ref.latency_ms_max if ref else None,
        "gui_stall_ms_max": ref.gui_stall_ms_max if ref else None,
        "all_targets_met_up_to_samples_per_s": met_up_to,
        "targets_met_at_250k": any(
            r.targets_met and r.aggregate_samples_per_s >= TARGET_RATE for r in results
        ),
        "rates": [asdict(r) for r in results],
    }


if __name__ == "__main__":
    sys.exit(main())
