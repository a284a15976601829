"""The root of the configuration: one typed section per concern."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hal.config import RigConfig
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
from pneuservo.model import Coefficients, Physical
from pneuservo.plant.linear import Mismatch
from pneuservo.plant.nonlinear import NonlinearParams
from pneuservo.plant.sensors import SensorParams

ControllerKind = Literal["pid", "dsc", "mdsc", "ffopid"]


@dataclass(frozen=True)
class PlantModel:
    """The controller's model: coefficients identified on a rig, or physical parameters."""

    coefficients: Coefficients | None = None
    physical: Physical | None = None

    def check(self) -> None:
        if self.coefficients is not None and self.physical is not None:
            raise Invalid("physical", "give either coefficients or physical, not both")

    def resolved(self) -> Coefficients:
        if self.coefficients is not None:
            return self.coefficients
        return (self.physical or Physical()).coefficients()


@dataclass(frozen=True)
class ControllerConfig:
    """The active law, every law's gains, and the output limits."""

    kind: ControllerKind = "mdsc"
    limits: OutputLimits = field(default_factory=OutputLimits)
    pid: PIDGains = field(default_factory=PIDGains)
    dsc: DSCGains = field(default_factory=DSCGains)
    mdsc: MDSCGains = field(default_factory=MDSCGains)
    ffopid: FFOPIDGains = field(default_factory=FFOPIDGains)

    def gains(self, kind: str | None = None):
        return getattr(self, kind or self.kind)


@dataclass(frozen=True)
class LinearSim:
    mismatch: Mismatch = field(default_factory=Mismatch)
    substeps: int = spec(1, ge=1, le=100)


@dataclass(frozen=True)
class SimulatorConfig:
    """The simulated rig: fidelity, parameters and sensors."""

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
    plant_model: PlantModel = field(default_factory=PlantModel)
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
        dt = self.loop.period
        for kind in ("dsc", "mdsc"):
            gains = getattr(self.controller, kind)
            for name in ("tau2", "tau3"):
                tau = getattr(gains, name)
                if tau < 2 * dt * (1 - 1e-9):
                    raise Invalid(f"controller.{kind}.{name}",
                                  f"filter time constant {tau} s is below two sample periods ({2 * dt} s)")
