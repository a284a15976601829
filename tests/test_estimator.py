"""The position-only estimators against the linear and nonlinear plants, with numbers.

For the estimation errors the plants are driven by a PD law on their true state tracking a
1.6 Hz + 5 Hz sine sum, so that the trajectory does not depend on the estimator; the DSC tests
then close the loop through the estimator. The figures in the comments are measured at seed 1.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pneuservo import sim
from hypothesis import given, settings
from hypothesis import strategies as st

from pneuservo.config.schema import Config
from pneuservo.config.typed import BuildError, build
from pneuservo.estimator import (
    ESTIMATORS, EstimatorParams, KalmanEstimator, KalmanParams, LevantEstimator, LevantParams,
    PressureEstimator, PressureParams, discretise, estimator_kind, make_estimator,
)
from pneuservo.axis import AxisModel
from pneuservo.model import P_ATM, Cylinder
from pneuservo.plant.linear import LinearPlant
from pneuservo.plant.nonlinear import NonlinearParams, NonlinearPlant
from pneuservo.plant.sensors import PressureSensor, SensorParams

DT = 1e-3
COEFFS = AxisModel().linear()
# The disturbance intensity these linear-plant figures were measured at; the default (5e7) is
# tuned for the nonlinear plant (KalmanParams' docstring).
LINEAR_TUNING = KalmanParams(q_d=1e7)
SENSOR = SensorParams(resolution=10e-6, noise=5e-6)
CYL = Cylinder()
K_V = 40.0


def reference(t: float) -> float:
    return 0.05 * math.sin(2 * math.pi * 1.6 * t) + 0.02 * math.sin(2 * math.pi * 5 * t)


def pd(r: float, x: float, v: float) -> float:
    return max(-6e5, min(6e5, 1.5e6 * (r - x) - 2e4 * v))


def synthetic_pressures(x: tuple[float, float, float], Fw: float) -> tuple[float, float]:
    """Chamber pressures that make eq 1 hold for the linear plant's state (p2 held at 3 bar)."""
    p2 = 3e5
    p1 = (CYL.mass * x[2] + K_V * x[1] + Fw + P_ATM * (CYL.S1 - CYL.S2) + p2 * CYL.S2) / CYL.S1
    return p1, p2


def run_linear(est, T: float = 2.0, Fw: float = 0.0, coeffs=COEFFS, sensor=SENSOR, seed: int = 1,
               pressures: bool = False, settle: float = 0.2) -> np.ndarray:
    """Rows of (x1^ - x1, x2^ - x2, x3^ - x3, x1, x2, x3) after ``settle`` seconds."""
    plant = LinearPlant(coeffs, DT, sensor, seed=seed)
    psensor = PressureSensor(sensor, np.random.default_rng(seed + 100))
    plant.reset(0.0)
    est.reset(plant.measure().x)
    u, rows = 0.0, []
    for k in range(int(round(T / DT))):
        t = (k + 1) * DT
        plant.step(u, Fw)
        x = plant.states
        p1 = p2 = math.nan
        if pressures:
            p1, p2 = (psensor.read(p) for p in synthetic_pressures(x, Fw))
        xh = est.update(DT, plant.measure().x, u, p1, p2)
        rows.append((xh[0] - x[0], xh[1] - x[1], xh[2] - x[2], *x))
        u = pd(reference(t), x[0], x[1])
    return np.array(rows)[int(settle / DT):]


def rms(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(e**2, axis=0))


class FiniteDifference:
    """The naive estimator the others must beat: first and second backward differences."""

    def reset(self, x1: float, u0: float = 0.0) -> None:
        self.y = [x1, x1, x1]

    def update(self, dt, y, u, p1=math.nan, p2=math.nan):
        y0, y1, _ = self.y
        self.y = [y, y0, y1]
        return y, (y - y0) / dt, (y - 2 * y0 + y1) / dt**2


# --- the linear plant ---------------------------------------------------------------------

