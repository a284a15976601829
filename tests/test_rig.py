"""hal.rig.Rig on the in-process backend: one sample in, one command out per cycle, in simulated time."""

from __future__ import annotations

import dataclasses
import math
import warnings

import pytest

from hal.drivers import open_link
from hal.drivers.inproc import InprocLink, open_inproc
from hal.messages import DspState, Inject, InjectKind, Status, Valve
from hal.rig import Rig, RigState
from pneuservo import config
from pneuservo.errors import CommandError, RigError


@pytest.fixture(scope="module")
def cfg():
    return config.load()


@pytest.fixture
def rig(cfg):
    r = Rig(open_inproc(cfg, seed=1), cfg.rig)
    yield r
    r.close()


def active(rig: Rig) -> Rig:
    rig.read()
    rig.configure()
    rig.activate()
    return rig


def test_lifecycle_refuses_commands_unless_active(rig):
    dsp = rig.link.dsp
    with pytest.raises(CommandError, match="unconfigured"):
        rig.write(1e5)
    rig.configure()
    assert rig.state == RigState.INACTIVE
    with pytest.raises(CommandError, match="inactive"):
        rig.write(1e5)  # ros2_control's gap: inactive hardware must not take commands
    rig.activate()
    rig.write(1e5)
    rig.read()
    assert dsp.state == DspState.ACTIVE and dsp.voltage == pytest.approx(1e5 / 6e5 * 10)
    rig.deactivate()
    rig.read()
    assert rig.state == RigState.INACTIVE and dsp.state == DspState.SAFE and dsp.voltage == 0.0
    with pytest.raises(CommandError):
        rig.write(1e5)
    with pytest.raises(CommandError, match="not unconfigured"):
        rig.configure()


def test_configure_hands_the_dsp_its_watchdog_and_safe_valve(cfg):
    rig_cfg = dataclasses.replace(cfg.rig, watchdog_timeout=0.02, valve=dataclasses.replace(cfg.rig.valve, safe="A"))
    with Rig(open_inproc(dataclasses.replace(cfg, rig=cfg.rig), seed=2), rig_cfg) as rig:
        rig.configure()
        dsp = rig.link.dsp
        assert dsp.watchdog_ticks == 20 and dsp.safe_valve == Valve.A and dsp.valve == Valve.A


def test_one_consistent_sample_per_cycle(rig):
    active(rig)
    seqs, ts = [], []
    for _ in range(500):
        s = rig.read()
        rig.write(0.0)
        assert s.fresh and s.frames == 1 and s.lost == 0 and s.age == 0.0 and s.valid
        seqs.append(s.seq)
        ts.append(s.t)
    assert seqs == list(range(seqs[0], seqs[0] + 500))
    assert ts[-1] - ts[0] == pytest.approx(0.499)  # simulated time: one period per cycle
    assert 0.0 < s.x < 0.3 and s.p1 > 9e4 and s.p2 > 9e4
    assert rig.sample is s  # updated in place: nothing allocated per cycle for the sample


def test_u_becomes_valve_and_regulator_voltage(rig):
    active(rig)
    dsp = rig.link.dsp
    for u, valve, volts in [(3e5, Valve.A, 5.0), (500.0, Valve.A, 500 / 6e5 * 10), (-500.0, Valve.A, 0.0),
                            (-3e4, Valve.B, 0.5), (9e5, Valve.A, 10.0)]:
        rig.write(u)
        rig.read()
        assert dsp.valve == valve and dsp.voltage == pytest.approx(volts)


def test_the_command_moves_the_piston(rig):
    active(rig)
    x0 = rig.read().x
    for _ in range(200):
        rig.read()
        rig.write(5e4)
    x1 = rig.sample.x
    for _ in range(300):
        rig.read()
        rig.write(-5e4)
    assert x1 > x0 + 0.02 and rig.sample.x < x1 - 0.02


def test_lost_frames_are_all_accounted_for(rig):
    active(rig)
    rig.link.send(Inject(InjectKind.LOSS, 0.3))
    first = rig.read().seq
    received = lost = 0
    for _ in range(3000):
        s = rig.read()
        rig.write(0.0)
        received += s.frames
        lost += s.lost
    assert received + lost == s.seq - first
    assert 0.25 < lost / (received + lost) < 0.35 and rig.stats["lost"] == lost


def test_dsp_status_heartbeat_and_faults_reach_the_rig(rig):
    for _ in range(1000):
        rig.read()
    assert rig.link.dsp.pc_heartbeats == 10  # the rig's own heartbeat at 10 Hz
    assert rig.dsp_heartbeat.state == DspState.SAFE and rig.dsp_heartbeat.uptime == pytest.approx(1.0)
    active(rig)
    rig.write(1e5)
    for _ in range(200):
        rig.read()  # no commands: the watchdog trips
    assert rig.dsp_status.watchdog_trips == 1 and rig.dsp_status.flags & Status.WATCHDOG
    assert rig.sample.status & Status.WATCHDOG
    assert [f.code for f in rig.faults] == [1]


