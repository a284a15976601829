"""Telemetry: the per-cycle record, a shared-memory ring, and recordings on disk.

The loop process is the ring's single writer: ``Ring.push`` packs one record with a
precompiled ``struct`` into a ``multiprocessing.shared_memory`` segment (no numpy, no
allocation beyond the argument tuple) and then publishes the new head. Readers in other
processes (the service's ``Writer``, a live view) attach by name, read-only, each with its
own cursor; a reader that falls more than the ring's capacity behind is told how many
records it lost instead of being handed overwritten ones.

Recordings are ``.npy`` files of the structured dtype ``RECORD`` (``seq`` and ``FIELDS``),
so ``np.load(path)`` and ``pandas.DataFrame(np.load(path))`` read them directly, with the
exact float64 values (CSV would round or triple the size). A ``.npy`` file is appendable
when its header is written at a fixed padded length: the Writer appends a chunk, then
rewrites the shape in the header. numpy reads exactly the shape the header states and
ignores trailing bytes, so a crash loses at most the chunk that was being written. Segments
rotate by size or by recorded time: ``run.npy``, ``run.0001.npy``, ``run.0002.npy``, ...;
``load(path)`` joins them in order.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import re
import struct
import time
import zlib
from multiprocessing import shared_memory
from pathlib import Path
from typing import Callable

import numpy as np

from pneuservo.config.typed import Invalid, spec

FIELDS = ("t", "x_ref", "x", "x1", "x2", "x3", "u", "voltage", "valve", "p1", "p2", "state", "fault",
          "wake_latency", "t_read", "t_control", "t_write", "overruns",
          "th1", "th2", "th3", "d0", "beta", "D", "s", "valve_switchings")  # float64 each, SI, times in s
# th1..D: MDSC's estimates (NaN under another law); s: the pressure estimate's mass scale
# m_model/m_true (NaN where nothing measures it: Drive.mass_scale); valve_switchings: the count
# since start-up.

# seq is the record's index since the ring was created: gaps in it are lost records.
RECORD = np.dtype([("seq", "<i8")] + [(name, "<f8") for name in FIELDS])

UNITS = {"t": "s", "x_ref": "m", "x": "m", "x1": "m", "x2": "m/s", "x3": "m/s^2", "u": "Pa",
         "voltage": "V", "valve": "", "p1": "Pa", "p2": "Pa", "state": "", "fault": "",
         "wake_latency": "s", "t_read": "s", "t_control": "s", "t_write": "s", "overruns": "",
         "th1": "1/s^3", "th2": "1/s^2", "th3": "1/s", "d0": "m/s^3", "beta": "Pa s^3/m", "D": "m/s^3",
         "s": "1", "valve_switchings": ""}

_MAGIC = b"PNSVTEL\x01"
_LAYOUT = zlib.crc32(",".join(FIELDS).encode())  # a reader built for other FIELDS refuses the ring
_HEADER = struct.Struct("<8sqqqq")  # magic, capacity, record size, layout, ended
_HEAD = struct.Struct("=q")  # native and aligned: one 8-byte store, so readers never see half of it
_HEAD_AT = 64  # the head counter on its own cache line
_DATA_AT = 128


RECORD_RULE = ("a recording path is taken relative to telemetry.directory and must stay inside it "
               "(an absolute path only if it is inside); the directory itself is created if missing, "
               "a directory below it must exist")


def recording_target(directory: str | Path, path: str | None, default_name: str) -> tuple[Path, bool]:
    """Where a recording of ``path`` goes under the one rule of RECORD_RULE, for `run --record`
    and `ctl record start` alike, and whether telemetry.directory has to be created; ValueError
    with a one-line reason when the rule refuses it. Nothing is created here."""
    base = Path(directory)
    name = path if path is not None else default_name
    if not name or "\0" in name:
        raise ValueError(f"{name!r}: not a file name")
    target = (base / name).with_suffix(".npy")
    inside = base.resolve()
    if inside not in target.resolve().parents:
        raise ValueError(f"{name}: outside telemetry.directory ({base}): a recording path is relative to it "
                         "and stays inside it")
    if target.resolve().parent != inside and not target.parent.is_dir():
        raise ValueError(f"{name}: no directory {target.parent} (only telemetry.directory itself is created)")
    if base.exists() and not base.is_dir():
        raise ValueError(f"{name}: telemetry.directory {base} is not a directory")
    return target, not base.exists()


@dataclasses.dataclass(frozen=True)
class TelemetryConfig:
    """Recording of every cycle: the ring between the processes and the files the service writes."""

    enabled: bool = spec(False, doc="record every cycle from start-up into directory "
                                    "(the ring and the record command work either way)")
    directory: str = spec("recordings", doc="where recordings go (relative: to the daemon's working "
                                            "directory); every recording stays inside it (recording_target)")
    ring_capacity: int = spec(16384, ge=1024, le=1 << 24, doc="records the ring holds (16 s at 1 kHz)")
    rotate_bytes: int = spec(64 << 20, ge=0, unit="B", doc="start a new segment at this size; 0 = never")
    rotate_seconds: float = spec(3600.0, ge=0, unit="s", doc="start a new segment after this much "
                                                              "recorded time; 0 = never")
    flush_interval: float = spec(1.0, gt=0, le=60, unit="s", doc="write to disk at least this often "
                                                                  "(a crash loses at most this much)")
    fsync: bool = spec(True, doc="fsync each flush, so a power cut keeps what was flushed")

    def check(self) -> None:
        if not self.directory:
            raise Invalid("directory", "must not be empty")
        if 0 < self.rotate_bytes < 64 * RECORD.itemsize:
            raise Invalid("rotate_bytes", f"must be 0 or at least {64 * RECORD.itemsize} B (64 records)")


class TelemetryError(RuntimeError):
    """A ring that is not ours, of another layout, or already closed."""


class Ring:
    """A fixed-capacity ring of ``RECORD`` in shared memory: one writer, any number of readers.

    Create it in the loop process (``Ring.create``), attach elsewhere (``Ring.attach(name)``).
    A Ring pickles as its name, so a spawned child re-attaches as a reader.
    """

    def __init__(self, shm: shared_memory.SharedMemory | None, buf: mmap.mmap | memoryview,
                 name: str, capacity: int, writer: bool) -> None:
        self._shm = shm
        self._buf = buf
        self.name = name
        self.capacity = capacity
        self.writer = writer
        self.lost = 0  # records this reader missed by falling more than capacity behind
        self._pack = struct.Struct("=q" + "d" * len(FIELDS)).pack_into
        self._count = 0
        self._closed = False
        self._view = np.frombuffer(buf, dtype=RECORD, count=capacity, offset=_DATA_AT)

    @classmethod
    def create(cls, capacity: int, name: str | None = None) -> "Ring":
        """A new ring (the caller is its only writer; it unlinks it when done)."""
        if capacity < 2:
            raise ValueError(f"ring capacity must be at least 2, got {capacity}")
        shm = shared_memory.SharedMemory(name=name, create=True, size=_DATA_AT + capacity * RECORD.itemsize)
        os.chmod(Path("/dev/shm") / shm.name.lstrip("/"), 0o640)  # the group reads it (pneuservo view), as the socket
        _HEADER.pack_into(shm.buf, 0, _MAGIC, capacity, RECORD.itemsize, _LAYOUT, 0)
        _HEAD.pack_into(shm.buf, _HEAD_AT, 0)
        return cls(shm, shm.buf, shm.name.lstrip("/"), capacity, writer=True)

    @classmethod
    def attach(cls, name: str) -> "Ring":
        """Attach to an existing ring as a reader.

        Mapped read-only straight from /dev/shm rather than through SharedMemory: in Python
        3.11 SharedMemory registers every attach with the resource tracker, which unlinks the
        segment when the attaching process exits, pulling the ring from under the loop.
        """
        path = Path("/dev/shm") / name.lstrip("/")
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            raise TelemetryError(f"telemetry ring {name!r} does not exist") from None
        try:
            buf = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        magic, capacity, size, layout, _ = _HEADER.unpack_from(buf, 0)
        if magic != _MAGIC or size != RECORD.itemsize or layout != _LAYOUT:
            buf.close()
            raise TelemetryError(f"{path} is not a telemetry ring of this version (fields differ)")
        return cls(None, buf, name.lstrip("/"), capacity, writer=False)

    def __reduce__(self):
        return (Ring.attach, (self.name,))

    # -- the writer, once per cycle ------------------------------------------------------

    def push(self, *values: float) -> None:
        """Append one record: the FIELDS' values in order, as floats."""
        n = self._count
        self._pack(self._buf, _DATA_AT + (n % self.capacity) * RECORD.itemsize, n, *values)
        n += 1
        self._count = n
        _HEAD.pack_into(self._buf, _HEAD_AT, n)  # published only after the record is whole

    # -- readers ------------------------------------------------------------------------

    @property
    def head(self) -> int:
        """The number of records pushed so far (the cursor of a reader that is up to date)."""
        return _HEAD.unpack_from(self._buf, _HEAD_AT)[0]

    @property
    def ended(self) -> bool:
        """The writer has closed the ring: nothing more will come."""
        return bool(_HEADER.unpack_from(self._buf, 0)[4])

    def oldest(self) -> int:
        """The cursor of the oldest record still safely in the ring."""
        return max(0, self.head - self.capacity + 1)

    def read_since(self, cursor: int, max_n: int | None = None) -> tuple[np.ndarray, int]:
        """The records from ``cursor`` to the head (at most ``max_n``), and the next cursor.

        Records already overwritten are skipped and added to ``self.lost``: the first record
        returned then has ``seq`` > cursor. One slot of margin is kept because the writer may
        be filling the slot after the head while we copy.
        """
        h1 = self.head
        start = max(cursor, h1 - self.capacity + 1)
        end = h1 if max_n is None else min(h1, start + max_n)
        if start >= end:
            return np.empty(0, RECORD), cursor
        out = self._view.take(np.arange(start, end) % self.capacity)
        h2 = self.head
        first_safe = h2 - self.capacity + 1  # slots below this may have been rewritten during the copy
        bad = np.flatnonzero(out["seq"] != np.arange(start, end))
        skip = max(first_safe - start, int(bad[-1]) + 1 if bad.size else 0, 0)
        if skip:
            out = out[skip:]
        self.lost += start + skip - cursor
        return out, end

    # -- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Unmap; the writer first marks the ring ended so readers know to finish. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._view = None
        if self.writer:
            _HEADER.pack_into(self._buf, 0, _MAGIC, self.capacity, RECORD.itemsize, _LAYOUT, 1)
            self._buf = None
            self._shm.close()
        else:
            self._buf.close()

    def unlink(self) -> None:
        """Remove the segment (the writer, after its readers are done). Idempotent."""
        if self._shm is None:
            raise TelemetryError("only the ring's creator unlinks it")
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> "Ring":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- recordings -----------------------------------------------------------------------------

