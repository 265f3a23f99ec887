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
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from app.procedure.recording import StateRecord, StepRecord
from instruments.errors import ConfigError
from instruments.interfaces import Block
from instruments.tomlconfig import check_input_file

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

    def write_step(self, record: StepRecord) -> None:
        """Write a whole step at once (one kept from an earlier session), then flush."""
        self.begin_step(record)
        g = self._group
        n = record.raw_v.shape[1]
        for name in ("raw_v", "b_t"):
            g[name].resize((3, n))
            g[name][:, :] = getattr(record, name)
        g["t_s"].resize((n,))
        g["t_s"][:] = record.t_s
        self.end_step(record)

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


MAX_STEP_SAMPLES = 100_000_000
"""Samples per channel per step a session may hold (2.4 GB of raw volts); more is refused."""
MAX_STATES = 100_000
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_NUMERIC_ATTRS = (
    "range_v",
    "field_t",
    "frequency_hz",
    "amplitude_t",
    "periods",
    "resolution_hz",
    "step_deg",
    "total_field_t",
    "settle_s",
)
"""Step attributes the analysis reads as numbers: a session must give finite numbers there."""


class _Damaged(Exception):
    """A step group that cannot be read as a step (cut short, or not what fluxcal writes)."""


def read_session(path: str | Path) -> SessionData:
    """Read a session file back: every step that has a status, and the results if present.

    A step group that cannot be read (the writer died inside it, or it is not what fluxcal
    writes) is left out and named in ``damaged``; every other step is returned whole. Anything
    else wrong with the file (not a regular file, not HDF5, not a session, links or data
    outside the file) is a SessionError; the file's content never raises anything else.
    """
    path = Path(path)
    check_input_file(path, "session")
    with path.open("rb") as f:
        if f.read(len(_HDF5_SIGNATURE)) != _HDF5_SIGNATURE:
            raise SessionError(
                f"{path} is not an HDF5 file; give the session.h5 that fluxcal calibrate wrote."
            )
    try:
        f = h5py.File(path, "r", locking=False)
    except Exception as exc:  # noqa: BLE001 - HDF5 raises many kinds for a damaged file
        raise SessionError(
            f"{path} is not a readable HDF5 session file ({exc}); "
            "give the session.h5 that fluxcal calibrate wrote."
        ) from None
    with f:
        try:
            return _read_file(f, path)
        except SessionError:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged or hostile file, whatever it raises
            raise SessionError(
                f"{path} is damaged ({type(exc).__name__}: {exc}); give the session.h5 that "
                "fluxcal calibrate wrote."
            ) from None


def _read_file(f: h5py.File, path: Path) -> SessionData:
    if _attr(f.attrs.get("schema")) != SCHEMA:
        raise SessionError(
            f"{path} is not a fluxcal session (schema {f.attrs.get('schema')!r}, "
            f"expected {SCHEMA!r})."
        )
    meta = {k: _attr(v) for k, v in f.attrs.items()}
    data = SessionData(meta=meta)
    steps = f.get("steps")
    if steps is not None and not isinstance(steps, h5py.Group):
        raise SessionError(f"{path}: 'steps' is not a group; this is not a fluxcal session.")
    for key in sorted(steps or {}):
        _hard_link(steps, key, path)
        try:
            g = steps[key]
            record = _read_step(g, path)
        except SessionError:
            raise
        except Exception as exc:  # noqa: BLE001 - _Damaged, or whatever HDF5 raised for it
            # A step the writer was in when it died (killed, disk full) may be cut short
            # anywhere; the other steps are whole. Keep going, and say what was left out.
            data.damaged[key] = str(exc) or type(exc).__name__
            continue
        data.steps[record.name] = record
    results = f.get("results")
    if isinstance(results, h5py.Group) and "calibration_json" in results.attrs:
        calibration = _json(results.attrs["calibration_json"])
        if isinstance(calibration, dict):
            data.results = calibration
        else:
            data.damaged["results"] = "calibration_json is not a JSON object"
    return data


def _hard_link(group: h5py.Group, key: str, path: Path) -> None:
    """Refuse a soft or external link: a session never points at other files."""
    link = group.get(key, getlink=True)
    if not isinstance(link, h5py.HardLink):
        raise SessionError(
            f"{path}: {group.name}/{key} is a link to data outside the session file "
            f"({type(link).__name__}); it is not read. Give the session.h5 fluxcal wrote."
        )


def _dataset(g: h5py.Group, name: str, path: Path) -> h5py.Dataset:
    if name not in g:
        raise _Damaged(f"no {name}")
    _hard_link(g, name, path)
    ds = g[name]
    if not isinstance(ds, h5py.Dataset):
        raise _Damaged(f"{name} is not a dataset")
    if ds.external or ds.is_virtual:
        raise SessionError(
            f"{path}: {ds.name} keeps its data outside the session file (HDF5 external or "
            "virtual storage); it is not read. Give the session.h5 fluxcal wrote."
        )
    return ds


