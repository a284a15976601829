"""hal.sim.dsp: the emulated DSP, stepped tick by tick in simulated time (no clock, no bus)."""

from __future__ import annotations

import math
import statistics

import pytest

from hal.messages import (CommandFrame, DspConfig, DspState, DspStatus, Fault, Heartbeat, Inject, InjectKind,
                          SensorFrame, Status, Valve)
from hal.sim.dsp import EmulatedDSP, FaultCode
from pneuservo import config
from pneuservo.plant.nonlinear import NonlinearPlant


@pytest.fixture(scope="module")
def cfg():
    return config.load()


def run(dsp: EmulatedDSP, n: int, cmd: CommandFrame | None = None) -> list:
    out = []
    for _ in range(n):
        if cmd is not None:
            cmd.seq += 1
            dsp.on_message(cmd)
        out.extend(dsp.tick())
    return out


def frames(msgs: list) -> list[SensorFrame]:
    return [m for m in msgs if type(m) is SensorFrame]


def of(msgs: list, kind: type) -> list:
    return [m for m in msgs if type(m) is kind]


def test_streams_one_frame_per_tick_and_status_at_10_Hz(cfg):
    dsp = EmulatedDSP(cfg, seed=1)
    assert isinstance(dsp.plant, NonlinearPlant)  # the nonlinear plant by default
    out = run(dsp, 1000)
    fr = frames(out)
    assert [f.seq for f in fr] == list(range(1000))
    assert len(of(out, Heartbeat)) == 10 and len(of(out, DspStatus)) == 10
    assert all(s.state == DspState.SAFE for s in of(out, DspStatus))
    assert fr[0].status & Status.REBOOTED and not fr[200].status & Status.REBOOTED
    assert fr[-1].x == pytest.approx(0.15, abs=1e-3)  # at rest at mid stroke
    assert fr[-1].p1 == pytest.approx(101325, abs=3000)
    assert dsp.voltage == 0.0 and dsp.valve == Valve.B  # safe outputs until commanded


@pytest.mark.parametrize("valve, sign", [(Valve.A, 1), (Valve.B, -1)])
def test_commands_move_the_piston_the_commanded_way(cfg, valve: Valve, sign: int):
    dsp = EmulatedDSP(cfg, seed=2)
    x0 = dsp.plant.states[0]
    run(dsp, 200, CommandFrame(0, 1.0, valve))  # 1 V = 0.6 bar
    assert dsp.state == DspState.ACTIVE and dsp.voltage == 1.0 and dsp.valve == valve
    assert dsp.plant.p_r == pytest.approx(6e4, rel=0.1)  # the regulator followed the calibration
    assert sign * (dsp.plant.states[0] - x0) > 0.01


def test_watchdog_puts_outputs_safe_exactly_at_the_timeout_and_reports_it(cfg):
    dsp = EmulatedDSP(cfg, seed=3)
    run(dsp, 100, CommandFrame(0, 2.0, Valve.A))
    dsp.on_message(CommandFrame(200, 2.0, Valve.A))  # the last command, between two ticks
    t_cmd = dsp.t
    out = []
    while dsp.state == DspState.ACTIVE:
        assert dsp.voltage == 2.0 and dsp.valve == Valve.A
        out.extend(dsp.tick())
    assert dsp.t - t_cmd == pytest.approx(cfg.rig.watchdog_timeout)
    assert dsp.state == DspState.SAFE and dsp.voltage == 0.0 and dsp.valve == Valve[cfg.rig.valve.safe]
    assert of(out, Fault) == [Fault(FaultCode.WATCHDOG, pytest.approx(cfg.rig.watchdog_timeout))]
    assert frames(out)[-1].status & Status.WATCHDOG and not frames(out)[-2].status & Status.WATCHDOG
    out = run(dsp, 100)
    assert all(f.status & Status.WATCHDOG for f in frames(out))
    st = of(out, DspStatus)[-1]
    assert st.watchdog_trips == 1 and st.flags & Status.WATCHDOG and st.fault_code == FaultCode.WATCHDOG
    # A valid command clears it and the DSP runs again.
    run(dsp, 1, CommandFrame(500, 1.0, Valve.A))
    assert dsp.state == DspState.ACTIVE and not dsp.flags & Status.WATCHDOG


