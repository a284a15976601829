"""The nonlinear plant's linearisation at mid stroke, in the paper's structure (eqs 15-19).

    x(s) = K1/(A s^3 + B s^2 + C s) u(s) - K2/(A s^3 + B s^2 + C s) Fw(s)

Method (analytic structure, numerical Jacobian, model reduction):

1. Operating point: the piston passing mid stroke in steady extension at velocity v0, valve
   at A, regulator output p_r0 constant. At zero velocity there is none to take: the chambers
   settle at p1 = p_atm + p_r, p2 = p_atm with no flow, where the orifice's flow-pressure slope
   is singular (the ISO root) or, with the laminar region, a numerical artefact; and the piston
   is held by stiction. In steady motion the pressures do not depend on x (the flows balance
   the volume rates S1 v0, S2 v0 whatever the volumes), so this is a true equilibrium of
   (v, p1, p2). Default v0 = 2 m/s: control.md's structure has one pneumatic mode damped by
   the valve's flow-pressure coefficient, which describes the regime where the valve meters
   the flow, i.e. the fast strokes of the paper's 5 Hz, 10 cm sine (RMS 2.2 m/s, peak 3.1
   m/s). Below about 1 m/s the default valve hardly restricts the flow, p1 follows the
   regulator and the plant is close to a first-order viscous lag S1/(m s + K_v): the ratios
   then grow several-fold (see ``linearise`` at other v0). The plant is that nonlinear.
2. Jacobian of (v', p1', p2') by central differences of the plant's own rate functions
   (NonlinearPlant.pressure_rates, applied_force, friction), so what is linearised is the
   code that runs. Input: the regulator's output p_r; the regulator lag and dead band are
   left out, as the paper leaves out the valve dynamics (they are unmodelled dynamics the
   controller must tolerate: the default 30 ms lag is a pole at 33 rad/s).
3. Reduction: v/p_r = N(s)/D(s) is third order with one zero, at chamber 2's own pressure
   pole (chamber 2 only feeds back through v). The pole of D nearest that zero is chamber 2's
   mode and nearly cancels it; removing the pair leaves s^2 + (B/A) s + (C/A), and K1/C is
   the exact DC velocity gain. K2/C is the exact DC velocity per unit of Fw.
4. Normalisation: only K1/A, B/A, C/A (and K2/A) are identifiable from motion; A is set to
   the paper's m V10 r for the plant's cylinder, so that the result compares directly with
   AxisModel(cylinder=params.cylinder).linear().
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pneuservo.model import Coefficients
from pneuservo.plant.nonlinear import NonlinearParams, NonlinearPlant

V0_DEFAULT = 2.0  # m/s, see the module docstring


@dataclass(frozen=True)
class Linearisation:
    """The operating point, the full third-order model and its reduction."""

    v0: float  # m/s
    p1: float  # Pa abs
    p2: float  # Pa abs
    p_r: float  # regulator output, Pa gauge
    poles: tuple[complex, ...]  # of v/p_r, 1/s
    zero: float  # of v/p_r, 1/s
    cancelled: complex  # the pole removed with the zero
    coefficients: Coefficients


def _bisect(f: Callable[[float], float], lo: float, hi: float, what: str) -> float:
    f_lo, f_hi = f(lo), f(hi)
    if f_lo * f_hi > 0.0:
        raise ValueError(f"no operating point: {what} has no root in [{lo:g}, {hi:g}]")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        f_mid = f(mid)
        if (f_mid > 0.0) == (f_lo > 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * abs(hi):
            break
    return 0.5 * (lo + hi)


def operating_point(plant: NonlinearPlant, v0: float, Fw: float = 0.0) -> tuple[float, float, float]:
    """(p1, p2, p_r) of steady extension at v0 > 0 with valve A: zero pressure rates, zero net force."""
    if not v0 > 0.0:
        raise ValueError(f"v0 must be > 0 m/s (at rest the orifice slope is singular), got {v0}")
    p = plant.p
    RT = p.R * p.T0
    # Chamber 2 exhausts exactly the gas the piston displaces: m2' = -p2 S2 v0 / (R T0).
    p2 = _bisect(lambda p2: plant.flows(p.p_atm, p2, 0.0, 1.0)[2] + p2 * plant.S2 * v0 / RT,
                 p.p_atm * (1.0 + 1e-12), 10.0 * p.p_supply, "chamber 2 flow balance")
    # Zero net force (eq 1) gives p1; chamber 1 is fed what the piston sweeps.
    p1 = (plant.friction(v0) + p.K_v * v0 - plant.applied_force(0.0, p2, Fw)) / plant.S1
    if not p.p_atm < p1 < p.p_supply:
        raise ValueError(f"no operating point at v0 = {v0} m/s: chamber 1 would need {p1:.0f} Pa")
    p_r = _bisect(lambda pr: plant.flows(p1, p2, pr, 1.0)[0] - p1 * plant.S1 * v0 / RT,
                  p1 - p.p_atm, p.p_supply - p.p_atm, f"regulator pressure for v0 = {v0} m/s")
    return p1, p2, p_r


def linearise(params: NonlinearParams, v0: float = V0_DEFAULT) -> Linearisation:
    """Linearise at mid stroke in steady extension at v0 and reduce to the paper's structure."""
    plant = NonlinearPlant(params, 1e-3)
    xm = 0.5 * plant.L
    p1, p2, p_r = operating_point(plant, v0)

    def rates(v: float, q1: float, q2: float, pr: float, Fw: float) -> np.ndarray:
        d1, d2, _, _ = plant.pressure_rates(xm, v, q1, q2, pr, 1.0)
        a = (plant.applied_force(q1, q2, Fw) - plant.friction(v) - params.K_v * v) / plant.m
        return np.array([a, d1, d2])

    z0 = (v0, p1, p2)
    steps = (1e-6 * max(v0, 1.0), 1e-6 * p1, 1e-6 * p2)
    J = np.empty((3, 3))
    for i, dz in enumerate(steps):
        hi, lo = list(z0), list(z0)
        hi[i] += dz
        lo[i] -= dz
        J[:, i] = (rates(*hi, p_r, 0.0) - rates(*lo, p_r, 0.0)) / (2 * dz)
    dp = 1e-6 * max(p_r, 1e4)
    b_u = (rates(*z0, p_r + dp, 0.0) - rates(*z0, p_r - dp, 0.0)) / (2 * dp)
    b_F = np.array([-1.0 / plant.m, 0.0, 0.0])  # Fw enters the force balance only
    c = np.array([1.0, 0.0, 0.0])

    D = np.poly(J)  # det(sI - J), monic cubic
    # Matrix determinant lemma: c^T adj(sI - J) b = det(sI - J + b c^T) - det(sI - J).
    N = np.poly(J - np.outer(b_u, c)) - D
    N_F = np.poly(J - np.outer(b_F, c)) - D
    zero = J[2, 2]  # N(s) is proportional to (s - J22): chamber 2 couples through v only
    poles = np.roots(D)
    i = int(np.argmin(np.abs(poles - zero)))
    quad = [float(q) for q in np.real(np.poly(np.delete(poles, i)))]  # s^2 + (B/A) s + (C/A)
    g_u = float(N[-1] / D[-1])  # DC velocity per Pa of p_r: K1 / C
    g_F = float(-N_F[-1] / D[-1])  # DC velocity per N of Fw, sign of eq 17: K2 / C

    cyl = params.cylinder
    V10, V20 = cyl.volumes(0.5 * cyl.stroke)
    A = cyl.mass * V10 * (V20 / V10)  # the paper's A = m V10 r
    C = A * quad[2]
    coeffs = Coefficients(A=A, B=A * quad[1], C=C, K1=C * g_u, K2=max(C * g_F, 0.0))
    return Linearisation(v0=v0, p1=p1, p2=p2, p_r=p_r, poles=tuple(complex(r) for r in poles),
                         zero=float(zero), cancelled=complex(poles[i]), coefficients=coeffs)


def mid_stroke_linearisation(params: NonlinearParams, v0: float = V0_DEFAULT) -> Coefficients:
    """A, B, C, K1, K2 of the plant at mid stroke (steady extension at v0), A = m V10 r."""
    return linearise(params, v0).coefficients
