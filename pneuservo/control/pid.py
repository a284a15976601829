"""PID on the position error, with a filtered derivative and anti-windup."""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.config.typed import spec


@dataclass(frozen=True)
class PIDGains:
    """u = kp e + ki int(e) + kd de/dt (filtered), e = x_d - x, all in SI (Pa per m...)."""

    kp: float = spec(1.0e6, ge=0, unit="Pa/m")
    ki: float = spec(0.0, ge=0, unit="Pa/(m s)")
    kd: float = spec(0.0, ge=0, unit="Pa s/m")
    tau_d: float = spec(0.005, gt=0, unit="s", doc="derivative filter time constant")
    kff_v: float = spec(0.0, ge=0, unit="Pa s/m", doc="velocity feedforward")