def test_watchdog_timeout_and_safe_valve_from_a_config_message(cfg):
    dsp = EmulatedDSP(cfg, seed=3)
    dsp.on_message(DspConfig(0.010, Valve.A))
    run(dsp, 10, CommandFrame(0, 2.0, Valve.B))
    run(dsp, 8)
    assert dsp.state == DspState.ACTIVE and dsp.valve == Valve.B
    run(dsp, 1)  # 10 ms after the last command arrived (before the 10th tick)
    assert dsp.state == DspState.SAFE and dsp.valve == Valve.A and dsp.voltage == 0.0


@pytest.mark.parametrize("bad", [
    CommandFrame(1, 10.5, Valve.A), CommandFrame(1, -0.1, Valve.A), CommandFrame(1, math.nan, Valve.A),
    CommandFrame(1, math.inf, Valve.B), CommandFrame(1, 2.0, 7),
])
def test_out_of_range_commands_are_counted_reported_and_never_applied(cfg, bad: CommandFrame):
    dsp = EmulatedDSP(cfg, seed=4)
    run(dsp, 10, CommandFrame(0, 1.0, Valve.A))
    out = []
    for _ in range(30):  # only bad commands: the old one stays, then the watchdog trips
        dsp.on_message(bad)
        out.extend(dsp.tick())
        if dsp.state == DspState.ACTIVE:
            assert dsp.voltage == 1.0 and dsp.valve == Valve.A
    assert dsp.rx_bad == 30
    assert frames(out)[0].status & Status.CMD_REJECTED
    faults = of(out, Fault)
    assert faults[0].code == FaultCode.CMD_RANGE  # once per status period, not per frame
    assert len([f for f in faults if f.code == FaultCode.CMD_RANGE]) == 1
    out = run(dsp, 100)
    assert dsp.state == DspState.SAFE and dsp.voltage == 0.0
    assert of(out, DspStatus)[-1].rx_bad == 30


def test_disable_returns_to_safe(cfg):
    dsp = EmulatedDSP(cfg, seed=5)
    run(dsp, 10, CommandFrame(0, 3.0, Valve.A))
    run(dsp, 1, CommandFrame(20, 3.0, Valve.A, enable=False))
    assert dsp.state == DspState.SAFE and dsp.voltage == 0.0 and dsp.valve == Valve.B
    assert dsp.watchdog_trips == 0


def test_loss_drops_that_fraction_and_seq_shows_every_gap(cfg):
    dsp = EmulatedDSP(cfg, seed=6)
    dsp.inject(Inject(InjectKind.LOSS, 0.3))
    fr = frames(run(dsp, 2000))
    assert 0.25 < 1 - len(fr) / 2000 < 0.35
    assert fr[-1].seq - fr[0].seq + 1 - len(fr) == 2000 - len(fr) - fr[0].seq - (1999 - fr[-1].seq)
    assert all(f.status & Status.INJECTED for f in fr)
    dsp.inject(Inject(InjectKind.CLEAR))
    assert len(frames(run(dsp, 100))) == 100


def test_delay_holds_frames_back_in_order_then_flushes(cfg):
    dsp = EmulatedDSP(cfg, seed=7)
    dsp.inject(Inject(InjectKind.DELAY, 0.010, duration=0.1))
    seqs = []
    for _ in range(200):
        seqs.append([f.seq for f in frames(dsp.tick())])
    assert seqs[:9] == [[]] * 9
    assert seqs[10] == [0] and seqs[50] == [40]  # 10 periods late
    flat = [s for tick in seqs for s in tick]
    assert flat == list(range(len(flat))) and flat[-1] == 199  # in order, none lost, flushed


