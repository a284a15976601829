"""The supervisor's checks on what the sensor and the loop do over time, one class each.

Each is a small steppable state machine fed once per cycle with plain floats (no clock,
no allocation), so the supervisor composes them and a test drives them sample by sample:

- ``JumpFilter``: a position reading further from the last one believed than the axis can
  travel in the periods between them is implausible: the estimator does not take it, it
  is counted, and ``jump_count`` in a row make the condition (FaultCode 106).
- ``StuckDetector``: a reading that stays exactly the same while the reference travels is
  a frozen sensor (FaultCode 103); the long ``stuck_time`` catches one at rest.
- ``OscillationDetector``: a limit cycle (FaultCode 405). A healthy drive saturates u
  toward the reference once per large move (and once back for an overshoot); a limit
  cycle does it every half period. A *swing* is a cycle where u is at one of its limits,
  pushing toward the reference (u and the tracking error e of the same sign, |e| above a
  band), with the other sign from the last swing; ``swings`` of them inside ``window``
  make the condition. Independently, an error beyond the following-error limit on both
  sides inside the window is an oscillation too (a large cycle the swing count would only
  see after several half periods).
"""

from __future__ import annotations

import math


class JumpFilter:
    """Rejects readings that jump further than ``step`` [m per period] allows (see module)."""

    def __init__(self, step: float, count: int, dt: float) -> None:
        self.configure(step, count, dt)
        self.rejected = 0  # readings rejected ever
        self.run = 0  # rejected in a row now
        self.x_ok = math.nan
        self.t_ok = math.nan

    def configure(self, step: float, count: int, dt: float) -> None:
        self.step, self.count, self.dt = step, count, dt

    def restart(self, x: float = math.nan, t: float = math.nan) -> None:
        """Believe the next reading (x, t given: this one) whatever it is (enable, reset-fault)."""
        self.x_ok, self.t_ok, self.run = x, t, 0

    def accept(self, t: float, x: float) -> bool:
        """True if the reading x at t [s] is plausible (and becomes the one compared against)."""
        if self.step <= 0 or self.x_ok != self.x_ok:
            self.x_ok, self.t_ok, self.run = x, t, 0
            return True
        periods = (t - self.t_ok) / self.dt
        n = 1.0 if not periods >= 1.0 else math.floor(periods + 0.5)
        if abs(x - self.x_ok) <= self.step * n:
            self.x_ok, self.t_ok, self.run = x, t, 0
            return True
        self.rejected += 1
        self.run += 1
        return False

    @property
    def persists(self) -> bool:
        return self.run >= self.count


class StuckDetector:
    """A frozen reading: unchanged for ``rest_time`` [s], or for ``motion_time`` while the
    reference has travelled ``travel`` [m] since the reading last changed. 0 times = off."""

    def __init__(self, rest_time: float, motion_time: float, travel: float) -> None:
        self.configure(rest_time, motion_time, travel)
        self.x = math.nan
        self.since = math.nan
        self.moved = 0.0  # the reference's travel since the reading last changed [m]

    def configure(self, rest_time: float, motion_time: float, travel: float) -> None:
        self.rest_time, self.motion_time, self.travel = rest_time, motion_time, travel

    def update(self, t: float, x: float, fresh: bool, enabled: bool, v_ref: float, dt: float) -> bool:
        if not enabled or (self.rest_time <= 0 and self.motion_time <= 0):
            self.since = math.nan
            return False
        if x != self.x or self.since != self.since:
            self.x, self.since, self.moved = x, t, 0.0
            return False
        self.moved += abs(v_ref) * dt
        if not fresh:
            return False
        age = t - self.since
        if 0 < self.rest_time <= age:
            return True
        return 0 < self.motion_time <= age and self.moved >= self.travel


class OscillationDetector:
    """A limit cycle (see the module docstring). ``swings`` 0 switches the check off."""

    def __init__(self, band: float, swings: int, window: float, e_max: float) -> None:
        self.configure(band, swings, window, e_max)
        self.times = [-math.inf] * 16  # ring of the last swings' times
        self.k = 0
        self.last = 0  # sign of the last swing
        self.t_hi = self.t_lo = -math.inf  # last time e > +e_max, e < -e_max

    def configure(self, band: float, swings: int, window: float, e_max: float) -> None:
        self.band, self.swings, self.window, self.e_max = band, min(swings, 16), window, e_max

    def reset(self) -> None:
        self.last = 0
        self.t_hi = self.t_lo = -math.inf
        self.times[:] = [-math.inf] * 16

    def update(self, t: float, e: float, u: float, u_min: float, u_max: float, enabled: bool) -> bool:
        """e = x_ref - x [m]; u the controller's output [Pa], already within [u_min, u_max]."""
        if not enabled or self.swings <= 0:
            if self.last or self.t_hi != -math.inf or self.t_lo != -math.inf:
                self.reset()
            return False
        s = 1 if u >= u_max * (1 - 1e-6) and u > 0 else -1 if u <= u_min * (1 - 1e-6) and u < 0 else 0
        if s and s != self.last and s * e > self.band:
            self.last = s
            self.times[self.k % 16] = t
            self.k += 1
        if e > self.e_max:
            self.t_hi = t
        elif e < -self.e_max:
            self.t_lo = t
        w = self.window
        if t - self.t_hi <= w and t - self.t_lo <= w:
            return True
        n = self.swings
        return self.k >= n and t - self.times[(self.k - n) % 16] <= w
