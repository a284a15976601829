"""The split of u into (regulator set pressure, valve), control.md section 1."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.messages import Valve
from pneuservo.actuation import ValveSelector, set_pressure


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