def test_kalman_on_linear_plant_beats_finite_differences_by_an_order_of_magnitude():
    e = rms(run_linear(KalmanEstimator(COEFFS, DT, LINEAR_TUNING, sensor=SENSOR)))
    fd = rms(run_linear(FiniteDifference()))
    # measured: x2 0.0019 m/s, x3 0.49 m/s^2 (true RMS 0.40 m/s, 8.5 m/s^2); FD 0.0093, 14.3
    assert e[1] < 0.003 and e[2] < 0.8
    assert e[1] < fd[1] / 3 and e[2] < fd[2] / 10
    assert e[0] < SENSOR.noise  # the position is filtered too


def test_levant_on_linear_plant():
    e = rms(run_linear(LevantEstimator(LevantParams(L=1e3))))
    # measured: x2 0.0039 m/s, x3 1.55 m/s^2 (model-free: no u, no coefficients)
    assert e[1] < 0.006 and e[2] < 2.5


def test_levant_is_exact_without_noise():
    """With an ideal sensor and |x'''| <= L the differentiator converges to the derivatives."""
    est = LevantEstimator(LevantParams(L=50.0))
    w, A = 2 * math.pi * 1.0, 0.1  # |x'''| = A w^3 = 24.8 <= L
    est.reset(0.0)
    errs = []
    for k in range(1, 3001):
        t = k * DT
        x1, x2, x3 = est.update(DT, A * math.sin(w * t), 0.0)
        if t > 1.0:
            errs.append((x2 - A * w * math.cos(w * t), x3 + A * w * w * math.sin(w * t)))
    e = rms(np.array(errs))
    # measured: 1.9e-5 m/s and 0.042 m/s^2 (the discrete chattering, about L dt) of amplitudes
    # 0.63 m/s and 3.9 m/s^2
    assert e[0] < 1e-4 and e[1] < 0.1


def test_pressure_kind_with_consistent_pressures_on_linear_plant():
    est = PressureEstimator(CYL, K_V, 0.0, DT, PressureParams(), SENSOR)
    e = rms(run_linear(est, pressures=True))
    # measured: x2 0.0025 m/s, x3 0.85 m/s^2: the 500 Pa pressure noise sets the x3 floor
    assert e[1] < 0.004 and e[2] < 1.3


def test_kalman_under_model_mismatch():
    true = COEFFS.scaled(K1=0.6, B=1.3, C=1.2)
    e = rms(run_linear(KalmanEstimator(COEFFS, DT, sensor=SENSOR), coeffs=true))
    # measured: x2 0.0023 m/s, x3 0.78 m/s^2 with K1 40 % below the model: d absorbs the rest
    assert e[1] < 0.004 and e[2] < 1.2


def test_constant_disturbance_is_absorbed_by_d():
    Fw = 20.0
    est = KalmanEstimator(COEFFS, DT, sensor=SENSOR)
    out = []
    plant = LinearPlant(COEFFS, DT, SENSOR, seed=3)
    plant.reset(0.0)
    est.reset(0.0)
    u = 0.0
    for _ in range(3000):
        plant.step(u, Fw)
        x = plant.states
        xh = est.update(DT, plant.measure().x, u)
        out.append((xh[1] - x[1], xh[2] - x[2], est.d))
        u = pd(0.02, x[0], x[1])
    tail = np.array(out)[-1000:]
    d_true = -COEFFS.K2 * Fw / COEFFS.A  # -937 m/s^3: what the force does to x3'
    assert tail[:, 2].mean() == pytest.approx(d_true, rel=0.02)
    assert abs(tail[:, 0].mean()) < 2e-4 and abs(tail[:, 1].mean()) < 0.02  # unbiased


