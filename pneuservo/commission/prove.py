"""The robustness verdict on an identified axis model: where it holds and where it would not.

The controller is built from the identified axis model (``cfg.axis`` filled from axis.yaml).
The truth of each scenario is that model itself (every field of the axis's physics copied into
the simulated rig, the identified constant load as an inclination), then perturbed: each
identified parameter at either end of its 95 % interval, and mass and friction by +-30 %. On
the in-process sim the configured simulated rig, the truth the run was made on, is one more
scenario: the figure a user gets on that rig. Every scenario runs the 50 mm step and the 1 Hz,
50 mm sine with MDSC on estimated states over the noise seeds (pneuservo.robustness.run_case,
the batch engine), against the commissioning floors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pneuservo import robustness
from pneuservo.axis import AxisPhysics
from pneuservo.commission.physics import Identified
from pneuservo.plant.nonlinear import G

SEEDS = (0, 1, 2, 3)
NL = "simulator.nonlinear"
PATHS = {"mass": f"{NL}.cylinder.mass", "K_v": f"{NL}.K_v", "coulomb": f"{NL}.coulomb",
         "breakaway": f"{NL}.breakaway", "regulator_tau": f"{NL}.regulator_tau",
         "regulator_deadband": f"{NL}.regulator_deadband"}
# The commissioning floors (issue 14), worst over the seeds: (metric, scale to the unit, bound, unit).
FLOORS = (("step", "overshoot", 100.0, 5.0, "%"), ("step", "steady_state_error", 1e3, 0.1, "mm"),
          ("sine", "rms_error", 1e3, 0.5, "mm"))


def _leaves(obj, prefix: str) -> dict[str, object]:
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_leaves(v, f"{prefix}.{f.name}"))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[f"{prefix}.{f.name}"] = v
    return out


def model_truth(cfg, ident: Identified) -> dict[str, object]:
    """The simulated rig set to the axis model: its physics, and the load as an inclination."""
    axis = cfg.axis
    truth = {f"{NL}.{k[len('x.'):]}": v for k, v in _leaves(AxisPhysics(**{
        f.name: getattr(axis, f.name) for f in dataclasses.fields(AxisPhysics)}), "x").items()}
    if "load" in ident.estimates:
        s = -ident.value("load") / (axis.cylinder.mass * G)
        truth[f"{NL}.alpha"] = math.asin(max(-1.0, min(1.0, s)))
    return truth


def scenarios(cfg, ident: Identified, on_sim: bool) -> list[robustness.Mismatch]:
    base = model_truth(cfg, ident)

    def at(**changes) -> dict[str, object]:
        t = dict(base)
        for name, value in changes.items():
            t[PATHS[name]] = value
        if t[PATHS["breakaway"]] < t[PATHS["coulomb"]]:
            t[PATHS["breakaway"]] = t[PATHS["coulomb"]]
        return t

    out = []
    if on_sim:
        out.append(robustness.Mismatch("configured_rig", "the configured simulated rig (the run's truth)",
                                       lambda c: {}))
    out.append(robustness.Mismatch("model", "the identified model as the truth", lambda c: at()))
    for name, e in ident.estimates.items():
        if name not in PATHS:
            continue
        for side, v in (("lo", e.lo), ("hi", e.hi)):
            if name in ("mass", "regulator_tau") and v <= 0.0:
                continue
            v = max(v, 0.0)
            out.append(robustness.Mismatch(f"{name}_{side}", f"{name} at the interval's {side} end ({v:.4g} {e.unit})",
                                           lambda c, n=name, v=v: at(**{n: v})))
    m, fc, fs = (base[PATHS[k]] for k in ("mass", "coulomb", "breakaway"))
    for f in (0.7, 1.3):
        out.append(robustness.Mismatch(f"mass_x{f}", f"mass x{f}", lambda c, f=f: at(mass=f * m)))
        out.append(robustness.Mismatch(f"friction_x{f}", f"Coulomb and breakaway friction x{f}",
                                       lambda c, f=f: at(coulomb=f * fc, breakaway=f * fs)))
    return out


def prove(cfg, ident: Identified, on_sim: bool, seeds=SEEDS) -> dict:
    """Per scenario: the floors' worst values over the seeds, pass or not, and the faults."""
    mism = scenarios(cfg, ident, on_sim)
    step, sine = robustness.cases()
    res = {"step": robustness.run_case(cfg, mism, step, "mdsc", seeds),
           "sine": robustness.run_case(cfg, mism, sine, "mdsc", seeds)}
    out = {}
    for m in mism:
        rows = []
        for case, metric, scale, bound, unit in FLOORS:
            vals = np.asarray(res[case][m.key].metrics[metric], float) * scale
            worst = float(np.max(vals)) if np.all(np.isfinite(vals)) else math.inf
            rows.append({"case": case, "metric": metric, "unit": unit, "bound": bound,
                         "median": float(np.median(vals)), "worst": worst if math.isfinite(worst) else None,
                         "pass": bool(worst <= bound)})
        faults = sorted({f for r in (res["step"][m.key], res["sine"][m.key]) for fs in r.faults for f in fs})
        out[m.key] = {"label": m.label, "floors": rows, "faults": faults,
                      "holds": all(r["pass"] for r in rows) and not faults}
    return out
