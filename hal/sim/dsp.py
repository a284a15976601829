"""The emulated DSP of plant.md: it plays the rig's DSP, not just the plant.

``EmulatedDSP`` is pure and steppable: it never reads a clock. ``on_message(msg)`` takes
what the PC sent (the codec has already dropped frames with a bad CRC or counter), and
``tick()`` advances one control period and returns what the DSP sends in it. Whoever owns
the clock (the in-process link in simulated time, hal.sim.server on a 1 kHz wall clock)
calls them.

Per tick: apply the current command (voltage -> set pressure through the regulator
calibration, valve position), step the plant with the injected external force, sample the
sensors, and emit one SensorFrame; every ``rig.status_period`` also a Heartbeat and a
DspStatus.

State machine (hal.messages.DspState):
- SAFE: outputs safe (regulator at its safe voltage, valve at its configured safe
  position); the first valid command with ``enable`` makes it ACTIVE;
- ACTIVE: applies each valid command; ``enable=False`` returns it to SAFE; no valid command
  for ``watchdog_timeout`` trips the watchdog: outputs safe, Status.WATCHDOG set until the
  next valid command, a Fault(WATCHDOG) sent, ``watchdog_trips`` counted;
- FAULT: a reading out of its configured range, or a chamber pressure above
  ``rig.overpressure`` (its pressure switch), while ACTIVE; outputs safe, latched until a
  DspConfig with ``reset_fault``;
- BOOT: after an injected reboot the DSP is silent and deaf for ``rig.reboot_time``, then
  restarts with its sample number at 0 and _REBOOTED set for one status period.

Out-of-range commands (voltage outside the calibration, an unknown valve position) are
counted in ``rx_bad``, flagged with _CMD_REJECTED until the next status, reported once
per status period as Fault(CMD_RANGE), and never applied: the previous command stays.

``events`` keeps (tick, what) for every injection, every change of state and every safe
request (a command with ``enable=False`` after an enabling one), so that a fault report
measures from the tick of the injection; the owner of the clock drains it (hal.sim.server
writes it out with wall-clock times).
"""

from __future__ import annotations

import enum
import math
import random
from collections import deque

from hal.config import RigConfig
from hal.devices import PositionSensor, PressureSensor, Regulator
from hal.messages import (STATUS, VALVES, CommandFrame, DspConfig, DspState, DspStatus, Fault, Heartbeat, Inject,
                          InjectKind, Message, SensorFrame, Status, Valve)
from pneuservo.config.schema import Config
import pneuservo.plant as plants
from pneuservo.plant.base import Plant

_FOREVER = 1 << 62
# The status flags as plain ints: the DSP sets and clears several every tick, and IntFlag's
# operators are Python code; the frames carry the Status member (hal.messages.STATUS).
_WATCHDOG, _SENSOR_FAULT, _CMD_REJECTED, _OVERPRESSURE, _END_STOP, _REBOOTED, _INJECTED = (
    int(f) for f in (Status.WATCHDOG, Status.SENSOR_FAULT, Status.CMD_REJECTED, Status.OVERPRESSURE,
                     Status.END_STOP, Status.REBOOTED, Status.INJECTED))
MAX_DELAY = 1.0  # [s] longest injectable sensor delay
EVENTS = 256  # events kept when nobody drains them


PRESSURES = 1.0  # the magnitude of a STUCK or RANGE injection that hits the pressure sensors only

class FaultCode(enum.IntEnum):
    """Fault.code and DspStatus.fault_code."""

    NONE = 0
    WATCHDOG = 1  # value: seconds since the last valid command
    CMD_RANGE = 2  # value: the rejected voltage [V] (or valve code)
    SENSOR_RANGE = 3  # value: the offending reading (SI)
    REBOOT = 4  # value: reboot count
    OVERPRESSURE = 5  # value: the higher chamber pressure [Pa abs]


def parse_inject(text: str) -> Inject:
    """'KIND[:MAGNITUDE[:DURATION[:FREQUENCY]]]' (kind case-insensitive) -> Inject; raises
    KeyError on an unknown kind, ValueError on a number that is not one."""
    kind, _, rest = text.strip().partition(":")
    values = [float(v) for v in rest.split(":") if v] if rest else []
    return Inject(InjectKind[kind.upper()], *values)


