"""Fuzzy fractional-order PID (Al-Dhaifallah, Kanagaraj and Nisar, Math. Probl. Eng. 2018,
5478781), the controller the paper compares MDSC against in its Fig. 7.

    u = Kp' e + Ki' s^-lambda e + Kd' s^mu e,     e = x_d - x
    Kp' = Kp F_p(E, dE),  Ki' = Ki F_i(E, dE),  Kd' = Kd F_d(E, dE)

The fractional operators are Oustaloup approximations (control/oustaloup.py) over
[omega_b, omega_h]; s^-lambda is realised as s^-1 * s^(1 - lambda), so the integral keeps a
true integrator: that is the state anti-windup acts on. Ki' multiplies the integrator's
input, not its output, so a change of the scheduled gain never makes u jump.

Gain scheduling. The original rule base is not published; this one is ours. The inputs are
E = e / e_scale and dE = (de/dt) / de_scale, clipped to [-1, 1], each covered by seven
triangular membership functions NB NM NS ZO PS PM PB peaked at -1, -2/3, ..., 1 (a
partition of unity). The outputs are singletons, combined by product inference and a
weighted average: with this choice the fuzzy system is exactly the bilinear interpolation of
the rule table on the 7x7 grid, which is how it is evaluated (four rules fire at most).
Output singletons: VS 0.6, S 0.8, M 1.0, B 1.25, VB 1.5. Rows are E, columns dE; E and dE of
the same sign mean the error is growing, of opposite signs that it is closing.

    F_p (Kp)                    F_i (Ki)                    F_d (Kd)
         NB NM NS ZO PS PM PB        NB NM NS ZO PS PM PB        NB NM NS ZO PS PM PB
    NB   VB VB VB B  M  M  S    NB   VS VS VS S  VS VS VS   NB   VB VB VB VB VB VB VB
    NM   VB VB B  B  M  S  S    NM   S  S  S  M  S  S  S    NM   S  S  M  M  M  B  B
    NS   B  B  B  M  M  S  S    NS   M  M  B  B  B  M  M    NS   M  M  M  B  B  B  VB
    ZO   B  M  M  M  M  M  B    ZO   M  B  VB VB VB B  M    ZO   B  B  B  M  B  B  B
    PS   S  S  M  M  B  B  B    PS   M  M  B  B  B  M  M    PS   VB B  B  B  M  M  M
    PM   S  S  M  B  B  VB VB   PM   S  S  S  M  S  S  S    PM   B  B  M  M  M  S  S
    PB   S  M  M  B  VB VB VB   PB   VS VS VS S  VS VS VS   PB   VB VB VB VB VB VB VB

Kp grows with the error and more so while it grows (fast approach), less while it closes
(less overshoot); Ki is large only near zero error (it removes the steady error without
winding up during large moves); Kd is large when a small error is closing fast (braking),
smaller when a moderate error is growing (it would only fight the approach), and largest
for a large error: the output then saturates, which lowers the loop gain, and the loop
(crossover above the pneumatic resonance) is only conditionally stable, so without the
extra phase lead a 10 cm step ends in a limit cycle. Every table is symmetric under
(E, dE) -> (-E, -dE): extending and retracting are treated alike.

de/dt for the scheduler is a backward difference of e through a first-order filter
(tau_de): the law uses the position only, like the PID.
"""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import Controller, OutputLimits, Reference
from pneuservo.control.oustaloup import FractionalOperator

LEVELS = {"VS": 0.6, "S": 0.8, "M": 1.0, "B": 1.25, "VB": 1.5}

# Rows E = NB..PB, columns dE = NB..PB; the same tables as the module docstring.
KP_RULES = (
    "VB VB VB B  M  M  S",
    "VB VB B  B  M  S  S",
    "B  B  B  M  M  S  S",
    "B  M  M  M  M  M  B",
    "S  S  M  M  B  B  B",
    "S  S  M  B  B  VB VB",
    "S  M  M  B  VB VB VB",
)
KI_RULES = (
    "VS VS VS S  VS VS VS",
    "S  S  S  M  S  S  S",
    "M  M  B  B  B  M  M",
    "M  B  VB VB VB B  M",
    "M  M  B  B  B  M  M",
    "S  S  S  M  S  S  S",
    "VS VS VS S  VS VS VS",
)
KD_RULES = (
    "VB VB VB VB VB VB VB",
    "S  S  M  M  M  B  B",
    "M  M  M  B  B  B  VB",
    "B  B  B  M  B  B  B",
    "VB B  B  B  M  M  M",
    "B  B  M  M  M  S  S",
    "VB VB VB VB VB VB VB",
)


