"""The paper's linear model as a plant (control.md section 2), integrated with RK4."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pneuservo.config.typed import spec
from pneuservo.model import Coefficients
from pneuservo.plant.base import Measurement, Plant
from pneuservo.plant.sensors import PositionSensor, SensorParams


@dataclass(frozen=True)
class Mismatch:
    """The true plant's coefficients as factors of the controller's model (model error)."""

    A: float = spec(1.0, gt=0)
    B: float = spec(1.0, gt=0)
    C: float = spec(1.0, gt=0)
    K1: float = spec(1.0, gt=0)
    K2: float = spec(1.0, ge=0)


class LinearPlant(Plant):
    """x1' = x2, x2' = x3, x3' = (K1 u - C x2 - B x3 - K2 Fw) / A, RK4 at dt / substeps."""

    def __init__(self, coeffs: Coefficients, dt: float, sensor: SensorParams | None = None,
                 substeps: int = 1, seed: int = 0) -> None:
        self.c = coeffs
        self.dt = dt
        self.h = dt / substeps
        self.substeps = substeps
        self.sensor = PositionSensor(sensor or SensorParams.ideal(), np.random.default_rng(seed))
        self.x = [0.0, 0.0, 0.0]

    def reset(self, x0: float | None = None) -> None:
        self.x = [0.0 if x0 is None else float(x0), 0.0, 0.0]
        self.sensor.reset(self.x[0])

    def _f(self, x2: float, x3: float, u: float, Fw: float) -> float:
        c = self.c
        return (c.K1 * u - c.C * x2 - c.B * x3 - c.K2 * Fw) / c.A

    def step(self, u: float, Fw: float = 0.0) -> None:
        x1, x2, x3 = self.x
        h = self.h
        f = self._f
        for _ in range(self.substeps):
            # RK4 on (x1, x2, x3); u and Fw are held over the period.
            a1, b1, c1 = x2, x3, f(x2, x3, u, Fw)
            a2, b2, c2 = x2 + 0.5 * h * b1, x3 + 0.5 * h * c1, f(x2 + 0.5 * h * b1, x3 + 0.5 * h * c1, u, Fw)
            a3, b3, c3 = x2 + 0.5 * h * b2, x3 + 0.5 * h * c2, f(x2 + 0.5 * h * b2, x3 + 0.5 * h * c2, u, Fw)
            a4, b4, c4 = x2 + h * b3, x3 + h * c3, f(x2 + h * b3, x3 + h * c3, u, Fw)
            x1 += h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            x2 += h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
            x3 += h / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
        self.x = [x1, x2, x3]
        self.sensor.sample(x1)

    @property
    def states(self) -> tuple[float, float, float]:
        return self.x[0], self.x[1], self.x[2]

    def measure(self) -> Measurement:
        return Measurement(self.sensor.value, math.nan, math.nan)
