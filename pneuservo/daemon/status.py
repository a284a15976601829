"""The status block of `ctl status`: raw numbers from the loop, built into a dict by the service.

At 10 Hz the loop takes a snapshot: flat tuples of the raw values the tables below name,
and the rig's counters (the drive's half one cycle, ``drive_values()``, the rest the next,
``complete()``, so that no cycle pays for all of it), and publishes it in a shared-memory ``Slot`` (no system call,
nothing for the service to wake up for). Nothing is formatted and no percentile is computed
on the loop's side: the service reads the latest snapshot when a client asks and
``build()``s the block, with the loop's statistics ('loop') from the shared-memory LoopStats
(pneuservo.daemon.stats). The drive's command replies (``Drive.status()``) come from the
same DRIVE table.

Adding a status field is one line: its name and how to read it, in DRIVE (from the Drive,
top level of the block) or RIG (from the Rig, under 'rig'). How to read it is a dotted
attribute path (read by one operator.attrgetter call for the whole table, in C) or, where a
value needs a test, a function. Either runs in the loop, so it reads, never computes. Every
counter in ``Rig.stats`` appears under 'rig' by itself.
"""

from __future__ import annotations

import mmap
import os
import pickle
import struct
from multiprocessing import shared_memory
from operator import attrgetter
from pathlib import Path
from typing import Any, Callable

Getter = str | Callable[[Any], Any]

DRIVE: tuple[tuple[str, Getter], ...] = (
    ("state", "state.value"),
    ("controller", "kind"),
    ("mode", "gen.mode.value"),
    ("fault", lambda d: int(d.latched.code) if d.latched is not None else 0),
    ("fault_message", lambda d: d.latched.message if d.latched is not None else ""),
    ("active_faults", lambda d: [r.code.name.lower() for r in d.active_faults()]),
    ("x", "x"),
    ("x_ref", "out.x_ref"),
    ("target", "gen.target"),
    ("u", "u"),
    ("x1", "x1"),
    ("x2", "x2"),
    ("x3", "x3"),
    ("motion_done", "out.motion_done"),
    ("position_rejected", "supervisor.jump.rejected"),
    # MDSC's estimates (docs/control.md section 4.2; NaN under another law), SI
    ("th1", "out.th1"),
    ("th2", "out.th2"),
    ("th3", "out.th3"),
    ("d0", "out.d0"),
    ("beta", "out.beta"),
    ("D", "out.D"),
    # the control path's valve (pneuservo.actuation): +1 A, -1 B; switchings since start-up
    ("valve", "out.valve"),
    ("valve_switchings", "out.valve_switchings"),
    ("valve_switchings_per_s", lambda d: d.valve_rate()),
)

RIG: tuple[tuple[str, Getter], ...] = (
    ("x", "sample.x"),
    ("age", "sample.age"),
    ("state", "state.value"),
    ("voltage", "last_voltage"),
    ("valve", lambda r: float(r.last_valve)),
    ("refused", lambda r: r.refusals()),  # frames refused by reason: crc, mac, replay, gap, stale, malformed, bus_error
)

# The SI unit of each field that has one, for `ctl status` (a field not listed is a count, a
# flag or a name). Loop latencies ("wake_p99", ...) are in s.
UNITS: dict[str, str] = {"x": "m", "x_ref": "m", "target": "m", "u": "Pa gauge", "x1": "m", "x2": "m/s",
                         "x3": "m/s^2", "age": "s", "voltage": "V", "duration": "s"}
LATENCY = ("_p50", "_p99", "_p999", "_max")


def unit(section: str, name: str) -> str | None:
    """The SI unit of status field ``name`` in ``section`` ('' for the top level, 'rig', 'loop')."""
    if section == "loop":
        return "s" if name.endswith(LATENCY) else None
    return UNITS.get(name)


class _Table:
    """A table's getters as one attrgetter for the attribute paths and the functions apart;
    ``names`` in the order ``values()`` returns them."""

    def __init__(self, table: tuple[tuple[str, Getter], ...]) -> None:
        paths = [(n, g) for n, g in table if isinstance(g, str)]
        funcs = [(n, g) for n, g in table if not isinstance(g, str)]
        self.names = tuple(n for n, _ in paths + funcs)
        get = attrgetter(*(g for _, g in paths)) if paths else (lambda obj: ())
        self._paths = get if len(paths) != 1 else (lambda obj: (get(obj),))
        self._funcs = tuple(g for _, g in funcs)

    def values(self, obj: Any) -> tuple:
        return self._paths(obj) + tuple([f(obj) for f in self._funcs])


