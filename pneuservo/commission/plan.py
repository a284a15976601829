"""The commissioning excitation: moves across the stroke at several speeds, with holds.

What each parameter needs from the motion (physics.py):
- mass: acceleration, so every move accelerates at ``amax``;
- K_v against Coulomb friction: several cruise speeds in both directions (the force balance
  separates a term linear in x' from one in sign(x') only across speeds);
- breakaway: holds long enough for the piston to stick, then a release;
- valve conductance and the regulator: the chambers venting and filling during every move
  and after every reversal, which the moves give on their own.

The plan stays inside [margin, stroke - margin] in absolute position, whatever the start:
it first moves from the start to the low end of that band, sweeps up and down at each speed,
and returns to the start. Positions in the trajectory are relative to the start, as every
trajectory's are. It is a registered trajectory kind, so `simulate` and the daemon can play
it: ``commission:start=0.15,stroke=0.3``.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import Reference
from pneuservo.trajectory import Move, Trajectory, fill, register


@register("commission")
@dataclass
class Excitation(Trajectory):
    """Moves between the band's ends at speeds v_slow .. v_fast (``speeds`` of them), holds between."""

    start: float = spec(0.15, ge=0, unit="m", doc="absolute piston position when the excitation starts")
    stroke: float = spec(0.30, gt=0, unit="m")
    margin: float = spec(0.03, ge=0, unit="m", doc="kept clear of each end of the stroke")
    v_slow: float = spec(0.05, gt=0, unit="m/s")
    v_fast: float = spec(0.4, gt=0, unit="m/s")
    speeds: float = spec(4, ge=2, le=10, doc="number of cruise speeds, geometric from v_slow to v_fast")
    amax: float = spec(3.0, gt=0, unit="m/s^2")
    jmax: float = spec(100.0, gt=0, unit="m/s^3")
    hold: float = spec(0.4, ge=0, unit="s", doc="rest between moves (the piston sticks, then breaks free)")

    def __post_init__(self) -> None:
        lo, hi = self.margin, self.stroke - self.margin
        if not lo < hi:
            raise Invalid("margin", f"margin {self.margin} m leaves no band in a {self.stroke} m stroke")
        if not lo <= self.start <= hi:
            raise Invalid("start", f"start {self.start} m is outside the band [{lo:g}, {hi:g}] m")
        if self.v_fast < self.v_slow:
            raise Invalid("v_fast", f"must be >= v_slow ({self.v_slow} m/s)")
        n = int(round(self.speeds))
        ratio = (self.v_fast / self.v_slow) ** (1.0 / (n - 1))
        targets = [(lo, self.v_fast)]
        for i in range(n):
            v = self.v_slow * ratio**i
            targets += [(hi, v), (lo, v)]
        targets.append((self.start, self.v_fast))
        self._t0: list[float] = []
        self._x0: list[float] = []
        self._moves: list[Move] = []
        t, x = 0.0, self.start
        for target, v in targets:
            if abs(target - x) < 1e-9:
                continue
            move = Move(distance=target - x, vmax=v, amax=self.amax, jmax=self.jmax)
            self._t0.append(t)
            self._x0.append(x - self.start)
            self._moves.append(move)
            t += move.duration + self.hold
            x = target
        self.duration = t

    def sample_into(self, t: float, ref: Reference) -> Reference:
        i = bisect.bisect_right(self._t0, t) - 1
        if i < 0:
            return fill(ref, 0.0)
        self._moves[i].sample_into(t - self._t0[i], ref)
        ref.x += self._x0[i]
        return ref

    @property
    def band(self) -> tuple[float, float]:
        """The absolute positions the reference spans."""
        return self.margin, self.stroke - self.margin
