"""The emulated DSP (plant.md "The emulated DSP"): in-process via hal.drivers.inproc, or as its
own process on a bus or serial port via hal.sim.server and `pneuservo sim-plant`."""

from hal.sim.dsp import EmulatedDSP, FaultCode

__all__ = ["EmulatedDSP", "FaultCode"]
