"""The status block of `ctl status`: raw numbers from the loop, built into a dict by the service.

At 10 Hz the loop takes a snapshot (``Snapshot``, the drive's half in one cycle's
housekeeping, the rig's in the next): the numbers the tables below name, read by one
attrgetter each for the drive and the rig, and the rig's and the link's counters as they stand, packed by one precompiled struct into the
fixed-size numbers of a shared-memory ``Slot`` (no system call, no pickle, nothing for the
service to wake up for). The names, messages and lists (TEXT fields) change only with the
drive's state, law, mode, target, latched or active faults or the rig's state: the snapshot
compares those (in C) and reads and pickles the text part only when one changed. Nothing is
formatted and no percentile is computed on the loop's side: the service reads the latest
snapshot when a client asks and ``build()``s the block, with the loop's statistics ('loop')
from the shared-memory LoopStats (pneuservo.daemon.stats). The drive's command replies
(``Drive.status()``) decode the same DRIVE table.

Adding a status field is one line: its name, how to read it and its kind, in DRIVE (from
the Drive, top level of the block) or RIG (from the Rig, under 'rig'). A NUM, INT or FLAG
field is a dotted attribute path; a TEXT field a path or, where a value needs a test, a
function (a TEXT field that can change without one of the drive's keys changing must add
its cause to ``_DRIVE_KEY``). Every counter in ``Rig.stats`` appears under 'rig' by itself.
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

from hal.protocol.can_codec import refusals

Getter = str | Callable[[Any], Any]
NUM, INT, FLAG, TEXT = "num", "int", "flag", "text"  # how a field travels (see the module doc)

# (name, how to read it, kind). NUM, INT and FLAG fields are attribute paths, read by one
# attrgetter into the fixed-size numbers; TEXT fields (names, messages, lists) are read and
# written only when one of them may have changed (the drive's state, law, mode, target,
# latched fault, active faults, the rig's state). A leading "_" is a number the service needs
# and the block does not show.
DRIVE: tuple[tuple[str, Getter, str], ...] = (
    ("state", "state.value", TEXT),
    ("controller", "kind", TEXT),
    ("mode", "gen.mode.value", TEXT),
    ("fault", "fault_code", INT),  # the drive's own, as state and fault_message: out's is the last cycle's
    ("fault_message", lambda d: d.latched.message if d.latched is not None else "", TEXT),
    ("active_faults", lambda d: [r.code.name.lower() for r in d.active_faults()], TEXT),
    ("x", "x", NUM),
    ("x_ref", "out.x_ref", NUM),
    ("target", "gen.target", TEXT),
    ("u", "u", NUM),
    ("x1", "x1", NUM),
    ("x2", "x2", NUM),
    ("x3", "x3", NUM),
    ("motion_done", "out.motion_done", FLAG),
    ("recovering", "recovering", FLAG),  # enabled outside the end positions: only a move inside
    ("position_rejected", "supervisor.jump.rejected", INT),
    # MDSC's estimates (docs/control.md section 4.2; NaN under another law), SI
    ("th1", "out.th1", NUM),
    ("th2", "out.th2", NUM),
    ("th3", "out.th3", NUM),
    ("d0", "out.d0", NUM),
    ("beta", "out.beta", NUM),
    ("D", "out.D", NUM),
    ("s", "mass_scale", NUM),  # the pressure estimate's mass scale (docs/control.md section 5; NaN while unmeasured)
    # the control path's valve (pneuservo.actuation; its safe position when not driving): +1 A, -1 B; switchings since start-up
    ("valve", "out.valve", INT),
    ("valve_switchings", "out.valve_switchings", INT),
    ("valve_switchings_per_s", None, "rate"),  # from the next three, by switching_rate()
    ("_t", "t", NUM),
    ("_t_enable", "_t_enable", NUM),
    ("_sw0", "_sw0", INT),
)
# What makes the TEXT fields change: compared (by identity first, in C) at every snapshot.
_DRIVE_KEY = attrgetter("state", "kind", "gen.mode", "gen.target", "latched")

RIG: tuple[tuple[str, Getter, str], ...] = (
    ("x", "sample.x", NUM),
    ("age", "sample.age", NUM),
    ("state", "state.value", TEXT),
    ("voltage", "last_voltage", NUM),
    ("valve", "last_valve", NUM),
    # "refused", frames refused by reason (crc, mac, replay, gap, stale, malformed, bus_error),
    # is hal.protocol.can_codec.refusals() of the link's raw counters, which travel as numbers
)
ACTIVE = ("enabled", "quick_stop")  # DriveState values in which the valve's rate is counted


def switching_rate(switchings: int, sw0: int, t: float, t_enable: float, state: str) -> float:
    """Switchings a second of the control path's valve since the last enable (0 when not enabled)."""
    span = t - t_enable
    return (switchings - sw0) / span if state in ACTIVE and span > 0 else 0.0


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
    """A table's NUM/INT/FLAG paths as one attrgetter (``numbers``) and its TEXT getters apart
    (``text``, paths by one attrgetter too)."""

    def __init__(self, table: tuple[tuple[str, Getter, str], ...]) -> None:
        nums = [(n, g, k) for n, g, k in table if k in (NUM, INT, FLAG)]
        texts = [(n, g) for n, g, k in table if k == TEXT]
        self.table = table
        self.num_names = tuple(n for n, _, _ in nums)
        self.ints = frozenset(n for n, _, k in nums if k == INT)
        self.flags = frozenset(n for n, _, k in nums if k == FLAG)
        self.numbers = _getter([g for _, g, _ in nums])
        paths = [(n, g) for n, g in texts if isinstance(g, str)]
        funcs = [(n, g) for n, g in texts if not isinstance(g, str)]
        self.text_names = tuple(n for n, _ in paths + funcs)
        self._paths = _getter([g for _, g in paths])
        self._funcs = tuple(g for _, g in funcs)

    def text(self, obj: Any) -> tuple:
        return self._paths(obj) + tuple([f(obj) for f in self._funcs])

    def decode(self, numbers: tuple, text: tuple) -> dict[str, Any]:
        """The fields in table order, from the raw numbers and texts."""
        got = dict(zip(self.text_names, text))
        for name, v in zip(self.num_names, numbers):
            got[name] = int(v) if name in self.ints else bool(v) if name in self.flags else v
        out = {}
        for name, _, kind in self.table:
            if kind == "rate":
                out[name] = switching_rate(got["valve_switchings"], got["_sw0"], got["_t"], got["_t_enable"],
                                           got["state"])
            elif not name.startswith("_"):
                out[name] = got[name]
        return out