_DRIVE = _Table(DRIVE)
_RIG = _Table(RIG)


def drive_dict(drive: Any) -> dict[str, Any]:
    """The drive's part of the status, as its command replies carry it."""
    return dict(zip(_DRIVE.names, _DRIVE.values(drive)))


def drive_values(drive: Any) -> tuple:
    """The drive's half of a snapshot (the loop takes it one cycle before the rest)."""
    return _DRIVE.values(drive)


def complete(drive: tuple, rig: Any) -> tuple:
    """A whole snapshot from the drive's half: (drive values, rig values, rig counters), raw."""
    return drive, _RIG.values(rig), rig.stats


def snapshot(drive: Any, rig: Any) -> tuple:
    """The loop's side at once: (drive values, rig values, rig counters), raw."""
    return complete(_DRIVE.values(drive), rig)


def build(snap: tuple, stats: Any = None) -> dict[str, Any]:
    """The service's side: the status block from a snapshot and the loop's LoopStats (or a
    reader attached to it); without stats, no 'loop' entry."""
    drive, rig, counters = snap
    d = dict(zip(_DRIVE.names, drive))
    d["rig"] = {**dict(zip(_RIG.names, rig)), **counters}
    if stats is not None:
        d["loop"] = stats.brief()
    return d


class Slot:
    """The latest status snapshot in shared memory: one writer (the loop), readers anywhere.

    The writer makes the sequence count odd, writes the pickle, its length and the time,
    and makes the count even again; a reader that sees an odd count, or a count that changed
    while it copied, reads again (a seqlock). A snapshot larger than the slot is refused and
    counted by the caller. Created by the loop, attached read-only by name."""

    HEADER = struct.Struct("<qdQ")  # sequence, time (CLOCK_MONOTONIC, s), length

    def __init__(self, shm: shared_memory.SharedMemory | None, buf: Any, name: str) -> None:
        self._shm, self._buf, self.name = shm, buf, name
        self.capacity = len(buf) - self.HEADER.size
        self._seq = 0

    @classmethod
    def create(cls, size: int = 1 << 16) -> "Slot":
        shm = shared_memory.SharedMemory(create=True, size=size)
        os.chmod(Path("/dev/shm") / shm.name.lstrip("/"), 0o640)  # readable as the telemetry ring is
        cls.HEADER.pack_into(shm.buf, 0, 0, 0.0, 0)
        return cls(shm, shm.buf, shm.name.lstrip("/"))

    @classmethod
    def attach(cls, name: str) -> "Slot":
        """Mapped from /dev/shm directly (as telemetry.Ring.attach, for the resource tracker)."""
        fd = os.open(Path("/dev/shm") / name.lstrip("/"), os.O_RDONLY)
        try:
            m = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        return cls(None, m, name)

    def publish(self, snap: Any, t: float) -> bool:
        """Write ``snap`` (taken at monotonic time ``t``); False if it does not fit."""
        data = pickle.dumps(snap, protocol=pickle.HIGHEST_PROTOCOL)
        n = len(data)
        if n > self.capacity:
            return False
        buf, h = self._buf, self.HEADER
        seq = self._seq + 1
        struct.pack_into("<q", buf, 0, seq)  # odd: being written
        buf[h.size:h.size + n] = data
        self._seq = seq + 1
        h.pack_into(buf, 0, seq + 1, t, n)
        return True

    def read(self) -> tuple[Any, float] | None:
        """(the latest snapshot, its time), or None if none was published yet."""
        buf, h = self._buf, self.HEADER
        for _ in range(1000):
            seq, t, n = h.unpack_from(buf, 0)
            if seq == 0:
                return None
            if seq % 2:
                continue
            data = bytes(buf[h.size:h.size + n])
            if h.unpack_from(buf, 0)[0] == seq:
                return pickle.loads(data), t  # noqa: S301 - the loop's own pickle
        return None

    def close(self) -> None:
        """The creator unlinks the segment; a reader's mapping stays valid until it closes."""
        shm, self._shm = self._shm, None
        buf, self._buf = self._buf, None
        if shm is not None:
            shm.close()
            shm.unlink()
        elif buf is not None:
            buf.close()
