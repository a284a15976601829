"""MDSC (control.md section 4) against DSC on the paper's disturbance and model-error
cases, its reduction to DSC, projection, saturation freeze; and the controller registry."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from pneuservo.config.schema import Config
from pneuservo.config.typed import BuildError, build
from pneuservo.control import REGISTRY, controller_class, make_controller
from pneuservo.control.base import OutputLimits, Reference
from pneuservo.control.dsc import DSC, DSCGains
from pneuservo.control.mdsc import MDSC, MDSCGains
from pneuservo.control.pid import PID
from pneuservo.plant.linear import LinearPlant
from test_control_dsc import COEFFS, DT, LIMITS, closed_loop, rms_second_half, sine, step

FW = lambda t: 5.0 + 5.0 * math.sin(5 * math.pi * t)  # noqa: E731  (N, the paper's Fig. 5)
NO_ADAPTATION = MDSCGains(k1=DSCGains().k1, k2=DSCGains().k2, k3=DSCGains().k3, gamma_theta=(0.0, 0.0, 0.0), gamma_0=0.0, gamma_beta=0.0, gamma_D=0.0)


def mdsc(gains: MDSCGains | None = None) -> MDSC:
    return MDSC(COEFFS, gains or MDSCGains(), LIMITS)


def steady_state_error(errors: list[float]) -> float:
    """Mean |x1d - x1| over the last 0.2 s (200 samples) of the run."""
    return sum(abs(e) for e in errors[-200:]) / 200


def test_step_under_force_disturbance_mdsc_error_below_0p2_dsc():
    dsc_e = steady_state_error(closed_loop(DSC(COEFFS, DSCGains(), LIMITS), step(0.05), 1.5, Fw=FW)[0])
    mdsc_e = steady_state_error(closed_loop(mdsc(), step(0.05), 1.5, Fw=FW)[0])
    assert mdsc_e <= 0.2 * dsc_e
    assert mdsc_e <= 0.1 * dsc_e  # measured 0.013 mm against 0.30 mm: 0.044


def test_5hz_sine_with_k1_40pc_low_mdsc_error_below_0p5_dsc():
    plant = COEFFS.scaled(K1=0.6)
    dsc_rms = rms_second_half(closed_loop(DSC(COEFFS, DSCGains(), LIMITS), sine(5.0), plant=plant)[0])
    mdsc_rms = rms_second_half(closed_loop(mdsc(), sine(5.0), plant=plant)[0])
    assert mdsc_rms <= 0.5 * dsc_rms
    # measured 3.34 mm against 7.43 mm: 0.45 (0.28 at k1 = k2 = 100: the braking margin of k1 = 50, mdsc.py, costs 5 Hz)
    assert mdsc_rms <= 0.47 * dsc_rms


def test_nominal_sine_tracking_is_kept():
    # measured 0.256 mm (0.140 at k1 = k2 = 100, DSC 0.153: k1 = 50 trades it for the braking margin, mdsc.py)
    assert rms_second_half(closed_loop(mdsc(), sine(1.6))[0]) < 0.28e-3
    # measured 2.49 mm (1.50 at k1 = k2 = 100; DSC 1.67): the same trade
    assert rms_second_half(closed_loop(mdsc(), sine(5.0))[0]) < 2.7e-3


def test_reduces_to_dsc_without_adaptation():
    plant = COEFFS.scaled(K1=0.7, C=1.2)
    e_d, u_d = closed_loop(DSC(COEFFS, DSCGains(), LIMITS), sine(3.0), 0.6, plant=plant, Fw=FW)
    ctrl = mdsc(NO_ADAPTATION)
    e_m, u_m = closed_loop(ctrl, sine(3.0), 0.6, plant=plant, Fw=FW)
    assert np.allclose(u_m, u_d, rtol=1e-12, atol=1e-6)
    assert ctrl.beta == COEFFS.A / COEFFS.K1 and ctrl.D == 0.0
    assert (ctrl.th1, ctrl.th2, ctrl.th3) == (0.0, -COEFFS.C / COEFFS.A, -COEFFS.B / COEFFS.A)
    assert ctrl.d0 == 0.0


def test_bumpless_enable_like_dsc():
    u0 = 4e4
    v = COEFFS.K1 * u0 / COEFFS.C
    ctrl = mdsc()
    ctrl.reset(0.01, v, 0.0, Reference(0.01, v), u0)
    assert ctrl.update(0.0, DT, 0.01, v, 0.0, Reference(0.01, v)) == pytest.approx(u0, rel=1e-9)


def test_projection_holds_under_a_hostile_run():
    g = dataclasses.replace(MDSCGains(), gamma_theta=(1e8, 1e4, 10.0), gamma_beta=1e-2, gamma_D=1e6,
                            eta_beta=0.0, eta_D=0.0)
    ctrl = mdsc(g)
    rng = np.random.default_rng(1)
    p = LinearPlant(COEFFS.scaled(K1=0.2, B=3.0), DT)  # a control gain 5x below the model's
    p.reset()
    b0 = COEFFS.A / COEFFS.K1
    lo, hi = g.beta_range[0] * b0, g.beta_range[1] * b0
    ref = sine(4.0, 0.12)
    ctrl.reset(*p.states, ref(0.0))
    hit_hi = hit_D = False
    for k in range(3000):
        x1, x2, x3 = p.states
        noisy = (x1 + 1e-4 * rng.standard_normal(), x2 + 0.05 * rng.standard_normal(),
                 x3 + 20 * rng.standard_normal())
        u = ctrl.update(k * DT, DT, *noisy, ref(k * DT))
        p.step(u, 40 * rng.standard_normal() + 20 * math.copysign(1, math.sin(3 * k * DT)))
        assert lo <= ctrl.beta <= hi and 0.0 <= ctrl.D <= g.D_max
        assert all(math.isfinite(s) for s in ctrl.signals().values())
        hit_hi |= ctrl.beta == hi
        hit_D |= ctrl.D == g.D_max
    assert hit_hi and hit_D  # the run did push both estimates onto their bounds


def test_beta_stops_winding_up_under_saturation():
    g = dataclasses.replace(MDSCGains(), k1=100.0, k2=100.0, gamma_beta=1e-3, gamma_theta=(0.0, 0.0, 0.0),
                            gamma_D=0.0, gamma_0=0.0, beta_speed=0.0)  # the freeze, not the speed gate
    ctrl = mdsc(g)
    # A blocked piston 0.2 m behind the reference: S3 = -k1 k2 0.2 m = -2000 m/s^2, ubar = k3 2000 m/s^3 > 0,
    # so beta^' = -g ubar S3 > 0 would raise the saturated u further.
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.2))
    beta0 = ctrl.beta
    for k in range(50):
        assert ctrl.update(k * DT, DT, 0.0, 0.0, 0.0, Reference(0.2)) == LIMITS.u_max
        assert ctrl.ubar == pytest.approx(g.k3 * 2000) and ctrl.S3 == pytest.approx(-2000)
    assert ctrl.beta == beta0
    # Unsaturated, the same law adapts.
    wide = MDSC(COEFFS, dataclasses.replace(g, gamma_beta=1e-7), OutputLimits(-1e9, 1e9))
    wide.reset(0.0, 0.0, 0.0, Reference(0.2))
    wide.applied(wide.update(0.0, DT, 0.0, 0.0, 0.0, Reference(0.2)))
    assert wide.beta == pytest.approx(beta0 + DT * 1e-7 * g.k3 * 2000 * 2000, rel=1e-9)


def test_adaptation_is_the_euler_step_of_the_laws():
    g = MDSCGains(gamma_theta=(3.0, 2.0, 1.0), eta_theta=(0.1, 0.2, 0.3), gamma_beta=1e-6, eta_beta=0.5,
                  gamma_D=10.0, eta_D=0.1, delta_D=0.0, gamma_0=7.0, eta_0=0.5, d00=2.0)
    ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
    ctrl.origin = 0.1  # enabled at 0.1 m: the regressor is the absolute position
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    x = (0.001, 0.02, 0.5)
    u = ctrl.update(0.0, DT, *x, Reference(0.002, 0.01))
    assert ctrl.th1 == 0.0 and ctrl.d0 == 2.0  # adapted once the applied u is known
    ctrl.applied(u)
    S3, ubar, th0 = ctrl.S3, ctrl.ubar, ctrl.th0
    assert ctrl.d0 == pytest.approx(2.0 + DT * 7.0 * S3, rel=1e-12)
    assert ctrl.th1 == pytest.approx(th0[0] + DT * 3.0 * (0.1 + x[0]) * S3, rel=1e-12)
    assert ctrl.th2 == pytest.approx(th0[1] + DT * 2.0 * x[1] * S3, rel=1e-12)
    assert ctrl.th3 == pytest.approx(th0[2] + DT * 1.0 * x[2] * S3, rel=1e-12)
    assert ctrl.beta == pytest.approx(COEFFS.A / COEFFS.K1 - DT * 1e-6 * ubar * S3, rel=1e-12)
    assert ctrl.D == pytest.approx(DT * 10.0 * abs(S3), rel=1e-12)  # delta_D = 0: eq 46 as printed


def test_D_grows_only_on_S3_beyond_its_dead_zone_and_leaks_inside_it():
    """D^' = g_D ((|S3| - delta_D)+ - eta_D D^) (docs/control.md 4.5): an S3 inside the dead zone
    (noise) only lets D^ leak; beyond it D^ grows by the excess."""
    g = MDSCGains(gamma_D=10.0, eta_D=0.1, delta_D=2.0, gamma_theta=(0.0, 0.0, 0.0), gamma_0=0.0, gamma_beta=0.0)
    ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    ctrl.D = 50.0
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 1.5, Reference(0.0)))  # S3 = x3 - x3d = 1.5 - 0
    assert ctrl.S3 == pytest.approx(1.5)
    assert ctrl.D == pytest.approx(50.0 - DT * 10.0 * 0.1 * 50.0, rel=1e-12)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    D = ctrl.D
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, -5.0, Reference(0.0)))
    assert ctrl.S3 == pytest.approx(-5.0)
    assert ctrl.D == pytest.approx(D + DT * 10.0 * ((5.0 - 2.0) - 0.1 * D), rel=1e-12)


def test_the_layer_widens_with_D_and_D_learns_only_beyond_it():
    """phi = max(eps, D^/lambda_D) (docs/control.md 4.6): inside the layer the robust term is a gain
    of at most lambda_D on S3, and D^ grows only on |S3| beyond max(delta_D, D^/lambda_D), so an S3
    that stays inside the layer D^ makes (a ring) only lets it leak."""
    g = MDSCGains(gamma_D=10.0, eta_D=0.1, delta_D=1.0, eps=2.0, lambda_D=100.0, gamma_theta=(0.0, 0.0, 0.0),
                  gamma_0=0.0, gamma_beta=0.0)
    ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    ctrl.D = 600.0  # phi = 6 m/s^2
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 3.0, Reference(0.0)))
    assert ctrl.phi == 6.0 and ctrl.sat == pytest.approx(0.5)  # D^ sat = 300 = lambda_D S3
    assert ctrl.D == pytest.approx(600.0 - DT * 10.0 * 0.1 * 600.0, rel=1e-12)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    D = ctrl.D
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 8.0, Reference(0.0)))
    assert ctrl.sat == 1.0 and ctrl.D == pytest.approx(D + DT * 10.0 * ((8.0 - D / 100.0) - 0.1 * D), rel=1e-12)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    ctrl.D = 150.0  # D^/lambda_D = 1.5 < eps: the layer is eps, the dead zone D^/lambda_D > delta_D
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 1.8, Reference(0.0)))
    assert ctrl.phi == 2.0 and ctrl.sat == pytest.approx(0.9)
    assert ctrl.D == pytest.approx(150.0 + DT * 10.0 * ((1.8 - 1.5) - 0.1 * 150.0), rel=1e-12)


def test_beta_learns_only_beyond_the_same_dead_zone_and_leaks_inside_it():
    """beta^'s gradient -ubar S3 holds the feedback's own (k3 + D^/phi) S3^2, positive under any
    noise or ring (docs/control.md 4.6): inside max(delta_D, D^/lambda_D) beta^ only leaks."""
    g = MDSCGains(gamma_beta=1e-6, eta_beta=0.5, gamma_D=0.0, delta_D=1.0, lambda_D=100.0,
                  gamma_theta=(0.0, 0.0, 0.0), gamma_0=0.0, beta_speed=0.0)
    ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
    beta0 = COEFFS.A / COEFFS.K1
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    ctrl.beta, ctrl.D = 1.2 * beta0, 300.0  # dead zone 3 m/s^2
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 2.5, Reference(0.0)))
    assert ctrl.beta == pytest.approx(1.2 * beta0 - DT * 1e-6 * 0.5 * 0.2 * beta0, rel=1e-12)
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    b = ctrl.beta
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 4.0, Reference(0.0)))
    assert ctrl.beta == pytest.approx(b - DT * 1e-6 * (ctrl.ubar * 4.0 + 0.5 * (b - beta0)), rel=1e-12)
    off = MDSC(COEFFS, dataclasses.replace(g, beta_dead_zone=False), OutputLimits(-1e9, 1e9))  # 4.4's law
    off.reset(0.0, 0.0, 0.0, Reference(0.0))
    off.beta, off.D = 1.2 * beta0, 300.0
    off.applied(off.update(0.0, DT, 0.0, 0.0, 2.5, Reference(0.0)))
    assert off.beta == pytest.approx(1.2 * beta0 - DT * 1e-6 * (off.ubar * 2.5 + 0.5 * 0.2 * beta0), rel=1e-12)


def test_beta_learns_only_while_the_piston_moves():
    """|x2| < v_b (beta_speed): stuck or turning, the piston's acceleration is the friction's, so
    ubar S3 says nothing of the gain and beta^ only leaks (docs/control.md 4.7); beyond v_b it
    learns, either way, as the dead zone lets it."""
    g = MDSCGains(gamma_beta=1e-6, eta_beta=0.5, gamma_D=0.0, delta_D=1.0, beta_speed=0.01,
                  gamma_theta=(0.0, 0.0, 0.0), gamma_0=0.0)
    beta0 = COEFFS.A / COEFFS.K1
    for x2, learns in ((0.0, False), (0.009, False), (-0.009, False), (0.011, True), (-0.05, True)):
        ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
        ctrl.reset(0.0, x2, 0.0, Reference(0.0, x2))
        ctrl.beta = 1.2 * beta0
        ctrl.applied(ctrl.update(0.0, DT, 0.0, x2, 4.0, Reference(0.0, x2)))  # |S3| = 4 beyond the dead zone
        assert abs(ctrl.S3) > 1.0
        grad = ctrl.ubar * ctrl.S3 if learns else 0.0
        assert ctrl.ubar * ctrl.S3 != 0.0
        assert ctrl.beta == pytest.approx(1.2 * beta0 - DT * 1e-6 * (grad + 0.5 * 0.2 * beta0), rel=1e-12), x2


def test_beta_holds_while_adapt_beta_is_off_and_the_rest_adapts():
    """Under an x3 that is the model's (the Kalman filter: Estimator.model_x3) beta^ holds."""
    ctrl = mdsc(MDSCGains(gamma_beta=1e-6, eta_beta=0.5, delta_D=0.0))
    ctrl.adapt_beta = False
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    u = ctrl.update(0.0, DT, 0.001, 0.02, 0.5, Reference(0.002, 0.01))
    ctrl.applied(u)
    assert ctrl.S3 != 0.0 and ctrl.beta == COEFFS.A / COEFFS.K1 and ctrl.d0 != 0.0 and ctrl.D > 0.0


