"""Dynamic surface control, control.md section 3 (paper eqs 21-27).

    S1 = x1 - x1d              a2 = -k1 S1 + x1d'        tau2 x2d' + x2d = a2
    S2 = x2 - x2d              a3 = -k2 S2 + x2d'        tau3 x3d' + x3d = a3
    S3 = x3 - x3d              u  = (1/lambda)(-k3 S3 + (C/A) x2 + (B/A) x3 + x3d')

Filter discretisation: the exact (zero-order-hold) exponential discretisation of the
first-order filter. At sample k the filter first advances over the period dt just ended,
with the previous input held: x2d_k = a2_{k-1} + (x2d_{k-1} - a2_{k-1}) exp(-dt/tau2); the
derivative fed forward is then the continuous one at that instant, x2d' = (a2_k - x2d_k)/tau2
(control.md). This is exact for any dt/tau, so it stays well behaved at tau = 2 dt where a
forward-Euler filter would ring, and it uses the period actually elapsed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pneuservo.config.typed import spec
from pneuservo.control.base import Controller, OutputLimits, Reference
from pneuservo.model import Coefficients


@dataclass(frozen=True)
class DSCGains:
    """Surface gains k_i [1/s] and first-order filter time constants tau_i [s].

    Defaults: k = 100 1/s on each surface and tau = 2 ms (two periods of the 1 kHz loop),
    the values control.md quotes for the worked default.
    """

    k1: float = spec(100.0, gt=0, unit="1/s", doc="position surface gain")
    k2: float = spec(100.0, gt=0, unit="1/s", doc="velocity surface gain")
    k3: float = spec(100.0, gt=0, unit="1/s", doc="acceleration surface gain")
    tau2: float = spec(0.002, gt=0, unit="s", doc="filter of the virtual velocity x2d")
    tau3: float = spec(0.002, gt=0, unit="s", doc="filter of the virtual acceleration x3d")


def filter_step(xf: float, a_prev: float, a: float, tau: float, dt: float) -> tuple[float, float]:
    """One sample of tau xf' + xf = a: returns (xf now, xf' now), a_prev held over dt."""
    xf = a_prev + (xf - a_prev) * math.exp(-dt / tau)
    return xf, (a - xf) / tau


class DSC(Controller):
    """The paper's DSC law on a model (A, B, C, K1), one method per surface step."""

    kind = "dsc"

    def __init__(self, coeffs: Coefficients, gains: DSCGains, limits: OutputLimits) -> None:
        super().__init__(limits)
        self.c = coeffs
        self.gains = gains
        self._C_A = coeffs.C / coeffs.A
        self._B_A = coeffs.B / coeffs.A
        self._beta0 = coeffs.A / coeffs.K1  # 1/lambda
        self.x2d = self.x3d = 0.0
        self.a2 = self.a3 = 0.0  # the filter inputs of the previous sample
        self.x2d_dot = self.x3d_dot = 0.0
        self.S1 = self.S2 = self.S3 = 0.0
        self.u = 0.0
        self._started = False

    # --- the three surface steps --------------------------------------------------------

    def step_S1(self, x1: float, ref: Reference) -> float:
        """S1 = x1 - x1d (eq 21); returns the virtual velocity a2 = -k1 S1 + x1d' (eq 22)."""
        self.S1 = x1 - ref.x
        return -self.gains.k1 * self.S1 + ref.v

    def step_S2(self, x2: float, a2: float, dt: float) -> float:
        """Filter a2 into x2d (eq 23), S2 = x2 - x2d (eq 24); returns a3 = -k2 S2 + x2d' (eq 25)."""
        self.x2d, self.x2d_dot = filter_step(self.x2d, self.a2, a2, self.gains.tau2, dt)
        self.a2 = a2
        self.S2 = x2 - self.x2d
        return -self.gains.k2 * self.S2 + self.x2d_dot

    def step_S3(self, x3: float, a3: float, dt: float) -> None:
        """Filter a3 into x3d (eq 26) and S3 = x3 - x3d."""
        self.x3d, self.x3d_dot = filter_step(self.x3d, self.a3, a3, self.gains.tau3, dt)
        self.a3 = a3
        self.S3 = x3 - self.x3d

    def law(self, x1: float, x2: float, x3: float) -> float:
        """u = (1/lambda)(-k3 S3 + (C/A) x2 + (B/A) x3 + x3d')  (eq 27), before saturation."""
        return self._beta0 * (-self.gains.k3 * self.S3 + self._C_A * x2 + self._B_A * x3 + self.x3d_dot)

    # --- the Controller interface -------------------------------------------------------

    def reset(self, x1: float, x2: float, x3: float, ref: Reference, u0: float = 0.0) -> None:
        """Filters start at their input (x2d = a2, x3d = a3), so enabling adds no transient.

        DSC is a static law of the state once the filters are set: u0 cannot be imposed,
        but at a state consistent with the reference (e.g. resting, or moving at the
        steady velocity K1 u0 / C) the first output is exactly u0.
        """
        g = self.gains
        self.x2d = self.a2 = self.step_S1(x1, ref)
        self.S2 = x2 - self.x2d
        self.x3d = self.a3 = -g.k2 * self.S2  # a3 with x2d' = 0: the filter is at rest at its input
        self.S3 = x3 - self.x3d
        self.x2d_dot = self.x3d_dot = 0.0
        self.u = self.limits.clamp(u0)
        self._started = True

    def update(self, t: float, dt: float, x1: float, x2: float, x3: float, ref: Reference) -> float:
        if not self._started:
            self.reset(x1, x2, x3, ref)
        a2 = self.step_S1(x1, ref)
        a3 = self.step_S2(x2, a2, dt)
        self.step_S3(x3, a3, dt)
        self.u = self.limits.clamp(self.law(x1, x2, x3))
        return self.u

    def signals(self) -> dict[str, float]:
        return {"S1": self.S1, "S2": self.S2, "S3": self.S3, "x2d": self.x2d, "x3d": self.x3d,
                "x2d_dot": self.x2d_dot, "x3d_dot": self.x3d_dot, "u": self.u}
