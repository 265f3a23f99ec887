"""The session file: one HDF5 file per run that keeps every raw sample as it is acquired.

Layout (schema ``fluxcal.session/1``)::

    /                    attrs: schema, software_version, created, sensor_id,
                                bench_json, procedure_json, scenario_json (simulated benches)
    /steps/<NN>_<name>/  attrs: name, status, rate_hz, lost_samples, attrs_json
        raw_v            (3, N) float64 volts, appended block by block
        t_s              (N,)   float64 sample timestamps
        b_t              (3, N) float64 commanded coil field, lab frame
        states/          label, start, stop, field_t (K,3), setpoint_a (K,3), readback_a (K,3),
                         angle_deg (K,), site, mount
    /results             attrs: calibration_json

The file is flushed after each step and every few seconds of acquisition; a run killed half-way
leaves every completed step readable. It is written in the HDF5 1.8 file format (``LIBVER``):
the newest format marks a file "open for writing" in its superblock, and HDF5 then refuses to
open a file whose writer was killed, which would lose the whole session. Nothing here is
pickled; strings are JSON.
"""

from __future__ import annotations

import errno
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from app.procedure.recording import StateRecord, StepRecord
from instruments.errors import ConfigError
from instruments.interfaces import Block

SCHEMA = "fluxcal.session/1"
FLUSH_EVERY_S = 5.0
_CHUNK = 8192
LIBVER = "v108"
"""Lowest HDF5 format version used: 1.8 has metadata checksums and no write-open flag."""


class SessionError(ConfigError):
    """A session file is missing, unreadable or not a fluxcal session."""


@dataclass
class SessionData:
    """A session read back from disk."""

    meta: dict[str, Any]
    steps: dict[str, StepRecord] = field(default_factory=dict)
    results: dict[str, Any] | None = None
    damaged: dict[str, str] = field(default_factory=dict)
    """Step groups that could not be read (cut short by a crash or a full disk): why."""


class SessionWriteError(SessionError):
    """The session file could not be written (disk full, medium gone, no permission)."""


class _GuardedFile(io.RawIOBase):
    """The session file as HDF5 sees it; a failed write moves it into memory.

    HDF5 is not built to go on after a failed write: its next flush fails again and closing the
    file may crash the process. So the first OSError from the disk (ENOSPC, EIO, ...) is
    recorded in ``error`` and the file's bytes move into memory, where HDF5 finishes its work
    unharmed. The file on disk stays as it was when the write failed, which is what a killed
    writer leaves: every step completed and flushed before it is readable.
    """

    def __init__(self, path: Path) -> None:
        super().__init__()
        self._disk = open(path, "w+b", buffering=0)
        self._memory: io.BytesIO | None = None
        self.error: OSError | None = None

    def _target(self) -> Any:
        return self._disk if self._memory is None else self._memory

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return int(self._target().seek(offset, whence))

    def tell(self) -> int:
        return int(self._target().tell())

    def readinto(self, buffer: Any) -> int:
        return int(self._target().readinto(buffer))

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        if self._memory is None:
            start = self._disk.tell()
            try:
                done = 0
                while done < len(view):
                    done += _disk_write(self._disk, view[done:])
                return len(view)
            except OSError as exc:
                self._fail(exc, start)
        assert self._memory is not None
        return int(self._memory.write(view))

    def truncate(self, size: int | None = None) -> int:
        if self._memory is None:
            try:
                return int(self._disk.truncate(size))
            except OSError as exc:
                self._fail(exc, self._disk.tell())
        assert self._memory is not None
        return int(self._memory.truncate(size))

    def flush(self) -> None:
        if self._memory is None and not self._disk.closed:
            self._disk.flush()

    def close(self) -> None:
        if not self._disk.closed:
            self._disk.close()
        super().close()

    def _fail(self, exc: OSError, position: int) -> None:
        self.error = exc
        self._disk.seek(0)
        self._memory = io.BytesIO(self._disk.read())
        self._memory.seek(position)


