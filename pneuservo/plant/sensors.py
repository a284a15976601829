"""Sensor models shared by the plants: resolution, white noise, delay and outliers."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pneuservo.config.typed import spec


@dataclass(frozen=True)
class SensorNoise:
    """Resolution and noise of the position and pressure sensors: what the estimators design
    their measurement noise from (``axis.sensor``), and part of the simulated sensors."""

    resolution: float = spec(10e-6, ge=0, le=1e-3, unit="m")
    noise: float = spec(5e-6, ge=0, le=1e-2, unit="m RMS")
    pressure_resolution: float = spec(100.0, ge=0, unit="Pa")
    pressure_noise: float = spec(500.0, ge=0, unit="Pa RMS")

    @classmethod
    def ideal(cls):
        return cls(resolution=0.0, noise=0.0, pressure_resolution=0.0, pressure_noise=0.0)


@dataclass(frozen=True)
class SensorParams(SensorNoise):
    """The simulated sensors (``simulator.sensor``): resolution and noise, delay in samples,
    outliers, and how their readings err: reading = gain * value + offset, before noise and
    quantisation. The controller converts readings with rig.position and rig.pressure (scale,
    offset), as the HAL does on a real rig; a gain or offset here that those do not undo is a
    sensor the controller mis-reads.
    """

    delay: int = spec(0, ge=0, le=100, unit="samples")
    outlier_rate: float = spec(0.0, ge=0, le=1, doc="probability of an outlier per sample")
    outlier_size: float = spec(1e-3, ge=0, unit="m")
    position_gain: float = spec(1.0, gt=0.5, lt=2.0, doc="position reading per metre of travel")
    position_offset: float = spec(0.0, ge=-1.0, le=1.0, unit="m", doc="position reading at x = 0")
    pressure_gain: float = spec(1.0, gt=0.5, lt=2.0, doc="pressure reading per Pa")
    pressure_offset: float = spec(0.0, ge=-1e5, le=1e5, unit="Pa", doc="pressure reading error at any pressure")


def quantise(value: float, step: float) -> float:
    return round(value / step) * step if step > 0 else value


class PositionSensor:
    """Samples the true position once per period; ``value`` is the delayed, noisy reading."""

    def __init__(self, params: SensorParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        self.buf: deque[float] = deque(maxlen=params.delay + 1)
        self.value = 0.0

    def reset(self, x: float) -> None:
        self.buf.clear()
        self.sample(x)

    def sample(self, x: float) -> None:
        p = self.p
        y = p.position_gain * x + p.position_offset + (p.noise * self.rng.standard_normal() if p.noise > 0 else 0.0)
        if p.outlier_rate > 0 and self.rng.random() < p.outlier_rate:
            y += p.outlier_size * math.copysign(1.0, self.rng.random() - 0.5)
        self.buf.append(quantise(y, p.resolution))
        self.value = self.buf[0]


class PressureSensor:
    """A pressure reading [Pa abs] with noise and resolution."""

    def __init__(self, params: SensorParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng

    def read(self, p: float) -> float:
        s = self.p
        noise = s.pressure_noise * self.rng.standard_normal() if s.pressure_noise > 0 else 0.0
        return quantise(s.pressure_gain * p + s.pressure_offset + noise, s.pressure_resolution)