def test_regulator_lag_in_the_model_pays_off_when_the_plant_has_one():
    tau, n = 0.03, 10
    g = -math.expm1(-DT / n / tau)

    def run(est) -> np.ndarray:
        plant = LinearPlant(COEFFS, DT / n, SENSOR, seed=1)
        plant.reset(0.0)
        est.reset(0.0)
        u = ue = 0.0
        rows = []
        for k in range(2000):
            for _ in range(n):
                ue += g * (u - ue)
                plant.step(ue)
            x = plant.states
            xh = est.update(DT, plant.measure().x, u)
            rows.append((xh[1] - x[1], xh[2] - x[2]))
            u = pd(reference((k + 1) * DT), x[0], x[1])
        return rms(np.array(rows)[200:])

    with_lag = run(KalmanEstimator(COEFFS, DT, KalmanParams(q_d=LINEAR_TUNING.q_d, regulator_lag=tau), SENSOR))
    without = run(KalmanEstimator(COEFFS, DT, LINEAR_TUNING, SENSOR))
    # measured: x3 0.48 m/s^2 with the lag modelled, 1.13 without
    assert with_lag[1] < 0.7 and with_lag[1] < 0.6 * without[1]


def test_innovation_gate_rejects_outliers():
    sensor = dataclasses.replace(SENSOR, outlier_rate=0.01, outlier_size=1e-3)
    gated = KalmanEstimator(COEFFS, DT, KalmanParams(q_d=LINEAR_TUNING.q_d, gate=5.0), SENSOR)
    e_gated = rms(run_linear(gated, sensor=sensor))
    e_plain = rms(run_linear(KalmanEstimator(COEFFS, DT, LINEAR_TUNING, sensor=SENSOR), sensor=sensor))
    assert gated.gate.rejected > 5
    assert e_gated[2] < 0.8 and e_gated[2] < 0.5 * e_plain[2]


# --- the nonlinear plant ------------------------------------------------------------------

def run_nonlinear(est, T: float = 2.0, seed: int = 1) -> np.ndarray:
    plant = NonlinearPlant(NonlinearParams(), DT, SENSOR, seed=seed)
    plant.reset()
    x0 = plant.x_start
    est.reset(plant.measure().x)
    u, rows = 0.0, []
    for k in range(int(round(T / DT))):
        plant.step(u)
        m = plant.measure()
        x = plant.states
        xh = est.update(DT, m.x, u, m.p1, m.p2)
        rows.append((xh[0] - x[0], xh[1] - x[1], xh[2] - x[2]))
        u = pd(x0 + reference((k + 1) * DT), x[0], x[1])
    return rms(np.array(rows)[300:])


def test_on_nonlinear_plant_the_pressure_kind_wins():
    cfg = Config()
    assert estimator_kind(cfg) == "pressure"
    pressure = run_nonlinear(make_estimator(cfg))
    kalman = run_nonlinear(KalmanEstimator(COEFFS, DT, KalmanParams(q_d=1e8), SENSOR))
    levant = run_nonlinear(LevantEstimator(LevantParams(L=3e3)))
    # measured: pressure x2 0.0033 x3 1.75; kalman (q_d 1e8) 0.0055, 3.45; levant 0.0078, 4.7
    # (true RMS 0.42 m/s, 11.5 m/s^2; stick-slip makes x3 jump, which no estimator follows)
    assert pressure[1] < 0.005 and pressure[2] < 2.6
    assert kalman[1] < 0.008 and kalman[2] < 5.0
    assert pressure[2] < 0.7 * kalman[2] and pressure[2] < 0.5 * levant[2]


# --- in the DSC loop ----------------------------------------------------------------------

def dsc_step(plant: str, kind: str | None, levant_L: float | None = None) -> tuple[float, float, float]:
    """A 50 mm step under DSC through pneuservo.sim, fed by the estimator ``kind`` (None: the true
    state). Returns the RMS and final tracking errors [mm] and the RMS change of u per cycle [kPa]
    (the noise the loop passes)."""
    overrides = [] if kind is None else [("estimator.kind", kind)]
    if levant_L is not None:
        overrides.append(("estimator.levant", LevantParams(L=levant_L)))
    scenario = sim.Scenario("dsc", plant, "ideal" if kind is None else "estimated", "step:height=0.05,time=0",
                            duration=1.0, seed=1, overrides=tuple(overrides))
    d = sim.run(Config(), scenario).data
    err = np.abs(d["x_ref"] - d["x_true"]) * 1e3
    return float(np.sqrt(np.mean(err**2))), float(err[-200:].mean()), float(rms(np.diff(d["u"])) / 1e3)


