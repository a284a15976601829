"""PID, DSC and MDSC (pneuservo.control) as arrays: one gain set and model per column.

The laws are written twice on purpose: once in plain floats for the 1 kHz loop
(pneuservo/control/pid.py, dsc.py, mdsc.py) and once here for arrays of shape (N,), the
scalar code's branches (saturation, anti-windup, projection, adaptation freeze) as
np.where/np.clip. tests/test_batch.py runs both on the same closed loops, column by column,
and fails when they drift apart. The order of operations is the scalar code's, and the
per-column constants are computed with the math module as there, so a column reproduces
its scalar controller bit for bit on the same inputs.

Only the reference position and velocity enter the laws (x1d, x1d'), as in the scalar ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pneuservo.control.base import OutputLimits
from pneuservo.control.dsc import DSCGains
from pneuservo.control.mdsc import MDSCGains
from pneuservo.control.pid import PIDGains
from pneuservo.model import Coefficients
from pneuservo.batch.plants import stack

Array = np.ndarray


class _Limits:
    """OutputLimits.clamp per column."""

    def __init__(self, limits: Sequence[OutputLimits]) -> None:
        self.u_min, self.u_max = stack(limits, "u_min"), stack(limits, "u_max")

    def clamp(self, u: Array) -> Array:
        return np.minimum(np.maximum(u, self.u_min), self.u_max)

    def applied(self, u: Array) -> None:
        """Controller.applied: only MDSC's adaptation integrates on the applied u."""


