"""Dynamic surface control, control.md section 3 (paper eqs 21-27)."""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.config.typed import spec


@dataclass(frozen=True)
class DSCGains:
    """Surface gains k_i [1/s] and first-order filter time constants tau_i [s]."""

    k1: float = spec(100.0, gt=0, unit="1/s")
    k2: float = spec(100.0, gt=0, unit="1/s")
    k3: float = spec(100.0, gt=0, unit="1/s")
    tau2: float = spec(0.002, gt=0, unit="s")
    tau3: float = spec(0.002, gt=0, unit="s")
