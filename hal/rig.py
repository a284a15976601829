"""The rig as the controller loop sees it: one consistent sample in, one command out, per cycle.

``Rig`` sits on a ``hal.link.Link`` of role 'pc' (in-process emulated DSP, CAN or serial)
and owns the devices' calibrations (hal.devices). The loop is read -> update -> write:

    with Rig(link, cfg.rig) as rig:
        rig.configure(); rig.activate()
        while running:
            s = rig.read()              # newest sensor frame, its age, frames lost since last read
            rig.write(controller(s))    # u [Pa gauge] -> valve (hysteresis) + regulator voltage

Lifecycle (ros2_control's, with its gap closed): UNCONFIGURED -> configure() -> INACTIVE ->
activate() -> ACTIVE. ``write`` raises CommandError unless ACTIVE; in every other state the
only command that goes out is the safe one. ``deactivate``/``close`` send the safe command;
``close`` is safe to call twice. Nothing here starts a thread or reads a clock other than
the injected ``clock`` (default: the link's own, else time.monotonic), so on the in-process
backend the rig runs in simulated time.

A DSP reboot (its REBOOTED flag coming up) is counted, not taken for lost frames, and the
rig sends its DspConfig again. A sensor frame older than ``sensor_timeout`` while ACTIVE
makes ``read`` send the safe command, drop to INACTIVE and raise RigError (the DSP's own
watchdog covers the other direction). Heartbeats go out every ``status_period`` from ``read``.

``prefetch()`` takes what has arrived so far, ahead of ``read``: the loop calls it while it
spins before its deadline, so the frame that waited is decoded, checked and calibrated
before the deadline, and ``read`` only polls for anything newer (the sample is still the
newest frame at the read, its ``t`` when it was taken). Only on a link whose frames arrive
by themselves (``can_prefetch``: one with a file descriptor); on the in-process backend the
poll steps the emulated DSP, so there it would sample early, and ``prefetch`` is not offered.

Bus trouble is counted, and judged here (``rig.e2e.fault_time``, T): bus errors (failed
receives or sends) in every read for T raise BusFault(209 BUS_ERROR); frames refused by the
E2E checks while sensor frames go missing, for T, or a sensor time-out while frames were
being refused, raise BusFault(210 E2E_REFUSED). Refusals without loss (a replayed capture
or a flood next to an intact stream) are counted only: the control goes on. Each raise
sends the safe command first.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

from hal.config import RigConfig
from hal.devices import PositionSensor, PressureSensor, Regulator, Valve
from hal.link import Link
from hal.protocol.can_codec import refusals
from hal.messages import STATUS, CommandFrame, DspConfig, DspState, DspStatus, Fault, Heartbeat, SensorFrame, Status
from hal.messages import Valve as ValvePosition
from pneuservo.errors import CommandError, RigError
from hal.resource import Closeable


_REBOOTED = int(Status.REBOOTED)
_SENSOR_FAULT = int(Status.SENSOR_FAULT)
BUS_ERROR = 209  # pneuservo.daemon.supervisor.FaultCode.BUS_ERROR
E2E_REFUSED = 210  # pneuservo.daemon.supervisor.FaultCode.E2E_REFUSED
# Wire units one prefetch reads: the spin calls it until shortly before the deadline, so one
# call must stay short under a flood (max_rx units, rig.e2e.max_rx_frames 16, took 120-390 us
# on this machine: past the deadline); read keeps max_rx.
PREFETCH_READS = 4


class BusFault(RigError):
    """Persistent bus trouble; ``code`` is the fault code (BUS_ERROR, E2E_REFUSED), ``value`` its measure."""

    def __init__(self, code: int, message: str, value: float) -> None:
        super().__init__(message)
        self.code, self.value = code, value


class RigState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"


@dataclass(slots=True)
class Sample:
    """One cycle's reading; the rig updates the same object in place every ``read``."""

    x: float = math.nan  # piston position [m]
    p1: float = math.nan  # chamber pressures [Pa abs]
    p2: float = math.nan
    seq: int = -1  # the DSP's sample number (as the link carries it)
    status: Status = Status.NONE  # the DSP's flags, plus SENSOR_FAULT if a reading is out of range here
    t: float = math.nan  # receive time of the frame [s, rig clock]
    age: float = math.inf  # now - t [s]
    lost: int = 0  # frames lost (sequence gaps) since the previous read
    frames: int = 0  # sensor frames received since the previous read, prefetched ones too (the newest is the sample)
    fresh: bool = False  # a new frame arrived since the previous read
    valid: bool = False  # x inside its configured range
    pressure_valid: bool = False  # p1 and p2 inside theirs (else the drive estimates from x only)


