"""The status block of `ctl status`: raw numbers from the loop, built into a dict by the service.

At 10 Hz the loop takes a ``snapshot()``: flat tuples of the raw values the tables below
name, and the rig's counters, which it pickles to the service. Nothing is formatted and
no percentile is computed on the loop's side: the service ``build()``s the block, with the
loop's statistics ('loop') read from the shared-memory LoopStats (pneuservo.daemon.stats).
The drive's command replies (``Drive.status()``) come from the same DRIVE table.

Adding a status field is one line: its name and how to read it, in DRIVE (from the Drive,
top level of the block) or RIG (from the Rig, under 'rig'). A getter returns a number, a
short string or a small list of them: it runs in the loop, so it reads, never computes.
Every counter in ``Rig.stats`` appears under 'rig' by itself.
"""

from __future__ import annotations

from typing import Any, Callable

DRIVE: tuple[tuple[str, Callable[[Any], Any]], ...] = (
    ("state", lambda d: d.state.value),
    ("controller", lambda d: d.kind),
    ("mode", lambda d: d.gen.mode.value),
    ("fault", lambda d: int(d.latched.code) if d.latched is not None else 0),
    ("fault_message", lambda d: d.latched.message if d.latched is not None else ""),
    ("active_faults", lambda d: [r.code.name.lower() for r in d.active_faults()]),
    ("x", lambda d: d.x),
    ("x_ref", lambda d: d.out.x_ref),
    ("target", lambda d: d.gen.target),
    ("u", lambda d: d.u),
    ("x1", lambda d: d.x1),
    ("x2", lambda d: d.x2),
    ("x3", lambda d: d.x3),
    ("motion_done", lambda d: d.out.motion_done),
    ("position_rejected", lambda d: d.supervisor.jump.rejected),
    # MDSC's estimates (docs/control.md section 4.2; NaN under another law), SI
    ("th1", lambda d: d.out.th1),
    ("th2", lambda d: d.out.th2),
    ("th3", lambda d: d.out.th3),
    ("d0", lambda d: d.out.d0),
    ("beta", lambda d: d.out.beta),
    ("D", lambda d: d.out.D),
    # the control path's valve (pneuservo.actuation): +1 A, -1 B; switchings since start-up
    ("valve", lambda d: d.out.valve),
    ("valve_switchings", lambda d: d.out.valve_switchings),
    ("valve_switchings_per_s", lambda d: d.valve_rate()),
)

RIG: tuple[tuple[str, Callable[[Any], Any]], ...] = (
    ("x", lambda r: r.sample.x),
    ("age", lambda r: r.sample.age),
    ("state", lambda r: r.state.value),
    ("voltage", lambda r: r.last_voltage),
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


_DRIVE_NAMES = tuple(name for name, _ in DRIVE)
_DRIVE_GET = tuple(get for _, get in DRIVE)
_RIG_NAMES = tuple(name for name, _ in RIG)
_RIG_GET = tuple(get for _, get in RIG)


def drive_values(drive: Any) -> tuple:
    return tuple([get(drive) for get in _DRIVE_GET])


def drive_dict(drive: Any) -> dict[str, Any]:
    """The drive's part of the status, as its command replies carry it."""
    return dict(zip(_DRIVE_NAMES, drive_values(drive)))


def snapshot(drive: Any, rig: Any) -> tuple:
    """The loop's side, at 10 Hz: (drive values, rig values, rig counters), raw."""
    return drive_values(drive), tuple([get(rig) for get in _RIG_GET]), rig.stats


def build(snap: tuple, stats: Any = None) -> dict[str, Any]:
    """The service's side: the status block from a snapshot and the loop's LoopStats (or a
    reader attached to it); without stats, no 'loop' entry."""
    drive, rig, counters = snap
    d = dict(zip(_DRIVE_NAMES, drive))
    d["rig"] = {**dict(zip(_RIG_NAMES, rig)), **counters}
    if stats is not None:
        d["loop"] = stats.brief()
    return d
