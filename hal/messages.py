"""The messages between the PC and the DSP, in SI units, independent of the link.

The CAN codec (DBC + cantools) and the serial codec (COBS + CRC-16) both carry exactly
these; end-to-end protection (rolling counter, CRC) is added and checked by the codecs, so
a message that reaches the application has passed it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Valve(enum.IntEnum):
    """5/2 valve position: which chamber the regulated pressure feeds."""

    B = 0  # chamber 2 fed, chamber 1 exhausts (retract)
    A = 1  # chamber 1 fed, chamber 2 exhausts (extend)


class DspState(enum.IntEnum):
    BOOT = 0
    SAFE = 1  # outputs at the safe state (regulator 0 V, valve safe), waiting for valid commands
    ACTIVE = 2  # applying commands
    FAULT = 3  # latched until a reset request


class Status(enum.IntFlag):
    """Status flags in every sensor frame."""

    NONE = 0
    WATCHDOG = 1  # no valid command for the watchdog timeout: outputs safe
    SENSOR_FAULT = 2  # a reading out of range or stuck
    CMD_REJECTED = 4  # at least one command dropped since the last status
    OVERPRESSURE = 8
    END_STOP = 16
    REBOOTED = 32  # first frames after a (re)boot
    INJECTED = 64  # a fault injection is active (bench only)


# Every Status by its int (the wire's 7 bits) and every Valve by its: a tuple index on the
# per-frame path instead of an enum call, which is Python code (~0.5 us a call).
STATUS = tuple(Status(v) for v in range(1 << 7))
VALVES = (Valve.B, Valve.A)


@dataclass(slots=True)
class SensorFrame:
    """DSP -> PC at 1 kHz: one consistent sample."""

    seq: int  # DSP sample number (the codec carries it modulo its counter width)
    x: float  # piston position [m] from the chamber-1 end
    p1: float  # chamber 1 pressure [Pa abs]
    p2: float  # chamber 2 pressure [Pa abs]
    status: Status = Status.NONE


@dataclass(slots=True)
class CommandFrame:
    """PC -> DSP at 1 kHz: regulator voltage and valve position."""

    seq: int
    voltage: float  # regulator analog input [V]
    valve: Valve
    enable: bool = True  # False asks the DSP for its safe state


@dataclass(slots=True)
class Heartbeat:
    """Both ways at 10 Hz: node liveness."""

    node: int
    state: DspState
    uptime: float  # [s]


@dataclass(slots=True)
class DspStatus:
    """DSP -> PC at 10 Hz: state and health counters."""

    state: DspState
    flags: Status
    rx_ok: int
    rx_bad: int  # commands dropped: CRC, counter, length, range
    watchdog_trips: int
    fault_code: int = 0


@dataclass(slots=True)
class Fault:
    """DSP -> PC on a fault: a code and one value that explains it."""

    code: int
    value: float = 0.0


@dataclass(slots=True)
class DspConfig:
    """PC -> DSP at start-up: watchdog timeout and safe valve position."""

    watchdog_timeout: float  # [s]
    safe_valve: Valve
    reset_fault: bool = False


class InjectKind(enum.IntEnum):
    CLEAR = 0
    LOSS = 1  # magnitude: fraction of sensor frames dropped
    DELAY = 2  # magnitude: extra latency [s]
    STUCK = 3  # position reading frozen (magnitude 1: the two pressure readings instead)
    NOISE = 4  # magnitude: extra position noise [m RMS]
    SILENCE = 5  # the DSP sends nothing
    RANGE = 6  # readings out of range (magnitude 1: the two pressure readings only)
    REBOOT = 7
    IMPULSE = 8  # force [N] for duration [s]
    STEP = 9  # force [N] from now on (or for duration)
    SINE = 10  # force amplitude [N] at frequency [Hz]
    OVERPRESSURE = 11  # chamber 1 reads magnitude [Pa abs] (0: 1.1 x rig.overpressure)
    END_STOP = 12  # the end-stop switch is closed
    JUMP = 13  # magnitude [m] added to the position reading
    HEARTBEAT = 14  # the DSP's heartbeat stops (sensor frames go on)
    COMMAND_LOSS = 15  # magnitude: fraction of the PC's messages the DSP never hears


@dataclass(slots=True)
class Inject:
    """Bench -> emulated DSP: a fault or an external force (hal.sim only)."""

    kind: InjectKind
    magnitude: float = 0.0
    duration: float = 0.0  # [s]; 0 = until cleared
    frequency: float = 0.0  # sine force [Hz]


Message = SensorFrame | CommandFrame | Heartbeat | DspStatus | Fault | DspConfig | Inject
