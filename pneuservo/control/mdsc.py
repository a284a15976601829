"""Modified (adaptive) dynamic surface control, control.md section 4."""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.config.typed import Invalid, spec
from pneuservo.control.dsc import DSCGains


@dataclass(frozen=True)
class MDSCGains(DSCGains):
    """DSC gains plus the adaptation of theta^, beta^ and D^ (control.md section 4)."""

    gamma_theta: tuple[float, float, float] = (0.0, 0.0, 0.0)
    eta_theta: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gamma_beta: float = spec(0.0, ge=0)
    eta_beta: float = spec(0.0, ge=0)
    beta_range: tuple[float, float] = (0.25, 4.0)
    gamma_D: float = spec(0.0, ge=0)
    eta_D: float = spec(0.0, ge=0)
    D_max: float = spec(1e6, gt=0, unit="m/s^3")
    eps: float = spec(1.0, gt=0, unit="m/s^2", doc="boundary layer of sat(S3/eps)")

    def check(self) -> None:
        lo, hi = self.beta_range
        if not 0 < lo < hi:
            raise Invalid("beta_range", f"must be 0 < min < max (factors of nominal A/K1), got {list(self.beta_range)}")
        for name in ("gamma_theta", "eta_theta"):
            if any(g < 0 for g in getattr(self, name)):
                raise Invalid(name, "must be >= 0")
