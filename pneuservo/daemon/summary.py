"""The figures of a whole run, and the short block `pneuservo run` ends with on stderr.

``RunFigures`` is fed once a cycle by the loop (a few float operations, no allocation worth the
name) with the tracking error while the drive is enabled. Its ``as_dict``, with the drive's
valve switchings, goes into the run's final JSON under "tracking".

``human(final)`` renders the final JSON as a few lines a user reads. Each line is one function
of the final dict in LINES, in order; a part of the daemon that adds figures to the final dict
(valve switch counts, bus refusal counters, ...) adds its line with ``@line``, and a line
whose figures are absent prints nothing.
"""

from __future__ import annotations

import math
from typing import Callable

LINES: list[Callable[[dict], str | None]] = []


def line(fn: Callable[[dict], str | None]) -> Callable[[dict], str | None]:
    LINES.append(fn)
    return fn


class RunFigures:
    """Tracking error x - x_ref while enabled [m] over a run; the valve's switchings are the
    drive's own count (pneuservo.daemon.drive), given at the end."""

    __slots__ = ("n", "sq", "max", "period")

    def __init__(self, period: float) -> None:
        self.period = period
        self.n, self.sq, self.max = 0, 0.0, 0.0

    def cycle(self, enabled: bool, error: float) -> None:
        if enabled and error == error:  # NaN != NaN: a cycle without a position is not counted
            self.n += 1
            self.sq += error * error
            if abs(error) > self.max:
                self.max = abs(error)

    def as_dict(self, valve_switchings: int) -> dict:
        """The valve's rate is per second enabled, as the tracking figures (the valve holds still
        while disabled: over the whole run, an hour disabled would hide any chatter)."""
        enabled = self.n * self.period
        return {"enabled_time": enabled,
                "rms_error": math.sqrt(self.sq / self.n) if self.n else None,
                "max_error": self.max if self.n else None,
                "valve_switches": valve_switchings,
                "valve_switches_per_s": valve_switchings / enabled if enabled > 0 else None}


def human(final: dict) -> str:
    """The block for stderr: one line per figure that the run produced."""
    return "\n".join(s for s in (fn(final) for fn in LINES) if s)


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.3g} mm"


@line
def _header(f: dict) -> str:
    return f"pneuservo run: stopped after {f.get('t', 0.0):.1f} s ({f.get('reason', '?')}), drive {f.get('state', '?')}"


@line
def _tracking(f: dict) -> str | None:
    tr = f.get("tracking")
    if not tr:
        return None
    if not tr.get("enabled_time"):
        return "  tracking: the drive was never enabled"
    return (f"  tracking while enabled ({tr['enabled_time']:.1f} s): RMS error {_mm(tr['rms_error'])}, "
            f"max {_mm(tr['max_error'])}")


@line
def _valve(f: dict) -> str | None:
    tr = f.get("tracking")
    if not tr or tr.get("valve_switches_per_s") is None:
        return None
    return f"  valve: {tr['valve_switches']} switchings, {tr['valve_switches_per_s']:.3g} a second enabled"


@line
def _loop(f: dict) -> str | None:
    lp = f.get("loop")
    if not lp:
        return None
    wl = (lp.get("wake_latency") or {}).get("p99")
    late = f", wake latency p99 {wl * 1e6:.0f} us" if isinstance(wl, (int, float)) else ""
    return f"  loop: {lp.get('cycles', 0)} cycles, {lp.get('overruns', 0)} overruns{late}"


@line
def _faults(f: dict) -> str:
    faults = f.get("faults") or []
    if not faults:
        return "  faults: none"
    names = ", ".join(f"{x.get('code')} {x.get('name')}" for x in faults[:5])
    more = f" and {len(faults) - 5} more" if len(faults) > 5 else ""
    return f"  faults: {len(faults)}: {names}{more}"


@line
def _recording(f: dict) -> str:
    rec = f.get("recording")
    if not rec:  # the loop never hears of ctl record's files: the service logs them (record_stop)
        return "  recording: none from --record"
    created = f" (created {rec['created']})" if rec.get("created") else ""
    return f"  recording: {rec['path']}{created}"


@line
def _bus(f: dict) -> str | None:
    refused = (f.get("rig") or {}).get("refused") or {}
    parts = [f"{k} {v}" for k, v in refused.items() if v]
    return f"  bus frames refused: {', '.join(parts)}" if parts else None