def test_the_bias_integrates_past_the_valve_band_at_rest_and_freezes_on_the_move():
    """The valve's band applies u = 0 while the wish is inside it: at rest (the reference
    still) d0^ goes on integrating S3, so that the wish can leave the band (frozen, a piston
    stuck 0.235 mm off stayed there); on the move the freeze is kept. beta^ stays frozen."""
    g = MDSCGains(gamma_beta=1e-6)
    for v, adapts in ((0.0, True), (0.01, False)):
        ctrl = mdsc(g)
        ctrl.reset(0.0, 0.0, 0.0, Reference(0.0, v))
        beta0 = ctrl.beta
        for k in range(20):
            u = ctrl.update(k * DT, DT, -2e-4, 0.0, 0.0, Reference(0.0, v))
            assert u > 0.0  # the law wishes to extend
            ctrl.applied(0.0)  # the valve, on the retract side, holds 0 gauge
        assert (ctrl.d0 < 0.0) is adapts and ctrl.beta == beta0


class _Scale:
    def __init__(self, s: float) -> None:
        self.s = s


def test_beta_is_capped_at_the_gain_the_identified_mass_gives():
    """Where the estimate measures the mass (s = m_model / m_true) beta^ stays at or below
    beta_cap (A/K1) / s: a lighter rig (s = 2) caps it at 0.75 A/K1, a heavier one (s = 0.5) at
    3 A/K1, inside the projection; without a scale the same run takes it to 3.4 A/K1."""
    beta0 = COEFFS.A / COEFFS.K1
    for s, cap in ((2.0, 0.75), (0.5, 3.0), (None, None)):
        ctrl = mdsc(MDSCGains(gamma_beta=1e-3, beta_cap=1.5, beta_speed=0.0))  # x2 = 0: the cap, not the gate
        ctrl.mass_scale = None if s is None else _Scale(s)
        ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
        peak = 0.0
        for k in range(200):  # S3 against ubar: the gradient climbs (a relay's phase)
            u = ctrl.update(k * DT, DT, 0.0, 0.0, 50.0 * (-1) ** k, Reference(0.0))
            ctrl.applied(u)
            peak = max(peak, ctrl.beta)
        if cap is None:
            assert peak > 3.2 * beta0
        else:
            assert peak == pytest.approx(cap * beta0, rel=1e-9)


