"""The plant interface: one control period per call, true states for ideal feedback,
and sensor readings for estimated feedback."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass


@dataclass(slots=True)
class Measurement:
    """What the rig's sensors report: position [m] and chamber pressures [Pa abs].

    ``x`` is in the plant's own frame: 0 at the chamber-1 end stop on the nonlinear plant,
    0 at the start on the linear one. Pressures are NaN on a plant that has none.
    """

    x: float
    p1: float
    p2: float


class Plant(ABC):
    """A simulated plant stepped at the control period ``dt`` [s].

    ``u`` is the signed regulator command [Pa gauge] (control.md section 1): its sign picks
    the valve position, its magnitude the regulator set pressure. ``Fw`` is the external
    force [N], positive opposing extension (the sign of Fw in eq 17).
    """

    dt: float

    @abstractmethod
    def reset(self, x0: float | None = None) -> None:
        """Return to rest at position x0 [m] (default: the plant's start position)."""

    @abstractmethod
    def step(self, u: float, Fw: float = 0.0) -> None:
        """Advance one control period with u held (zero-order hold)."""

    @property
    @abstractmethod
    def states(self) -> tuple[float, float, float]:
        """True (x1, x2, x3): position [m], velocity [m/s], acceleration [m/s^2]."""

    @abstractmethod
    def measure(self) -> Measurement:
        """A sensor reading with the configured resolution, noise and delay."""

    @property
    def x_start(self) -> float:
        """The start position [m]; references are relative to it."""
        return 0.0
