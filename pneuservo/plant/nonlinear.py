"""The nonlinear pneumatic plant of plant.md (paper eqs 1-9, made physical).

State: piston position x in [0, L] (from the chamber-1 end), velocity v, chamber pressures
p1, p2 [Pa abs], regulator output p_r [Pa gauge] and valve spool position y (1 = A, 0 = B).

    regulator   p_r' = dz(p_set - p_r) / tau_r          (dz: deadband of half-width db/2), an
                ideal relieving source behind the valve: flow may return through it
    valve       y moves linearly between 0 and 1 in t_sw; the ports overlap, so both are
                closed around y = 1/2 (chamber 1 feed opens as 2y - 1, exhaust as 1 - 2y)
    orifice     m' = C p_u rho0 psi(p_d/p_u)             (ISO 6358, eq 8-9 erratum below)
    chambers    p1' = (k R T0 / V1) m1' - k p1 S1 v / V1,   p2' = (k R T0 / V2) m2' + k p2 S2 v / V2
    piston      m x'' = p1 S1 - p2 S2 - p_atm (S1 - S2) - F_f(v) - K_v v - Fw + m g sin(alpha)

Erratum (plant.md): the paper's eq 9 prints the two cases of psi the wrong way round; here
psi = 1 when p_d/p_u <= b (choked) and sqrt(1 - ((p_d/p_u - b)/(1 - b))^2) above b. Near
p_d/p_u = 1 that root has an infinite slope, which no fixed-step integrator survives; as in
Sanville's form of ISO 6358 used by Simscape's ISO 6358 orifice, the flow is laminar (linear
in the pressure drop) above the ratio r_laminar, continuous with the root there. The supply
is taken at T0, so the factor sqrt(T0/T_u) of eq 8 is 1.

Integration: fixed substeps, linearly implicit (Rosenbrock-Euler) in each chamber pressure,
whose own pole k R T0 |dm'/dp| / V reaches 2e4 1/s in the dead volume at an end stop, then
semi-implicit Euler on v (viscous term implicit) and x with the new pressures. First order,
unconditionally stable on the stiff pressure poles; tests show halving the substep changes a
trajectory by a fraction of a millimetre. Friction is Coulomb + Stribeck with stiction: a
piston at rest stays at rest while |net force| <= F_s, and a velocity that would change sign
within a substep stops at zero so the stick test runs again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.messages import Valve
from pneuservo.actuation import ValveSelector, set_pressure
from pneuservo.config.typed import Invalid, spec
from pneuservo.axis import AxisPhysics
from pneuservo.plant.base import Measurement, Plant
from pneuservo.plant.sensors import PositionSensor, PressureSensor, SensorParams

RHO0 = 1.185  # kg/m^3, ISO 6358 reference density (293.15 K, 100 kPa, 65 % RH)
G = 9.80665  # m/s^2


@dataclass(frozen=True)
class NonlinearParams(AxisPhysics):
    """The simulated rig, the truth: pneuservo.axis.AxisPhysics (the same fields, names and
    defaults as the controller's ``axis`` model) plus the integrator's substeps."""

    substeps: int = spec(10, ge=1, le=1000, doc="integration substeps per control period")

    def check(self) -> None:
        super().check()
        for name in ("dead_volume_1", "dead_volume_2"):
            if getattr(self.cylinder, name) <= 0.0:
                raise Invalid(f"cylinder.{name}", "must be > 0 m^3 on the nonlinear plant (p' ~ 1/V at the stop)")


def orifice(p_a: float, p_b: float, C: float, b: float, r_lam: float, psi_lam: float) -> tuple[float, float]:
    """ISO 6358 mass flow from a to b [kg/s] (negative when p_b > p_a) and d(flow)/d(p_b)."""
    if p_a >= p_b:
        pu, r, sgn = p_a, p_b / p_a, 1.0
    else:
        pu, r, sgn = p_b, p_a / p_b, -1.0
    if r <= b:  # choked
        psi, dpsi = 1.0, 0.0
    elif r < r_lam:
        z = (r - b) / (1.0 - b)
        psi = math.sqrt(1.0 - z * z)
        dpsi = -z / ((1.0 - b) * psi)
    else:  # laminar: linear to zero flow at r = 1
        dpsi = -psi_lam / (1.0 - r_lam)
        psi = -dpsi * (1.0 - r)
    c = C * RHO0
    if sgn > 0.0:  # b downstream: r = p_b / p_a
        return c * pu * psi, c * dpsi
    return -c * pu * psi, -c * (psi - r * dpsi)  # b upstream: r = p_a / p_b


class NonlinearPlant(Plant):
    """plant.md's rig stepped at ``dt``; see the module docstring for the equations."""

    def __init__(self, params: NonlinearParams, dt: float, sensor: SensorParams | None = None,
                 seed: int = 0, hysteresis: float = 2000.0) -> None:
        self.p = params
        self.dt = dt
        self.substeps = params.substeps
        self.h = dt / params.substeps
        cyl = params.cylinder
        self.S1, self.S2 = cyl.S1, cyl.S2
        self.L = cyl.stroke
        self.m = cyl.mass
        self.kRT = params.k * params.R * params.T0
        zl = (params.valve_r_laminar - params.valve_b) / (1.0 - params.valve_b)
        self._psi_lam = math.sqrt(1.0 - zl * zl)
        self._f_static = params.p_atm * (self.S1 - self.S2) - self.m * G * math.sin(params.alpha)
        self._p_max = params.p_supply - params.p_atm
        self._reg_gain = -math.expm1(-self.h / params.regulator_tau)  # exact lag over a substep
        self._dy = self.h / params.valve_switch_time
        self.selector = ValveSelector(hysteresis)  # the HAL's band (rig.valve.follow_band)
        params_s = sensor or SensorParams.ideal()
        rng = np.random.default_rng(seed)
        self.sensor = PositionSensor(params_s, rng)
        self.psensor = PressureSensor(params_s, rng)
        self.reset()

    # --- physics shared by the integrator and the linearisation ----------------------------

    def flows(self, p1: float, p2: float, p_r: float, y: float) -> tuple[float, float, float, float]:
        """Mass flows into chambers 1 and 2 [kg/s] and their derivatives w.r.t. p1, p2."""
        p = self.p
        C, b, rl, pl = p.valve_C, p.valve_b, p.valve_r_laminar, self._psi_lam
        pc = p.p_atm + p_r
        feed1 = 2.0 * y - 1.0  # chamber 1 feed and chamber 2 exhaust opening (A side)
        m1 = d1 = m2 = d2 = 0.0
        if feed1 > 0.0:
            m1, d1 = orifice(pc, p1, C * feed1, b, rl, pl)
            m2, d2 = orifice(p.p_atm, p2, C * feed1, b, rl, pl)
        elif feed1 < 0.0:
            m1, d1 = orifice(p.p_atm, p1, -C * feed1, b, rl, pl)
            m2, d2 = orifice(pc, p2, -C * feed1, b, rl, pl)
        return m1, d1, m2, d2

    def pressure_rates(self, x: float, v: float, p1: float, p2: float, p_r: float,
                       y: float) -> tuple[float, float, float, float]:
        """(p1', p2') of eq 7 with the real volumes, and their own derivatives dp1'/dp1, dp2'/dp2."""
        cyl = self.p.cylinder
        V1 = cyl.dead_volume_1 + self.S1 * x
        V2 = cyl.dead_volume_2 + self.S2 * (self.L - x)
        m1, d1, m2, d2 = self.flows(p1, p2, p_r, y)
        kRT, k = self.kRT, self.p.k
        return ((kRT * m1 - k * p1 * self.S1 * v) / V1, (kRT * m2 + k * p2 * self.S2 * v) / V2,
                (kRT * d1 - k * self.S1 * v) / V1, (kRT * d2 + k * self.S2 * v) / V2)

    def applied_force(self, p1: float, p2: float, Fw: float) -> float:
        """Net force on the piston [N] except friction and viscous damping (eq 1)."""
        return p1 * self.S1 - p2 * self.S2 - self._f_static - Fw

    def friction(self, v: float) -> float:
        """Coulomb + Stribeck friction of a moving piston [N], signed with v (0 at v = 0)."""
        if v == 0.0:
            return 0.0
        p = self.p
        s = v / p.stribeck_velocity
        f = p.coulomb + (p.breakaway - p.coulomb) * math.exp(-s * s)
        return f if v > 0.0 else -f

    # --- the Plant interface ---------------------------------------------------------------

    def reset(self, x0: float | None = None) -> None:
        self.x = self.x_start if x0 is None else min(max(float(x0), 0.0), self.L)
        self.v = 0.0
        self.p1 = self.p2 = self.p.p_atm
        self.p_r = 0.0
        self.selector.reset(Valve.A)
        self._valve = Valve.A
        self.y = 1.0
        self.Fw = 0.0
        self.sensor.reset(self.x)
        self._read_pressures()

    @property
    def x_start(self) -> float:
        return 0.5 * self.L

    def step(self, u: float, Fw: float = 0.0) -> None:
        valve = self.selector.select(u)
        self.step_valve(set_pressure(u, valve), valve, Fw)

    def step_valve(self, p_set: float, valve: Valve, Fw: float = 0.0) -> None:
        """One period with the actuators driven directly: regulator set pressure [Pa gauge]
        and valve position, as the emulated DSP applies a command frame."""
        p_set = 0.0 if p_set < 0.0 else self._p_max if p_set > self._p_max else p_set
        p = self.p
        half_db = 0.5 * p.regulator_deadband
        self._valve = valve
        y_target = 1.0 if valve == Valve.A else 0.0
        h, m, L = self.h, self.m, self.L
        damp = 1.0 + h * p.K_v / m
        Fs = p.breakaway
        rates, force, friction = self.pressure_rates, self.applied_force, self.friction
        x, v, p1, p2, p_r, y = self.x, self.v, self.p1, self.p2, self.p_r, self.y
        for _ in range(self.substeps):
            e = p_set - p_r
            if e > half_db:
                p_r += (e - half_db) * self._reg_gain
            elif e < -half_db:
                p_r += (e + half_db) * self._reg_gain
            if y != y_target:
                y = min(y + self._dy, 1.0) if y_target > y else max(y - self._dy, 0.0)
            dp1, dp2, j1, j2 = rates(x, v, p1, p2, p_r, y)
            # Linearly implicit in each pressure: stable however stiff its own pole is.
            p1 += h * dp1 / (1.0 - h * j1) if j1 < 0.0 else h * dp1
            p2 += h * dp2 / (1.0 - h * j2) if j2 < 0.0 else h * dp2
            if p1 < 1.0:
                p1 = 1.0
            if p2 < 1.0:
                p2 = 1.0
            F = force(p1, p2, Fw)
            if v == 0.0:
                if -Fs <= F <= Fs:
                    continue  # stiction holds
                v_new = h * (F - (Fs if F > 0.0 else -Fs)) / m / damp
            else:
                v_new = (v + h * (F - friction(v)) / m) / damp
                if v_new * v < 0.0:
                    v_new = 0.0  # the velocity reached zero inside the substep: stick test next
            x += h * v_new
            if x <= 0.0:
                x = 0.0
                v_new = v_new if v_new > 0.0 else 0.0
            elif x >= L:
                x = L
                v_new = v_new if v_new < 0.0 else 0.0
            v = v_new
        self.x, self.v, self.p1, self.p2, self.p_r, self.y = x, v, p1, p2, p_r, y
        self.Fw = Fw
        self.sensor.sample(x)
        self._read_pressures()

    def _read_pressures(self) -> None:
        self.m_p1 = self.psensor.read(self.p1)
        self.m_p2 = self.psensor.read(self.p2)

    @property
    def acceleration(self) -> float:
        """x'' [m/s^2] from the force balance at the current state (0 while held)."""
        F = self.applied_force(self.p1, self.p2, self.Fw)
        v = self.v
        if v == 0.0:
            if abs(F) <= self.p.breakaway:
                return 0.0
            F -= math.copysign(self.p.breakaway, F)
        else:
            F -= self.friction(v) + self.p.K_v * v
        if (self.x <= 0.0 and F < 0.0) or (self.x >= self.L and F > 0.0):
            return 0.0
        return F / self.m

    @property
    def states(self) -> tuple[float, float, float]:
        return self.x, self.v, self.acceleration

    @property
    def valve(self) -> Valve:
        """The commanded valve position (the spool follows it in valve_switch_time)."""
        return self._valve

    def measure(self) -> Measurement:
        return Measurement(self.sensor.value, self.m_p1, self.m_p2)
