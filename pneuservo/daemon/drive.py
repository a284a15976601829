"""The drive: a CiA 402-style state machine around estimator, controllers and reference.

States (docs/daemon.md): INIT -> DISABLED at the first valid sample -> ENABLED (tracking)
-> QUICK_STOP (a jerk-limited stop of the reference, then DISABLED); FAULT is latched with
the outputs safe until reset-fault (refused while the cause persists) -> DISABLED.

``step(t, sample, overruns)`` is the whole control update of one cycle: estimate ->
reference -> control -> clamp and slew -> supervise. It reuses one ``DriveOutput`` and one
``Reference`` and allocates nothing but fault records. Positions in and out are the rig's
absolute ones [m]; the controllers see positions relative to the position at enable, as in
pneuservo.sim. The estimator runs on absolute positions in every state but INIT, fed the u
actually applied (0 while the outputs are safe), so the estimates are live when disabled.

Optional ``rig`` (a hal.rig.Rig): its DSP heartbeat and status feed the heartbeat and
DSP-fault checks, reset-fault sends the DSP its reset request, and enable re-activates a
rig that went inactive on its own sensor time-out. Without it those checks are off and the
caller does both. The drive never writes to the rig: the loop does, from ``DriveOutput``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hal.messages import DspState, Valve
from hal.rig import RigState
from pneuservo.actuation import Holding, ValveSelector
from pneuservo.config.typed import Invalid, spec, to_dict
from pneuservo.control.base import Reference
from pneuservo.daemon import status
from pneuservo.daemon.reference import Extent, Mode, ReferenceGenerator
from pneuservo.daemon.supervisor import (BLOCKS_ENABLE, BLOCKS_RESET, FaultCode, FaultLevel, FaultRecord,
                                         Supervisor)
from pneuservo.errors import CommandError
from pneuservo.model import unstable
from pneuservo.trajectory import Move

if TYPE_CHECKING:
    from pneuservo.config.schema import Config


class DriveState(enum.Enum):
    INIT = "init"
    DISABLED = "disabled"
    ENABLED = "enabled"
    QUICK_STOP = "quick_stop"
    FAULT = "fault"


# The members the cycle tests, as module constants: reading one through its Enum class costs
# ~150 ns (a metaclass attribute lookup), a global ~40 ns, and Drive.step reads about 15.
_INIT, _DISABLED, _ENABLED, _QUICK_STOP, _FAULT = (DriveState.INIT, DriveState.DISABLED, DriveState.ENABLED,
                                                   DriveState.QUICK_STOP, DriveState.FAULT)
_FALLBACK, _CLIPPED, _NOT_FINITE = FaultCode.PRESSURE_FALLBACK, FaultCode.REFERENCE_CLIPPED, FaultCode.NOT_FINITE
_MOVE, _STOP, _HOLD = Mode.MOVE, Mode.STOP, Mode.HOLD
_VALVE_A, _DSP_FAULT = Valve.A, DspState.FAULT


@dataclass(frozen=True)
class DriveConfig:
    """'drive' section: the quick stop and the defaults of a move."""

    quick_stop_deceleration: float = spec(2.0, gt=0, le=1000, unit="m/s^2")
    quick_stop_jerk: float = spec(200.0, gt=0, le=1e6, unit="m/s^3")
    vmax: float = spec(0.2, gt=0, le=20, unit="m/s", doc="move default")
    amax: float = spec(2.0, gt=0, le=1000, unit="m/s^2", doc="move default")
    jmax: float = spec(50.0, gt=0, le=1e6, unit="m/s^3", doc="move default")
    tolerance: float = spec(0.001, gt=0, le=0.1, unit="m", doc="motion-complete band (move default)")
    dwell: float = spec(0.05, ge=0, le=60, unit="s", doc="time inside the band (move default)")
    v_limit: float = spec(2.0, gt=0, le=20, unit="m/s",
                          doc="the axis's velocity limit: a trajectory or move demanding more is refused "
                              "(half the worked default's choked exhaust speed, 4.3 m/s)")
    a_limit: float = spec(200.0, gt=0, le=1e4, unit="m/s^2",
                          doc="the axis's acceleration limit (40 % of the full supply on the worked default's "
                              "piston and 1 kg, (p_s - p_atm) S1 / m = 480 m/s^2)")
    brake_margin: float = spec(0.005, ge=0, le=0.1, unit="m",
                               doc="a ramp is braked to a stop this far inside the software end position")
    stop_speed: float = spec(0.01, ge=0, le=10, unit="m/s",
                             doc="a quick stop disables once its reference has stopped and the piston has "
                                 "been this slow for drive.dwell (the axis's Stribeck velocity): not while "
                                 "it still coasts")
    stop_timeout: float = spec(0.5, ge=0, le=10, unit="s",
                               doc="... or this long after the reference stopped, however fast it is")

    def check(self) -> None:
        if self.vmax > self.v_limit:
            raise Invalid("vmax", f"the move default {self.vmax} m/s is over v_limit {self.v_limit} m/s")
        if self.amax > self.a_limit:
            raise Invalid("amax", f"the move default {self.amax} m/s^2 is over a_limit {self.a_limit} m/s^2")


@dataclass(slots=True)
class DriveOutput:
    """One cycle's result; ``active`` False means the loop writes the safe output."""

    u: float = 0.0
    active: bool = False
    x_ref: float = math.nan
    x1: float = math.nan
    x2: float = math.nan
    x3: float = math.nan
    state: DriveState = DriveState.INIT
    fault: int = 0
    motion_done: bool = False
    valve: int = 0  # the valve position the control path chose (the safe one when not driving): +1 A, -1 B
    valve_switchings: int = 0  # since start-up
    # MDSC's estimates (NaN under another controller): th^, d0^, beta^, D^ (control.md section 4)
    th1: float = math.nan
    th2: float = math.nan
    th3: float = math.nan
    d0: float = math.nan
    beta: float = math.nan
    D: float = math.nan
    s: float = math.nan  # the pressure estimate's mass scale m_model/m_true (Drive.mass_scale)