class Rig(Closeable):
    """The rig over a PC-side link; see the module docstring for the cycle and the lifecycle."""

    def __init__(self, link: Link, cfg: RigConfig, clock: Callable[[], float] | None = None) -> None:
        self.link = link
        self.cfg = cfg
        self.clock = clock or getattr(link, "clock", None) or time.monotonic
        self.position = PositionSensor(cfg.position)
        self.pressure = PressureSensor(cfg.pressure)
        self.regulator = Regulator(cfg.regulator)
        self.valve = Valve(cfg.valve)
        # The sample number's width on this link: gaps are counted modulo it (0: unbounded).
        self.seq_modulo: int = getattr(link, "seq_modulo", 0)
        self.state = RigState.UNCONFIGURED
        self.sample = Sample()
        self.dsp_status: DspStatus | None = None
        self.dsp_heartbeat: Heartbeat | None = None
        self.faults: deque[Fault] = deque(maxlen=64)
        self.stats = {"frames": 0, "lost": 0, "reboots": 0, "out_of_range": 0, "timeouts": 0,
                      "commands": 0, "faults": 0, "bus_faults": 0}
        self._cmd_seq = 0
        # The command last sent, as the DSP was asked to apply it (for telemetry and status).
        self.last_voltage = self.regulator.safe_voltage
        self.last_valve: ValvePosition = self.valve.safe
        self._t_frame = self.clock()  # no frame yet: the age counts from construction
        self._t_heartbeat = -math.inf
        self._t_start = self._t_frame
        self._frames = 0  # sensor frames taken since the last read (prefetch and read)
        self.can_prefetch = link.fileno() is not None  # frames arrive by themselves: see prefetch()
        self._lost_pending = 0
        self._last_seq = -1
        self._last_rebooted = False
        self._resend_config = False
        self._closed = False
        self._fault_time = cfg.e2e.fault_time
        self._trouble = link.trouble()  # (bus errors, E2E refusals) at the last read
        self._reset_trouble(self._t_frame)

    def _reset_trouble(self, now: float) -> None:
        self._t_bus_ok = now  # the last read without a bus error
        self._refused_since_frame = 0  # E2E refusals since the last sensor frame
        self._t_window, self._window_lost, self._window_refused, self._bad_windows = now, 0, 0, 0

    # -- lifecycle ---------------------------------------------------------------------

    def configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: give the DSP its watchdog and safe valve, outputs safe."""
        self._require_open()
        if self.state != RigState.UNCONFIGURED:
            raise CommandError(f"configure: rig is {self.state.value}, not unconfigured")
        # The DSP's freshness check starts a stream on resync_frames consecutive frames: send
        # the (idempotent) config that often so that it is not lost before the stream starts.
        for _ in range(self.cfg.e2e.resync_frames):
            self.link.send(DspConfig(self.cfg.watchdog_timeout, self.valve.safe))
        self.safe()
        self.state = RigState.INACTIVE

    def activate(self) -> None:
        """INACTIVE -> ACTIVE: commands are accepted from now on."""
        self._require_open()
        if self.state != RigState.INACTIVE:
            raise CommandError(f"activate: rig is {self.state.value}, not inactive")
        self.valve.reset()
        self._t_frame = max(self._t_frame, self.clock() - self.cfg.sensor_timeout / 2)
        self._reset_trouble(self.clock())
        self.state = RigState.ACTIVE

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE with the outputs safe."""
        if self.state == RigState.ACTIVE:
            self.state = RigState.INACTIVE
        if not self._closed:
            self.safe()

    def flush(self, limit: int = 100_000) -> int:
        """Discard what waited on the link (a backlog from start-up), and restart the streams: the
        loop calls this just before its first cycle. Returns the messages discarded."""
        self._require_open()
        n = 0
        while n < limit and (got := self.link.poll(max_msgs=limit, reads=limit)):
            n += len(got)
        reset = getattr(self.link.codec, "reset_counters", None)
        if reset is not None:
            reset()
        self._last_seq = -1
        self._lost_pending = 0
        now = self.clock()
        self._t_frame = max(self._t_frame, now - self.cfg.sensor_timeout / 2)
        self._trouble = self.link.trouble()
        self._reset_trouble(now)
        return n

    def reset_fault(self) -> None:
        """Ask the DSP to leave a latched FAULT (it then waits in SAFE)."""
        self._require_open()
        self.link.send(DspConfig(self.cfg.watchdog_timeout, self.valve.safe, reset_fault=True))

    # -- the cycle ---------------------------------------------------------------------

    def prefetch(self) -> None:
        """Take what has arrived so far into ``sample`` (see the module docstring); ``read``
        completes the cycle's reading."""
        if not self._closed:
            self._receive(PREFETCH_READS)

    def _receive(self, reads: int | None = None) -> float:
        """Poll the link once (at most ``reads`` wire units, default the link's max_rx); the
        newest sensor frame taken into ``sample``. Returns the clock."""
        frame: SensorFrame | None = None
        for msg in self.link.poll(reads=reads):
            if type(msg) is SensorFrame:
                self._count_gap(msg)
                frame = msg
                self._frames += 1
            elif type(msg) is DspStatus:
                self.dsp_status = msg
            elif type(msg) is Heartbeat:
                self.dsp_heartbeat = msg
            elif type(msg) is Fault:
                self.faults.append(msg)
                self.stats["faults"] += 1
        now = self.clock()
        if frame is not None:
            self._t_frame = now
            self._take(frame, now)
        return now

    def read(self) -> Sample:
        """Poll the link once: the newest sensor frame, checked and calibrated, in ``sample``."""
        self._require_open()
        s = self.sample
        now = self._receive()
        frames = self._frames
        self._frames = 0
        s.frames = frames
        s.fresh = frames > 0
        if self._resend_config:
            self._resend_config = False
            self.link.send(DspConfig(self.cfg.watchdog_timeout, self.valve.safe))
        s.age = now - self._t_frame
        s.lost = self._lost_pending
        self._lost_pending = 0
        self._judge_trouble(now, frames, s.lost)
        if now - self._t_heartbeat >= self.cfg.status_period:
            self._t_heartbeat = now
            state = DspState.ACTIVE if self.state == RigState.ACTIVE else DspState.SAFE
            self.link.send(Heartbeat(self.cfg.can.node_id, state, now - self._t_start))
        if s.age > self.cfg.sensor_timeout and self.state == RigState.ACTIVE:
            self.stats["timeouts"] += 1
            self.deactivate()
            msg = (f"no sensor frame for {s.age * 1e3:.1f} ms (rig.sensor_timeout "
                   f"{self.cfg.sensor_timeout * 1e3:.1f} ms)")
            if self._refused_since_frame:
                raise BusFault(E2E_REFUSED, f"{msg} while {self._refused_since_frame} frames were refused "
                               f"({self.refusal_text()}): outputs safe", float(self._refused_since_frame))
            raise RigError(f"{msg}: outputs safe")
        return s

    def _judge_trouble(self, now: float, frames: int, lost: int) -> None:
        """Count this read's bus errors and refusals; raise BusFault when they persist (ACTIVE only)."""
        errors, refused = self.link.trouble()
        last_errors, last_refused = self._trouble
        self._trouble = (errors, refused)
        if errors == last_errors:
            self._t_bus_ok = now
        new = refused - last_refused
        self._refused_since_frame = new if frames else self._refused_since_frame + new
        self._window_lost += lost
        self._window_refused += new
        half = 0.5 * self._fault_time
        if now - self._t_window >= half:  # two windows in a row with losses and refusals: persistent
            bad = self._window_lost > 0 and self._window_refused >= self._window_lost
            self._bad_windows = self._bad_windows + 1 if bad else 0
            self._t_window, self._window_lost, self._window_refused = now, 0, 0
        if self.state != RigState.ACTIVE:
            return
        if now - self._t_bus_ok > self._fault_time:
            self.stats["bus_faults"] += 1
            self.deactivate()
            raise BusFault(BUS_ERROR, f"bus errors for {(now - self._t_bus_ok) * 1e3:.0f} ms "
                           f"(rig.e2e.fault_time {self._fault_time * 1e3:.0f} ms): {self.link.last_error}: outputs safe",
                           now - self._t_bus_ok)
        if self._bad_windows >= 2:
            self._bad_windows = 0
            self.stats["bus_faults"] += 1
            self.deactivate()
            raise BusFault(E2E_REFUSED, f"sensor frames lost while frames were refused for {self._fault_time * 1e3:.0f} ms "
                           f"(rig.e2e.fault_time; {self.refusal_text()}): outputs safe", float(refused))

    def refusals(self) -> dict[str, int]:
        """Frames refused so far by reason (crc, mac, replay, gap, stale, malformed, bus_error)."""
        return refusals(self.link.stats)

    def refusal_text(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.refusals().items() if v) or "none"

    def _count_gap(self, msg: SensorFrame) -> None:
        last = self._last_seq
        seq = self._last_seq = msg.seq
        rebooted = bool(int(msg.status) & _REBOOTED)  # int: IntFlag's & is ~0.5 us of Python per frame
        was_rebooted, self._last_rebooted = self._last_rebooted, rebooted
        self.stats["frames"] += 1
        if last < 0:
            return
        if rebooted and not was_rebooted:
            self.stats["reboots"] += 1  # the DSP restarted its count: the jump is not a loss
            self._resend_config = self.state != RigState.UNCONFIGURED  # it forgot its DspConfig
            return
        delta = seq - last
        if self.seq_modulo:
            delta %= self.seq_modulo
        if delta > 1:
            self._lost_pending += delta - 1
            self.stats["lost"] += delta - 1

    def _take(self, frame: SensorFrame, now: float) -> None:
        s = self.sample
        s.seq = frame.seq
        s.t = now
        x = self.position.convert(frame.x)
        p1 = self.pressure.convert(frame.p1)
        p2 = self.pressure.convert(frame.p2)
        s.x, s.p1, s.p2 = x, p1, p2
        s.valid = self.position.in_range(x)
        s.pressure_valid = self.pressure.in_range(p1) and self.pressure.in_range(p2)
        if s.valid:
            s.status = STATUS[frame.status]  # a Status already from the codec; an index, not an enum call
        else:
            s.status = STATUS[frame.status | _SENSOR_FAULT]
            self.stats["out_of_range"] += 1

    def write(self, u: float) -> None:
        """Send this cycle's command for the signed regulator pressure u [Pa gauge]."""
        if self.state != RigState.ACTIVE:
            raise CommandError(f"write: rig is {self.state.value}; activate() it first")
        if not math.isfinite(u):
            self.deactivate()
            raise CommandError(f"write: u is {u}; outputs safe, rig inactive")
        valve = self.valve.select(u)
        v = self.regulator.voltage(self.valve.set_pressure(u, valve))
        self._send_command(v, valve, True)
        self.stats["commands"] += 1

    def safe(self) -> None:
        """Regulator at its safe voltage, valve at its safe position, DSP asked for SAFE."""
        self._require_open()
        self._send_command(self.regulator.safe_voltage, self.valve.safe, False)

    def _send_command(self, voltage: float, valve: ValvePosition, enable: bool) -> None:
        self._cmd_seq += 1
        self.last_voltage, self.last_valve = voltage, valve
        self.link.send(CommandFrame(self._cmd_seq, voltage, valve, enable))

    # -- resources ---------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise RigError("the rig is closed")

    def close(self) -> None:
        """Outputs safe, then release the link; safe to call twice."""
        if self._closed:
            return
        try:
            if not self.link.closed:
                self.state = RigState.INACTIVE
                self.safe()
        finally:
            self._closed = True
            self.state = RigState.UNCONFIGURED
            self.link.close()
