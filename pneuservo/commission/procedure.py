"""Commissioning a new axis: plan the excitation, run it through the daemon, identify, judge.

The steps of `pneuservo commission` (docs/commissioning.md), each a function here:

1. ``plan``: the excitation (plan.Excitation) from the axis's stroke and the soft end
   positions, with a margin, starting where the piston is.
2. ``run``: the excitation through the daemon's own loop (pneuservo.daemon.loop.run_loop),
   with the drive, its supervisor and the recorder, on the configured rig: the in-process
   emulated DSP, a CAN bus or a serial line. A fault anywhere in it ends the run in the safe
   output, and the run is refused.
3. ``recording``: the telemetry as a physics.Recording (the regulator set pressure from the
   commanded voltage through the regulator's calibration, the commanded valve side).
4. ``identify``: physics.identify_physics with the axis model's data sheet (geometry, gas
   data, supply) as the known part.
5. ``judge``: the refusals. No model is written when the run faulted, a required parameter
   could not be identified, an estimate is degenerate, or its 95 % interval is wider than
   ``TOLERANCE`` allows; each refusal is one line naming the parameter and the reason.
6. ``axis_fragment``: the axis model file (``axis: {...}``, the keys of the axis section and
   of the simulator's truth), which ``axis.file`` reads.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np

from pneuservo.commission.physics import Identified, Known, Recording, identify_physics
from pneuservo.commission.plan import Excitation
from pneuservo.errors import CommandError

# Required parameters and the widest 95 % interval accepted: (relative half-width, absolute
# half-width); a parameter passes when either holds. The commissioning floors (10 % on mass,
# friction and K_v, 1 N on the load, 20 % on the regulator's lag) are what the bench proves;
# an interval as wide as the floor would make the estimate worthless.
TOLERANCE = {
    "mass": (0.05, 0.0),
    "K_v": (0.10, 1.0),
    "coulomb": (0.05, 0.2),
    "breakaway": (0.15, 0.5),
    "load": (0.0, 0.5),
    "regulator_tau": (0.10, 0.0),
}
POSITIVE = ("mass", "regulator_tau")  # a degenerate fit: these must be > 0
NONNEGATIVE = ("K_v", "coulomb", "breakaway", "regulator_deadband")
EXCITATION_CONTROLLER = "pid"
PRE_REST = 0.5  # s recorded after enabling before the excitation starts: the piston settles


@dataclass(frozen=True)
class Verdict:
    refusals: list[str]

    @property
    def ok(self) -> bool:
        return not self.refusals


def plan(stroke: float, x_min: float, x_max: float, start: float, margin: float = 0.02, **kw) -> Excitation:
    """The excitation inside [x_min + margin, x_max - margin] (the soft end positions) from ``start``."""
    lo, hi = max(0.0, x_min) + margin, min(stroke, x_max) - margin
    if not lo < start < hi:
        raise CommandError(f"the piston is at {start:.4f} m, outside the band [{lo:.4f}, {hi:.4f}] m "
                           f"the excitation may use: move it inside first")
    # Excitation's band is [margin', stroke - margin'] of a stroke re-based on lo.
    exc = Excitation(start=start - lo, stroke=hi - lo, margin=0.0, **kw)
    return exc


def write_profile(traj, path: str, dt: float, pre: float = PRE_REST) -> None:
    """The trajectory as a t,x CSV for the ``profile`` kind (every process can parse that),
    holding its start for ``pre`` seconds first."""
    t = np.arange(0.0, traj.duration + pre + 0.5 * dt, dt)
    x = np.array([traj.sample(max(ti - pre, 0.0)).x for ti in t])
    np.savetxt(path, np.column_stack([t, x]), delimiter=",", header="t,x", comments="", fmt="%.12g")


def recording(data: np.ndarray, dt: float, regulator, enabled_code: float, fault_code: float) -> Recording:
    """The enabled part of a telemetry recording as a physics.Recording; refuses a faulted run.

    ``regulator`` converts the commanded voltage back to the set pressure (hal.devices.Regulator).
    """
    if len(data) == 0:
        raise CommandError("the recording is empty")
    state = data["state"]
    on = np.flatnonzero(state == enabled_code)
    if len(on) == 0:
        raise CommandError("the drive was never enabled in the run: no model written")
    first = int(on[0])
    bad = np.flatnonzero(state[first:] == fault_code)
    if len(bad):
        k = first + int(bad[0])
        raise CommandError(f"the run faulted at t = {data['t'][k] - data['t'][first]:.3f} s "
                           f"(fault code {int(data['fault'][k])}): no model written")
    last = int(on[-1]) + 1
    d = data[first:last]
    p_set = np.array([regulator.pressure(v) for v in d["voltage"].tolist()])
    valve = np.where(d["valve"] > 0.5, 1.0, -1.0)
    return Recording(dt, d["x"].copy(), d["p1"].copy(), d["p2"].copy(), p_set, valve)


def known_from(axis) -> Known:
    """The data-sheet part of the axis model: geometry, gas data, supply, valve ratios."""
    return Known(cylinder=axis.cylinder, p_atm=axis.p_atm, p_supply=axis.p_supply, k=axis.k, R=axis.R,
                 T0=axis.T0, valve_b=axis.valve_b, valve_r_laminar=axis.valve_r_laminar)


def identify(rec: Recording, known: Known) -> Identified:
    return identify_physics(rec, known)


def judge(ident: Identified) -> Verdict:
    """Every reason not to write the model, one line each."""
    out = []
    est = ident.estimates
    for name, (rel, absolute) in TOLERANCE.items():
        if name not in est:
            why = next((p for p in ident.problems if p.startswith(name) or p.startswith("force balance")
                        and name in ("mass", "K_v", "coulomb", "load")), "not identified")
            out.append(f"{name}: {why}")
            continue
        e = est[name]
        if not all(math.isfinite(v) for v in (e.value, e.lo, e.hi)):
            out.append(f"{name}: degenerate fit (value {e.value}, interval [{e.lo}, {e.hi}])")
        elif name in POSITIVE and e.value <= 0.0 or name in NONNEGATIVE and e.value < 0.0:
            out.append(f"{name}: degenerate fit: {e.value:.4g} {e.unit} is not physical")
        elif e.half_width > max(rel * abs(e.value), absolute):
            limit = " or ".join(s for s in (f"{rel:.0%} of the value" if rel else "",
                                            f"{absolute:g} {e.unit}" if absolute else "") if s)
            out.append(f"{name}: the 95 % interval [{e.lo:.4g}, {e.hi:.4g}] {e.unit} is wider than "
                       f"+-{limit}: excite the axis longer or faster")
    for name, check in ident.checks.items():
        if not check.residual_ok:
            out.append(f"{name} model: its held-out residual fails the check (NRMSE {check.nrmse:.3f}): "
                       f"the model does not describe this axis")
    return Verdict(out)


def axis_fragment(ident: Identified) -> dict:
    """The identified part of the axis model, under the axis section's keys."""
    est = ident.estimates
    axis: dict = {"cylinder": {"mass": est["mass"].value}}
    for name in ("K_v", "coulomb", "breakaway", "regulator_tau", "regulator_deadband", "valve_C"):
        if name in est:
            axis[name] = est[name].value
    if axis.get("breakaway", math.inf) < axis["coulomb"]:
        axis["breakaway"] = axis["coulomb"]  # within their intervals: the model needs breakaway >= Coulomb
    # The pressure-sensor offsets are the HAL's calibration (rig.pressure_*), not the axis's
    # physics: they stay in the report for the user to apply there.
    return {"axis": {k: float(v) if not isinstance(v, dict) else v for k, v in axis.items()}}


