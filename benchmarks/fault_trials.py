"""The fault report's trials: how each fault code is provoked, and the bound each time is held to.

One ``Trial`` is one provocation (an injection into the emulated DSP, or something the PC
side does wrong on purpose) and the codes it demonstrates, each with a ``Bound``: the
largest time from the injection to the fault that the configuration or issue 11 allows, and
where that number comes from. The same trials run in process (benchmarks/faults.py, simulated
time) and over the bus (benchmarks/faults_bus.py, sim-plant as its own process).

The bounds are on the fault; the safe output is held to the fault's bound plus one period
(``disable`` level: the safe output goes out in the cycle of the fault and the DSP takes it
in its next period) or plus the quick stop and its hold (``stop`` level: ``stop_time``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from hal.messages import InjectKind as K
from pneuservo.config.schema import Config
from pneuservo.daemon.supervisor import FaultCode as F
from pneuservo.fallback import STUCK_TIME

BoundFn = Callable[[Config], tuple[float, str]]
REPLAY_RECORD = 0.5  # [s] of the bus the replay attacks record before they send it again (fault_attacks)

# What the drive does while the fault is provoked: a slow sine, so that a stuck sensor is
# a sensor stuck while the drive commands motion (issue 11, part 3).
MOTION = "sine:amplitude=0.01,frequency=1"
MOTION_PEAK_SPEED = 2 * 3.141592653589793 * 0.01 * 1.0  # [m/s] of MOTION


@dataclass(frozen=True)
class Trial:
    """One provocation. ``action`` is (verb, *args): ('inject', kind, magnitude, duration), ('reject',) a command out of the DSP's range sent on the
    PC's own link, ('force', newton, hz) a load step (hz 0) or sine, ('command', name, args), ('overruns', n) n overrun events, ('stall', n, seconds) n stops of the
    loop process, ('nan',) / ('raise',) a controller whose update returns NaN / raises,
    ('gains', kind, values) a gains command, ('tx_fail', seconds) every send of the PC's link failing,
    ('attack', name, seconds) one of benchmarks.fault_attacks' (bus only); ``setup`` a trajectory or 'near_end'; ``run``
    the seconds to watch after it; ``clear`` an Inject(CLEAR) when the watch ends."""

    name: str
    action: tuple  # the trials run in this order; end_position last, as it leaves the piston outside
    codes: dict[F, BoundFn]
    setup: str = MOTION
    run: float = 1.0
    clear: bool = True
    bus: bool = True  # can it be provoked from outside the PC (over the bus)?
    inproc: bool = True  # does it need no bus?
    why_not_bus: str = ""
    reenable: bool = False  # over the bus: disable and enable first (what the last trial left must not carry over)


def period(cfg: Config) -> float:
    return cfg.loop.period


def stop_time(cfg: Config) -> float:
    """Upper bound of the quick stop from MOTION: v/a + a/j, plus one period, plus its hold
    until the piston is still (drive.dwell below drive.stop_speed), at most drive.stop_timeout."""
    d = cfg.drive
    return (MOTION_PEAK_SPEED / d.quick_stop_deceleration + d.quick_stop_deceleration / d.quick_stop_jerk
            + period(cfg) + d.stop_timeout)


def _first_frame(cfg: Config) -> tuple[float, str]:
    return period(cfg), "the first frame after the injection (1 period)"


def _b(expr: Callable[[Config], float], text: str) -> BoundFn:
    return lambda cfg: (expr(cfg), text)


def _codes() -> set[int]:
    return {int(c) for c in F}


# Codes issue 11 adds, by number until they are in FaultCode: a trial for each runs already, and
# its row says whether the code exists on the commit the report ran on.
PENDING = {106: "position_jump", 405: "oscillation", 209: "bus_error", 210: "e2e_refused"}


def code_name(code: int) -> str:
    try:
        return F(code).name.lower()
    except ValueError:
        return PENDING.get(code, f"code_{code}")


def defined(code: int) -> bool:
    return code in _codes()


TRIALS: tuple[Trial, ...] = (
    Trial("silence", ("inject", K.SILENCE, 0.0, 0.1), {
        F.SENSOR_STALE: _b(lambda c: c.safety.sensor_timeout + period(c),
                           "safety.sensor_timeout + 1 period"),
        F.RIG_ERROR: _b(lambda c: c.rig.sensor_timeout + period(c), "rig.sensor_timeout + 1 period")}),
    Trial("range", ("inject", K.RANGE, 0.0, 0.02), {
        F.SENSOR_RANGE: _first_frame,
        F.DSP_SENSOR_FAULT: _b(lambda c: 0.02 + period(c),
                               "the injection's 20 ms, then the first frame in range (DSP latched)"),
        F.DSP_FAULT: _b(lambda c: c.rig.status_period + period(c),
                        "rig.status_period (the next DspStatus) + 1 period")}),
    Trial("stuck", ("inject", K.STUCK, 0.0, 0.0), {
        F.SENSOR_STUCK: _b(lambda c: 0.05, "issue 11 part 3: within 50 ms while the drive commands motion")}),
    Trial("overpressure", ("inject", K.OVERPRESSURE, -1.0, 0.01), {
        F.PRESSURE: _first_frame, F.DSP_OVERPRESSURE: _first_frame,
        F.DSP_FAULT: _b(lambda c: c.rig.status_period + period(c),
                        "rig.status_period (the next DspStatus) + 1 period")}),
    Trial("position_jump", ("inject", K.JUMP, 0.02, 0.05), {
        106: _b(lambda c: 0.05 + period(c), "issue 11 part 3: a jump that persists is a fault (this one lasts 50 ms) + 1 period")}),
    Trial("heartbeat", ("inject", K.HEARTBEAT, 0.0, 1.0), {
        F.DSP_HEARTBEAT: _b(lambda c: c.safety.heartbeat_timeout + period(c),
                            "safety.heartbeat_timeout + 1 period (the last heartbeat came before the injection)")}),
    Trial("command_loss", ("inject", K.COMMAND_LOSS, 1.0, 0.2), {
        F.DSP_WATCHDOG: _b(lambda c: c.rig.watchdog_timeout + period(c), "rig.watchdog_timeout + 1 period")}),
    Trial("end_stop", ("inject", K.END_STOP, 0.0, 0.005), {F.DSP_END_STOP: _first_frame}),
    Trial("reboot", ("inject", K.REBOOT, 0.0, 0.0), {
        F.SENSOR_STALE: _b(lambda c: c.safety.sensor_timeout + period(c), "safety.sensor_timeout + 1 period"),
        F.DSP_REBOOTED: _b(lambda c: c.rig.reboot_time + period(c),
                           "rig.reboot_time, then the first frame after the boot")}, clear=False),
    Trial("command_rejected", ("reject",), {
        F.DSP_CMD_REJECTED: _first_frame}, bus=False,
        why_not_bus="only the PC's own sender passes the codec's checks; a forged one is the 'forged' attack"),
    Trial("following_error", ("force", 520.0, 0.5), {
        F.FOLLOWING_ERROR: _b(lambda c: math.asin(480 / 520) / (2 * math.pi * 0.5) + 0.1 + c.safety.following_time,
                              "the 520 N, 0.5 Hz load passes the cylinder's ~480 N after 0.37 s, the error then "
                              "passes safety.following_error within 0.1 s, + safety.following_time")}, run=1.5),
    Trial("reference_clipped", ("command", "trajectory", {"spec": "ramp:slope=0.2"}), {
        F.REFERENCE_CLIPPED: _b(lambda c: (c.safety.x_max - 0.15) / 0.2 + period(c),
                                "a 0.2 m/s ramp from mid stroke reaches safety.x_max, + 1 period")}, setup=""),
    Trial("overruns", ("overruns", 30, 0.004), {
        F.OVERRUN_RATE: _b(lambda c: (c.safety.overrun_max + 1) * 0.004 + period(c),
                           "the (safety.overrun_max + 1)th overrun of a stall every 4 ms, + 1 period")},
          bus=True),
    Trial("not_finite", ("nan",), {F.NOT_FINITE: _first_frame}, bus=False,
          why_not_bus="every input is range-checked by the codec; a NaN can only come from the PC's own code"),
    Trial("internal", ("raise",), {F.INTERNAL: _first_frame}, bus=False,
          why_not_bus="an exception in the drive's update is a software fault of the PC"),
    Trial("oscillation", ("gains", "mdsc", {"k1": 1.0e6}), {
        405: _b(lambda c: 0.15, "issue 11 part 2: within 150 ms of the limit cycle")}),
    Trial("bus_error", ("tx_fail", 1.0), {
        209: _b(lambda c: c.rig.e2e.fault_time + 2 * period(c),
                "issue 11 part 4: a persistent bus failure is a fault (this one: every send of the PC's link "
                "fails, as a CAN transmitter whose frames nobody acknowledges): rig.e2e.fault_time + 2 periods")},
          bus=False, why_not_bus="another node can only send frames, which are counted as malformed or refused "
                                 "while the control goes on (the attack rows); a failing bus call is the PC's own "
                                 "driver's"),
    Trial("e2e_refused", ("attack", "replay_lossy", 1.5), {
        210: _b(lambda c: REPLAY_RECORD + 1.5 * c.rig.e2e.fault_time + 2 * period(c),
                "issue 11 part 4: persistent refusals are a fault (this one: 0.5 s recorded, then replayed "
                "while 30 % of the sensor frames are lost): the recording, two half-windows of "
                "rig.e2e.fault_time with losses and refusals (the first partly), + 2 periods")},
          inproc=False, setup=""),
    # issue 10 part 6: the pressures fail, the loop keeps control on position only (a warning)
    Trial("pressure_range", ("inject", K.RANGE, 1.0, 0.02), {F.PRESSURE_FALLBACK: _first_frame}, reenable=True),
    Trial("pressure_stuck", ("inject", K.STUCK, 1.0, 0.0), {
        F.PRESSURE_FALLBACK: _b(lambda c: STUCK_TIME + period(c),
                                "pneuservo.fallback.STUCK_TIME of bit-identical readings while the piston "
                                "moves, + 1 period")}, reenable=True),
    Trial("end_position", ("force", -600.0, 0.0), {
        F.END_POSITION: _b(lambda c: 0.1, "a 600 N load beats the cylinder (about 480 N at 6 bar on its "
                                          "32 mm bore): 10 mm + safety.x_margin of travel in 100 ms")},
          setup="near_end", reenable=True),
)


def covered() -> set[int]:
    return {int(code) for t in TRIALS for code in t.codes}


def uncovered() -> list[F]:
    """Fault codes no trial provokes (new codes that landed after this table)."""
    return sorted({F(c) for c in _codes()} - covered() - {F.NONE}, key=int)


@dataclass
class Row:
    """One code's figures from one trial (seconds from the injection; None: did not happen)."""

    code: int
    name: str
    trial: str
    where: str  # 'in process' | 'bus'
    bound: float | None
    source: str
    level: str = ""
    fault: float | None = None
    safe_written: float | None = None
    dsp_safe: float | None = None
    safe_bound: float | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def applies(self) -> bool:
        return not self.note.startswith("in process only")

    @property
    def ok(self) -> bool:
        if not self.applies:
            return True
        if self.fault is None or self.bound is None or self.fault > self.bound:
            return False
        if self.level == "warning" or self.safe_bound is None:
            return True
        return self.dsp_safe is not None and self.dsp_safe <= self.safe_bound

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("code", "name", "trial", "where", "bound", "source", "level", "fault",
                                             "safe_written", "dsp_safe", "safe_bound", "note")}
        d["ok"] = self.ok if self.applies else None
        d.update(self.extra)
        return d


def safe_bound(cfg: Config, bound: float, level: str) -> float | None:
    if level == "disable":
        return bound + period(cfg)
    if level == "stop":
        return bound + stop_time(cfg)
    return None