class Drive:
    """See the module docstring. ``faults`` is the fault history (oldest first)."""

    def __init__(self, cfg: "Config", dt: float, rig: Any = None) -> None:
        from pneuservo.control import REGISTRY, make_controller
        from pneuservo.daemon.commands import validate_gains  # here: commands imports the schema
        from pneuservo.estimator import KalmanEstimator, PressureEstimator, make_estimator
        from pneuservo.fallback import PressureFallback

        self._validate_gains = validate_gains

        self.cfg, self.dt, self.rig = cfg, dt, rig
        self.estimator = make_estimator(cfg)
        self._scaled: PressureFallback | None = None  # the estimator that measures s, if one does
        if isinstance(self.estimator, PressureEstimator):  # position-only beside it (pneuservo.fallback)
            self.estimator = self._scaled = PressureFallback(self.estimator, KalmanEstimator.from_config(cfg))
        self.controllers = {k: make_controller(cfg, k, dt) for k in REGISTRY}
        self.kind = cfg.controller.kind
        self.controller = self.controllers[self.kind]
        self.supervisor = Supervisor(cfg.safety, dt, cfg.controller.limits)
        self.faults: list[FaultRecord] = self.supervisor.history
        d = cfg.drive
        self.gen = ReferenceGenerator(cfg.safety.x_min, cfg.safety.x_max, d.quick_stop_deceleration,
                                      d.quick_stop_jerk, d.brake_margin)
        self.rel = Reference()  # the controller's reference: relative to x0
        self.out = DriveOutput()
        self.state = DriveState.INIT
        self.latched: FaultRecord | None = None  # the fault that caused FAULT or the quick stop
        self.x0 = 0.0  # position at enable
        self.x = math.nan  # last valid measured position
        self.x1 = self.x2 = self.x3 = math.nan
        self.u = self.u_raw = 0.0
        self.u_cmd = 0.0  # the law's clamped and slewed u, before the valve's rule
        self.t = math.nan
        self.tolerance, self.dwell = cfg.drive.tolerance, cfg.drive.dwell
        self._band_since = math.nan
        self._hb: Any = None
        self._hb_t = math.nan
        vc = cfg.rig.valve
        self.valve = ValveSelector(vc.hysteresis, Valve.A, vc.dwell)  # control.md section 1
        self._safe_valve = Valve[vc.safe]
        self._follow_estimator()
        self.holding = Holding(vc.hold_band, cfg.drive.dwell)
        self._sw0, self._t_enable = 0, math.nan  # switchings and time at enable, for the status's rate
        # a quick stop's: when its reference stopped, and since when the piston has been slow
        self._ref_stopped = self._slow_since = math.nan

    # -- the cycle ---------------------------------------------------------------------

    def step(self, t: float, sample: Any, overruns: int = 0) -> DriveOutput:
        """The control update of one cycle on ``sample`` (a hal.rig.Sample) at loop time t [s].

        ``overruns`` is the loop's running total of overrun events (the supervisor counts
        its increase over safety.overrun_window). Never raises: an exception inside becomes
        an INTERNAL fault with the outputs safe."""
        try:
            return self._step(t, sample, overruns)
        except Exception as exc:  # noqa: BLE001 - the loop must get a safe output, not a traceback
            self.fault(t, FaultCode.INTERNAL, f"drive update failed: {type(exc).__name__}: {exc}")
            return self._output(False)

    def _step(self, t: float, s: Any, overruns: int) -> DriveOutput:
        self.t = t
        dt = self.dt
        sup = self.supervisor
        good = s.fresh and s.valid
        if self.state is _INIT:
            if not good:
                return self._output(False)
            self.state = _DISABLED
            self.estimator.reset(s.x, 0.0)
            sup.jump.restart()
            self._hb_t = t
        good = good and sup.plausible(t, s.x)  # an implausible jump is not taken (FaultCode 106)
        if good:
            self.x = s.x
        est = self.estimator
        pv = s.pressure_valid
        self.x1, self.x2, self.x3 = est.update(dt, s.x if good else math.nan, self.u,
                                               s.p1 if pv else math.nan, s.p2 if pv else math.nan)
        fallen = getattr(est, "fallen", 0)
        if fallen and _FALLBACK not in self.supervisor.active:
            self.supervisor.active.add(_FALLBACK)
            self.supervisor.record(t, _FALLBACK, f"pressure sensors {est.reason}: "
                                   "estimating from the position only (Kalman)", float(fallen))
            # What MDSC learnt on the failing readings (up to stuck_time of them) is not trusted,
            # and beta^ cannot learn from position-only estimates (MDSC.adapt_beta).
            self._reset_estimates()
            self._follow_estimator()
        elif not fallen and _FALLBACK in self.supervisor.active:
            self.supervisor.active.discard(_FALLBACK)
            self._follow_estimator()
        active = self.state is _ENABLED or self.state is _QUICK_STOP
        u_raw = 0.0
        if active:
            gen = self.gen
            gen.xm, gen.vm = self.x1, self.x2  # the measured motion, for braking at an end position
            ref = gen.sample(t, dt)
            rel = self.rel
            rel.x, rel.v, rel.a, rel.j = ref.x - self.x0, ref.v, ref.a, ref.j
            u_raw = self.controller.update(t, dt, self.x1 - self.x0, self.x2, self.x3, rel)
            x_ref = ref.x
        else:
            x_ref = self.x
        hb_age, dsp_fault = self._dsp(t)
        v_ref = self.gen.ref.v if active else 0.0
        rec = sup.check(t, s, x_ref, self.x1, self.x2, self.x3, u_raw, overruns, active, hb_age, dsp_fault, v_ref)
        if rec is not None:
            self._react(t, rec)
        if active and u_raw != u_raw and self.state is not _FAULT:  # NaN while the edge was used up
            self.fault(t, _NOT_FINITE, "non-finite controller output u", 2.0)
        if active and self.gen.clipped and _CLIPPED not in sup.active:
            sup.active.add(_CLIPPED)
            sup.record(t, _CLIPPED,
                       f"reference stopped at the software end positions [{self.gen.x_min:.6g}, "
                       f"{self.gen.x_max:.6g}] m", x_ref)
        elif not self.gen.clipped:
            sup.active.discard(_CLIPPED)
        if self.state is _QUICK_STOP and self.gen.finished and self._stopped(t):
            self.state = _DISABLED
        active = self.state is _ENABLED or self.state is _QUICK_STOP
        self.u_raw = u_raw
        if active:
            # The valve's rule (hysteresis, dwell, holding at rest), then the law learns the
            # command actually applied (control.md section 1).
            u = self.u_cmd = sup.clamp_and_slew(u_raw, dt)
            g = self.gen
            at_rest = g.finished and g.mode is not _STOP
            self.u = self.valve.apply(u, dt, self.holding.update(dt, self.x1 - g.ref.x, at_rest))
            self.controller.applied(self.u)
        else:
            self.u = self.u_cmd = 0.0
            sup.reset_output(0.0)
        return self._output(active)

    def _output(self, active: bool) -> DriveOutput:
        o = self.out
        o.u, o.active, o.state = (self.u if active else 0.0), active, self.state
        o.x_ref = self.gen.ref.x if active else self.x
        o.x1, o.x2, o.x3 = self.x1, self.x2, self.x3
        o.fault = int(self.latched.code) if self.latched is not None else 0
        o.motion_done = active and self._motion_done()
        # not driving, the rig's valve is at its safe position, whatever the control path chose last
        o.valve = 1 if (self.valve.valve if active else self._safe_valve) == _VALVE_A else -1
        o.valve_switchings = self.valve.switchings
        self._show_estimates()
        return o

    def _show_estimates(self) -> None:
        """The running law's estimates into out (telemetry and status read them there): each
        cycle, and in a command that changes them or the law, so that its reply shows them."""
        o, c = self.out, self.controller
        if c.kind == "mdsc":
            o.th1, o.th2, o.th3, o.d0, o.beta, o.D = c.th1, c.th2, c.th3, c.d0, c.beta, c.D
        else:
            o.th1 = o.th2 = o.th3 = o.d0 = o.beta = o.D = math.nan
        o.s = self.mass_scale

    def _motion_done(self) -> bool:
        g = self.gen
        if g.mode is _HOLD:
            return True
        if not g.finished or g.mode is _STOP:
            return False
        target = g.target if g.mode is _MOVE else g.ref.x
        if abs(self.x - target) > self.tolerance:
            self._band_since = math.nan
            return False
        if self._band_since != self._band_since:
            self._band_since = self.t
        return self.t - self._band_since >= self.dwell

    def _dsp(self, t: float) -> tuple[float, int]:
        """(heartbeat age [s], DSP fault code while it reports FAULT) from the attached rig."""
        rig = self.rig
        if rig is None:
            return math.nan, 0
        hb = rig.dsp_heartbeat
        if hb is not self._hb:
            self._hb, self._hb_t = hb, t
        st = rig.dsp_status
        code = (st.fault_code or -1) if st is not None and st.state == _DSP_FAULT else 0
        return t - self._hb_t, code

    def _react(self, t: float, rec: FaultRecord) -> None:
        if rec.level is FaultLevel.DISABLE:
            if self.state is not DriveState.FAULT:
                self.latched = rec
                self.state = DriveState.FAULT
                self.u = 0.0
        elif rec.level is FaultLevel.STOP and self.state is DriveState.ENABLED:
            self.latched = rec
            self._quick_stop()

    def _quick_stop(self) -> None:
        d = self.cfg.drive
        self.gen.stop(d.quick_stop_deceleration, d.quick_stop_jerk)
        self.state = DriveState.QUICK_STOP
        self._ref_stopped = self._slow_since = math.nan

    def _stopped(self, t: float) -> bool:
        """Whether a quick stop whose reference has stopped may disable: the piston has been
        slower than drive.stop_speed for drive.dwell, or drive.stop_timeout has passed.
        Disabled at once, a piston that an end-position stop found moving coasted on with the
        outputs safe, into the end stop."""
        if self._ref_stopped != self._ref_stopped:
            self._ref_stopped = t
        d = self.cfg.drive
        if abs(self.x2) > d.stop_speed:
            self._slow_since = math.nan
        elif self._slow_since != self._slow_since:
            self._slow_since = t
        return t - self._slow_since >= d.dwell or t - self._ref_stopped >= d.stop_timeout

    def fault(self, t: float, code: int, message: str, value: float = 0.0) -> None:
        """An external fault (e.g. the loop caught a RigError): recorded, and acted on by level."""
        self._react(t, self.supervisor.record(t, code, message, value))

    # -- commands -----------------------------------------------------------------------

    def command(self, t: float, cmd: Any) -> dict:
        """Run one pneuservo.daemon.commands.Command; return its result or raise CommandError."""
        handler = getattr(self, "_cmd_" + cmd.name.replace("-", "_"), None)
        if handler is None:
            raise CommandError(f"{cmd.name}: not a drive command")
        return handler(t, cmd.name, cmd.args or {})

    def _refuse_unless_enabled(self, name: str) -> None:
        if self.state is not DriveState.ENABLED:
            raise CommandError(f"{name}: drive is {self.state.value}, not enabled")

    def _outside(self, name: str, x: float) -> str:
        """Why nothing but a move inside may start from x [m] outside the end positions, or ''."""
        if self.supervisor.target_allowed(x):
            return ""
        c = self.cfg.safety
        return (f"{name}: refused: the piston at {x:.6g} m is outside the software end positions "
                f"[{c.x_min:.6g}, {c.x_max:.6g}] m; move it inside first")

    def _cmd_status(self, t: float, name: str, args: dict) -> dict:
        return self.status()

    def _cmd_faults(self, t: float, name: str, args: dict) -> dict:
        return {"faults": [r.as_dict() for r in self.faults], "active": [r.as_dict() for r in self.active_faults()]}

    def _cmd_enable(self, t: float, name: str, args: dict) -> dict:
        if self.state is DriveState.ENABLED:
            return self.status()
        if self.state is not DriveState.DISABLED:
            hint = (": reset-fault first" if self.state is DriveState.FAULT else
                    ": no valid position reading yet (rig.out_of_range counts readings outside the sensor's range)"
                    if self.state is DriveState.INIT else "")
            raise CommandError(f"{name}: drive is {self.state.value}{hint}")
        blocking = self.supervisor.blocking(BLOCKS_ENABLE)
        if blocking:
            raise CommandError(f"{name}: refused while {blocking[0].message}")
        x = self.x
        # Outside the software end positions (a coast after a fault, limits narrowed): a
        # recovery. The piston is held where it is, and only a move inside is accepted.
        self.supervisor.band_from(x)
        rig = self.rig
        if rig is not None and rig.state is RigState.INACTIVE:
            rig.activate()  # the rig dropped to inactive on its own sensor time-out: re-arm it
        self.x0 = x
        self.estimator.reset(x, 0.0)
        self.x1, self.x2, self.x3 = x, 0.0, 0.0
        self.gen.hold(x)
        rel = self.rel
        rel.x, rel.v, rel.a, rel.j = 0.0, 0.0, 0.0, 0.0
        for ctrl in self.controllers.values():
            ctrl.origin = x  # MDSC's estimates are in absolute coordinates: enable keeps them
        self.controller.reset(0.0, 0.0, 0.0, rel, 0.0)
        # The valve starts where the rig's is (its safe position while disabled).
        self.valve.reset(self.rig.last_valve if self.rig is not None else Valve.A)
        self.holding.reset()
        self._sw0, self._t_enable = self.valve.switchings, t
        self.supervisor.reset_output(0.0)
        self.latched = None
        self.state = DriveState.ENABLED
        return self.status()

    def _cmd_disable(self, t: float, name: str, args: dict) -> dict:
        if self.state in (DriveState.ENABLED, DriveState.QUICK_STOP):
            self.state = DriveState.DISABLED
            self.u = 0.0
        return self.status()

    def _cmd_quick_stop(self, t: float, name: str, args: dict) -> dict:
        if self.state is DriveState.ENABLED:
            self._quick_stop()
        return self.status()

    def _cmd_reset_fault(self, t: float, name: str, args: dict) -> dict:
        if self.state is not DriveState.FAULT:
            return self.status()
        blocking = self.supervisor.blocking(BLOCKS_RESET)
        if blocking:
            raise CommandError(f"{name}: the cause persists: {blocking[0].message}")
        if self.rig is not None:
            self.rig.reset_fault()  # the DSP's latched fault; its flags clear in its next frames
        self.latched = None
        x = self.rig.sample.x if self.rig is not None and self.rig.sample is not None else self.x
        if math.isfinite(x) and FaultCode.POSITION_JUMP in self.supervisor.active:
            self.x = x  # the operator believes the reading that jumped: it is the position now
        self.supervisor.jump.restart(self.x, t)
        self._reset_estimates()  # what was learnt up to a fault is not trusted after it
        if math.isfinite(self.x):
            self.estimator.reset(self.x, 0.0)  # an estimator gone non-finite starts afresh
            self.state = DriveState.DISABLED
        else:  # never had a valid sample: wait for one
            self.state = DriveState.INIT
        return self.status()

    def _cmd_reset_estimates(self, t: float, name: str, args: dict) -> dict:
        """MDSC's th^, d0^, beta^ and D^ back to nominal; in any state (a running loop takes
        them from the next cycle on, as a gains change)."""
        self._reset_estimates()
        return self.status()

    def _reset_estimates(self) -> None:
        for ctrl in self.controllers.values():
            reset = getattr(ctrl, "reset_estimates", None)
            if reset is not None:
                reset()
        reset_scale = getattr(self.estimator, "reset_scale", None)
        if reset_scale is not None:  # the mass scale s, which beta^'s cap follows (mdsc.py)
            reset_scale()
        self._show_estimates()

    @property
    def fault_code(self) -> int:
        """The latched fault's code, 0 if none: status (out.fault is the last cycle's, and a
        command since, reset-fault or enable, has changed the state it goes with)."""
        return int(self.latched.code) if self.latched is not None else 0

    @property
    def recovering(self) -> bool:
        """Enabled outside the software end positions (an enable there): until the piston is
        inside, only a move inside them is accepted (Supervisor.band_from)."""
        return self.supervisor.recovering and (self.state is _ENABLED or self.state is _QUICK_STOP)

    @property
    def mass_scale(self) -> float:
        """The pressure estimate's s = m_model/m_true: status and telemetry. NaN while nothing
        measures it: an estimator without one (Kalman, Levant), or after the position-only
        fallback, where the pressure estimate no longer runs and its s stands at the 1 the
        hand-over's reset left (until enable or reset-fault tries the pressures again)."""
        e = self._scaled
        return math.nan if e is None or e.fallen else e.s

    def _follow_estimator(self) -> None:
        """What depends on whether x3 is measured or the model's: MDSC's beta^ adapts only on a
        measured x3 (not one driven through the model by u), and the valve's hysteresis is the
        one for that estimate's noise (rig.valve.band)."""
        model_x3 = self.estimator.model_x3
        for ctrl in self.controllers.values():
            if hasattr(ctrl, "adapt_beta"):
                ctrl.adapt_beta = not model_x3
                ctrl.mass_scale = self.estimator if hasattr(self.estimator, "s") else None
        self.valve.set_hysteresis(self.cfg.rig.valve.band(model_x3))

    def _cmd_move(self, t: float, name: str, args: dict) -> dict:
        self._refuse_unless_enabled(name)
        target = float(args["position"])
        reason = self.supervisor.refuse_target(name, target)
        if reason:
            raise CommandError(reason)
        d = self.cfg.drive
        opt = {k: float(args[k]) if args.get(k) is not None else getattr(d, k)
               for k in ("vmax", "amax", "jmax", "tolerance", "dwell")}
        if opt["vmax"] > d.v_limit or opt["amax"] > d.a_limit:
            raise CommandError(f"{name}: vmax {opt['vmax']:g} m/s, amax {opt['amax']:g} m/s^2: over the axis's "
                               f"drive.v_limit {d.v_limit:g} m/s or drive.a_limit {d.a_limit:g} m/s^2")
        try:
            traj = Move(distance=target - self.gen.ref.x, vmax=opt["vmax"], amax=opt["amax"], jmax=opt["jmax"])
        except Invalid as exc:
            raise CommandError(f"{name}: {exc.reason}") from None
        self.tolerance, self.dwell = opt["tolerance"], opt["dwell"]
        self._band_since = math.nan
        self.gen.start(t, traj, Mode.MOVE, target)
        self.out.motion_done = False  # until a step sees it done: the reply and the next status say so
        return {**self.status(), "duration": traj.duration}

    def _cmd_trajectory(self, t: float, name: str, args: dict) -> dict:
        self._refuse_unless_enabled(name)
        if self.recovering:  # the piston, not the reference, must be inside: a recovery's move leads it
            raise CommandError(self._outside(name, self.x))
        traj = args.get("trajectory")
        if traj is None:
            from pneuservo import trajectory

            traj = trajectory.parse(args["spec"])
        why = self.trajectory_refusal(name, args, traj, self.gen.ref.x)
        if why:
            raise CommandError(why)
        self.tolerance, self.dwell = self.cfg.drive.tolerance, self.cfg.drive.dwell
        self._band_since = math.nan
        self.gen.start(t, traj, Mode.TRAJECTORY)
        self.out.motion_done = False
        return self.status()

    def trajectory_refusal(self, name: str, args: dict, traj: Any, base: float) -> str:
        """Why the trajectory command cannot start from ``base`` [m], or ''. From outside the end
        positions none may (a recovery: only a move inside), even one that would end inside."""
        outside = self._outside(name, base)
        if outside:
            return outside
        ext = args.get("extent") or Extent.of(traj, self.dt)  # the service computes it, off the loop
        c, d = self.cfg.safety, self.cfg.drive
        why = ext.refusal(base, c.x_min, c.x_max, d.v_limit, d.a_limit)
        if not why and ext.lo is None:  # unbounded (a ramp): it must be able to brake in time
            probe = Reference()
            traj.sample_into(ext.v[1], probe)
            why = self.gen.brake_refusal(base, probe.v, self.dt)
        return f"{name}: {traj.to_spec()}: refused: {why}" if why else ""

    def _cmd_controller(self, t: float, name: str, args: dict) -> dict:
        kind = args["kind"]
        if kind not in self.controllers:
            raise CommandError(f"{name}: unknown kind {kind!r} (known: {', '.join(self.controllers)})")
        if kind != self.kind:
            new = self.controllers[kind]
            if self.state in (DriveState.ENABLED, DriveState.QUICK_STOP):
                new.reset(self.x1 - self.x0, self.x2, self.x3, self.rel, self.u_cmd)  # bumpless: the law's u now
            self.kind, self.controller = kind, new
            self._show_estimates()
        return self.status()

    def _cmd_gains(self, t: float, name: str, args: dict) -> dict:
        kind = args.get("kind") or self.kind
        if kind not in self.controllers:
            raise CommandError(f"{name}: unknown kind {kind!r} (known: {', '.join(self.controllers)})")
        values = args.get("values") or {}
        gains = self._validate_gains(kind, values, current=self.cfg.controller.gains(kind), cfg=self.cfg,
                                     force=bool(args.get("force")))
        self.controllers[kind].set_gains(gains)
        self.cfg = dataclasses.replace(self.cfg, controller=dataclasses.replace(self.cfg.controller, **{kind: gains}))
        return {"kind": kind, "gains": to_dict(gains), "unstable": unstable(kind, gains, self.dt)}

    # -- reload and queries -------------------------------------------------------------

    def apply_config(self, cfg: "Config") -> None:
        """Reload gains, limits, safety and drive settings bumplessly; the running controller
        kind and the estimator stay as they are."""
        limits = cfg.controller.limits
        for kind, ctrl in self.controllers.items():
            if hasattr(ctrl, "set_limits"):
                ctrl.set_limits(limits)
            else:
                ctrl.limits = limits
            gains = cfg.controller.gains(kind)
            if gains != self.cfg.controller.gains(kind):
                ctrl.set_gains(gains)
        self.supervisor.configure(cfg.safety, limits)
        self.gen.limits(cfg.safety.x_min, cfg.safety.x_max, cfg.drive.quick_stop_deceleration,
                        cfg.drive.quick_stop_jerk, cfg.drive.brake_margin)
        self.cfg = dataclasses.replace(cfg, estimator=self.cfg.estimator)

    def active_faults(self) -> list[FaultRecord]:
        """The latched fault (if any), then every condition that holds now."""
        recs = self.supervisor.active_records()
        if self.latched is not None and self.latched not in recs:
            recs.insert(0, self.latched)
        return recs

    @property
    def fault_count(self) -> int:
        """Faults ever recorded (the history keeps the newest ones): for the loop's events."""
        return self.supervisor.count

    def status(self) -> dict:
        return status.drive_dict(self)  # the fields: pneuservo.daemon.status.DRIVE

    def estimates(self) -> dict[str, float]:
        """MDSC's th^, d0^, beta^, D^ (SI, control.md section 4); empty under another law."""
        est = getattr(self.controller, "estimates", None)
        return est() if est is not None else {}

    def signals(self) -> dict[str, float]:
        sig = {"x": self.x, "x_ref": self.out.x_ref, "u": self.u, "u_raw": self.u_raw, "x0": self.x0,
               "position_rejected": float(self.supervisor.rejected)}
        sig.update({f"ctrl.{k}": float(v) for k, v in self.controller.signals().items()})
        sig.update({f"est.{k}": float(v) for k, v in self.estimator.signals().items()})
        return sig
