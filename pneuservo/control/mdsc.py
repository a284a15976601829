"""Modified (adaptive) dynamic surface control, control.md section 4.

The surfaces and filters are DSC's (this class reuses its S1/S2/S3 steps); only the last
step changes. Model x3' = th1 x1 + th2 x2 + th3 x3 + lambda u + d, |d| <= D:

    ubar = -k3 S3 - (th1^ x1 + th2^ x2 + th3^ x3) - d0^ + x3d' - D^ sat(S3/phi)
    phi  = max(eps, D^/lambda_D)                                (the layer widens with D^, 4.6)
    u    = beta^ ubar                                           (eq 41: lambda u = ubar + lambda beta~ ubar)
    thi^' =  g_i (xi S3 - eta_i (thi^ - thi0))                  th0 = (0, -C/A, -B/A)
    d0^'  =  g_0 (S3 - eta_0 (d0^ - d00))                       (control.md 4.1, the bias)
    beta^' = -g_b (ubar S3 [|S3| > dead, |x2| >= v_b] + eta_b (beta^ - beta0))
                                                                beta0 = A/K1, dead = max(delta_D, D^/lambda_D)
    D^'    =  g_D ((|S3| - dead)+ - eta_D D^)                    (eq 46, sigma-mod., dead zones 4.5-4.6)

beta^ is projected into beta_range (factors of beta0), d0^ into [-d0_max, d0_max] and D^
into [0, D_max]. The paper's proof uses sign(S3) and leaks toward zero; control.md (followed
here) uses the boundary layer sat(S3/phi) and leaks toward the nominal values, which keeps
the estimates bounded under sensor noise. The layer phi grows with D^ so that inside it the robust
term is a gain of at most lambda_D on S3 (a time-varying boundary layer, as Slotine and Li's), and
D^ learns only the S3 outside it: eq 46 with a fixed layer let a sine's reversals pump D^ over 30 s
until the S3 loop rang through the valve 100 times a second (docs/control.md 4.6). beta^ learns
only while the piston moves, |x2| >= v_b (beta_speed, 10 mm/s: the axis's Stribeck velocity): at
a sine's reversals friction holds the piston against u, and that S3 crept beta^ up until the
daemon's loop about 250 mm rang after a minute (4.7). delta_D = 0, lambda_D = 1e6,
beta_dead_zone = false and beta_speed = 0 give the fixed layer without dead zones (but for
D^/1e6 <= 0.0015 m/s^2). A constant load is d0^'s, with a constant regressor: it means the same
wherever the drive was enabled. x1 in th1^ x1 is the absolute position (``origin`` + the x1 the
caller passes, which is relative to the enable position), and th1 is left out by default (gamma_theta[0] = 0), so no estimate depends on where the
drive was enabled (docs/control.md section 4.2).

The estimates are integrated by forward Euler over the period dt, after u is computed
(u at sample k uses the estimates of sample k), with the command actually applied: the
caller reports it with ``applied(u)`` (the valve may hold it at 0 on its current side,
control.md section 1); without that report the next update() adapts on the saturated u.
Where the applied u falls short of the wished one the estimates that would wind up are
frozen (except th^ and d0^ with the reference at rest and u applied at 0: the valve's band is a
dead zone that the integral must be able to leave, docs/control.md 4.2): beta^ stops when its
change would push u = beta^ ubar
further past the limit, and th^ and D^ stop while u is saturated and
their change would make ubar push further past it: S3 then grows because the actuator
is at its limit, not because the model is wrong, and adapting on it only stores error
(a 14 cm 5 Hz sine with K1 50 % low saturates for a while: 0.83 mm RMS with this freeze,
42 mm when only beta^ is frozen).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import OutputLimits, Reference
from pneuservo.control.dsc import DSC, DSCGains
from pneuservo.model import Coefficients


class HasScale(Protocol):
    s: float  # the estimator's m_model / m_true (pneuservo.estimator.PressureEstimator)


@dataclass(frozen=True)
class MDSCGains(DSCGains):
    """DSC gains plus the adaptation of theta^, beta^ and D^ (control.md section 4).

    Units follow from the laws with S3 in m/s^2 and ubar in m/s^3; what matters for tuning
    is the leakage rate gamma * eta [1/s] of each estimate (th1^ 8 /s, beta^ 0.06 /s, D^ 0.2 /s
    here): it keeps an estimate bounded when noise or a limit cycle pumps it.

    Defaults, tuned on the worked-default model at 1 kHz with k = 100 /s, tau = 2 ms on
    the linear plant (tests/test_control_mdsc.py: a 5 cm step under Fw = 5 + 5 sin(5 pi t) N,
    a 5 Hz sine with the plant's K1 40 % low) and checked on the nonlinear plant with
    estimated states (50 mm step: overshoot 0.3-1.1 %, settling 0.08-0.09 s over seeds 0-4;
    the gains before that check overshot 5 %). d0^ carries a steady load anywhere in the
    stroke (its leakage rate g_0 eta_0 is th1^'s old 8 /s, its gain that of th1^ x1 at 50 mm
    from the origin, g_0 = g_1 x1^2), beta^ a control-gain error, D^ sat(S3/eps) the rest.
    th1 is left out: with x1 measured from wherever the drive was enabled th1^ x1 was not a
    load estimate, and it limit-cycled after a re-enable elsewhere. th2^ and th3^ do not
    adapt by default: on a sine they trade against beta^ and
    made the K1 -40 % case worse (0.38 -> 0.81 mm RMS at gamma_theta[1] = 100).
    D^ sat(S3/phi) adds up to D_max/eps to k3 near S3 = 0 on the position-only estimate's fixed
    layer (min(D_max/eps, lambda_D) on a measured x3): keep (k3 + D_max/eps) dt below 1 (here 0.9
    at 1 kHz), or the S3 loop overshoots within one period after a fallback.
    lambda_D = 150 /s and eta_D = 1e-3 (was a fixed layer eps and 2.5e-4; docs/control.md 4.6):
    over 30 s of the 1 Hz 50 mm sine (seeds 0-3, worst) the valve switched 105 times a second from
    15 s on, and the 20 mm sine about 250 mm 135; with the widening layer 2 and 6, at 0.23 and 0.28
    mm RMS (seeds 0-7: benchmarks/robustness/valve_life.md, `python -m benchmarks.valve_life`).
    On the model's x3 (the position-only estimate) the layer stays eps, as the dead zone stays off:
    that loop leans on D^'s gain at rest (with the widening layer its 50 mm step hunted across the
    hold band, 0.135 mm on seed 3).
    D^ grows only on |S3| beyond delta_D = 1 m/s^2 (the RMS of the x3 error on a sine;
    docs/control.md 4.5): as eq 46 prints it, S3's noise alone held D^ at D_max in every run,
    and that gain carried the x3 error across the valve's band at each reversal of a sine.
    `python -m benchmarks.robust_term` (seeds 0-7, worst, the 1 Hz 50 mm sine's 2nd second; eq 46
    as printed -> this dead zone -> with the widening layer below): switchings a second nominal
    6 -> 4 -> 2, regulator lag 60 ms 36 -> 10 -> 8, 10 um noise 38 -> 12 -> 6; RMS 0.18 -> 0.19 ->
    0.23 mm, 0.24 -> 0.28 -> 0.55 mm, 0.20 -> 0.19 -> 0.24 mm. delta_D = 1.5 or 2 cut the
    switchings further but break the "anywhere in the stroke" ratio (1.33, 1.37 > 1.3). Under the
    model's x3 (adapt_beta off: the position-only estimate) D^ adapts as eq 46 prints it.

    k3 = 150 /s (DSC keeps 100): retuned with the honest filter discretisation (control.md
    section 3), which removed the accidental lead the gains above were tuned against. With
    k3 = 100 the nonlinear 50 mm step (estimated states, seeds 0-7) overshot 2.87 % worst
    (the paper's claim is 2 %) and settled within 0.1 mm on 7 of 8 seeds (worst 0.132 mm);
    with 150: overshoot 1.21 % worst, steady-state error 0.055 mm worst, 1 Hz 50 mm sine
    0.174 mm RMS worst, and the linear claims hold (`pneuservo paper`).

    k1 = 50 /s, k2 = 150 /s (DSC keeps 100, 100): the mismatch bench (`pneuservo robustness`,
    benchmarks/mismatch_bounds.py). A 50 mm step is a large-signal move: u saturates, and the
    position surface asks for braking when |S1| = x2/k1, i.e. 1/k1 s of travel ahead. Braking
    needs the valve reversed and chamber 2 filled through the 30 ms regulator, and the heavier
    the piston the longer it takes: with true states (worst of seeds 0-7), moving mass x2
    overshot 20.5 % at k1 = k2 = 100, and with k2 = 150 12.4 % at k1 = 70, 9.4 % at 60, 2.7 % at
    50; K_v x0.5 4.1 % -> 1.0 %. No adaptation rate replaces that margin (beta^ 100 times
    faster: 15.1 %; k3 = 400: 16.3 %), it is the braking authority's (docs/control.md 4.3).
    The price is sine tracking on the linear plant: 1.6 Hz 0.14 -> 0.26 mm, 5 Hz 1.50 -> 2.49 mm.
    k2 = 150 buys back the stiffness k1 k2 [1/s^2] at rest (sticking friction is held by
    x3d = -k1 k2 S1): at 50/100 the nominal step settled 0.083 mm off (worst of seeds 0-7),
    at 50/150 0.072 mm, and the loads 100 mm from the enable position gain most
    (Fw = 5 + 5 sin(5 pi t) N: MDSC/DSC 0.26 -> 0.09).
    """

    k1: float = spec(50.0, gt=0, le=1e6, unit="1/s", doc="position surface gain")
    k2: float = spec(150.0, gt=0, le=1e6, unit="1/s", doc="velocity surface gain")
    k3: float = spec(150.0, gt=0, le=1e6, unit="1/s", doc="acceleration surface gain")

    gamma_theta: tuple[float, float, float] = spec((0.0, 0.0, 0.0), ge=0, le=1e12, doc="adaptation gains g_1..g_3")
    eta_theta: tuple[float, float, float] = spec((0.0, 0.0, 0.0), ge=0, le=1e6, doc="leakage toward th0")
    gamma_0: float = spec(1e4, ge=0, le=1e9, doc="adaptation gain g_0 of the bias d0^")
    eta_0: float = spec(8e-4, ge=0, le=1e3, doc="leakage of d0^ toward d00")
    d00: float = spec(0.0, ge=-1e6, le=1e6, unit="m/s^3", doc="nominal bias d00 (a known load, -K2 F / A)")
    d0_max: float = spec(5000.0, gt=0, le=1e6, unit="m/s^3", doc="projection bound of |d0^|")
    gamma_beta: float = spec(2e-5, ge=0, le=1.0, doc="adaptation gain of beta^")
    eta_beta: float = spec(3e3, ge=0, le=1e8, doc="leakage of beta^ toward A/K1")
    beta_range: tuple[float, float] = spec((0.25, 4.0), gt=0, le=100, doc="projection of beta^, factors of A/K1")
    beta_cap: float = spec(1.5, gt=0, le=100, doc="upper bound of beta^ as a factor of the identified A/K1, "
                           "(A/K1)/s, where the estimate measures the mass scale s")
    beta_dead_zone: bool = spec(True, doc="beta^ learns only on |S3| beyond D^'s dead zone (false: 4.4's law)")
    beta_speed: float = spec(0.01, ge=0, le=10, unit="m/s",
                             doc="v_b: beta^ learns only while |x2| >= v_b (the worked default's Stribeck velocity: "
                                 "below it friction, not the gain, sets the acceleration); 0: always")
    gamma_D: float = spec(200.0, ge=0, le=1e7, doc="adaptation gain of D^")
    eta_D: float = spec(1e-3, ge=0, le=1.0, doc="leakage of D^ toward 0")
    D_max: float = spec(1500.0, gt=0, le=1e6, unit="m/s^3", doc="projection bound of D^")
    delta_D: float = spec(1.0, ge=0, le=1e3, unit="m/s^2", doc="dead zone: D^ grows on |S3| - delta_D only")
    eps: float = spec(2.0, gt=0, le=1e3, unit="m/s^2", doc="least boundary layer of sat(S3/phi)")
    lambda_D: float = spec(150.0, gt=0, le=1e6, unit="1/s",
                           doc="gain bound of the robust term inside its layer: phi = max(eps, D^/lambda_D)")

    def check(self) -> None:
        lo, hi = self.beta_range
        if not 0 < lo < hi:
            raise Invalid("beta_range", f"must be 0 < min < max (factors of nominal A/K1), got {list(self.beta_range)}")
        if not lo <= 1.0 <= hi:
            raise Invalid("beta_range", f"must contain 1 (the nominal A/K1), got {list(self.beta_range)}")
        if abs(self.d00) > self.d0_max:
            raise Invalid("d00", f"must lie inside [-d0_max, d0_max] = [{-self.d0_max}, {self.d0_max}], got {self.d00}")


class MDSC(DSC):
    """DSC's surfaces with adaptive th^, d0^, beta^ and a robust term D^ sat(S3/phi).

    reset() is DSC's (filters start at their input); it keeps the estimates, which mean the
    same after a re-enable anywhere (absolute coordinates). reset_estimates() returns them
    to nominal; the drive does that on reset-fault and on `ctl reset-estimates`.

    ``adapt_beta`` False holds beta^ where it is (the caller sets it with the estimator's
    ``model_x3``): an x3 estimate driven through the model by u itself (the position-only
    Kalman filter) moves with u by the model's own gain, so ubar S3 says nothing about the
    plant's gain, and beta^ adapted on it climbs until the one-period S3 loop,
    (k3 + D^/eps) beta^/beta0 dt, passes 2 (docs/control.md section 5, the fallback).

    ``mass_scale``, where the estimate measures the mass (the pressure-aided estimator's s =
    m_model / m_true; the caller sets it), caps beta^ at beta_cap (A/K1) / s: the identified
    A/K1, times the gain margin beta_cap (docs/control.md section 4.4).
    """

    kind = "mdsc"
    gains: MDSCGains
    ESTIMATES = ("th1", "th2", "th3", "d0", "beta", "D")

    def __init__(self, coeffs: Coefficients, gains: MDSCGains, limits: OutputLimits) -> None:
        super().__init__(coeffs, gains, limits)
        self.th0 = (0.0, -self._C_A, -self._B_A)
        self.reset_estimates()
        self.adapt_beta = True
        self.mass_scale: HasScale | None = None
        self.ubar = self.u_raw = self.sat = 0.0
        self.phi = gains.eps
        self._pending = self._rest = False
        self._x = (0.0, 0.0, 0.0)
        self._dt = 0.0

    def law(self, x1: float, x2: float, x3: float) -> float:
        """ubar (control.md section 4) and u = beta^ ubar (eq 41), before saturation."""
        g = self.gains
        # the layer D^ widens (control.md 4.6); on the model's x3 (adapt_beta off) the fixed eps
        self.phi = max(g.eps, self.D / g.lambda_D) if self.adapt_beta else g.eps
        s = self.S3 / self.phi
        self.sat = -1.0 if s < -1.0 else 1.0 if s > 1.0 else s
        self.ubar = (-g.k3 * self.S3 - (self.th1 * (x1 + self.origin) + self.th2 * x2 + self.th3 * x3) - self.d0
                     + self.x3d_dot - self.D * self.sat)
        self.u_raw = self.beta * self.ubar
        return self.u_raw

    def adapt(self, x1: float, x2: float, x3: float, dt: float, u: float) -> None:
        """One forward-Euler step of the adaptation laws (eq 46 with sigma-modification and
        the bias of section 4.1), u the command actually applied."""
        g = self.gains
        S3 = self.S3
        over = self.u_raw - u  # > 0 where the rig got less than the law asked, < 0 where more
        # beta^ and D^ learn only the |S3| beyond the dead zone: delta_D, the noise of a measured x3
        # (control.md 4.5), and the layer D^/lambda_D that D^ itself makes (4.6), which a ring
        # inside it cannot pump; inside it they only leak. On the model's x3 (adapt_beta off: beta^
        # holds) eq 46 as printed.
        layer = self.D / g.lambda_D
        dead = (layer if layer > g.delta_D else g.delta_D) if self.adapt_beta else 0.0
        excess = abs(S3) - dead
        # beta^ learns only while the piston moves, too (|x2| >= v_b): stuck or turning, its
        # acceleration is the friction's, and ubar S3 there reads as a weak plant (docs/control.md 4.7).
        # beta^ (projected): frozen when its change would push u further past what is applied.
        grad = self.ubar * S3 if (excess > 0.0 or not g.beta_dead_zone) and abs(x2) >= g.beta_speed else 0.0
        dbeta = -g.gamma_beta * (grad + g.eta_beta * (self.beta - self._beta0)) * dt
        lo, hi = g.beta_range
        if self.adapt_beta and over * dbeta * self.ubar <= 0.0:
            b = self.beta + dbeta
            self.beta = max(lo * self._beta0, min(hi * self._beta0, b))
        if self.mass_scale is not None:  # the cap from the identified mass (control.md 4.4)
            self.beta = min(self.beta, max(lo * self._beta0, g.beta_cap * self._beta0 / self.mass_scale.s))
        # th^, d0^ and D^ move ubar by -dth x, -dd0 and -dD sat(S3/phi); frozen if that winds up.
        (g1, g2, g3), (e1, e2, e3) = g.gamma_theta, g.eta_theta
        d1 = g1 * (x1 * S3 - e1 * (self.th1 - self.th0[0])) * dt
        d2 = g2 * (x2 * S3 - e2 * (self.th2 - self.th0[1])) * dt
        d3 = g3 * (x3 * S3 - e3 * (self.th3 - self.th0[2])) * dt
        dd0 = g.gamma_0 * (S3 - g.eta_0 * (self.d0 - g.d00)) * dt
        if (u == 0.0 and self._rest) or over * self.beta * -(d1 * x1 + d2 * x2 + d3 * x3 + dd0) <= 0.0:
            self.th1 += d1
            self.th2 += d2
            self.th3 += d3
            d0 = self.d0 + dd0
            self.d0 = -g.d0_max if d0 < -g.d0_max else g.d0_max if d0 > g.d0_max else d0
        dD = g.gamma_D * ((excess if excess > 0.0 else 0.0) - g.eta_D * self.D) * dt
        if over * self.beta * -dD * self.sat <= 0.0:
            self.D = max(0.0, min(g.D_max, self.D + dD))

    def reset(self, x1: float, x2: float, x3: float, ref: Reference, u0: float = 0.0) -> None:
        super().reset(x1, x2, x3, ref, u0)
        self._pending = False  # the last period's adaptation belongs to the run that ended

    def reset_estimates(self) -> None:
        """Return th^, d0^, beta^ and D^ to their nominal values."""
        self.th1, self.th2, self.th3 = self.th0
        self.d0 = self.gains.d00
        self.beta = self._beta0
        self.D = 0.0

    def estimates(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self.ESTIMATES}

    def update(self, t: float, dt: float, x1: float, x2: float, x3: float, ref: Reference) -> float:
        if self._pending:  # the caller did not report the applied u: the saturated one was
            self.applied(self.u)
        u = super().update(t, dt, x1, x2, x3, ref)
        self._x, self._dt, self._pending = (x1, x2, x3), dt, True
        self._rest = ref.v == 0.0
        return u

    def applied(self, u: float) -> None:
        """The command the rig got this period: adapt on it (once per update)."""
        if self._pending:
            self._pending = False
            x1, x2, x3 = self._x
            self.adapt(x1 + self.origin, x2, x3, self._dt, u)

    def signals(self) -> dict[str, float]:
        sig = super().signals()
        sig.update(self.estimates())
        sig["ubar"] = self.ubar
        return sig