def test_signals_expose_the_estimates():
    ctrl = mdsc()
    closed_loop(ctrl, step(0.05), 0.3, Fw=FW)
    sig = ctrl.signals()
    for name in ("S1", "S2", "S3", "x2d", "x3d", "th1", "th2", "th3", "d0", "beta", "D", "ubar"):
        assert math.isfinite(sig[name])
    assert sig["d0"] < 0  # it learnt the load: x3' = ... + d0 with d0 = -K2 Fw / A < 0
    assert sig["D"] > 0
    ctrl.reset(0.05, 0.0, 0.0, Reference(0.05))
    assert ctrl.d0 == sig["d0"]  # a re-enable keeps what was learnt
    ctrl.reset_estimates()
    assert (ctrl.th1, ctrl.d0, ctrl.beta, ctrl.D) == (0.0, 0.0, COEFFS.A / COEFFS.K1, 0.0)


def test_gains_check_refuses_a_bad_beta_range():
    with pytest.raises(BuildError, match="beta_range"):
        build(MDSCGains, {"beta_range": [2.0, 4.0]})
    with pytest.raises(BuildError, match="gamma_theta"):
        build(MDSCGains, {"gamma_theta": [1.0, -1.0, 0.0]})


# --- the registry ---------------------------------------------------------------------------

