"""The fault history that survives a restart: ``faults.json`` in the daemon's state directory.

The loop keeps this run's history in memory (the supervisor's, HISTORY records) and sends
each new fault to the service as an event, at its 10 Hz housekeeping, never from the
per-cycle path. The service logs it (error level; warning-level faults at warning) and adds
it here with the wall-clock time and the run it belongs to. The file is rewritten whole,
atomically (a temporary file in the same directory, fsync, rename, fsync of the
directory), at most once a second and at the stop, and keeps the newest KEEP records, so
a crash or a kill leaves the previous complete file and at most a second of faults
unsaved. After a restart the records of earlier runs are shown by ``ctl faults``
('earlier') and ``ctl status`` (service.fault_history).

The state directory: daemon.state_directory, else $STATE_DIRECTORY (systemd's
StateDirectory=, /var/lib/pneuservo for the unit), else $XDG_STATE_HOME/pneuservo, else
~/.local/state/pneuservo.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import stat
import time
from pathlib import Path
from typing import Any

FILE = "faults.json"
KEEP = 256  # records kept in the file (as the supervisor's HISTORY)
WRITE_PERIOD = 1.0  # s: the file is rewritten at most this often (and at the stop)
MAX_FILE = 1 << 20  # bytes: a larger file is not ours (KEEP records are ~60 KiB)
FIELDS = ("t", "code", "name", "level", "message", "value")


def state_directory(dcfg: Any) -> Path:
    """Where the daemon keeps what must survive a restart (module docstring)."""
    if getattr(dcfg, "state_directory", ""):
        return Path(dcfg.state_directory)
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "pneuservo"


def _iso(wall: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(wall)) + f".{int(wall % 1 * 1e3):03d}Z"


class FaultLog:
    """The persisted history: ``load()`` at start, ``add()`` per fault, ``flush()`` often."""

    def __init__(self, path: Path, keep: int = KEEP) -> None:
        self.path, self.keep = Path(path), keep
        self.records: list[dict] = []
        self.run = _iso(time.time())  # this run's id: when its service started
        self.dirty = False
        self.written = -math.inf
        self.error = ""  # why the file could not be read or written (shown in status)

    def load(self) -> str:
        """Read the earlier runs' records; "" or a one-line reason they were not (the daemon
        starts either way, with an empty history, and keeps the bad file as NAME.bad)."""
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return ""
        except OSError as exc:
            self.error = f"{self.path}: {exc.strerror or exc}"
            return self.error
        try:
            if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_FILE:
                raise ValueError(f"not a regular file of at most {MAX_FILE} bytes")
            data = json.loads(self.path.read_bytes())
            records = data["faults"] if isinstance(data, dict) else None
            if not isinstance(records, list) or not all(isinstance(r, dict) and "code" in r for r in records):
                raise ValueError("no list of fault records")
        except (OSError, ValueError, KeyError) as exc:
            self.error = f"{self.path}: unreadable fault history ({str(exc)[:80]}), kept as {self.path.name}.bad"
            try:
                os.replace(self.path, self.path.with_name(self.path.name + ".bad"))
            except OSError:
                pass
            return self.error
        self.records = records[-self.keep:]
        return ""

    def add(self, fields: dict, wall: float) -> dict:
        """One fault from the loop (FaultRecord.as_dict()), stamped with wall time and run."""
        rec = {k: fields.get(k) for k in FIELDS}
        rec.update(time=_iso(wall), run=self.run)
        self.records.append(rec)
        del self.records[:-self.keep]
        self.dirty = True
        return rec

    def earlier(self) -> list[dict]:
        """The records of earlier runs (oldest first)."""
        return [r for r in self.records if r.get("run") != self.run]

    def summary(self) -> dict:
        earlier = self.earlier()
        last = earlier[-1] if earlier else None
        return {"file": str(self.path), "earlier": len(earlier), "this_run": len(self.records) - len(earlier),
                "last_earlier": None if last is None else {k: last.get(k) for k in ("time", "code", "name", "message")},
                "error": self.error}

    def flush(self, now: float, force: bool = False) -> str:
        """Write the file if it changed and WRITE_PERIOD has passed (or ``force``); "" or why not."""
        if not self.dirty or (not force and now - self.written < WRITE_PERIOD):
            return ""
        self.dirty, self.written = False, now
        try:
            write_atomic(self.path, json.dumps({"version": 1, "faults": self.records}, indent=1).encode() + b"\n")
        except OSError as exc:
            self.error = f"cannot write {self.path}: {exc.strerror or exc}"
            return self.error
        self.error = ""
        return ""


def write_atomic(path: Path, data: bytes, mode: int = 0o640) -> None:
    """Replace ``path`` by ``data`` so that a reader, or a crash, sees the old file or the new
    one, never a part: a temporary file beside it, fsync, rename, fsync of the directory."""
    path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
