"""pneuservo.metrics.compute for N columns at once: the same values, column by column.

The rules (windows, the step detection, the 2 % band, the valve's hysteresis) are those
of pneuservo/metrics.py, written for (n_steps, N) arrays; tests/test_batch.py checks every
field against the scalar function. Reductions run on contiguous rows of the transposed
signals, so numpy sums each column in the same order as the scalar's 1-D arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from pneuservo.metrics import Metrics

Array = np.ndarray


@dataclass(frozen=True)
class BatchMetrics:
    """One array (N,) per field of pneuservo.metrics.Metrics; NaN where the scalar gives None."""

    rms_error: Array
    max_error: Array
    overshoot: Array
    settling_time: Array
    steady_state_error: Array
    effort: Array
    valve_switchings: Array
    switchings_per_s: Array

    def __len__(self) -> int:
        return int(self.rms_error.shape[0])

    def __getitem__(self, i: int) -> Metrics:
        """Column i as the scalar Metrics (None for a step metric that does not apply)."""
        def opt(a: Array) -> float | None:
            return None if math.isnan(a[i]) else float(a[i])
        return Metrics(float(self.rms_error[i]), float(self.max_error[i]), opt(self.overshoot),
                       opt(self.settling_time), float(self.steady_state_error[i]), float(self.effort[i]),
                       int(self.valve_switchings[i]), float(self.switchings_per_s[i]))

    def rows(self) -> list[Metrics]:
        return [self[i] for i in range(len(self))]

    def as_dict(self) -> dict[str, Array]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def valve_switchings(u: Array, hysteresis: float | Array) -> Array:
    """metrics.valve_switchings per column of u (n_steps, N): valve changes with hysteresis."""
    half = 0.5 * np.asarray(hysteresis, float)
    valve = u[0] >= 0  # the initial position, then selected by u[0] like every later sample
    valve = np.where(u[0] > half, True, np.where(u[0] < -half, False, valve))
    count = np.zeros(u.shape[1], dtype=np.int64)
    for row in u[1:]:
        new = np.where(row > half, True, np.where(row < -half, False, valve))
        count += new != valve
        valve = new
    return count


def compute(t: Array, x_ref: Array, x: Array, u: Array, eval_from: float | None = None,
            hysteresis: float | Array = 2000.0) -> BatchMetrics:
    """Metrics of every column; t (n_steps,), the others (n_steps, N)."""
    e = np.ascontiguousarray((x_ref - x).T)  # (N, n_steps): each column's samples contiguous
    uT = np.ascontiguousarray(u.T)
    bad = ~np.isfinite(e).all(axis=1)
    t_end = t[-1]
    start = t_end / 2 if eval_from is None else eval_from
    win = t >= start - 1e-12
    tail = t >= t[0] + 0.9 * (t_end - t[0]) - 1e-12
    settled_from = t >= t[0] + 0.7 * (t_end - t[0])
    with np.errstate(invalid="ignore", over="ignore"):
        rms = np.sqrt(np.mean(e[:, win] ** 2, axis=1))
        max_error = np.max(np.abs(e[:, win]), axis=1)
        sse = np.mean(np.abs(e[:, tail]), axis=1)
        effort = np.sqrt(np.mean(uT**2, axis=1))
    # Step metrics: where the reference is settled over the last 30 % and moved.
    n_steps, n_cols = x.shape
    final, x0 = x_ref[-1], x[0]
    change = final - x0
    is_step = (np.ptp(x_ref[settled_from], axis=0) <= 1e-12) & (np.abs(change) > 1e-9) & ~bad
    moved = np.abs(x_ref - x0) > 1e-12
    t_start = np.where(moved.any(axis=0), t[np.argmax(moved, axis=0)], t[0])
    direction = np.copysign(1.0, change)
    with np.errstate(invalid="ignore", divide="ignore"):
        overshoot = np.maximum(0.0, np.max((x - final) * direction, axis=0) / np.abs(change))
    outside = np.abs(x - final) > 0.02 * np.abs(change)
    last = n_steps - 1 - np.argmax(outside[::-1], axis=0)
    after = t[np.minimum(last + 1, n_steps - 1)] - t_start
    settling = np.where(~outside.any(axis=0), 0.0, np.where(last == n_steps - 1, math.inf, after))
    nan = np.full(n_cols, math.nan)
    u0 = np.nan_to_num(u)
    switchings = valve_switchings(u0, hysteresis)
    i0 = int(np.argmax(win)) if win.any() else n_steps - 1
    span = t_end - t[i0]
    rate = (switchings - valve_switchings(u0[:i0 + 1], hysteresis)) / span if span > 0 else np.zeros(n_cols)
    return BatchMetrics(
        rms_error=np.where(bad, nan, rms),
        max_error=np.where(bad, nan, max_error),
        overshoot=np.where(is_step, overshoot, nan),
        settling_time=np.where(is_step, settling, nan),
        steady_state_error=np.where(bad, nan, sse),
        effort=np.where(bad, nan, effort),
        valve_switchings=switchings,
        switchings_per_s=rate,
    )
