"""The plants of pneuservo.plant as arrays: N columns, one parameter set each, stepped together.

The equations are written twice on purpose: once in plain floats for the 1 kHz loop
(pneuservo/plant/linear.py, nonlinear.py, sensors.py) and once here for arrays of shape
(N,), with np.where/np.clip for the scalar code's branches. tests/test_batch.py ties the two:
the same closed loops, column by column, to 1e-9 relative on the linear plant and to a
micrometre on the nonlinear one. Change one, and that test fails until the other follows.

Derived constants (areas, gains of the regulator lag over a substep, ...) are read from the
scalar plant built for each column, so they are derived in one place only. The arithmetic
keeps the scalar code's order of operations: a column reproduces its scalar run to the last
bit except where numpy's exp differs from the math module's by an ulp (friction).

Sensor noise is drawn before the loop, per column, from ``default_rng(seed)`` in the order
the scalar sensors draw it (position, then the two pressures, every sample), so a column's
readings are the scalar run's readings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pneuservo.model import Coefficients
from pneuservo.plant.nonlinear import RHO0, NonlinearParams, NonlinearPlant
from pneuservo.plant.sensors import SensorParams


def stack(objs: Sequence[object], name: str) -> np.ndarray:
    """The attribute ``name`` of every column's object, as a float array (N,)."""
    return np.array([float(getattr(o, name)) for o in objs])


def quantise(y: np.ndarray, step: np.ndarray) -> np.ndarray:
    """plant.sensors.quantise per column: round half to even, as Python's round()."""
    if not step.any():
        return y
    pos = step > 0
    if pos.all():
        return np.round(y / step) * step
    s = np.where(pos, step, 1.0)
    return np.where(pos, np.round(y / s) * s, y)


def _draws(p: SensorParams, seed: int, n_samples: int, pressure: bool) -> tuple[np.ndarray, ...]:
    """One column's noise for n_samples readings: position noise, outlier offset, p1 and p2 noise.

    The scalar sensors share one generator and draw, at each sample, the position normal
    (if noise > 0), the outlier's one or two uniforms (if outlier_rate > 0), then the two
    pressure normals (if pressure_noise > 0). Without outliers the count per sample is fixed
    and the stream is drawn in one call (numpy fills arrays in call order); with them it is
    replayed sample by sample.
    """
    rng = np.random.default_rng(seed)
    zero = np.zeros(n_samples)
    pos, pn = p.noise > 0, pressure and p.pressure_noise > 0
    if p.outlier_rate <= 0:
        k = int(pos) + 2 * int(pn)
        z = rng.standard_normal((n_samples, k)) if k else np.zeros((n_samples, 0))
        xn = p.noise * z[:, 0] if pos else zero
        p1 = p.pressure_noise * z[:, k - 2] if pn else zero
        p2 = p.pressure_noise * z[:, k - 1] if pn else zero
        return xn, zero, p1, p2
    xn, out, p1, p2 = (np.zeros(n_samples) for _ in range(4))
    for j in range(n_samples):
        if pos:
            xn[j] = p.noise * rng.standard_normal()
        if rng.random() < p.outlier_rate:
            out[j] = p.outlier_size * math.copysign(1.0, rng.random() - 0.5)
        if pn:
            p1[j] = p.pressure_noise * rng.standard_normal()
            p2[j] = p.pressure_noise * rng.standard_normal()
    return xn, out, p1, p2