def _array(
    g: h5py.Group, name: str, path: Path, ndim: int, kinds: str = "fiu", rows: int | None = None
) -> np.ndarray:
    ds = _dataset(g, name, path)
    if ds.ndim != ndim or (rows is not None and ds.shape[0] != rows):
        raise _Damaged(f"{name} has shape {ds.shape}")
    if ds.dtype.kind not in kinds:
        raise _Damaged(f"{name} holds {ds.dtype}, not numbers")
    if ds.size > 3 * MAX_STEP_SAMPLES:
        raise _Damaged(f"{name} holds {ds.size} values, more than a step can")
    return np.asarray(ds[...])


def _texts(g: h5py.Group, name: str, path: Path, count: int) -> list[str]:
    ds = _dataset(g, name, path)
    if ds.shape != (count,) or ds.dtype.kind != "S":
        raise _Damaged(f"states/{name} is not {count} strings")
    return [x.decode("utf-8", "replace") for x in ds[...]]


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise _Damaged(f"{what} = {value!r} is not a number")
    x = float(value)
    if not math.isfinite(x):
        raise _Damaged(f"{what} = {x} is not finite")
    return x


def _read_step(g: Any, path: Path) -> StepRecord:
    if not isinstance(g, h5py.Group):
        raise _Damaged("not a group")
    name, status = _attr(g.attrs.get("name")), _attr(g.attrs.get("status"))
    if not (isinstance(name, str) and 0 < len(name) <= 64 and isinstance(status, str)):
        raise _Damaged("no step name or status")
    rate_hz = _number(g.attrs.get("rate_hz"), "rate_hz")
    if not rate_hz > 0:
        raise _Damaged(f"rate_hz = {rate_hz} is not positive")
    raw_v = _array(g, "raw_v", path, 2, rows=3).astype(np.float64)
    n = raw_v.shape[1]
    t_s = _array(g, "t_s", path, 1).astype(np.float64)
    b_t = _array(g, "b_t", path, 2, rows=3).astype(np.float64)
    if t_s.shape != (n,) or b_t.shape != (3, n):
        raise _Damaged(f"raw_v, t_s and b_t disagree in length ({n}, {t_s.size}, {b_t.shape})")
    attrs = _json(g.attrs.get("attrs_json", "{}"))
    if not isinstance(attrs, dict):
        raise _Damaged("attrs_json is not a JSON object")
    for key in _NUMERIC_ATTRS:
        if key in attrs:
            _number(attrs[key], key)
    lost = _number(g.attrs.get("lost_samples", 0), "lost_samples")
    record = StepRecord(
        name=name,
        rate_hz=rate_hz,
        raw_v=raw_v,
        t_s=t_s,
        b_t=b_t,
        status=status,
        lost_samples=int(lost),
        attrs=attrs,
    )
    if "states" in g:
        _hard_link(g, "states", path)
        s = g["states"]
        if not isinstance(s, h5py.Group):
            raise _Damaged("states is not a group")
        start = _array(s, "start", path, 1, "iu")
        k = start.shape[0]
        if k > MAX_STATES:
            raise _Damaged(f"{k} states")
        stop = _array(s, "stop", path, 1, "iu", rows=k)
        vectors = {
            name: _array(s, name, path, 2, "f", rows=k).astype(np.float64)
            for name in ("field_t", "setpoint_a", "readback_a")
        }
        if any(v.shape != (k, 3) for v in vectors.values()):
            raise _Damaged("states' field_t, setpoint_a or readback_a are not (K, 3)")
        angle = _array(s, "angle_deg", path, 1, "f", rows=k).astype(np.float64)
        labels, sites, mounts = (_texts(s, x, path, k) for x in ("label", "site", "mount"))
        if np.any(start < 0) or np.any(stop < start) or np.any(stop > n):
            raise _Damaged(f"a state's window lies outside the step's {n} samples")
        for i in range(k):
            record.states.append(
                StateRecord(
                    label=labels[i],
                    start=int(start[i]),
                    stop=int(stop[i]),
                    field_t=vectors["field_t"][i].copy(),
                    setpoint_a=vectors["setpoint_a"][i].copy(),
                    readback_a=vectors["readback_a"][i].copy(),
                    angle_deg=float(angle[i]),
                    site=sites[i],
                    mount=mounts[i],
                )
            )
    return record


def _json(value: Any) -> Any:
    """Decode a JSON attribute; what is not JSON is returned as None."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        return None
    try:
        return json.loads(value)
    except (json.JSONDecodeError, RecursionError):
        return None


def _attr(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, str) and value[:1] in "{[":
        decoded = _json(value)
        return value if decoded is None else decoded
    return value
