"""The safety supervisor: every check the drive makes, its fault codes, levels and history.

Pure and steppable: ``check`` takes the time as an argument and never reads a clock, so a
test drives it cycle by cycle. Each check is a condition evaluated every cycle; a fault is
recorded on the condition's rising edge only (a persisting cause makes one record, not one
per millisecond), and ``active`` holds the conditions true now, which is what
``reset-fault`` and ``enable`` are refused on.

Levels (docs/daemon.md): ``warning`` is recorded only; ``stop`` makes an enabled drive
quick-stop, then DISABLED; ``disable`` puts the outputs safe at once and latches FAULT.

Positions are the rig's absolute positions [m] from the chamber-1 end; pressures [Pa abs].
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

from hal.messages import Status
from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import OutputLimits
from pneuservo.daemon.plausibility import JumpFilter, OscillationDetector, StuckDetector

HISTORY = 256  # fault records kept; older ones are dropped
# How far a recovery's band reaches past the enable position at least [m]: a piston held where
# it was enabled reads its sensor's noise about that position, and x_margin may be 0.
RECOVERY_SLACK = 0.001


class FaultCode(enum.IntEnum):
    """Fault codes: 1xx sensor, 2xx DSP, 3xx motion, 4xx loop and control."""

    NONE = 0
    SENSOR_STALE = 101  # value: sample age [s]
    SENSOR_RANGE = 102  # value: the position reading [m] (non-finite or outside the rig's range)
    SENSOR_STUCK = 103  # value: seconds the reading has not changed
    PRESSURE = 104  # value: the higher chamber pressure [Pa abs]
    PRESSURE_FALLBACK = 105  # warning: pressure sensors missing or failed, position-only estimator; value: 1 not finite/out of range, 2 stuck
    POSITION_JUMP = 106  # value: the rejected reading's distance from the last one believed [m]
    DSP_HEARTBEAT = 201  # value: heartbeat age [s]
    DSP_WATCHDOG = 202
    DSP_SENSOR_FAULT = 203
    DSP_OVERPRESSURE = 204
    DSP_END_STOP = 205
    DSP_REBOOTED = 206
    DSP_FAULT = 207  # value: the DSP's fault code (DspStatus.fault_code)
    DSP_CMD_REJECTED = 208
    BUS_ERROR = 209  # external (hal.rig.BusFault): the bus failed persistently; value: seconds of errors
    E2E_REFUSED = 210  # external (hal.rig.BusFault): frames refused while sensor frames go missing; value: refused
    END_POSITION = 301  # value: measured position [m]
    FOLLOWING_ERROR = 302  # value: x_ref - x [m]
    REFERENCE_CLIPPED = 303  # value: the unclipped reference [m]
    NOT_FINITE = 401  # value: 1 estimate, 2 command
    OVERRUN_RATE = 402  # value: overruns in the window
    RIG_ERROR = 403  # external: the loop caught a RigError
    INTERNAL = 404  # external: an exception in the drive's update
    OSCILLATION = 405  # value: the tracking error x_ref - x [m]
    # aliases (same codes) under the names pneuservo.daemon.loop looks up
    SENSOR_TIMEOUT = 403
    NAN_GUARD = 401


class FaultLevel(enum.Enum):
    WARNING = "warning"
    STOP = "stop"
    DISABLE = "disable"


SEVERITY = {FaultLevel.WARNING: 0, FaultLevel.STOP: 1, FaultLevel.DISABLE: 2}

# Conditions that block reset-fault while they hold: causes the PC itself measures. The
# DSP's latched flags are cleared by the reset request itself (they block enable instead);
# the rest are events (they hold only while enabled, or are transient).
BLOCKS_RESET = frozenset({FaultCode.SENSOR_STALE, FaultCode.SENSOR_RANGE, FaultCode.PRESSURE,
                          FaultCode.DSP_HEARTBEAT})
BLOCKS_ENABLE = BLOCKS_RESET | {FaultCode.DSP_SENSOR_FAULT, FaultCode.DSP_OVERPRESSURE, FaultCode.DSP_FAULT}


@dataclass(frozen=True, slots=True)
class FaultRecord:
    """One fault: when [s, loop time], what, how bad, why, and the value that tripped it."""

    t: float
    code: FaultCode
    level: FaultLevel
    message: str
    value: float = 0.0

    def as_dict(self) -> dict:
        return {"t": self.t, "code": int(self.code), "name": self.code.name.lower(),
                "level": self.level.value, "message": self.message, "value": self.value}


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the supervisor ('safety' section). 0 switches a time-based check off
    where the doc says so."""

    x_min: float = spec(0.005, ge=0, le=10, unit="m", doc="software end position, low (absolute)")
    x_max: float = spec(0.295, gt=0, le=10, unit="m", doc="software end position, high (absolute)")
    x_margin: float = spec(0.003, ge=0, le=0.05, unit="m",
                           doc="the measured position may pass the end positions by this much")
    end_position_level: Literal["stop", "disable"] = "stop"
    slew_rate: float = spec(1e8, gt=0, le=1e11, unit="Pa/s", doc="largest rate of change of u")
    following_error: float = spec(0.02, gt=0, le=5, unit="m", doc="at most half the stroke")
    following_time: float = spec(0.2, ge=0, le=10, unit="s", doc="the error must exceed the limit this long")
    following_level: Literal["stop", "disable"] = "disable"
    sensor_timeout: float = spec(0.01, gt=0, le=10, unit="s", doc="largest sample age")
    heartbeat_timeout: float = spec(0.35, gt=0, le=60, unit="s", doc="largest age of the DSP's heartbeat")
    p_max: float = spec(7.5e5, gt=0, le=1e8, unit="Pa abs",
                        doc="largest chamber pressure: at least the largest command plus p_atm, "
                            "inside the pressure sensor's range")
    stuck_time: float = spec(0.5, ge=0, le=60, unit="s",
                             doc="an unchanged position reading this long while enabled is a stuck "
                                 "sensor (needs sensor noise above its resolution); 0 = off")
    stuck_motion_time: float = spec(0.03, ge=0, le=10, unit="s",
                                    doc="... this long while the reference travels stuck_travel; 0 = off")
    stuck_travel: float = spec(0.001, gt=0, le=1, unit="m", doc="reference travel that must show in the reading")
    position_jump: float = spec(0.006, ge=0, le=0.1, unit="m",
                                doc="largest plausible change of the reading per period: the axis's top "
                                    "speed times the period (the simulated rig reaches 4.4 m/s bang-bang "
                                    "between the pressure limits); 0 = off")
    jump_count: int = spec(3, ge=1, le=1000, doc="implausible readings in a row that make a fault")
    oscillation_swings: int = spec(4, ge=0, le=16,
                                   doc="alternating swings of u at its limits toward the reference that "
                                       "make a limit cycle; 0 = off")
    oscillation_band: float = spec(0.002, ge=0, le=1, unit="m", doc="error a swing needs")
    oscillation_window: float = spec(0.15, gt=0, le=10, unit="s",
                                     doc="the swings, or a following error on both sides, inside this time")
    overrun_max: int = spec(20, ge=1, le=10**9, doc="overruns allowed per window")
    overrun_window: float = spec(1.0, gt=0, le=60, unit="s")

    def check(self) -> None:
        if self.x_max <= self.x_min:
            raise Invalid("x_max", f"must be greater than x_min ({self.x_min} m)")