def rule_table(rows: tuple[str, ...]) -> tuple[float, ...]:
    """A 7x7 table of labels as 49 floats, row-major (E index * 7 + dE index)."""
    values = tuple(LEVELS[label] for row in rows for label in row.split())
    if len(values) != 49 or any(len(row.split()) != 7 for row in rows):
        raise ValueError("a rule table needs 7 rows of 7 labels")
    return values


def fuzzy_factor(table: tuple[float, ...], E: float, dE: float) -> float:
    """The scheduled factor at normalised inputs E, dE (clipped to [-1, 1])."""
    pe = 3.0 * (1.0 + (-1.0 if E < -1.0 else 1.0 if E > 1.0 else E))
    pd = 3.0 * (1.0 + (-1.0 if dE < -1.0 else 1.0 if dE > 1.0 else dE))
    i = 5 if pe >= 5.0 else int(pe)
    j = 5 if pd >= 5.0 else int(pd)
    fi = pe - i
    fj = pd - j
    k = 7 * i + j
    return ((1.0 - fi) * ((1.0 - fj) * table[k] + fj * table[k + 1])
            + fi * ((1.0 - fj) * table[k + 7] + fj * table[k + 8]))


@dataclass(frozen=True)
class FFOPIDGains:
    """C(s) = Kp + Ki s^-lambda + Kd s^mu, with fuzzy scheduling of Kp, Ki, Kd.

    Defaults tuned on the default linear model at 1 ms: Nelder-Mead on RMS(ramp 0.1 m/s) +
    RMS(2 Hz, 0.1 m sine) subject to a sensitivity peak Ms <= 1.7 (<= 2.5 with all gains
    scaled by 0.6 or 1.5, the fuzzy range). The optimum is a high-gain PD^mu (mu ~ 1.7: the
    crossover sits above the 12.5 Hz pneumatic resonance, which position-only feedback can
    only pass with more than 90 deg of lead); ki and lam were then set so that the integral
    halves the ramp error without costing on the sine. Price: about 40 % overshoot on a step
    and a noisy command (the derivative's gain at omega_h is about 2.6e9 Pa/m).
    """

    kp: float = spec(8.0e7, ge=0, le=1e11, unit="Pa/m")
    ki: float = spec(3.0e8, ge=0, le=1e12, unit="Pa/(m s^lambda)")
    kd: float = spec(1.65e4, ge=0, le=1e8, unit="Pa s^mu/m")
    lam: float = spec(1.2, gt=0, lt=2, doc="integral order lambda")
    mu: float = spec(1.74, gt=0, lt=2, doc="derivative order mu")
    omega_b: float = spec(0.1, gt=0, le=1e4, unit="rad/s", doc="Oustaloup band, low edge")
    omega_h: float = spec(1000.0, gt=0, le=1e6, unit="rad/s", doc="Oustaloup band, high edge")
    order: int = spec(5, ge=1, le=10, doc="Oustaloup approximation order N (2N+1 poles)")
    e_scale: float = spec(4e-4, gt=0, le=1.0, unit="m", doc="fuzzy input scaling of the error")
    de_scale: float = spec(0.028, gt=0, le=100.0, unit="m/s", doc="fuzzy input scaling of the error rate")
    tau_de: float = spec(0.005, gt=0, le=1.0, unit="s", doc="filter on de/dt for the scheduler")
    fuzzy: bool = spec(True, doc="schedule the gains (false: a plain fractional-order PID)")

    def check(self) -> None:
        if self.omega_h <= self.omega_b:
            raise Invalid("omega_h", "must be greater than omega_b")


_KP, _KI, _KD = rule_table(KP_RULES), rule_table(KI_RULES), rule_table(KD_RULES)


