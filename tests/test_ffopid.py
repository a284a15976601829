"""The Oustaloup operator against the ideal s^alpha, and the fuzzy FOPID on the Fig. 7 scenarios."""

from __future__ import annotations

import cmath
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import pneuservo.control.ffopid as ffopid_module
from pneuservo.config.typed import BuildError, build
from pneuservo.control.base import OutputLimits, Reference
from pneuservo.control.ffopid import FFOPID, KD_RULES, KI_RULES, KP_RULES, LEVELS, FFOPIDGains, fuzzy_factor, rule_table
from pneuservo.control.oustaloup import FractionalOperator, oustaloup_zpk
from pneuservo.axis import AxisModel
from pneuservo.plant.linear import LinearPlant
from pneuservo.plant.sensors import SensorParams
from pneuservo.trajectory import parse

DT = 1e-3
ALPHAS = [-1.5, -0.9, -0.5, -0.2, 0.3, 0.5, 0.9, 1.3, 1.7]


# --- Oustaloup ------------------------------------------------------------------------

@pytest.mark.parametrize("alpha", ALPHAS)
def test_mid_band_slope_and_phase_match_ideal(alpha: float) -> None:
    op = FractionalOperator(alpha, 0.1, 1000.0, 5, DT)
    h3, h30 = op.frequency_response(3.0), op.frequency_response(30.0)
    slope = 20 * math.log10(abs(h30) / abs(h3))  # dB over one decade
    assert slope == pytest.approx(20 * alpha, abs=0.2)
    for w in (3.0, 10.0, 30.0):
        h = op.frequency_response(w)
        assert math.degrees(cmath.phase(h)) == pytest.approx(90 * alpha, abs=2.5)
        assert abs(h) == pytest.approx(w**alpha, rel=0.02)


def test_zpk_follows_the_formulas() -> None:
    zeros, poles, K = oustaloup_zpk(0.5, 0.1, 1000.0, 2)
    ratio = 1e4
    assert zeros[0] == pytest.approx(0.1 * ratio ** ((0.5 - 0.25) / 5))
    assert poles[-1] == pytest.approx(0.1 * ratio ** ((4.5 + 0.25) / 5))
    assert K == pytest.approx(1000.0**0.5)
    # Zeros and poles interleave: each section is a lead (f > 0) inside the band.
    assert all(z < p for z, p in zip(zeros, poles)) and all(p < z for p, z in zip(poles, zeros[1:]))


@pytest.mark.parametrize("alpha", [-0.5, 0.5, 1.5])
def test_step_matches_frequency_response(alpha: float) -> None:
    w = 10.0
    op = FractionalOperator(alpha, 1.0, 1000.0, 4, DT)
    op.reset()
    n = 8000
    t = np.arange(n) * DT
    y = np.array([op.step(math.sin(w * tk)) for tk in t])
    tail = slice(n - 2000, n)
    # Fit y = a sin + b cos + c + d t: the integrating case carries a constant of integration.
    basis = np.column_stack([np.sin(w * t[tail]), np.cos(w * t[tail]), np.ones(2000), t[tail]])
    a, b, _, _ = np.linalg.lstsq(basis, y[tail], rcond=None)[0]
    measured = complex(a, b)  # sin(wt + phi) = cos(phi) sin + sin(phi) cos
    expected = op.frequency_response(w)
    assert abs(measured - expected) < 0.01 * abs(expected)


def test_reset_is_a_steady_state() -> None:
    op = FractionalOperator(0.7, 0.1, 1000.0, 5, DT)
    op.reset(0.3)
    y0 = op.y
    assert y0 == pytest.approx(0.3 * op.dc_gain())
    assert all(op.step(0.3) == pytest.approx(y0, rel=1e-9) for _ in range(200))
    integ = FractionalOperator(-0.8, 0.1, 1000.0, 5, DT)
    integ.reset(0.0, y0=2.0)
    assert all(integ.step(0.0) == 2.0 for _ in range(50))
    integ.step(1.0, hold=True)
    assert integ.y == 2.0
    assert integ.step(1.0) > 2.0  # the fractional part already saw the first 1.0
    with pytest.raises(ValueError):
        op.reset(0.0, y0=1.0)


@pytest.mark.parametrize("kwargs", [dict(alpha=2.0), dict(alpha=0.5, omega_h=4000.0), dict(alpha=0.5, order=0)])
def test_operator_refuses_bad_arguments(kwargs) -> None:
    args = dict(alpha=0.5, omega_b=0.1, omega_h=1000.0, order=5, dt=DT) | kwargs
    with pytest.raises(ValueError):
        FractionalOperator(**args)


# --- fuzzy scheduling -----------------------------------------------------------------

def test_rule_tables_are_the_documented_ones() -> None:
    doc = ffopid_module.__doc__
    for rows in (KP_RULES, KI_RULES, KD_RULES):
        for row in rows:
            assert " ".join(row.split()) in " ".join(doc.split())


@pytest.mark.parametrize("rows", [KP_RULES, KI_RULES, KD_RULES])
def test_fuzzy_factor_interpolates_the_table(rows) -> None:
    table = rule_table(rows)
    grid = [-1, -2 / 3, -1 / 3, 0, 1 / 3, 2 / 3, 1]
    for i, E in enumerate(grid):
        for j, dE in enumerate(grid):
            assert fuzzy_factor(table, E, dE) == pytest.approx(LEVELS[rows[i].split()[j]])
    assert fuzzy_factor(table, 7.0, -9.0) == fuzzy_factor(table, 1.0, -1.0)  # inputs clip


