"""The split of u into (regulator set pressure, valve), control.md section 1."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.messages import Valve
from pneuservo.actuation import Holding, ValveSelector, set_pressure


def test_hysteresis_holds_inside_the_band_and_switches_outside() -> None:
    sel = ValveSelector(2000.0)  # switches at +-1000 Pa
    seq = [(500.0, Valve.A), (-999.0, Valve.A), (-1000.0, Valve.A), (-1001.0, Valve.B),
           (0.0, Valve.B), (999.0, Valve.B), (1000.5, Valve.A), (-3e5, Valve.B), (3e5, Valve.A)]
    for u, expected in seq:
        assert sel.select(u) is expected, u


def test_initial_position_and_reset() -> None:
    sel = ValveSelector(2000.0, initial=Valve.B)
    assert sel.select(0.0) is Valve.B
    sel.select(5000.0)
    sel.reset(Valve.B)
    assert sel.select(900.0) is Valve.B


def test_zero_band_switches_on_sign() -> None:
    sel = ValveSelector(0.0)
    assert sel.select(1e-9) is Valve.A
    assert sel.select(0.0) is Valve.A
    assert sel.select(-1e-9) is Valve.B


def test_negative_hysteresis_is_refused() -> None:
    with pytest.raises(ValueError, match="hysteresis"):
        ValveSelector(-1.0)


def test_set_pressure_never_pushes_the_wrong_way() -> None:
    assert set_pressure(2.5e5, Valve.A) == 2.5e5
    assert set_pressure(-2.5e5, Valve.B) == 2.5e5
    # Inside the band the valve may still sit on the other side: no pressure then.
    assert set_pressure(-800.0, Valve.A) == 0.0
    assert set_pressure(800.0, Valve.B) == 0.0


@given(st.lists(st.floats(-7e5, 7e5), min_size=1, max_size=200), st.floats(0.0, 1e4))
def test_valve_changes_only_beyond_half_band(us: list[float], h: float) -> None:
    sel = ValveSelector(h)
    prev = sel.valve
    for u in us:
        v = sel.select(u)
        if v is not prev:
            assert abs(u) > h / 2
            assert (v is Valve.A) == (u > 0)
        p = set_pressure(u, v)
        assert p >= 0.0
        assert p <= abs(u)
        # The force the regulator makes through the valve has the sign of u, or is zero.
        signed = p if v is Valve.A else -p
        assert signed * u >= 0.0
        prev = v


def test_dwell_blocks_a_switch_until_it_has_passed() -> None:
    sel = ValveSelector(0.0, dwell=0.005)
    assert sel.select(1.0, 0.001) is Valve.A and sel.switchings == 0
    assert sel.select(-1.0, 0.001) is Valve.B and sel.switchings == 1  # free at once after reset
    for _ in range(4):
        assert sel.select(1.0, 0.001) is Valve.B  # 1-4 ms after the switch
    assert sel.select(1.0, 0.001) is Valve.A and sel.switchings == 2  # 5 ms: the dwell is over
    # The command applied while the dwell holds the valve on B: nothing that pushes toward A.
    assert sel.apply(-5e4, 0.001) == 0.0 or sel.valve is Valve.B


def test_holding_keeps_the_side_and_lets_go_outside_the_band() -> None:
    sel, hold = ValveSelector(2000.0), Holding(band=1e-4, settle=0.003)
    flags = [hold.update(0.001, 5e-5, True) for _ in range(4)]
    assert flags == [False, False, True, True]  # 3 ms inside the band, the reference at rest
    assert sel.apply(5e4, 0.001) == 5e4
    assert sel.apply(-5e4, 0.001, hold=True) == 0.0 and sel.valve is Valve.A  # held: no switch
    # the error leaves the band: a reading or two outside is noise, 3 ms (settle) outside a move
    assert [hold.update(0.001, 1.5e-4, True) for _ in range(3)] == [True, True, False]
    assert sel.apply(-5e4, 0.001, hold=False) == -5e4 and sel.valve is Valve.B
    assert [hold.update(0.001, 5e-5, True) for _ in range(3)] == [False, False, True]  # settle inside again
    assert hold.update(0.001, 2e-4, True) and hold.update(0.001, 5e-5, True)  # one sample out: still held
    assert hold.update(0.001, 5e-5, False) is False  # the reference moves: at once
    assert [hold.update(0.001, 5e-5, True) for _ in range(3)][-1]
    assert hold.update(0.001, 2.5e-4, True) is False  # past twice the band (a step, a push): at once


def test_dwell_below_the_spool_time_is_refused() -> None:
    from pneuservo import config as config_mod
    from pneuservo.errors import ConfigError

    with pytest.raises(ConfigError, match=r"rig\.valve\.dwell: 0\.002 s is below the spool time 0\.005 s"):
        config_mod.load(None, ["rig.valve.dwell=0.002"])


@given(st.lists(st.tuples(st.floats(-7e5, 7e5), st.floats(-3e-4, 3e-4), st.booleans()), min_size=1, max_size=300),
       st.floats(0.0, 5e4), st.sampled_from([0.0, 0.002, 0.005]), st.sampled_from([0.0, 1e-4]))
def test_batch_selector_is_the_scalar_one_per_column(rows, h, dwell, band) -> None:
    import numpy as np

    from pneuservo.actuation import ValveSelectorBatch

    sel, hold = ValveSelector(h, dwell=dwell), Holding(band, 0.002)
    batch = ValveSelectorBatch([h, h], [dwell, dwell], [band, band], [0.002, 0.002], 2)
    for u, S1, rest in rows:
        ua = sel.apply(u, 0.001, hold.update(0.001, S1, rest))
        ub = batch.apply(np.array([u, u]), 0.001, np.array([S1, S1]), np.array([rest, rest]))
        assert ub[0] == ua and ub[1] == ua
        assert bool(batch.valve_a[0]) == (sel.valve is Valve.A)
    assert batch.switchings[0] == sel.switchings
