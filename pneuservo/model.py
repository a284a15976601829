"""The paper's linear model (control.md section 2) and the Lyapunov conditions of sections 3-4.

    x(s) = K1/(A s^3 + B s^2 + C s) u(s) - K2/(A s^3 + B s^2 + C s) Fw(s)      (eqs 15-19)

u is the signed regulator pressure [Pa gauge], Fw the lumped disturbance force [N] (positive
opposes extension), x the piston position [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pneuservo.config.typed import Invalid, spec

P_ATM = 101325.0  # Pa


@dataclass(frozen=True)
class Cylinder:
    """Geometry and moving mass of a double-acting cylinder (SI)."""

    bore: float = spec(0.032, gt=0, le=1.0, unit="m", doc="piston diameter")
    rod: float = spec(0.012, ge=0, unit="m", doc="rod diameter (chamber 2 side)")
    stroke: float = spec(0.300, gt=0, le=10.0, unit="m")
    dead_volume_1: float = spec(5e-6, ge=0, unit="m^3", doc="chamber 1 volume at x = 0")
    dead_volume_2: float = spec(5e-6, ge=0, unit="m^3", doc="chamber 2 volume at x = L")
    mass: float = spec(1.0, gt=0, unit="kg", doc="moving mass (piston, rod, load)")

    def check(self) -> None:
        if self.rod >= self.bore:
            raise Invalid("rod", f"rod diameter {self.rod} m must be smaller than the bore {self.bore} m")

    @property
    def S1(self) -> float:
        """Piston area, chamber 1 [m^2]."""
        return math.pi * self.bore**2 / 4

    @property
    def S2(self) -> float:
        """Annulus area, chamber 2 [m^2]."""
        return math.pi * (self.bore**2 - self.rod**2) / 4

    def volumes(self, x: float) -> tuple[float, float]:
        """Chamber volumes [m^3] at piston position x [m] (plant.md)."""
        return self.dead_volume_1 + self.S1 * x, self.dead_volume_2 + self.S2 * (self.stroke - x)


def paper_coefficients(cyl: Cylinder, K_v: float, p10: float, K_Ca: float, K_Cb: float,
                       T0: float, R: float, k: float) -> "Coefficients":
    """A, B, C, K1, K2 at mid stroke from physical parameters (eqs 14-16), with control.md's
    erratum on K2. The parameters are the axis model's (pneuservo.axis.AxisModel.linear)."""
    S1 = cyl.S1
    n = cyl.S2 / S1
    V10, V20 = cyl.volumes(cyl.stroke / 2)
    r = V20 / V10
    RTk = R * T0 * k
    return Coefficients(
        A=cyl.mass * V10 * r,
        B=K_Ca * RTk * cyl.mass * r + K_v * V10 * r,
        C=S1**2 * p10 * k * (r + n) + K_Ca * K_v * RTk * r,  # eq 14
        K1=S1 * RTk * (K_Cb + K_Ca * r),  # eq 15
        # Erratum: eq 16 prints R T0 k r, which lacks the flow coefficient.
        K2=K_Ca * RTk * r,
    )


@dataclass(frozen=True)
class Coefficients:
    """A, B, C, K1, K2 of eq 18-19, in SI. All five are required: a partly given model is refused."""

    A: float = spec(gt=0)
    B: float = spec(gt=0)
    C: float = spec(gt=0)
    K1: float = spec(gt=0)
    K2: float = spec(ge=0)

    @property
    def lam(self) -> float:
        """lambda = K1/A, the control gain of x3' (eq 27)."""
        return self.K1 / self.A

    @property
    def natural_frequency(self) -> float:
        """sqrt(C/A) [rad/s]."""
        return math.sqrt(self.C / self.A)

    @property
    def damping(self) -> float:
        """B / (2 sqrt(A C))."""
        return self.B / (2 * math.sqrt(self.A * self.C))

    @property
    def velocity_gain(self) -> float:
        """K1/C [m/s per Pa]: the steady velocity under a constant u."""
        return self.K1 / self.C

    def scaled(self, **factors: float) -> "Coefficients":
        """A copy with each named coefficient multiplied by its factor (model error)."""
        values = {name: getattr(self, name) * factors.get(name, 1.0) for name in ("A", "B", "C", "K1", "K2")}
        return Coefficients(**values)