def test_dsc_with_estimated_state_tracks_like_true_state_on_linear_plant():
    true = dsc_step("linear", None)
    kalman = dsc_step("linear", "kalman")
    levant = dsc_step("linear", "levant")
    slow = dsc_step("linear", "levant", levant_L=3e3)
    # measured (rms mm, final mm, du kPa): true 7.05 0.001 8.66; kalman 7.05 0.002 8.35;
    # levant (L 3e4) 7.05 0.06 22.7; levant at L 3e3 loses the step (final 18.8 mm)
    assert kalman[0] == pytest.approx(true[0], rel=0.01) and kalman[1] < 0.02
    assert kalman[2] < 1.1 * true[2]
    assert levant[1] < 0.2 and levant[0] < 1.02 * true[0]
    assert slow[1] > 5.0


def test_dsc_with_pressure_kind_on_nonlinear_plant():
    true = dsc_step("nonlinear", None)
    est = dsc_step("nonlinear", "auto")  # the pressure kind on this plant
    # measured: true 8.98 mm, 0.59 mm, 8.64 kPa; pressure 8.97, 0.37, 8.72 (kalman 8.98, 0.36, 10.5)
    assert est[0] == pytest.approx(true[0], rel=0.02) and est[1] < 1.0
    assert est[2] < 1.1 * true[2]


# --- robustness and interface -------------------------------------------------------------

def every_kind():
    return [KalmanEstimator(COEFFS, DT, KalmanParams(regulator_lag=0.03, gate=4.0), SENSOR),
            LevantEstimator(), PressureEstimator(CYL, K_V, 8.0, DT, PressureParams(gate=4.0), SENSOR)]


finite_or_not = st.one_of(st.floats(-1.0, 1.0), st.sampled_from([math.nan, math.inf, -math.inf]))
cycle = st.tuples(st.sampled_from([DT, 2 * DT, 0.5 * DT]), finite_or_not, st.floats(-1e6, 1e6),
                  st.one_of(st.floats(0.0, 1e6), st.just(math.nan)), st.floats(0.0, 1e6))


@settings(max_examples=60, deadline=None)
@given(st.lists(cycle, min_size=1, max_size=200))
def test_never_nan(cycles):
    for est in every_kind():
        est.reset(0.1, 0.0)
        for dt, y, u, p1, p2 in cycles:
            out = est.update(dt, y, u, p1, p2)
            assert all(math.isfinite(v) for v in out), (est.kind, out)
        assert all(math.isfinite(v) for v in est.signals().values())


@pytest.mark.parametrize("est", every_kind(), ids=lambda e: e.kind)
def test_reset_is_bumpless_at_rest(est):
    u0 = 2e5
    p2 = 3e5
    p1 = (P_ATM * (CYL.S1 - CYL.S2) + p2 * CYL.S2 + 5.0) / CYL.S1  # 5 N held by friction
    est.reset(0.1, u0)
    for _ in range(200):
        x1, x2, x3 = est.update(DT, 0.1, u0, p1, p2)
        assert x1 == pytest.approx(0.1, abs=1e-12)
        assert abs(x2) < 1e-9 and abs(x3) < 1e-6


@pytest.mark.parametrize("est", every_kind(), ids=lambda e: e.kind)
def test_reset_forgets_everything(est):
    rng = np.random.default_rng(0)
    seq = [(0.1 + 1e-3 * math.sin(k / 30) + 1e-5 * rng.standard_normal(), 1e5 * math.cos(k / 40),
            3e5 + 1e4 * math.sin(k / 20), 2.5e5) for k in range(300)]
    runs = []
    for _ in range(2):
        est.reset(0.1, 1e5)
        runs.append([est.update(DT, *s) for s in seq])
    assert runs[0] == runs[1]
    # plain floats all the way: a numpy scalar leaking in makes every cycle several times slower
    assert all(type(v) is float for v in (*runs[0][-1], *est.signals().values()))