_SHAPE_DIGITS = 20  # the header has room for any count that fits an int64


def _npy_header(count: int) -> bytes:
    """A version 1.0 .npy header of a fixed length whatever the count, so it can be rewritten in place."""
    body = "{'descr': %r, 'fortran_order': False, 'shape': (%d,), }" % (np.lib.format.dtype_to_descr(RECORD), count)
    width = len(np.lib.format.MAGIC_PREFIX) + 4 + len(body) + _SHAPE_DIGITS + 1
    total = -(-width // 64) * 64
    pad = total - len(np.lib.format.MAGIC_PREFIX) - 4 - len(body) - 1
    text = (body + " " * pad + "\n").encode("latin1")
    return np.lib.format.MAGIC_PREFIX + b"\x01\x00" + struct.pack("<H", len(text)) + text


_SEGMENT = re.compile(r"^(?P<stem>.+?)(?:\.(?P<k>\d{4,}))?\.npy$")


def segment_path(path: Path, k: int) -> Path:
    """The k-th segment of the recording ``path`` (k = 0 is ``path`` itself)."""
    return path if k == 0 else path.with_name(f"{path.stem}.{k:04d}.npy")


class Writer:
    """Drains a Ring (or takes arrays via ``append``) into a rotating ``.npy`` recording.

    ``poll()`` is called by the service every few tens of ms: it drains the ring, appends,
    flushes when ``flush_interval`` has passed, and rotates. ``close()`` drains what is left,
    flushes and finalises: nothing handed to the Writer is lost. Segment k is
    ``segment_path(path, k)``; a non-``.npy`` suffix is replaced by ``.npy``.
    """

    def __init__(self, path: str | Path, ring: Ring | None = None, *, cursor: int | None = None,
                 rotate_bytes: int = 64 << 20, rotate_seconds: float = 0.0, flush_interval: float = 1.0,
                 fsync: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path).with_suffix(".npy")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.ring = ring
        self.cursor = ring.head if (ring is not None and cursor is None) else (cursor or 0)
        self.rows_per_segment = rotate_bytes // RECORD.itemsize if rotate_bytes > 0 else 0
        self.rotate_seconds = rotate_seconds
        self.flush_interval = flush_interval
        self.fsync = fsync
        self._clock = clock
        self.paths: list[Path] = []
        self.records = 0  # written to disk (flushed) over all segments
        self._lost_at_start = ring.lost if ring is not None else 0
        self._pending: list[np.ndarray] = []
        self._file = None
        self._rows = 0  # rows in the current segment, pending included
        self._flushed_rows = 0
        self._t0 = 0.0  # recorded time at the current segment's first row
        self._last_flush = clock()
        self._closed = False
        self._open_segment()

    @property
    def lost(self) -> int:
        """Records the ring overwrote before this Writer drained them."""
        return (self.ring.lost - self._lost_at_start) if self.ring is not None else 0

    def poll(self) -> int:
        """Drain the ring, write what is due; returns the number of records taken."""
        taken = 0
        if self.ring is not None:
            while True:
                batch, self.cursor = self.ring.read_since(self.cursor, max_n=self.ring.capacity)
                if not batch.size:
                    break
                self.append(batch)
                taken += batch.size
        if self._clock() - self._last_flush >= self.flush_interval:
            self.flush()
        return taken

    def append(self, records: np.ndarray) -> None:
        """Add records (dtype RECORD), splitting them across segments at the rotation points."""
        if self._closed:
            raise TelemetryError(f"{self.path}: the recording is closed")
        while records.size:
            if self._rows == 0:
                self._t0 = float(records["t"][0])
            n = records.size
            if self.rows_per_segment:
                n = min(n, self.rows_per_segment - self._rows)
            if self.rotate_seconds > 0:
                n = min(n, int(np.argmax(np.append(records["t"][:n] >= self._t0 + self.rotate_seconds, True))))
            if n == 0:
                self._rotate()
                continue
            self._pending.append(records[:n])
            self._rows += n
            records = records[n:]
            if records.size:
                self._rotate()

    def flush(self) -> None:
        """Write the pending records, then grow the header over them (never the other way round)."""
        self._last_flush = self._clock()
        if not self._pending:
            return
        data = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending.clear()
        f = self._file
        f.seek(0, os.SEEK_END)
        f.write(data.tobytes())
        self._sync()
        self._flushed_rows += data.size
        self.records += data.size
        f.seek(0)
        f.write(_npy_header(self._flushed_rows))
        self._sync()

    def close(self) -> None:
        """Drain, flush and close the last segment. Idempotent."""
        if self._closed:
            return
        try:
            self.poll()
            self.flush()
        finally:
            self._closed = True
            self._file.close()

    def _sync(self) -> None:
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())

    def _open_segment(self) -> None:
        p = segment_path(self.path, len(self.paths))
        self._file = open(p, "w+b")
        self._file.write(_npy_header(0))
        self._sync()
        self.paths.append(p)
        self._rows = self._flushed_rows = 0

    def _rotate(self) -> None:
        self.flush()
        self._file.close()
        self._open_segment()

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def segments(path: str | Path) -> list[Path]:
    """The files of a recording in order: ``run.npy`` and its ``run.NNNN.npy`` continuations;
    for a directory, every recording in it (by name, each in segment order)."""
    path = Path(path)
    if path.is_dir():
        found = [(m["stem"], int(m["k"] or 0), p) for p in path.iterdir() if (m := _SEGMENT.match(p.name))]
        return [p for _, _, p in sorted(found)]
    if not path.exists() and path.with_suffix(".npy").exists():
        path = path.with_suffix(".npy")  # the name given to the Writer, e.g. run.npz
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such recording")
    m = _SEGMENT.match(path.name)
    if m is None or m["k"] is not None:
        return [path]  # one named segment, or a file of another name: just that file
    rest = sorted((int(mm["k"]), p) for p in path.parent.glob(f"{glob_escape(path.stem)}.*.npy")
                  if (mm := _SEGMENT.match(p.name)) and mm["stem"] == path.stem and mm["k"] is not None)
    return [path] + [p for _, p in rest]


