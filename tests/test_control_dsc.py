"""DSC (control.md section 3): the law by hand, bumpless enable, saturation, and the
paper's sine-tracking figures on the linear plant with ideal state feedback.

closed_loop() and the references here are also used by the PID and MDSC tests.
"""

from __future__ import annotations

import copy
import math
from typing import Callable

import pytest

from pneuservo import config, metrics, sim
from pneuservo.control.base import Controller, OutputLimits, Reference
from pneuservo.control.dsc import DSC, DSCGains, filter_step
from pneuservo.axis import AxisModel
from pneuservo.model import Coefficients
from pneuservo.plant.linear import LinearPlant

COEFFS = AxisModel().linear()
DT = 1e-3
LIMITS = OutputLimits()


def sine(f: float, amp: float = 0.1) -> Callable[[float], Reference]:
    w = 2 * math.pi * f
    return lambda t: Reference(amp * math.sin(w * t), amp * w * math.cos(w * t),
                               -amp * w * w * math.sin(w * t), -amp * w**3 * math.cos(w * t))


def step(h: float = 0.05) -> Callable[[float], Reference]:
    return lambda t: Reference(h)


def closed_loop(ctrl: Controller, ref: Callable[[float], Reference], T: float = 1.0,
                plant: Coefficients = COEFFS, Fw: Callable[[float], float] = lambda t: 0.0
                ) -> tuple[list[float], list[float]]:
    """Linear plant, ideal state feedback, 1 kHz: returns the errors x1d - x1 and the u."""
    p = LinearPlant(plant, DT)
    p.reset()
    ctrl.reset(*p.states, ref(0.0), 0.0)
    errors, us = [], []
    for k in range(int(round(T / DT))):
        t = k * DT
        r = ref(t)
        x1, x2, x3 = p.states
        u = ctrl.update(t, DT, x1, x2, x3, r)
        errors.append(r.x - x1)
        us.append(u)
        p.step(u, Fw(t))
    return errors, us