def test_missed_cycle_is_predicted_twice():
    a, b = KalmanEstimator(COEFFS, DT, sensor=SENSOR), KalmanEstimator(COEFFS, DT, sensor=SENSOR)
    for est in (a, b):
        est.reset(0.0)
        est.update(DT, 1e-4, 3e5)
    out_a = a.update(2 * DT, 3e-4, 3e5)
    b.update(DT, math.nan, 3e5)
    out_b = b.update(DT, 3e-4, 3e5)
    assert out_a == pytest.approx(out_b, rel=1e-12)


def test_steady_state_gain_is_the_riccati_fixed_point_and_reached_quickly():
    est = KalmanEstimator(COEFFS, DT, sensor=SENSOR)
    p = est.params
    Ac = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, -COEFFS.C / COEFFS.A, -COEFFS.B / COEFFS.A, 1],
                   [0, 0, 0, 0]], float)
    Phi, _, Q = discretise(Ac, np.zeros(4), np.diag([0, 0, p.q_a, p.q_d]), DT)
    # The time-varying filter from a confident start (the at-rest reset) converges to K.
    P = np.diag([est.R, 1e-6, 1e-2, 1e2])
    for n in range(1, 1000):
        P = Phi @ P @ Phi.T + Q
        K = P[:, 0] / (P[0, 0] + est.R)
        P = P - np.outer(K, P[0, :])
        if np.all(np.abs(K / est.K - 1) < 0.01):
            break
    assert n < 60  # measured: 18 cycles (1 % on every gain)
    H = np.array([[1.0, 0, 0, 0]])
    assert np.all(np.abs(np.linalg.eigvals((np.eye(4) - np.outer(est.K, H[0])) @ Phi)) < 1)


# --- configuration ------------------------------------------------------------------------

def test_config_errors_name_the_key():
    with pytest.raises(BuildError, match=r"^kalman\.q_d: must be > 0"):
        build(EstimatorParams, {"kalman": {"q_d": -1.0}})
    with pytest.raises(BuildError, match=r"^kind: .*did you mean 'kalman'"):
        build(EstimatorParams, {"kind": "kalmann"})
    with pytest.raises(BuildError, match=r"^pressure\.friction_velocity: must be > 0"):
        build(EstimatorParams, {"pressure": {"friction_velocity": 0.0}})
    assert build(EstimatorParams, {"kalman": {"measurement_noise": None}}).kalman.measurement_noise is None


def test_make_estimator_picks_the_kind():
    cfg = Config()
    # An axis without pressure sensors (as the linear simulator is) gets the position-only filter.
    linear = dataclasses.replace(cfg, axis=dataclasses.replace(cfg.axis, pressure_sensors=False))
    assert isinstance(make_estimator(linear), KalmanEstimator)
    assert isinstance(make_estimator(cfg), PressureEstimator)
    for kind, cls in ESTIMATORS.items():
        c = dataclasses.replace(linear, estimator=dataclasses.replace(cfg.estimator, kind=kind))
        est = make_estimator(c)
        assert type(est) is cls and est.kind == kind
        est.reset(0.0)
        assert all(math.isfinite(v) for v in est.update(DT, 1e-5, 1e4))
    # the measurement variance comes from the sensor the axis model believes
    assert make_estimator(linear).R == pytest.approx(10e-6**2 / 12 + 5e-6**2)


def _held_piston(breakaway: float, swing: float) -> list[tuple[float, float]]:
    """A piston held still (its reading constant) while the chamber-1 pressure swings by
    ``swing`` [Pa] at 90 Hz, as the valve's switching makes it: (x2, x3) per sample."""
    est = PressureEstimator(CYL, K_V, 8.0, DT, PressureParams(), SENSOR, breakaway=breakaway)
    est.reset(0.1)
    out = []
    for k in range(600):
        p1 = P_ATM + 2e4 + swing * math.sin(2 * math.pi * 90 * k * DT)
        out.append(est.update(DT, 0.1, 0.0, p1, P_ATM)[1:])
    return out[300:]


