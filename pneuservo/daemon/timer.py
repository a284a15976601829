"""The fixed-rate clock of the loop: absolute deadlines on CLOCK_MONOTONIC, overruns, re-phasing.

Deadlines are ``t0 + k * period`` (integer nanoseconds), never ``last wake + period``, so
the loop does not drift whatever the wake-up latency. ``Timer.wait()`` sleeps until the
next deadline through a sleep policy and records the wake latency (wake - deadline) and
the sleep's own return latency (``sleep_latency``: when the sleep returned, against the time
it was asked to end, before any spin: the figure cyclictest measures).

An overrun is a cycle that cannot run on its slot:
- the previous cycle's work ran past this deadline (``wait`` is called after it), or
- the wake-up itself came more than one period late (the OS did not run us).
Either way the timer re-phases onto the period grid: the next deadline is the first grid
point after now, the slots in between are skipped (counted in ``missed``), and the loop
never runs a burst of back-to-back cycles to catch up, which would hand the plant stale,
bunched-up commands. One overrun event counts once however many slots it skips.

Sleep policies, separate from the timer so the loop code is the same in tests:
- ``RealTime(spin)``: sleep until ``deadline - spin`` (time.sleep, which is clock_nanosleep
  on CLOCK_MONOTONIC in CPython >= 3.11), then busy-wait on time.monotonic_ns() to the
  deadline: the sleep's wake-up latency (timer slack, scheduler) is absorbed by the spin.
  With ``idle`` (the rig's prefetch), the first ``idle_share`` of the spin calls it again and
  again instead of only reading the clock: what arrives then is taken before the deadline.
  It stops the rest of the spin before the deadline, so that a slow call is not a late wake.
- ``Simulated()``: no waiting at all; time is a counter that jumps to each deadline, so
  1000 cycles take milliseconds. ``advance(ns)`` lets a test spend simulated work time.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class RealTime:
    """Sleep to deadline - spin on CLOCK_MONOTONIC, then spin to the deadline."""

    def __init__(self, spin: float = 2e-4, idle: Callable[[], object] | None = None, idle_share: float = 0.5) -> None:
        if not spin >= 0:
            raise ValueError(f"spin must be >= 0 s, got {spin}")
        if not 0 <= idle_share <= 1:
            raise ValueError(f"idle_share must be in [0, 1], got {idle_share}")
        self.spin_ns = round(spin * 1e9)
        self.idle = idle
        self.idle_stop_ns = self.spin_ns - round(idle_share * self.spin_ns)  # idle work ends this long before the deadline
        self.now = time.monotonic_ns
        self.slept = -1  # the last sleep's return latency [ns]; -1: no time was left to sleep

    def sleep_until(self, deadline: int) -> int:
        """Return the wake time [ns]; at once if ``deadline`` has passed."""
        now = time.monotonic_ns
        target = deadline - self.spin_ns
        rest = target - now()
        if rest > 0:
            time.sleep(rest * 1e-9)
            t = now()
            self.slept = t - target
        else:
            t = now()
            self.slept = -1
        idle = self.idle
        if idle is not None:
            stop = deadline - self.idle_stop_ns
            while t < stop:
                idle()
                t = now()
        while t < deadline:
            t = now()
        return t


class Simulated:
    """Time that advances only by waiting (to the deadline) and by ``advance``."""

    def __init__(self, start: int = 0) -> None:
        self.t = start
        self.slept = -1

    def now(self) -> int:
        return self.t

    def sleep_until(self, deadline: int) -> int:
        if deadline > self.t:
            self.t = deadline
            self.slept = 0  # simulated sleeps end on time
        else:
            self.slept = -1
        return self.t

    def advance(self, ns: int) -> None:
        self.t += ns


class Timer:
    """Absolute-deadline clock with overrun detection; see the module docstring.

    Per cycle, after ``wait()``: ``deadline`` and ``wake`` [ns], ``latency`` = wake - deadline
    [ns], ``sleep_latency`` (the policy's ``slept``: -1 if there was no time to sleep), ``overrun`` (this wait saw one), ``cycle`` (slots since start, skipped ones
    included). Totals: ``overruns`` (events), ``missed`` (slots skipped).
    """

    __slots__ = ("period", "policy", "t0", "deadline", "wake", "latency", "sleep_latency", "overrun", "overruns",
                 "missed", "cycle", "cycles")

    def __init__(self, period: float, policy: RealTime | Simulated) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        self.period = round(period * 1e9)
        self.policy = policy
        self.start()

    def start(self) -> None:
        """Put the grid at now: the first deadline is one period from now."""
        self.t0 = self.policy.now()
        self.deadline = self.t0
        self.wake = self.t0
        self.latency = 0
        self.sleep_latency = -1
        self.overrun = False
        self.overruns = 0
        self.missed = 0
        self.cycle = 0
        self.cycles = 0  # cycles actually run

    def now(self) -> int:
        return self.policy.now()

    def remaining(self) -> int:
        """ns left before the next deadline (negative: the cycle is already late)."""
        return self.deadline + self.period - self.policy.now()

    def elapsed(self) -> float:
        """Seconds since start() on the grid (the current deadline's time)."""
        return (self.deadline - self.t0) * 1e-9

    def wait(self) -> int:
        """Sleep until the next deadline (re-phased if the last cycle overran); the wake [ns]."""
        period = self.period
        nxt = self.deadline + period
        now = self.policy.now()
        overrun = False
        if now > nxt:  # the work ran past this slot: skip to the grid point after now
            k = (now - self.t0) // period + 1
            skipped = k - (self.cycle + 1)
            self.missed += skipped
            self.cycle = k
            nxt = self.t0 + k * period
            overrun = True
        else:
            self.cycle += 1
        wake = self.policy.sleep_until(nxt)
        self.sleep_latency = self.policy.slept
        latency = wake - nxt
        if latency > period:  # woke a period late: this cycle runs off-grid, count it now
            overrun = True
            k = (wake - self.t0) // period  # the grid point at or before the wake
            self.missed += k - self.cycle
            self.cycle = k
            nxt = self.t0 + k * period
        if overrun:
            self.overruns += 1
        self.overrun = overrun
        self.deadline = nxt
        self.wake = wake
        self.latency = latency
        self.cycles += 1
        return wake