def rms_second_half(errors: list[float]) -> float:
    half = errors[len(errors) // 2:]
    return math.sqrt(sum(e * e for e in half) / len(half))


def dsc() -> DSC:
    return DSC(COEFFS, DSCGains(), LIMITS)


# --- the paper's figures (Fig. 3) ----------------------------------------------------------

def test_sine_1p6hz_rms_error_below_1mm():
    errors, us = closed_loop(dsc(), sine(1.6))
    assert rms_second_half(errors) <= 1e-3
    assert rms_second_half(errors) < 0.3e-3  # measured 0.153 mm (0.016 mm with the former lead)
    assert all(math.isfinite(u) for u in us)


def test_sine_5hz_rms_error_below_3mm():
    errors, _ = closed_loop(dsc(), sine(5.0))
    assert rms_second_half(errors) <= 3e-3
    assert rms_second_half(errors) < 2.5e-3  # measured 1.67 mm (0.45 mm with the former lead)


# --- the law ------------------------------------------------------------------------------

def test_filter_derivative_is_the_rate_its_state_moves_at():
    """Forward Euler: the derivative fed forward at k is (xf[k+1] - xf[k]) / dt (control.md section 3)."""
    xf, tau, a = 0.0, 0.002, 1.0
    for k in range(1, 6):
        nxt, xf_dot = filter_step(xf, a, a, tau, DT)
        after, _ = filter_step(nxt, a, a, tau, DT)
        assert nxt == pytest.approx(1 - (1 - DT / tau) ** k, rel=1e-12)
        assert xf_dot == pytest.approx((after - nxt) / DT, rel=1e-12)
        xf = nxt


def test_lead_option_is_the_exact_update_with_the_instantaneous_slope():
    xf, tau = 0.0, 0.002
    for k in range(1, 6):
        xf, xf_dot = filter_step(xf, 1.0, 1.0, tau, DT, lead=True)
        assert xf == pytest.approx(1 - math.exp(-k * DT / tau), rel=1e-12)
        assert xf_dot == pytest.approx((1.0 - xf) / tau, rel=1e-12)
    # The slope leads the state's real rate over the period by (dt/tau)/(1 - e^(-dt/tau)).
    nxt, _ = filter_step(xf, 1.0, 1.0, tau, DT, lead=True)
    assert xf_dot / ((nxt - xf) / DT) == pytest.approx((DT / tau) / -math.expm1(-DT / tau), rel=1e-9)


def test_the_discrete_law_converges_to_the_continuous_one():
    """At 1 kHz the plain law's RMS is within 30 % of the same law at 20 kHz; the lead's is not."""
    cfg = config.load("configs/paper.yaml")

    def rms(dt, lead):
        c = sim.replace_path(sim.replace_path(cfg, "loop.period", dt), "controller.dsc.lead", lead)
        d = sim.run(c, sim.Scenario(controller="dsc", plant="linear", feedback="ideal",
                                    trajectory="sine:amplitude=0.1,frequency=1.6", duration=1.0)).data
        return metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"]).rms_error

    fine = rms(5e-5, False)
    assert 0.7 <= rms(1e-3, False) / fine <= 1.3
    assert rms(1e-3, True) / fine < 0.7


def test_one_step_matches_eq_27_by_hand():
    g = DSCGains(k1=80.0, k2=120.0, k3=90.0, tau2=0.003, tau3=0.004)
    c = COEFFS
    ctrl = DSC(c, g, OutputLimits(-1e9, 1e9))
    r0, r1 = Reference(0.010, 0.20, 1.0, 3.0), Reference(0.0102, 0.21, 1.1, 3.0)
    x0, x1 = (0.008, 0.15, 0.5), (0.0082, 0.155, 0.7)
    ctrl.reset(*x0, r0)
    # Filters start at their input: x2d(0) = a2(0), x3d(0) = a3(0) with x2d'(0) = 0.
    a2_0 = -g.k1 * (x0[0] - r0.x) + r0.v
    a3_0 = -g.k2 * (x0[1] - a2_0)
    u = ctrl.update(0.0, DT, *x1, r1)
    # One period later the filters still sit at those inputs (held over dt).
    a2 = -g.k1 * (x1[0] - r1.x) + r1.v                 # eq 22
    x2d_dot = (a2 - a2_0) / g.tau2                       # eq 23
    S2 = x1[1] - a2_0                                    # eq 24
    a3 = -g.k2 * S2 + x2d_dot                            # eq 25
    x3d_dot = (a3 - a3_0) / g.tau3                       # eq 26
    S3 = x1[2] - a3_0
    u_hand = c.A / c.K1 * (-g.k3 * S3 + c.C / c.A * x1[1] + c.B / c.A * x1[2] + x3d_dot)  # eq 27
    assert u == pytest.approx(u_hand, rel=1e-12)
    sig = ctrl.signals()
    assert sig["S1"] == pytest.approx(x1[0] - r1.x, abs=1e-15)
    assert sig["S2"] == pytest.approx(S2) and sig["S3"] == pytest.approx(S3)
    # The next sample advances x2d by dt times the derivative fed forward now (forward Euler).
    ctrl.update(DT, DT, *x1, r1)
    assert ctrl.x2d == pytest.approx(a2_0 + DT * x2d_dot, rel=1e-12)


def test_bumpless_enable_at_a_steady_velocity():
    u0 = 5e4
    v = COEFFS.K1 * u0 / COEFFS.C  # the steady velocity under a constant u0 (free integrator)
    ctrl = dsc()
    ref = lambda t: Reference(0.02 + v * t, v)  # noqa: E731
    p = LinearPlant(COEFFS, DT)
    p.x = [0.02, v, 0.0]
    ctrl.reset(*p.states, ref(0.0), u0)
    us = []
    for k in range(200):
        us.append(ctrl.update(k * DT, DT, *p.states, ref(k * DT)))
        p.step(us[-1])
    assert us[0] == pytest.approx(u0, rel=1e-12)
    assert max(abs(u - u0) for u in us) < 1e-6 * u0


def test_enable_from_rest_outputs_zero():
    ctrl = dsc()
    ctrl.reset(0.03, 0.0, 0.0, Reference(0.03), 0.0)
    assert ctrl.update(0.0, DT, 0.03, 0.0, 0.0, Reference(0.03)) == 0.0


def test_output_saturates_at_the_limits():
    limits = OutputLimits(-2e5, 3e5)
    ctrl = DSC(COEFFS, DSCGains(), limits)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    assert ctrl.update(0.0, DT, 0.0, 0.0, 0.0, Reference(0.1)) == 3e5
    assert ctrl.law(0.0, 0.0, 0.0) > 3e5
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    assert ctrl.update(0.0, DT, 0.0, 0.0, 0.0, Reference(-0.1)) == -2e5


def test_set_gains_keeps_the_filter_states():
    ctrl = dsc()
    closed_loop(ctrl, sine(1.6), T=0.5)
    before = (ctrl.x2d, ctrl.x3d, ctrl.a2, ctrl.a3)
    twin, same = copy.deepcopy(ctrl), copy.deepcopy(ctrl)
    ctrl.set_gains(DSCGains(k1=120.0, k2=110.0, k3=130.0))
    same.set_gains(DSCGains())
    assert ctrl.gains.k1 == 120.0
    assert (ctrl.x2d, ctrl.x3d, ctrl.a2, ctrl.a3) == before
    r = sine(1.6)(0.5)
    state = (r.x + 2e-5, r.v, r.a)  # near the reference, as while tracking
    u_twin = twin.update(0.5, DT, *state, r)
    # Re-applying the gains changes nothing (a filter restart here would move u by ~7 kPa).
    assert same.update(0.5, DT, *state, r) == u_twin
    # New gains move u only by the gain change times the small surfaces.
    assert abs(ctrl.update(0.5, DT, *state, r) - u_twin) < 5e3


def test_long_run_stays_finite_and_tracks():
    errors, us = closed_loop(dsc(), sine(2.0, 0.08), T=3.0, Fw=lambda t: 3.0 * math.sin(7 * t))
    assert all(math.isfinite(u) and LIMITS.u_min <= u <= LIMITS.u_max for u in us)
    assert max(abs(e) for e in errors[1000:]) < 2e-3