def glob_escape(text: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", text)


EXPECTED = "expected a .npy file of telemetry records, as pneuservo run --record and ctl record write"


def _what(head: bytes) -> str:
    """What a file that is not .npy looks like, from its first bytes."""
    if head.startswith(b"PK"):
        return "a zip archive (.npz?)"
    if not head:
        return "an empty file"
    try:
        text = head.decode()
    except UnicodeDecodeError:
        return "a binary file of unknown format"
    first = text.splitlines()[0][:40] if text.strip() else ""
    return f"a text file (first line {first!r})" if first.isprintable() else "a binary file of unknown format"


def load(path: str | Path) -> np.ndarray:
    """A recording (file or directory) as one structured array of dtype RECORD, in order."""
    parts = []
    for p in segments(path):
        with open(p, "rb") as f:
            head = f.read(256)
        if not head.startswith(b"\x93NUMPY"):
            raise TelemetryError(f"{p}: {_what(head)}, not a pneuservo recording ({EXPECTED})")
        try:
            a = np.load(p, allow_pickle=False)
        except ValueError:  # object arrays need pickle, which a recording never does: never load one
            raise TelemetryError(f"{p}: a .npy file of Python objects or a damaged one, not a pneuservo "
                                 f"recording ({EXPECTED})") from None
        if a.dtype.names is None or not set(FIELDS) <= set(a.dtype.names):
            what = f"fields {', '.join(a.dtype.names)}" if a.dtype.names else f"a {a.dtype} array of shape {a.shape}"
            raise TelemetryError(f"{p}: a .npy file with {what}, not a pneuservo recording ({EXPECTED})")
        parts.append(a)
    return np.concatenate(parts) if parts else np.empty(0, RECORD)
