"""Run every fault scenario against ``fluxcal bench`` and write docs/reliability.md.

    .venv/bin/python benchmarks/faults.py                 # all cases at real time, ~8 min
    .venv/bin/python benchmarks/faults.py --speed 5 --only link-drop,sigkill

Each case of ``tests/reliability/harness.py`` runs the real ``fluxcal calibrate`` or
``fluxcal monitor`` through the real drivers against ``fluxcal bench --fault ...`` and checks
fluxcal's promises: the coils at zero and off within a bounded time (measured on the bench's
state file, from the fault to the coils safe), an error that names the cause and the fix, a
session that holds every step completed before the fault, and a restart that succeeds. Then a
set of hostile input files goes through the CLI. The table is generated; do not edit the file
by hand. The exit status is 1 when a promise was broken.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests.reliability.harness import (  # noqa: E402 - after the path is set
    CASES,
    QUICK,
    Outcome,
    child_env,
    fluxcal_argv,
    run_case,
)

COMMAND = ".venv/bin/python benchmarks/faults.py"


TMP_MARK = "$TMP"
"""Stands for the run's temporary folder in the table (its name differs on every run)."""
_TMP_DIRS: list[str] = []


def cell(text: str, limit: int = 220) -> str:
    """Return ``text`` as one Markdown table cell: one line, pipes escaped, shortened."""
    for tmp in _TMP_DIRS:
        text = text.replace(tmp, TMP_MARK)
    one = " ".join(text.split()).replace("|", "\\|")
    return one if len(one) <= limit else one[: limit - 3].rstrip() + "..."


def last_error(text: str) -> str:
    """Return the last ``fluxcal ...:`` line of an error output: the cause and the fix."""
    lines = [ln for ln in text.splitlines() if ln.startswith("fluxcal ")]
    return lines[-1] if lines else (text.strip() or "(nothing printed)")


def cause_line(outcome: Outcome) -> str:
    """Return the message's last sentence block: the cause and the fix, after the summary."""
    if outcome.exit_code == 0 and outcome.case.command == "calibrate":
        return "(none: the calibration completed)"
    message = outcome.message.replace("[FAIL]", "fluxcal [FAIL]")
    parts = ["fluxcal " + p.strip() for p in message.split("fluxcal ") if p.strip()]
    if not parts:
        return "(nothing printed)"
    # the sentence about this fault: the last one with the case's first key word
    key = outcome.case.message_words[0] if outcome.case.message_words else ""
    about = [p for p in parts if key in p] or parts
    if outcome.case.kill_mid_step:
        return " ".join(parts)  # the guardian's report, whole
    return about[-1].removeprefix("fluxcal [FAIL] ")


def seen(outcome: Outcome) -> str:
    code = outcome.exit_code
    what = {0: "rode it out, exit 0", 2: "exit 2", 3: "exit 3", 4: "exit 4 (gate failed)"}
    text = what.get(code, "killed (SIGKILL)" if code == -9 else f"exit {code}")
    if outcome.case.command == "monitor":
        return f"monitor {text}"
    return text + ("; coils on at the fault" if outcome.energised_at_fault else "")


def safe(outcome: Outcome) -> str:
    if outcome.safe_after_s is None:
        return "**NOT SAFE**" if outcome.problems else "n/a"
    if not outcome.energised_at_fault:
        return "never on"
    if outcome.exit_code == 0 and outcome.case.command == "calibrate":
        return f"run went on; off at its end, {outcome.safe_after_s:.1f} s later"
    return f"{outcome.safe_after_s:.2f} s (bound {outcome.case.safe_within_s:g} s)"