def test_a_piston_held_by_static_friction_does_not_accelerate_in_the_estimate():
    # 5 kPa on S1 = 4 N of swing, inside the 12 N breakaway: x3 stays 0 and x2 at rest
    held = np.array(_held_piston(12.0, 5e3))
    assert np.abs(held[:, 1]).max() == 0.0 and np.abs(held[:, 0]).max() < 1e-3
    # without static friction in the model the same swing is 4 m/s^2 of fictitious acceleration
    free = np.array(_held_piston(0.0, 5e3))
    assert np.abs(free[:, 1]).max() > 2.0


def test_beyond_the_breakaway_force_the_estimate_accelerates_by_the_excess():
    est = PressureEstimator(CYL, K_V, 8.0, DT, PressureParams(), SENSOR, breakaway=12.0)
    est.reset(0.1)
    est.update(DT, 0.1, 0.0, P_ATM, P_ATM)  # b balances the force at rest (none)
    dp = 30.0 / CYL.S1  # 30 N of pressure force, 18 N past the breakaway force
    x1, x2, x3 = est.update(DT, 0.1, 0.0, P_ATM + dp, P_ATM)
    assert x3 == pytest.approx((30.0 - 12.0) / CYL.mass, rel=0.02)


def _driven_mass(mass: float, params: PressureParams, T: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frictionless piston of ``mass`` [kg] (the estimator believes CYL's 1 kg) driven by a
    pressure force reversing between +-20 N at 5 Hz, as the valve reverses it, position read
    with SENSOR's noise: s, x3^ and the true acceleration, per sample."""
    est = PressureEstimator(CYL, K_V, 0.0, DT, params, SENSOR)
    rng = np.random.default_rng(3)
    x = v = 0.0
    est.reset(0.0)
    s, x3, a_true = [], [], []
    p2, F, h = P_ATM + 1e5, 0.0, DT / 10
    for k in range(int(T / DT)):
        side = 20.0 if math.sin(2 * math.pi * 5 * k * DT) >= 0 else -20.0
        for _ in range(10):  # the force follows the valve through a 10 ms lag, as a regulator's
            F += (side - F) * h / 0.01
            a = (F - K_V * v) / mass
            x, v = x + v * h + 0.5 * a * h * h, v + a * h
        p1 = P_ATM + (F + 1e5 * CYL.S2) / CYL.S1
        est.update(DT, x + rng.normal(0.0, SENSOR.noise), 0.0, p1, p2)
        s.append(est.s)
        x3.append(est.x3)
        a_true.append(a)
    return np.array(s), np.array(x3), np.array(a_true)


def test_the_pressure_estimate_learns_the_mass_it_was_not_told():
    # The truth weighs half the axis model's 1 kg: the same pressure force accelerates it twice
    # as much. s = m_model / m_true is learnt from the innovation within the first reversals
    # (measured at 0.5 s: 1.99, x3 within 4 % RMS; told the truth 1.03; twice as heavy 0.53).
    s, x3, a = _driven_mass(0.5, PressureParams())
    assert s[500:] == pytest.approx(2.0, rel=0.05)
    assert rms(x3[500:] - a[500:]) < 0.1 * rms(a[500:])
    s1, _, _ = _driven_mass(1.0, PressureParams())
    assert s1[500:] == pytest.approx(1.0, rel=0.05)
    s2, _, _ = _driven_mass(2.0, PressureParams())
    assert s2[500:] == pytest.approx(0.5, rel=0.1)
    # with q_s = 0 the scale is held at 1 (x3 = F / m_model, which the bias b only follows
    # late): x3 was 13 % RMS off against 4 % learnt
    s0, x30, a0 = _driven_mass(0.5, PressureParams(q_s=0.0))
    assert np.all(s0 == 1.0)
    assert rms(x3[500:] - a[500:]) < 0.5 * rms(x30[500:] - a0[500:])


def test_the_learnt_scale_stays_inside_its_projection():
    s, _, _ = _driven_mass(0.1, PressureParams(s_range=(0.5, 3.0)))
    assert s.max() == 3.0 and s.min() >= 0.5