_FIXED_LEVELS = {
    FaultCode.SENSOR_STALE: FaultLevel.DISABLE, FaultCode.SENSOR_RANGE: FaultLevel.DISABLE,
    FaultCode.SENSOR_STUCK: FaultLevel.DISABLE, FaultCode.PRESSURE: FaultLevel.DISABLE,
    FaultCode.POSITION_JUMP: FaultLevel.DISABLE, FaultCode.OSCILLATION: FaultLevel.DISABLE,
    FaultCode.DSP_HEARTBEAT: FaultLevel.DISABLE, FaultCode.DSP_WATCHDOG: FaultLevel.DISABLE,
    FaultCode.DSP_SENSOR_FAULT: FaultLevel.DISABLE, FaultCode.DSP_OVERPRESSURE: FaultLevel.DISABLE,
    FaultCode.DSP_END_STOP: FaultLevel.STOP, FaultCode.DSP_REBOOTED: FaultLevel.DISABLE,
    FaultCode.DSP_FAULT: FaultLevel.DISABLE, FaultCode.DSP_CMD_REJECTED: FaultLevel.WARNING,
    FaultCode.REFERENCE_CLIPPED: FaultLevel.WARNING, FaultCode.NOT_FINITE: FaultLevel.DISABLE,
    FaultCode.OVERRUN_RATE: FaultLevel.STOP, FaultCode.RIG_ERROR: FaultLevel.DISABLE,
    FaultCode.INTERNAL: FaultLevel.DISABLE, FaultCode.BUS_ERROR: FaultLevel.DISABLE,
    FaultCode.E2E_REFUSED: FaultLevel.DISABLE,
    FaultCode.PRESSURE_FALLBACK: FaultLevel.WARNING,
}

