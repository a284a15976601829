"""The safety supervisor on its own: each check trips with its code and level, on the edge."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.messages import Status
from hal.rig import Sample
from pneuservo.config.loader import load_section
from pneuservo.control.base import OutputLimits
from pneuservo.daemon.supervisor import BLOCKS_RESET, FaultCode, FaultLevel, SafetyConfig, Supervisor
from pneuservo.errors import ConfigError

DT = 0.001
F, L = FaultCode, FaultLevel
QUIET = SafetyConfig(stuck_time=0.0)  # the constant test sample would otherwise be a stuck sensor


def good(**kw) -> Sample:
    s = Sample(x=0.15, p1=2e5, p2=2e5, seq=0, status=Status.NONE, t=0.0, age=0.0, fresh=True, valid=True)
    return dataclasses.replace(s, **kw)


def run(sup: Supervisor, n: int, t0: float = 0.0, sample: Sample | None = None, **kw):
    """n cycles of check(); returns the faults returned, in order."""
    s = sample or good()
    args = dict(x_ref=s.x, x1=s.x, x2=0.0, x3=0.0, u=0.0, enabled=True)
    args.update(kw)
    got = []
    for k in range(n):
        rec = sup.check(t0 + k * DT, s, **args)
        if rec is not None:
            got.append(rec)
    return got


def test_healthy_cycles_raise_nothing():
    sup = Supervisor(QUIET, DT)
    assert run(sup, 2000, overruns=0) == []
    assert sup.history == [] and sup.active == set()


@pytest.mark.parametrize("sample_kw, code, level, value", [
    ({"age": 0.0101}, F.SENSOR_STALE, L.DISABLE, 0.0101),
    ({"valid": False, "x": 0.1501}, F.SENSOR_RANGE, L.DISABLE, 0.1501),
    ({"x": math.nan}, F.SENSOR_RANGE, L.DISABLE, None),
    ({"p1": 7.6e5}, F.PRESSURE, L.DISABLE, 7.6e5),
    ({"p2": 8e5}, F.PRESSURE, L.DISABLE, 8e5),
    ({"x": 0.0019}, F.END_POSITION, L.STOP, 0.0019),
    ({"x": 0.2981}, F.END_POSITION, L.STOP, 0.2981),
    ({"status": Status.WATCHDOG}, F.DSP_WATCHDOG, L.DISABLE, 0.0),
    ({"status": Status.SENSOR_FAULT}, F.DSP_SENSOR_FAULT, L.DISABLE, 0.0),
    ({"status": Status.OVERPRESSURE}, F.DSP_OVERPRESSURE, L.DISABLE, 0.0),
    ({"status": Status.END_STOP}, F.DSP_END_STOP, L.STOP, 0.0),
    ({"status": Status.CMD_REJECTED}, F.DSP_CMD_REJECTED, L.WARNING, 0.0),
])
def test_each_sample_check_trips_once_with_code_and_level(sample_kw, code, level, value):
    sup = Supervisor(QUIET, DT)
    run(sup, 10)  # healthy first: the DSP flags are edges after start-up
    s = good(**sample_kw)
    got = run(sup, 50, t0=0.01, sample=s, x_ref=0.15, x1=0.15)
    assert [r.code for r in got] == [code]  # one record for a persisting cause, not one per cycle
    rec = got[0]
    assert rec.level is level and rec.t == pytest.approx(0.01)
    assert rec.message and "\n" not in rec.message
    if value is not None:
        assert rec.value == pytest.approx(value)
    assert code in sup.active
    run(sup, 1, t0=0.1)  # the cause goes: the condition clears
    assert code not in sup.active and len(sup.history) == 1


def test_thresholds_are_exclusive_limits():
    cfg = QUIET
    sup = Supervisor(cfg, DT)
    assert run(sup, 5, sample=good(age=cfg.sensor_timeout, p1=cfg.p_max, x=cfg.x_min - cfg.x_margin)) == []


def test_following_error_needs_its_time():
    cfg = dataclasses.replace(QUIET, following_error=0.01, following_time=0.1)
    sup = Supervisor(cfg, DT)
    assert run(sup, 99, x_ref=0.15 + 0.0101) == []  # 98 ms beyond: not yet
    assert run(sup, 50, t0=0.099, x_ref=0.14, enabled=False) == []  # disabled: never, timer reset
    got = run(sup, 200, t0=0.2, x_ref=0.15 - 0.0101)
    assert [r.code for r in got] == [F.FOLLOWING_ERROR]
    assert got[0].t == pytest.approx(0.2 + 0.1) and got[0].level is L.DISABLE
    assert got[0].value == pytest.approx(-0.0101)


def test_stuck_reading_only_while_enabled():
    sup = Supervisor(SafetyConfig(stuck_time=0.5), DT)
    assert run(sup, 1000, enabled=False) == []
    got = run(sup, 600, t0=1.0)
    assert [r.code for r in got] == [F.SENSOR_STUCK] and got[0].t == pytest.approx(1.5)
    sup2 = Supervisor(SafetyConfig(stuck_time=0.5), DT)
    got = []
    for k in range(2000):  # a live reading (noise of one resolution step) never trips
        s = good(x=0.15 + 1e-5 * (k % 2))
        got += [r for r in [sup2.check(k * DT, s, 0.15, 0.15, 0, 0, 0, 0, True)] if r]
    assert got == []


def test_not_finite_estimates_and_command():
    sup = Supervisor(QUIET, DT)
    got = run(sup, 3, x2=math.inf)
    assert [(r.code, r.value) for r in got] == [(F.NOT_FINITE, 1.0)]
    sup = Supervisor(QUIET, DT)
    assert run(sup, 3, u=math.nan, enabled=False) == []  # u is not computed while disabled
    got = run(sup, 3, t0=1.0, u=math.nan)
    assert [(r.code, r.value, r.level) for r in got] == [(F.NOT_FINITE, 2.0, L.DISABLE)]


def test_overrun_rate_over_a_sliding_window():
    cfg = dataclasses.replace(QUIET, overrun_max=20, overrun_window=1.0)
    sup = Supervisor(cfg, DT)
    total = 0
    for k in range(5000):  # one overrun every 60 ms: about 17 per second, under the limit
        total += k % 60 == 0
        assert sup.check(k * DT, good(), 0.15, 0.15, 0, 0, 0, total, True) is None
    got = []
    for k in range(5000, 5030):  # a storm: one per cycle
        total += 1
        rec = sup.check(k * DT, good(), 0.15, 0.15, 0, 0, 0, total, True)
        got += [rec] if rec else []
    assert [r.code for r in got] == [F.OVERRUN_RATE] and got[0].level is L.STOP
    assert 20 < got[0].value <= 40
    # a quiet window later the count has drained and the condition clears
    run(sup, 1, t0=7.0, overruns=total)
    assert F.OVERRUN_RATE not in sup.active


def test_start_up_reboot_flag_is_not_a_fault_but_a_later_reboot_is():
    sup = Supervisor(QUIET, DT)
    assert run(sup, 100, sample=good(status=Status.REBOOTED)) == []
    run(sup, 10, t0=0.1)
    got = run(sup, 10, t0=0.2, sample=good(status=Status.REBOOTED))
    assert [(r.code, r.level) for r in got] == [(F.DSP_REBOOTED, L.DISABLE)]


def test_heartbeat_and_dsp_fault_inputs():
    sup = Supervisor(dataclasses.replace(QUIET, heartbeat_timeout=0.35), DT)
    assert run(sup, 5, heartbeat_age=math.nan) == []  # unknown: off
    assert run(sup, 5, heartbeat_age=0.35) == []
    got = run(sup, 5, heartbeat_age=0.36, dsp_fault=3)
    assert {r.code for r in sup.history} == {F.DSP_HEARTBEAT, F.DSP_FAULT}
    assert got[0].level is L.DISABLE
    assert [r.code for r in sup.blocking(BLOCKS_RESET)] == [F.DSP_HEARTBEAT]


def test_most_severe_of_simultaneous_faults_is_returned_all_are_recorded():
    sup = Supervisor(QUIET, DT)
    run(sup, 2)
    got = run(sup, 1, t0=1.0, sample=good(status=Status.CMD_REJECTED | Status.END_STOP, age=0.5))
    assert got[0].code is F.SENSOR_STALE
    assert {r.code for r in sup.history} == {F.SENSOR_STALE, F.DSP_END_STOP, F.DSP_CMD_REJECTED}


def test_clamp_and_slew():
    sup = Supervisor(SafetyConfig(slew_rate=1e8), DT, OutputLimits(u_min=-2e5, u_max=3e5))
    us = [sup.clamp_and_slew(6e5, DT) for _ in range(5)]
    assert us == pytest.approx([1e5, 2e5, 3e5, 3e5, 3e5])  # 1e5 Pa per ms, then the clamp
    assert sup.clamp_and_slew(-6e5, DT) == pytest.approx(2e5)
    sup.reset_output(0.0)
    assert sup.clamp_and_slew(-6e5, 0.0005) == pytest.approx(-5e4)
    assert sup.clamp_and_slew(-1.0e4, DT) == pytest.approx(-1.0e4)  # inside the band: unchanged
    assert sup.clamp_and_slew(math.nan, DT) == 0.0 and sup.u_prev == 0.0
    assert sup.clamp_and_slew(math.inf, DT) == pytest.approx(1e5)


def test_target_refusal_reason():
    sup = Supervisor(SafetyConfig(x_min=0.005, x_max=0.295), DT)
    assert sup.refuse_target("move", 0.295) == ""
    assert sup.refuse_target("move", 0.4) == (
        "move: position 0.4 m is outside the software end positions [0.005, 0.295] m")


def test_history_is_bounded_and_counted():
    sup = Supervisor(QUIET, DT)
    for k in range(300):
        sup.record(k * DT, F.RIG_ERROR, "x")
    assert len(sup.history) == 256 and sup.count == 300 and sup.history[-1].t == pytest.approx(0.299)
    assert sup.record(0, 999, "unknown").code is F.INTERNAL


@pytest.mark.parametrize("data, msg", [
    ({"x_min": 0.2, "x_max": 0.1}, "safety.x_max: must be greater than x_min (0.2 m)"),
    ({"slew_rate": 0}, "safety.slew_rate: must be > 0 Pa/s, got 0.0"),
    ({"following_level": "warn"}, "safety.following_level: must be one of stop, disable, got 'warn'"),
    ({"sensor_timout": 0.1}, "safety.sensor_timout: unknown key (did you mean 'sensor_timeout'?)"),
])
def test_config_refusals_are_one_line(data, msg):
    with pytest.raises(ConfigError) as exc:
        load_section(SafetyConfig, data, "test.yaml", "safety")
    assert msg in str(exc.value) and "\n" not in str(exc.value)


def test_a_recovery_band_holds_its_start_and_narrows_once_inside():
    sup = Supervisor(QUIET, DT)
    sup.band_from(0.0005)  # enabled 4.5 mm below x_min (5 mm): a recovery
    assert sup.recovering
    assert run(sup, 50, sample=good(x=0.0005)) == []  # where it was enabled: no fault
    sup.configure(QUIET)  # a reload keeps the recovery's band
    assert run(sup, 50, t0=0.1, sample=good(x=0.003)) == [] and sup.recovering  # coming in
    assert run(sup, 50, t0=0.2, sample=good(x=0.006)) == [] and not sup.recovering  # inside: normal band
    got = run(sup, 10, t0=0.3, sample=good(x=0.0019))  # back out past x_min - x_margin: the check's edge
    assert [r.code for r in got] == [F.END_POSITION]
    sup = Supervisor(QUIET, DT)
    sup.band_from(0.0005)
    got = run(sup, 10, sample=good(x=0.0005 - 0.0031))  # further out than its start by x_margin
    assert [r.code for r in got] == [F.END_POSITION]
    assert "outside the recovery band [-0.0025, " in got[0].message  # the band that tripped
    sup.band_from(0.15)  # an enable inside: no recovery
    assert not sup.recovering
    sup = Supervisor(dataclasses.replace(QUIET, x_margin=0.0), DT)
    sup.band_from(0.0005)  # no margin: the band still reaches RECOVERY_SLACK (1 mm) past the start
    assert run(sup, 50, sample=good(x=0.0005 - 0.0009)) == []
    assert [r.code for r in run(sup, 5, t0=0.1, sample=good(x=0.0005 - 0.0011))] == [F.END_POSITION]
