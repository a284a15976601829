"""The split of the signed command u into (regulator set pressure, valve), control.md section 1.

One proportional regulator feeds a 5/2 valve, so the controller's single output u [Pa gauge]
carries both: sign(u) picks the valve position, |u| the regulator set pressure. The valve
switches with a hysteresis band of width h around u = 0, so that sensor noise on a piston
holding position cannot make it chatter. The HAL's valve device and the nonlinear plant both
use this one piece, so the bench and the simulator switch at the same commands.
"""

from __future__ import annotations

from hal.messages import Valve


class ValveSelector:
    """Valve position from u with hysteresis: A above +h/2, B below -h/2, else the last one."""

    __slots__ = ("half_band", "valve")

    def __init__(self, hysteresis: float, initial: Valve = Valve.A) -> None:
        if not hysteresis >= 0.0:
            raise ValueError(f"hysteresis must be >= 0 Pa, got {hysteresis}")
        self.half_band = 0.5 * hysteresis
        self.valve = Valve(initial)

    def select(self, u: float) -> Valve:
        if u > self.half_band:
            self.valve = Valve.A
        elif u < -self.half_band:
            self.valve = Valve.B
        return self.valve

    def reset(self, valve: Valve = Valve.A) -> None:
        self.valve = Valve(valve)


def set_pressure(u: float, valve: Valve) -> float:
    """The regulator set pressure [Pa gauge] for command u with the valve at ``valve``.

    Only the part of u that pushes the way the valve routes it: inside the hysteresis band,
    while the valve still sits on the other side, the regulator gets 0 rather than a pressure
    that would drive the piston against the command.
    """
    if valve == Valve.A:
        return u if u > 0.0 else 0.0
    return -u if u < 0.0 else 0.0
