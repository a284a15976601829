"""Position-only feedback: estimate x2 and x3 from the measured position (control.md section 5).

Three kinds behind one interface, picked by ``EstimatorParams.kind``:

- ``kalman``: steady-state Kalman filter on the paper's linear model (eqs 18-19) driven by
  the known u and augmented with a lumped disturbance d (a random walk), i.e. an extended
  state observer: x3' = (K1 u - C x2 - B x3) / A + d.
- ``levant``: Levant's model-free robust exact differentiator of order 2.
- ``pressure``: the acceleration the measured chamber pressures imply (eq 1), fused with the
  position by a Kalman filter on (x1, x2, b), b the unmodelled force per mass.

Timing: ``update(dt, y, u, p1, p2)`` runs once per cycle with the readings taken now and the
command u held over the period that just ended (the previous cycle's output). Gains are
designed with numpy once, at construction; the per-cycle code is plain float arithmetic.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from pneuservo.config.typed import Invalid, spec
from pneuservo.model import P_ATM, Coefficients, Cylinder
from pneuservo.plant.sensors import SensorNoise

if TYPE_CHECKING:
    from pneuservo.config.schema import Config

EstimatorKind = Literal["auto", "kalman", "levant", "pressure"]
_GATE_DOC = "skip corrections beyond gate * predicted innovation std (outliers); 0 = off"
_R_DOC = "override of the sensor's sqrt(resolution^2/12 + noise^2)"


@dataclass(frozen=True)
class KalmanParams:
    """Tuning of the model-driven filter (the measurement noise comes from the sensor).

    q_d = 5e7: MDSC with this filter on the nominal nonlinear plant (seeds 0-7, the 50 mm step
    and the 1 Hz, 50 mm sine of `pneuservo robustness`, with the valve's 5 ms dwell) overshoots
    1.47 % at worst, settles within 0.071 mm and tracks the sine to 0.56 mm RMS, with MDSC's
    beta^ held (its x3 is the model's, ``model_x3``; docs/control.md section 5) and k1 = 50,
    k2 = 150 /s. The figures below are at the former k1 = k2 = 100 /s: 4.80 %, 0.075 mm and
    0.74 mm with beta^ held; with beta^ adapting 4.95 %, 0.091 mm and 1.33 mm, and q_d traded
    the sine against the step
    (1.5e8: sine 1.01 mm, step 0.148 mm off; 1e7: overshoot 7.1 %, sine 1.66 mm). With beta^
    held, 1e8 gives 3.70 %, 0.078 mm, 0.65 mm (1.5e8: 2.86 %, 0.086 mm, 0.64 mm), but over the
    bus (tests/test_daemon_bench.py, pressure fallback) it lost 2 runs of 8 on a loaded machine
    (one fault before the hand-over, one after), where 5e7 passed 23 of 24 (16 in a row): not
    adopted. Modelling the regulator lag (``regulator_lag`` = 30 ms) made it far worse
    (12.7 % overshoot, 3.6 mm, 3.4 mm), and so did feeding the axis model's Coulomb friction in
    as a known force (the steady-state error rose to 0.36 mm): the disturbance d carries both.
    """

    q_d: float = spec(5e7, gt=0, unit="(m/s^3)^2/s",
                      doc="intensity of the disturbance random walk: larger follows d faster, noisier")
    q_a: float = spec(1.0, ge=0, unit="(m/s^2)^2/s", doc="white model error on x3' besides d")
    measurement_noise: float | None = spec(None, gt=0, unit="m RMS", doc=_R_DOC)
    regulator_lag: float = spec(0.0, ge=0, le=1.0, unit="s",
                                doc="first-order lag from u to the pressure it sets (0 = none)")
    gate: float = spec(0.0, ge=0, unit="sigma", doc=_GATE_DOC)


@dataclass(frozen=True)
class LevantParams:
    """Levant's differentiator of order 2: exact while the jerk |x'''| stays below L."""

    L: float = spec(3e4, gt=0, unit="m/s^3", doc="assumed bound on the jerk |x'''|")


@dataclass(frozen=True)
class PressureParams:
    """Tuning of the pressure-aided filter. The cylinder (areas, mass), the friction and the
    pressure sensors' scaling come from the axis model (config section ``axis``)."""

    q_b: float = spec(1e3, gt=0, unit="(m/s^2)^2/s", doc="intensity of the bias random walk")
    accel_noise: float | None = spec(None, gt=0, unit="m/s^2 RMS",
                                     doc="override of the pressure-derived acceleration noise per sample")
    measurement_noise: float | None = spec(None, gt=0, unit="m RMS", doc=_R_DOC)
    friction_velocity: float = spec(0.02, gt=0, unit="m/s", doc="smoothing of the Coulomb term's sign")
    gate: float = spec(0.0, ge=0, unit="sigma", doc=_GATE_DOC)
    q_s: float = spec(1e-3, ge=0, le=1.0, unit="1/s", doc="intensity of the random walk of the force-to-acceleration "
                      "scale s = m_model/m_true (0 = s held at 1)")
    s_prior: float = spec(0.5, gt=0, le=10, doc="standard deviation of s at reset")
    s_range: tuple[float, float] = spec((0.25, 4.0), gt=0, le=100, doc="projection of s")

    def check(self) -> None:
        lo, hi = self.s_range  # s restarts at 1 (the axis model's mass): inside, or the projection fights it
        if not lo < 1.0 < hi:
            raise Invalid("s_range", f"must be min < 1 < max (s = m_model/m_true), got {list(self.s_range)}")


@dataclass(frozen=True)
class EstimatorParams:
    """Which estimator runs, and every kind's tuning.

    ``auto`` (the default) is ``pressure`` where the axis model says chamber pressures are
    measured (``axis.pressure_sensors``: a real rig, the nonlinear simulator) and ``kalman``
    where they are not (the linear simulator has none): the best kind on each plant, as
    tests/test_estimator.py measures.
    """

    kind: EstimatorKind = "auto"
    kalman: KalmanParams = field(default_factory=KalmanParams)
    levant: LevantParams = field(default_factory=LevantParams)
    pressure: PressureParams = field(default_factory=PressureParams)


class Estimator(ABC):
    """Estimates (x1, x2, x3) once per cycle from the position reading and the known command."""

    kind: ClassVar[str]
    # x3 comes through the model from u itself, not from a measurement (pneuservo.control.mdsc,
    # adapt_beta: the law's gain estimate cannot learn from it)
    model_x3: ClassVar[bool] = False

    @abstractmethod
    def reset(self, x1: float, u0: float = 0.0) -> None:
        """Start at rest at position x1 [m] with the command u0 [Pa] held (bumpless)."""

    @abstractmethod
    def update(self, dt: float, y: float, u: float, p1: float = math.nan,
               p2: float = math.nan) -> tuple[float, float, float]:
        """One cycle: y [m] read now, u [Pa] held over the last dt [s], p1, p2 [Pa abs] read now.

        A non-finite y (a dropout) is skipped: the estimate is predicted, not corrected.
        """

    @abstractmethod
    def signals(self) -> dict[str, float]:
        """Internal signals for telemetry."""

    @classmethod
    @abstractmethod
    def from_config(cls, cfg: "Config") -> "Estimator":
        """Build from the axis model (``cfg.axis``), the loop period and ``cfg.estimator``."""


ESTIMATORS: dict[str, type[Estimator]] = {}


def register(cls: type[Estimator]) -> type[Estimator]:
    ESTIMATORS[cls.kind] = cls
    return cls


def position_noise(sensor: SensorNoise, override: float | None = None) -> float:
    """Position measurement variance [m^2]: quantisation (uniform, step^2/12) plus white noise."""
    if override is not None:
        return override**2
    r = sensor.resolution**2 / 12 + sensor.noise**2
    return r if r > 0 else 1e-14  # an ideal sensor still needs R > 0 for the Riccati equation


def discretise(Ac: np.ndarray, Bc: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Exact zero-order-hold discretisation (Phi, Gamma) and process noise Q (Van Loan)."""
    from scipy.linalg import expm

    n = Ac.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = Ac, Bc
    e = expm(m * dt)
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n], vl[:n, n:], vl[n:, n:] = -Ac, Qc, Ac.T
    f = expm(vl * dt)
    Q = f[n:, n:].T @ f[:n, n:]
    return e[:n, :n], e[:n, n], 0.5 * (Q + Q.T)


def kalman_gain(Phi: np.ndarray, Q: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state gain for the measurement y = x1 + v, and the a-priori covariance.

    The states span many decades (x1 ~ 1e-5 m, d ~ 1e3 m/s^3 of uncertainty), so the Riccati
    equation is solved in states scaled to comparable process noise, then scaled back.
    """
    from scipy.linalg import solve_discrete_are

    n = Phi.shape[0]
    s = np.sqrt(np.maximum(np.diag(Q), 1e-300) / (Q[0, 0] if Q[0, 0] > 0 else R))
    s[0] = 1.0
    T, Ti = np.diag(s), np.diag(1 / s)
    H = np.zeros((n, 1))
    H[0, 0] = 1.0
    P = T @ solve_discrete_are((Ti @ Phi @ T).T, H, Ti @ Q @ Ti, np.array([[R]])) @ T
    return P[:, 0] / (P[0, 0] + R), P


class Gate:
    """Innovation gate: a reading further than ``limit`` from the prediction is an outlier.

    After GIVE_UP rejections in a row the readings are believed again: the piston has really
    moved (or the filter lost it), and refusing forever would never recover.
    """

    GIVE_UP = 5

    def __init__(self, limit: float) -> None:
        self.limit = limit if limit > 0 else math.inf
        self.count = 0
        self.rejected = 0

    def accept(self, e: float) -> bool:
        if abs(e) <= self.limit or self.count >= self.GIVE_UP:
            self.count = 0
            return True
        self.count += 1
        self.rejected += 1
        return False


class SteadyKalman(Estimator):
    """What the two Kalman kinds share: the gain design, the gate, the missed-cycle count."""

    dt: float
    R: float

    def _design(self, Phi: np.ndarray, Q: np.ndarray, gate: float) -> None:
        self.Phi = Phi
        self.K, self.P = kalman_gain(Phi, Q, self.R)
        self.gate = Gate(gate * math.sqrt(self.P[0, 0] + self.R))
        # Plain floats for the unrolled per-cycle code: Phi row by row, and the gain.
        self._f = tuple(float(v) for v in Phi.ravel())
        self._k = tuple(float(v) for v in self.K)

    def _periods(self, dt: float) -> int:
        # A missed cycle (dt of two periods) is predicted twice with u held.
        return int(dt / self.dt + 0.5) if dt > 1.5 * self.dt else 1


@register
class KalmanEstimator(SteadyKalman):
    """Steady-state Kalman filter / extended state observer on (x1, x2, x3, d).

    Steady rather than time-varying: the model is time-invariant and the noise stationary, so
    the time-varying gain converges to this one within about 20 cycles, and reset() starts
    from a known state (at rest) where it is already right. It costs about 40 float
    operations per cycle instead of a 4x4 covariance update.

    With ``regulator_lag`` > 0 the command reaches the plant through u_e' = (u - u_e) / tau_r;
    u_e is a deterministic function of the known u, so it is propagated, not estimated.
    """

    kind = "kalman"
    model_x3 = True

    def __init__(self, coeffs: Coefficients, dt: float, params: KalmanParams | None = None,
                 sensor: SensorNoise | None = None) -> None:
        p = params or KalmanParams()
        self.c, self.dt, self.params = coeffs, dt, p
        self.R = position_noise(sensor or SensorNoise(), p.measurement_noise)
        a, lam = coeffs.A, coeffs.lam
        Ac = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, -coeffs.C / a, -coeffs.B / a, 1], [0, 0, 0, 0]], float)
        Phi, gu, Q = discretise(Ac, np.array([0, 0, lam, 0.0]), np.diag([0.0, 0.0, p.q_a, p.q_d]), dt)
        ge, self.ae, self.be = np.zeros(4), 0.0, 0.0
        if p.regulator_lag > 0:
            A5 = np.zeros((5, 5))
            A5[:4, :4], A5[2, 4], A5[4, 4] = Ac, lam, -1 / p.regulator_lag
            Phi5, Gam5, _ = discretise(A5, -A5[4], np.zeros((5, 5)), dt)  # B5 = (0, 0, 0, 0, 1/tau)
            ge, gu, self.ae, self.be = Phi5[:4, 4], Gam5[:4], float(Phi5[4, 4]), float(Gam5[4])
        self._design(Phi, Q, p.gate)
        self._ge = tuple(float(v) for v in ge)
        self._gu = tuple(float(v) for v in gu)
        self.reset(0.0)

    def reset(self, x1: float, u0: float = 0.0) -> None:
        # At rest with u0 held: the disturbance balances u0 (an equilibrium of the model).
        self.x1, self.x2, self.x3 = float(x1), 0.0, 0.0
        self.d, self.ue = -self.c.lam * u0, float(u0)
        self.innovation = 0.0
        self.gate.count = 0

    def update(self, dt: float, y: float, u: float, p1: float = math.nan,
               p2: float = math.nan) -> tuple[float, float, float]:
        f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33 = self._f
        ge0, ge1, ge2, ge3 = self._ge
        gu0, gu1, gu2, gu3 = self._gu
        x1, x2, x3, d, ue = self.x1, self.x2, self.x3, self.d, self.ue
        for _ in range(self._periods(dt)):
            x1, x2, x3, d = (f00 * x1 + f01 * x2 + f02 * x3 + f03 * d + ge0 * ue + gu0 * u,
                             f10 * x1 + f11 * x2 + f12 * x3 + f13 * d + ge1 * ue + gu1 * u,
                             f20 * x1 + f21 * x2 + f22 * x3 + f23 * d + ge2 * ue + gu2 * u,
                             f30 * x1 + f31 * x2 + f32 * x3 + f33 * d + ge3 * ue + gu3 * u)
            ue = self.ae * ue + self.be * u
        e = y - x1
        if e == e and abs(e) != math.inf and self.gate.accept(e):
            k0, k1, k2, k3 = self._k
            x1, x2, x3, d = x1 + k0 * e, x2 + k1 * e, x3 + k2 * e, d + k3 * e
            self.innovation = e
        self.x1, self.x2, self.x3, self.d, self.ue = x1, x2, x3, d, ue
        return x1, x2, x3

    def signals(self) -> dict[str, float]:
        return {"x1": self.x1, "x2": self.x2, "x3": self.x3, "d": self.d, "innovation": self.innovation,
                "rejected": float(self.gate.rejected)}

    @classmethod
    def from_config(cls, cfg: "Config") -> "KalmanEstimator":
        return cls(cfg.axis.linear(), cfg.loop.period, cfg.estimator.kalman, cfg.axis.sensor)