def probe_position(cfg, tries: int = 500) -> float:
    """Where the piston is now: the first fresh sensor frame of the configured rig."""
    import time

    from pneuservo.daemon.loop import open_rig  # imported here: only a rig run needs the daemon

    with open_rig(cfg) as rig:
        for _ in range(tries):
            s = rig.read()
            if s.fresh and math.isfinite(s.x):
                return float(s.x)
            time.sleep(cfg.loop.period)
    raise CommandError(f"no sensor frame from the rig in {tries} polls")


def run_excitation(cfg, out, margin: float, realtime: bool) -> np.ndarray:
    """Plan the excitation from where the piston is and play it through the daemon's loop."""
    from pneuservo.daemon import telemetry
    from pneuservo.daemon.loop import run_loop

    s = cfg.safety
    exc = plan(cfg.axis.cylinder.stroke, s.x_min, s.x_max, probe_position(cfg), margin)
    profile, record = str(out / "excitation.csv"), out / "run.npy"
    write_profile(exc, profile, cfg.loop.period)
    for old in telemetry.segments(record) if record.exists() else ():
        old.unlink()
    # Recording paths are relative to telemetry.directory and stay inside it: the run records there.
    # The excitation runs under PID: DSC and MDSC are built on the model being identified.
    cfg = dataclasses.replace(cfg, telemetry=dataclasses.replace(cfg.telemetry, directory=str(out.resolve())),
                              controller=dataclasses.replace(cfg.controller, kind=EXCITATION_CONTROLLER))
    summary: dict = {}
    code = run_loop(cfg, duration=exc.duration + PRE_REST + 0.3, realtime=realtime, enable=True,
                    trajectory=f"profile:file={os.path.abspath(profile)}", record=record.name, summary=summary)
    if code != 0:
        raise CommandError(f"the excitation run ended with code {code}: no model written")
    return load_recording(str(record))


def load_recording(path: str) -> np.ndarray:
    from pneuservo.daemon import telemetry

    try:
        return telemetry.load(path)
    except (OSError, ValueError, telemetry.TelemetryError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CommandError(f"{msg if path in msg else f'{path}: {msg}'}") from None


def to_recording(cfg, data: np.ndarray) -> Recording:
    from hal.devices import Regulator
    from pneuservo.daemon.drive import DriveState
    from pneuservo.daemon.loop import STATE_CODES

    return recording(data, cfg.loop.period, Regulator(cfg.rig.regulator), STATE_CODES[DriveState.ENABLED],
                     STATE_CODES[DriveState.FAULT])