def test_sensor_silence_makes_the_rig_go_safe_and_raise(rig, cfg):
    active(rig)
    dsp = rig.link.dsp
    rig.read()
    rig.write(2e5)
    rig.link.send(Inject(InjectKind.SILENCE))
    with pytest.raises(RigError, match="no sensor frame for 2[01].0 ms"):
        for _ in range(100):
            rig.read()
            rig.write(2e5)
    assert rig.state == RigState.INACTIVE and rig.stats["timeouts"] == 1
    assert dsp.voltage == 0.0 and dsp.valve == Valve[cfg.rig.valve.safe]  # the safe command got there


def test_out_of_range_readings_are_flagged(rig):
    rig.link.send(Inject(InjectKind.RANGE, duration=0.005))
    bad = [rig.read() for _ in range(5)][-1]
    assert not bad.valid and bad.status & Status.SENSOR_FAULT and rig.stats["out_of_range"] == 5
    for _ in range(3):
        rig.read()
    assert rig.sample.valid


def test_a_reboot_is_not_counted_as_lost_frames_and_the_dsp_is_reconfigured(cfg):
    rig_cfg = dataclasses.replace(cfg.rig, watchdog_timeout=0.2)
    with Rig(open_inproc(dataclasses.replace(cfg, rig=rig_cfg), seed=5), dataclasses.replace(rig_cfg,
             watchdog_timeout=0.03)) as rig:
        rig.configure()
        dsp = rig.link.dsp
        for _ in range(200):
            rig.read()
        rig.link.send(Inject(InjectKind.REBOOT))
        assert dsp.watchdog_ticks == 30
        for _ in range(200):
            rig.read()
        assert rig.stats["reboots"] == 1 and rig.stats["lost"] == 0
        assert rig.sample.seq < 200 and rig.dsp_heartbeat.uptime < 0.2
        assert dsp.watchdog_ticks == 30  # rebooted to its own default (200), then the rig's DspConfig again


def test_nan_command_is_refused_and_outputs_go_safe(rig):
    active(rig)
    rig.write(2e5)
    rig.read()
    with pytest.raises(CommandError, match="nan"):
        rig.write(math.nan)
    rig.read()
    assert rig.state == RigState.INACTIVE and rig.link.dsp.voltage == 0.0


def test_close_is_safe_twice_and_leaves_the_dsp_safe(cfg):
    link = open_inproc(cfg, seed=3)
    dsp = link.dsp
    with Rig(link, cfg.rig) as rig:
        active(rig)
        rig.write(3e5)
        rig.read()
        assert dsp.voltage == 5.0
    assert dsp.voltage == 0.0 and dsp.state == DspState.SAFE
    assert rig.closed and link.closed
    rig.close()
    with pytest.raises(RigError, match="closed"):
        rig.read()


def test_a_leaked_rig_warns(cfg):
    rig = Rig(open_inproc(cfg, seed=4), cfg.rig)
    with pytest.warns(ResourceWarning, match="Rig was not closed"):
        rig.__del__()
    assert rig.closed


def test_the_registry_opens_the_in_process_backend_by_default(cfg):
    assert cfg.rig.backend == "sim"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        link = open_link(cfg.rig, role="pc")
        assert isinstance(link, InprocLink)
        with Rig(link, cfg.rig) as rig:
            assert rig.read().fresh
    with pytest.raises(ValueError, match="PC's end"):
        InprocLink.from_config(cfg.rig, role="dsp")


def test_the_in_process_rig_offers_no_prefetch(rig):
    """Its poll steps the emulated DSP: taken early, the sample would be older than the read."""
    assert not rig.can_prefetch


class _Deaf(InprocLink):
    """The in-process link with a transmitter that fails once told to (``failing``): every send
    raises in the driver, as a CAN controller whose frames nobody acknowledges; frames still arrive."""

    failing = False

    def _send_raw(self, unit):
        if self.failing:
            raise OSError("no acknowledgement (provoked)")
        super()._send_raw(unit)


def test_sends_that_fail_on_every_cycle_are_a_bus_fault_after_the_fault_time(cfg):
    """hal.rig: bus errors in every read for rig.e2e.fault_time raise BusFault(209) while ACTIVE,
    and the rig is INACTIVE after it; a failed send before that is only counted."""
    from hal.drivers.inproc import EmulatedDSP
    from hal.rig import BUS_ERROR, BusFault

    link = _Deaf(EmulatedDSP(cfg, seed=1), "pc")
    rig = active(Rig(link, cfg.rig))
    try:
        for _ in range(20):
            rig.read()
            rig.write(1e5)
        link.failing = True
        t0 = rig.clock()
        with pytest.raises(BusFault, match=r"bus errors for \d+ ms \(rig.e2e.fault_time 50 ms\)") as exc:
            for _ in range(200):
                rig.read()
                rig.write(1e5)
        assert exc.value.code == BUS_ERROR
        waited = rig.clock() - t0
        assert cfg.rig.e2e.fault_time < waited <= cfg.rig.e2e.fault_time + 2 * cfg.loop.period
        assert rig.state == RigState.INACTIVE and rig.link.stats["tx_errors"] > 40
    finally:
        link.failing = False
        rig.close()