class PIDBatch(_Limits):
    """pneuservo.control.pid.PID per column (filtered derivative, conditional integration)."""

    kind = "pid"

    def __init__(self, gains: Sequence[PIDGains], limits: Sequence[OutputLimits], dt: float) -> None:
        super().__init__(limits)
        for name in ("kp", "ki", "kd", "kff_v"):
            setattr(self, name, stack(gains, name))
        self.dt = dt
        # The scalar law evaluates 1 - exp(-dt / tau_d) every period; dt is fixed here.
        self.alpha = np.array([1.0 - math.exp(-dt / g.tau_d) for g in gains])

    def _terms(self, x1: Array, xr: Array, vr: Array) -> Array:
        self.e = xr - x1
        self.de = vr - self.x1_dot
        return self.kp * self.e + self.kd * self.de + self.kff_v * vr

    def reset(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> None:
        self.x1_prev = x1
        self.x1_dot = np.zeros_like(x1)
        self.I = self.clamp(0.0 - self._terms(x1, xr, vr))
        self.u = self.clamp(np.zeros_like(x1))

    def update(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> Array:
        self.x1_dot = self.x1_dot + self.alpha * ((x1 - self.x1_prev) / self.dt - self.x1_dot)
        self.x1_prev = x1
        v = self._terms(x1, xr, vr)
        u_free = v + self.I
        self.u = self.clamp(u_free)
        e = self.e
        wind = ((u_free >= self.u_max) & (e > 0)) | ((u_free <= self.u_min) & (e < 0))
        self.I = np.where(wind, self.I, self.clamp(self.I + self.ki * e * self.dt))
        return self.u


class DSCBatch(_Limits):
    """pneuservo.control.dsc.DSC per column: S1, S2, S3 with exact first-order filters (eqs 21-27)."""

    kind = "dsc"

    def __init__(self, coeffs: Sequence[Coefficients], gains: Sequence[DSCGains],
                 limits: Sequence[OutputLimits], dt: float) -> None:
        super().__init__(limits)
        for name in ("k1", "k2", "k3", "tau2", "tau3"):
            setattr(self, name, stack(gains, name))
        self.C_A = np.array([c.C / c.A for c in coeffs])
        self.B_A = np.array([c.B / c.A for c in coeffs])
        self.beta0 = np.array([c.A / c.K1 for c in coeffs])  # 1/lambda
        self.dt = dt
        # dsc.filter_step with the period fixed: forward Euler, or the exact update exp(-dt/tau)
        # where a column has the ``lead`` option.
        self.lead = stack(gains, "lead").astype(bool)
        self.f2 = np.array([math.exp(-dt / g.tau2) for g in gains])
        self.f3 = np.array([math.exp(-dt / g.tau3) for g in gains])

    def reset(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> None:
        """Filters start at their input, as DSC.reset (u0 = 0)."""
        self.S1 = x1 - xr
        self.x2d = self.a2 = -self.k1 * self.S1 + vr
        self.S2 = x2 - self.x2d
        self.x3d = self.a3 = -self.k2 * self.S2
        self.S3 = x3 - self.x3d
        self.x2d_dot = self.x3d_dot = np.zeros_like(x1)
        self.u = self.clamp(np.zeros_like(x1))

    def _filter(self, xf: Array, a_prev: Array, tau: Array, f: Array) -> Array:
        return np.where(self.lead, a_prev + (xf - a_prev) * f, xf + self.dt * (a_prev - xf) / tau)

    def surfaces(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> None:
        self.S1 = x1 - xr  # eq 21
        a2 = -self.k1 * self.S1 + vr  # eq 22
        self.x2d = self._filter(self.x2d, self.a2, self.tau2, self.f2)  # eq 23, a2 of the last sample held
        self.x2d_dot = (a2 - self.x2d) / self.tau2
        self.a2 = a2
        self.S2 = x2 - self.x2d  # eq 24
        a3 = -self.k2 * self.S2 + self.x2d_dot  # eq 25
        self.x3d = self._filter(self.x3d, self.a3, self.tau3, self.f3)  # eq 26
        self.x3d_dot = (a3 - self.x3d) / self.tau3
        self.a3 = a3
        self.S3 = x3 - self.x3d

    def law(self, x1: Array, x2: Array, x3: Array) -> Array:
        """eq 27, before saturation."""
        return self.beta0 * (-self.k3 * self.S3 + self.C_A * x2 + self.B_A * x3 + self.x3d_dot)

    def update(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> Array:
        self.surfaces(x1, x2, x3, xr, vr)
        self.u = self.clamp(self.law(x1, x2, x3))
        return self.u


class MDSCBatch(DSCBatch):
    """pneuservo.control.mdsc.MDSC per column: adaptive th^, d0^ (projected), beta^ (projected)
    and D^ sat(S3/phi) in its widening layer, with the scalar law's freeze of every estimate whose
    change would wind up past the applied u, and its deferred adaptation on the u reported by applied()."""

    kind = "mdsc"

    def __init__(self, coeffs: Sequence[Coefficients], gains: Sequence[MDSCGains],
                 limits: Sequence[OutputLimits], dt: float) -> None:
        super().__init__(coeffs, gains, limits, dt)
        for name in ("gamma_beta", "eta_beta", "gamma_D", "eta_D", "D_max", "delta_D", "eps",
                     "gamma_0", "eta_0", "d00", "d0_max", "lambda_D", "beta_cap", "beta_speed"):
            setattr(self, name, stack(gains, name))
        self.g1, self.g2, self.g3 = (np.array([g.gamma_theta[i] for g in gains]) for i in range(3))
        self.e1, self.e2, self.e3 = (np.array([g.eta_theta[i] for g in gains]) for i in range(3))
        self.beta_lo = np.array([g.beta_range[0] for g in gains]) * self.beta0
        self.beta_hi = np.array([g.beta_range[1] for g in gains]) * self.beta0
        self.th0 = (np.zeros_like(self.C_A), -self.C_A, -self.B_A)
        self.th1, self.th2, self.th3 = self.th0
        self.d0 = self.d00.copy()
        self.beta = self.beta0.copy()
        self.D = np.zeros_like(self.C_A)
        self.origin = np.zeros_like(self.C_A)
        self.adapt_beta = True  # MDSC.adapt_beta, for every column
        self.mass_scale = None  # MDSC.mass_scale: the batch estimator whose s caps beta^
        self.beta_dead_zone = np.array([g.beta_dead_zone for g in gains])
        self._pending = False

    def law(self, x1: Array, x2: Array, x3: Array) -> Array:
        phi = np.maximum(self.eps, self.D / self.lambda_D) if self.adapt_beta else self.eps  # MDSC.law's
        self.sat = np.clip(self.S3 / phi, -1.0, 1.0)
        self.ubar = (-self.k3 * self.S3 - (self.th1 * (x1 + self.origin) + self.th2 * x2 + self.th3 * x3) - self.d0
                     + self.x3d_dot - self.D * self.sat)
        self.u_raw = self.beta * self.ubar  # eq 41
        return self.u_raw

    def adapt(self, x1: Array, x2: Array, x3: Array, u: Array) -> None:
        """Forward Euler of eq 46 with sigma-modification, projection and the freeze; u applied."""
        dt, S3 = self.dt, self.S3
        over = self.u_raw - u
        # MDSC.adapt's dead zone, on a measured x3 only: the noise's and the layer D^ makes
        dead = np.maximum(self.delta_D, self.D / self.lambda_D) if self.adapt_beta else 0.0
        beyond = ((np.abs(S3) > dead) | ~self.beta_dead_zone) & (np.abs(x2) >= self.beta_speed)  # and moving
        grad = np.where(beyond, self.ubar * S3, 0.0)
        dbeta = -self.gamma_beta * (grad + self.eta_beta * (self.beta - self.beta0)) * dt
        self.beta = np.where((over * dbeta * self.ubar <= 0.0) & self.adapt_beta,
                             np.maximum(self.beta_lo, np.minimum(self.beta_hi, self.beta + dbeta)), self.beta)
        if self.mass_scale is not None:  # MDSC.mass_scale: the cap from the identified mass
            self.beta = np.minimum(self.beta, np.maximum(self.beta_lo, self.beta_cap * self.beta0 / self.mass_scale.s))
        th01, th02, th03 = self.th0
        d1 = self.g1 * (x1 * S3 - self.e1 * (self.th1 - th01)) * dt
        d2 = self.g2 * (x2 * S3 - self.e2 * (self.th2 - th02)) * dt
        d3 = self.g3 * (x3 * S3 - self.e3 * (self.th3 - th03)) * dt
        dd0 = self.gamma_0 * (S3 - self.eta_0 * (self.d0 - self.d00)) * dt
        ok = ((u == 0.0) & self._rest) | (over * self.beta * -(d1 * x1 + d2 * x2 + d3 * x3 + dd0) <= 0.0)
        self.th1 = np.where(ok, self.th1 + d1, self.th1)
        self.th2 = np.where(ok, self.th2 + d2, self.th2)
        self.th3 = np.where(ok, self.th3 + d3, self.th3)
        self.d0 = np.where(ok, np.clip(self.d0 + dd0, -self.d0_max, self.d0_max), self.d0)
        dD = self.gamma_D * (np.maximum(np.abs(S3) - dead, 0.0) - self.eta_D * self.D) * dt
        self.D = np.where(over * self.beta * -dD * self.sat <= 0.0,
                          np.maximum(0.0, np.minimum(self.D_max, self.D + dD)), self.D)

    def reset(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> None:
        super().reset(x1, x2, x3, xr, vr)
        self._pending = False

    def update(self, x1: Array, x2: Array, x3: Array, xr: Array, vr: Array) -> Array:
        if self._pending:
            self.applied(self.u)
        u = super().update(x1, x2, x3, xr, vr)
        self._x, self._pending, self._rest = (x1, x2, x3), True, vr == 0.0
        return u

    def applied(self, u: Array) -> None:
        """MDSC.applied per column."""
        if self._pending:
            self._pending = False
            x1, x2, x3 = self._x
            self.adapt(x1 + self.origin, x2, x3, u)


def make_batch_controller(kind: str, coeffs: Sequence[Coefficients], gains: Sequence[object],
                          limits: Sequence[OutputLimits], dt: float) -> PIDBatch | DSCBatch:
    """The batch law ``kind`` for per-column models, gains and limits."""
    if kind == "pid":
        return PIDBatch(gains, limits, dt)  # type: ignore[arg-type]
    if kind == "dsc":
        return DSCBatch(coeffs, gains, limits, dt)  # type: ignore[arg-type]
    if kind == "mdsc":
        return MDSCBatch(coeffs, gains, limits, dt)  # type: ignore[arg-type]
    raise ValueError(f"controller.kind: the batch mode runs pid, dsc and mdsc, not {kind!r}")
