"""The batch engine against the scalar closed loop, column by column.

The plant, controller and estimator equations are written twice (plain floats for the 1 kHz
loop, arrays for the batch mode); these tests are what keeps the two from drifting apart.
Each case runs N = 3 columns with different parameters, trajectories and noise seeds, and
the scalar pneuservo.sim.run on each column's own config.

Tolerances. The batch code keeps the scalar order of operations, so the linear loops agree
to the last bit (asserted to 1e-9 relative, the brief's bound). On the nonlinear plant the
only difference left is numpy's exp and tanh against the math module's (an ulp apart, in
the friction and the pressure estimator), which measures about 1e-15 m on these runs. The
bound is 1e-9 m: ulp-level noise passes, while any branch taken differently (stiction
released one substep early, a valve switched one period late, an end stop) moves the
piston by h v, micrometres, and fails.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pneuservo import batch, metrics
from pneuservo.config.schema import Config
from pneuservo.batch import estimators
from pneuservo.errors import ConfigError
from pneuservo.estimator import KalmanEstimator, KalmanParams, PressureEstimator, PressureParams
from pneuservo.plant.sensors import SensorParams
from pneuservo.sim import Scenario, replace_path, run

SIGNALS = ("x_ref", "x", "x_true", "u", "v", "a", "x1_fb", "x2_fb", "x3_fb", "Fw", "p1", "p2", "e")


def scalar_runs(cfg: Config, scenarios: list[Scenario], params: dict[str, np.ndarray]):
    out = []
    for i, sc in enumerate(scenarios):
        c = cfg
        for path, values in params.items():
            c = replace_path(c, path, values[i].item() if isinstance(values[i], np.generic) else values[i])
        out.append(run(c, sc))
    return out


def compare(cfg: Config, scenarios: list[Scenario], params: dict[str, np.ndarray], *, rtol: float = 0.0,
            atol_x: float = 0.0):
    """Batch and scalar runs of the same columns; returns both after asserting they agree."""
    res = batch.run(cfg, scenarios, params, record=SIGNALS)
    runs = scalar_runs(cfg, scenarios, params)
    for i, r in enumerate(runs):
        np.testing.assert_array_equal(res.t, r["t"])
        for name in SIGNALS:
            b, s = res[name][:, i], r[name]
            if name in ("x", "x_true", "x_ref", "e", "x1_fb"):
                np.testing.assert_allclose(b, s, rtol=rtol, atol=atol_x, err_msg=f"column {i}: {name}")
            else:  # u, pressures, velocities: relative to the signal's own scale
                scale = float(np.max(np.abs(s), initial=1e-300, where=np.isfinite(s)))
                np.testing.assert_allclose(b, s, rtol=rtol, atol=max(rtol, atol_x) * scale,
                                           err_msg=f"column {i}: {name}", equal_nan=True)
    return res, runs


def assert_same_metrics(got: metrics.Metrics, ref: metrics.Metrics) -> None:
    for f in dataclasses.fields(ref):
        a, b = getattr(got, f.name), getattr(ref, f.name)
        if b is None:
            assert a is None, f.name
        else:
            assert a == pytest.approx(b, rel=1e-12, abs=1e-300, nan_ok=True), f.name


def test_linear_dsc_ideal_three_parameter_sets():
    cfg = Config()
    params = {"simulator.linear.mismatch.K1": np.array([0.6, 1.0, 1.3]),
              "controller.dsc.k1": np.array([60.0, 100.0, 140.0]),
              "controller.limits.u_max": np.array([6e5, 2e5, 6e5])}
    scen = [Scenario("dsc", "linear", "ideal", "step:height=0.05,time=0", duration=0.4),
            Scenario("dsc", "linear", "ideal", "sine:amplitude=0.1,frequency=5", duration=0.4),
            Scenario("dsc", "linear", "ideal", "ramp:slope=0.1,time=0.1", duration=0.4,
                     disturbance="sine:offset=5,amplitude=5,frequency=2.5")]
    res, runs = compare(cfg, scen, params, rtol=1e-9, atol_x=1e-15)
    # The columns really differ, and the saturated one (u_max = 2 bar) did saturate.
    assert np.ptp(res["u"][50]) > 1e3
    assert res["u"][:, 1].max() == pytest.approx(2e5)


def test_linear_mdsc_and_pid_with_kalman_noise_delay_and_outliers():
    cfg = replace_path(Config(), "simulator.sensor", SensorParams(noise=2e-5, resolution=1e-5, delay=2,
                                                                  outlier_rate=0.02, outlier_size=1e-3))
    cfg = replace_path(cfg, "estimator.kalman.gate", 4.0)
    params = {"simulator.linear.mismatch.K1": np.array([0.6, 1.0, 1.4]),
              "controller.mdsc.gamma_D": np.array([0.0, 2e3, 4e3])}
    scen = [Scenario("mdsc", "linear", "estimated", "sine:amplitude=0.1,frequency=5", duration=0.4, seed=s,
                     disturbance="sine:offset=5,amplitude=5,frequency=2.5") for s in (1, 2, 3)]
    res, runs = compare(cfg, scen, params, rtol=1e-9, atol_x=1e-15)
    assert np.ptp(res["x"][-1] - res["x_true"][-1]) > 0  # per-column noise streams
    pid = [dataclasses.replace(s, controller="pid") for s in scen]
    compare(cfg, pid, {"controller.pid.kp": np.array([1e6, 1.9e6, 2.5e6])}, rtol=1e-9, atol_x=1e-15)


def test_nonlinear_mdsc_pressure_estimator_three_rigs():
    cfg = Config()
    params = {"simulator.nonlinear.coulomb": np.array([4.0, 8.0, 11.0]),
              "simulator.nonlinear.valve_C": np.array([2e-8, 3e-8, 4e-8]),
              "simulator.nonlinear.regulator_tau": np.array([0.01, 0.03, 0.05]),
              "simulator.nonlinear.regulator_deadband": np.array([0.0, 3000.0, 2e4]),
              "simulator.nonlinear.alpha": np.array([0.0, 0.5, -0.3]),
              # outliers make the scalar draw a varying count per sample, between the pressures
              "simulator.sensor.outlier_rate": np.array([0.0, 0.05, 0.01]),
              "simulator.sensor.delay": np.array([0, 1, 3])}
    scen = [Scenario("mdsc", "nonlinear", "estimated", "sine:amplitude=0.1,frequency=1.6", duration=0.5, seed=s,
                     noise=noise) for s, noise in ((0, None), (1, 2e-5), (2, 0.0))]
    res, runs = compare(cfg, scen, params, atol_x=1e-9)
    assert np.ptp(res["x_true"][-1]) > 1e-4  # the rigs behave differently


def test_nonlinear_end_stop_stiction_and_valve_reversals():
    """DSC on true states: a step into the end stop, a slow ramp through stick-slip, a 5 Hz
    sine that reverses the valve (and the flows) every period; with PID on the same cases."""
    cfg = Config()
    params = {"simulator.nonlinear.breakaway": np.array([12.0, 40.0, 12.0]),
              "simulator.nonlinear.valve_switch_time": np.array([0.005, 0.003, 0.01]),
              "rig.valve.hysteresis": np.array([2000.0, 0.0, 5e4])}
    scen = [Scenario("dsc", "nonlinear", "ideal", "step:height=0.2,time=0", duration=0.4),
            Scenario("dsc", "nonlinear", "ideal", "ramp:slope=0.01,time=0", duration=0.4),
            Scenario("dsc", "nonlinear", "ideal", "sine:amplitude=0.05,frequency=5", duration=0.4,
                     disturbance="impulse:magnitude=50,time=0.2,width=0.02")]
    res, runs = compare(cfg, scen, params, atol_x=1e-9)
    x, v = res["x_true"], res["v"]
    assert x[:, 0].max() == pytest.approx(0.15)  # at the stop: L - L/2
    assert ((v[1:, 1] == 0.0) & (np.abs(res["u"][1:, 1]) > 0)).any()  # stuck while commanded
    assert (np.diff(np.sign(res["u"][:, 2])) != 0).sum() >= 3
    pid = [dataclasses.replace(s, controller="pid") for s in scen]
    compare(cfg, pid, params, atol_x=1e-9)


def test_estimators_step_for_step_with_gate_lag_and_dropouts():
    """The batch estimators against the scalar ones on the same readings: a move, an isolated
    outlier (rejected), a real jump held longer than Gate.GIVE_UP (believed again), a dropout."""
    dt, n = 1e-3, 300
    sensor = SensorParams(noise=1e-5, resolution=1e-5)
    base = Config().axis.linear()
    models = [base, base.scaled(K1=0.7, B=1.2), base.scaled(C=1.5)]
    k = np.arange(n)
    y = np.stack([0.01 * np.sin(2 * np.pi * (1 + i) * k * dt) for i in range(3)], axis=1)
    y[50, 0] += 3e-3  # an outlier
    y[120:140, 1] += 5e-3  # a jump that stays
    y[200, 2] = np.nan  # a dropout
    u = 1e5 * np.sin(7 * k * dt)[:, None] * np.array([1.0, 0.5, -1.0])
    kal = [KalmanEstimator(m, dt, KalmanParams(gate=3.0, regulator_lag=lag), sensor)
           for m, lag in zip(models, (0.0, 0.02, 0.05))]
    cyl = Config().simulator.nonlinear.cylinder
    pre = [PressureEstimator(cyl, kv, fc, dt, PressureParams(gate=g), sensor)
           for kv, fc, g in ((40.0, 8.0, 3.0), (20.0, 4.0, 0.0), (60.0, 12.0, 5.0))]
    p1 = 3e5 + 1e5 * np.sin(5 * k * dt)[:, None] * np.array([1.0, 2.0, 0.5])
    p2 = 2.5e5 + 0 * p1
    p1[220, 1] = np.nan
    for scalar, vec in ((kal, estimators.KalmanBatch(kal)), (pre, estimators.PressureBatch(pre))):
        for i, e in enumerate(scalar):
            e.reset(float(y[0, i]), float(u[0, i]))
        vec.reset(y[0].copy(), u[0].copy())
        got, want = np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
        for j in range(1, n):
            got[j] = vec.update(y[j], u[j - 1], p1[j], p2[j])
            for i, e in enumerate(scalar):
                want[j, :, i] = e.update(dt, float(y[j, i]), float(u[j - 1, i]), float(p1[j, i]), float(p2[j, i]))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300, err_msg=type(vec).__name__)
        assert max(e.gate.rejected for e in scalar if e.gate.limit < np.inf) > 5  # the gate worked


def test_metrics_match_the_scalar_function_per_column():
    cfg = Config()
    scen = [Scenario("dsc", "linear", "ideal", "step:height=0.05,time=0.05", duration=0.6),
            Scenario("dsc", "linear", "ideal", "sine:amplitude=0.1,frequency=2", duration=0.6)]
    params = {"controller.dsc.k1": np.array([30.0, 100.0])}
    res, runs = compare(cfg, scen, params, rtol=1e-9, atol_x=1e-15)
    for eval_from in (None, 0.1):
        m = res.metrics(eval_from)
        for i, r in enumerate(runs):
            ref = metrics.compute(r["t"], r["x_ref"], r["x_true"], r["u"], eval_from, cfg.rig.valve.hysteresis)
            assert_same_metrics(m[i], ref)
    assert m[0].overshoot is not None and m[1].overshoot is None


def test_batch_metrics_settling_edge_cases():
    t = np.arange(101) * 0.01
    ref = np.where(t >= 0.1, 1.0, 0.0)
    settle = np.where(t >= 0.5, 1.0, 0.5 * t)  # enters the band at 0.5 s
    never = np.full_like(t, 0.5)  # never within 2 %
    exact = ref.copy()
    x = np.stack([settle, never, exact], axis=1)
    X_ref = np.stack([ref] * 3, axis=1)
    u = np.stack([np.sin(20 * t) * 1e4, -np.ones_like(t) * 5e3, np.zeros_like(t)], axis=1)
    x[40, 2] = np.nan  # a non-finite column gives NaN metrics, as the scalar
    m = batch.compute(t, X_ref, x, u)
    for i in range(3):
        assert_same_metrics(m[i], metrics.compute(t, X_ref[:, i], x[:, i], u[:, i]))
    assert m[0].settling_time == pytest.approx(0.4)
    assert m[1].settling_time == float("inf")
    assert m.valve_switchings[0] > 0


def test_params_are_checked_like_the_config():
    cfg = Config()
    sc = Scenario("dsc", "nonlinear", "ideal", duration=0.01)
    with pytest.raises(ConfigError, match=r"simulator\.nonlinear\.coulomb\[1\]: must be >= 0"):
        batch.run(cfg, sc, {"simulator.nonlinear.coulomb": np.array([1.0, -2.0])})
    with pytest.raises(ConfigError, match=r"simulator\.nonlinear\.breakaway \(column 0\): .* must be >= coulomb"):
        batch.run(cfg, sc, {"simulator.nonlinear.coulomb": np.array([20.0, 5.0])})
    with pytest.raises(ConfigError, match=r"simulator\.nonlinear\.coulmb: unknown key \(did you mean 'coulomb'\?\)"):
        batch.run(cfg, sc, {"simulator.nonlinear.coulmb": np.array([1.0])})
    with pytest.raises(ConfigError, match=r"simulator\.nonlinear\.substeps\[0\]: must be an integer"):
        batch.run(cfg, sc, {"simulator.nonlinear.substeps": np.array([2.5])})
    with pytest.raises(ValueError, match="disagree on the number of columns"):
        batch.run(cfg, [sc, sc], {"controller.dsc.k1": np.ones(3) * 50}, n=3)
    with pytest.raises(ValueError, match="share the duration"):
        batch.run(cfg, [sc, dataclasses.replace(sc, duration=0.02)])
    with pytest.raises(ValueError, match="substeps must be the same"):
        batch.run(cfg, sc, {"simulator.nonlinear.substeps": np.array([5, 10])})


def test_one_scenario_repeated_and_integer_params():
    cfg = Config()
    sc = Scenario("mdsc", "nonlinear", "estimated", duration=0.05)
    res = batch.run(cfg, sc, n=4)
    assert res["x"].shape == (51, 4) and len(res) == 4
    np.testing.assert_array_equal(res["x"][:, 0], res["x"][:, 3])  # same seed, same column
    one = res.column(2)
    assert one["x"].shape == (51,) and one.scenario == sc
