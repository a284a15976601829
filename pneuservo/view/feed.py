"""The view's data side: the telemetry ring, read and decimated, and the hub the pages wait on.

``Feed`` attaches the daemon's shared-memory ring read-only (telemetry.Ring.attach: a plain
read-only mapping, no lock, nothing the loop ever waits on; the loop does not know a
reader exists) and, every ``interval`` s, takes what the loop pushed since the last look.
``Decimator`` turns each ``factor`` records into one display row: the mean of the signals
(a boxcar before the down-sampling, so sensor noise does not alias into the plot) and the
maximum of the loop's wake latency and compute time (a scope of jitter must never hide a
spike). Rows go to the ``Hub`` as chunks, already JSON-encoded once for every page.

A ring that ends (the daemon stopped) or is replaced (a new daemon, a new ring name from
its status) starts a new epoch: pages drop what they hold and start over.
"""

from __future__ import annotations

import collections
import json
import threading
from typing import Any

import numpy as np

from pneuservo.daemon.telemetry import RECORD, Ring, TelemetryError

# display column -> decimals kept on the wire (SI units: 0.1 um, 1 Pa, 0.1 mV, 0.1 us)
COLUMNS = {"t": 4, "x_ref": 7, "x": 7, "e": 7, "u": 0, "voltage": 4, "p1": 0, "p2": 0, "state": 0,
           "wake": 7, "compute": 7, "overruns": 0}
MEAN = ("t", "x_ref", "x", "e", "u", "voltage", "p1", "p2")
MAX = ("wake", "compute")
LAST = ("state", "overruns")