@dataclass(frozen=True)
class Condition:
    """One Lyapunov sufficient condition: its text, whether it holds, and by what margin."""

    text: str
    holds: bool
    margin: float


def discrete_conditions(kind: str, gains, dt: float) -> list[Condition]:
    """The stability conditions that can be checked at the loop period dt, for DSC and MDSC.

    Each surface loop S_i' = -k_i S_i, run once per period, moves S_i by k_i dt of itself
    per period: k_i dt >= 1 overshoots zero within one period and the loop rings or
    diverges, whatever the Lyapunov argument (which is continuous-time) says. MDSC's robust
    term D^ sat(S3/eps) adds up to D_max/eps to k3 inside the boundary layer: the position-only
    estimate's fixed layer, which a fallback can switch to at any time (the measured x3's layer
    widens with D^ and adds less, control.md 4.6). Necessary, not
    sufficient: refused unless forced. (tau_i >= 2 dt, the filters', is enforced by the
    config itself.) PID and FFOPID have none that the config can check: [] for them.
    """
    if kind not in ("dsc", "mdsc"):
        return []
    conds = [Condition(f"k{i} dt < 1  (k{i} = {k:g} 1/s: {k * dt:.3g})", k * dt < 1.0, 1.0 - k * dt)
             for i, k in ((1, gains.k1), (2, gains.k2), (3, gains.k3))]
    if kind == "mdsc":
        k = gains.k3 + gains.D_max / gains.eps
        conds.append(Condition(f"(k3 + D_max/eps) dt < 1  ({k * dt:.3g})", k * dt < 1.0, 1.0 - k * dt))
    return conds


def unstable(kind: str, gains, dt: float) -> str:
    """The first checkable stability condition ``gains`` break at period dt, or ''."""
    broken = [c.text for c in discrete_conditions(kind, gains, dt) if not c.holds]
    return f"breaks the stability condition {broken[0]} at the loop period {dt:g} s" if broken else ""


def lyapunov_conditions(
    kind: str, k1: float, k2: float, k3: float, tau2: float, tau3: float, b: float | None = None
) -> tuple[float, list[Condition]]:
    """The sufficient conditions of eq 38-39 (DSC) or eq 47-48 (MDSC, mu = 1).

    ``b`` (``c`` for MDSC) defaults to the largest value the surface gains admit. The
    filter conditions involve M_i, the unknown bound of phi_i, so each is reported as the
    largest M_i the chosen tau_i tolerates; it holds when that bound is positive.
    They are conservative: report them, never refuse gains on them.
    """
    if kind == "mdsc":
        base = (2.0, 9 / 4, 1 / 4, 1 / 4)
        labels = ("k1 >= 2 + c", "k2 >= 9/4 + c", "k3 >= 1/4 + c")
        filt = "1/tau{i} >= M{i}^2/(2 mu) + 1/4 + c"
    else:
        base = (1.0, 3 / 2, 1 / 2, 1 / 2)
        labels = ("k1 >= 1 + b", "k2 >= 3/2 + b", "k3 >= 1/2 + b")
        filt = "1/tau{i} >= M{i}^2/2 + 1/2 + b"
    if b is None:
        b = max(min(k1 - base[0], k2 - base[1], k3 - base[2]), 0.0)
    conds = [Condition(f"{text}  ({name} = {k:g})", k >= c0 + b and b > 0, k - c0 - b)
             for text, name, k, c0 in zip(labels, ("k1", "k2", "k3"), (k1, k2, k3), base[:3])]
    for i, tau in ((2, tau2), (3, tau3)):
        room = 1.0 / tau - base[3] - b
        m_max = math.sqrt(2 * room) if room > 0 else 0.0
        conds.append(Condition(f"{filt.format(i=i)}  (tau{i} = {tau:g} s: holds for M{i} <= {m_max:.4g})",
                               room > 0 and b > 0, room))
    return b, conds
