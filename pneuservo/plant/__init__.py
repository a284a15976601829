"""The simulated plants behind one interface, and the factory that builds the configured one."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from pneuservo.plant.base import Measurement, Plant

if TYPE_CHECKING:
    from pneuservo.config.schema import Config

__all__ = ["Measurement", "Plant", "make_plant"]


def make_plant(cfg: Config, seed: int | None = None) -> Plant:
    """The plant of ``cfg.simulator.plant``; ``seed`` (default cfg.simulator.seed) seeds its sensors.

    'linear': the axis model's coefficients with the configured mismatch factors, i.e. the
    paper's simulations (there the truth is defined relative to the model); 'nonlinear': the
    physical rig of plant.md, ``simulator.nonlinear``, whatever the axis model believes.
    """
    # Imported here: the schema imports the plant modules.
    from pneuservo.plant.linear import LinearPlant
    from pneuservo.plant.nonlinear import NonlinearPlant

    sim = cfg.simulator
    seed = sim.seed if seed is None else seed
    if sim.plant == "linear":
        coeffs = cfg.axis.linear().scaled(**dataclasses.asdict(sim.linear.mismatch))
        return LinearPlant(coeffs, cfg.loop.period, sim.sensor, sim.linear.substeps, seed)
    if sim.plant == "nonlinear":
        return NonlinearPlant(sim.nonlinear, cfg.loop.period, sim.sensor, seed, cfg.rig.valve.follow_band)
    raise ValueError(f"simulator.plant: unknown plant {sim.plant!r}")
