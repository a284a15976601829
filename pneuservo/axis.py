"""The axis model: the one description of the axis the controller believes (config section ``axis``).

The simulated rig keeps its own parameters, the truth (``simulator.nonlinear``,
``simulator.sensor``); both describe an axis with the same physical fields (``AxisPhysics``)
and the same sensor fields (``SensorParams``) under the same key names, and both default to
the same values. Everything on the controller's side (the laws, the estimators, their batch
forms, the drive, ``tune``) is built from ``axis`` alone, so a rig that differs from what
the controller believes can be written down, and changing the truth changes the truth only.

The paper's linear coefficients A, B, C, K1, K2 derive from this description (eqs 14-16,
control.md section 2), or are given directly as identified coefficients (``coefficients``,
what ``pneuservo identify --out`` writes). ``file`` names such a file: a config fragment
``axis: {...}`` whose keys fill the axis model, under the keys the config itself gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pneuservo.config.typed import Invalid, spec
from pneuservo.model import P_ATM, Coefficients, Cylinder, paper_coefficients
from pneuservo.plant.sensors import SensorNoise


@dataclass(frozen=True)
class AxisPhysics:
    """The physics of a pneumatic axis: cylinder, supply, regulator, valve and friction.

    Defaults describe the worked default of control.md; the simulated rig (NonlinearParams)
    and the controller's axis model (AxisModel) share these fields and defaults.
    """

    cylinder: Cylinder = field(default_factory=Cylinder)
    p_supply: float = spec(7e5, gt=1.2e5, le=2e6, unit="Pa abs",
                           doc="supply behind the regulator: a 6 bar gauge shop line")
    p_atm: float = spec(P_ATM, gt=5e4, le=1.2e5, unit="Pa abs", doc="exhaust and ambient pressure")
    T0: float = spec(293.0, gt=200, le=400, unit="K", doc="supply and chamber temperature (control.md)")
    R: float = spec(287.0, gt=0, unit="J/(kg K)", doc="gas constant of air")
    k: float = spec(1.4, ge=1.0, le=1.67, doc="ratio of specific heats; 1.4: adiabatic chambers")
    regulator_tau: float = spec(
        0.030, gt=0, le=1.0, unit="s",
        doc="first-order lag of the proportional regulator; 30 ms sits in plant.md's 10-50 ms, "
            "a fast piezo-pilot regulator into a short hose")
    regulator_deadband: float = spec(
        3000.0, ge=0, le=1e5, unit="Pa",
        doc="full width of the regulator's dead band: 0.5 % of a 6 bar range, a typical hysteresis")
    valve_C: float = spec(
        3.0e-8, gt=0, le=1e-6, unit="m^3/(s Pa)",
        doc="ISO 6358 sonic conductance of each valve path (3 l/(s bar), a 1/8\" 5/2 valve); "
            "it sets the choked exhaust speed limit C rho0 R T0 / S2 of about 4.3 m/s and, with "
            "b, the flow-pressure coefficients that make the mid-stroke linearisation near control.md")
    valve_b: float = spec(0.3, gt=0, lt=1, doc="critical pressure ratio b of ISO 6358 (0.2-0.5 for valves)")
    valve_r_laminar: float = spec(
        0.995, gt=0, lt=1,
        doc="pressure ratio above which the flow is laminar (linear in the drop): removes the "
            "infinite slope of the ISO root at ratio 1; Simscape's ISO 6358 orifice takes "
            "0.995-0.999, the low end keeps the pressure poles mild for a 0.1 ms substep")
    valve_switch_time: float = spec(0.005, gt=0, le=0.1, unit="s",
                                    doc="spool travel A <-> B; fast solenoid 5/2 valves switch in 3-10 ms")
    coulomb: float = spec(8.0, ge=0, unit="N", doc="Coulomb friction of a 32 mm cylinder's seals")
    breakaway: float = spec(12.0, ge=0, unit="N",
                            doc="static (breakaway) friction; 1.5 x Coulomb, typical of lubricated seals")
    stribeck_velocity: float = spec(0.01, gt=0, unit="m/s",
                                    doc="velocity scale of the Stribeck drop from breakaway to Coulomb")
    K_v: float = spec(40.0, ge=0, unit="N s/m", doc="viscous friction coefficient (control.md)")
    alpha: float = spec(0.0, ge=-math.pi / 2, le=math.pi / 2, unit="rad",
                        doc="inclination; gravity m g sin(alpha) pushes toward extension")

    def check(self) -> None:
        if self.breakaway < self.coulomb:
            raise Invalid("breakaway", f"breakaway force {self.breakaway} N must be >= coulomb {self.coulomb} N")
        if self.p_supply <= self.p_atm:
            raise Invalid("p_supply", f"supply {self.p_supply} Pa must exceed p_atm {self.p_atm} Pa")
        if self.valve_r_laminar <= self.valve_b:
            raise Invalid("valve_r_laminar", f"must exceed the critical ratio valve_b = {self.valve_b}")


@dataclass(frozen=True)
class AxisModel(AxisPhysics):
    """What the controller believes about its axis (config section ``axis``); see the module docstring.

    p10, K_Ca and K_Cb are the linear model's operating point and the valve's flow-pressure
    coefficients (eqs 14-16); ``coefficients``, when given, replaces the derivation (an
    identified model). ``sensor`` is the believed sensors' resolution and noise, from which the
    estimators design their measurement noise. The conversion of the readings (scale and offset)
    is the HAL's, ``rig.position`` and ``rig.pressure``, applied on a real rig and in the offline
    simulator alike: one copy.
    """

    p10: float = spec(3e5, gt=0, unit="Pa abs", doc="chamber 1 pressure at the operating point (eq 14)")
    K_Ca: float = spec(5e-8, gt=0, unit="kg/(s Pa)", doc="flow-pressure coefficient, chamber 1 (eqs 14-16)")
    K_Cb: float = spec(5e-8, gt=0, unit="kg/(s Pa)", doc="flow-pressure coefficient, chamber 2 (eq 15)")
    coefficients: Coefficients | None = spec(None, doc="identified A, B, C, K1, K2: used instead of eqs 14-16")
    sensor: SensorNoise = field(default_factory=SensorNoise)
    pressure_sensors: bool = spec(True, doc="the rig measures both chamber pressures (estimator auto: pressure)")
    file: str | None = spec(None, doc="a config fragment 'axis: {...}' (identify --out) filling this section")

    def linear(self) -> Coefficients:
        """A, B, C, K1, K2: the identified coefficients, or eqs 14-16 at mid stroke from this description."""
        if self.coefficients is not None:
            return self.coefficients
        return paper_coefficients(self.cylinder, self.K_v, self.p10, self.K_Ca, self.K_Cb, self.T0, self.R, self.k)
