"""The drive's reference generator: hold, a move or trajectory from a base, or a quick stop.

Absolute positions [m]. ``sample`` fills one reused ``Reference`` per cycle with plain
floats; it allocates nothing.
"""

from __future__ import annotations

import enum
import math

from pneuservo.control.base import Reference
from pneuservo.trajectory import Trajectory


class Mode(enum.Enum):
    HOLD = "hold"
    MOVE = "move"
    TRAJECTORY = "trajectory"
    STOP = "stop"


def stop_distance(v: float, D: float, J: float) -> float:
    """Distance [m] of a jerk-limited stop from speed v at zero acceleration (|a| <= D, |j| <= J)."""
    v = abs(v)
    if v * J <= D * D:  # the deceleration never reaches D: two jerk phases of sqrt(v/J) each
        return v * math.sqrt(v / J)
    return v * v / (2.0 * D) + v * D / (2.0 * J)


def end_time(traj: Trajectory) -> float:
    """When a trajectory comes to rest [s from its start]; inf if it never does (sine, ramp)."""
    kind = getattr(traj, "kind", "")
    if isinstance(getattr(traj, "duration", None), float):
        return traj.duration  # type: ignore[attr-defined]
    if kind == "profile":
        return traj._t[-1]  # type: ignore[attr-defined]
    if kind in ("step", "impulse", "const"):
        return getattr(traj, "time", 0.0) + getattr(traj, "width", 0.0)
    return math.inf


def horizon(traj: Trajectory) -> float | None:
    """How long to sample a trajectory to find its extent; None when unbounded (a ramp)."""
    end = end_time(traj)
    if end < math.inf:
        return end + 1e-9
    if getattr(traj, "kind", "") == "sine":
        return 1.0 / traj.frequency  # type: ignore[attr-defined]
    return None


class ReferenceGenerator:
    """The absolute reference: hold, a move or trajectory from a base position, or a stop.

    A trajectory heading for a software end position is braked in time by a jerk-limited
    stop at (D, J) and then held there (``clipped`` is set for that cycle). As a backstop the
    reference is clipped at the end positions (v, a, j zeroed), except toward a base that
    already lies outside, so that enabling at an end stop is still bumpless.
    """

    def __init__(self, x_min: float, x_max: float, D: float, J: float) -> None:
        self.ref = Reference()
        self.mode = Mode.HOLD
        self.traj: Trajectory | None = None
        self.base = self.t0 = 0.0
        self.target = math.nan
        self.duration = math.inf
        self.finished = True
        self.clipped = False
        self.then_hold = False  # a stop that ends in HOLD (braking at an end position)
        self.limits(x_min, x_max, D, J)

    def limits(self, x_min: float, x_max: float, D: float, J: float) -> None:
        """End positions [m] and the braking deceleration D [m/s^2] and jerk J [m/s^3]."""
        self.x_min, self.x_max, self.D_brake, self.J_brake = x_min, x_max, D, J
        self.lo, self.hi = min(x_min, self.base), max(x_max, self.base)

    def hold(self, x: float) -> None:
        r = self.ref
        r.x, r.v, r.a, r.j = x, 0.0, 0.0, 0.0
        self.mode, self.traj, self.target, self.finished = Mode.HOLD, None, math.nan, True
        self.base = x
        self.limits(self.x_min, self.x_max, self.D_brake, self.J_brake)

    def start(self, t: float, traj: Trajectory, mode: Mode, target: float = math.nan) -> None:
        self.base, self.t0, self.traj, self.mode, self.target = self.ref.x, t, traj, mode, target
        self.duration = end_time(traj)
        self.finished = False
        self.limits(self.x_min, self.x_max, self.D_brake, self.J_brake)

    def stop(self, D: float, J: float, then_hold: bool = False) -> None:
        self.mode, self.traj, self.D, self.J, self.finished = Mode.STOP, None, D, J, False
        self.then_hold = then_hold

    def sample(self, t: float, dt: float) -> Reference:
        r = self.ref
        mode = self.mode
        brake = False
        if mode is Mode.MOVE or mode is Mode.TRAJECTORY:
            s = t - self.t0
            self.traj.sample_into(s, r)  # type: ignore[union-attr]
            r.x += self.base
            if s >= self.duration:
                self.finished = True
            elif mode is Mode.TRAJECTORY:
                brake = self._near_limit(r.x, r.v, r.a, dt)
                if brake:
                    self.stop(self.D_brake, self.J_brake, then_hold=True)
        elif mode is Mode.STOP and not self.finished:
            self._stop_step(dt)
            if self.finished and self.then_hold:
                self.mode, self.base = Mode.HOLD, r.x
        x = r.x
        clip = x < self.lo or x > self.hi
        if clip:
            r.x, r.v, r.a, r.j = (self.lo if x < self.lo else self.hi), 0.0, 0.0, 0.0
        self.clipped = clip or brake
        return r

    def _near_limit(self, x: float, v: float, a: float, dt: float) -> bool:
        """Would a stop begun now (braking at D, J) end past the end position ahead?"""
        if v == 0.0:
            return False
        J = self.J_brake
        s = 1.0 if v > 0 else -1.0
        # an acceleration toward the limit adds the speed gained while jerking it down to 0
        a_on = a * s
        v_eff = abs(v) + (a_on * a_on / (2.0 * J) if a_on > 0 else 0.0)
        reach = x + s * (stop_distance(v_eff, self.D_brake, J) + abs(v) * dt)
        return reach > self.hi if s > 0 else reach < self.lo

    def _stop_step(self, dt: float) -> None:
        """One period of a jerk-limited stop: a follows -sign(v) min(D, sqrt(2 J |v|)), the
        acceleration from which ramping a to 0 at jerk J ends exactly at v = 0."""
        r, D, J = self.ref, self.D, self.J
        v, a = r.v, r.a
        sv = 1.0 if v > 0 else -1.0 if v < 0 else (-1.0 if a > 0 else 1.0 if a < 0 else 0.0)
        a_des = -sv * min(D, math.sqrt(2.0 * J * abs(v)))
        j = (a_des - a) / dt
        j = J if j > J else -J if j < -J else j
        x_new = r.x + v * dt + a * dt * dt / 2.0 + j * dt ** 3 / 6.0
        v_new = v + a * dt + j * dt * dt / 2.0
        a_new = a + j * dt
        if v_new * v < 0.0 or (abs(v_new) <= J * dt * dt and abs(a_new) <= J * dt):
            v_new = a_new = j = 0.0
            self.finished = True
        r.x, r.v, r.a, r.j = x_new, v_new, a_new, j