def _disk_write(disk: Any, data: memoryview) -> int:
    """Write to the session's disk file; return the bytes written (tests replace this)."""
    written = disk.write(data)
    if not written:
        raise OSError(errno.EIO, "the disk accepted no bytes")
    return int(written)


class SessionWriter:
    """Write a session file as the run goes; use as a context manager.

    When the disk fails (full, removed), the call that met it raises ``SessionWriteError`` and
    so does every later one; ``close()`` never raises, ``error`` keeps the failure, and the file
    keeps every step completed before it.
    """

    def __init__(self, path: str | Path, meta: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._completed: list[str] = []
        self._disk = _GuardedFile(self.path)
        try:
            self._file = h5py.File(self._disk, "w", libver=LIBVER)
            self._file.attrs["schema"] = SCHEMA
            for key, value in meta.items():
                self._file.attrs[key] = value if isinstance(value, str) else json.dumps(value)
            self._file.create_group("steps")
            self._file.flush()
            self._check()
        except BaseException:
            self.close()
            raise
        self._count = 0
        self._last_flush = time.monotonic()

    @property
    def error(self) -> SessionWriteError | None:
        """Return the write failure met so far (None while the file is being written)."""
        if self._disk.error is None:
            return None
        exc = self._disk.error
        cause = exc.strerror or str(exc)
        if exc.errno == errno.ENOSPC:
            cause = f"{cause}: the disk is full"
        kept = ", ".join(self._completed) or "none"
        return SessionWriteError(
            f"could not write the session file {self.path} ({cause}). Free space on that disk "
            f"or give another --out, then run again; the steps completed before the failure "
            f"({kept}) are kept in the file."
        )

    @property
    def completed_steps(self) -> list[str]:
        """Return the names of the steps written complete so far, in order."""
        return list(self._completed)

    def _check(self) -> None:
        error = self.error
        if error is not None:
            raise error

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def begin_step(self, record: StepRecord) -> None:
        """Create the step's group; blocks follow with ``append``."""
        self._check()
        self._count += 1
        group = self._file["steps"].create_group(f"{self._count:02d}_{record.name}")
        group.attrs["name"] = record.name
        group.attrs["status"] = "running"
        group.attrs["rate_hz"] = record.rate_hz
        group.create_dataset("raw_v", (3, 0), maxshape=(3, None), chunks=(3, _CHUNK), dtype="f8")
        group.create_dataset("t_s", (0,), maxshape=(None,), chunks=(_CHUNK,), dtype="f8")
        group.create_dataset("b_t", (3, 0), maxshape=(3, None), chunks=(3, _CHUNK), dtype="f8")
        self._group = group
        self._file.flush()
        self._check()

    def append(self, block: Block, b_t: np.ndarray) -> None:
        """Append one block of raw samples and the commanded field for each sample."""
        self._check()
        g = self._group
        n0 = g["t_s"].shape[0]
        n1 = n0 + block.n
        for name in ("raw_v", "b_t"):
            g[name].resize((3, n1))
        g["t_s"].resize((n1,))
        g["raw_v"][:, n0:n1] = block.data_v
        g["b_t"][:, n0:n1] = b_t
        g["t_s"][n0:n1] = block.times_s()
        if time.monotonic() - self._last_flush > FLUSH_EVERY_S:
            self._file.flush()
            self._last_flush = time.monotonic()
        self._check()

    def end_step(self, record: StepRecord) -> None:
        """Write the step's states and status, then flush the file to disk."""
        self._check()
        g = self._group
        s = g.create_group("states")
        states = record.states
        s.create_dataset("label", data=np.array([x.label for x in states], dtype="S64"))
        s.create_dataset("start", data=np.array([x.start for x in states], dtype="i8"))
        s.create_dataset("stop", data=np.array([x.stop for x in states], dtype="i8"))
        for name in ("field_t", "setpoint_a", "readback_a"):
            rows = np.array([getattr(x, name) for x in states], dtype="f8").reshape(-1, 3)
            s.create_dataset(name, data=rows)
        s.create_dataset("angle_deg", data=np.array([x.angle_deg for x in states], dtype="f8"))
        s.create_dataset("site", data=np.array([x.site for x in states], dtype="S16"))
        s.create_dataset("mount", data=np.array([x.mount for x in states], dtype="S16"))
        g.attrs["lost_samples"] = record.lost_samples
        g.attrs["attrs_json"] = json.dumps(record.attrs)
        g.attrs["status"] = record.status
        self._file.flush()
        self._check()
        if record.status == "complete":
            self._completed.append(record.name)

    def write_results(self, calibration: dict[str, Any]) -> None:
        """Store the calibration (the same dict as calibration.json)."""
        self._check()
        group = self._file.require_group("results")
        group.attrs["calibration_json"] = json.dumps(calibration)
        self._file.flush()
        self._check()

    def close(self) -> None:
        """Flush and close the file (idempotent; a write failure stays in ``error``)."""
        file = getattr(self, "_file", None)
        try:
            if file is not None and file.id.valid:
                file.flush()
                file.close()
        finally:
            self._disk.close()


def read_session(path: str | Path) -> SessionData:
    """Read a session file back: every step that has a status, and the results if present.

    A step group that cannot be read (the writer died inside it) is left out and named in
    ``damaged``; every step before it is returned whole.
    """
    path = Path(path)
    if not path.exists():
        raise SessionError(f"session file {path} does not exist; check the path.")
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise SessionError(
            f"{path} is not a readable HDF5 session file ({exc}); "
            "give the session.h5 that fluxcal calibrate wrote."
        ) from None
    with f:
        if f.attrs.get("schema") != SCHEMA:
            raise SessionError(
                f"{path} is not a fluxcal session (schema {f.attrs.get('schema')!r}, "
                f"expected {SCHEMA!r})."
            )
        meta = {k: _attr(v) for k, v in f.attrs.items()}
        data = SessionData(meta=meta)
        for key in sorted(f.get("steps", {})):
            try:
                g = f["steps"][key]
                record = _read_step(g)
            except (KeyError, OSError, ValueError) as exc:
                # A step the writer was in when it died (killed, disk full) may be cut short
                # anywhere; the steps before it are whole. Keep going, and say what was lost.
                data.damaged[key] = str(exc)
                continue
            data.steps[record.name] = record
        if "results" in f and "calibration_json" in f["results"].attrs:
            data.results = json.loads(f["results"].attrs["calibration_json"])
    return data


def _read_step(g: h5py.Group) -> StepRecord:
    record = StepRecord(
        name=str(g.attrs["name"]),
        rate_hz=float(g.attrs["rate_hz"]),
        raw_v=np.asarray(g["raw_v"][...], dtype=np.float64),
        t_s=np.asarray(g["t_s"][...], dtype=np.float64),
        b_t=np.asarray(g["b_t"][...], dtype=np.float64),
        status=str(g.attrs["status"]),
        lost_samples=int(g.attrs.get("lost_samples", 0)),
        attrs=json.loads(g.attrs.get("attrs_json", "{}")),
    )
    if "states" in g:
        s = g["states"]
        for k in range(s["start"].shape[0]):
            record.states.append(
                StateRecord(
                    label=s["label"][k].decode(),
                    start=int(s["start"][k]),
                    stop=int(s["stop"][k]),
                    field_t=np.array(s["field_t"][k], dtype=np.float64),
                    setpoint_a=np.array(s["setpoint_a"][k], dtype=np.float64),
                    readback_a=np.array(s["readback_a"][k], dtype=np.float64),
                    angle_deg=float(s["angle_deg"][k]),
                    site=s["site"][k].decode(),
                    mount=s["mount"][k].decode(),
                )
            )
    return record


def _attr(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value
