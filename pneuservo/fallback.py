"""Position-only fallback of the pressure-aided estimator (issue 10, part 6).

The pressure estimator (pneuservo.estimator, kind ``pressure``) takes the piston's acceleration
from the two chamber pressures. When the rig has no pressure sensors, or they fail, that
acceleration is wrong, and so is every state the law is fed. ``PressureFallback`` runs the
position-only Kalman filter (kind ``kalman``, the paper's model driven by the applied u) beside
it every cycle, so that it is always warm, and hands over to it, bumplessly, once the pressures
are found bad:

- not there or not finite, or outside the sensor's range (the rig passes NaN for a reading it
  found out of range), for one cycle;
- stuck: both readings bit-identical for ``stuck_time`` while the position moved more than
  ``stuck_travel`` (a moving piston changes both chamber volumes, so real pressures move).

The fallback holds until reset() (the drive resets the estimator at enable and reset-fault),
which tries the pressures again. The drive raises the warning PRESSURE_FALLBACK (105) and
keeps control; at the hand-over it returns MDSC's estimates to nominal and holds beta^ while
x3 is the Kalman's (``model_x3``, docs/control.md section 5).
"""

from __future__ import annotations

import math

from pneuservo.estimator import Estimator, KalmanEstimator, PressureEstimator

NOT_FINITE, STUCK = 1, 2  # why the pressures were given up (the fault's value)
STUCK_TIME = 0.2  # [s] bit-identical readings while the piston moves that are stuck (the default)
REASONS = {NOT_FINITE: "missing, not finite or out of range", STUCK: "stuck while the piston moved"}


class PressureFallback(Estimator):
    """A PressureEstimator with a KalmanEstimator beside it; see the module docstring."""

    kind = "pressure"

    def __init__(self, pressure: PressureEstimator, kalman: KalmanEstimator,
                 stuck_time: float = STUCK_TIME, stuck_travel: float = 0.001) -> None:
        self.pressure, self.kalman = pressure, kalman
        self.stuck_time, self.stuck_travel = stuck_time, stuck_travel
        self.reset(0.0)

    def reset(self, x1: float, u0: float = 0.0) -> None:
        self.pressure.reset(x1, u0)
        self.kalman.reset(x1, u0)
        self.fallen = 0  # 0 while the pressures are used, else NOT_FINITE or STUCK
        self._p = (math.nan, math.nan)
        self._same = 0.0  # time both readings have not changed [s]
        self._y_lo = self._y_hi = math.nan  # the position's span over that time

    def _check(self, dt: float, y: float, p1: float, p2: float) -> int:
        if not (p1 == p1 and p2 == p2 and abs(p1) != math.inf and abs(p2) != math.inf):
            return NOT_FINITE
        if (p1, p2) != self._p:
            self._p, self._same = (p1, p2), 0.0
            self._y_lo = self._y_hi = y
            return 0
        self._same += dt
        if y == y:  # the span of the position while the pressures stand still (NaN: not yet)
            if not self._y_lo <= y:
                self._y_lo = y
            if not self._y_hi >= y:
                self._y_hi = y
        if self._same >= self.stuck_time and self._y_hi - self._y_lo > self.stuck_travel:
            return STUCK
        return 0

    def update(self, dt: float, y: float, u: float, p1: float = math.nan,
               p2: float = math.nan) -> tuple[float, float, float]:
        xk = self.kalman.update(dt, y, u, p1, p2)
        if not self.fallen:
            self.fallen = self._check(dt, y, p1, p2)
            if not self.fallen:
                return self.pressure.update(dt, y, u, p1, p2)
        return xk

    @property
    def model_x3(self) -> bool:  # type: ignore[override] - the Kalman's once fallen
        return bool(self.fallen)

    @property
    def s(self) -> float:  # the pressure estimate's mass scale (kept once fallen)
        return self.pressure.s

    def reset_scale(self) -> None:
        self.pressure.reset_scale()

    @property
    def reason(self) -> str:
        return REASONS.get(self.fallen, "")

    def signals(self) -> dict[str, float]:
        sig = (self.kalman if self.fallen else self.pressure).signals()
        sig["fallback"] = float(self.fallen)
        return sig

    @classmethod
    def from_config(cls, cfg) -> "PressureFallback":
        return cls(PressureEstimator.from_config(cfg), KalmanEstimator.from_config(cfg))