@register
class LevantEstimator(Estimator):
    """Levant's robust exact differentiator of order 2 (Levant 2003), model-free:

        v0 = -3 L^(1/3) |z0 - y|^(2/3) sign(z0 - y) + z1
        v1 = -1.5 L^(1/2) |z1 - v0|^(1/2) sign(z1 - v0) + z2
        v2 = -1.1 L sign(z2 - v1)

    discretised with the Taylor term of Livne and Levant (2014), z0 += dt v0 + dt^2/2 z2,
    which keeps the discrete accuracy homogeneous. Exact (after a finite time) while
    |x'''| <= L; with noise eps the errors grow as L^(1/3) eps^(2/3) and L^(2/3) eps^(1/3).
    L must cover the real jerk, which a step of u makes as large as K1 |du| / A (5e4 m/s^3
    over the full range): a smaller L filters better but loses the sliding mode on steps,
    and the DSC loop then limit-cycles (18 mm steady error at L = 3e3 on the linear plant).
    """

    kind = "levant"

    def __init__(self, params: LevantParams | None = None) -> None:
        self.params = params or LevantParams()
        L = self.params.L
        self._l0, self._l1, self._l2 = 3.0 * L ** (1 / 3), 1.5 * math.sqrt(L), 1.1 * L
        self.reset(0.0)

    def reset(self, x1: float, u0: float = 0.0) -> None:
        self.z0, self.z1, self.z2 = float(x1), 0.0, 0.0

    def update(self, dt: float, y: float, u: float, p1: float = math.nan,
               p2: float = math.nan) -> tuple[float, float, float]:
        z0, z1, z2 = self.z0, self.z1, self.z2
        if y == y and abs(y) != math.inf:
            e = z0 - y
            v0 = z1 - self._l0 * math.copysign(abs(e) ** (2 / 3), e)
            s = z1 - v0
            v1 = z2 - self._l1 * math.copysign(math.sqrt(abs(s)), s)
            v2 = -self._l2 if z2 > v1 else self._l2 if z2 < v1 else 0.0
        else:
            v0, v1, v2 = z1, z2, 0.0  # dropout: coast on the last derivatives
        z0 = self.z0 = z0 + dt * v0 + 0.5 * dt * dt * z2
        z1 = self.z1 = z1 + dt * v1
        z2 = self.z2 = z2 + dt * v2
        # z now predicts the next sample; stepped back to this one, or x2 would lead by x3 dt.
        return z0 - dt * z1 + 0.5 * dt * dt * z2, z1 - dt * z2, z2

    def signals(self) -> dict[str, float]:
        return {"z0": self.z0, "z1": self.z1, "z2": self.z2}

    @classmethod
    def from_config(cls, cfg: "Config") -> "LevantEstimator":
        return cls(cfg.estimator.levant)