def test_make_controller_builds_each_kind_from_the_config():
    cfg = Config()
    assert isinstance(make_controller(cfg), MDSC)  # the default kind
    assert isinstance(make_controller(cfg, "dsc"), DSC) and not isinstance(make_controller(cfg, "dsc"), MDSC)
    pid = make_controller(cfg, "pid")
    assert isinstance(pid, PID) and pid.gains == cfg.controller.pid and pid.limits == cfg.controller.limits
    ctrl = make_controller(cfg, "mdsc")
    assert ctrl.beta == pytest.approx(cfg.axis.linear().A / cfg.axis.linear().K1)
    with pytest.raises(ValueError, match="unknown controller kind 'lqr'"):
        make_controller(cfg, "lqr")


def test_registry_imports_a_law_only_when_chosen():
    code = ("import sys, pneuservo.control as c; "
            "print('pneuservo.control.ffopid' in sys.modules, 'pneuservo.control.mdsc' in sys.modules); "
            "c.controller_class('mdsc'); print('pneuservo.control.mdsc' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False", "True"]
    assert set(REGISTRY) == {"pid", "dsc", "mdsc", "ffopid"}
    assert controller_class("dsc") is DSC


def test_on_the_models_x3_D_adapts_as_eq_46_prints_it():
    """adapt_beta off (the position-only estimate, whose x3 is the model's): no dead zone, and the
    fixed layer eps whatever D^ (docs/control.md 4.6)."""
    g = MDSCGains(gamma_D=10.0, eta_D=0.1, delta_D=2.0, gamma_theta=(0.0, 0.0, 0.0), gamma_0=0.0, gamma_beta=0.0)
    ctrl = MDSC(COEFFS, g, OutputLimits(-1e9, 1e9))
    ctrl.adapt_beta = False
    ctrl.reset(0.0, 0.0, 0.0, Reference(0.0))
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 1.5, Reference(0.0)))
    assert ctrl.S3 == pytest.approx(1.5) and ctrl.D == pytest.approx(DT * 10.0 * 1.5, rel=1e-12)
    ctrl.D = 1000.0  # D^/lambda_D = 6.7 > eps: a measured x3's layer would be 6.7 m/s^2 wide
    ctrl.applied(ctrl.update(0.0, DT, 0.0, 0.0, 1.0, Reference(0.0)))
    assert ctrl.phi == g.eps and ctrl.sat == pytest.approx(1.0 / g.eps)
