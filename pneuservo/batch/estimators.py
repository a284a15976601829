"""The kalman and pressure estimators (pneuservo.estimator) as arrays, one design per column.

The gains are designed by the scalar estimators themselves (one per distinct model, sensor
and tuning: a sweep over friction does not redesign the Kalman filter), then the per-cycle
prediction and correction are written again here for arrays of shape (N,). The scalar code
is the 1 kHz loop's, this is the batch mode's; tests/test_batch.py runs both on the same
closed loops and fails when they drift apart. The arithmetic keeps the scalar order, so
only numpy's tanh (an ulp from the math module's) separates a column from its scalar run.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pneuservo.estimator import Gate, KalmanEstimator, PressureEstimator, SteadyKalman

Array = np.ndarray


def _rows(ests: Sequence[object], name: str) -> list[Array]:
    """The per-column tuple attribute ``name`` (a flattened matrix or a gain) as one array per entry."""
    return [np.array(col) for col in zip(*(getattr(e, name) for e in ests))]


class _GateBatch:
    """estimator.Gate per column: a correction is skipped when the innovation is non-finite,
    or beyond the gate, unless GIVE_UP were skipped in a row."""

    def __init__(self, ests: Sequence[SteadyKalman]) -> None:
        self.limit = np.array([e.gate.limit for e in ests])
        self.gated = bool(np.isfinite(self.limit).any())
        self.count = np.zeros(len(ests), dtype=np.int64)

    def reset(self) -> None:
        self.count[:] = 0

    def accept(self, e: Array) -> Array:
        finite = np.isfinite(e)
        if not self.gated:
            return finite
        ok = finite & ((np.abs(e) <= self.limit) | (self.count >= Gate.GIVE_UP))
        self.count = np.where(finite, np.where(ok, 0, self.count + 1), self.count)
        return ok


class KalmanBatch:
    """KalmanEstimator per column: steady-state filter on (x1, x2, x3, d), optional regulator lag."""

    kind = "kalman"

    def __init__(self, ests: Sequence[KalmanEstimator]) -> None:
        self.f = _rows(ests, "_f")
        self.ge, self.gu, self.k = _rows(ests, "_ge"), _rows(ests, "_gu"), _rows(ests, "_k")
        self.ae, self.be = np.array([e.ae for e in ests]), np.array([e.be for e in ests])
        self.lam = np.array([e.c.lam for e in ests])
        self.gate = _GateBatch(ests)

    def reset(self, x1: Array, u0: Array) -> None:
        self.x1, self.x2, self.x3 = x1.copy(), np.zeros_like(x1), np.zeros_like(x1)
        self.d, self.ue = -self.lam * u0, u0.copy()
        self.gate.reset()

    def update(self, y: Array, u: Array, p1: Array | None, p2: Array | None) -> tuple[Array, Array, Array]:
        f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33 = self.f
        ge0, ge1, ge2, ge3 = self.ge
        gu0, gu1, gu2, gu3 = self.gu
        x1, x2, x3, d, ue = self.x1, self.x2, self.x3, self.d, self.ue
        x1, x2, x3, d = (f00 * x1 + f01 * x2 + f02 * x3 + f03 * d + ge0 * ue + gu0 * u,
                         f10 * x1 + f11 * x2 + f12 * x3 + f13 * d + ge1 * ue + gu1 * u,
                         f20 * x1 + f21 * x2 + f22 * x3 + f23 * d + ge2 * ue + gu2 * u,
                         f30 * x1 + f31 * x2 + f32 * x3 + f33 * d + ge3 * ue + gu3 * u)
        self.ue = self.ae * ue + self.be * u
        e = y - x1
        ok = self.gate.accept(e)
        e = np.where(ok, e, 0.0)
        k0, k1, k2, k3 = self.k
        self.x1, self.x2, self.x3, self.d = x1 + k0 * e, x2 + k1 * e, x3 + k2 * e, d + k3 * e
        return self.x1, self.x2, self.x3


class PressureBatch:
    """PressureEstimator per column: Kalman on (x1, x2, b) driven by the pressure force (eq 1)."""

    kind = "pressure"

    def __init__(self, ests: Sequence[PressureEstimator]) -> None:
        for name in ("S1m", "S2m", "atm", "kv", "fc", "fs", "v_st", "vs", "_qs", "_re", "_s_lo", "_s_hi", "_v_learn"):
            setattr(self, name, np.array([getattr(e, name) for e in ests]))
        self.P0 = np.array([e.params.s_prior**2 if e.params.q_s > 0 else 0.0 for e in ests])
        self.f, self.g, self.k = _rows(ests, "_f"), _rows(ests, "_g"), _rows(ests, "_k")
        self.gate = _GateBatch(ests)

    def reset(self, x1: Array, u0: Array) -> None:
        z = np.zeros_like(x1)
        self.x1, self.x2, self.b, self.x3, self.a = x1.copy(), z, z, z, z
        self.s, self.P_s, self.z1, self.z2, self.zb = np.ones_like(x1), self.P0.copy(), z, z, z
        self._fresh = True
        self.gate.reset()

    def update(self, y: Array, u: Array, p1: Array | None, p2: Array | None) -> tuple[Array, Array, Array]:
        f00, f01, f02, f10, f11, f12, f20, f21, f22 = self.f
        g0, g1, g2 = self.g
        a_prev = self.a
        if p1 is None or p2 is None:  # no pressures measured: the force is held, as for NaN
            a = a_prev
        else:
            a = self.S1m * p1 - self.S2m * p2 - self.atm
            a = np.where(np.isfinite(a), a, a_prev)
        if self._fresh:  # at rest on the first reading: b balances the pressure force
            a_prev, self.b, self._fresh = a, -a, False
        x1, x2, b, s = self.x1, self.x2, self.b, self.s
        kv, vs, fs = self.kv, self.vs, self.fs
        am = 0.5 * (a_prev + a)
        held = np.abs(x2) < self.v_st  # PressureEstimator's stiction and its scale s
        fh = am - kv * x2
        g = s * fh + b
        up, down = g > s * fs, g < -s * fs
        fm = am - kv * x2 - self.fc * np.tanh(x2 / vs)
        w = np.where(held, np.where(up, g - s * fs, np.where(down, g + s * fs, 0.0)) + kv * x2 - b, s * fm + kv * x2)
        dw = np.where(held, np.where(up, fh - fs, np.where(down, fh + fs, 0.0)), fm)
        z1, z2, zb = self.z1, self.z2, self.zb
        x1, x2, b = (f00 * x1 + f01 * x2 + f02 * b + g0 * w,
                     f10 * x1 + f11 * x2 + f12 * b + g1 * w,
                     f20 * x1 + f21 * x2 + f22 * b + g2 * w)
        z1, z2, zb = (f00 * z1 + f01 * z2 + f02 * zb + g0 * dw,
                      f10 * z1 + f11 * z2 + f12 * zb + g1 * dw,
                      f20 * z1 + f21 * z2 + f22 * zb + g2 * dw)
        P = self.P_s + self._qs
        e = y - x1
        ok = self.gate.accept(e)
        e = np.where(ok, e, 0.0)
        k0, k1, k2 = self.k
        x1, x2, b = x1 + k0 * e, x2 + k1 * e, b + k2 * e
        hp = np.where(ok & ~held & (np.abs(self.x2) >= self._v_learn), z1 * P, 0.0)
        ks = hp / (z1 * hp + self._re)
        P = P - ks * hp
        z1, z2, zb = np.where(ok, (z1 - k0 * z1, z2 - k1 * z1, zb - k2 * z1), (z1, z2, zb))
        ds = ks * e
        ds = np.where(s + ds < self._s_lo, self._s_lo - s, np.where(s + ds > self._s_hi, self._s_hi - s, ds))
        s, x1, x2, b = s + ds, x1 + z1 * ds, x2 + z2 * ds, b + zb * ds
        self.x1, self.x2, self.b, self.a, self.s, self.P_s = x1, x2, b, a, s, P
        self.z1, self.z2, self.zb = z1, z2, zb
        g = s * (a - kv * x2) + b
        sfs = s * fs
        self.x3 = np.where(np.abs(x2) < self.v_st, np.where(g > sfs, g - sfs, np.where(g < -sfs, g + sfs, 0.0)),
                           s * (a - kv * x2 - self.fc * np.tanh(x2 / vs)) + b)
        return x1, x2, self.x3


def make_batch_estimator(kind: str, ests: Sequence[object]) -> KalmanBatch | PressureBatch:
    """The batch form of the scalar estimators ``ests`` (one per column, all of ``kind``)."""
    if kind == "kalman":
        return KalmanBatch(ests)  # type: ignore[arg-type]
    if kind == "pressure":
        return PressureBatch(ests)  # type: ignore[arg-type]
    raise ValueError(f"estimator.kind: the batch mode runs kalman and pressure, not {kind!r}")


__all__ = ["KalmanBatch", "PressureBatch", "make_batch_estimator"]