def test_stuck_sensor_freezes_the_position_while_the_piston_moves(cfg):
    dsp = EmulatedDSP(cfg, seed=8)
    run(dsp, 10, CommandFrame(0, 0.5, Valve.A))
    dsp.inject(Inject(InjectKind.STUCK, duration=0.1))
    fr = frames(run(dsp, 100, CommandFrame(10, 0.5, Valve.A)))
    assert len({f.x for f in fr}) == 1 and dsp.plant.states[0] - fr[0].x > 0.005
    fr = frames(run(dsp, 10, CommandFrame(200, 0.5, Valve.A)))
    assert fr[-1].x == pytest.approx(dsp.plant.states[0], abs=1e-4)


def test_noise_burst_adds_that_much_position_noise(cfg):
    dsp = EmulatedDSP(cfg, seed=9)
    quiet = statistics.pstdev(f.x for f in frames(run(dsp, 500)))
    dsp.inject(Inject(InjectKind.NOISE, 1e-3, duration=0.5))
    noisy = statistics.pstdev(f.x for f in frames(run(dsp, 500)))
    assert quiet < 2e-5 and noisy == pytest.approx(1e-3, rel=0.15)
    assert statistics.pstdev(f.x for f in frames(run(dsp, 500))) < 2e-5  # the burst ended


def test_silence_sends_nothing_and_the_watchdog_still_runs(cfg):
    dsp = EmulatedDSP(cfg, seed=10)
    run(dsp, 10, CommandFrame(0, 1.0, Valve.A))
    dsp.inject(Inject(InjectKind.SILENCE, duration=0.2))
    assert run(dsp, 200) == []
    assert dsp.state == DspState.SAFE and dsp.watchdog_trips == 1
    fr = frames(run(dsp, 10))
    assert fr[0].seq == 210  # the DSP kept sampling: the gap is visible


def test_out_of_range_readings_latch_a_fault_until_reset(cfg):
    dsp = EmulatedDSP(cfg, seed=11)
    run(dsp, 10, CommandFrame(0, 1.0, Valve.A))
    dsp.inject(Inject(InjectKind.RANGE, duration=0.01))
    out = run(dsp, 20, CommandFrame(10, 1.0, Valve.A))
    f = frames(out)[0]
    assert f.x > cfg.rig.position.x_max and f.p1 < cfg.rig.pressure.p_min
    assert f.status & Status.SENSOR_FAULT
    assert dsp.state == DspState.FAULT and dsp.voltage == 0.0
    assert of(out, Fault)[0].code == FaultCode.SENSOR_RANGE
    run(dsp, 50, CommandFrame(30, 1.0, Valve.A))  # readings fine again, still latched
    assert dsp.state == DspState.FAULT and dsp.voltage == 0.0
    dsp.on_message(DspConfig(0.05, Valve.B, reset_fault=True))
    run(dsp, 2, CommandFrame(100, 1.0, Valve.A))
    assert dsp.state == DspState.ACTIVE and dsp.voltage == 1.0


def test_reboot_goes_silent_then_restarts_its_count(cfg):
    dsp = EmulatedDSP(cfg, seed=12)
    dsp.on_message(DspConfig(0.2, Valve.A))
    run(dsp, 300, CommandFrame(0, 1.0, Valve.A))
    dsp.inject(Inject(InjectKind.REBOOT))
    assert dsp.voltage == 0.0
    reboot_ticks = round(cfg.rig.reboot_time / cfg.loop.period)
    assert run(dsp, reboot_ticks - 1, CommandFrame(1000, 3.0, Valve.A)) == []  # deaf and silent
    out = run(dsp, 150)
    fr = frames(out)
    assert fr[0].seq == 0 and fr[0].status & Status.REBOOTED
    assert dsp.state == DspState.SAFE and dsp.voltage == 0.0
    assert Fault(FaultCode.REBOOT, 1.0) in out
    assert of(out, Heartbeat)[0].uptime == pytest.approx(0.1)
    # Power-on defaults again: the PC has to send its DspConfig anew.
    assert dsp.watchdog_ticks == round(cfg.rig.watchdog_timeout / dsp.dt) and dsp.safe_valve == Valve.B


