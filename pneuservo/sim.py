"""The offline closed loop: plant, sensors, estimator and controller at the control period.

One run is a `Scenario` (controller, plant fidelity, feedback, reference, disturbance,
duration) played on a `Config`. Time is simulated: nothing here reads a clock, so a run
goes as fast as the arithmetic allows.

Feedback:
- ``ideal``: the plant's true velocity and acceleration; the position comes through the
  configured position sensor (exact when the sensor has no noise and no resolution, as in
  configs/paper.yaml). This is how the paper's simulations are reproduced, and how its
  Fig. 6 puts noise on the position feedback.
- ``estimated``: the estimator (control.md section 5) gives x1, x2, x3 from the measured
  position (and the chamber pressures, on the nonlinear plant), driven by the last u.

On the nonlinear plant the valve's switching rule (pneuservo.actuation, rig.valve) sits between
the law and the plant as it does in the daemon: hysteresis, dwell and holding at rest (the
reference at rest and |S1| inside rig.valve.hold_band for drive.dwell). ``u`` is the command
applied, ``valve`` the valve position (+1 A, -1 B; 0 on the linear plant, which has none).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from hal.devices import PositionSensor, PressureSensor
from hal.messages import Valve
from pneuservo.actuation import Holding, ValveSelector
from pneuservo.config.schema import Config
from pneuservo.control import make_controller
from pneuservo.control.base import Reference
from pneuservo.estimator import make_estimator
from pneuservo.plant import make_plant
from pneuservo import trajectory

Feedback = Literal["ideal", "estimated"]
COLUMNS = ("t", "x_ref", "x", "u", "e", "x_true", "v", "a", "x1_fb", "x2_fb", "x3_fb", "Fw", "p1", "p2", "valve")


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment; trajectory and disturbance are 'KIND:key=value' specs."""

    controller: str = "mdsc"
    plant: Literal["linear", "nonlinear"] = "nonlinear"
    feedback: Feedback = "estimated"
    trajectory: str = "step:height=0.05,time=0"
    disturbance: str | None = None
    # Position sensor noise [m RMS] of the rig, known to the axis model too (a sensor that is
    # not what the model believes is a robustness scenario); None keeps the config's.
    noise: float | None = None
    duration: float = 1.0
    seed: int = 0
    overrides: tuple[tuple[str, object], ...] = ()  # dotted config path -> value, applied last

    def configure(self, cfg: Config) -> Config:
        """The config this scenario runs on: plant fidelity, sensor noise, controller kind."""
        cfg = replace_path(cfg, "simulator.plant", self.plant)
        if self.plant == "linear":  # the linear plant measures no pressure, and the axis says so
            cfg = replace_path(cfg, "axis.pressure_sensors", False)
        cfg = replace_path(cfg, "controller.kind", self.controller)
        if self.noise is not None:
            cfg = replace_path(cfg, "simulator.sensor.noise", float(self.noise))
            cfg = replace_path(cfg, "axis.sensor.noise", float(self.noise))
        for path, value in self.overrides:
            cfg = replace_path(cfg, path, value)
        return cfg


def replace_path(obj, path: str, value):
    """A copy of nested frozen dataclasses with the field at the dotted path replaced."""
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(obj, **{head: value})
    return dataclasses.replace(obj, **{head: replace_path(getattr(obj, head), rest, value)})


@dataclass
class Run:
    """The recorded signals of one run, one numpy array per column (SI units)."""

    scenario: Scenario
    data: dict[str, np.ndarray] = field(default_factory=dict)
    signals: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def run(cfg: Config, scenario: Scenario) -> Run:
    """Play one scenario; returns every cycle's signals."""
    cfg = scenario.configure(cfg)
    dt = cfg.loop.period
    n = int(round(scenario.duration / dt)) + 1
    plant = make_plant(cfg, seed=scenario.seed)
    plant.reset()
    x0 = plant.x_start
    ctrl = make_controller(cfg, scenario.controller, dt)
    ctrl.origin = x0
    vc = cfg.rig.valve
    est = make_estimator(cfg) if scenario.feedback == "estimated" else None
    model_x3 = est is not None and est.model_x3
    if hasattr(ctrl, "adapt_beta"):
        ctrl.adapt_beta = not model_x3
        ctrl.mass_scale = est if hasattr(est, "s") else None
    valve = ValveSelector(vc.band(model_x3), Valve.A, vc.dwell) if scenario.plant == "nonlinear" else None
    holding = Holding(vc.hold_band, cfg.drive.dwell)
    pos, prs = PositionSensor(cfg.rig.position), PressureSensor(cfg.rig.pressure)  # the HAL's conversion
    ref_traj = trajectory.parse(scenario.trajectory)
    dist = trajectory.parse(scenario.disturbance) if scenario.disturbance else None

    out = {name: np.empty(n) for name in COLUMNS}
    ref, dref = Reference(), Reference()
    sig_names: list[str] | None = None
    sig = None
    u = 0.0
    for k in range(n):
        t = k * dt
        ref_traj.sample_into(t, ref)
        Fw = dist.sample_into(t, dref).x if dist is not None else 0.0
        m = plant.measure()
        y = pos.convert(m.x) - x0
        p1, p2 = prs.convert(m.p1), prs.convert(m.p2)
        xt, v, a = plant.states
        if est is None:
            x1, x2, x3 = y, v, a
        else:
            if k == 0:
                est.reset(y, 0.0)
            x1, x2, x3 = est.update(dt, y, u, p1, p2)
        if k == 0:
            ctrl.reset(x1, x2, x3, ref, 0.0)
        u = ctrl.update(t, dt, x1, x2, x3, ref)
        side = 0.0
        if valve is not None:
            hold = holding.update(dt, x1 - ref.x, ref.v == 0.0)
            u = valve.apply(u, dt, hold)
            ctrl.applied(u)
            side = 1.0 if valve.valve == Valve.A else -1.0
        row = (t, ref.x, y, u, ref.x - y, xt - x0, v, a, x1, x2, x3, Fw, p1, p2, side)
        for name, value in zip(COLUMNS, row):
            out[name][k] = value
        s = ctrl.signals()
        if sig_names is None:
            sig_names = list(s)
            sig = {name: np.empty(n) for name in sig_names}
        for name in sig_names:
            sig[name][k] = s[name]
        plant.step(u, Fw)
    return Run(scenario, out, sig or {})