class FFOPID(Controller):
    """The fuzzy fractional-order PID on the position error, saturated, with anti-windup.

    Anti-windup: the integrator is held while u is saturated and its input pushes further
    into the saturation (conditional integration), and its output never leaves
    [u_min, u_max]. omega_h must lie below the Nyquist frequency pi/dt.
    """

    kind = "ffopid"

    def __init__(self, gains: FFOPIDGains, limits: OutputLimits, dt: float) -> None:
        super().__init__(limits)
        self.dt = dt
        self.gains = gains
        self._build(gains)
        self.e = self.de = 0.0
        self.fp = self.fi = self.fd = 1.0
        self.P = self.I = self.D = 0.0
        self.u = self.u_raw = 0.0
        self._sat = 0  # +1 / -1 when the last output was clipped at u_max / u_min

    def _build(self, g: FFOPIDGains) -> None:
        self.int_op = FractionalOperator(-g.lam, g.omega_b, g.omega_h, g.order, self.dt)
        self.der_op = FractionalOperator(g.mu, g.omega_b, g.omega_h, g.order, self.dt)

    def _schedule(self, e: float, de: float) -> None:
        g = self.gains
        if g.fuzzy:
            E, dE = e / g.e_scale, de / g.de_scale
            self.fp, self.fi, self.fd = fuzzy_factor(_KP, E, dE), fuzzy_factor(_KI, E, dE), fuzzy_factor(_KD, E, dE)
        else:
            self.fp = self.fi = self.fd = 1.0

    def reset(self, x1: float, x2: float, x3: float, ref: Reference, u0: float = 0.0) -> None:
        g = self.gains
        e = ref.x - x1
        self.e, self.de = e, 0.0
        self._schedule(e, 0.0)
        self.der_op.reset(e)  # steady at e: no derivative kick
        self.P = g.kp * self.fp * e
        self.D = g.kd * self.fd * self.der_op.y
        # The integrator takes up whatever the proportional and derivative terms leave of u0;
        # without integral action (ki = 0) nothing could ever unwind that offset, so it is 0.
        self.I = self.limits.clamp(u0 - self.P - self.D) if g.ki > 0 else 0.0
        self.int_op.reset(g.ki * self.fi * e, self.I)
        self.u_raw = self.P + self.I + self.D
        self.u = self.limits.clamp(self.u_raw)
        self._sat = 0

    def update(self, t: float, dt: float, x1: float, x2: float, x3: float, ref: Reference) -> float:
        g = self.gains
        lim = self.limits
        e = ref.x - x1
        raw = (e - self.e) / self.dt
        self.de += self.dt / (g.tau_de + self.dt) * (raw - self.de)
        self.e = e
        self._schedule(e, self.de)
        push = g.ki * self.fi * e
        hold = (self._sat > 0 and push > 0.0) or (self._sat < 0 and push < 0.0)
        I = self.int_op.step(push, hold)
        if I > lim.u_max or I < lim.u_min:
            I = lim.clamp(I)
            self.int_op.set_output(I)
        self.I = I
        self.P = g.kp * self.fp * e
        self.D = g.kd * self.fd * self.der_op.step(e)
        v = self.P + I + self.D
        self.u_raw = v
        self._sat = 1 if v > lim.u_max else -1 if v < lim.u_min else 0
        self.u = lim.clamp(v)
        return self.u

    def signals(self) -> dict[str, float]:
        return {"e": self.e, "de": self.de, "fp": self.fp, "fi": self.fi, "fd": self.fd,
                "P": self.P, "I": self.I, "D": self.D, "u_raw": self.u_raw, "u": self.u}

    def set_gains(self, gains: FFOPIDGains) -> None:
        """New gains without a bump: the integrator absorbs the change of the P and D terms
        (when there is one: with ki = 0 the change shows in u)."""
        old = self.gains
        self.gains = gains
        shape = ("lam", "mu", "omega_b", "omega_h", "order")
        rebuilt = any(getattr(old, k) != getattr(gains, k) for k in shape)
        if rebuilt:
            self._build(gains)
            self.der_op.reset(self.e)
        P = gains.kp * self.fp * self.e
        D = gains.kd * self.fd * self.der_op.y
        self.I = self.limits.clamp(self.I + (self.P - P) + (self.D - D)) if gains.ki > 0 else 0.0
        if rebuilt:
            self.int_op.reset(gains.ki * self.fi * self.e, self.I)
        else:
            self.int_op.set_output(self.I)
        self.P, self.D = P, D
