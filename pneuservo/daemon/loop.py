"""run_loop(): the loop process of `pneuservo run`, wired as docs/daemon.md draws it.

Start-up (everything that allocates or may block happens here, none of it per cycle):
open the rig (the in-process emulated DSP for rig.backend 'sim', else the configured bus),
configure and activate it, build the Drive, make the IPC channels and spawn the service
process, take the real-time measures (after the spawn, so the service inherits neither
SCHED_FIFO nor the affinity), freeze the gc, and start the timer. READY=1 goes to systemd
with the first sensor frame.

One cycle (Timer.wait wakes it on its absolute deadline):
    rig.read()           a RigError (sensor timeout) becomes drive.fault() and rig.safe()
    drive.step()         estimate -> reference -> control -> supervise
    rig.write(u)         if the drive says active, else rig.safe()
    telemetry push       one record into the shared-memory ring
    commands             at most 4, answered at once (the service validated them)
    housekeeping         10 Hz status snapshot (raw numbers into a fixed-size shared slot, the
                         drive's in one cycle, the rig's in the next; the service builds the
                         block and reads the percentiles from the shared LoopStats), the new
                         faults and a reload request a cycle later again,
                         sd_notify, a controlled gc in idle time
    stats.record()       sleep, wake and write latency and the phases' times into fixed histograms;
                         the whole cycle's figure includes the record's own time (the
                         previous cycle's: a record cannot time itself)
Signal handlers only set flags, read once per cycle. The stop path (SIGTERM, SIGINT, the
end of --duration, or an exception) disables the drive, writes the safe output (and one
last telemetry record of it), closes the rig, stops the service (it drains its queues and
flushes the telemetry) and joins it. A service that dies takes the command channel with it:
the loop then stops the same way and exits with an error, for systemd to restart it. After
a sensor time-out the rig is re-activated when frames return; the drive stays latched in
FAULT until reset. If this process dies outright, the DSP's watchdog is the backstop.

On the in-process sim every read advances the emulated DSP by one period, so the rig runs
in simulated time: with ``realtime=True`` the timer paces it at the real rate, with
``realtime=False`` (tests) the Simulated policy runs it as fast as the arithmetic allows.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import multiprocessing
import os
import resource
import signal
import time

from hal.drivers import open_link
from hal.rig import Rig, RigState
from pneuservo.cli.busargs import apply_bus_arguments
from pneuservo.config.schema import Config
from pneuservo.daemon import notify, paths, rt
from pneuservo.daemon.commands import Command, make_command
from pneuservo.daemon.drive import Drive, DriveState
from pneuservo.daemon.stats import LoopStats
from pneuservo.daemon.summary import RunFigures
from pneuservo.daemon.supervisor import FaultCode
from pneuservo.daemon.timer import RealTime, Simulated, Timer
from pneuservo.errors import CommandError, RigError

MAX_COMMANDS = 4  # per cycle: a flood of requests costs at most this much of one cycle
STATUS_PERIOD = 0.1  # s: the status block for `ctl status`
NOTIFY_STATUS_PERIOD = 1.0  # s: systemd STATUS= line
ENABLE_TIMEOUT = 2.0  # s: --enable retries this long while the drive is still initialising
WATCHDOG_OVERRUN_RATE = 0.01  # overruns per cycle over one watchdog interval: above it, no WATCHDOG=1
SERVICE_JOIN = 10.0  # s: time the service gets to drain and flush on stop
SERVICE_START = 30.0  # s: a spawned interpreter importing numpy, scipy and structlog on a busy PC
STATE_CODES = {state: float(i) for i, state in enumerate(DriveState)}  # the telemetry's 'state' field


class PhaseClock:
    """The cycle's clock under ``realtime.phase_cpu`` (a diagnostic): perf_counter_ns, and the
    thread's CPU time at the same mark, so each phase's wall time compares with what it
    computed: a wall p99 far above the CPU p99 is preemption or a stall, not compute."""

    __slots__ = ("marks", "i")

    def __init__(self) -> None:
        self.marks = [0] * 8  # c0..c7 of Loop.run
        self.i = 0

    def __call__(self) -> int:
        self.marks[self.i] = time.thread_time_ns()
        self.i += 1
        return time.perf_counter_ns()

    def phases(self) -> tuple[int, ...]:
        """The six phases' and the statistics' record's CPU times [ns] of the cycle just
        marked, as LoopStats.record takes them; the next cycle starts."""
        m = self.marks
        self.i = 0
        return (m[1] - m[0], m[2] - m[1], m[3] - m[2], m[4] - m[3], m[5] - m[4], m[6] - m[5], False, 0, -1,
                m[7] - m[6])


class Flags:
    """What the signal handlers may touch: two booleans and the signal that stopped us."""

    def __init__(self) -> None:
        self.stop = False
        self.reload = False
        self.signal = 0

    def on_stop(self, signum: int, _frame: object) -> None:
        self.stop = True
        self.signal = signum

    def on_reload(self, _signum: int, _frame: object) -> None:
        self.reload = True


def open_rig(cfg: Config) -> Rig:
    """The configured rig, configured and activated (outputs safe until the drive commands)."""
    link = open_link(cfg, "pc")  # the whole config: the in-process rig simulates cfg.simulator
    rig = Rig(link, cfg.rig)
    try:
        rig.configure()
        rig.activate()
    except BaseException:
        rig.close()
        raise
    return rig


class Loop:
    """The loop's state across cycles; ``run()`` is the cycle (see the module docstring)."""

    def __init__(self, cfg: Config, rig: Rig, drive: Drive, ipc, timer: Timer, flags: Flags,
                 duration: float | None) -> None:
        self.cfg, self.rig, self.drive, self.ipc, self.timer, self.flags = cfg, rig, drive, ipc, timer, flags
        self.duration = duration
        shared = getattr(ipc, "stats", None)  # in shared memory: the service reads it for the status and logs
        self.stats = shared if shared is not None else LoopStats(timer.period * 1e-9)
        self.telemetry = ipc.telemetry  # None: the daemon runs without a ring
        self.ready = False
        self.exit_code = 0
        self.refused = ""  # why a start-up command (--enable, --trajectory) was refused
        self.pending: list[Command] = []  # start-up commands (--enable, --trajectory), sent once the rig answers
        self.t_pending = 0.0
        self.code_rig = int(FaultCode.RIG_ERROR)
        self.code_write = int(FaultCode.NOT_FINITE)
        self.watchdog = notify.watchdog_interval()
        self.last_state: DriveState | None = None
        self.faults_sent = 0  # drive.fault_count when the service was last sent the new faults
        self.out = None  # the drive's (reused) DriveOutput, for the stop path
        self.figures = RunFigures(timer.period * 1e-9)  # tracking error while enabled, for the summary
        # realtime.phase_cpu: the phases' thread CPU time, in histograms of their own
        self.cpu_stats = LoopStats(timer.period * 1e-9) if cfg.realtime.phase_cpu else None

    def run(self) -> int:
        cfg_rt = self.cfg.realtime
        timer, rig, drive, stats, flags = self.timer, self.rig, self.drive, self.stats, self.flags
        cpu_stats = self.cpu_stats
        cpu_clock = PhaseClock() if cpu_stats is not None else None
        clock = cpu_clock or time.perf_counter_ns
        period_s = timer.period * 1e-9
        gc_every = max(1, round(cfg_rt.gc_interval / period_s))
        gc_on = cfg_rt.enabled and cfg_rt.gc != "default"
        gc_budget = round(cfg_rt.gc_budget * 1e9) + getattr(timer.policy, "spin_ns", 0)
        status_every = max(1, round(STATUS_PERIOD / period_s))
        rig_phase, faults_phase = 1 % status_every, 2 % status_every
        notify_every = max(1, round(NOTIFY_STATUS_PERIOD / period_s))
        wd_every = max(1, round(self.watchdog / period_s)) if self.watchdog else 0
        wd_overruns = 0
        push = self.telemetry.push if self.telemetry is not None else None
        poll, reply = self.ipc.poll_commands, self.ipc.reply
        figures, enabled = self.figures.cycle, DriveState.ENABLED
        inactive, rig_active = RigState.INACTIVE, RigState.ACTIVE  # locals: an Enum member is ~0.1 us through its class
        n = 0
        gc_due = False
        coded, state_code = None, 0.0  # the drive state whose telemetry code is state_code
        t_stats = 0  # the last stats.record()'s own time: in the next cycle's total
        if self.cfg.rig.backend != "sim":
            rig.flush()  # what queued on the bus while the service started: old, and not a loss
        timer.start()
        while not flags.stop:
            timer.wait()
            t = (timer.deadline - timer.t0) * 1e-9
            c0 = clock()
            try:
                sample = rig.read()
            except RigError as exc:  # a sensor time-out, or persistent bus trouble (BusFault: 209, 210)
                sample = rig.sample
                drive.fault(t, getattr(exc, "code", self.code_rig), str(exc), getattr(exc, "value", sample.age))
                rig.safe()
            if sample.fresh and rig.state is inactive:
                rig.activate()  # frames are back after a time-out; the drive decides when to drive
            c1 = clock()
            out = drive.step(t, sample, timer.overruns)
            c2 = clock()
            self.out = out
            if out.active and rig.state is rig_active:
                try:
                    rig.write(out.u)
                except CommandError as exc:  # a non-finite u: the rig went safe itself
                    drive.fault(t, self.code_write, str(exc), out.u)
                    rig.safe()
            else:
                rig.safe()
            c3 = clock()
            figures(out.state is enabled, sample.x - out.x_ref)
            if out.state is not coded:  # a plain Enum's hash is Python code: look it up on a change only
                coded, state_code = out.state, STATE_CODES[out.state]
            if push is not None:
                push(t, out.x_ref, sample.x, out.x1, out.x2, out.x3, out.u if out.active else 0.0,
                     rig.last_voltage, float(rig.last_valve), sample.p1, sample.p2, state_code, float(out.fault),
                     timer.latency * 1e-9, (c1 - c0) * 1e-9, (c2 - c1) * 1e-9, (c3 - c2) * 1e-9,
                     float(timer.overruns), out.th1, out.th2, out.th3, out.d0, out.beta, out.D, out.s,
                     float(out.valve_switchings))
            c4 = clock()
            for req_id, cmd in poll(MAX_COMMANDS):
                self._command(t, req_id, cmd, reply)
            c5 = clock()
            n += 1
            if not self.ready and sample.fresh:
                self._on_ready(t)
            if self.pending:
                self._start_up(t)
                if self.refused:
                    self.exit_code = 2
                    break
            if n % status_every == 0:
                if self.ipc.peer_closed:  # the service died: no commands, no telemetry: stop safely
                    self.exit_code = 1
                    self.ipc.event("service_lost")
                    break
                self.ipc.status_of_drive(drive)  # raw numbers for a fixed-size slot (pneuservo.daemon.status)
            if n % status_every == rig_phase:  # the 10 Hz work spread over three cycles: no cycle pays for all
                self.ipc.status_of_rig(rig)  # ... and the rig's, written with the drive's
            if n % status_every == faults_phase:
                if drive.fault_count != self.faults_sent:
                    self._send_faults()
                if flags.reload:
                    flags.reload = False
                    self.ipc.request_reload()  # the service parses and validates, then sends 'reload'
            if n % notify_every == 0 or out.state is not self.last_state:
                self._notify_state(out)
            if wd_every and n % wd_every == 0:
                # The loop's health, not the drive's: a latched FAULT is the safe state, and a
                # restart would clear it. Cycles that run (this line runs in one) on time.
                if timer.overruns - wd_overruns <= WATCHDOG_OVERRUN_RATE * wd_every:
                    notify.sd_notify("WATCHDOG=1")
                wd_overruns = timer.overruns
            if gc_on and n % gc_every == 0:
                gc_due = True
            if gc_due and timer.remaining() > gc_budget:  # the first cycle with the time to spare
                gc_due = False
                g0 = time.perf_counter_ns()
                gc.collect(1)
                stats.record_gc(time.perf_counter_ns() - g0)
            c6 = clock()
            stats.record(timer.wake, timer.latency, c1 - c0, c2 - c1, c3 - c2, c4 - c3, c5 - c4, c6 - c5,
                         timer.overrun, timer.missed - stats.missed, timer.sleep_latency, t_stats)
            t_stats = clock() - c6
            if cpu_clock is not None:
                cpu_stats.record(timer.wake, 0, *cpu_clock.phases())
            if self.duration is not None and t >= self.duration:
                break
        return self.exit_code

    # -- pieces of the cycle that run rarely -------------------------------------------

    def push_final(self, t: float) -> None:
        """One last telemetry record after the stop: the safe output that was written and the
        drive's final state, so a recording always ends with what the rig was left in."""
        out, s = self.out, self.rig.sample
        if self.telemetry is None or out is None:
            return
        self.telemetry.push(t, out.x_ref, s.x, out.x1, out.x2, out.x3, 0.0, self.rig.last_voltage, float(self.rig.last_valve), s.p1,
                            s.p2, STATE_CODES[self.drive.state], float(out.fault), 0.0, 0.0, 0.0, 0.0,
                            float(self.timer.overruns), out.th1, out.th2, out.th3, out.d0, out.beta, out.D, out.s,
                            float(out.valve_switchings))

    def _command(self, t: float, req_id: int, cmd: Command, reply) -> None:
        try:
            if cmd.name == "reload":
                new = cmd.args.get("config")
                if not isinstance(new, Config):
                    raise CommandError("reload: no config in the request")
                self.drive.apply_config(new)  # gains and limits; the rig and realtime stay as started
                result: dict = {"reloaded": True}
            else:
                result = self.drive.command(t, cmd)
            reply(req_id, True, result)
        except CommandError as exc:
            reply(req_id, False, None, str(exc))
        except Exception as exc:  # noqa: BLE001 - a broken command must not end the loop
            reply(req_id, False, None, f"{cmd.name}: internal error: {type(exc).__name__}: {exc}")
            self.ipc.event("command_error", command=cmd.name, error=f"{type(exc).__name__}: {exc}")

    def _send_faults(self) -> None:
        """The faults recorded since the last call, as events: the service logs them and keeps
        the persisted history (pneuservo.daemon.faultlog). Called at 10 Hz, never per cycle."""
        count, history = self.drive.fault_count, self.drive.faults
        for rec in history[max(0, len(history) - (count - self.faults_sent)):]:
            self.ipc.event("fault", record=rec.as_dict())
        self.faults_sent = count

    def _on_ready(self, t: float) -> None:
        self.ready = True
        notify.sd_notify("READY=1\nSTATUS=rig answers, drive " + self.drive.state.value)
        # t0: CLOCK_MONOTONIC [s] of loop time 0, so fault times compare with other processes' clocks
        self.ipc.event("ready", t=t, x=self.rig.sample.x, t0=self.timer.t0 * 1e-9)
        self.t_pending = t

    def _start_up(self, t: float) -> None:
        """Send the start-up commands once the rig answers; the drive may still be in INIT for a
        few cycles, so an enable it refuses is retried until ENABLE_TIMEOUT."""
        if not self.ready:
            return
        cmd = self.pending[0]
        try:
            if cmd.name == "enable":  # the trajectory that follows is checked first: no enable for it
                for nxt in self.pending[1:]:
                    if nxt.name == "trajectory" and self.drive.state is DriveState.DISABLED:
                        why = self.drive.trajectory_refusal(nxt.name, nxt.args, nxt.args["trajectory"], self.drive.x)
                        if why:
                            raise CommandError(why)
            result = self.drive.command(t, cmd)
        except CommandError as exc:
            if cmd.name == "enable" and self.drive.state is DriveState.INIT and t - self.t_pending < ENABLE_TIMEOUT:
                return  # still waiting for the first valid sample
            # a refused start-up command ends the run (safe output, exit 2): nothing else is sent
            self.ipc.event("startup_command_refused", command=cmd.name, error=str(exc))
            self.pending.clear()
            self.refused = str(exc)
            return
        self.ipc.event("startup_command", command=cmd.name, result=result)
        self.pending.pop(0)

    def _notify_state(self, out) -> None:
        if out.state is not self.last_state:
            if self.last_state is not None:
                self.ipc.event("state", state=out.state.value, previous=self.last_state.value, fault=out.fault)
            self.last_state = out.state
        x = self.rig.sample.x
        notify.sd_notify(f"STATUS={out.state.value}, x={x * 1e3:.2f} mm, fault={out.fault}, "
                         f"overruns={self.timer.overruns}")


