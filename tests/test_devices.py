"""hal.devices: calibrations, clamping, range checks and the valve's safe position, in SI."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.config import PositionConfig, PressureConfig, RegulatorConfig, RigConfig, ValveConfig
from hal.devices import PositionSensor, PressureSensor, Regulator, Valve
from hal.messages import Valve as V
from pneuservo import config
from pneuservo.errors import ConfigError


def test_regulator_default_calibration_is_0_10_V_for_0_6_bar():
    reg = Regulator(RegulatorConfig())
    assert reg.voltage(0.0) == 0.0
    assert reg.voltage(3e5) == pytest.approx(5.0)
    assert reg.voltage(6e5) == pytest.approx(10.0)
    assert reg.pressure(2.5) == pytest.approx(1.5e5)
    assert reg.safe_voltage == 0.0


def test_regulator_clamps_both_ways_and_maps_nan_to_no_pressure():
    reg = Regulator(RegulatorConfig(v_min=1.0, v_max=5.0, p_min=0.0, p_max=4e5))
    assert reg.voltage(-1e5) == 1.0
    assert reg.voltage(9e5) == 5.0
    assert reg.voltage(math.nan) == 1.0
    assert reg.pressure(0.0) == 0.0
    assert reg.pressure(12.0) == 4e5
    assert reg.voltage(2e5) == pytest.approx(3.0)
    assert reg.accepts(3.0) and not reg.accepts(5.01) and not reg.accepts(0.5) and not reg.accepts(math.nan)


@given(p=st.floats(0.0, 6e5))
def test_regulator_calibration_round_trips(p: float):
    reg = Regulator(RegulatorConfig(v_min=0.5, v_max=9.5, p_min=0.0, p_max=6e5))
    assert reg.pressure(reg.voltage(p)) == pytest.approx(p, abs=1e-6)


@given(u=st.floats(-1e7, 1e7, allow_nan=False))
def test_regulator_never_leaves_its_range(u: float):
    reg = Regulator(RegulatorConfig())
    assert 0.0 <= reg.voltage(u) <= 10.0
    assert 0.0 <= reg.pressure(u / 1e5) <= 6e5


def test_sensors_apply_scale_offset_and_range():
    pos = PositionSensor(PositionConfig(scale=1.01, offset=-0.001, x_min=0.0, x_max=0.3))
    assert pos.convert(0.1) == pytest.approx(0.1 * 1.01 - 0.001)
    assert pos.in_range(0.0) and pos.in_range(0.3) and not pos.in_range(0.31) and not pos.in_range(math.nan)
    pr = PressureSensor(PressureConfig(scale=2.0, offset=1e3, p_min=5e4, p_max=1e6))
    assert pr.convert(1e5) == pytest.approx(2.01e5)
    assert pr.in_range(1e5) and not pr.in_range(4e4) and not pr.in_range(1.1e6)


def test_valve_hysteresis_and_safe_position():
    valve = Valve(ValveConfig(safe="B", hysteresis=2000.0))
    assert valve.safe == V.B
    assert valve.select(500.0) == V.B  # inside the band: stays at the safe start position
    assert valve.select(1001.0) == V.A
    assert valve.select(-900.0) == V.A  # inside the band: no chatter
    assert valve.set_pressure(-900.0, V.A) == 0.0  # and no pressure against the command
    assert valve.select(-1001.0) == V.B
    assert valve.set_pressure(-1001.0, V.B) == 1001.0
    valve.select(5e4)
    valve.reset()
    assert valve.select(0.0) == V.B


@pytest.mark.parametrize("override, message", [
    ("rig.regulator.v_max=-1", "rig.regulator.v_max: must be greater than v_min"),
    ("rig.regulator.p_max=0", "rig.regulator.p_max: must be > 0"),
    ("rig.position.x_max=-0.01", "rig.position.x_max: must be greater than x_min"),
    ("rig.pressure.scale=0", "rig.pressure.scale: must be > 0"),
    ("rig.valve.safe=C", "rig.valve.safe: must be one of A, B"),
    ("rig.sensor_timeout=0", "rig.sensor_timeout: must be > 0"),
])
def test_device_config_errors_are_one_line_naming_the_key(override: str, message: str):
    with pytest.raises(ConfigError) as exc:
        config.load(overrides=[override])
    text = str(exc.value)
    assert message in text and "\n" not in text


def test_default_rig_config_loads():
    assert config.load().rig == RigConfig()
