"""Position-only feedback: estimate x2 and x3 from the measured position (control.md section 5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pneuservo.config.typed import spec


@dataclass(frozen=True)
class EstimatorParams:
    """Which estimator runs, and its tuning."""

    kind: Literal["kalman"] = "kalman"
