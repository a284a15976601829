"""The paper's linear model as a plant (control.md section 2), and the plant factory."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from pneuservo.config.schema import Config
from pneuservo.config.typed import build
from pneuservo.axis import AxisModel
from pneuservo.model import Coefficients
from pneuservo.plant import make_plant
from pneuservo.plant.linear import LinearPlant
from pneuservo.plant.nonlinear import NonlinearPlant
from pneuservo.plant.sensors import SensorParams

DT = 1e-3


def exact(c: Coefficients, u: float, Fw: float, t: np.ndarray) -> np.ndarray:
    """States (x1, x2, x3) from rest under constant u and Fw: exact matrix exponential."""
    F = np.array([[0, 1, 0], [0, 0, 1], [0, -c.C / c.A, -c.B / c.A]])
    g = np.array([0, 0, (c.K1 * u - c.K2 * Fw) / c.A])
    aug = np.zeros((4, 4))
    aug[:3, :3] = F
    aug[:3, 3] = g
    return np.array([expm(aug * ti)[:3, 3] for ti in t])


def simulate(plant: LinearPlant, u: float, Fw: float, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        plant.step(u, Fw)
        out.append(plant.states)
    return np.array(out)


@pytest.mark.parametrize("substeps", [1, 4])
def test_rk4_matches_the_analytic_step_response(substeps: int) -> None:
    c = AxisModel().linear()
    u = 1e5
    n = 300
    sim = simulate(LinearPlant(c, DT, substeps=substeps), u, 0.0, n)
    ref = exact(c, u, 0.0, DT * np.arange(1, n + 1))
    # RK4 with h = 1 ms on a 12.5 Hz mode: global error ~ (w h)^4, far below 1e-6 of the motion.
    err = np.abs(sim - ref).max(axis=0) / np.abs(ref).max(axis=0)
    print(f"substeps={substeps}: relative max errors x1 {err[0]:.2e} x2 {err[1]:.2e} x3 {err[2]:.2e}")
    assert err.max() < (1e-6 if substeps == 1 else 1e-8)


def test_velocity_settles_to_K1_u_over_C() -> None:
    c = AxisModel().linear()
    plant = LinearPlant(c, DT)
    u = -2e5
    simulate(plant, u, 0.0, 1000)
    x1, x2, x3 = plant.states
    assert x2 == pytest.approx(c.K1 * u / c.C, rel=1e-6)
    assert abs(x3) < 1e-6
    # The free integrator: the position keeps ramping.
    simulate(plant, u, 0.0, 100)
    assert plant.states[0] - x1 == pytest.approx(0.1 * c.K1 * u / c.C, rel=1e-5)


def test_disturbance_takes_the_K2_path() -> None:
    c = AxisModel().linear()
    Fw = 5.0
    n = 1000
    sim = simulate(LinearPlant(c, DT), 0.0, Fw, n)
    assert sim[-1, 1] == pytest.approx(-c.K2 * Fw / c.C, rel=1e-6)  # positive Fw opposes extension
    ref = exact(c, 0.0, Fw, DT * np.arange(1, n + 1))
    assert np.abs(sim - ref).max(axis=0)[0] < 1e-6 * abs(ref[-1, 0])
    # Superposition: a command worth K2 Fw / K1 cancels the force exactly.
    both = simulate(LinearPlant(c, DT), c.K2 * Fw / c.K1, Fw, 200)
    assert np.abs(both).max() < 1e-12


def test_reset_and_measure() -> None:
    plant = LinearPlant(AxisModel().linear(), DT, SensorParams(resolution=1e-5, noise=0.0))
    plant.step(1e5)
    plant.reset(0.0123432)
    assert plant.states == (0.0123432, 0.0, 0.0)
    m = plant.measure()
    assert m.x == pytest.approx(0.01234, abs=1e-12)  # 10 um resolution
    assert math.isnan(m.p1) and math.isnan(m.p2)


def test_make_plant_linear_applies_the_mismatch() -> None:
    cfg = build(Config, {"simulator": {"plant": "linear", "seed": 3,
                                       "linear": {"substeps": 2, "mismatch": {"K1": 0.6, "C": 1.5}}}})
    plant = make_plant(cfg)
    assert isinstance(plant, LinearPlant)
    model = cfg.axis.linear()
    assert plant.c.K1 == pytest.approx(0.6 * model.K1)
    assert plant.c.C == pytest.approx(1.5 * model.C)
    assert plant.c.A == model.A
    assert plant.substeps == 2 and plant.dt == cfg.loop.period
    # The seed drives the sensor noise: same seed, same readings; another seed, others.
    def readings(seed: int | None) -> list[float]:
        p = make_plant(cfg, seed)
        out = []
        for _ in range(20):
            p.step(1e5)
            out.append(p.measure().x)
        return out
    assert readings(None) == readings(3)
    assert readings(3) != readings(4)


def test_make_plant_nonlinear() -> None:
    cfg = Config()
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, period=0.002))
    plant = make_plant(cfg, seed=1)
    assert isinstance(plant, NonlinearPlant)
    assert plant.dt == 0.002
    assert plant.p is cfg.simulator.nonlinear
    assert plant.x_start == pytest.approx(cfg.simulator.nonlinear.cylinder.stroke / 2)