def fault_rows(outcomes: list[Outcome]) -> list[str]:
    rows = [
        "| fault | what was seen | coils at zero and off after | message (cause and fix) "
        "| session readable | restart OK | survived |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for o in outcomes:
        session = "n/a (monitor)" if o.case.command == "monitor" else o.session
        session_mark = "" if o.case.command == "monitor" else (" ✓" if o.session_ok else " ✗")
        restart = f"exit {o.restart_code}" + (" ✓" if o.restart_ok else " ✗")
        survived = "yes" if o.survived else "**NO**: " + cell("; ".join(o.problems), 300)
        rows.append(
            f"| {cell(o.case.fault)} | {seen(o)} | {safe(o)} | {cell(cause_line(o))} "
            f"| {cell(session)}{session_mark} | {restart} | {survived} |"
        )
    return rows


# --- hostile files through the CLI ------------------------------------------------------------


def hostile_files(tmp: Path) -> list[tuple[str, list[str]]]:
    """Write the hostile inputs; return (description, fluxcal argv) for each."""
    import h5py
    import numpy as np

    tmp.mkdir(parents=True, exist_ok=True)

    def write(name: str, content: bytes) -> Path:
        path = tmp / name
        path.write_bytes(content)
        return path

    run = tmp / "good"
    subprocess.run(
        fluxcal_argv(
            "calibrate", "--bench", "sim", "--procedure", str(QUICK), "--steps", "reference",
            "--quiet", "--out", str(run),
        ),
        check=True, capture_output=True, env=child_env(), cwd=REPO,
    )  # fmt: skip
    session = (run / "session.h5").read_bytes()
    flipped = bytearray(session)
    for k in range(0, len(flipped), 997):
        flipped[k] ^= 0x5A
    flipped = bytes(flipped)
    linked = write("linked.h5", session)
    with h5py.File(linked, "r+") as f:
        f["steps"]["99_noise"] = h5py.ExternalLink("/etc/passwd", "/")
    fifo = tmp / "fifo.toml"
    os.mkfifo(fifo)
    cal = json.loads((run / "calibration.json").read_text())
    cal["transfer_matrix_t_per_v"] = np.zeros((3, 3)).tolist()
    out = str(tmp / "out")

    def calibrate(*extra: str) -> list[str]:
        return ["calibrate", *extra, "--out", out]

    def analyze(*extra: str) -> list[str]:
        return ["analyze", *extra, "--out", out]

    def export(name: str, content: bytes) -> list[str]:
        return ["export", str(write(name, content)), "--format", "c", "--out", f"{out}/x.h"]

    def sim_with(option: str, name: str, content: bytes) -> list[str]:
        return calibrate("--bench", "sim", option, str(write(name, content)))

    header = b"bx_t,by_t,bz_t,v1_v,v2_v,v3_v\n"
    deep = b"x = " + b"[" * 100_000 + b"]" * 100_000
    return [
        ("bench file cut short", calibrate("--bench", str(write("b1.toml", b"[coil\ndriv")))),
        (
            "bench file asking for 50 A",
            calibrate(
                "--bench", str(write("b2.toml", b'[coil]\ndriver = "sim"\nmax_current_a = 50\n'))
            ),
        ),
        ("bench file that is a FIFO", calibrate("--bench", str(fifo))),
        ("scenario nested 100 000 deep", sim_with("--scenario", "s1.toml", deep)),
        (
            "scenario with an escape sequence in a key",
            sim_with("--scenario", "s2.toml", b'[sensor]\n"\\u001b[2J" = 1\n'),
        ),
        (
            "scenario with NaN sensitivity",
            sim_with("--scenario", "s3.toml", b"[sensor]\nsensitivity_v_per_t = [nan, 1, 1]\n"),
        ),
        (
            "procedure with a 1 T reference field",
            sim_with("--procedure", "p1.toml", b"[reference]\nfield_t = 1.0\n"),
        ),
        (
            "procedure with a sweep beyond the slew limit",
            sim_with("--procedure", "p2.toml", b"[sweep]\nfrequency_hz = 20.0\n"),
        ),
        ("calibration.json that is not JSON", export("c1.json", b'{"schema": ')),
        ("calibration.json with a singular matrix", export("c2.json", json.dumps(cal).encode())),
        ("session.h5 cut in half", analyze(str(write("t1.h5", session[: len(session) // 2])))),
        ("session.h5 with every 997th byte flipped", analyze(str(write("t2.h5", flipped)))),
        ("session.h5 with a link to /etc/passwd", analyze(str(linked))),
        ("session.h5 that is /dev/zero", analyze("/dev/zero")),
        (
            "reference CSV with a NaN",
            analyze("--reference-csv", str(write("r1.csv", header + b"5e-5,0,0,nan,0,0\n"))),
        ),
        (
            "reference CSV with the wrong header",
            analyze("--reference-csv", str(write("r2.csv", b"bx,by,bz,v1,v2,v3\n1,2,3,4,5,6\n"))),
        ),
        (
            "reference CSV with a ragged row",
            analyze("--reference-csv", str(write("r3.csv", header + b"5e-5,0,0,1,2\n"))),
        ),
    ]


def hostile_rows(tmp: Path) -> tuple[list[str], bool]:
    rows = [
        "| input | exit | message | traceback |",
        "| --- | --- | --- | --- |",
    ]
    all_ok = True
    for what, argv in hostile_files(tmp):
        t0 = time.monotonic()
        try:
            done = subprocess.run(
                fluxcal_argv(*argv), capture_output=True, text=True, timeout=60,
                env=child_env(), cwd=REPO,
            )  # fmt: skip
            code, err = done.returncode, done.stderr
        except subprocess.TimeoutExpired:
            code, err = None, "HUNG (no answer within 60 s)"
        took = time.monotonic() - t0
        ok = code == 2 and "Traceback" not in err and "\x1b" not in err
        all_ok &= ok
        rows.append(
            f"| {cell(what)} | {code if ok else f'**{code}**'} | {cell(last_error(err), 260)} "
            f"| {'yes' if 'Traceback' in err else 'no'} ({took:.1f} s) |"
        )
    return rows, all_ok


def document(outcomes: list[Outcome], hostile: list[str], speed: float, took_s: float) -> str:
    survived = sum(o.survived for o in outcomes)
    lines = [
        "<!-- Generated by benchmarks/faults.py; do not edit by hand. -->",
        f"<!-- Regenerate: {COMMAND} -->",
        "",
        "# Reliability: faults survived, nothing lost",
        "",
        f"Generated by `{COMMAND}` on "
        f"{dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} ({platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}), in {took_s / 60:.1f} min, "
        f"with the emulated bench at {speed:g} x real time. {survived} of {len(outcomes)} "
        "faults survived with every promise kept.",
        "",
        "Each fault runs the real `fluxcal calibrate` (a short procedure: connect, reference, and "
        "the sweep where the fault needs it) or `fluxcal monitor` as a subprocess, through the "
        "real Kepco BOP, NI-DAQmx (gRPC) and turntable drivers, against `fluxcal bench "
        "--fault NAME@SECONDS[:DURATION]`. The promises, each checked by the harness "
        "(`tests/reliability/harness.py`), not read off logs:",
        "",
        "- **coils at zero and off after**: from the moment the bench's state file first lists "
        "the fault (or the kill, or the disk filling up) to the first moment from which it shows "
        "every coil current at 0 and every output off until the end; *never on* when no coil "
        "carried current at the fault (monitor, or a step with the outputs off);",
        "- **message**: the last error sentence printed; the harness checks it for words naming "
        "the cause and the fix;",
        "- **session readable**: `read_session` opens the file and every step marked complete "
        "(at least the connect step done before the fault) has its samples and states;",
        "- **restart OK**: the same command run again (once the fault's episode is over; for "
        "the saturated sensor on a new bench, as after replacing it) exits 0.",
        "",
        "The test suite runs five of these at 5 x real time (`pytest -m reliability`).",
        "",
        "## Faults",
        "",
        *fault_rows(outcomes),
        "",
        "## Hostile input files through the command line",
        "",
        "Each must be answered with exit 2 and a sentence naming the file and the cause, in "
        "seconds, without a traceback and without passing escape sequences to the terminal. "
        "`tests/reliability/test_hostile_files.py` fuzzes every loader with hypothesis beyond "
        "these (mutated and schema-built files, structurally hostile sessions, FIFOs, "
        "devices, deep nesting).",
        "",
        *hostile,
        "",
        "## Where the longest times come from",
        "",
        "- **Cut-short replies**: each one costs the driver a read timeout (1 s) and then a quiet "
        "period of one timeout before the next query (a late rest of the line could still "
        "come), and `safe_off` works through the axes one after the other, so the three BOPs' "
        "bursts add up. Working on independent links in parallel would divide the time by "
        "three; the commands themselves reach the supply at once.",
        "- **DAQ read timeout**: the NI driver's read waits its 10 s timeout before it can tell a "
        "stalled device from a slow one; the coils hold their (legitimate) reference field "
        "meanwhile, then go to zero in well under a second.",
        "- **Link drop**: `safe_off` retries every 0.25 s for up to 10 s of wall time "
        "(`safe_off_patience_s`), so the coils go to zero as soon as the link is back (3 s "
        "here).",
        "",
        "## How the faults are made",
        "",
        "The serial faults act on the emulated links (`instruments/emulators/scpi_servers.py`), "
        "the DAQ faults on the virtual bench (`instruments/sim/bench.py`), both as "
        "`fluxcal bench --fault` schedules them. A SIGKILL is sent by the harness while the "
        "coils hold a reference field; the guardian process (`instruments/guardian.py`) then "
        "ramps the coils to zero and clears the dead run's DAQ task on the gRPC server. The "
        "full disk is a small tmpfs mounted for the run (root only; without root that row "
        "is marked not run, and `tests/reliability/test_session_faults.py` fills the disk by "
        "injection instead).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=1.0, help="bench clock, x real time")
    parser.add_argument("--only", default="", help="comma-separated case keys")
    parser.add_argument("--out", default=str(REPO / "docs" / "reliability.md"))
    parser.add_argument("--json", action="store_true", help="print a JSON summary last")
    args = parser.parse_args(argv)
    keys = [k for k in args.only.split(",") if k]
    cases = [c for c in CASES if not keys or c.key in keys]
    t0 = time.monotonic()
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="fluxcal-faults-") as tmp:
        _TMP_DIRS.extend([tmp, os.path.realpath(tmp)])
        for case in cases:
            t = time.monotonic()
            outcome = run_case(case, Path(tmp) / case.key, speed=args.speed)
            outcomes.append(outcome)
            verdict = "survived" if outcome.survived else f"BROKEN: {outcome.problems}"
            print(f"{case.key:18s} {time.monotonic() - t:6.1f} s  {verdict}", flush=True)
        hostile, hostile_ok = hostile_rows(Path(tmp) / "hostile")
    took = time.monotonic() - t0
    Path(args.out).write_text(document(outcomes, hostile, args.speed, took), encoding="utf-8")
    print(f"wrote {args.out} ({took / 60:.1f} min)")
    ok = all(o.survived for o in outcomes) and hostile_ok
    if args.json:
        summary = {
            "survived": sum(o.survived for o in outcomes),
            "cases": len(outcomes),
            "hostile_files_ok": hostile_ok,
            "safe_after_s": {o.case.key: o.safe_after_s for o in outcomes},
        }
        print(json.dumps(summary))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