def test_external_forces_impulse_step_sine_and_clear(cfg):
    dsp = EmulatedDSP(cfg, seed=13)
    dsp.inject(Inject(InjectKind.IMPULSE, 50.0, duration=0.02))
    forces = []
    for _ in range(30):
        dsp.tick()
        forces.append(dsp.plant.Fw)
    assert forces[:20] == [50.0] * 20 and forces[20:] == [0.0] * 10
    dsp.inject(Inject(InjectKind.STEP, -20.0))
    dsp.inject(Inject(InjectKind.SINE, 5.0, frequency=2.5))
    for k in range(1, 401):
        dsp.tick()
        assert dsp.plant.Fw == pytest.approx(-20.0 + 5.0 * math.sin(2 * math.pi * 2.5 * k * dsp.dt))
    dsp.inject(Inject(InjectKind.CLEAR))
    dsp.tick()
    assert dsp.plant.Fw == 0.0


def test_force_impulse_moves_the_resting_piston(cfg):
    """The paper's Fig. 11 disturbance: a force impulse on a piston held by chamber pressure."""
    runs = []
    for impulse in (0.0, 150.0):
        dsp = EmulatedDSP(cfg, seed=14)
        run(dsp, 300, CommandFrame(0, 0.2, Valve.A))
        dsp.inject(Inject(InjectKind.IMPULSE, impulse, duration=0.05))
        run(dsp, 100, CommandFrame(1000, 0.2, Valve.A))
        runs.append(dsp.plant.states[0])
    assert runs[0] - runs[1] > 1e-3  # a positive Fw opposes extension


def test_same_seed_same_frames(cfg):
    a, b = EmulatedDSP(cfg, seed=15), EmulatedDSP(cfg, seed=15)
    for d in (a, b):
        d.inject(Inject(InjectKind.LOSS, 0.2))
    assert frames(run(a, 300, CommandFrame(0, 1.0, Valve.A))) == frames(run(b, 300, CommandFrame(0, 1.0, Valve.A)))


@pytest.mark.parametrize("bad", [Inject(InjectKind.DELAY, math.nan), Inject(InjectKind.DELAY, 5.0),
                                 Inject(InjectKind.NOISE, 1e-3, duration=-1.0), Inject(16, 1.0),
                                 Inject(InjectKind.OVERPRESSURE, 0.0), Inject(InjectKind.COMMAND_LOSS, 1.5),
                                 Inject(InjectKind.SINE, 5.0, frequency=math.inf)])
def test_bad_injections_are_counted_and_ignored(cfg, bad: Inject):
    dsp = EmulatedDSP(cfg, seed=16)
    dsp.on_message(bad)
    assert dsp.rx_bad == 1 and dsp.until == [0] * len(InjectKind)
    assert len(frames(run(dsp, 20))) == 20


# -- the injections the fault report needs, each with the tick it was taken at --------------

def events(dsp: EmulatedDSP) -> list[tuple[int, str]]:
    out = list(dsp.events)
    dsp.events.clear()
    return out


def test_overpressure_trips_the_dsps_pressure_switch_and_latches(cfg):
    dsp = EmulatedDSP(cfg, seed=20)
    cmd = CommandFrame(0, 1.0, Valve.A)
    run(dsp, 50, cmd)
    events(dsp)
    t0 = dsp.ticks
    dsp.on_message(Inject(InjectKind.OVERPRESSURE, 1.1 * cfg.rig.overpressure, duration=0.01))
    out = run(dsp, 1, cmd)
    assert frames(out)[0].p1 == pytest.approx(1.1 * cfg.rig.overpressure)
    assert frames(out)[0].status & Status.OVERPRESSURE
    assert dsp.state == DspState.FAULT and dsp.voltage == 0.0 and dsp.valve == dsp.safe_valve
    assert of(out, Fault) == [Fault(FaultCode.OVERPRESSURE, pytest.approx(1.1 * cfg.rig.overpressure))]
    assert events(dsp) == [(t0, "inject overpressure"), (t0 + 1, "state FAULT")]
    run(dsp, 50, cmd)  # the reading is back, the switch stays latched
    assert dsp.state == DspState.FAULT and dsp.flags & Status.OVERPRESSURE
    dsp.on_message(DspConfig(0.05, Valve.B, reset_fault=True))
    assert dsp.state == DspState.SAFE and not dsp.flags & Status.OVERPRESSURE


