"""Excitation runs for identification: a multisine reference under a stabilising PID.

The plant integrates (a free pole at s = 0), so it cannot be excited open loop: any DC in
u walks the piston into an end stop. The excitation is therefore a reference signal fed to
the closed loop (the default PID), which keeps the piston around its operating point and
inside the stroke. The reference is a random-phase multisine: lines at multiples of
1/period between f0 and f1 (a periodic signal, so leakage-free spectra over whole periods),
with position amplitudes proportional to 1/f, i.e. a flat *velocity* spectrum, because the
model's content (the pneumatic pole pair near 12 Hz) lives in velocity, and a flat
position spectrum would put the stroke into the lowest lines and nothing above. Schroeder
phases keep the crest factor low (Schroeder, IEEE Trans. Inf. Theory 16, 1970; Pintelon
& Schoukens, System Identification: a Frequency Domain Approach, 2012, ch. 2).

The kind ``multisine`` is registered in the trajectory parser, so a run uses the ordinary
``Scenario(trajectory="multisine:...")`` path and ``pneuservo simulate`` can play it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pneuservo import sim, trajectory
from pneuservo.config.schema import Config
from pneuservo.config.typed import Invalid, spec
from pneuservo.control.base import Reference
from pneuservo.errors import CommandError
from pneuservo.trajectory import Trajectory, fill, register

TWO_PI = 2.0 * math.pi
END_MARGIN = 0.02  # m kept clear of each end stop around the excursion


@register("multisine")
@dataclass
class Multisine(Trajectory):
    """sum_i a_i sin(2 pi f_i t + phi_i), f_i = i / period in [f0, f1], a_i ~ 1/f_i, peak = amplitude.

    Fades in and out over ``ramp`` seconds (a raised cosine on the amplitude) so the
    closed loop starts and ends at rest. The derivatives v, a, j are analytic.
    """

    amplitude: float = spec(0.02, gt=0, le=1.0, unit="m", doc="peak excursion")
    f0: float = spec(0.5, gt=0, unit="Hz")
    f1: float = spec(25.0, gt=0, le=200.0, unit="Hz")
    period: float = spec(2.0, gt=0, le=100.0, unit="s", doc="the signal repeats every period")
    ramp: float = spec(0.2, ge=0, unit="s", doc="fade-in and fade-out time")
    duration: float = spec(10.0, gt=0, unit="s", doc="0 after this time")

    def check(self) -> None:
        if self.f1 <= self.f0:
            raise Invalid("f1", f"must be above f0 = {self.f0} Hz")
        if int(math.floor(self.f1 * self.period)) < math.ceil(self.f0 * self.period):
            raise Invalid("period", f"no line i / period falls in [{self.f0}, {self.f1}] Hz")
        if 2 * self.ramp >= self.duration:
            raise Invalid("ramp", "fade-in and fade-out must fit in the duration")

    def __post_init__(self) -> None:
        self._lines: list[tuple[float, float, float]] = []  # (omega, amplitude, phase); not a field
        i = np.arange(max(1, math.ceil(self.f0 * self.period)), int(math.floor(self.f1 * self.period)) + 1)
        if i.size == 0:
            return  # check() reports it
        f = i / self.period
        phi = -math.pi * np.arange(1, i.size + 1) * np.arange(i.size) / i.size  # Schroeder phases
        a = 1.0 / f
        tt = np.arange(0.0, self.period, 1e-3)
        peak = float(np.max(np.abs(np.sin(TWO_PI * np.outer(tt, f) + phi) @ a)))
        a *= self.amplitude / peak
        self._lines = [(float(w), float(ai), float(p)) for w, ai, p in zip(TWO_PI * f, a, phi)]

    def sample_into(self, t: float, ref: Reference) -> Reference:
        if t < 0.0 or t > self.duration:
            return fill(ref, 0.0)
        x = v = acc = j = 0.0
        for w, a, p in self._lines:
            s, c = math.sin(w * t + p), math.cos(w * t + p)
            x += a * s
            v += a * w * c
            acc -= a * w * w * s
            j -= a * w * w * w * c
        # Raised-cosine envelope g(t); x_ref = g x, derivatives by Leibniz.
        T = self.ramp
        tau = min(t, self.duration - t)
        if T > 0.0 and tau < T:
            sgn = 1.0 if t < T else -1.0  # rising at the start, falling at the end
            q = math.pi / T
            g = 0.5 - 0.5 * math.cos(q * tau)
            g1 = sgn * 0.5 * q * math.sin(q * tau)
            g2 = 0.5 * q * q * math.cos(q * tau)
            g3 = -sgn * 0.5 * q ** 3 * math.sin(q * tau)
            return fill(ref, g * x, g1 * x + g * v, g2 * x + 2 * g1 * v + g * acc,
                         g3 * x + 3 * g2 * v + 3 * g1 * acc + g * j)
        return fill(ref, x, v, acc, j)


@dataclass(frozen=True)
class Excitation:
    """An identification run: the multisine reference played under ``controller``."""

    amplitude: float = 0.02  # m
    f0: float = 0.5  # Hz
    f1: float = 25.0  # Hz
    period: float = 2.0  # s
    duration: float = 10.0  # s
    controller: str = "pid"
    disturbance: str | None = None  # a known force, recorded, makes K2 identifiable

    def spec(self) -> str:
        return (f"multisine:amplitude={self.amplitude!r},f0={self.f0!r},f1={self.f1!r},"
                f"period={self.period!r},duration={self.duration!r}")

    def check_stroke(self, stroke: float) -> None:
        """Refuse an excursion that leaves the stroke minus END_MARGIN on either side of mid stroke."""
        room = 0.5 * stroke - END_MARGIN
        if self.amplitude > room:
            raise CommandError(f"excitation amplitude {self.amplitude} m exceeds the {room:.3f} m available "
                               f"each side of mid stroke ({END_MARGIN} m kept from the end stops)")

    def scenario(self, plant: str, noise: float | None = None, seed: int = 0) -> sim.Scenario:
        return sim.Scenario(controller=self.controller, plant=plant, feedback="estimated",  # type: ignore[arg-type]
                            trajectory=self.spec(), disturbance=self.disturbance, noise=noise,
                            duration=self.duration, seed=seed, overrides=LINEAR_VALVE)


# The valve rule's hysteresis and hold are our control design, not the plant's: the excitation
# runs without them (the dwell stays: the spool's time is the valve's), so that the fit sees
# the cylinder. With a 25 kPa band the frequency fit at 0.12 m was 34-46 % off, without it
# K1/A +2 %, B/A +10 %, C/A -4 % (tests/test_identify.py).
LINEAR_VALVE = (("rig.valve.hysteresis", 0.0), ("rig.valve.hysteresis_position_only", 0.0), ("rig.valve.hold_band", 0.0))


def record(cfg: Config, excitation: Excitation, plant: str | None = None, noise: float | None = None,
           seed: int = 0) -> sim.Run:
    """Play the excitation on the simulated rig (``plant`` default: cfg.simulator.plant)."""
    excitation.check_stroke(stroke_of(cfg))
    return sim.run(cfg, excitation.scenario(plant or cfg.simulator.plant, noise, seed))


def write_profile(excitation: Excitation, path: str, dt: float = 1e-3) -> None:
    """The excitation as a t,x CSV for the ``profile`` kind, which every process can parse
    (``multisine`` is registered only where this module is imported; the daemon's command
    server is a spawned process that never imports it). At 1 ms a clamped cubic spline
    through the samples is within 1e-9 m of the multisine."""
    traj = excitation_trajectory(excitation)
    t = np.arange(0.0, excitation.duration + 0.5 * dt, dt)
    x = np.array([traj.sample(ti).x for ti in t])
    np.savetxt(path, np.column_stack([t, x]), delimiter=",", header="t,x", comments="", fmt="%.12g")


def excitation_trajectory(excitation: Excitation) -> Trajectory:
    return trajectory.parse(excitation.spec())


def stroke_of(cfg: Config) -> float:
    """The rig's stroke, as the axis model describes it."""
    return cfg.axis.cylinder.stroke