@given(E=st.floats(-2, 2), dE=st.floats(-2, 2))
def test_fuzzy_factor_bounded_and_symmetric(E: float, dE: float) -> None:
    for rows in (KP_RULES, KI_RULES, KD_RULES):
        table = rule_table(rows)
        f = fuzzy_factor(table, E, dE)
        assert min(table) - 1e-12 <= f <= max(table) + 1e-12
        assert f == pytest.approx(fuzzy_factor(table, -E, -dE), abs=1e-12)


def test_gains_config_refusal_names_the_key() -> None:
    with pytest.raises(BuildError, match="omega_h"):
        build(FFOPIDGains, {"omega_b": 10.0, "omega_h": 5.0})


# --- closed loop on the default linear model ------------------------------------------

def run(spec: str, gains: FFOPIDGains | None = None, T: float = 1.0, sensor: SensorParams | None = None):
    """RMS tracking error [m] and the command history of FFOPID on the default linear plant."""
    plant = LinearPlant(AxisModel().linear(), DT, sensor=sensor)
    plant.reset(0.0)
    ctrl = FFOPID(gains or FFOPIDGains(), OutputLimits(), DT)
    traj = parse(spec)
    ref = Reference()
    ctrl.reset(0.0, 0.0, 0.0, traj.sample_into(0.0, ref))
    n = int(round(T / DT))
    us, es, Is = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        traj.sample_into(k * DT, ref)
        x1 = plant.measure().x if sensor is not None else plant.states[0]
        us[k] = ctrl.update(k * DT, DT, x1, 0.0, 0.0, ref)
        Is[k] = ctrl.I
        plant.step(us[k])
        es[k] = traj.sample_into((k + 1) * DT, ref).x - plant.states[0]
    return float(np.sqrt(np.mean(es**2))), us, es, Is


def test_tracks_the_ramp() -> None:
    rms, us, _, _ = run("ramp:slope=0.1")
    assert rms < 0.07e-3  # measured 0.047 mm (DSC, true states, k = 100: 0.089 mm)


def test_tracks_the_2hz_sine_and_fuzzy_helps() -> None:
    rms, us, _, _ = run("sine:amplitude=0.1,frequency=2")
    assert rms < 1.4e-3  # measured 1.12 mm (DSC, true states, k = 100: 1.14 mm)
    fixed, _, _, _ = run("sine:amplitude=0.1,frequency=2", FFOPIDGains(fuzzy=False))
    assert rms < 0.9 * fixed  # the fixed-gain FOPID: 1.34 mm


def test_saturates_without_winding_up() -> None:
    limits = OutputLimits()
    rms, us, es, Is = run("step:height=0.1,time=0.05", T=3.0)
    assert np.all(np.isfinite(us))
    assert us.max() == limits.u_max and us.min() >= limits.u_min
    assert np.all((Is >= limits.u_min) & (Is <= limits.u_max))
    tail = es[-1000:]
    assert np.max(np.abs(tail)) < 0.1e-3  # settled, no limit cycle


def test_no_nan_and_tracks_with_sensor_noise() -> None:
    rms, us, _, _ = run("sine:amplitude=0.1,frequency=2", sensor=SensorParams())
    assert np.all(np.isfinite(us)) and np.all(np.abs(us) <= 6e5)
    assert rms < 1.5e-3


def _plant_at_mid_run(T: float = 0.5):
    plant = LinearPlant(AxisModel().linear(), DT)
    plant.reset(0.0)
    traj = parse("sine:amplitude=0.1,frequency=2")
    ctrl = FFOPID(FFOPIDGains(), OutputLimits(), DT)
    ref = Reference()
    ctrl.reset(0.0, 0.0, 0.0, traj.sample_into(0.0, ref))
    us = []
    for k in range(int(round(T / DT))):
        us.append(ctrl.update(k * DT, DT, *plant.states, traj.sample_into(k * DT, ref)))
        plant.step(us[-1])
    return plant, traj, ctrl, us


def test_reset_is_bumpless() -> None:
    plant, traj, ctrl, us = _plant_at_mid_run()
    typical = np.max(np.abs(np.diff(us[300:])))
    t = len(us) * DT
    ref = traj.sample(t)
    fresh = FFOPID(FFOPIDGains(), OutputLimits(), DT)
    fresh.reset(*plant.states, ref, u0=us[-1])
    u_fresh = fresh.update(t, DT, *plant.states, ref)
    assert abs(u_fresh - us[-1]) < 0.2 * typical
    # From rest, holding a pressure: the first output is that pressure.
    still = FFOPID(FFOPIDGains(), OutputLimits(), DT)
    still.reset(0.01, 0.0, 0.0, Reference(x=0.01), u0=2e4)
    assert still.update(0.0, DT, 0.01, 0.0, 0.0, Reference(x=0.01)) == pytest.approx(2e4, rel=1e-6)


def test_set_gains_is_bumpless() -> None:
    plant, traj, ctrl, us = _plant_at_mid_run()
    typical = np.max(np.abs(np.diff(us[300:])))
    before = ctrl.P + ctrl.I + ctrl.D
    ctrl.set_gains(dataclasses.replace(ctrl.gains, kp=4e7, kd=2e4, mu=1.6, order=4))
    assert ctrl.P + ctrl.I + ctrl.D == pytest.approx(before, rel=1e-9)
    t = len(us) * DT
    u = ctrl.update(t, DT, *plant.states, traj.sample(t))
    assert abs(u - us[-1]) < 3 * typical
