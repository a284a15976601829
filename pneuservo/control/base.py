"""The controller interface: pure functions of (time, period, state, reference) -> u.

Controllers never read a clock or touch a driver. ``u`` is the signed regulator command
[Pa gauge], saturated at the configured output limits.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from pneuservo.config.typed import Invalid, spec


@dataclass(slots=True)
class Reference:
    """The desired trajectory and the derivatives the laws need: x1d, x1d', x1d'', x1d'''."""

    x: float = 0.0
    v: float = 0.0
    a: float = 0.0
    j: float = 0.0


@dataclass(frozen=True)
class OutputLimits:
    """Saturation of u [Pa gauge]: the regulator's range, signed by the valve."""

    u_min: float = spec(-6e5, ge=-1e7, le=0, unit="Pa")
    u_max: float = spec(6e5, ge=0, le=1e7, unit="Pa")

    def check(self) -> None:
        if self.u_max - self.u_min <= 0:
            raise Invalid("u_max", "must be greater than u_min")

    def clamp(self, u: float) -> float:
        return self.u_min if u < self.u_min else self.u_max if u > self.u_max else u


class Controller(ABC):
    """One position controller. Subclasses set ``kind`` and implement the three methods.

    ``update`` gets the state (x1, x2, x3) from the estimator or the true plant; a
    position-only law (PID, FFOPID) ignores x2 and x3.
    """

    kind: ClassVar[str]
    origin: float = 0.0  # absolute position [m] of x1 = 0 (x1 is relative to the enable position)

    def __init__(self, limits: OutputLimits) -> None:
        self.limits = limits

    @abstractmethod
    def reset(self, x1: float, x2: float, x3: float, ref: Reference, u0: float = 0.0) -> None:
        """Start (or restart) bumplessly from this state, reference and current output u0."""

    @abstractmethod
    def update(self, t: float, dt: float, x1: float, x2: float, x3: float, ref: Reference) -> float:
        """One control period: return u [Pa gauge], already saturated."""

    def applied(self, u: float) -> None:
        """The command the rig actually got this period (after the valve logic): a law that
        integrates (MDSC's adaptation) integrates on it, not on the u it asked for."""

    @abstractmethod
    def signals(self) -> dict[str, float]:
        """Internal signals for telemetry: surfaces, filter states, estimates."""

    def set_gains(self, gains: Any) -> None:
        """Replace the gains without a bump (the internal state is kept)."""
        self.gains = gains
