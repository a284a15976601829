"""PID, the paper's baseline: bumpless enable and gain change, anti-windup, no derivative
kick, and the 5 Hz sine against DSC on the linear plant (ideal feedback, 1 kHz)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from pneuservo.control.base import OutputLimits, Reference
from pneuservo.control.dsc import DSC, DSCGains
from pneuservo.control.pid import PID, PIDGains
from test_control_dsc import COEFFS, DT, LIMITS, closed_loop, rms_second_half, sine


def pid(**changes: float) -> PID:
    return PID(dataclasses.replace(PIDGains(), **changes), LIMITS)


def test_5hz_sine_pid_error_is_at_least_5x_dsc():
    pid_rms = rms_second_half(closed_loop(pid(), sine(5.0))[0])
    dsc_rms = rms_second_half(closed_loop(DSC(COEFFS, DSCGains(), LIMITS), sine(5.0))[0])
    assert pid_rms >= 5 * dsc_rms  # measured 16.3 mm against 0.45 mm: 36x
    # A baseline, not a straw man: the same search without feedforward does worse.
    assert rms_second_half(closed_loop(pid(kff_v=0.0), sine(5.0))[0]) > pid_rms


def test_1p6hz_sine_pid_tracks_roughly():
    rms = rms_second_half(closed_loop(pid(), sine(1.6))[0])
    assert 1e-3 < rms < 5e-3  # measured 3.2 mm: tracks, roughly (Fig. 3)


def test_default_gains_are_stable_on_a_step():
    errors, us = closed_loop(pid(), lambda t: Reference(0.05), T=1.5)
    assert abs(errors[-1]) < 1e-4
    assert -min(errors) < 0.1 * 0.05  # overshoot under 10 %
    assert all(math.isfinite(u) for u in us)


def test_bumpless_enable_first_output_is_u0():
    ctrl = pid()
    ref = Reference(0.03, 0.2)
    ctrl.reset(0.02, 0.1, 0.0, ref, u0=1.5e5)
    g = ctrl.gains
    assert ctrl.signals()["I"] == pytest.approx(1.5e5 - (g.kp * 0.01 + g.kd * 0.2 + g.kff_v * 0.2), rel=1e-9)
    assert ctrl.update(0.0, DT, 0.02, 0.1, 0.0, ref) == pytest.approx(1.5e5, rel=1e-12)


def test_set_gains_is_bumpless_in_closed_loop():
    ctrl = pid()
    _, us = closed_loop(ctrl, sine(1.6), T=0.5)
    steps = [abs(b - a) for a, b in zip(us[-50:], us[-49:])]
    e = ctrl.e
    ctrl.set_gains(dataclasses.replace(ctrl.gains, kp=2 * ctrl.gains.kp, kd=0.5 * ctrl.gains.kd))
    r = sine(1.6)(0.5)
    u = ctrl.update(0.5, DT, r.x - e, 0.0, 0.0, r)
    # Without the integral shift this step would jump by kp e (~5 kPa here).
    assert abs(ctrl.gains.kp / 2 * e) > 3 * max(steps)
    assert abs(u - us[-1]) < 2 * max(steps)


def test_conditional_integration_stops_windup():
    limits = OutputLimits(-1e5, 1e5)
    ctrl = PID(PIDGains(kp=1e6, ki=1e7, kd=0.0, kff_v=0.0), limits)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    # A blocked piston: 0.2 m of error for 2 s, the output pinned at u_max.
    for k in range(2000):
        assert ctrl.update(k * DT, DT, 0.0, 0.0, 0.0, Reference(0.2)) == 1e5
    assert ctrl.I == 0.0
    # The error reverses: u leaves saturation at once, with kp e alone. A wound-up
    # integrator (even one clamped to the limits) would still give +9e4 Pa here.
    u = ctrl.update(2.0, DT, 0.0, 0.0, 0.0, Reference(-0.01))
    assert u == pytest.approx(-1e4, rel=1e-9)
    assert ctrl.I == pytest.approx(1e7 * -0.01 * DT, rel=1e-9)


def test_limits_setter_reclamps_the_integral():
    ctrl = PID(PIDGains(kp=0.0, ki=1e7, kd=0.0, kff_v=0.0), OutputLimits(-6e5, 6e5))
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0), u0=5e5)
    ctrl.set_limits(OutputLimits(-2e5, 2e5))
    assert ctrl.I == 2e5
    assert ctrl.update(0.0, DT, 0.0, 0.0, 0.0, Reference(0.0)) == 2e5


def test_no_derivative_kick_on_a_reference_step():
    ctrl = pid()
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    u0 = ctrl.update(0.0, DT, 0.0, 0.0, 0.0, Reference(0.0))
    u1 = ctrl.update(DT, DT, 0.0, 0.0, 0.0, Reference(0.01))
    g = ctrl.gains
    # Only the proportional term sees the step (the integral acts from the next sample).
    assert u1 - u0 == pytest.approx(g.kp * 0.01, rel=1e-9)


def test_derivative_filter_follows_a_ramp():
    ctrl = pid()
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    for k in range(1, 200):
        ctrl.update(k * DT, DT, 0.3 * k * DT, 0.0, 0.0, Reference(0.0))
    assert ctrl.x1_dot == pytest.approx(0.3, rel=1e-6)  # 40 filter time constants
