"""The valve at rest and on a sine, in closed loop on the nominal nonlinear plant (MDSC,
estimated states): the behaviour behind issue 10's valve floors. The figures are
`pneuservo paper`'s (floor claims); here only what must hold on every seed tried."""

from __future__ import annotations

import numpy as np

from pneuservo import batch
from pneuservo.config.loader import load
from pneuservo.sim import Scenario

SEEDS = (0, 1)


def _run(trajectory: str, duration: float, noise: float | None, overrides=()):
    scen = [Scenario(controller="mdsc", plant="nonlinear", feedback="estimated", trajectory=trajectory,
                     duration=duration, noise=noise, seed=s, overrides=tuple(overrides)) for s in SEEDS]
    return batch.run(load(), scen, record=("x_ref", "x_true", "valve"))


def _switchings(res, t0: float) -> np.ndarray:
    v = res.data["valve"][res.t >= t0]
    return (np.abs(np.diff(v, axis=0)) > 0).sum(axis=0)


def test_at_rest_after_a_step_the_valve_stays_put_and_the_error_inside_a_tenth_of_a_mm():
    res = _run("step:height=0.05,time=0.1", 3.0, 1e-5)
    rest = res.t >= 1.0
    assert _switchings(res, 1.0).max() <= 2  # over 2 s: the floor is 1 a second
    err = np.abs(res.data["x_true"][rest] - res.data["x_ref"][rest])
    assert err.max() < 1e-4


def test_without_static_friction_in_the_axis_model_the_loop_relays_through_the_valve():
    # The estimate's fictitious acceleration of a stuck piston (PressureEstimator, stiction):
    # the valve switches tens of times a second with the hold off, though the piston stays still.
    res = _run("step:height=0.05,time=0.1", 2.0, 1e-5,
               (("axis.breakaway", 0.0), ("axis.coulomb", 0.0), ("rig.valve.hold_band", 0.0)))
    assert _switchings(res, 1.0).min() > 50


def test_on_a_1_hz_sine_the_valve_switches_about_twice_a_reversal_at_most():
    res = _run("sine:amplitude=0.05,frequency=1", 2.0, None)
    assert _switchings(res, 1.0).max() <= 10
