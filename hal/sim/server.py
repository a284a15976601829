"""The emulated DSP as its own process: its own 1 kHz clock, over a DSP-side link.

``Server.run`` paces the DSP with a ``Pacer`` (absolute deadlines t0 + k dt: sleep until
shortly before each, which is clock_nanosleep on Linux, then spin the rest). Each period it
polls the link, hands every message to the DSP, ticks it once and sends what it emits. A
late period is caught up by running the next ones back to back, so the sensor rate stays
1 kHz on average; more than ``MAX_LAG`` periods behind (the process was suspended), the
clock re-anchors and the skipped periods count as ``overruns``. No threads: the signal
handler only sets the stop flag. With an ``events`` file, the DSP's events (injections, state
changes, safe requests) go there as JSON lines with the CLOCK_MONOTONIC time of the period
that saw them. With a ``control`` file descriptor (sim-plant --inject-stdin), the bench's own
hand on the DSP: one injection a line ('KIND[:MAGNITUDE[:DURATION[:FREQUENCY]]]'), read without
blocking once a period and taken by the DSP directly, not over the bus (whose E2E refuses a
second sender).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from typing import IO, Any, Callable

from hal.link import Link
from hal.messages import DspState, Valve
from hal.protocol.can_codec import refusals
from hal.sim.dsp import EmulatedDSP, parse_inject

SPIN = 150e-6  # [s] spun before each deadline; time.sleep wakes up to ~100 us late
MAX_LAG = 500  # periods behind before the clock re-anchors instead of catching up


def link_drops(stats: dict[str, int]) -> int:
    """Frames the link refused (every reason of hal.protocol.can_codec.refusals but bus errors)."""
    r = refusals(stats)
    return sum(r.values()) - r["bus_error"]


def set_realtime(priority: int) -> None:
    """Run this process under SCHED_FIFO at ``priority`` (1-99), as a 1 kHz loop should.

    The loop sleeps most of each period, so it cannot starve the machine (and the kernel's
    RT throttling would stop it if it tried). Raises RigError when not permitted.
    """
    import os

    from pneuservo.errors import RigError

    if not 1 <= priority <= 99:
        raise RigError(f"--realtime {priority}: the SCHED_FIFO priority must be in 1..99")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        raise RigError(f"--realtime {priority}: cannot use SCHED_FIFO: {getattr(exc, 'strerror', None) or exc}"
                       " (needs root or CAP_SYS_NICE)") from None


class Pacer:
    """Absolute-deadline pacing at ``period``: sleep to SPIN before each deadline, then spin.

    ``wait()`` returns when period k is due. A late period does not move the later
    deadlines (they run back to back until caught up); more than ``max_lag`` periods late,
    the deadlines re-anchor and the skipped periods are counted in ``overruns``.
    """

    def __init__(self, period: float, clock: Callable[[], float] = time.monotonic,
                 spin: float = SPIN, max_lag: int = MAX_LAG) -> None:
        self.period = period
        self.clock = clock
        self.spin = spin
        self.max_lag = max_lag
        self.t0 = clock()
        self.k = 0
        self.overruns = 0
        self.max_late = 0.0

    @property
    def elapsed(self) -> float:
        """Scheduled time [s] of the current period since the start."""
        return self.k * self.period

    def wait(self) -> float:
        """Wait for the next period's deadline; return how late [s] the previous one ended."""
        clock = self.clock
        late = clock() - (self.t0 + self.k * self.period)
        if late > self.max_late:
            self.max_late = late
        if late > self.max_lag * self.period:
            skipped = int(late / self.period)
            self.overruns += skipped
            self.k += skipped
        self.k += 1
        deadline = self.t0 + self.k * self.period
        wait = deadline - clock()
        if wait > self.spin:
            time.sleep(wait - self.spin)
        while clock() < deadline:
            pass
        return late


