"""The split of the signed command u into (regulator set pressure, valve), control.md section 1.

One proportional regulator feeds a 5/2 valve, so the controller's single output u [Pa gauge]
carries both: sign(u) picks the valve position, |u| the regulator set pressure. The valve is a
wear part with a spool that takes milliseconds to move, so its switching rule is part of the
control design:

- hysteresis h: the valve changes side only once u has the other sign and |u| > h/2;
- a minimum dwell t_d (never below the spool time): no switch within t_d of the last one;
- holding at rest: while the motion is complete and |S1| inside the hold band, the valve keeps
  its side whatever the sign of u, and the regulator pressure carries the load; it lets go once
  the error has stayed outside the band as long as it had to stay inside it to hold.

On the current side the regulator gets the part of u that pushes that way, 0 gauge otherwise:
``ValveSelector.apply`` returns that applied command, signed, which is what the rig gets and
what anything that integrates (MDSC's adaptation, an observer) must be fed. The control path
(pneuservo.daemon.drive, pneuservo.sim) runs the full rule; the HAL's valve device and the
nonlinear plant run the same class with the hysteresis only, and given the applied command they
take the same positions (an applied command never has the other sign of its valve position, and
it switches only beyond h/2). ``ValveSelectorBatch`` is the same rule on arrays for
pneuservo.batch; tests/test_actuation.py checks the two agree column by column.
"""

from __future__ import annotations

import math

import numpy as np

from hal.messages import Valve


class ValveSelector:
    """Valve position from u: hysteresis, minimum dwell and holding; counts its switchings."""

    __slots__ = ("half_band", "dwell", "valve", "since", "switchings")

    def __init__(self, hysteresis: float, initial: Valve = Valve.A, dwell: float = 0.0) -> None:
        if not hysteresis >= 0.0:
            raise ValueError(f"hysteresis must be >= 0 Pa, got {hysteresis}")
        if not dwell >= 0.0:
            raise ValueError(f"dwell must be >= 0 s, got {dwell}")
        self.half_band = 0.5 * hysteresis
        self.dwell = dwell
        self.switchings = 0
        self.reset(initial)

    def select(self, u: float, dt: float = 0.0, hold: bool = False) -> Valve:
        """The position for u after dt [s] more time on the current side; ``hold`` keeps it."""
        self.since += dt
        if hold or self.since < self.dwell:
            return self.valve
        if u > self.half_band:
            new = Valve.A
        elif u < -self.half_band:
            new = Valve.B
        else:
            return self.valve
        if new != self.valve:
            self.valve = new
            self.since = 0.0
            self.switchings += 1
        return self.valve

    def set_hysteresis(self, hysteresis: float) -> None:
        """A new band (the estimate changed: rig.valve.band); position and dwell are kept."""
        self.half_band = 0.5 * hysteresis

    def apply(self, u: float, dt: float = 0.0, hold: bool = False) -> float:
        """select(), then the signed command the rig applies: +p on A, -p on B, p = set_pressure."""
        valve = self.select(u, dt, hold)
        p = set_pressure(u, valve)
        return p if valve == Valve.A else -p

    def reset(self, valve: Valve = Valve.A) -> None:
        """Start on ``valve``, free to switch at once (the switch count is kept)."""
        self.valve = Valve(valve)
        self.since = math.inf


def set_pressure(u: float, valve: Valve) -> float:
    """The regulator set pressure [Pa gauge] for command u with the valve at ``valve``.

    Only the part of u that pushes the way the valve routes it: inside the hysteresis band,
    while the valve still sits on the other side, the regulator gets 0 rather than a pressure
    that would drive the piston against the command.
    """
    if valve == Valve.A:
        return u if u > 0.0 else 0.0
    return -u if u < 0.0 else 0.0


class Holding:
    """Whether the valve holds its side: the reference at rest and |S1| <= band for ``settle`` s.

    It lets go at once when the reference moves or |S1| passes twice the band (a new step, a
    push), and when |S1| has stayed outside the band for ``settle`` s: a reading's noise that
    crosses the band for a few samples while the piston stands still is not a move (a piston
    stuck 0.09 mm off read 0.10-0.11 mm now and then, and a release at the first such sample set
    the loop hunting through stiction, docs/control.md section 1). After letting go it holds again
    only after another ``settle`` inside the band. band = 0 never holds.
    """

    __slots__ = ("band", "settle", "inside", "outside", "held")

    def __init__(self, band: float, settle: float) -> None:
        self.band, self.settle = band, settle
        self.reset()

    def update(self, dt: float, S1: float, at_rest: bool) -> bool:
        if not at_rest or self.band <= 0.0:
            self.reset()
        elif abs(S1) <= self.band:
            self.inside += dt
            self.outside = 0.0
            self.held = self.held or self.inside >= self.settle
        else:
            self.inside = 0.0
            self.outside += dt
            self.held = self.held and self.outside < self.settle and abs(S1) <= 2.0 * self.band
        return self.held

    def reset(self) -> None:
        self.inside = self.outside = 0.0
        self.held = False


class ValveSelectorBatch:
    """ValveSelector and Holding per column (arrays of shape (N,)), for pneuservo.batch."""

    def __init__(self, hysteresis, dwell, band, settle, n: int) -> None:
        self.half_band = 0.5 * np.broadcast_to(np.asarray(hysteresis, float), (n,))
        self.dwell = np.broadcast_to(np.asarray(dwell, float), (n,))
        self.band = np.broadcast_to(np.asarray(band, float), (n,))
        self.settle = np.broadcast_to(np.asarray(settle, float), (n,))
        self.valve_a = np.ones(n, bool)  # Valve.A
        self.since = np.full(n, math.inf)
        self.inside = np.zeros(n)
        self.outside = np.zeros(n)
        self.held = np.zeros(n, bool)
        self.switchings = np.zeros(n, np.int64)

    def apply(self, u: np.ndarray, dt: float, S1: np.ndarray, at_rest: np.ndarray | bool) -> np.ndarray:
        """Holding.update, then ValveSelector.apply, per column."""
        rest = np.broadcast_to(at_rest, self.band.shape) & (self.band > 0.0)
        inb = rest & (np.abs(S1) <= self.band)
        self.inside = np.where(inb, self.inside + dt, 0.0)
        self.outside = np.where(rest & ~inb, self.outside + dt, 0.0)
        near = np.abs(S1) <= 2.0 * self.band
        self.held = rest & np.where(inb, self.held | (self.inside >= self.settle),
                                    self.held & (self.outside < self.settle) & near)
        hold = self.held
        self.since = self.since + dt
        free = ~hold & (self.since >= self.dwell)
        new = np.where(u > self.half_band, True, np.where(u < -self.half_band, False, self.valve_a))
        switch = free & (new != self.valve_a)
        self.valve_a = np.where(switch, new, self.valve_a)
        self.since = np.where(switch, 0.0, self.since)
        self.switchings += switch
        return np.where(self.valve_a, np.maximum(u, 0.0), np.minimum(u, 0.0))