class Decimator:
    """``factor`` records in, one row out; a partial bucket waits for the next call."""

    def __init__(self, factor: int) -> None:
        if factor < 1:
            raise ValueError(f"decimation factor must be at least 1, got {factor}")
        self.factor = factor
        self._rest = np.empty(0, RECORD)

    def reset(self) -> None:
        self._rest = np.empty(0, RECORD)

    def push(self, records: np.ndarray) -> dict[str, np.ndarray] | None:
        """The rows of the complete buckets (column -> array), or None if there is none yet."""
        rec = np.concatenate((self._rest, records)) if self._rest.size else records
        n = rec.size // self.factor * self.factor
        self._rest = rec[n:].copy()
        if n == 0:
            return None
        r = rec[:n]
        shape = (n // self.factor, self.factor)
        cols = {"t": r["t"], "x_ref": r["x_ref"], "x": r["x"], "e": r["x"] - r["x_ref"], "u": r["u"],
                "voltage": r["voltage"], "p1": r["p1"], "p2": r["p2"]}
        out = {k: v.reshape(shape).mean(axis=1) for k, v in cols.items()}
        out["wake"] = r["wake_latency"].reshape(shape).max(axis=1)
        out["compute"] = (r["t_read"] + r["t_control"] + r["t_write"]).reshape(shape).max(axis=1)
        for k in LAST:
            out[k] = r[k].reshape(shape)[:, -1]
        return out


def encode_rows(rows: dict[str, np.ndarray]) -> dict[str, list]:
    """Columns as JSON-ready lists, rounded to what a plot can show; non-finite -> None."""
    out: dict[str, list] = {}
    for k, decimals in COLUMNS.items():
        v = np.round(rows[k], decimals)
        if decimals == 0:
            lst = [int(a) if a == a and abs(a) != float("inf") else None for a in v.tolist()]
        else:
            lst = v.tolist()
            if not np.isfinite(v).all():
                lst = [a if a == a and abs(a) != float("inf") else None for a in lst]
        out[k] = lst
    return out


class Hub:
    """What the pages are sent: telemetry chunks (bounded history), the daemon's status and
    fault history, each with a version; ``cond`` wakes the waiting page streams."""

    def __init__(self, history: float) -> None:
        self.history = history  # s of decimated telemetry kept for a page that connects
        self.cond = threading.Condition()
        self.chunks: collections.deque[tuple[int, float, dict]] = collections.deque()  # (id, first t, rows)
        self.chunk_id = 0
        self.epoch = 0
        self.status: dict = {}
        self.status_ver = 0
        self.faults: dict = {}
        self.faults_ver = 0
        self.closed = False

    def add_chunk(self, cols: dict[str, list]) -> None:
        with self.cond:
            self.chunk_id += 1
            t_last = cols["t"][-1]
            self.chunks.append((self.chunk_id, cols["t"][0], cols))
            # keep at least `history` s: drop the oldest only while the rest still covers it
            while len(self.chunks) > 1 and self.chunks[1][1] <= t_last - self.history:
                self.chunks.popleft()
            self.cond.notify_all()

    def new_epoch(self) -> None:
        with self.cond:
            self.epoch += 1
            self.chunks.clear()
            self.cond.notify_all()

    def set_status(self, status: dict) -> None:
        with self.cond:
            self.status = status
            self.status_ver += 1
            self.cond.notify_all()

    def set_faults(self, faults: dict) -> None:
        with self.cond:
            self.faults = faults
            self.faults_ver += 1
            self.cond.notify_all()

    def since(self, chunk_id: int) -> tuple[int, int, dict[str, list] | None]:
        """(epoch, newest chunk id, the rows after ``chunk_id`` merged into one set of columns)."""
        with self.cond:
            parts = [c for i, _, c in self.chunks if i > chunk_id]
            newest, epoch = self.chunk_id, self.epoch
        if not parts:
            return epoch, newest, None
        if len(parts) == 1:
            return epoch, newest, parts[0]
        return epoch, newest, {k: [a for p in parts for a in p[k]] for k in COLUMNS}

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()


class Feed(threading.Thread):
    """Reads the ring every ``interval`` s into the hub; ``use(name)`` (re)attaches when the
    daemon's status names a (new) ring."""

    def __init__(self, hub: Hub, factor: int, interval: float = 0.05) -> None:
        super().__init__(name="pneuservo-view-feed", daemon=True)
        self.hub, self.interval = hub, interval
        self.decimator = Decimator(factor)
        self.ring: Ring | None = None
        self.cursor = 0
        self.error = ""  # why there is no telemetry, for the page
        self._want: str | None = None
        self._ended: str | None = None
        self._lock = threading.Lock()
        self._halt = threading.Event()

    def use(self, name: str | None) -> None:
        with self._lock:
            self._want = name or None

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        try:
            while not self._halt.wait(self.interval):
                self.poll()
        finally:
            self._detach()

    def poll(self) -> int:
        """One look at the ring; the number of records taken."""
        with self._lock:
            want = self._want
        ring = self.ring
        if ring is not None and (want != ring.name or ring.ended):
            self._drain(ring)  # the last records of a stopped daemon still belong on the plot
            if ring.ended:
                self._ended = ring.name  # its file may linger until the service lets go: not again
            self._detach()
            ring = None
        if ring is None and want is not None and want != self._ended:
            try:
                ring = self.ring = Ring.attach(want)
            except (TelemetryError, OSError, ValueError) as exc:
                self.error = f"telemetry: {exc}"  # tried again at the next look
                return 0
            self.error = ""
            self.cursor = ring.oldest()
            self.decimator.reset()
            self.hub.new_epoch()
        return self._drain(ring) if ring is not None else 0

    def _drain(self, ring: Ring) -> int:
        records, self.cursor = ring.read_since(self.cursor)
        if not records.size:
            return 0
        rows = self.decimator.push(records)
        if rows is not None:
            self.hub.add_chunk(encode_rows(rows))
        return int(records.size)

    def _detach(self) -> None:
        if self.ring is not None:
            self.ring.close()
            self.ring = None


def dumps(obj: Any) -> str:
    """Compact strict JSON (the page's parser takes no NaN)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)