class Server:
    """Runs ``dsp`` on a wall clock over ``link`` (role 'dsp') until stopped or ``duration``."""

    def __init__(self, dsp: EmulatedDSP, link: Link, clock: Callable[[], float] = time.monotonic,
                 events: IO[str] | None = None) -> None:
        self.dsp = dsp
        self.link = link
        self.clock = clock
        self.events = events
        self.control: int | None = None
        self._control_buf = b""
        self.stop = False
        self.pacer: Pacer | None = None
        self.applied_max_voltage = 0.0  # the highest voltage applied while ACTIVE
        self.applied_ticks = [0, 0]  # ticks ACTIVE with the valve at B, at A
        # ticks ACTIVE at exactly ``watch_voltage`` [V]: the bench's forged commands carry it
        self.watch_voltage = math.nan
        self.applied_watch_ticks = 0
        self.t_last_cmd = math.nan
        self.watchdog_at = math.nan  # seconds from start at which the watchdog last tripped

    def request_stop(self, *_: Any) -> None:
        self.stop = True

    def run(self, duration: float | None = None) -> dict[str, Any]:
        dsp, link = self.dsp, self.link
        status_ticks = dsp.status_ticks
        pacer = self.pacer = Pacer(dsp.dt, self.clock)
        end = math.inf if duration is None else duration
        trips = dsp.watchdog_trips
        while not self.stop and pacer.elapsed < end:
            pacer.wait()
            for msg in link.poll():
                dsp.on_message(msg)
            if self.control is not None:
                self._poll_control()
            if pacer.k % status_ticks == status_ticks - 1:
                dsp.link_bad = link_drops(link.stats)
            for msg in dsp.tick():
                link.send(msg)
            if dsp.events and self.events is not None:
                self._write_events(self.clock())
            if dsp.state == DspState.ACTIVE:  # what the outputs did: garbage must never show here
                if dsp.voltage > self.applied_max_voltage:
                    self.applied_max_voltage = dsp.voltage
                if dsp.voltage == self.watch_voltage:
                    self.applied_watch_ticks += 1
                self.applied_ticks[dsp.valve] += 1
            if dsp.watchdog_trips != trips:
                trips = dsp.watchdog_trips
                self.watchdog_at = pacer.elapsed
        return self.summary(pacer.elapsed)

    def _poll_control(self) -> None:
        try:
            data = os.read(self.control, 4096)
        except BlockingIOError:
            return
        if not data:  # the bench closed it
            self.control = None
            return
        lines = (self._control_buf + data).split(b"\n")
        self._control_buf = lines.pop()
        for line in lines:
            if not line.strip():
                continue
            try:
                self.dsp.inject(parse_inject(line.decode()))
            except (KeyError, ValueError, UnicodeDecodeError) as exc:
                print(f"sim-plant: injection {line[:60]!r} refused: {exc}", file=sys.stderr, flush=True)

    def _write_events(self, t: float) -> None:
        """The DSP's new events, at ``t`` [s, CLOCK_MONOTONIC]: when this period's messages and
        tick were done (tens of us after the injection was taken)."""
        events = self.dsp.events
        while events:
            tick, what = events.popleft()
            self.events.write(json.dumps({"t": t, "tick": tick, "event": what}) + "\n")
        self.events.flush()

    def summary(self, elapsed: float) -> dict[str, Any]:
        dsp = self.dsp
        return {
            "elapsed": round(elapsed, 6), "ticks": dsp.ticks, "seq": dsp.seq,
            "overruns": self.pacer.overruns if self.pacer else 0,
            "max_late_ms": round(self.pacer.max_late * 1e3, 3) if self.pacer else 0.0, "state": dsp.state.name,
            "voltage": dsp.voltage, "valve": Valve(dsp.valve).name, "safe_valve": dsp.safe_valve.name,
            "rx_ok": dsp.rx_ok, "rx_bad": dsp.rx_bad, "link_drops": link_drops(self.link.stats),
            "watchdog_trips": dsp.watchdog_trips, "watchdog_at": self.watchdog_at,
            "applied_max_voltage": self.applied_max_voltage, "applied_watch_ticks": self.applied_watch_ticks,
            "applied_ticks": {"B": self.applied_ticks[0], "A": self.applied_ticks[1]},
            "x": dsp.plant.states[0], "refused": refusals(self.link.stats), "link": self.link.stats,
        }


def serve(dsp: EmulatedDSP, link: Link, duration: float | None = None,
          events: IO[str] | None = None, watch_voltage: float = math.nan,
          control: int | None = None) -> dict[str, Any]:
    """Run until SIGTERM/SIGINT or ``duration``; restores the previous signal handlers."""
    server = Server(dsp, link, events=events)
    server.watch_voltage = watch_voltage
    if control is not None:
        os.set_blocking(control, False)
        server.control = control
    old = {s: signal.signal(s, server.request_stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return server.run(duration)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