def rig_run(cfg: Config, excitation: Excitation, record_path: str, profile_path: str,
            realtime: bool = True) -> dict:
    """The excitation run on the configured rig through the daemon's loop (pneuservo.daemon.loop):
    controller.kind = excitation.controller, the drive enabled, the profile played relative to
    the start position (start the piston at mid stroke: the stroke check assumes it), the
    telemetry recorded to ``record_path``. Returns the loop's summary."""
    from pneuservo.daemon.loop import run_loop  # imported here: only a rig run needs the daemon

    excitation.check_stroke(stroke_of(cfg))
    write_profile(excitation, profile_path, cfg.loop.period)
    cfg = sim.replace_path(cfg, "controller.kind", excitation.controller)
    for path, value in LINEAR_VALVE:
        cfg = sim.replace_path(cfg, path, value)
    # identify's --record names a file; the daemon records inside telemetry.directory (its rule)
    record = Path(record_path).absolute()
    cfg = sim.replace_path(cfg, "telemetry.directory", str(record.parent))
    summary: dict = {}
    try:
        code = run_loop(cfg, duration=excitation.duration + 0.3, realtime=realtime, enable=True,
                        trajectory=f"profile:file={profile_path}", record=record.name, summary=summary)
    except CommandError as exc:  # refused at start-up
        for path in (record, Path(profile_path)):
            path.unlink(missing_ok=True)
        raise CommandError(f"the excitation run did not start, nothing written: {exc}") from None
    faults = [f for f in summary.get("faults", []) if f.get("level") != "warning"]
    if code != 0 or faults or summary.get("state") == "fault":
        for path in (record, Path(profile_path)):  # a faulted run identifies nothing: nothing is left
            path.unlink(missing_ok=True)
        first = faults[0] if faults else {}
        what = f"fault {first.get('code')} {first.get('name', '')}: {first.get('message', '')}" if first \
            else f"ended with code {code} in state {summary.get('state')}"
        raise CommandError(f"the excitation run faulted, nothing written: {what}")
    return summary