class EmulatedDSP:
    """A DSP in front of a simulated plant. Outputs: ``voltage`` [V] and ``valve``."""

    def __init__(self, cfg: Config, seed: int | None = None, plant: Plant | None = None) -> None:
        rig: RigConfig = cfg.rig
        self.cfg = cfg
        self.dt = cfg.loop.period
        seed = cfg.simulator.seed if seed is None else seed
        self.plant = plant if plant is not None else plants.make_plant(cfg, seed)
        self._step_valve = getattr(self.plant, "step_valve", None)
        self.regulator = Regulator(rig.regulator)
        self.position = PositionSensor(rig.position)
        self.pressure = PressureSensor(rig.pressure)
        self.node = rig.can.node_id
        self._faults: list[Fault] = []  # sent at the end of this tick
        self.status_ticks = max(1, self._ticks(rig.status_period))
        self.reboot_ticks = self._ticks(rig.reboot_time)
        self.rng = random.Random(seed)  # the injections' randomness, apart from the plant's
        self.ticks = 0  # periods since construction; the plant's clock, kept across reboots
        self.rx_ok = 0
        self.rx_bad = 0
        self.link_bad = 0  # frames the link's codec dropped; set by the owner of the link
        self.watchdog_trips = 0
        self.reboots = 0
        self.pc_heartbeats = 0
        self.Fw = 0.0
        self.events: deque[tuple[int, str]] = deque(maxlen=EVENTS)
        self._state_seen = DspState.BOOT
        self._enabled_seen = False
        self._clear_injections()
        self._boot()

    # -- lifecycle ---------------------------------------------------------------------

    def _ticks(self, seconds: float) -> int:
        return max(0, round(seconds / self.dt))

    def _boot(self) -> None:
        """Start (or restart) as from power-on: the configured defaults, outputs safe."""
        rig = self.cfg.rig
        self.watchdog_ticks = self._ticks(rig.watchdog_timeout)  # a DspConfig must be sent again
        self.safe_valve = Valve[rig.valve.safe]
        self.state = DspState.SAFE
        self.seq = 0
        self.boot_tick = self.ticks
        self.last_cmd_tick = self.ticks
        self._flags = _REBOOTED
        self.fault_code = FaultCode.NONE
        self._rejected_reported = False
        self._outputs_safe()

    def _outputs_safe(self) -> None:
        self.voltage = self.regulator.safe_voltage
        self.valve = self.safe_valve

    def _clear_injections(self) -> None:
        self.until = [0] * len(InjectKind)  # tick at which each injection ends; 0 = off
        self.magnitude = [0.0] * len(InjectKind)
        self.frequency = 0.0
        self.sine_t0 = 0
        self.stuck_x = 0.0
        self.stuck_p = (0.0, 0.0)
        self.delayed: deque[tuple[int, Message]] = deque()
        self.rebooting_until = 0

    @property
    def flags(self) -> Status:
        """The status flags the next frames carry."""
        return STATUS[self._flags]

    @property
    def t(self) -> float:
        """Simulated time [s] since construction."""
        return self.ticks * self.dt

    @property
    def uptime(self) -> float:
        return (self.ticks - self.boot_tick) * self.dt

    # -- input -------------------------------------------------------------------------

    def on_message(self, msg: Message) -> None:
        """Take one message from the PC (already past the codec's CRC and counter check)."""
        if self.rebooting_until:
            return  # a rebooting DSP hears nothing
        if self.until[InjectKind.COMMAND_LOSS] and self._active(InjectKind.COMMAND_LOSS) and \
                self.rng.random() < self.magnitude[InjectKind.COMMAND_LOSS]:
            return  # lost on the way
        self._on_message(msg)
        if self.state != self._state_seen:
            self._note_state()

    def _on_message(self, msg: Message) -> None:
        if type(msg) is CommandFrame:
            self._command(msg)
        elif type(msg) is Heartbeat:
            self.rx_ok += 1
            self.pc_heartbeats += 1
        elif type(msg) is DspConfig:
            self._configure(msg)
        elif type(msg) is Inject:
            try:
                self.inject(msg)
            except ValueError:
                self.rx_bad += 1
                return
            self.rx_ok += 1
        else:
            self.rx_bad += 1  # a DSP-to-PC message sent to the DSP

    def _command(self, cmd: CommandFrame) -> None:
        if cmd.valve not in (0, 1) or not self.regulator.accepts(cmd.voltage):
            self._reject(cmd.voltage if math.isfinite(cmd.voltage) and cmd.valve in (0, 1) else float(cmd.valve))
            return
        self.rx_ok += 1
        self.last_cmd_tick = self.ticks
        if cmd.enable != self._enabled_seen:
            self._enabled_seen = cmd.enable
            if not cmd.enable:
                self.events.append((self.ticks, "safe request"))
        if self.state == DspState.FAULT:
            return
        if not cmd.enable:
            self.state = DspState.SAFE
            self._outputs_safe()
            return
        self.state = DspState.ACTIVE
        self._flags &= ~_WATCHDOG
        self.voltage = float(cmd.voltage)
        self.valve = VALVES[cmd.valve]

    def _reject(self, value: float) -> None:
        self.rx_bad += 1
        self._flags |= _CMD_REJECTED
        if not self._rejected_reported:
            self._rejected_reported = True
            self._faults.append(Fault(FaultCode.CMD_RANGE, value))

    def _configure(self, msg: DspConfig) -> None:
        if not (msg.watchdog_timeout > 0 and msg.safe_valve in (0, 1)):
            self.rx_bad += 1
            return
        self.rx_ok += 1
        self.watchdog_ticks = self._ticks(msg.watchdog_timeout)
        self.safe_valve = Valve(msg.safe_valve)
        if msg.reset_fault and self.state == DspState.FAULT:
            self.state = DspState.SAFE
            self.fault_code = FaultCode.NONE
            self._flags &= ~(_SENSOR_FAULT | _OVERPRESSURE)
        if self.state != DspState.ACTIVE:
            self._outputs_safe()

    def inject(self, inj: Inject) -> None:
        """Start a fault or an external force (hal.messages.InjectKind); CLEAR stops all.

        Raises ValueError on an unknown kind, a non-finite or negative parameter, or a delay
        over MAX_DELAY (the frames a delay holds back must stay few).
        """
        kind = InjectKind(inj.kind)
        if not all(math.isfinite(v) for v in (inj.magnitude, inj.duration, inj.frequency)) or inj.duration < 0:
            raise ValueError(f"inject {kind.name}: parameters must be finite, duration >= 0")
        if kind == InjectKind.DELAY and not 0 <= inj.magnitude <= MAX_DELAY:
            raise ValueError(f"inject DELAY: {inj.magnitude} s outside [0, {MAX_DELAY}] s")
        if kind in (InjectKind.LOSS, InjectKind.COMMAND_LOSS) and not 0 <= inj.magnitude <= 1:
            raise ValueError(f"inject {kind.name}: fraction {inj.magnitude} outside [0, 1]")
        if kind == InjectKind.OVERPRESSURE and not inj.magnitude > 0:
            raise ValueError(f"inject OVERPRESSURE: pressure {inj.magnitude} Pa must be > 0")
        self.events.append((self.ticks, "inject " + kind.name.lower()))
        if kind == InjectKind.CLEAR:
            pending = list(self.delayed)
            self._clear_injections()
            self._release = pending  # frames held by a delay go out at the next tick
            return
        if kind == InjectKind.REBOOT:
            self.rebooting_until = self.ticks + max(1, self.reboot_ticks)
            self.reboots += 1
            self.state = DspState.BOOT
            self._outputs_safe()
            self._note_state()  # a rebooting DSP's ticks return before they note anything
            return
        # Active over the next n ticks: ticks + 1 .. ticks + n.
        end = self.ticks + self._ticks(inj.duration) + 1 if inj.duration > 0 else _FOREVER
        self.until[kind] = end
        self.magnitude[kind] = float(inj.magnitude)
        if kind == InjectKind.SINE:
            self.frequency = float(inj.frequency)
            self.sine_t0 = self.ticks
        elif kind == InjectKind.STUCK:
            self.stuck_x, self.stuck_p = self._last_x, self._last_p

    # -- one period --------------------------------------------------------------------

    _release: list | None = None
    _last_x = 0.0
    _last_p = (0.0, 0.0)

    def _active(self, kind: InjectKind) -> bool:
        end = self.until[kind]
        if end and self.ticks >= end:
            self.until[kind] = 0
            return False
        return end != 0

    def _force(self) -> float:
        Fw = 0.0
        if self._active(InjectKind.IMPULSE):
            Fw += self.magnitude[InjectKind.IMPULSE]
        if self._active(InjectKind.STEP):
            Fw += self.magnitude[InjectKind.STEP]
        if self._active(InjectKind.SINE):
            Fw += self.magnitude[InjectKind.SINE] * math.sin(
                2 * math.pi * self.frequency * (self.ticks - self.sine_t0) * self.dt)
        return Fw

    def _apply(self, Fw: float) -> None:
        """Step the plant one period under the outputs (voltage, valve) and the force Fw."""
        p_set = self.regulator.pressure(self.voltage)
        if self._step_valve is not None:
            self._step_valve(p_set, self.valve, Fw)
        else:  # the linear plant has no valve: the signed pressure is its input
            self.plant.step(p_set if self.valve == Valve.A else -p_set, Fw)

    def tick(self) -> list[Message]:
        """Advance one period: apply outputs, step the plant, return what the DSP sends."""
        self.ticks += 1
        self.Fw = self._force()
        self._apply(self.Fw)
        if self.rebooting_until:
            if self.ticks < self.rebooting_until:
                return []
            self.rebooting_until = 0
            self._boot()
            self.boot_tick -= 1  # this tick is the first one of the new uptime
            self._faults.append(Fault(FaultCode.REBOOT, float(self.reboots)))
        out: list[Message] = []
        if self._release:
            out.extend(m for _, m in self._release)
            self._release = None
        self._watchdog()
        self._sample(out)
        if (self.ticks - self.boot_tick) % self.status_ticks == 0:
            if not (self.until[InjectKind.HEARTBEAT] and self._active(InjectKind.HEARTBEAT)):
                out.append(Heartbeat(self.node, self.state, self.uptime))
            out.append(DspStatus(self.state, STATUS[self._flags], self.rx_ok, self.rx_bad + self.link_bad,
                                 self.watchdog_trips, int(self.fault_code)))
            self._flags &= ~(_CMD_REJECTED | _REBOOTED)
            self._rejected_reported = False
        if self._faults:
            out.extend(self._faults)
            self._faults.clear()
        if self.state != self._state_seen:
            self._note_state()
        if self.until[InjectKind.SILENCE] and self._active(InjectKind.SILENCE):
            return []
        return out

    def _note_state(self) -> None:
        self._state_seen = self.state
        self.events.append((self.ticks, "state " + self.state.name))

    def _watchdog(self) -> None:
        if self.state == DspState.ACTIVE and self.ticks - self.last_cmd_tick >= self.watchdog_ticks:
            self.state = DspState.SAFE
            self._outputs_safe()
            self._flags |= _WATCHDOG
            self.watchdog_trips += 1
            self.fault_code = FaultCode.WATCHDOG
            self._faults.append(Fault(FaultCode.WATCHDOG, (self.ticks - self.last_cmd_tick) * self.dt))

    def _sample(self, out: list[Message]) -> None:
        m = self.plant.measure()
        x, p1, p2 = m.x, m.p1, m.p2
        self._last_x, self._last_p = x, (p1, p2)
        until = self.until
        injected = False
        if until[InjectKind.STUCK] and self._active(InjectKind.STUCK):
            if self.magnitude[InjectKind.STUCK] == PRESSURES:
                p1, p2 = self.stuck_p
            else:
                x = self.stuck_x
            injected = True
        if until[InjectKind.NOISE] and self._active(InjectKind.NOISE):
            x += self.rng.gauss(0.0, self.magnitude[InjectKind.NOISE])
            injected = True
        if until[InjectKind.RANGE] and self._active(InjectKind.RANGE):
            # Past the configured limits (a broken sensor) but inside what the wire can carry,
            # so that the PC, not the codec, has to catch it.
            if self.magnitude[InjectKind.RANGE] != PRESSURES:
                x = self.position.cfg.x_max + 0.01
            p1 = p2 = 0.5 * self.pressure.cfg.p_min
            injected = True
        if until[InjectKind.JUMP] and self._active(InjectKind.JUMP):
            x += self.magnitude[InjectKind.JUMP]
            injected = True
        if until[InjectKind.OVERPRESSURE] and self._active(InjectKind.OVERPRESSURE):
            p1 = self.magnitude[InjectKind.OVERPRESSURE]
            injected = True
        if until[InjectKind.END_STOP] and self._active(InjectKind.END_STOP):
            self._flags |= _END_STOP
            injected = True
        else:
            self._flags &= ~_END_STOP
        p = p1 if p1 > p2 else p2
        if p > self.cfg.rig.overpressure:  # the DSP's own pressure switch: latched like a range fault
            self._flags |= _OVERPRESSURE
            if self.state == DspState.ACTIVE:
                self.state = DspState.FAULT
                self._outputs_safe()
                self.fault_code = FaultCode.OVERPRESSURE
                self._faults.append(Fault(FaultCode.OVERPRESSURE, p))
        elif self.state != DspState.FAULT:
            self._flags &= ~_OVERPRESSURE
        if not self.position.in_range(x):  # pressures: the PC falls back to position only
            self._flags |= _SENSOR_FAULT
            if self.state == DspState.ACTIVE:
                self.state = DspState.FAULT
                self._outputs_safe()
                self.fault_code = FaultCode.SENSOR_RANGE
                self._faults.append(Fault(FaultCode.SENSOR_RANGE, x))
        elif self.state != DspState.FAULT:
            self._flags &= ~_SENSOR_FAULT
        flags = self._flags
        lost = until[InjectKind.LOSS] and self._active(InjectKind.LOSS)
        delayed = until[InjectKind.DELAY] and self._active(InjectKind.DELAY)
        if injected or lost or delayed or until[InjectKind.SILENCE]:
            flags |= _INJECTED
        frame = SensorFrame(self.seq, x, p1, p2, STATUS[flags])
        self.seq += 1
        if lost and self.rng.random() < self.magnitude[InjectKind.LOSS]:
            return
        queue = self.delayed
        if delayed:
            queue.append((self.ticks + self._ticks(self.magnitude[InjectKind.DELAY]), frame))
        elif queue:
            queue.append((self.ticks, frame))  # a delay just ended: keep the order, flush below
        else:
            out.append(frame)
            return
        while queue and queue[0][0] <= self.ticks:
            out.append(queue.popleft()[1])