class SensorBatch:
    """PositionSensor and PressureSensor per column: noise, outliers, resolution and delay."""

    def __init__(self, params: Sequence[SensorParams], seeds: Sequence[int], n_samples: int,
                 pressure: bool, skip: int = 0) -> None:
        """``skip``: readings the scalar plant takes before the run's own reset (NonlinearPlant
        resets, and so reads its sensors, once in its constructor)."""
        draws = [_draws(p, s, n_samples + skip, pressure) for p, s in zip(params, seeds)]
        # (n_samples, N): sample j is row j, so one row per period is a contiguous slice.
        self.noise, self.outlier, self.p1_noise, self.p2_noise = (
            np.ascontiguousarray(np.stack([d[i][skip:] for d in draws], axis=1)) for i in range(4))
        self.has_outliers = any(p.outlier_rate > 0 for p in params)
        self.resolution = stack(params, "resolution")
        self.x_gain, self.x_off = stack(params, "position_gain"), stack(params, "position_offset")
        self.p_gain, self.p_off = stack(params, "pressure_gain"), stack(params, "pressure_offset")
        self.p_resolution = stack(params, "pressure_resolution")
        self.delay = np.array([p.delay for p in params], dtype=np.intp)
        n = len(params)
        self.history = np.zeros((n_samples, n)) if self.delay.any() else None
        self._cols = np.arange(n)
        self.j = 0
        self.value = np.zeros(n)

    def reset(self, x: np.ndarray) -> None:
        self.j = 0
        self._sample(x)

    def sample(self, x: np.ndarray) -> None:
        self.j += 1
        self._sample(x)

    def _sample(self, x: np.ndarray) -> None:
        j = self.j
        y = self.x_gain * x + self.x_off + self.noise[j]
        if self.has_outliers:
            y = y + self.outlier[j]
        q = quantise(y, self.resolution)
        if self.history is None:
            self.value = q
        else:  # deque(maxlen=delay + 1)[0]: the reading `delay` samples ago, the first until then
            self.history[j] = q
            self.value = self.history[np.maximum(j - self.delay, 0), self._cols]

    def pressures(self, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = self.j
        return (quantise(self.p_gain * p1 + self.p_off + self.p1_noise[j], self.p_resolution),
                quantise(self.p_gain * p2 + self.p_off + self.p2_noise[j], self.p_resolution))


class LinearBatch:
    """LinearPlant per column: x3' = (K1 u - C x2 - B x3 - K2 Fw) / A, RK4 at dt / substeps."""

    def __init__(self, coeffs: Sequence[Coefficients], dt: float, substeps: int,
                 sensor: SensorBatch) -> None:
        self.A, self.B, self.C, self.K1, self.K2 = (stack(coeffs, k) for k in ("A", "B", "C", "K1", "K2"))
        self.dt, self.substeps, self.h = dt, substeps, dt / substeps
        self.sensor = sensor
        self.x_start = np.zeros(len(coeffs))
        self.reset()

    def reset(self) -> None:
        z = np.zeros_like(self.A)
        self.x1, self.x2, self.x3 = z, z.copy(), z.copy()
        self.sensor.reset(self.x1)

    def _f(self, x2: np.ndarray, x3: np.ndarray, u: np.ndarray, Fw: np.ndarray) -> np.ndarray:
        return (self.K1 * u - self.C * x2 - self.B * x3 - self.K2 * Fw) / self.A

    def step(self, u: np.ndarray, Fw: np.ndarray) -> None:
        x1, x2, x3 = self.x1, self.x2, self.x3
        h, f = self.h, self._f
        for _ in range(self.substeps):
            a1, b1, c1 = x2, x3, f(x2, x3, u, Fw)
            a2, b2, c2 = x2 + 0.5 * h * b1, x3 + 0.5 * h * c1, f(x2 + 0.5 * h * b1, x3 + 0.5 * h * c1, u, Fw)
            a3, b3, c3 = x2 + 0.5 * h * b2, x3 + 0.5 * h * c2, f(x2 + 0.5 * h * b2, x3 + 0.5 * h * c2, u, Fw)
            a4, b4, c4 = x2 + h * b3, x3 + h * c3, f(x2 + h * b3, x3 + h * c3, u, Fw)
            x1 = x1 + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            x2 = x2 + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
            x3 = x3 + h / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
        self.x1, self.x2, self.x3 = x1, x2, x3
        self.sensor.sample(x1)

    @property
    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.x1, self.x2, self.x3

    @property
    def position(self) -> np.ndarray:
        return self.x1

    @property
    def velocity(self) -> np.ndarray:
        return self.x2

    def measure(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        return self.sensor.value, None, None


def orifice(p_a: np.ndarray, p_b: np.ndarray, C: np.ndarray, b: np.ndarray, r_lam: np.ndarray,
            psi_lam: np.ndarray, dpsi_lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """plant.nonlinear.orifice per column: flow a -> b [kg/s] and d(flow)/d(p_b).

    Choked, subsonic and laminar branches and the reverse flow by np.where; every branch is
    evaluated everywhere and the ones not taken are dropped.
    ``dpsi_lam`` is the laminar slope -psi_lam / (1 - r_lam), fixed per column.
    """
    fwd = p_a >= p_b
    pu = np.where(fwd, p_a, p_b)
    r = np.where(fwd, p_b, p_a) / pu
    z = (r - b) / (1.0 - b)
    # Where the subsonic branch is taken (b < r < r_lam < 1), 1 - z^2 >= psi_lam^2 > 0: the
    # floor only keeps the branches not taken finite (no warnings, no errstate per call).
    psi_sub = np.sqrt(np.maximum(1.0 - z * z, 1e-300))
    dpsi_sub = -z / ((1.0 - b) * psi_sub)
    sub = r < r_lam
    psi = np.where(r <= b, 1.0, np.where(sub, psi_sub, -dpsi_lam * (1.0 - r)))
    dpsi = np.where(r <= b, 0.0, np.where(sub, dpsi_sub, dpsi_lam))
    c = C * RHO0
    m = c * pu * psi
    return np.where(fwd, m, -m), np.where(fwd, c * dpsi, -c * (psi - r * dpsi))


_A_SIDE = np.array([[1.0], [0.0]])  # regulator on chamber 1, chamber 2 to exhaust
_B_SIDE = np.array([[0.0], [1.0]])


class NonlinearBatch:
    """NonlinearPlant per column: regulator lag and deadband, spool travel, ISO 6358 flows,
    chamber pressures, Coulomb + Stribeck friction with stiction, end stops.

    Every column shares dt and the number of substeps (they set the loop); everything else
    may differ. The valve selector's hysteresis is the HAL's (rig.valve.follow_band).
    """

    def __init__(self, params: Sequence[NonlinearParams], dt: float, hysteresis: Sequence[float],
                 sensor: SensorBatch) -> None:
        subs = {p.substeps for p in params}
        if len(subs) != 1:
            raise ValueError(f"simulator.nonlinear.substeps must be the same in every column, got {sorted(subs)}")
        cache: dict[NonlinearParams, NonlinearPlant] = {}
        plants = [cache.setdefault(p, NonlinearPlant(p, dt)) for p in params]  # derived constants
        self.substeps = subs.pop()
        self.dt, self.h = dt, dt / self.substeps
        for name in ("S1", "S2", "L", "m", "kRT"):
            setattr(self, name, stack(plants, name))
        for name in ("_psi_lam", "_f_static", "_p_max", "_reg_gain", "_dy"):
            setattr(self, name.lstrip("_"), stack(plants, name))
        for name in ("p_atm", "k", "valve_C", "valve_b", "valve_r_laminar", "coulomb", "breakaway",
                     "stribeck_velocity", "K_v"):
            setattr(self, name, stack(params, name))
        self.half_db = 0.5 * stack(params, "regulator_deadband")
        self.V1d = np.array([p.cylinder.dead_volume_1 for p in params])
        self.V2d = np.array([p.cylinder.dead_volume_2 for p in params])
        self.dpsi_lam = -self.psi_lam / (1.0 - self.valve_r_laminar)
        self.half_band = 0.5 * np.asarray(hysteresis, float)
        self.damp = 1.0 + self.h * self.K_v / self.m
        self.dstrib = self.breakaway - self.coulomb
        self._S = np.stack([self.S1, self.S2])
        self._S_v = np.stack([self.S1, -self.S2])
        self._Vd = np.stack([self.V1d, self.V2d])
        self._l0 = np.stack([np.zeros_like(self.L), self.L])
        self._l1 = np.array([[1.0], [-1.0]])
        self.sensor = sensor
        self.reset()

    @property
    def x_start(self) -> np.ndarray:
        return 0.5 * self.L

    def reset(self) -> None:
        n = self.L.shape[0]
        self.x = self.x_start.copy()
        self.v = np.zeros(n)
        self.p1, self.p2 = self.p_atm.copy(), self.p_atm.copy()
        self.p_r = np.zeros(n)
        self.valve_a = np.ones(n, bool)  # Valve.A, as ValveSelector.reset
        self.y = np.ones(n)
        self.Fw = np.zeros(n)
        self.sensor.reset(self.x)
        self.m_p1, self.m_p2 = self.sensor.pressures(self.p1, self.p2)

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Coulomb + Stribeck of a moving piston, signed with v (only used where v != 0)."""
        s = v / self.stribeck_velocity
        return np.copysign(self.coulomb + self.dstrib * np.exp(-s * s), v)

    def step(self, u: np.ndarray, Fw: np.ndarray) -> None:
        # ValveSelector.select and actuation.set_pressure, then step_valve's clamp.
        self.valve_a = np.where(u > self.half_band, True, np.where(u < -self.half_band, False, self.valve_a))
        p_set = np.where(self.valve_a, np.maximum(u, 0.0), np.maximum(-u, 0.0))
        p_set = np.minimum(p_set, self.p_max)
        dy = np.where(self.valve_a, self.dy, -self.dy)
        h, m, Fs, hd, S1, S2 = self.h, self.m, self.breakaway, self.half_db, self.S1, self.S2
        kRT, k, L = self.kRT, self.k, self.L
        C, b, rl, pl, dl = self.valve_C, self.valve_b, self.valve_r_laminar, self.psi_lam, self.dpsi_lam
        p_atm, f_static, damp = self.p_atm, self.f_static, self.damp
        # Both chambers as one (2, N) array: row 0 is chamber 1, row 1 chamber 2. The signs are
        # folded into constants (S_v = [S1, -S2], l = [0, L] + [1, -1] x), exact in floating point.
        S, S_v, Vd, l0, l1 = self._S, self._S_v, self._Vd, self._l0, self._l1
        x, v, P, p_r, y = self.x, self.v, np.stack([self.p1, self.p2]), self.p_r, self.y
        for _ in range(self.substeps):
            e = p_set - p_r
            p_r = p_r + np.where(e > hd, (e - hd) * self.reg_gain,
                                 np.where(e < -hd, (e + hd) * self.reg_gain, 0.0))
            y = np.clip(y + dy, 0.0, 1.0)
            # flows(): the A side feeds chamber 1 from the regulator and exhausts chamber 2.
            feed1 = 2.0 * y - 1.0
            upstream = p_atm + p_r * np.where(feed1 > 0.0, _A_SIDE, _B_SIDE)  # p_atm + p_r = pc
            mdot, dm = orifice(upstream, P, C * np.abs(feed1), b, rl, pl, dl)
            # pressure_rates(): eq 7 with the real volumes.
            V = Vd + S * (l0 + l1 * x)
            dP = (kRT * mdot - k * P * S_v * v) / V
            J = (kRT * dm - k * S_v * v) / V
            P = np.maximum(P + np.where(J < 0.0, h * dP / (1.0 - h * J), h * dP), 1.0)
            F = P[0] * S1 - P[1] * S2 - f_static - Fw
            # At rest: stiction holds while |F| <= F_s (v_new = 0 leaves x where it is).
            v_rest = np.where(np.abs(F) <= Fs, 0.0, h * (F - np.where(F > 0.0, Fs, -Fs)) / m / damp)
            v_move = (v + h * (F - self.friction(v)) / m) / damp
            v_move = np.where(v_move * v < 0.0, 0.0, v_move)  # reached zero: stick test next
            v_new = np.where(v == 0.0, v_rest, v_move)
            x = x + h * v_new
            low, high = x <= 0.0, x >= L
            x = np.where(low, 0.0, np.where(high, L, x))
            v = np.where(low, np.maximum(v_new, 0.0), np.where(high, np.minimum(v_new, 0.0), v_new))
        self.x, self.v, self.p1, self.p2, self.p_r, self.y = x, v, P[0], P[1], p_r, y
        self.Fw = Fw
        self.sensor.sample(x)
        self.m_p1, self.m_p2 = self.sensor.pressures(self.p1, self.p2)

    @property
    def acceleration(self) -> np.ndarray:
        """x'' from the force balance at the current state (0 while held or against a stop)."""
        F = self.p1 * self.S1 - self.p2 * self.S2 - self.f_static - self.Fw
        v, Fs = self.v, self.breakaway
        rest = np.where(np.abs(F) <= Fs, 0.0, F - np.copysign(Fs, F))
        F = np.where(v == 0.0, rest, F - (self.friction(v) + self.K_v * v))
        stopped = ((self.x <= 0.0) & (F < 0.0)) | ((self.x >= self.L) & (F > 0.0))
        return np.where(stopped, 0.0, F / self.m)

    @property
    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.x, self.v, self.acceleration

    @property
    def position(self) -> np.ndarray:
        return self.x

    @property
    def velocity(self) -> np.ndarray:
        return self.v

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.sensor.value, self.m_p1, self.m_p2
