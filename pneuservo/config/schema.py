"""The root of the configuration: one typed section per concern."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from hal.config import RigConfig
from pneuservo.axis import AxisModel
from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import OutputLimits
from pneuservo.control.dsc import DSCGains
from pneuservo.control.ffopid import FFOPIDGains
from pneuservo.control.mdsc import MDSCGains
from pneuservo.control.pid import PIDGains
from pneuservo.daemon.drive import DriveConfig
from pneuservo.daemon.server import DaemonConfig
from pneuservo.daemon.rt import RealtimeConfig
from pneuservo.daemon.supervisor import SafetyConfig
from pneuservo.daemon.telemetry import TelemetryConfig
from pneuservo.estimator import EstimatorParams
from pneuservo.model import unstable
from pneuservo.plant.linear import Mismatch
from pneuservo.plant.nonlinear import NonlinearParams
from pneuservo.plant.sensors import SensorParams

CHECKED_LAWS = ("dsc", "mdsc")  # the laws with filters and checkable stability conditions

ControllerKind = Literal["pid", "dsc", "mdsc", "ffopid"]


@dataclass(frozen=True)
class ControllerConfig:
    """The active law, every law's gains, and the output limits."""

    kind: ControllerKind = "mdsc"
    limits: OutputLimits = field(default_factory=OutputLimits)
    pid: PIDGains = field(default_factory=PIDGains)
    dsc: DSCGains = field(default_factory=DSCGains)
    mdsc: MDSCGains = field(default_factory=MDSCGains)
    ffopid: FFOPIDGains = field(default_factory=FFOPIDGains)
    force: bool = spec(False, doc="accept gains that break the checkable stability conditions "
                                  "(pneuservo.model.discrete_conditions); logged at warning")

    def gains(self, kind: str | None = None):
        return getattr(self, kind or self.kind)


@dataclass(frozen=True)
class LinearSim:
    mismatch: Mismatch = field(default_factory=Mismatch)
    substeps: int = spec(1, ge=1, le=100)


@dataclass(frozen=True)
class SimulatorConfig:
    """The simulated rig, the truth: fidelity, parameters and sensors. Nothing on the
    controller's side reads it; the controller believes ``axis``."""

    plant: Literal["linear", "nonlinear"] = "nonlinear"
    seed: int = spec(0, ge=0)
    sensor: SensorParams = field(default_factory=SensorParams)
    linear: LinearSim = field(default_factory=LinearSim)
    nonlinear: NonlinearParams = field(default_factory=NonlinearParams)


@dataclass(frozen=True)
class LoopConfig:
    period: float = spec(0.001, ge=1e-4, le=0.1, unit="s")


@dataclass(frozen=True)
class Config:
    axis: AxisModel = field(default_factory=AxisModel)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)

    def check(self) -> None:
        for kind in CHECKED_LAWS:
            self.check_gains(kind)
        self._check_limits()

    def check_gains(self, kind: str, gains: Any = None, force: bool | None = None) -> None:
        """One law's gains (default: this config's) at the loop period: the filters' hard
        limit, and the stability conditions unless forced (default: controller.force)."""
        dt = self.loop.period
        gains = getattr(self.controller, kind) if gains is None else gains
        for name in ("tau2", "tau3"):
            tau = getattr(gains, name)
            if tau < 2 * dt * (1 - 1e-9):
                raise Invalid(f"controller.{kind}.{name}",
                              f"filter time constant {tau} s is below two sample periods ({2 * dt} s)")
        why = unstable(kind, gains, dt)
        if why and not (self.controller.force if force is None else force):
            raise Invalid(f"controller.{kind}", f"{why} (controller.force: true, or --force, to run it anyway)")

    def stroke_and_supply(self) -> tuple[float, float, float]:
        """(stroke [m], supply [Pa abs], p_atm [Pa abs]) of the axis the limits are checked against."""
        axis = self.axis
        return axis.cylinder.stroke, axis.p_supply, axis.p_atm

    def _check_limits(self) -> None:
        """The safety limits against the stroke, the supply and the sensors' ranges."""
        s, lim = self.safety, self.controller.limits
        stroke, supply, p_atm = self.stroke_and_supply()
        pos, pres, reg = self.rig.position, self.rig.pressure, self.rig.regulator
        if s.x_max > stroke:
            raise Invalid("safety.x_max", f"{s.x_max} m is beyond the stroke ({stroke} m)")
        if s.x_min - s.x_margin < pos.x_min or s.x_max + s.x_margin > pos.x_max:
            raise Invalid("safety.x_max" if s.x_max + s.x_margin > pos.x_max else "safety.x_min",
                          f"[x_min - x_margin, x_max + x_margin] = [{s.x_min - s.x_margin:.6g}, "
                          f"{s.x_max + s.x_margin:.6g}] m leaves the position sensor's range "
                          f"[{pos.x_min}, {pos.x_max}] m (rig.position)")
        if s.following_error > stroke / 2:
            raise Invalid("safety.following_error", f"{s.following_error} m is over half the stroke ({stroke} m): "
                                                    "the piston would reach an end first")
        if max(lim.u_max, -lim.u_min) > reg.p_max:
            raise Invalid("controller.limits.u_max" if lim.u_max > reg.p_max else "controller.limits.u_min",
                          f"|u| up to {max(lim.u_max, -lim.u_min):.6g} Pa is beyond the regulator's range "
                          f"(rig.regulator.p_max {reg.p_max:.6g} Pa)")
        if s.p_max > 2 * supply:
            raise Invalid("safety.p_max", f"{s.p_max:.6g} Pa abs is over twice the supply ({supply:.6g} Pa abs): "
                                          "no chamber gets there before the cylinder's rating")
        if not lim.u_max + p_atm <= s.p_max <= pres.p_max:
            raise Invalid("safety.p_max", f"{s.p_max:.6g} Pa abs must lie between the largest command plus p_atm "
                          f"({lim.u_max + p_atm:.6g} Pa) and the pressure sensor's range (rig.pressure.p_max "
                          f"{pres.p_max:.6g} Pa)")
