"""The drive on the real in-process rig (emulated DSP, nonlinear plant), in simulated time.

Each cycle is the loop's: s = rig.read(); out = drive.step(t, s, overruns);
rig.write(out.u) if out.active else rig.safe(). Faults are provoked through the DSP's
injections, broken doubles (a NaN controller, a link that drops heartbeats) or by the loop
misbehaving on purpose (not writing, overrunning). Fault times are measured from the tick
the DSP recorded for its injection (``Bench.since``), never from the cycle that saw the fault.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.drivers import open_link
from hal.drivers.inproc import InprocLink, open_inproc
from hal.sim.dsp import PRESSURES, EmulatedDSP
from hal.messages import DspState, Heartbeat, Inject, InjectKind
from hal.rig import Rig, RigState
from pneuservo.config.loader import load
from pneuservo.control.dsc import DSC
from pneuservo.daemon.commands import Command, make_command
from pneuservo.daemon.drive import Drive, DriveState
from pneuservo.daemon.reference import stop_distance
from pneuservo.daemon.supervisor import FaultCode, FaultLevel
from pneuservo.errors import CommandError, RigError
from pneuservo.sim import replace_path

F = FaultCode
S = DriveState


class Bench:
    """Rig + drive stepped like the loop steps them; ``log`` keeps (t, x, x_ref, u, state)."""

    def __init__(self, cfg=None, link=None, **paths) -> None:
        cfg = cfg or load()
        for path, value in paths.items():
            cfg = replace_path(cfg, path.replace("__", "."), value)
        self.cfg, self.dt = cfg, cfg.loop.period
        self.link = link or open_inproc(cfg)
        self.dsp = self.link.dsp
        self.rig = Rig(self.link, cfg.rig)
        self.rig.configure()
        self.rig.activate()
        self.drive = Drive(cfg, self.dt, rig=self.rig)
        self.k = 0
        self.overruns = 0
        self.writing = True
        self.t_inject = math.nan  # [s] the DSP's tick of the last injection (or of the loop's misdeed)
        self.log: list[tuple[float, float, float, float, DriveState]] = []

    @property
    def t(self) -> float:
        return self.k * self.dt

    def run(self, n: int, until=None):
        """n cycles, or until ``until(out)``; returns the last output (None after a RigError)."""
        out = None
        for _ in range(n):
            t = self.t
            self.k += 1
            try:
                s = self.rig.read()
            except RigError as exc:  # what the loop does with a sensor time-out
                self.drive.fault(t, F.RIG_ERROR, str(exc))
                self.rig.safe()
                out = None
                continue
            out = self.drive.step(t, s, self.overruns)
            if out.active:
                if self.writing:
                    self.rig.write(out.u)
            else:
                self.rig.safe()
            self.log.append((t, s.x, out.x_ref, out.u if out.active else 0.0, out.state))
            if until is not None and until(out):
                break
        return out

    def cmd(self, name: str, **args) -> dict:
        return self.drive.command(self.t, make_command(name, args))

    def inject(self, kind: InjectKind, magnitude: float = 0.0, duration: float = 0.0) -> None:
        self.link.send(Inject(kind, magnitude, duration))
        self.t_inject = next(tick for tick, what in reversed(self.dsp.events)
                             if what == "inject " + kind.name.lower()) * self.dt

    # Times on the DSP's clock: the cycle at drive time t reads (and writes in) DSP period t + dt.

    def since(self, code: FaultCode) -> float:
        """Seconds from the injection to the first record of ``code`` after it."""
        return next(r.t + self.dt for r in self.drive.faults
                    if r.code is code and r.t + self.dt > self.t_inject) - self.t_inject

    def safe_after(self) -> tuple[float, float]:
        """Seconds from the injection to the first safe output the loop wrote, and to the DSP's
        outputs safe (its state no longer ACTIVE)."""
        written = next(row[0] + self.dt for row in self.log if row[0] + self.dt > self.t_inject and
                       row[3] == 0.0 and row[4] is not S.ENABLED and row[4] is not S.QUICK_STOP)
        dsp = next(tick for tick, what in self.dsp.events
                   if tick * self.dt > self.t_inject and what in ("state SAFE", "state FAULT", "state BOOT"))
        return written - self.t_inject, dsp * self.dt - self.t_inject

    def enabled(self, settle: int = 300) -> "Bench":
        self.run(50)
        self.cmd("enable")
        self.run(settle)
        return self

    def codes(self) -> list[FaultCode]:
        return [r.code for r in self.drive.faults]

    def close(self) -> None:
        self.rig.close()


@pytest.fixture
def bench():
    benches: list[Bench] = []

    def make(*args, **kw) -> Bench:
        b = Bench(*args, **kw)
        benches.append(b)
        return b

    yield make
    for b in benches:
        b.close()


def max_du(log, start: int, stop: int) -> float:
    us = [row[3] for row in log[start:stop]]
    return max(abs(b - a) for a, b in zip(us, us[1:]))


# -- states and motion ----------------------------------------------------------------------

def test_init_then_disabled_with_safe_output(bench):
    b = bench()
    assert b.drive.state is S.INIT
    out = b.run(1)
    assert out.state is S.DISABLED and not out.active and out.u == 0.0
    assert out.valve == (1 if b.cfg.rig.valve.safe == "A" else -1)  # the safe position, not the law's last
    b.run(200)
    assert b.dsp.state == DspState.SAFE and b.drive.faults == []
    assert out.x_ref == pytest.approx(b.rig.sample.x)  # disabled: the reference follows the piston
    assert abs(out.x2) < 0.05  # the estimator runs while disabled


def test_open_link_registry_gives_the_same_drive(bench):
    cfg = load()
    b = bench(cfg, link=open_link(cfg.rig, "pc"))
    b.enabled()
    assert b.drive.state is S.ENABLED and b.dsp.state == DspState.ACTIVE


def test_enable_is_bumpless(bench):
    b = bench()
    b.run(100)
    x = b.rig.sample.x
    b.cmd("enable")
    out = b.run(1)
    assert out.state is S.ENABLED and out.active
    assert out.x_ref == x  # the reference starts at the measured position
    b.run(300)
    assert max(abs(row[3]) for row in b.log[100:]) < 3e4  # Pa: no kick at enable
    assert max(abs(row[1] - x) for row in b.log[100:]) < 1e-3  # the piston stays put


def test_move_reaches_target_and_reports_motion_done(bench):
    b = bench().enabled()
    res = b.cmd("move", position=0.25, tolerance=0.0005, dwell=0.05)
    assert res["mode"] == "move" and res["target"] == 0.25
    t_start, duration = b.t, res["duration"]
    out = b.run(3000, until=lambda o: o.motion_done)
    assert out.motion_done and out.state is S.ENABLED
    t_done = b.t - b.dt
    assert duration + 0.05 <= t_done - t_start < duration + 1.0
    assert abs(b.rig.sample.x - 0.25) <= 0.0005
    assert max(abs(row[1] - row[2]) for row in b.log) < 0.01  # following the S-curve closely
    assert max_du(b.log, 0, len(b.log)) <= 1e8 * b.dt * (1 + 1e-9)  # safety.slew_rate held
    assert b.drive.faults == []


def test_commands_refused_for_the_state_and_the_end_positions(bench):
    b = bench()
    b.run(50)
    with pytest.raises(CommandError, match="^move: drive is disabled, not enabled$"):
        b.cmd("move", position=0.1)
    b.cmd("enable")
    b.run(10)
    with pytest.raises(CommandError) as exc:
        b.cmd("move", position=0.4)
    assert str(exc.value) == "move: position 0.4 m is outside the software end positions [0.005, 0.295] m"
    with pytest.raises(CommandError, match="outside the software end positions"):
        b.cmd("trajectory", spec="sine:amplitude=0.2,frequency=1")
    assert b.drive.gen.mode.value == "hold"  # refusals change nothing
    b.drive.fault(b.t, F.RIG_ERROR, "test")
    with pytest.raises(CommandError, match="^enable: drive is fault: reset-fault first$"):
        b.cmd("enable")
    with pytest.raises(CommandError, match="^record: not a drive command$"):
        b.drive.command(b.t, make_command("record", {"action": "stop"}))


def test_trajectory_runs_relative_and_a_ramp_brakes_at_the_end_position(bench):
    b = bench().enabled()
    x0 = b.drive.gen.ref.x
    b.cmd("trajectory", spec="sine:amplitude=0.02,frequency=2")
    b.run(500)
    xs = [row[1] for row in b.log[-500:]]
    assert max(xs) - x0 == pytest.approx(0.02, abs=0.003) and x0 - min(xs) == pytest.approx(0.02, abs=0.003)
    b.cmd("trajectory", spec="ramp:slope=0.2")
    b.run(1500)
    ref = b.drive.gen.ref
    # braked in time, at the quick-stop rate, to a stop drive.brake_margin (5 mm) inside the end position
    assert 0.280 <= ref.x <= 0.290 and ref.v == 0.0
    assert max(row[1] for row in b.log) < 0.295 + 0.001 and abs(b.rig.sample.x - ref.x) < 0.001
    rec = b.drive.faults[-1]
    assert rec.code is F.REFERENCE_CLIPPED and rec.level is FaultLevel.WARNING
    assert b.drive.state is S.ENABLED


def test_quick_stop_during_a_move_stops_within_the_deceleration_distance(bench):
    b = bench(drive__quick_stop_deceleration=3.0, drive__quick_stop_jerk=300.0).enabled()
    b.cmd("move", position=0.29, vmax=0.4, amax=4.0, jmax=200.0)
    b.run(3000, until=lambda o: b.drive.gen.ref.v >= 0.4 - 1e-9)  # cruising
    v, ref_at, x_at = b.drive.gen.ref.v, b.drive.gen.ref.x, b.rig.sample.x
    b.cmd("quick-stop")
    t_stop, i = b.t, len(b.log)
    out = b.run(2000, until=lambda o: o.state is S.DISABLED)
    assert out.state is S.DISABLED and not out.active
    t_disabled = b.t - b.dt
    # the reference's stop, then the piston still for drive.dwell (the outputs go safe only then)
    t_ref = v / 3.0 + 3.0 / 300.0 + 0.002
    assert t_ref + b.cfg.drive.dwell - 0.002 <= t_disabled - t_stop <= t_ref + b.cfg.drive.stop_timeout
    d = stop_distance(v, 3.0, 300.0)  # 28.7 mm from 0.4 m/s
    ref_travel = max(row[2] for row in b.log[i:-1]) - ref_at
    assert d - 0.001 <= ref_travel <= d + 1e-4
    b.run(300)
    travel = max(row[1] for row in b.log[i:]) - x_at
    assert travel <= d + (ref_at - x_at) + 0.003  # the piston lags the reference a little
    assert b.rig.sample.x < 0.29 - 0.02  # it stopped well short of the target
    assert b.dsp.state == DspState.SAFE and b.drive.faults == []


# -- every supervisor check, provoked on the rig ------------------------------------------------

class NaNDSC(DSC):
    """A deliberately broken law: NaN after its 100th update."""

    n = 0

    def update(self, t, dt, x1, x2, x3, ref):
        self.n += 1
        return math.nan if self.n > 100 else super().update(t, dt, x1, x2, x3, ref)


def test_nan_from_the_controller_gives_safe_output_in_the_same_cycle(bench):
    b = bench()
    good = b.drive.controllers["dsc"]
    b.drive.controllers["dsc"] = NaNDSC(good.coeffs if hasattr(good, "coeffs") else b.cfg.axis.linear(),
                                        good.gains, good.limits)
    b.cmd("controller", kind="dsc")
    b.enabled(settle=0)
    out = b.run(500, until=lambda o: not o.active)
    assert b.drive.controllers["dsc"].n == 101  # the first NaN
    assert out.state is S.FAULT and out.fault == F.NOT_FINITE and out.u == 0.0
    assert b.drive.faults[-1].level is FaultLevel.DISABLE
    b.run(60)
    assert b.dsp.state == DspState.SAFE


def test_sensor_silence_then_recovery_through_reset(bench):
    b = bench().enabled()
    b.inject(InjectKind.SILENCE, duration=0.1)
    out = b.run(200, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.SENSOR_STALE and not out.active
    timeout = b.cfg.safety.sensor_timeout
    assert timeout < b.since(F.SENSOR_STALE) <= timeout + b.dt  # the first cycle the age exceeds it
    b.run(15)
    with pytest.raises(CommandError, match="^reset-fault: the cause persists: sensor stale"):
        b.cmd("reset-fault")
    b.run(150)
    assert b.codes()[:2] == [F.SENSOR_STALE, F.RIG_ERROR]  # the drive trips before the rig times out
    assert b.since(F.SENSOR_STALE) < b.since(F.RIG_ERROR) <= b.cfg.rig.sensor_timeout + b.dt
    written, dsp_safe = b.safe_after()
    assert written == dsp_safe == b.since(F.SENSOR_STALE)  # the DSP takes a safe request as it arrives
    b.cmd("reset-fault")
    assert b.drive.state is S.DISABLED
    assert b.rig.state is RigState.INACTIVE  # it went inactive on its own time-out
    b.cmd("enable")  # and enable re-arms it
    b.run(200)
    assert b.drive.state is S.ENABLED and b.dsp.state == DspState.ACTIVE


def test_stuck_sensor(bench):
    b = bench().enabled()
    b.inject(InjectKind.STUCK)
    out = b.run(1000, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.SENSOR_STUCK
    stuck = b.cfg.safety.stuck_time
    # the reading may have rested on its last value a few periods before the injection froze it
    assert stuck - 0.02 <= b.since(F.SENSOR_STUCK) <= stuck + b.dt and b.drive.faults[-1].value >= stuck


def test_out_of_range_reading_latches_on_both_sides_and_resets(bench):
    b = bench().enabled()
    b.inject(InjectKind.RANGE, duration=0.02)
    out = b.run(100, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.SENSOR_RANGE and not out.active
    assert b.since(F.SENSOR_RANGE) == pytest.approx(b.dt)  # the first frame that carries it
    assert b.safe_after() == pytest.approx((b.dt, b.dt))  # the DSP went safe on its own in that period
    b.run(100)
    assert b.dsp.state == DspState.FAULT  # the DSP latched it too
    assert F.DSP_SENSOR_FAULT in b.codes()
    assert b.since(F.DSP_SENSOR_FAULT) == pytest.approx(0.02 + b.dt)  # the reading is back, the DSP latched
    b.cmd("reset-fault")  # the reading is back in range; this also resets the DSP
    b.run(1)
    assert b.dsp.state == DspState.SAFE
    b.run(150)  # until the DSP's next status says so
    b.cmd("enable")
    b.run(100)
    assert b.drive.state is S.ENABLED


def test_force_step_past_the_following_error_limit(bench):
    b = bench(safety__following_error=0.005, safety__following_time=0.05,
              controller__limits=dataclasses.replace(load().controller.limits, u_min=-1e5, u_max=1e5)).enabled()
    b.inject(InjectKind.STEP, magnitude=150.0)  # a load toward chamber 1, more than 1 bar can hold
    out = b.run(1000, until=lambda o: o.state is S.FAULT)
    rec = b.drive.faults[-1]
    assert out.fault == F.FOLLOWING_ERROR and rec.level is FaultLevel.DISABLE
    # at least the 50 ms filter, and the error must first build up (measured: 0.1-0.2 s)
    assert 0.05 <= b.since(F.FOLLOWING_ERROR) <= 0.5
    assert rec.value > 0.005  # x_ref - x: pushed toward chamber 1
    assert b.drive.gen.ref.x - b.rig.sample.x > 0.005


def test_measured_end_position_quick_stops_to_disabled(bench):
    b = bench(safety__x_max=0.16, safety__following_error=0.1,
              controller__limits=dataclasses.replace(load().controller.limits, u_min=-1e5, u_max=1e5)).enabled()
    b.inject(InjectKind.STEP, magnitude=-150.0)  # pulls the rod out
    out = b.run(1000, until=lambda o: o.state is S.DISABLED)
    assert out.state is S.DISABLED and out.fault == F.END_POSITION and not out.active
    rec = b.drive.faults[0]
    assert rec.code is F.END_POSITION and rec.level is FaultLevel.STOP and rec.value > 0.163
    assert S.QUICK_STOP in [row[4] for row in b.log]


def test_pressure_limit(bench):
    b = bench(safety__p_max=1.3e5).enabled()
    b.inject(InjectKind.STEP, magnitude=-40.0)  # held by about 0.5 bar more in chamber 1
    out = b.run(1000, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.PRESSURE and b.drive.faults[-1].value > 1.3e5
    assert 0.0 < b.since(F.PRESSURE) <= 0.5  # the load must first raise the pressure


class NoHeartbeatLink(InprocLink):
    """A DSP whose heartbeat task died: sensor frames still come."""

    def poll(self, max_msgs: int = 64, reads: int | None = None):
        return [m for m in super().poll(max_msgs, reads) if type(m) is not Heartbeat]


def test_dsp_heartbeat_timeout(bench):
    cfg = load()
    b = bench(cfg, link=NoHeartbeatLink(EmulatedDSP(cfg)))
    out = b.run(1000, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.DSP_HEARTBEAT
    assert b.t == pytest.approx(cfg.safety.heartbeat_timeout, abs=0.003)


def test_loop_stall_trips_the_dsp_watchdog(bench):
    b = bench().enabled()
    b.writing = False  # the loop stops writing but keeps reading
    b.t_inject = b.dsp.t  # the DSP heard the last command in this period
    out = b.run(200, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.DSP_WATCHDOG
    assert b.dsp.watchdog_trips == 1
    assert b.since(F.DSP_WATCHDOG) == pytest.approx(b.cfg.rig.watchdog_timeout)


def test_overrun_storm_quick_stops(bench):
    b = bench().enabled()
    for _ in range(30):
        b.overruns += 1
        out = b.run(1)
    assert F.OVERRUN_RATE in b.codes() and b.drive.faults[-1].level is FaultLevel.STOP
    out = b.run(100, until=lambda o: o.state is S.DISABLED)
    assert out.state is S.DISABLED and not out.active


def test_dsp_reboot(bench):
    b = bench().enabled()
    b.inject(InjectKind.REBOOT)
    b.run(200)
    assert b.drive.state is S.FAULT and b.codes()[0] is F.SENSOR_STALE
    assert F.DSP_REBOOTED in b.codes()
    b.cmd("reset-fault")
    b.cmd("enable")
    b.run(100)
    assert b.drive.state is S.ENABLED and b.dsp.state == DspState.ACTIVE


class RaisingDSC(DSC):
    def update(self, t, dt, x1, x2, x3, ref):
        raise ZeroDivisionError("broken law")


def test_an_exception_in_the_update_is_an_internal_fault_not_a_crash(bench):
    b = bench().enabled()
    ctrl = b.drive.controllers["dsc"]
    b.drive.controllers["dsc"] = RaisingDSC(b.cfg.axis.linear(), ctrl.gains, ctrl.limits)
    b.cmd("controller", kind="dsc")
    out = b.run(1)
    assert out.state is S.FAULT and not out.active and out.fault == F.INTERNAL
    assert b.drive.faults[-1].message == "drive update failed: ZeroDivisionError: broken law"


def test_disable_gives_safe_output_and_reset_without_a_sample_waits_in_init(bench):
    b = bench().enabled()
    b.cmd("move", position=0.2)
    b.run(50)
    res = b.cmd("disable")
    assert res["state"] == "disabled"
    out = b.run(60)
    assert not out.active and b.dsp.state == DspState.SAFE
    with pytest.raises(CommandError, match="^move: drive is disabled"):
        b.cmd("move", position=0.1)
    fresh = bench()
    fresh.drive.fault(0.0, F.RIG_ERROR, "link down before the first frame")
    assert fresh.drive.state is S.FAULT
    assert fresh.cmd("reset-fault")["state"] == "init"
    assert fresh.run(1).state is S.DISABLED


# -- gains, controller switch, reload, history --------------------------------------------------

def test_gains_refused_with_the_reason_and_accepted_bumplessly(bench):
    b = bench().enabled(settle=500)
    before = b.drive.cfg.controller.mdsc
    # raw Commands: the drive validates on its own, over its current gains
    with pytest.raises(CommandError, match=r"^gains: mdsc\.k1: must be > 0"):
        b.drive.command(b.t, Command("gains", {"kind": "mdsc", "values": {"k1": -5.0}}))
    with pytest.raises(CommandError, match=r"^gains: controller\.mdsc\.tau2: filter time constant .* below two"):
        b.drive.command(b.t, Command("gains", {"kind": "mdsc", "values": {"tau2": 0.0015}}))
    with pytest.raises(CommandError, match=r"^gains: mdsc\.k9: unknown key \(known: k1, k2"):
        b.drive.command(b.t, Command("gains", {"kind": "mdsc", "values": {"k9": 1.0}}))
    assert b.drive.controller.gains == before
    i = len(b.log)
    b.run(200)
    quiet = max_du(b.log, i, i + 200)
    res = b.cmd("gains", kind="mdsc", values={"k1": 130.0, "k3": 80.0})
    assert res["gains"]["k1"] == 130.0 and b.drive.controller.gains.k1 == 130.0
    b.run(200)
    assert max_du(b.log, i + 199, i + 203) <= 2 * quiet + 2e3  # Pa: no step at the change
    assert b.drive.state is S.ENABLED


@pytest.mark.parametrize("kind", ["pid", "dsc", "ffopid"])
def test_controller_switch_is_bumpless(bench, kind):
    b = bench().enabled(settle=500)
    b.cmd("move", position=0.2)
    b.run(150)  # mid-move
    i = len(b.log)
    b.run(50)
    quiet = max_du(b.log, i, i + 50)
    b.cmd("controller", kind=kind)
    b.run(100)
    assert b.drive.kind == kind
    # No step at the change beyond either law's own cycle-to-cycle noise (FFOPID's, behind the
    # valve's hysteresis, reaches the supervisor's slew limit on its own).
    assert max_du(b.log, i + 49, i + 53) <= 3 * max(quiet, max_du(b.log, i + 54, i + 100)) + 5e3
    b.run(1500)
    assert abs(b.rig.sample.x - 0.2) <= 0.004 and b.drive.faults == []


def test_apply_config_reloads_gains_and_limits_but_not_the_kind(bench):
    b = bench().enabled()
    cfg = replace_path(b.cfg, "controller.mdsc.k1", 120.0)
    cfg = replace_path(cfg, "controller.kind", "pid")
    cfg = replace_path(cfg, "safety.x_max", 0.2)
    b.drive.apply_config(cfg)
    assert b.drive.kind == "mdsc" and b.drive.controller.gains.k1 == 120.0
    with pytest.raises(CommandError, match=r"outside the software end positions \[0.005, 0.2\] m"):
        b.cmd("move", position=0.25)
    b.run(100)
    assert b.drive.state is S.ENABLED and b.drive.faults == []


@pytest.mark.parametrize("x_min", [0.12, 0.25])
def test_a_reload_that_narrows_the_end_positions_past_the_piston_stops_it_where_it_stands(bench, x_min):
    """The end-position check (301, stop level) quick-stops the drive. The reference was
    clipped into the new end positions from the old move's base instead, and the controller
    drove the piston 70 mm at 2.25 m/s towards them before the stop disabled it."""
    b = bench().enabled()
    b.cmd("move", position=0.05)
    b.run(3000, until=lambda o: o.motion_done)
    b.run(300)
    x0, i = b.dsp.plant.x, len(b.log)
    b.drive.apply_config(replace_path(b.cfg, "safety.x_min", x_min))
    b.run(1500, until=lambda o: o.state is S.DISABLED)
    assert b.drive.state is S.DISABLED and b.drive.latched.code == F.END_POSITION
    refs = [row[2] for row in b.log[i:]]
    assert max(abs(r - x0) for r in refs) < 1e-3, max(refs)
    assert abs(b.dsp.plant.x - x0) < 2e-3 and F.REFERENCE_CLIPPED not in [f.code for f in b.drive.faults]


def test_fault_history_and_the_faults_command(bench):
    b = bench().enabled()
    b.inject(InjectKind.SILENCE, duration=0.05)
    b.run(200)
    b.cmd("reset-fault")
    b.cmd("enable")
    b.run(10)
    b.cmd("move", position=0.2)
    b.overruns += 100
    b.run(300)
    res = b.cmd("faults")
    names = [f["name"] for f in res["faults"]]
    assert names == ["sensor_stale", "rig_error", "overrun_rate"]
    ts = [f["t"] for f in res["faults"]]
    assert ts == sorted(ts) and all(f["message"] for f in res["faults"])
    assert {f["level"] for f in res["faults"]} == {"disable", "stop"}
    assert b.drive.fault_count == 3
    st = b.cmd("status")
    assert st["state"] == "disabled" and st["controller"] == "mdsc"


# -- the DSP's own switches and links, timed from the injection -------------------------------

def test_overpressure_trips_both_the_pc_limit_and_the_dsp_switch_at_once(bench):
    b = bench().enabled()
    b.inject(InjectKind.OVERPRESSURE, 1.1 * b.cfg.rig.overpressure, duration=0.01)
    out = b.run(100, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.PRESSURE and not out.active
    assert b.since(F.PRESSURE) == b.since(F.DSP_OVERPRESSURE) == pytest.approx(b.dt)  # the first frame
    assert b.safe_after() == pytest.approx((b.dt, b.dt))  # the DSP's switch put its outputs safe in that period
    b.run(150)
    assert b.dsp.state == DspState.FAULT and F.DSP_FAULT in b.codes()
    assert b.since(F.DSP_FAULT) <= b.cfg.rig.status_period + b.dt  # the next DspStatus
    with pytest.raises(CommandError, match="^enable: "):
        b.cmd("enable")
    b.cmd("reset-fault")
    b.run(150)
    b.cmd("enable")
    b.run(50)
    assert b.drive.state is S.ENABLED and b.dsp.state == DspState.ACTIVE


def test_end_stop_switch_quick_stops(bench):
    b = bench().enabled()
    b.inject(InjectKind.END_STOP, duration=0.005)
    b.run(1000, until=lambda o: o.state is S.DISABLED)
    assert b.since(F.DSP_END_STOP) == pytest.approx(b.dt) and b.drive.faults[0].level is FaultLevel.STOP
    assert S.QUICK_STOP in [row[4] for row in b.log]
    written, dsp_safe = b.safe_after()
    assert b.dt <= written <= 1.0 and dsp_safe == pytest.approx(written)  # after the quick stop


def test_dead_heartbeat_task_from_the_injection(bench):
    b = bench().enabled()
    b.inject(InjectKind.HEARTBEAT, duration=1.0)
    out = b.run(1000, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.DSP_HEARTBEAT
    timeout = b.cfg.safety.heartbeat_timeout
    # the last heartbeat came up to one status period before the injection
    assert timeout - b.cfg.rig.status_period < b.since(F.DSP_HEARTBEAT) <= timeout + b.dt


def test_lost_commands_trip_the_dsp_watchdog_from_the_injection(bench):
    b = bench().enabled()
    b.inject(InjectKind.COMMAND_LOSS, 1.0, duration=0.2)
    out = b.run(200, until=lambda o: o.state is S.FAULT)
    assert out.fault == F.DSP_WATCHDOG
    wd = b.cfg.rig.watchdog_timeout
    # the last command was heard in the period before: the watchdog trips wd after it, in the
    # period whose frame carries it
    assert b.since(F.DSP_WATCHDOG) == pytest.approx(wd) and b.safe_after()[1] == pytest.approx(wd)


# -- position-only fallback (issue 10, part 6) -----------------------------------------------

@pytest.mark.parametrize("kind,why", [(InjectKind.RANGE, 1.0), (InjectKind.STUCK, 2.0)])  # magnitude 1: pressures
def test_a_failed_pressure_sensor_falls_back_to_position_only_and_keeps_control(bench, kind, why):
    b = bench().enabled()
    b.cmd("move", position=0.2)
    b.run(200)  # moving
    b.inject(kind, PRESSURES)
    b.run(2500)
    d = b.drive
    assert d.state is S.ENABLED and d.estimator.fallen == why
    rec = [r for r in d.faults if r.code is F.PRESSURE_FALLBACK]
    assert len(rec) == 1 and rec[0].level is FaultLevel.WARNING and rec[0].value == why
    assert "position only" in rec[0].message and "pressure_fallback" in d.status()["active_faults"]
    assert abs(b.rig.sample.x - 0.2) <= 0.001 and d.out.motion_done  # the move still completed
    assert [r.code for r in d.faults] == [F.PRESSURE_FALLBACK]  # and nothing else went wrong
    b.cmd("move", position=0.1)
    b.run(2000)
    assert abs(b.rig.sample.x - 0.1) <= 0.001 and d.state is S.ENABLED


def test_pressures_back_after_a_fallback_are_used_again_at_the_next_enable(bench):
    """... and the mass scale s (telemetry and status) is NaN while position-only: the pressure
    estimate no longer runs, so nothing measures it."""
    b = bench().enabled()
    d = b.drive
    assert d.out.s == d.estimator.s == d.status()["s"] and math.isfinite(d.out.s)
    b.inject(InjectKind.RANGE, PRESSURES, duration=0.05)
    b.run(100)
    assert d.estimator.fallen and F.PRESSURE_FALLBACK in d.supervisor.active
    b.run(100)
    assert d.estimator.fallen  # latched while enabled: no flapping between estimators
    assert math.isnan(d.out.s) and math.isnan(d.status()["s"]) and d.estimator.s == 1.0  # held, unmeasured
    b.cmd("disable")
    b.cmd("enable")
    b.run(100)
    assert not d.estimator.fallen and F.PRESSURE_FALLBACK not in d.supervisor.active
    assert d.out.s == d.estimator.s == d.status()["s"]  # measured again


def test_position_only_mdsc_keeps_control_with_the_bus_extra_period_of_delay(bench):
    """The bus test's case in process: a sine, the pressures stuck mid-motion, then 4 cm moves,
    with the sensor frames one period late (the DSP's DELAY injection: what a bus adds when the
    command misses the DSP's next period). beta^ adapting on the Kalman's x3 was pumped to twice
    nominal here and the loop hunted into the oscillation fault 405; held, every move completes."""
    b = bench().enabled()
    b.inject(InjectKind.DELAY, b.dt)
    x0 = b.rig.sample.x
    b.cmd("trajectory", spec="sine:amplitude=0.03,frequency=1")
    b.run(300)
    b.inject(InjectKind.STUCK, PRESSURES)
    d = b.drive
    b.run(1000, until=lambda o: d.estimator.fallen)
    assert d.estimator.fallen
    for target in (x0 - 0.04, x0 + 0.04):
        b.cmd("move", position=target, tolerance=0.002)
        out = b.run(5000, until=lambda o: o.motion_done or o.state is not S.ENABLED)
        assert out.state is S.ENABLED and out.motion_done and abs(b.rig.sample.x - target) <= 0.002
    assert b.codes() == [F.PRESSURE_FALLBACK] and d.controller.beta == d.controller._beta0


def test_reset_estimates_restarts_the_mass_scale_an_external_shove_taught_and_status_shows_it(bench):
    """An external force the model does not know (a shove against the stop) teaches the
    pressure estimate a wrong mass scale s, kept at rest (it learns only in motion): `ctl
    reset-estimates` restarts it at the model's mass, and the status shows it beside beta^."""
    b = bench().enabled()
    st = b.drive.status()
    assert st["s"] == pytest.approx(1.0, abs=0.1), st["s"]
    b.inject(InjectKind.STEP, 300.0, 0.5)  # 300 N for 0.5 s: the piston pushed 38 mm off, then back
    b.run(1500)
    st = b.drive.status()
    assert abs(st["s"] - 1.0) > 0.15, st["s"]  # learnt from the shove (1.29), and kept at rest
    assert st["s"] == b.drive.estimator.s
    b.cmd("reset-estimates")
    assert b.drive.status()["s"] == 1.0 and b.drive.estimator.pressure.P_s == b.cfg.estimator.pressure.s_prior ** 2
    b.run(200)
    assert b.drive.state is S.ENABLED and b.drive.faults == []
    b.cmd("controller", kind="dsc")
    assert b.drive.status()["s"] == b.drive.estimator.s  # the estimator's, whichever law runs


def test_a_command_s_reply_shows_the_fault_of_the_state_it_reports(bench):
    """The replies of reset-fault and enable came with the fault the last cycle's output held:
    "disabled", fault 101 and no message, then "enabled" with fault 101 (the status snapshot
    in a command's cycle the same). The fault is the drive's own, as its state and message are."""
    b = bench().enabled()
    b.inject(InjectKind.SILENCE, 0.0, 0.05)
    b.run(200)
    st = b.drive.status()
    assert st["state"] == "fault" and st["fault"] == 101 and st["fault_message"], st
    r = b.cmd("reset-fault")
    assert (r["state"], r["fault"], r["fault_message"]) == ("disabled", 0, ""), r
    r = b.cmd("enable")
    assert (r["state"], r["fault"]) == ("enabled", 0), r


def test_the_replies_of_reset_estimates_and_reset_fault_show_the_estimates_they_reset(bench):
    """The replies of reset-estimates and reset-fault showed the estimates the last cycle's output
    held (seen in the daemon: reset-fault answered D 1050, d0 4983 beside s 1; the next status
    D 0, d0 0). A reply shows the estimates of the state it reports, as the next status does."""
    b = bench().enabled()
    c = b.drive.controller
    names = ("th1", "th2", "th3", "d0", "beta", "D")

    def learn() -> None:
        b.cmd("trajectory", spec="sine:amplitude=0.02,frequency=1")
        b.run(3000)
        st = b.drive.status()
        assert st["D"] > 1.0 and st["beta"] != c._beta0 and st["d0"] != 0.0, st  # it learnt

    learn()
    r = b.cmd("reset-estimates")
    assert {k: r[k] for k in names} == c.estimates() and (r["D"], r["beta"], r["d0"]) == (0.0, c._beta0, 0.0), r
    learn()
    b.inject(InjectKind.SILENCE, 0.0, 0.05)
    b.run(200)
    assert b.drive.state is S.FAULT
    r = b.cmd("reset-fault")
    assert r["state"] == "disabled" and {k: r[k] for k in names} == c.estimates() and r["D"] == 0.0, r
    r = b.cmd("controller", kind="dsc")
    assert all(math.isnan(r[k]) for k in names), r  # no estimates under DSC
    assert {k: b.cmd("controller", kind="mdsc")[k] for k in names} == c.estimates()
