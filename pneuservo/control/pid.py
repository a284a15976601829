"""PID on the position error, with a filtered derivative and anti-windup: the paper's baseline.

    e  = x1d - x1
    u  = kp e + I + kd e'_f + kff_v x1d'          I' = ki e   (held while it would wind up)
    e'_f = x1d' - x1'_f,   tau_d x1'_f' + x1'_f = x1'   (x1' by backward difference)

The derivative is taken on the measurement, filtered, and the reference's own analytic
rate x1d' is added: a reference step causes no derivative kick, and tracking a moving
reference gets the full e' without the filter's lag on the reference part.

Anti-windup is conditional integration: the integrator holds whenever the unsaturated
output lies outside the limits and the error would drive it further out. The integral
is stored in Pa (the term I itself), so changing ki is bumpless; a change of kp, kd or
kff_v is made bumpless by shifting I by the change of those terms. I is re-clamped to the
output limits whenever gains or limits change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pneuservo.config.typed import spec
from pneuservo.control.base import Controller, OutputLimits, Reference


@dataclass(frozen=True)
class PIDGains:
    """u = kp e + ki int(e) + kd de/dt (filtered) + kff_v x1d', e = x1d - x1, SI.

    Defaults: the best found for this plant (worked-default model, 1 kHz) by minimising
    the summed RMS error of the 10 cm 1.6 Hz and 5 Hz sines under a robustness bound,
    peak sensitivity |S| <= 2 on the loop with the half-sample hold delay. The free
    integrator and the 12.5 Hz, 0.55-damped pneumatic pole pair cap the crossover at a
    few Hz: more kp or kd rings the pole pair. kff_v = C/K1 (7.6e4 Pa s/m) is the
    velocity feedforward that cancels the plant's velocity damping (without it the same
    search gives 25 mm at 1.6 Hz and 40 mm at 5 Hz instead of 3 and 16 mm).
    """

    kp: float = spec(1.9e6, ge=0, le=1e10, unit="Pa/m")
    ki: float = spec(1.2e7, ge=0, le=1e12, unit="Pa/(m s)")
    kd: float = spec(6.7e4, ge=0, le=1e8, unit="Pa s/m")
    tau_d: float = spec(0.005, gt=0, le=1.0, unit="s", doc="derivative filter time constant")
    kff_v: float = spec(7.6e4, ge=0, le=1e8, unit="Pa s/m", doc="velocity feedforward")


class PID(Controller):
    """A position PID readable in one screen; see the module docstring for the law."""

    kind = "pid"

    def __init__(self, gains: PIDGains, limits: OutputLimits) -> None:
        super().__init__(limits)
        self.gains = gains
        self.I = 0.0  # integral term [Pa]
        self.x1_prev = 0.0
        self.x1_dot = 0.0  # filtered measured velocity [m/s]
        self.e = self.de = self.v_ref = self.u = 0.0
        self._started = False

    def _terms(self, x1: float, ref: Reference) -> float:
        """kp e + kd e' + kff_v x1d': everything but the integral."""
        g = self.gains
        self.e = ref.x - x1
        self.de = ref.v - self.x1_dot
        self.v_ref = ref.v
        return g.kp * self.e + g.kd * self.de + g.kff_v * ref.v

    def reset(self, x1: float, x2: float, x3: float, ref: Reference, u0: float = 0.0) -> None:
        """Preload the integrator so that the first output is u0 (bumpless enable).

        I stays within the output limits, so when kp e alone exceeds them at enable the
        first output is as close to u0 as that allows.
        """
        self.x1_prev = x1
        self.x1_dot = 0.0  # position-only law: the measured rate is unknown until the next sample
        self.I = self.limits.clamp(u0 - self._terms(x1, ref))
        self.u = self.limits.clamp(u0)
        self._started = True

    def update(self, t: float, dt: float, x1: float, x2: float, x3: float, ref: Reference) -> float:
        if not self._started:
            self.reset(x1, x2, x3, ref, 0.0)
        g = self.gains
        # Filtered derivative of the measurement, exact discretisation of the lag.
        alpha = 1.0 - math.exp(-dt / g.tau_d)
        self.x1_dot += alpha * ((x1 - self.x1_prev) / dt - self.x1_dot)
        self.x1_prev = x1
        v = self._terms(x1, ref)
        self.u = self.limits.clamp(v + self.I)
        # Forward Euler, after the output: the preloaded I gives u0 at the first update.
        # Conditional integration: hold I while the output is saturated and e pushes further.
        u_free = v + self.I
        if not ((u_free >= self.limits.u_max and self.e > 0) or (u_free <= self.limits.u_min and self.e < 0)):
            self.I = self.limits.clamp(self.I + g.ki * self.e * dt)
        return self.u

    def set_gains(self, gains: PIDGains) -> None:
        """New gains without a bump: the integral absorbs the change of the other terms."""
        old, new = self.gains, gains
        shift = ((old.kp - new.kp) * self.e + (old.kd - new.kd) * self.de
                 + (old.kff_v - new.kff_v) * self.v_ref)
        self.gains = gains
        self.I = self.limits.clamp(self.I + shift)

    def set_limits(self, limits: OutputLimits) -> None:
        """New output limits; the integral is re-clamped into them."""
        self.limits = limits
        self.I = limits.clamp(self.I)

    def signals(self) -> dict[str, float]:
        return {"e": self.e, "de": self.de, "I": self.I, "x1_dot": self.x1_dot, "u": self.u}