def _with_overrides(cfg: Config, realtime: bool, bus_override: dict | None, socket: str | None) -> Config:
    if bus_override:
        ns = argparse.Namespace(interface=None, channel=None, bitrate=None, serial=None)
        vars(ns).update(bus_override)
        cfg = apply_bus_arguments(cfg, ns)
    if not realtime:
        cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, enabled=False))
    if socket is not None:
        cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, socket=socket))
    return cfg


def run_loop(cfg: Config, *, duration: float | None = None, realtime: bool = True,
             bus_override: dict | None = None, socket: str | None = None, enable: bool = False,
             trajectory: str | None = None, record: str | None = None, config_path: str | None = None,
             overrides: tuple[str, ...] = (), summary: dict | None = None, restore_signals: bool = True) -> int:
    """Run the 1 kHz loop until SIGTERM/SIGINT or ``duration`` [s]; the exit code (0 clean).

    realtime: take the real-time measures and pace the loop by CLOCK_MONOTONIC; False runs
    it as fast as possible on simulated time (meaningful on the in-process sim only).
    bus_override: {'interface', 'channel', 'bitrate', 'serial'} as pneuservo.cli.busargs takes
    them; socket: the command socket path (overrides daemon.socket); enable: enable the
    drive once the rig answers; trajectory: then start this spec; record: record the whole
    run to this file; config_path and overrides: what SIGHUP reloads. ``summary``, if given,
    is filled with the run's final figures (loop stats, CPU use, drive state, the rig's
    last command, and on the in-process sim the DSP's outputs). restore_signals=False (the
    `run` command, which exits next) leaves SIGTERM, SIGINT and SIGHUP ignored after the stop
    instead of putting the caller's handlers back: the rig is safe by then, and a further
    signal (systemd's to the group, a second Ctrl-C) would otherwise end the process by the
    default action while it prints its summary, as if it had died (exit -15).
    """
    from pneuservo.daemon import ipc, service

    cfg = _with_overrides(cfg, realtime, bus_override, socket)
    pending = []
    if enable:
        pending.append(make_command("enable"))
    if trajectory is not None:
        pending.append(make_command("trajectory", {"spec": trajectory}))
    flags = Flags()
    old = {s: signal.signal(s, flags.on_stop) for s in (signal.SIGTERM, signal.SIGINT)}
    old[signal.SIGHUP] = signal.signal(signal.SIGHUP, flags.on_reload)
    dt = cfg.loop.period
    loop_end = proc = rig = lock = None
    code = 0
    try:
        # Another daemon on this socket is found before the rig is touched: opening it would
        # configure and activate a DSP that the other daemon is driving.
        lock = paths.hold_lock(paths.server_path(cfg.daemon))
        rig = open_rig(cfg)
        drive = Drive(cfg, dt, rig=rig)  # the rig: its DSP heartbeat and status for the supervisor
        loop_end, service_end = ipc.make_channels(cfg)
        proc = multiprocessing.get_context("spawn").Process(
            target=service.main, name="pneuservo-service",
            args=(service_end, cfg), kwargs={"config_path": config_path, "overrides": overrides,
                                             "record": record})
        proc.start()
        service_end.close()  # the child has its own copies: EOF now means the other side is gone
        socket_path = loop_end.wait_service(SERVICE_START)
        measures = rt.apply(cfg.realtime)
        share = cfg.realtime.prefetch if rig.can_prefetch else 0.0  # the frame taken before the deadline
        policy = (RealTime(cfg.realtime.spin if cfg.realtime.enabled else 0.0, rig.prefetch if share else None, share)
                  if realtime else Simulated())
        timer = Timer(dt, policy)
        loop = Loop(cfg, rig, drive, loop_end, timer, flags, duration)
        loop.pending = pending
        if cfg.realtime.enabled:
            measures.append(rt.set_gc(cfg.realtime.gc))
        loop_end.event("start", backend=cfg.rig.backend, period=dt, realtime=realtime, socket=socket_path,
                       measures=[m.as_dict() for m in measures])
        cpu0, wall0 = _cpu(), time.monotonic()
        try:
            code = loop.run()
        finally:
            rt.restore_gc()
            cpu = (_cpu() - cpu0) / max(time.monotonic() - wall0, 1e-9)
            final = _stop(loop, flags, cpu)
            if summary is not None:
                summary.update(final)
    finally:
        if rig is not None:
            rig.close()
            dsp = getattr(rig.link, "dsp", None)
            if dsp is not None and summary is not None:
                summary["dsp"] = {"state": dsp.state.name, "voltage": dsp.voltage, "valve": dsp.valve.name,
                                  "safe_valve": dsp.safe_valve.name, "t": dsp.t}
        if loop_end is not None:
            _stop_service(loop_end, proc)
        for s, h in old.items():
            # SIG_IGN, not a handler: Python's finalisation puts the default back in place of its handlers
            signal.signal(s, h if restore_signals else signal.SIG_IGN)
        notify.close()
        if lock is not None:
            os.close(lock)
    if code == 2:
        raise CommandError(f"start-up refused, the rig was put in its safe state: {loop.refused}")
    if code:
        raise ipc.ServiceError("the service process died: the rig was put in its safe state and the loop stopped")
    return code


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _stop(loop: Loop, flags: Flags, cpu: float) -> dict:
    """The safe stop: drive disabled, safe output written; the final figures, also logged."""
    t = (loop.timer.deadline - loop.timer.t0) * 1e-9
    notify.sd_notify("STOPPING=1")
    try:
        if loop.drive.state not in (DriveState.DISABLED, DriveState.FAULT, DriveState.INIT):
            loop.drive.command(t, make_command("disable"))
    except Exception as exc:  # noqa: BLE001 - the safe output below is what matters
        loop.ipc.event("stop_disable_failed", error=f"{type(exc).__name__}: {exc}")
    if not loop.rig.closed:
        loop.rig.deactivate()
        loop.rig.safe()
    loop.push_final(t + loop.timer.period * 1e-9)
    reason = signal.Signals(flags.signal).name if flags.signal else "refused" if loop.refused else "duration"
    final = {"reason": reason, "t": t, "state": loop.drive.state.value, "cpu": cpu,
             "rig": {"voltage": loop.rig.last_voltage, "valve": float(loop.rig.last_valve), "state": loop.rig.state.value,
                     **loop.rig.stats, "refused": loop.rig.refusals()},
             "faults": [_fault_dict(f) for f in loop.drive.faults], "ipc": loop.ipc.counters(),
             "loop": loop.stats.summary(), **({"loop_cpu": loop.cpu_stats.summary()} if loop.cpu_stats else {}),
             "tracking": loop.figures.as_dict(loop.out.valve_switchings if loop.out is not None else 0)}
    loop._send_faults()  # those of the last 100 ms, before the service hears we stopped
    loop.ipc.event("stopped", **final)
    return final


def _fault_dict(f) -> dict:
    return {"t": f.t, "code": int(f.code), "name": f.code.name, "level": f.level.value, "message": f.message,
            "value": f.value}


def _stop_service(loop_end, proc) -> None:
    """Closing the loop's ends is the service's stop signal: it sees EOF, drains the pipes and
    the telemetry ring, flushes the recording and exits."""
    loop_end.close()
    if proc is not None and proc.pid is not None:
        proc.join(SERVICE_JOIN)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
