"""The rig's devices in SI units: the sensors the DSP samples and the actuators it drives.

Each device is a thin, validated calibration over its config section (hal.config) and does
plain float arithmetic only, because the rig calls it every 1 ms. The DSP reports readings
already in SI; the sensors here apply the rig's correction (scale, offset) and its range
check, so that a miscalibrated or broken sensor shows up as a flag, not as a wrong state.
"""

from __future__ import annotations

import math

from hal.config import PositionConfig, PressureConfig, RegulatorConfig, ValveConfig
from hal.messages import Valve as ValvePosition
from pneuservo.actuation import ValveSelector, set_pressure


class PositionSensor:
    """Piston position [m]: x = scale * reading + offset, in range when in [x_min, x_max]."""

    def __init__(self, cfg: PositionConfig) -> None:
        self.cfg = cfg
        self._scale = cfg.scale
        self._offset = cfg.offset
        self._lo = cfg.x_min
        self._hi = cfg.x_max

    def convert(self, reading: float) -> float:
        return self._scale * reading + self._offset

    def in_range(self, x: float) -> bool:
        # NaN compares false both ways, so it is out of range too.
        return self._lo <= x <= self._hi


class PressureSensor:
    """Chamber pressure [Pa abs]: p = scale * reading + offset, in range when in [p_min, p_max]."""

    def __init__(self, cfg: PressureConfig) -> None:
        self.cfg = cfg
        self._scale = cfg.scale
        self._offset = cfg.offset
        self._lo = cfg.p_min
        self._hi = cfg.p_max

    def convert(self, reading: float) -> float:
        return self._scale * reading + self._offset

    def in_range(self, p: float) -> bool:
        return self._lo <= p <= self._hi


class Regulator:
    """Proportional pressure regulator: linear calibration set pressure [Pa gauge] <-> input [V].

    Both directions clamp to the calibrated range, so no command can leave it. The safe
    voltage is the calibration's lowest, ``v_min`` (0 V with the default 0-10 V regulator).
    """

    def __init__(self, cfg: RegulatorConfig) -> None:
        self.cfg = cfg
        self.v_min = cfg.v_min
        self.v_max = cfg.v_max
        self.p_min = cfg.p_min
        self.p_max = cfg.p_max
        self._v_per_pa = (cfg.v_max - cfg.v_min) / (cfg.p_max - cfg.p_min)
        self.safe_voltage = cfg.v_min

    def voltage(self, p_set: float) -> float:
        """The input voltage [V] for a set pressure [Pa gauge], clamped to [v_min, v_max]."""
        v = self.v_min + (p_set - self.p_min) * self._v_per_pa
        if not v > self.v_min:  # also catches NaN: an undefined set pressure means no pressure
            return self.v_min
        return self.v_max if v > self.v_max else v

    def pressure(self, voltage: float) -> float:
        """The set pressure [Pa gauge] a voltage asks for, clamped to [p_min, p_max]."""
        p = self.p_min + (voltage - self.v_min) / self._v_per_pa
        if not p > self.p_min:
            return self.p_min
        return self.p_max if p > self.p_max else p

    def accepts(self, voltage: float) -> bool:
        """Whether a commanded voltage lies inside the calibrated range (the DSP's range check)."""
        return math.isfinite(voltage) and self.v_min <= voltage <= self.v_max


class Valve:
    """The 5/2 valve: position from the sign of u with hysteresis, and a configured safe position."""

    def __init__(self, cfg: ValveConfig) -> None:
        self.cfg = cfg
        self.safe = ValvePosition[cfg.safe]
        self.selector = ValveSelector(cfg.follow_band, initial=self.safe)

    def select(self, u: float) -> ValvePosition:
        """The position for the signed command u [Pa gauge] (control.md section 1)."""
        return self.selector.select(u)

    def set_pressure(self, u: float, valve: ValvePosition) -> float:
        """The regulator set pressure [Pa gauge] that u asks for with the valve at ``valve``."""
        return set_pressure(u, valve)

    def reset(self) -> None:
        """Forget the hysteresis state: the next select() starts from the safe position."""
        self.selector.reset(self.safe)
