"""MDSC's surface gains tuned on the identified axis model: a bounded search on the batch engine.

The full tuner (pneuservo.commission.tune, `pneuservo tune`) plays the paper's whole acceptance
set and takes minutes; commissioning needs gains for this axis's two floors only. So the search
here is small and fixed: a grid of factors on the configured k1, k2, k3 (the position, velocity
and acceleration surfaces, eq 40-43), every candidate played on the identified model as the
truth (prove.model_truth) with estimated states, on the 50 mm step and the 1 Hz, 50 mm sine of
the floors, over ``SEEDS`` (noise seeds kept apart from the proof's 0-3, so the proof's
"identified model" scenario is not the data the gains were picked on). It is one batch per case
(every candidate and seed a column), with the daemon's supervisor replayed on every column.

A candidate's score is its worst floor ratio: the largest of (value / bound) over the floors,
with the step's overshoot and the sine's RMS error at their worst over the seeds, and the step's
steady-state error at its upper quartile over them: where stick-slip lets the piston stop is
chaotic in the run (on issue 14's truth a 2 ppm change in the load moved the worst of six seeds
from 0.086 to 0.26 mm; 1 to 5 seeds of 24 ended over 0.1 mm with each of eight gain sets tried),
so its worst over a few seeds picks luck, not gains. Score <= 1: the floors hold on the model. A
faulted, diverged or unsettled candidate, or one that breaks a checkable stability condition at
the loop period (pneuservo.model.discrete_conditions), is out. The lowest score wins; the
configured gains are kept unless a candidate scores lower.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from pneuservo import robustness
from pneuservo.commission.physics import Identified
from pneuservo.commission.prove import FLOORS, model_truth
from pneuservo.model import unstable

# Noise seeds, not the proof's (prove.SEEDS = 0-3): more for the step, whose settled error is
# scored by a quantile; the sine's RMS barely moves with the seed.
SEEDS = {"step": tuple(range(4, 12)), "sine": (4, 5)}
FACTORS = (0.7, 1.0, 1.4)  # on each of the configured k1, k2, k3: 27 candidates
GAINS = ("k1", "k2", "k3")
# The percentile over the seeds each floor (prove.FLOORS) is scored at: the worst, except the
# settled error's upper quartile (the module docstring).
PERCENTILE = {"overshoot": 100, "steady_state_error": 75, "rms_error": 100}


@dataclass(frozen=True)
class Candidate:
    gains: dict[str, float]  # k1, k2, k3 [1/s]
    score: float  # worst floor ratio over the seeds (inf: faulted, diverged or unsettled)
    figures: dict[str, float]  # per floor metric, its percentile over the seeds (FLOORS), in the floor's unit
    faults: tuple[str, ...]


@dataclass(frozen=True)
class Tuned:
    configured: Candidate
    best: Candidate
    candidates: int  # how many were played (those that break a stability condition are not)
    seeds: dict[str, tuple[int, ...]]

    @property
    def improved(self) -> bool:
        return self.best is not self.configured


def candidates(mdsc, dt: float, factors=FACTORS) -> list[dict[str, float]]:
    """The grid, configured gains first; those that break a stability condition at dt are left out."""
    base = {g: getattr(mdsc, g) for g in GAINS}
    out = [base]
    for f in itertools.product(*(factors,) * len(GAINS)):
        gains = {g: base[g] * fi for g, fi in zip(GAINS, f)}
        if gains != base and not unstable("mdsc", dataclasses.replace(mdsc, **gains), dt):
            out.append(gains)
    return out


def tune(cfg, ident: Identified, seeds=SEEDS, factors=FACTORS) -> Tuned:
    """The grid played on the identified model (``cfg.axis`` is it); the configured and the best."""
    base = model_truth(cfg, ident)
    grid = candidates(cfg.controller.mdsc, cfg.loop.period, factors)
    # A column's config paths: the model as the truth and the candidate's gains.
    scen = [robustness.Mismatch(str(i), "candidate", lambda c, g=g: {
        **base, **{f"controller.mdsc.{k}": v for k, v in g.items()}}) for i, g in enumerate(grid)]
    step, sine = robustness.cases()
    res = {"step": robustness.run_case(cfg, scen, step, "mdsc", seeds["step"]),
           "sine": robustness.run_case(cfg, scen, sine, "mdsc", seeds["sine"])}
    scored = []
    for s, g in zip(scen, grid):
        figures, ratio = {}, 0.0
        for case, metric, scale, bound, _ in FLOORS:
            v = np.asarray(res[case][s.key].metrics[metric], float) * scale
            w = float(np.percentile(v, PERCENTILE[metric])) if np.all(np.isfinite(v)) else math.inf
            figures[metric] = w
            ratio = max(ratio, w / bound)
        faults = tuple(sorted({f for c in res.values() for fs in c[s.key].faults for f in fs}))
        scored.append(Candidate(g, math.inf if faults else ratio, figures, faults))
    best = min(scored, key=lambda c: c.score)  # min keeps the first (configured) on a tie
    return Tuned(scored[0], best if best.score < scored[0].score else scored[0], len(grid),
                 {k: tuple(v) for k, v in seeds.items()})


def _gains(c: Candidate) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in c.gains.items())


def describe(tuned: Tuned) -> str:
    """One line: the chosen gains, their score and the configured gains' on the same runs."""
    seeds = "seeds " + ", ".join(f"{s[0]}-{s[-1]} ({case})" for case, s in tuned.seeds.items())
    if tuned.candidates == 1:
        return f"{_gains(tuned.best)} (configured, not tuned; worst floor ratio {tuned.best.score:.3g} on the model, {seeds})"
    what = "tuned" if tuned.improved else "configured, no candidate scored lower"
    return (f"{_gains(tuned.best)} ({what}: worst floor ratio {tuned.best.score:.3g} on the identified model over "
            f"{tuned.candidates} candidates x {seeds}; configured {_gains(tuned.configured)}: "
            f"{tuned.configured.score:.3g})")


def fragment(tuned: Tuned) -> dict:
    """The controller section the daemon reads: MDSC with the chosen surface gains."""
    return {"controller": {"kind": "mdsc", "mdsc": {k: float(v) for k, v in tuned.best.gains.items()}}}


def with_gains(cfg, tuned: Tuned):
    """``cfg`` with the chosen gains in controller.mdsc."""
    mdsc = dataclasses.replace(cfg.controller.mdsc, **tuned.best.gains)
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, kind="mdsc", mdsc=mdsc))