_OVERRUN_BUCKETS = 10
# Plain ints: IntFlag's & runs Python-level enum code (~0.5 us each, six per cycle).
_DSP_FLAGS = tuple((int(flag), code) for flag, code in (
    (Status.WATCHDOG, FaultCode.DSP_WATCHDOG), (Status.OVERPRESSURE, FaultCode.DSP_OVERPRESSURE),
    (Status.END_STOP, FaultCode.DSP_END_STOP), (Status.REBOOTED, FaultCode.DSP_REBOOTED),
    (Status.CMD_REJECTED, FaultCode.DSP_CMD_REJECTED)))
_REBOOTED, _SENSOR_FAULT = int(Status.REBOOTED), int(Status.SENSOR_FAULT)
_DSP_MASK = sum(flag for flag, _ in _DSP_FLAGS)


_finite = math.isfinite  # in C: a Python function here was 8 calls a cycle


class Supervisor:
    """The checks of one drive; see the module docstring. ``history`` is the fault history."""

    def __init__(self, cfg: SafetyConfig, dt: float, limits: OutputLimits | None = None) -> None:
        self.dt = dt
        self.history: list[FaultRecord] = []
        self.count = 0  # records ever made
        self.active: set[FaultCode] = set()
        self.latest: dict[FaultCode, FaultRecord] = {}
        self.u_prev = 0.0
        self._started = False
        self._fe_since = math.nan
        self.jump = JumpFilter(cfg.position_jump, cfg.jump_count, dt)
        self.stuck = StuckDetector(cfg.stuck_time, cfg.stuck_motion_time, cfg.stuck_travel)
        self.osc = OscillationDetector(cfg.oscillation_band, cfg.oscillation_swings, cfg.oscillation_window,
                                       cfg.following_error)
        self._jump_d = 0.0
        self._accepted = True
        self._overruns_last = 0
        self._buckets = [0] * _OVERRUN_BUCKETS
        self._bucket = 0
        self._overrun_sum = 0
        self.recovering = False  # enabled outside the end positions: see ``band_from``
        self._recover_x = math.nan  # where, while recovering
        self.configure(cfg, limits)

    def configure(self, cfg: SafetyConfig, limits: OutputLimits | None = None) -> None:
        """New thresholds (reload); the state of every check is kept."""
        self.cfg = cfg
        if limits is not None:
            self.limits = limits
        elif not hasattr(self, "limits"):
            self.limits = OutputLimits()
        self.levels = dict(_FIXED_LEVELS)
        self.levels[FaultCode.END_POSITION] = FaultLevel(cfg.end_position_level)
        self.levels[FaultCode.FOLLOWING_ERROR] = FaultLevel(cfg.following_level)
        self._bucket_len = cfg.overrun_window / _OVERRUN_BUCKETS
        self.band_from(self._recover_x)
        if hasattr(self, "jump"):
            self.jump.configure(cfg.position_jump, cfg.jump_count, self.dt)
            self.stuck.configure(cfg.stuck_time, cfg.stuck_motion_time, cfg.stuck_travel)
            self.osc.configure(cfg.oscillation_band, cfg.oscillation_swings, cfg.oscillation_window,
                               cfg.following_error)

    # -- the command path ------------------------------------------------------------

    def reset_output(self, u0: float = 0.0) -> None:
        """The output the slew limit starts from (0 after a safe output: the regulator at 0)."""
        self.u_prev = u0

    def clamp_and_slew(self, u: float, dt: float) -> float:
        """u clamped to the controller's limits and to +-slew_rate*dt from the last output;
        a NaN (which ``check`` reports) becomes 0, so it never reaches the rig or the slew state."""
        u = self.limits.clamp(u) if u == u else 0.0
        du = self.cfg.slew_rate * dt
        lo, hi = self.u_prev - du, self.u_prev + du
        u = lo if u < lo else hi if u > hi else u
        self.u_prev = u
        return u

    def band_from(self, x: float) -> None:
        """The end-position check's band for an enable at measured position x [m] (NaN: the
        normal one). Inside the end positions it is [x_min - x_margin, x_max + x_margin]. An
        enable outside them is a recovery (docs/run.md): the band is widened to x +- x_margin,
        so that the piston may be brought back in but not pushed further out, and it returns to
        normal from the first cycle the measured position is inside [x_min, x_max]. The widened
        edge is at least RECOVERY_SLACK past x."""
        c = self.cfg
        lo, hi = c.x_min - c.x_margin, c.x_max + c.x_margin
        self.recovering = _finite(x) and not self.target_allowed(x)
        self._recover_x = x if self.recovering else math.nan
        if self.recovering:
            slack = max(c.x_margin, RECOVERY_SLACK)
            lo, hi = min(lo, x - slack), max(hi, x + slack)
        self._lo, self._hi = lo, hi

    def target_allowed(self, x: float) -> bool:
        return self.cfg.x_min <= x <= self.cfg.x_max

    def refuse_target(self, name: str, x: float) -> str:
        """The one-line reason a target is refused, or '' if it is inside the end positions."""
        if self.target_allowed(x):
            return ""
        return (f"{name}: position {x:.6g} m is outside the software end positions "
                f"[{self.cfg.x_min:.6g}, {self.cfg.x_max:.6g}] m")

    # -- the checks ------------------------------------------------------------------

    def plausible(self, t: float, x: float) -> bool:
        """Whether the estimator may take this (valid, fresh) position reading: a jump beyond
        safety.position_jump per period is not taken, and counted (FaultCode 106 if it persists)."""
        jf = self.jump
        ok = jf.accept(t, x)
        self._accepted = ok
        if not ok:
            self._jump_d = x - jf.x_ok
        return ok

    @property
    def rejected(self) -> int:
        """Position readings rejected as implausible, ever."""
        return self.jump.rejected

    def check(self, t: float, sample, x_ref: float, x1: float, x2: float, x3: float, u: float,
              overruns: int = 0, enabled: bool = False, heartbeat_age: float = math.nan,
              dsp_fault: int = 0, v_ref: float = 0.0) -> FaultRecord | None:
        """Evaluate every check on this cycle; return the most severe new fault, or None.

        ``sample`` is a hal.rig.Sample; x_ref, x1..x3 absolute [m, m/s, m/s^2]; u the
        controller's raw output [Pa] (NaN-checked only while ``enabled``); ``overruns`` the
        loop's running total of overrun events (the increase is counted); heartbeat_age [s]
        NaN when unknown; dsp_fault the DspStatus fault code while the DSP reports FAULT;
        v_ref the reference's velocity [m/s]. A reading ``plausible`` rejected this cycle is
        not the position the end-position and following checks see (x1 is). All new faults
        go into the history.
        """
        c = self.cfg
        x = sample.x
        age = sample.age
        stale = age > c.sensor_timeout
        bad = not _finite(x) or (sample.fresh and not sample.valid)
        p = sample.p1 if sample.p1 > sample.p2 else sample.p2
        status = int(sample.status)
        if not self._started:
            # the first frames after power-up carry REBOOTED: that boot is not a fault
            self._started = True
            if status & _REBOOTED:
                self.active.add(FaultCode.DSP_REBOOTED)
        dsp_sensor = bool(status & _SENSOR_FAULT) and not bad
        hb = heartbeat_age > c.heartbeat_timeout
        jumped = self.jump.persists
        xm = x if self._accepted else x1
        if self.recovering and self.target_allowed(xm):
            self.band_from(math.nan)  # brought back inside: the normal band from now on
        # while enabled only: an enable inside starts inside the band, and a recovery's band
        # holds its start, so every excursion is a rising edge
        outside = enabled and _finite(xm) and not (self._lo <= xm <= self._hi)
        e = x_ref - xm
        following = self._following(t, e, enabled)
        st = self.stuck
        stuck = st.update(t, x, sample.fresh, enabled, v_ref, self.dt)
        lim = self.limits
        osc = self.osc.update(t, e, u, lim.u_min, lim.u_max, enabled and _finite(e))
        nf = 0.0 if _finite(x1) and _finite(x2) and _finite(x3) else 1.0
        if enabled and not _finite(u):
            nf = 2.0
        n = self._overrun_count(t, overruns)
        over = n > c.overrun_max
        if not (self.active or stale or bad or p > c.p_max or status & _DSP_MASK or dsp_sensor or dsp_fault or hb
                or jumped or outside or following or stuck or osc or nf or over):
            return None  # nothing to track this cycle (the usual one): no condition is on, none was
        cond = self._cond
        worst = cond(None, FaultCode.SENSOR_STALE, stale, t, age)
        worst = cond(worst, FaultCode.SENSOR_RANGE, bad, t, x)
        worst = cond(worst, FaultCode.PRESSURE, p > c.p_max, t, p)
        for flag, code in _DSP_FLAGS:
            worst = cond(worst, code, bool(status & flag), t, 0.0)
        worst = cond(worst, FaultCode.DSP_SENSOR_FAULT, dsp_sensor, t, 0.0)
        worst = cond(worst, FaultCode.DSP_FAULT, dsp_fault != 0, t, float(dsp_fault))
        worst = cond(worst, FaultCode.DSP_HEARTBEAT, hb, t, heartbeat_age)
        worst = cond(worst, FaultCode.POSITION_JUMP, jumped, t, self._jump_d)
        worst = cond(worst, FaultCode.END_POSITION, outside, t, xm)
        worst = cond(worst, FaultCode.FOLLOWING_ERROR, following, t, e)
        worst = cond(worst, FaultCode.SENSOR_STUCK, stuck, t, t - st.since)
        worst = cond(worst, FaultCode.OSCILLATION, osc, t, e)
        worst = cond(worst, FaultCode.NOT_FINITE, nf != 0.0, t, nf)
        worst = cond(worst, FaultCode.OVERRUN_RATE, over, t, float(n))
        return worst

    def _following(self, t: float, e: float, enabled: bool) -> bool:
        if not enabled or not abs(e) > self.cfg.following_error:
            self._fe_since = math.nan
            return False
        if self._fe_since != self._fe_since:
            self._fe_since = t
        return t - self._fe_since >= self.cfg.following_time

    def _overrun_count(self, t: float, total: int) -> int:
        """Overruns in the last window (fixed buckets: no allocation)."""
        delta = total - self._overruns_last
        self._overruns_last = total
        if delta < 0:  # the loop restarted its count
            delta = 0
        k = int(t / self._bucket_len) if _finite(t) else self._bucket
        b = self._buckets
        if k != self._bucket:
            for i in range(self._bucket + 1, min(k, self._bucket + _OVERRUN_BUCKETS) + 1):
                j = i % _OVERRUN_BUCKETS
                self._overrun_sum -= b[j]
                b[j] = 0
            if k < self._bucket:  # time went back (a new clock): start over
                b[:] = [0] * _OVERRUN_BUCKETS
                self._overrun_sum = 0
            self._bucket = k
        if delta:
            b[k % _OVERRUN_BUCKETS] += delta
            self._overrun_sum += delta
        return self._overrun_sum

    def _cond(self, worst: FaultRecord | None, code: FaultCode, on: bool, t: float,
              value: float) -> FaultRecord | None:
        """Track one condition; on its rising edge record a fault and keep the worst."""
        active = self.active
        if not on:
            if code in active:
                active.discard(code)
            return worst
        if code in active:
            return worst
        active.add(code)
        rec = self.record(t, code, self._message(code, value), value)
        if worst is None or SEVERITY[rec.level] > SEVERITY[worst.level]:
            return rec
        return worst

    def record(self, t: float, code: FaultCode | int, message: str, value: float = 0.0,
               level: FaultLevel | None = None) -> FaultRecord:
        """Put one fault into the history (the checks' and the external ones)."""
        try:
            code = FaultCode(code)
        except ValueError:
            code = FaultCode.INTERNAL
        rec = FaultRecord(t, code, level or self.levels.get(code, FaultLevel.DISABLE), message, value)
        self.history.append(rec)
        self.count += 1
        self.latest[code] = rec
        if len(self.history) > HISTORY:
            del self.history[: len(self.history) - HISTORY]
        return rec

    def _message(self, code: FaultCode, v: float) -> str:
        c = self.cfg
        F = FaultCode
        if code == F.SENSOR_STALE:
            return f"sensor stale: sample age {v * 1e3:.1f} ms > safety.sensor_timeout {c.sensor_timeout * 1e3:.1f} ms"
        if code == F.SENSOR_RANGE:
            return f"position reading {v:.6g} m is invalid or outside the rig's sensor range"
        if code == F.SENSOR_STUCK:
            return (f"position reading unchanged for {v:.3g} s while enabled (safety.stuck_time {c.stuck_time} s, "
                    f"or stuck_motion_time {c.stuck_motion_time} s while the reference moves {c.stuck_travel} m)")
        if code == F.POSITION_JUMP:
            return (f"position reading jumped {v * 1e3:.3g} mm: {self.jump.run} readings in a row beyond "
                    f"safety.position_jump {c.position_jump * 1e3:.3g} mm per period, not taken")
        if code == F.OSCILLATION:
            return (f"oscillation: u swings between its limits {c.oscillation_swings} times, or the error passes "
                    f"+-safety.following_error, within safety.oscillation_window {c.oscillation_window} s "
                    f"(error now {v * 1e3:.2f} mm)")
        if code == F.PRESSURE:
            return f"chamber pressure {v:.6g} Pa > safety.p_max {c.p_max:.6g} Pa"
        if code == F.DSP_HEARTBEAT:
            return f"no DSP heartbeat for {v:.3g} s (safety.heartbeat_timeout {c.heartbeat_timeout} s)"
        if code == F.DSP_FAULT:
            return f"DSP reports FAULT (code {int(v)})"
        if code == F.END_POSITION and self.recovering:
            return (f"measured position {v:.6g} m is outside the recovery band [{self._lo:.6g}, {self._hi:.6g}] m "
                    f"(enabled at {self._recover_x:.6g} m, outside the software end positions "
                    f"[{c.x_min:.6g}, {c.x_max:.6g}] m)")
        if code == F.END_POSITION:
            return (f"measured position {v:.6g} m is outside the software end positions "
                    f"[{c.x_min:.6g}, {c.x_max:.6g}] m (+- {c.x_margin:.3g} m)")
        if code == F.FOLLOWING_ERROR:
            return (f"following error {v * 1e3:.2f} mm beyond safety.following_error "
                    f"{c.following_error * 1e3:.2f} mm for {c.following_time} s")
        if code == F.NOT_FINITE:
            return "non-finite " + ("controller output u" if v == 2.0 else "state estimate")
        if code == F.OVERRUN_RATE:
            return f"{int(v)} overruns in {c.overrun_window} s > safety.overrun_max {c.overrun_max}"
        return "DSP flag " + code.name.lower().removeprefix("dsp_").replace("_", " ")

    # -- queries ----------------------------------------------------------------------

    def blocking(self, codes: frozenset[FaultCode]) -> list[FaultRecord]:
        """The records of the conditions in ``codes`` that hold now."""
        return [self.latest[c] for c in sorted(self.active & codes) if c in self.latest]

    def active_records(self) -> list[FaultRecord]:
        """The latest record of every condition that holds now."""
        return [self.latest[c] for c in sorted(self.active) if c in self.latest]