def test_overpressure_below_the_switch_only_reads_high(cfg):
    dsp = EmulatedDSP(cfg, seed=21)
    cmd = CommandFrame(0, 1.0, Valve.A)
    run(dsp, 10, cmd)
    dsp.on_message(Inject(InjectKind.OVERPRESSURE, 0.9 * cfg.rig.overpressure, duration=0.005))
    out = frames(run(dsp, 10, cmd))
    assert [f.p1 == pytest.approx(0.9 * cfg.rig.overpressure) for f in out] == [True] * 5 + [False] * 5
    assert dsp.state == DspState.ACTIVE and not any(f.status & Status.OVERPRESSURE for f in out)


def test_end_stop_switch_is_a_flag_for_its_duration(cfg):
    dsp = EmulatedDSP(cfg, seed=22)
    cmd = CommandFrame(0, 1.0, Valve.A)
    run(dsp, 10, cmd)
    dsp.on_message(Inject(InjectKind.END_STOP, duration=0.003))
    out = frames(run(dsp, 6, cmd))
    assert [bool(f.status & Status.END_STOP) for f in out] == [True] * 3 + [False] * 3
    assert dsp.state == DspState.ACTIVE  # the PC decides: it quick-stops


def test_position_jump_offsets_the_reading_only(cfg):
    dsp = EmulatedDSP(cfg, seed=23)
    run(dsp, 10)
    x = dsp.plant.states[0]
    dsp.on_message(Inject(InjectKind.JUMP, 0.02, duration=0.001))
    out = frames(run(dsp, 2))
    assert out[0].x - x == pytest.approx(0.02, abs=1e-4) and out[1].x == pytest.approx(x, abs=1e-4)
    assert out[0].status & Status.INJECTED


def test_dead_heartbeat_task_keeps_the_sensor_stream(cfg):
    dsp = EmulatedDSP(cfg, seed=24)
    dsp.on_message(Inject(InjectKind.HEARTBEAT, duration=0.5))
    out = run(dsp, 1000)
    assert len(frames(out)) == 1000 and len(of(out, DspStatus)) == 10
    assert len(of(out, Heartbeat)) == 5  # the last 0.5 s only


def test_command_loss_trips_the_watchdog_from_the_injection(cfg):
    dsp = EmulatedDSP(cfg, seed=25)
    cmd = CommandFrame(0, 1.0, Valve.A)
    run(dsp, 20, cmd)
    events(dsp)
    t0 = dsp.ticks
    dsp.on_message(Inject(InjectKind.COMMAND_LOSS, 1.0, duration=0.2))
    run(dsp, 100, cmd)
    assert dsp.state == DspState.SAFE and dsp.watchdog_trips == 1
    ev = events(dsp)
    assert ev[0] == (t0, "inject command_loss") and ev[1][1] == "state SAFE"
    assert ev[1][0] - (t0 - 1) == round(cfg.rig.watchdog_timeout / dsp.dt)  # from the last command heard
    run(dsp, 150, cmd)
    assert dsp.state == DspState.ACTIVE  # commands heard again


def test_safe_request_is_an_event(cfg):
    dsp = EmulatedDSP(cfg, seed=26)
    run(dsp, 5, CommandFrame(0, 1.0, Valve.A))
    events(dsp)
    run(dsp, 3, CommandFrame(10, 0.0, Valve.B, enable=False))
    assert events(dsp) == [(5, "safe request"), (5, "state SAFE")]