def _getter(paths: list[str]) -> Callable[[Any], tuple]:
    if not paths:
        return lambda obj: ()
    get = attrgetter(*paths)
    return get if len(paths) > 1 else (lambda obj: (get(obj),))


_DRIVE = _Table(DRIVE)
_RIG = _Table(RIG)


def drive_dict(drive: Any) -> dict[str, Any]:
    """The drive's part of the status, as its command replies carry it."""
    return _DRIVE.decode(_DRIVE.numbers(drive), _DRIVE.text(drive))


class Snapshot:
    """The loop's side: at 10 Hz, the raw numbers (one attrgetter for the drive, one for the
    rig, the rig's and the link's counters as they are, all packed in one C call into the
    slot's fixed-size numbers), and the TEXT fields with the counters' names only when they
    may have changed (pickled then, at a state change or a fault, never in steady state).

    In two halves, one cycle's housekeeping each, so no cycle pays for the whole snapshot
    (run cold once in 100 cycles, the whole cost ~30 us): ``take_drive`` reads the drive,
    ``publish_rig`` the rig a cycle later and writes both. ``values`` and ``publish`` do
    both at once."""

    def __init__(self, slot: "Slot") -> None:
        self.slot = slot
        self._key: tuple | None = None
        self._active: set = set()
        self._rig_key: tuple = ()
        self._pack: struct.Struct | None = None
        self._drive: tuple = ()  # the drive's numbers taken last
        self._text: tuple | None = None  # the drive's text part taken last
        self._changed = True  # ... differs from the one published last

    def take_drive(self, drive: Any) -> None:
        """The drive's half: its numbers now, its text part if one of its keys changed."""
        self._drive = _DRIVE.numbers(drive)
        key = _DRIVE_KEY(drive)
        active = drive.supervisor.active
        if key != self._key or active != self._active:
            self._key, self._active = key, set(active)
            self._text = _DRIVE.text(drive)
            self._changed = True

    def rig_values(self, rig: Any) -> tuple[tuple, tuple | None]:
        """The rig's half, with the drive's taken last: (numbers, the text part or None when it
        is unchanged)."""
        counters, link = rig.stats, rig.link.stats
        numbers = self._drive + _RIG.numbers(rig) + tuple(counters.values()) + tuple(link.values())
        # counters are only ever added: a new one changes the length
        rig_key = (rig.state, len(counters), len(link))
        if not self._changed and rig_key == self._rig_key:
            return numbers, None
        self._rig_key, self._changed = rig_key, False
        self._pack = struct.Struct(f"<{len(numbers)}d")
        return numbers, (self._text, _RIG.text(rig), tuple(counters), tuple(link))

    def values(self, drive: Any, rig: Any) -> tuple[tuple, tuple | None]:
        """Both halves at once."""
        self.take_drive(drive)
        return self.rig_values(rig)

    def publish_rig(self, rig: Any, t: float) -> bool:
        """Write the snapshot (the drive's half taken last, the rig's now, at monotonic time
        ``t``); False if it does not fit."""
        numbers, text = self.rig_values(rig)
        return self.slot.publish_numbers(self._pack, numbers, text, t)

    def publish(self, drive: Any, rig: Any, t: float) -> bool:
        """Both halves at once, written at monotonic time ``t``; False if it does not fit."""
        self.take_drive(drive)
        return self.publish_rig(rig, t)


