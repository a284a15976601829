"""Tracking metrics that turn each of the paper's figures into a row of a table."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hal.messages import Valve
from pneuservo.actuation import ValveSelector


@dataclass(frozen=True)
class Metrics:
    """All in SI. Step metrics are None when the reference is not settled at the end.

    rms_error, max_error: over t >= eval_from (default: the second half of the run).
    overshoot: the peak beyond the final reference, as a fraction of the reference's change.
    settling_time: the last time |x - x_ref_final| left the 2 % band of the change.
    steady_state_error: mean |e| over the last 10 % of the run.
    effort: RMS of u [Pa]. valve_switchings: valve position changes (hysteresis as the HAL's,
    replayed on the applied u, which gives the control path's count exactly).
    switchings_per_s: the switchings inside the RMS window per second of it (at rest after
    settling, when eval_from is past the settling).
    """

    rms_error: float
    max_error: float
    overshoot: float | None
    settling_time: float | None
    steady_state_error: float
    effort: float
    valve_switchings: int
    switchings_per_s: float

    def as_dict(self) -> dict:
        return asdict(self)


def valve_switchings(u: np.ndarray, hysteresis: float) -> int:
    selector = ValveSelector(hysteresis, Valve.A if u[0] >= 0 else Valve.B)
    last = selector.select(float(u[0]))
    count = 0
    for value in u[1:]:
        valve = selector.select(float(value))
        count += valve != last
        last = valve
    return count


def compute(t: np.ndarray, x_ref: np.ndarray, x: np.ndarray, u: np.ndarray,
            eval_from: float | None = None, hysteresis: float = 2000.0) -> Metrics:
    e = x_ref - x
    t_end = t[-1]
    start = t_end / 2 if eval_from is None else eval_from
    win = t >= start - 1e-12
    u0 = np.nan_to_num(u)
    switchings = valve_switchings(u0, hysteresis)
    i0 = int(np.argmax(win)) if win.any() else len(t) - 1
    span = t_end - t[i0]
    rate = (switchings - valve_switchings(u0[:i0 + 1], hysteresis)) / span if span > 0 else 0.0
    if not np.all(np.isfinite(e)):
        nan = math.nan
        return Metrics(nan, nan, None, None, nan, nan, switchings, rate)
    tail = t >= t[0] + 0.9 * (t_end - t[0]) - 1e-12
    overshoot = settling = None
    settled_from = t >= t[0] + 0.7 * (t_end - t[0])
    final = x_ref[-1]
    change = final - x[0]
    if np.ptp(x_ref[settled_from]) <= 1e-12 and abs(change) > 1e-9:
        moved = np.nonzero(np.abs(x_ref - x[0]) > 1e-12)[0]
        t_start = t[moved[0]] if moved.size else t[0]
        direction = math.copysign(1.0, change)
        overshoot = max(0.0, float(np.max((x - final) * direction)) / abs(change))
        outside = np.abs(x - final) > 0.02 * abs(change)
        idx = np.nonzero(outside)[0]
        if idx.size == 0:
            settling = 0.0
        elif idx[-1] == len(t) - 1:
            settling = math.inf
        else:
            settling = float(t[idx[-1] + 1] - t_start)
    return Metrics(
        rms_error=float(np.sqrt(np.mean(e[win] ** 2))),
        max_error=float(np.max(np.abs(e[win]))),
        overshoot=overshoot,
        settling_time=settling,
        steady_state_error=float(np.mean(np.abs(e[tail]))),
        effort=float(np.sqrt(np.mean(u**2))),
        valve_switchings=switchings,
        switchings_per_s=float(rate),
    )
