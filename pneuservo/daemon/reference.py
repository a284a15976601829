"""The drive's reference generator: hold, a move or trajectory from a base, or a quick stop.

Absolute positions [m]. ``sample`` fills one reused ``Reference`` per cycle with plain
floats; it allocates nothing.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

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


@dataclass(frozen=True)
class Extent:
    """What a trajectory demands over its whole duration, relative to its start: the lowest
    and highest position [m] (None when unbounded: a ramp), the largest |v| [m/s] and |a|
    [m/s^2], each with the time it occurs [s]. Computed once, where a command is validated
    (not in the loop's cycle); ``refusal`` is the cheap check against a base position."""

    lo: tuple[float, float] | None
    hi: tuple[float, float] | None
    v: tuple[float, float]
    a: tuple[float, float]

    @classmethod
    def of(cls, traj: Trajectory, dt: float) -> "Extent":
        """Sampled every period dt (at most MAX_SAMPLES points) over the whole duration (one
        period of a sine). A step's jump has no derivative to check (the controller follows
        it at its own limits); an unbounded trajectory has its v and a checked over its first
        second after it starts, and is braked before the end positions instead."""
        span = horizon(traj)
        bounded = span is not None
        if span is None:
            span = getattr(traj, "time", 0.0) + 1.0
        n = max(2, min(MAX_SAMPLES, int(span / dt) + 1))
        probe = Reference()
        lo, hi, v, a = (math.inf, 0.0), (-math.inf, 0.0), (0.0, 0.0), (0.0, 0.0)
        for i in range(n + 1):
            t = span * i / n
            traj.sample_into(t, probe)
            x, av, aa = probe.x, abs(probe.v), abs(probe.a)
            if x < lo[0]:
                lo = (x, t)
            if x > hi[0]:
                hi = (x, t)
            if av > v[0]:
                v = (av, t)
            if aa > a[0]:
                a = (aa, t)
        return cls(lo if bounded else None, hi if bounded else None, v, a)

    def refusal(self, base: float, x_min: float, x_max: float, v_limit: float, a_limit: float) -> str:
        """Why the trajectory started at ``base`` [m] cannot run, or '' if it can."""
        for ext in (self.lo, self.hi):
            if ext is not None and not x_min <= base + ext[0] <= x_max:
                return (f"position {base + ext[0]:.6g} m at t = {ext[1]:.4g} s is outside the software end "
                        f"positions [{x_min:.6g}, {x_max:.6g}] m")
        if self.v[0] > v_limit:
            return f"velocity {self.v[0]:.4g} m/s at t = {self.v[1]:.4g} s is over drive.v_limit {v_limit:g} m/s"
        if self.a[0] > a_limit:
            return (f"acceleration {self.a[0]:.4g} m/s^2 at t = {self.a[1]:.4g} s is over drive.a_limit "
                    f"{a_limit:g} m/s^2")
        return ""


MAX_SAMPLES = 200_000  # a trajectory's extent costs at most this many samples (about 0.3 s)


class ReferenceGenerator:
    """The absolute reference: hold, a move or trajectory from a base position, or a stop.

    A trajectory checked whole before it started (``check_trajectory``) stays inside by
    itself. One that could not be (a ramp: ``braked``) is braked in time by a jerk-limited
    stop at (D, J) that ends ``margin`` inside the end position ahead, planned from the
    reference's motion and the measured one (whichever would reach further), and then
    held there (``clipped`` is set for that cycle). As a backstop the reference is clipped at
    the end positions (v, a, j zeroed), except in a stop, which runs down from its own motion,
    and never past where it stood when the end positions last changed (``limits``).
    """

    def __init__(self, x_min: float, x_max: float, D: float, J: float, margin: float = 0.0) -> None:
        self.ref = Reference()
        self.mode = Mode.HOLD
        self.traj: Trajectory | None = None
        self.base = self.t0 = 0.0
        self.target = math.nan
        self.duration = math.inf
        self.finished = True
        self.clipped = False
        self.then_hold = False  # a stop that ends in HOLD (braking at an end position)
        self.braked = False  # the trajectory's extent was not checked: brake before the limits
        self.xm = math.nan  # the measured position [m] and velocity [m/s], set by the drive
        self.vm = 0.0
        self.limits(x_min, x_max, D, J, margin)

    def limits(self, x_min: float, x_max: float, D: float, J: float, margin: float = 0.0) -> None:
        """End positions [m], the braking deceleration D [m/s^2] and jerk J [m/s^3], and how
        far inside the end positions [m] a braked stop ends."""
        self.x_min, self.x_max, self.D_brake, self.J_brake, self.margin = x_min, x_max, D, J, margin
        # Where the reference is (and began) stays allowed: end positions narrowed past it by a
        # reload are the end-position check's to act on (a stop where it stands), not a clip's
        # to pull it in (the controller then drove the piston to the new end position).
        x = self.ref.x
        self.lo, self.hi = min(x_min, self.base, x), max(x_max, self.base, x)

    def brake_refusal(self, base: float, v: float, dt: float) -> str:
        """Why a trajectory that runs on at v [m/s] from base [m] (a ramp: braked, not checked
        whole) could not be stopped at (D, J) by ``margin`` inside the end position ahead, or ''."""
        if v == 0.0:
            return ""
        room = (self.x_max - self.margin - base) if v > 0 else (base - self.x_min - self.margin)
        need = self._stop_need(v, 0.0, dt)
        if need <= room:
            return ""
        return (f"a stop from {abs(v):.4g} m/s needs {need * 1e3:.4g} mm (drive.quick_stop_deceleration, "
                f"quick_stop_jerk) and {max(room, 0.0) * 1e3:.4g} mm are left before drive.brake_margin "
                f"inside the end position ahead")

    def hold(self, x: float) -> None:
        r = self.ref
        r.x, r.v, r.a, r.j = x, 0.0, 0.0, 0.0
        self.mode, self.traj, self.target, self.finished = Mode.HOLD, None, math.nan, True
        self.base = x
        self.limits(self.x_min, self.x_max, self.D_brake, self.J_brake, self.margin)

    def start(self, t: float, traj: Trajectory, mode: Mode, target: float = math.nan) -> None:
        self.base, self.t0, self.traj, self.mode, self.target = self.ref.x, t, traj, mode, target
        self.duration = end_time(traj)
        self.braked = mode is Mode.TRAJECTORY and horizon(traj) is None
        self.finished = False
        self.limits(self.x_min, self.x_max, self.D_brake, self.J_brake, self.margin)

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
            elif self.braked:
                brake = self._near_limit(r.x, r.v, r.a, dt) or (
                    self.xm == self.xm and self._near_limit(self.xm, self.vm, 0.0, dt))
                if brake:
                    self.stop(self.D_brake, self.J_brake, then_hold=True)
        elif mode is Mode.STOP:
            if not self.finished:
                self._stop_step(dt)
                if self.finished and self.then_hold:
                    self.mode, self.base = Mode.HOLD, r.x
            if self.mode is Mode.STOP:
                self.clipped = False
                return r  # a stop runs down from its own motion: never pulled in (see limits)
        x = r.x
        clip = x < self.lo or x > self.hi
        if clip:
            r.x, r.v, r.a, r.j = (self.lo if x < self.lo else self.hi), 0.0, 0.0, 0.0
        self.clipped = clip or brake
        return r

    def _near_limit(self, x: float, v: float, a: float, dt: float) -> bool:
        """Would a stop begun now (braking at D, J) end past the margin inside the end position ahead?"""
        if v == 0.0:
            return False
        s = 1.0 if v > 0 else -1.0
        reach = x + s * self._stop_need(v, a, dt)
        return reach > self.hi - self.margin if s > 0 else reach < self.lo + self.margin

    def _stop_need(self, v: float, a: float, dt: float) -> float:
        """Travel [m] of a stop at (D, J) begun a period from now, from speed v and acceleration a."""
        J = self.J_brake
        # an acceleration along v adds the speed gained while jerking it down to 0
        a_on = a if v > 0 else -a
        v_eff = abs(v) + (a_on * a_on / (2.0 * J) if a_on > 0 else 0.0)
        return stop_distance(v_eff, self.D_brake, J) + abs(v) * dt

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
