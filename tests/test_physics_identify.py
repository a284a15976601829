"""Physical identification (pneuservo.commission.physics) on the nonlinear plant whose truth
differs from the defaults: the commissioning excitation under PID, with position and pressure
noise, recorded as the daemon records it (set pressure and commanded valve side)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pneuservo import trajectory
from pneuservo.commission import plan  # noqa: F401  (registers the 'commission' kind)
from pneuservo.commission.physics import Known, Recording, hac_ols, identify_physics
from pneuservo.config.loader import load
from pneuservo.control import make_controller
from pneuservo.control.base import Reference
from pneuservo.errors import CommandError
from pneuservo.estimator import make_estimator
from pneuservo.plant import make_plant
from pneuservo.sim import replace_path

TRUTH = {"mass": 1.5, "coulomb": 12.8, "breakaway": 19.2, "K_v": 28.0, "regulator_tau": 0.045, "load": 10.0}
PRE = 0.5  # s at rest with the regulator at 0 before the excitation (the drive disabled)


def _record(seed: int, spec: str, load_N: float = TRUTH["load"]) -> tuple[Recording, Known]:
    cfg = load(None)
    nl = cfg.simulator.nonlinear
    truth = dataclasses.replace(nl, cylinder=dataclasses.replace(nl.cylinder, mass=TRUTH["mass"]),
                                coulomb=TRUTH["coulomb"], breakaway=TRUTH["breakaway"], K_v=TRUTH["K_v"],
                                regulator_tau=TRUTH["regulator_tau"])
    cfg = replace_path(cfg, "simulator.nonlinear", truth)
    cfg = replace_path(cfg, "simulator.sensor.noise", 10e-6)
    cfg = replace_path(cfg, "simulator.sensor.pressure_noise", 1000.0)
    dt = cfg.loop.period
    plant = make_plant(cfg, seed=seed)
    plant.reset()
    x0 = plant.x_start
    traj = trajectory.parse(spec.format(start=x0))
    ctrl, est = make_controller(cfg, "pid", dt), make_estimator(cfg)
    n = int(round((getattr(traj, "duration", 1.0) + PRE) / dt))
    cols = {name: np.empty(n) for name in ("x", "p1", "p2", "p_set", "valve")}
    ref, u = Reference(), 0.0
    for k in range(n):
        t = k * dt
        traj.sample_into(max(t - PRE, 0.0), ref)
        m = plant.measure()
        y = m.x - x0
        if k == 0:
            est.reset(y, 0.0)
        x1, x2, x3 = est.update(dt, y, u, m.p1, m.p2)
        if t < PRE:
            ctrl.reset(x1, x2, x3, ref, 0.0)
            u = 0.0
        else:
            u = ctrl.update(t, dt, x1, x2, x3, ref)
        plant.step(u, load_N)
        valve = 1.0 if plant.valve.name == "A" else -1.0
        p_set = max(u, 0.0) if valve > 0 else max(-u, 0.0)
        for name, value in zip(cols, (m.x, m.p1, m.p2, p_set, valve)):
            cols[name][k] = value
    known = Known(cylinder=nl.cylinder, p_atm=nl.p_atm, p_supply=nl.p_supply, valve_b=nl.valve_b,
                  valve_r_laminar=nl.valve_r_laminar)
    return Recording(dt, **cols), known


@pytest.fixture(scope="module")
def identified():
    rec, known = _record(0, "commission:start={start},stroke=0.3,speeds=3")
    return identify_physics(rec, known)


def test_force_balance_and_regulator_within_the_floors(identified):
    est = identified.estimates
    for name in ("mass", "K_v", "coulomb"):
        assert est[name].value == pytest.approx(TRUTH[name], rel=0.10), name
    assert est["load"].value == pytest.approx(TRUTH["load"], abs=1.0)
    assert est["regulator_tau"].value == pytest.approx(TRUTH["regulator_tau"], rel=0.20)
    assert est["breakaway"].value == pytest.approx(TRUTH["breakaway"], rel=0.05)
    for name in ("p1_offset", "p2_offset"):  # the simulated sensors have no offset
        assert abs(est[name].value) < 300.0
    assert identified.checks["force"].nrmse < 0.1 and identified.checks["force"].residual_ok
    assert identified.checks["regulator"].nrmse < 0.2


def test_every_interval_holds_its_value(identified):
    for e in identified.estimates.values():
        assert e.lo <= e.value <= e.hi, e


def test_valve_conductance_is_reported_as_not_identifiable_when_the_valve_never_limits(identified):
    # At servo speeds the 5/2 valve drops tens of Pa, under the 1 kPa sensor noise.
    assert "valve_C" not in identified.estimates
    assert any(p.startswith("valve_C: not identifiable") for p in identified.problems)


def test_a_run_that_never_moves_identifies_no_force_balance():
    rec, known = _record(1, "const:value=0", load_N=0.0)
    rec = dataclasses.replace(rec, x=rec.x[:1500], p1=rec.p1[:1500], p2=rec.p2[:1500],
                              p_set=rec.p_set[:1500], valve=rec.valve[:1500])
    r = identify_physics(rec, known)
    assert "mass" not in r.estimates
    assert any(p.startswith("force balance: only") for p in r.problems)


def test_hac_covariance_widens_for_correlated_residuals():
    rng = np.random.default_rng(0)
    n = 4000
    x = np.column_stack([np.ones(n), rng.standard_normal(n)])
    e = np.convolve(rng.standard_normal(n + 30), np.ones(31) / 31, mode="valid")[:n]
    y = x @ np.array([1.0, 2.0]) + e
    _, cov_hac, _ = hac_ols(x, y, 62)
    _, cov_white, _ = hac_ols(x, y, 0)
    assert cov_hac[0, 0] > 5 * cov_white[0, 0]


def test_the_excitation_stays_inside_the_band_from_any_start():
    for start in (0.04, 0.15, 0.26):
        traj = trajectory.parse(f"commission:start={start},stroke=0.3,margin=0.03")
        xs = [start + traj.sample(t).x for t in np.arange(0.0, traj.duration, 0.002)]
        assert 0.03 - 1e-9 <= min(xs) and max(xs) <= 0.27 + 1e-9
        assert traj.sample(traj.duration + 1.0).x == pytest.approx(0.0, abs=1e-12)


def test_an_excitation_starting_outside_its_band_is_refused_in_one_line():
    with pytest.raises(CommandError, match=r"start: start 0\.01 m is outside the band \[0\.03, 0\.27\] m"):
        trajectory.parse("commission:start=0.01,stroke=0.3")
