"""The nonlinear pneumatic plant of plant.md (paper eqs 1-9, made physical)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pneuservo.config.typed import spec
from pneuservo.model import Cylinder


@dataclass(frozen=True)
class NonlinearParams:
    """The simulated rig. Defaults describe the worked default of control.md."""

    cylinder: Cylinder = field(default_factory=Cylinder)
    p_supply: float = spec(7e5, gt=1.2e5, le=2e6, unit="Pa abs")