def snapshot(drive: Any, rig: Any) -> tuple:
    """A whole snapshot at once, as the service reads it back: (numbers, text part)."""
    return Snapshot(None).values(drive, rig)  # type: ignore[arg-type]


def build(snap: tuple, stats: Any = None) -> dict[str, Any]:
    """The service's side: the status block from a snapshot (numbers, text part) and the
    loop's LoopStats (or a reader attached to it); without stats, no 'loop' entry."""
    numbers, (drive_text, rig_text, counter_names, link_names) = snap
    nd, nr = len(_DRIVE.num_names), len(_RIG.num_names)
    d = _DRIVE.decode(numbers[:nd], drive_text)
    rig = _RIG.decode(numbers[nd:nd + nr], rig_text)
    counters = numbers[nd + nr:nd + nr + len(counter_names)]
    link = dict(zip(link_names, (int(v) for v in numbers[nd + nr + len(counter_names):])))
    rig["refused"] = refusals(link)
    rig.update(zip(counter_names, (int(v) for v in counters)))
    d["rig"] = rig
    if stats is not None:
        d["loop"] = stats.brief()
    return d


class Slot:
    """The latest status snapshot in shared memory: one writer (the loop), readers anywhere.

    Two parts: up to NUMBERS float64s at a fixed place (the loop's snapshot: ``publish_numbers``)
    and a pickle after them (its text part, written only when given; or a whole object by
    ``publish``, with no numbers). The writer makes the sequence count odd, writes, and makes
    it even again; a reader that sees an odd count, or a count that changed while it copied,
    reads again (a seqlock). A snapshot larger than the slot is refused and counted by the
    caller. Created by the loop, attached read-only by name."""

    HEADER = struct.Struct("<qdQQ")  # sequence, time (CLOCK_MONOTONIC, s), pickle length, numbers
    NUMBERS = 256

    def __init__(self, shm: shared_memory.SharedMemory | None, buf: Any, name: str) -> None:
        self._shm, self._buf, self.name = shm, buf, name
        self._text_at = self.HEADER.size + 8 * self.NUMBERS
        self.capacity = len(buf) - self._text_at
        self._seq = 0
        self._text_len = 0

    @classmethod
    def create(cls, size: int = 1 << 16) -> "Slot":
        shm = shared_memory.SharedMemory(create=True, size=size)
        os.chmod(Path("/dev/shm") / shm.name.lstrip("/"), 0o640)  # readable as the telemetry ring is
        cls.HEADER.pack_into(shm.buf, 0, 0, 0.0, 0, 0)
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

    def publish(self, obj: Any, t: float) -> bool:
        """Write any picklable ``obj`` (taken at monotonic time ``t``) alone; False if it does not fit."""
        return self._write(None, (), pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), t)

    def publish_numbers(self, pack: struct.Struct, numbers: tuple, text: Any, t: float) -> bool:
        """Write ``numbers`` by ``pack`` and, if ``text`` is not None, the text part; else the
        text part written last stays. False if it does not fit."""
        data = None if text is None else pickle.dumps(text, protocol=pickle.HIGHEST_PROTOCOL)
        return self._write(pack, numbers, data, t)

    def _write(self, pack: struct.Struct | None, numbers: tuple, data: bytes | None, t: float) -> bool:
        if len(numbers) > self.NUMBERS or (data is not None and len(data) > self.capacity):
            return False
        buf, h = self._buf, self.HEADER
        seq = self._seq + 1
        struct.pack_into("<q", buf, 0, seq)  # odd: being written
        if pack is not None:
            pack.pack_into(buf, h.size, *numbers)
        if data is not None:
            self._text_len = len(data)
            buf[self._text_at:self._text_at + len(data)] = data
        self._seq = seq + 1
        h.pack_into(buf, 0, seq + 1, t, self._text_len, len(numbers))
        return True

    def read(self) -> tuple[Any, float] | None:
        """(the latest snapshot, its time), or None if none was published yet: the object given
        to ``publish``, or (numbers, text part) of ``publish_numbers``."""
        buf, h = self._buf, self.HEADER
        for _ in range(1000):
            seq, t, n, count = h.unpack_from(buf, 0)
            if seq == 0:
                return None
            if seq % 2:
                continue
            numbers = struct.unpack_from(f"<{count}d", buf, h.size)
            data = bytes(buf[self._text_at:self._text_at + n])
            if h.unpack_from(buf, 0)[0] == seq:
                obj = pickle.loads(data)  # noqa: S301 - the loop's own pickle
                return (obj if not count else (numbers, obj)), t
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
