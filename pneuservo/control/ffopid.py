"""Fuzzy fractional-order PID (Al-Dhaifallah et al. 2018), the paper's Fig. 7 comparison."""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.config.typed import Invalid, spec


@dataclass(frozen=True)
class FFOPIDGains:
    """C(s) = Kp + Ki s^-lambda + Kd s^mu, with fuzzy scheduling of Kp, Ki, Kd."""

    kp: float = spec(1.0e6, ge=0, unit="Pa/m")
    ki: float = spec(0.0, ge=0)
    kd: float = spec(0.0, ge=0)
    lam: float = spec(0.9, gt=0, lt=2, doc="integral order lambda")
    mu: float = spec(0.9, gt=0, lt=2, doc="derivative order mu")
    omega_b: float = spec(0.1, gt=0, unit="rad/s", doc="Oustaloup band, low edge")
    omega_h: float = spec(1000.0, gt=0, unit="rad/s", doc="Oustaloup band, high edge")
    order: int = spec(5, ge=1, le=10, doc="Oustaloup approximation order N (2N+1 poles)")
    e_scale: float = spec(0.01, gt=0, unit="m", doc="fuzzy input scaling of the error")
    de_scale: float = spec(0.1, gt=0, unit="m/s", doc="fuzzy input scaling of the error rate")

    def check(self) -> None:
        if self.omega_h <= self.omega_b:
            raise Invalid("omega_h", "must be greater than omega_b")