@register
class PressureEstimator(SteadyKalman):
    """Kalman filter on (x1, x2, b) driven by the acceleration the chamber pressures imply:

        x2' = (p1 S1 - p2 S2 - p_atm (S1 - S2) - K_v x2 - F_c tanh(x2 / v_s)) / m + b    (eq 1)

    b lumps the rest of friction, load and gravity per unit mass (a random walk). The Coulomb
    term, evaluated at the estimate like a known input (its Jacobian is left out of the gain),
    takes the friction's jump at each reversal off b. No model of valve or regulator is
    needed, so the nonlinear plant's regulator lag causes no bias. The input over a period is
    the mean of the pressure force at both ends (the pressures are continuous); x3 uses the
    pressures read now. Non-finite pressures (none measured, a dropout) hold the last force.
    The pressures come in calibrated (pneuservo.axis.Calibration, where the readings enter).

    Stiction: below the axis model's Stribeck velocity v_st the piston is taken as held by
    static friction, which takes up to the breakaway force F_s. The drive g = a + b - K_v x2 / m
    then accelerates it only by what exceeds F_s (the nonlinear plant's stick test):

        x2' = x3 = sign(g) max(|g| - F_s / m, 0)        (|x2| < v_st)

    Without it, a valve switching at rest moves the chamber pressures, x3 follows them though
    the piston does not move, the acceleration surface reverses u and the valve switches back:
    a relay cycle at about 90 Hz (182 switchings a second at rest with no noise at all, where
    the true states give none; docs/control.md section 1). F_s = 0 leaves the pressure force
    whole (no friction modelled below v_st).

    The mass: the force per model mass is scaled by s = m_model / m_true (x2' = s F + b), which
    a scalar Kalman filter learns from the innovation through the states' sensitivity z = dX/ds
    while |x2| >= 2 friction_velocity (docs/control.md section 5, "The mass it was not told").
    With the model's mass and the truth's half, x3 was half the true acceleration and the loop
    relayed (15.6 % overshoot); learnt, 1.45 % (`pneuservo robustness`, mass x0.5, seeds 0-7).
    """

    kind = "pressure"

    def __init__(self, cylinder: Cylinder, K_v: float, coulomb: float, dt: float,
                 params: PressureParams | None = None, sensor: SensorNoise | None = None,
                 p_atm: float = P_ATM, breakaway: float = 0.0, stribeck_velocity: float = 0.01) -> None:
        """cylinder, K_v [N s/m], coulomb and breakaway [N], p_atm [Pa], stribeck_velocity [m/s]
        and sensor: the axis model's."""
        p = params or PressureParams()
        sensor = sensor or SensorNoise()
        self.dt, self.params = dt, p
        m = cylinder.mass
        S1m, S2m = self.S1m, self.S2m = cylinder.S1 / m, cylinder.S2 / m
        self.atm = p_atm * (cylinder.S1 - cylinder.S2) / m
        self.kv = K_v / m
        self.fc = coulomb / m
        self.fs, self.v_st = breakaway / m, stribeck_velocity
        self.vs = p.friction_velocity
        self.R = position_noise(sensor, p.measurement_noise)
        sa = p.accel_noise
        if sa is None:
            sp2 = sensor.pressure_noise**2 + sensor.pressure_resolution**2 / 12
            sa = math.sqrt((S1m**2 + S2m**2) * sp2)
        # A per-sample acceleration noise sa held over dt is white noise of intensity sa^2 dt.
        Ac = np.array([[0, 1, 0], [0, -self.kv, 1], [0, 0, 0]], float)
        Qc = np.diag([0.0, max(sa * sa * dt, 1e-12), p.q_b])
        Phi, Gam, Q = discretise(Ac, np.array([0, 1, 0.0]), Qc, dt)
        self._design(Phi, Q, p.gate)
        self._g = tuple(float(v) for v in Gam)
        self._qs = p.q_s * dt
        self._re = float(self.P[0, 0]) + self.R  # the innovation's variance
        self._s_lo, self._s_hi = p.s_range
        self._v_learn = 2.0 * p.friction_velocity  # tanh(2) = 0.96: the Coulomb term at its plateau
        self.reset(0.0)

    def reset(self, x1: float, u0: float = 0.0) -> None:
        self.x1, self.x2, self.b, self.x3 = float(x1), 0.0, 0.0, 0.0
        self.a = 0.0
        self._fresh = True
        self.innovation = 0.0
        self.gate.count = 0
        self.reset_scale()

    def reset_scale(self) -> None:
        """The scale back to the axis model's mass with its prior (at reset, and `ctl
        reset-estimates`: a shove by a force the model does not know teaches a wrong s, which
        rest does not unlearn): a first move relearns it within a few periods (docs/control.md
        section 5); z is the states' sensitivity to it."""
        self.s, self.P_s = 1.0, (self.params.s_prior**2 if self.params.q_s > 0 else 0.0)
        self.z1 = self.z2 = self.zb = 0.0

    def update(self, dt: float, y: float, u: float, p1: float = math.nan,
               p2: float = math.nan) -> tuple[float, float, float]:
        f00, f01, f02, f10, f11, f12, f20, f21, f22 = self._f
        g0, g1, g2 = self._g
        a_prev = self.a
        a = self.S1m * p1 - self.S2m * p2 - self.atm
        if not (a == a and abs(a) != math.inf):
            a = a_prev
        if self._fresh:  # the first reading after reset: at rest (x2 = 0), so b balances it
            a_prev, self.b, self._fresh = a, -a, False
        x1, x2, b, s = self.x1, self.x2, self.b, self.s
        kv, vs, v_st, fs = self.kv, self.vs, self.v_st, self.fs
        am = 0.5 * (a_prev + a)
        # w is the input of Phi (which carries -kv x2 and b), dw its derivative in s.
        if -v_st < x2 < v_st:  # held by static friction: x2' = stick(g)
            f = am - kv * x2
            g = s * f + b
            if g > s * fs:
                w, dw = g - s * fs + kv * x2 - b, f - fs
            elif g < -s * fs:
                w, dw = g + s * fs + kv * x2 - b, f + fs
            else:
                w, dw = kv * x2 - b, 0.0
            learn = False
        else:
            f = am - kv * x2 - self.fc * math.tanh(x2 / vs)
            w, dw = s * f + kv * x2, f
            learn = not -self._v_learn < x2 < self._v_learn
        z1, z2, zb = self.z1, self.z2, self.zb
        for _ in range(self._periods(dt)):
            x1, x2, b = (f00 * x1 + f01 * x2 + f02 * b + g0 * w,
                         f10 * x1 + f11 * x2 + f12 * b + g1 * w,
                         f20 * x1 + f21 * x2 + f22 * b + g2 * w)
            z1, z2, zb = (f00 * z1 + f01 * z2 + f02 * zb + g0 * dw,
                          f10 * z1 + f11 * z2 + f12 * zb + g1 * dw,
                          f20 * z1 + f21 * z2 + f22 * zb + g2 * dw)
        P = self.P_s + self._qs
        e = y - x1
        if e == e and abs(e) != math.inf and self.gate.accept(e):
            k0, k1, k2 = self._k
            x1, x2, b = x1 + k0 * e, x2 + k1 * e, b + k2 * e
            self.innovation = e
            # s: a scalar Kalman filter whose measurement is the innovation, e = z1 (s - s^) + v
            hp = z1 * P if learn else 0.0
            ks = hp / (z1 * hp + self._re)
            P -= ks * hp
            z1, z2, zb = z1 - k0 * z1, z2 - k1 * z1, zb - k2 * z1
            ds = ks * e
            ds = self._s_lo - s if s + ds < self._s_lo else self._s_hi - s if s + ds > self._s_hi else ds
            # the states as they would be had s^ always been the new value (to first order)
            s, x1, x2, b = s + ds, x1 + z1 * ds, x2 + z2 * ds, b + zb * ds
        self.x1, self.x2, self.b, self.a, self.s, self.P_s = x1, x2, b, a, s, P
        self.z1, self.z2, self.zb = z1, z2, zb
        if -v_st < x2 < v_st:
            g = s * (a - kv * x2) + b
            fs *= s
            self.x3 = g - fs if g > fs else g + fs if g < -fs else 0.0
        else:
            self.x3 = s * (a - kv * x2 - self.fc * math.tanh(x2 / vs)) + b
        return x1, x2, self.x3

    def signals(self) -> dict[str, float]:
        return {"x1": self.x1, "x2": self.x2, "x3": self.x3, "b": self.b, "a_p": self.a, "s": self.s,
                "innovation": self.innovation, "rejected": float(self.gate.rejected)}

    @classmethod
    def from_config(cls, cfg: "Config") -> "PressureEstimator":
        axis = cfg.axis
        return cls(axis.cylinder, axis.K_v, axis.coulomb, cfg.loop.period, cfg.estimator.pressure,
                   axis.sensor, axis.p_atm, axis.breakaway, axis.stribeck_velocity)


def estimator_kind(cfg: "Config") -> str:
    """The concrete kind ``cfg.estimator.kind`` stands for (``auto`` resolved)."""
    kind = cfg.estimator.kind
    if kind != "auto":
        return kind
    return "pressure" if cfg.axis.pressure_sensors else "kalman"


def make_estimator(cfg: "Config") -> Estimator:
    """The estimator ``cfg.estimator.kind`` names, for the axis model and loop period of cfg."""
    return ESTIMATORS[estimator_kind(cfg)].from_config(cfg)
