"""Oustaloup's recursive approximation of s^alpha, discretised as first-order sections.

For a fractional order f in (-1, 1), over the band [omega_b, omega_h] with order N
(Oustaloup et al. 2000):

    s^f ~ K prod_{k=-N..N} (s + w'_k) / (s + w_k)
    w'_k = omega_b (omega_h/omega_b)^((k + N + 1/2 - f/2) / (2N + 1))     zeros
    w_k  = omega_b (omega_h/omega_b)^((k + N + 1/2 + f/2) / (2N + 1))     poles
    K    = omega_h^f

Each factor is discretised on its own with Tustin, its corner frequencies prewarped
(w -> (2/dt) tan(w dt/2)) so that every discrete corner sits where the analog one does. A
cascade of 2N+1 first-order sections is far better conditioned than one polynomial of
degree 2N+1. Prewarping shifts the mid-band gain a little, so K is replaced by the gain that
makes the discrete magnitude exactly omega_c^f at the band centre omega_c = sqrt(omega_b omega_h).

Orders outside (-1, 1) take an exact integer factor:

    alpha < 0        s^alpha = s^-1 * s^(1 + alpha)   (Tustin integrator, last in the cascade)
    0 <= alpha < 1   s^alpha approximated directly
    1 <= alpha < 2   s^alpha = s * s^(alpha - 1)       (backward difference, phase lag w dt/2)

Every fractional integral therefore keeps a true integrator: infinite DC gain, so no
steady-state error on a step, and one state (the integrator's output) that anti-windup
can hold or re-seat. Below omega_b it behaves as s^-1 rather than flattening out.
"""

from __future__ import annotations

import cmath
import math


def oustaloup_zpk(f: float, omega_b: float, omega_h: float, order: int) -> tuple[list[float], list[float], float]:
    """Analog zeros, poles (as positive corner frequencies [rad/s]) and gain of s^f, |f| < 1."""
    if not -1.0 < f < 1.0:
        raise ValueError(f"Oustaloup order f must be in (-1, 1), got {f}")
    if not 0.0 < omega_b < omega_h:
        raise ValueError(f"need 0 < omega_b < omega_h, got {omega_b}, {omega_h}")
    ratio = omega_h / omega_b
    m = 2 * order + 1
    zeros = [omega_b * ratio ** ((k + order + 0.5 - f / 2) / m) for k in range(-order, order + 1)]
    poles = [omega_b * ratio ** ((k + order + 0.5 + f / 2) / m) for k in range(-order, order + 1)]
    return zeros, poles, omega_h**f


class FractionalOperator:
    """A discrete s^alpha, alpha in (-2, 2), stepped once per period ``dt`` [s]."""

    def __init__(self, alpha: float, omega_b: float, omega_h: float, order: int, dt: float) -> None:
        if not -2.0 < alpha < 2.0:
            raise ValueError(f"alpha must be in (-2, 2), got {alpha}")
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if omega_h >= math.pi / dt:
            raise ValueError(f"omega_h {omega_h} rad/s must be below the Nyquist frequency {math.pi / dt:.6g} rad/s")
        if order < 1:
            raise ValueError(f"order must be >= 1, got {order}")
        self.alpha = alpha
        self.omega_b, self.omega_h, self.order, self.dt = omega_b, omega_h, order, dt
        self.n = -1 if alpha < 0 else (1 if alpha >= 1 else 0)  # the exact integer factor
        self.f = alpha - self.n
        self._sections: list[tuple[float, float, float]] = []  # (b0, b1, a1) of (b0 + b1 q)/(1 + a1 q)
        self.gain = 1.0
        if self.f != 0.0:
            c = 2.0 / dt
            zeros, poles, _ = oustaloup_zpk(self.f, omega_b, omega_h, order)
            for wz, wp in zip(zeros, poles):
                z = c * math.tan(wz * dt / 2)  # prewarped corners
                p = c * math.tan(wp * dt / 2)
                self._sections.append(((c + z) / (c + p), (z - c) / (c + p), (p - c) / (c + p)))
            wc = math.sqrt(omega_b * omega_h)
            self.gain = wc**self.f / abs(self._sections_response(wc))
        self._s = [0.0] * len(self._sections)  # transposed direct form II state, one per section
        self._yf = 0.0  # last output of the fractional part (input of the integer factor)
        self.y = 0.0  # last output

    @property
    def integrating(self) -> bool:
        """True when the operator ends in an exact integrator (alpha < 0)."""
        return self.n == -1

    def _sections_response(self, omega: float) -> complex:
        q = cmath.exp(-1j * omega * self.dt)
        h = complex(1.0)
        for b0, b1, a1 in self._sections:
            h *= (b0 + b1 * q) / (1 + a1 * q)
        return h

    def frequency_response(self, omega: float) -> complex:
        """The discrete filter's response at omega [rad/s] (z = exp(j omega dt))."""
        q = cmath.exp(-1j * omega * self.dt)
        h = self.gain * self._sections_response(omega)
        if self.n == -1:
            h *= self.dt / 2 * (1 + q) / (1 - q)
        elif self.n == 1:
            h *= (1 - q) / self.dt
        return h

    def dc_gain(self) -> float:
        """Steady-state gain of the fractional part (finite: the sections have no pole at z = 1)."""
        g = self.gain
        for b0, b1, a1 in self._sections:
            g *= (b0 + b1) / (1 + a1)
        return g

    def reset(self, x0: float = 0.0, y0: float | None = None) -> None:
        """Put every section at its steady state for the constant input x0.

        ``y0`` is the integrator's output for an integrating operator (default 0); the
        output of a non-integrating one is fixed by x0, so giving y0 there is an error.
        """
        if y0 is not None and not self.integrating:
            raise ValueError("y0 can only be set on an integrating operator (alpha < 0)")
        u = x0
        for i, (b0, b1, a1) in enumerate(self._sections):
            out = (b0 + b1) / (1 + a1) * u
            self._s[i] = b1 * u - a1 * out
            u = out
        self._yf = self.gain * u
        if self.n == -1:
            self.y = 0.0 if y0 is None else y0
        elif self.n == 1:
            self.y = 0.0
        else:
            self.y = self._yf

    def set_output(self, y: float) -> None:
        """Re-seat the integrator's output (anti-windup clamping, bumpless gain changes)."""
        if not self.integrating:
            raise ValueError("set_output needs an integrating operator (alpha < 0)")
        self.y = y

    def step(self, x: float, hold: bool = False) -> float:
        """One period with input x; ``hold`` freezes the integrator (conditional integration)."""
        s = self._s
        u = x
        i = 0
        for b0, b1, a1 in self._sections:
            out = b0 * u + s[i]
            s[i] = b1 * u - a1 * out
            u = out
            i += 1
        yf = self.gain * u
        if self.n == -1:
            if not hold:
                self.y += 0.5 * self.dt * (yf + self._yf)
        elif self.n == 1:
            self.y = (yf - self._yf) / self.dt
        else:
            self.y = yf
        self._yf = yf
        return self.y
