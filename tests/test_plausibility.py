"""Plausible sensor data and the instability detector, on the in-process rig in simulated time.

Every time bound is asserted from the cycle the injection was sent (or the gains were set)
to the cycle the fault was recorded, and the outputs are checked safe at that cycle.
"""

from __future__ import annotations

import pytest

from hal.messages import InjectKind
from pneuservo.daemon.drive import DriveState
from pneuservo.daemon.plausibility import JumpFilter, OscillationDetector, StuckDetector
from pneuservo.daemon.supervisor import FaultCode
from test_drive import Bench, bench  # noqa: F401  (the fixture, shared)  # the loop's cycle on the real in-process rig

F = FaultCode
S = DriveState


def fault_time(b: Bench, code: FaultCode) -> float:
    recs = [r for r in b.drive.faults if r.code is code]
    assert recs, f"no {code.name}: {[r.code.name for r in b.drive.faults]}"
    return recs[0].t


def test_one_frame_jump_is_rejected_counted_and_u_does_not_follow(bench):
    b = bench().enabled()
    b.run(200)
    n0 = len(b.log)
    b.inject(InjectKind.JUMP, 0.02, 0.001)
    b.run(100)
    assert b.drive.status()["position_rejected"] == 1
    assert b.drive.faults == [] and b.drive.state is S.ENABLED
    us = [row[3] for row in b.log[n0 - 50:]]
    assert max(us) - min(us) < 2e4  # Pa: u stays where holding needs it (4.3e5 when taken)
    assert max(abs(row[1] - 0.15) for row in b.log[n0 + 5:]) < 1e-3  # the piston did not move


def test_persistent_jump_faults_106_within_four_periods(bench):
    b = bench().enabled()
    b.inject(InjectKind.JUMP, 0.02)
    out = b.run(100, until=lambda o: o.state is S.FAULT)
    assert out.state is S.FAULT and out.fault == F.POSITION_JUMP and not out.active
    dt = b.cfg.loop.period
    # jump_count = 3 rejected readings in a row, the first in the period of the injection
    assert b.since(F.POSITION_JUMP) <= b.cfg.safety.jump_count * dt + 1e-9
    assert max(b.safe_after()) <= (b.cfg.safety.jump_count + 1) * dt + 1e-9
    rec = b.drive.faults[-1]
    assert rec.value == pytest.approx(0.02, abs=1e-3) and "position_jump" in rec.message
    # the reading is believed after reset-fault: the operator says the jump is real
    b.cmd("reset-fault")
    b.run(50)
    assert b.drive.state is S.DISABLED and abs(b.drive.x - b.rig.sample.x) < 1e-9


def test_jump_filter_allows_the_axis_speed_and_missed_periods():
    jf = JumpFilter(0.006, 3, 0.001)
    assert jf.accept(0.0, 0.10) and jf.accept(0.001, 0.1059)  # 5.9 m/s: plausible
    assert not jf.accept(0.002, 0.1120) and jf.rejected == 1  # 6.1 mm in one period
    assert jf.accept(0.003, 0.1170)  # two periods since the last believed: 11.1 mm allowed
    assert not jf.persists
    for k in range(3):
        assert not jf.accept(0.005 + k * 0.001, 0.2)
    assert jf.persists and jf.rejected == 4
    off = JumpFilter(0.0, 3, 0.001)
    assert off.accept(0.0, 0.0) and off.accept(0.001, 1.0)


@pytest.mark.parametrize("spec", ["ramp:slope=0.05", "sine:amplitude=0.02,frequency=2",
                                  "move:distance=0.05,vmax=0.2,amax=2,jmax=50"])
def test_stuck_sensor_while_moving_faults_103_within_50_ms(bench, spec):
    b = bench().enabled()
    b.cmd("trajectory", spec=spec)
    b.run(100)  # well into the motion
    b.inject(InjectKind.STUCK)
    out = b.run(300, until=lambda o: o.state is S.FAULT)
    assert out.state is S.FAULT and out.fault == F.SENSOR_STUCK and not out.active
    assert b.since(F.SENSOR_STUCK) <= 0.050
    assert max(b.safe_after()) <= 0.050 + b.dt


def test_stuck_detector_needs_the_reference_to_travel():
    st = StuckDetector(0.5, 0.03, 0.001)
    dt = 0.001
    # held reference: an unchanged reading is not stuck before rest_time
    assert not any(st.update(k * dt, 0.1, True, True, 0.0, dt) for k in range(400))
    st2 = StuckDetector(0.5, 0.03, 0.001)
    got = [st2.update(k * dt, 0.1, True, True, 0.1, dt) for k in range(40)]
    assert got.index(True) == 30  # 30 ms unchanged while the reference travelled 3 mm


def test_oscillation_of_unstable_gains_faults_405_within_150_ms(bench):
    b = bench().enabled()
    t_set = b.t
    b.cmd("gains", kind="mdsc", values={"k1": 1.0e6}, force=True)
    lim, band = b.cfg.controller.limits, b.cfg.safety.oscillation_band
    onset = []  # the limit cycle grows out of the noise: it starts when u first reaches a limit
    # pushing toward a reference more than the band away (u_raw chatters at its limits before)

    def started(o) -> bool:
        e, u = o.x_ref - b.drive.x, b.drive.u_raw
        if not onset and u in (lim.u_min, lim.u_max) and u * e > 0 and abs(e) > band:
            onset.append(b.t - b.dt)
        return o.state is S.FAULT

    out = b.run(1000, until=started)
    assert out.state is S.FAULT and out.fault == F.OSCILLATION and not out.active
    assert fault_time(b, F.OSCILLATION) - onset[0] <= 0.150
    assert fault_time(b, F.OSCILLATION) - t_set <= 0.5
    assert F.FOLLOWING_ERROR not in [r.code for r in b.drive.faults]


def test_oscillation_detector_swings_and_the_two_sided_following_error():
    det = OscillationDetector(0.002, 4, 0.15, 0.02)
    dt = 0.001
    lim = (-6e5, 6e5)
    # one swing toward the reference and one back (a step and its overshoot): no fault
    seq = [(0.05, 6e5)] * 20 + [(-0.003, -6e5)] * 20 + [(0.0, 0.0)] * 200
    assert not any(det.update(k * dt, e, u, *lim, True) for k, (e, u) in enumerate(seq))
    # u at its limit while it pushes away from the reference is no swing (chatter in a step)
    seq = [(-0.05, 6e5 if k % 2 else -6e5) for k in range(100)]
    assert not any(det.update(1 + k * dt, e, u, *lim, True) for k, (e, u) in enumerate(seq))
    det.reset()
    # a limit cycle: four swings 30 ms apart
    hits = [det.update(2 + k * dt, (0.003 if (k // 30) % 2 == 0 else -0.003),
                       (6e5 if (k // 30) % 2 == 0 else -6e5), *lim, True) for k in range(150)]
    assert hits.index(True) == 90
    det.reset()
    # the error beyond +-20 mm on both sides within the window
    seq = [(0.03, 0.0)] * 10 + [(0.0, 0.0)] * 50 + [(-0.03, 0.0)]
    got = [det.update(3 + k * dt, e, u, *lim, True) for k, (e, u) in enumerate(seq)]
    assert got[-1] and not any(got[:-1])
