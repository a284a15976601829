"""Dynamic surface control, control.md section 3 (paper eqs 21-27).

    S1 = x1 - x1d              a2 = -k1 S1 + x1d'        tau2 x2d' + x2d = a2
    S2 = x2 - x2d              a3 = -k2 S2 + x2d'        tau3 x3d' + x3d = a3
    S3 = x3 - x3d              u  = (1/lambda)(-k3 S3 + (C/A) x2 + (B/A) x3 + x3d')

Filter discretisation (control.md section 3): forward Euler, and the derivative fed forward
is exactly the rate at which the filter's state moves:

    x2d[k+1] = x2d[k] + dt x2d'[k],    x2d'[k] = (a2[k] - x2d[k]) / tau2

so the discrete law converges to the continuous one as dt -> 0. At tau = 2 dt (the smallest
the config admits) the filter's pole is 1 - dt/tau = 0.5: real, no ringing. Measured by
``pneuservo paper`` on the linear plant, 10 cm sine, ideal feedback: 1 kHz against the same
law at 20 kHz, 0.153 / 0.134 mm RMS at 1.6 Hz (x1.15) and 1.67 / 1.52 mm at 5 Hz (x1.10).
The exact zero-order-hold update with its rate over the period, (x2d[k+1] - x2d[k])/dt,
is as honest but lags more at tau = 2 dt (x1.40 and x1.36: outside control.md's 30 %).

``DSCGains.lead = True`` is the former discretisation, an explicit delay compensation, off
by default: the exact update x2d[k+1] = a2[k] + (x2d[k] - a2[k]) e^(-dt/tau2) next to the
instantaneous slope (a2 - x2d)/tau2, which feeds forward (dt/tau)/(1 - e^(-dt/tau)) times
the state's real rate (1.27 at tau = 2 dt). That lead is what made DSC at 1 kHz beat the
continuous law it implements (0.016 against 0.127 mm at 1.6 Hz); `pneuservo paper` reports
it beside the plain law. The state at sample k was advanced over the period just ended with
the input then held, so ``dt`` is the period actually elapsed.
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

    k1: float = spec(100.0, gt=0, le=1e6, unit="1/s", doc="position surface gain")
    k2: float = spec(100.0, gt=0, le=1e6, unit="1/s", doc="velocity surface gain")
    k3: float = spec(100.0, gt=0, le=1e6, unit="1/s", doc="acceleration surface gain")
    tau2: float = spec(0.002, gt=0, le=1.0, unit="s", doc="filter of the virtual velocity x2d")
    tau3: float = spec(0.002, gt=0, le=1.0, unit="s", doc="filter of the virtual acceleration x3d")
    lead: bool = spec(False, doc="feed forward the instantaneous filter slope (a - xf)/tau instead of the "
                                 "state's rate over the period: a delay compensation of (dt/tau)/(1 - e^(-dt/tau))")


def filter_step(xf: float, a_prev: float, a: float, tau: float, dt: float,
                lead: bool = False) -> tuple[float, float]:
    """One sample of tau xf' + xf = a: returns (xf now, xf' now), a_prev held over the dt just ended.

    Forward Euler: xf moves by dt xf' with the slope of the last sample, and xf' = (a - xf)/tau
    is the rate at which it moves next. ``lead``: the exact exponential update next to that
    slope, a delay compensation (the module docstring).
    """
    if lead:
        xf = a_prev + (xf - a_prev) * math.exp(-dt / tau)
    else:
        xf = xf + dt * (a_prev - xf) / tau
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
        self.x2d, self.x2d_dot = filter_step(self.x2d, self.a2, a2, self.gains.tau2, dt, self.gains.lead)
        self.a2 = a2
        self.S2 = x2 - self.x2d
        return -self.gains.k2 * self.S2 + self.x2d_dot

    def step_S3(self, x3: float, a3: float, dt: float) -> None:
        """Filter a3 into x3d (eq 26) and S3 = x3 - x3d."""
        self.x3d, self.x3d_dot = filter_step(self.x3d, self.a3, a3, self.gains.tau3, dt, self.gains.lead)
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
