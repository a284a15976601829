"""The nonlinear rig of plant.md and its mid-stroke linearisation."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.messages import Valve
from pneuservo.config.typed import BuildError, build
from pneuservo.axis import AxisModel
from pneuservo.model import P_ATM
from pneuservo.plant.linearize import V0_DEFAULT, linearise, mid_stroke_linearisation, operating_point
from pneuservo.plant.nonlinear import NonlinearParams, NonlinearPlant, orifice
from pneuservo.plant.sensors import SensorParams

DT = 1e-3
P = NonlinearParams()


def run(plant: NonlinearPlant, u: float, n: int, Fw: float = 0.0) -> list[tuple[float, float, float]]:
    out = []
    for _ in range(n):
        plant.step(u, Fw)
        out.append(plant.states)
    return out


# --- parameters --------------------------------------------------------------------------

@pytest.mark.parametrize("data, key", [
    ({"breakaway": 5.0}, "breakaway"),  # below coulomb = 8 N
    ({"p_supply": 1.0e5}, "p_supply"),  # spec bound
    ({"p_atm": 1.1e5, "p_supply": 1.05e5}, "p_supply"),  # supply under ambient
    ({"valve_b": 1.0}, "valve_b"),
    ({"valve_r_laminar": 0.2}, "valve_r_laminar"),  # below b = 0.3
    ({"regulator_tau": 0.0}, "regulator_tau"),
    ({"substeps": 0}, "substeps"),
    ({"cylinder": {"rod": 0.04}}, "cylinder.rod"),
    ({"cylinder": {"dead_volume_2": 0.0}}, "cylinder.dead_volume_2"),
])
def test_invalid_params_name_the_key(data: dict, key: str) -> None:
    with pytest.raises(BuildError) as exc:
        build(NonlinearParams, data, "simulator.nonlinear")
    assert exc.value.path == f"simulator.nonlinear.{key}"
    assert "\n" not in str(exc.value)


def test_orifice_iso6358_with_the_erratum() -> None:
    C, b, rl = 3e-8, 0.3, 0.995
    psi_l = math.sqrt(1 - ((rl - b) / (1 - b)) ** 2)
    choked = C * 1.185 * 6e5
    # Choked at and below b (the paper prints this case the other way round).
    assert orifice(6e5, 1e5, C, b, rl, psi_l)[0] == pytest.approx(choked)
    assert orifice(6e5, 0.3 * 6e5, C, b, rl, psi_l) == pytest.approx((choked, 0.0))
    m, dm = orifice(6e5, 4.5e5, C, b, rl, psi_l)  # r = 0.75: subsonic root
    assert m == pytest.approx(choked * math.sqrt(1 - ((0.75 - b) / (1 - b)) ** 2))
    h = 1.0
    assert dm == pytest.approx((orifice(6e5, 4.5e5 + h, C, b, rl, psi_l)[0]
                                - orifice(6e5, 4.5e5 - h, C, b, rl, psi_l)[0]) / (2 * h), rel=1e-6)
    # Reversal, and the derivative on the upstream side.
    m_rev, dm_rev = orifice(4.5e5, 6e5, C, b, rl, psi_l)
    assert m_rev == pytest.approx(-m)
    assert dm_rev == pytest.approx((orifice(4.5e5, 6e5 + h, C, b, rl, psi_l)[0]
                                    - orifice(4.5e5, 6e5 - h, C, b, rl, psi_l)[0]) / (2 * h), rel=1e-6)
    # Laminar near ratio 1: continuous with the root, zero at equal pressures.
    at = orifice(6e5, rl * 6e5, C, b, rl, psi_l)[0]
    assert at == pytest.approx(choked * psi_l, rel=1e-9)
    assert orifice(6e5, 6e5, C, b, rl, psi_l)[0] == 0.0


# --- the start and the sensors ---------------------------------------------------------------

def test_starts_mid_stroke_at_rest_at_atmosphere() -> None:
    plant = NonlinearPlant(P, DT)
    assert plant.x_start == pytest.approx(0.15)
    assert plant.states == (0.15, 0.0, 0.0)
    m = plant.measure()
    assert (m.x, m.p1, m.p2) == (0.15, P_ATM, P_ATM)
    plant.step(3e5)
    plant.reset(0.02)
    assert plant.states == (0.02, 0.0, 0.0) and plant.p1 == P_ATM and plant.p_r == 0.0


def test_measurement_resolution_and_noise() -> None:
    plant = NonlinearPlant(P, DT, SensorParams(), seed=5)
    xs, p1s = [], []
    for _ in range(400):
        plant.step(0.0)
        m = plant.measure()
        xs.append(m.x)
        p1s.append(m.p1)
        assert abs(m.x / 1e-5 - round(m.x / 1e-5)) < 1e-6  # 10 um steps
        assert abs(m.p1 / 100 - round(m.p1 / 100)) < 1e-6
    mean = sum(xs) / len(xs)
    rms = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert mean == pytest.approx(0.15, abs=2e-6)
    assert 3e-6 < rms < 8e-6  # 5 um RMS noise through a 10 um quantiser
    assert sum(p1s) / len(p1s) == pytest.approx(P_ATM, abs=150)


# --- friction, stops, pressures --------------------------------------------------------------

def test_stiction_holds_under_a_small_command() -> None:
    plant = NonlinearPlant(P, DT)
    run(plant, 0.05e5, 1000)  # (p1 - p_atm) S1 = 2.8 N after the dead band, < 12 N breakaway
    assert plant.states == (0.15, 0.0, 0.0)
    assert plant.p1 == pytest.approx(P_ATM + 0.05e5 - 1500, rel=1e-4)


@pytest.mark.parametrize("Fw, moves", [(11.0, False), (-11.0, False), (13.0, True), (-13.0, True)])
def test_breakaway_force(Fw: float, moves: bool) -> None:
    plant = NonlinearPlant(P, DT)
    run(plant, 0.0, 300, Fw)
    x, v, _ = plant.states
    assert (x != 0.15) is moves
    if moves:
        assert math.copysign(1.0, 0.15 - x) == math.copysign(1.0, Fw)  # positive Fw pushes back


def test_gravity_slides_a_heavy_vertical_load() -> None:
    heavy = dataclasses.replace(P, cylinder=dataclasses.replace(P.cylinder, mass=2.0))
    up = NonlinearPlant(dataclasses.replace(heavy, alpha=math.pi / 2), DT)
    run(up, 0.0, 200)
    assert up.x > 0.16  # m g = 19.6 N > 12 N breakaway, toward extension
    light = NonlinearPlant(dataclasses.replace(P, alpha=math.pi / 2), DT)
    run(light, 0.0, 200)
    assert light.x == 0.15  # m g = 9.8 N is held by stiction


def test_constant_command_gives_a_near_constant_velocity() -> None:
    plant = NonlinearPlant(P, DT)
    plant.reset(0.01)
    states = run(plant, 0.3e5, 500)
    v = [s[1] for s in states[250:500]]  # after the regulator lag (30 ms) and the viscous pole (25 ms)
    print(f"u = 0.3 bar: v = {min(v):.4f} .. {max(v):.4f} m/s")
    assert 0.2 < min(v)
    assert max(v) - min(v) < 0.005 * max(v)
    assert states[-1][0] < 0.2


@pytest.mark.parametrize("u, end", [(6e5, 0.3), (-6e5, 0.0)])
def test_end_stops_hold(u: float, end: float) -> None:
    plant = NonlinearPlant(P, DT)
    run(plant, u, 1000)
    assert plant.states == (end, 0.0, 0.0)
    fed, vented = (plant.p1, plant.p2) if u > 0 else (plant.p2, plant.p1)
    assert fed == pytest.approx(P.p_supply - 1500, rel=1e-4)  # regulator at its clamp minus the dead band
    assert vented == pytest.approx(P_ATM, rel=1e-4)
    assert plant.measure().x == end


def test_full_commands_slamming_into_the_stops() -> None:
    plant = NonlinearPlant(P, DT)
    lo = hi = P_ATM
    v_max = 0.0
    for i in range(2000):
        plant.step(6e5 if (i // 250) % 2 == 0 else -6e5)
        x, v, a = plant.states
        assert all(math.isfinite(q) for q in (x, v, a, plant.p1, plant.p2))
        assert 0.0 <= x <= 0.3
        lo, hi = min(lo, plant.p1, plant.p2), max(hi, plant.p1, plant.p2)
        v_max = max(v_max, abs(v))
    print(f"slam: p in [{lo:.0f}, {hi:.0f}] Pa, |v| <= {v_max:.2f} m/s")
    assert lo >= 0.95 * P_ATM
    assert hi <= P.p_supply
    assert 3.0 < v_max < 6.0  # the choked exhaust limit C rho0 R T0 / S2 is 4.3 m/s


def test_acceleration_is_the_force_balance() -> None:
    plant = NonlinearPlant(P, DT)
    plant.reset(0.02)
    states = run(plant, 1.5e5, 120)
    for k in range(20, 110, 10):
        fd = (states[k + 1][1] - states[k - 1][1]) / (2 * DT)
        assert states[k][2] == pytest.approx(fd, abs=0.02 * max(abs(fd), 1.0))


def test_regulator_lag_and_valve_switch() -> None:
    plant = NonlinearPlant(P, DT)
    run(plant, 2e5, 30)  # one time constant
    assert plant.p_r == pytest.approx((2e5 - 1500) * (1 - math.exp(-1)), rel=1e-9)
    assert plant.valve is Valve.A
    plant.step(-500.0)  # inside the hysteresis band: valve holds, the regulator is asked for 0
    assert plant.valve is Valve.A and plant.y == 1.0
    plant.step(-2e5)
    assert plant.valve is Valve.B
    assert plant.y == pytest.approx(1.0 - DT / P.valve_switch_time)  # spool on its way
    run(plant, -2e5, 5)
    assert plant.y == 0.0


def sine_tracking(substeps: int) -> list[float]:
    """A stiff P loop on a 1.6 Hz, 10 cm sine: reversals, stick and both pressure regimes."""
    plant = NonlinearPlant(dataclasses.replace(P, substeps=substeps), DT)
    xs = []
    for i in range(1500):
        ref = 0.15 + 0.1 * math.sin(2 * math.pi * 1.6 * i * DT)
        plant.step(max(-6e5, min(6e5, 3e6 * (ref - plant.x))))
        xs.append(plant.x)
    return xs


def test_halving_the_substep_changes_the_trajectory_little() -> None:
    x5, x10, x20 = sine_tracking(5), sine_tracking(10), sine_tracking(20)
    d1 = max(abs(a - b) for a, b in zip(x5, x10))
    d2 = max(abs(a - b) for a, b in zip(x10, x20))
    print(f"max |x| change: 5 -> 10 substeps {d1 * 1e3:.3f} mm, 10 -> 20 substeps {d2 * 1e3:.3f} mm")
    assert d2 < 0.5e-3  # on a 0.2 m peak-to-peak motion
    assert d2 < 0.75 * d1  # converging (first order: about half)


# --- the linearisation -------------------------------------------------------------------------

def test_linearisation_near_the_worked_default() -> None:
    lin = mid_stroke_linearisation(P)
    ref = AxisModel().linear()
    assert lin.A == pytest.approx(ref.A, rel=1e-12)  # normalised to the paper's m V10 r
    errs = {k: (getattr(lin, k) / lin.A) / (getattr(ref, k) / ref.A) - 1 for k in ("K1", "B", "C", "K2")}
    print(f"relative errors at v0 = {V0_DEFAULT} m/s: "
          + ", ".join(f"{k}/A {e:+.1%}" for k, e in errs.items()))
    print(f"plant: {lin.natural_frequency / 2 / math.pi:.2f} Hz, zeta {lin.damping:.2f}, "
          f"K1/C {lin.velocity_gain * 1e5:.2f} m/s/bar; model: {ref.natural_frequency / 2 / math.pi:.2f} Hz, "
          f"zeta {ref.damping:.2f}, K1/C {ref.velocity_gain * 1e5:.2f} m/s/bar")
    # Gain and stiffness within 25 %: inside the 40 % gain error MDSC is asked to absorb.
    assert abs(errs["K1"]) < 0.25
    assert abs(errs["C"]) < 0.25
    # Damping within a factor 2: the plant's includes the expansion term k S1 v0 / V1 and the
    # valve's real flow-pressure slope, which the worked default's K_Ca = 5e-8 does not.
    assert 0.5 < 1 + errs["B"] < 2.0


def test_linearisation_depends_on_the_speed_as_a_valve_does() -> None:
    rows = [linearise(P, v0) for v0 in (0.5, 1.0, 2.0, 3.0, 4.0)]
    for r in rows:
        c = r.coefficients
        print(f"v0 = {r.v0:.1f} m/s: p_r {r.p_r / 1e5:.2f} bar, {c.natural_frequency / 2 / math.pi:5.1f} Hz, "
              f"zeta {c.damping:.2f}, K1/C {c.velocity_gain * 1e5:.2f} m/s/bar, "
              f"cancelled {r.cancelled.real:.0f} vs zero {r.zero:.0f} 1/s")
    gains = [r.coefficients.velocity_gain for r in rows]
    # Below the choked exhaust limit the velocity gain falls as the valve throttles, from
    # S1 / K_v (the viscous limit, the valve no restriction) toward zero.
    assert all(a > b for a, b in zip(gains, gains[1:]))
    assert gains[0] < P.cylinder.S1 / P.K_v
    assert gains[0] > 0.9 * P.cylinder.S1 / P.K_v


def test_linearisation_agrees_with_the_simulated_small_signal_gain() -> None:
    params = dataclasses.replace(P, regulator_deadband=0.0, regulator_tau=1e-4)
    lin = linearise(params)
    c = lin.coefficients

    def velocity_after(dp: float, dF: float) -> float:
        plant = NonlinearPlant(params, DT)
        plant.reset(0.02)
        plant.v, plant.p1, plant.p2, plant.p_r = lin.v0, lin.p1, lin.p2, lin.p_r
        run(plant, lin.p_r + dp, 60, dF)  # to x = 0.14 m; the steady state does not depend on x
        return plant.v

    v_op = velocity_after(0.0, 0.0)
    assert v_op == pytest.approx(lin.v0, rel=1e-3)  # a true equilibrium of (v, p1, p2)
    dp, dF = 2000.0, 2.0
    gain = (velocity_after(dp, 0.0) - v_op) / dp
    force = -(velocity_after(0.0, dF) - v_op) / dF
    print(f"K1/C: simulated {gain:.4e}, linearised {c.K1 / c.C:.4e}; "
          f"K2/C: simulated {force:.4e}, linearised {c.K2 / c.C:.4e}")
    assert gain == pytest.approx(c.K1 / c.C, rel=0.05)
    assert force == pytest.approx(c.K2 / c.C, rel=0.05)


def test_linearisation_needs_motion() -> None:
    plant = NonlinearPlant(P, DT)
    with pytest.raises(ValueError, match="v0"):
        operating_point(plant, 0.0)
    with pytest.raises(ValueError, match="operating point"):
        operating_point(plant, 10.0)  # beyond the choked exhaust speed
