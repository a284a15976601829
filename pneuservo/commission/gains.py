"""MDSC's surface gains tuned on the identified axis model: a bounded search on the batch engine.

The full tuner (pneuservo.commission.tune, `pneuservo tune`) plays the paper's whole acceptance
set and takes minutes; commissioning needs gains for this axis's two floors only. So the search
here is small and fixed: a grid of factors on the configured k1, k2, k3 (the position, velocity
and acceleration surfaces, eq 40-43), every candidate played on the identified model as the
truth (prove.model_truth) with estimated states, on the 50 mm step and the 1 Hz, 50 mm sine of
the floors, over ``SEEDS`` (noise seeds kept apart from the proof's 0-3, so the proof's
"identified model" scenario is not the data the gains were picked on). It is one batch per case
(every candidate and seed a column), with the daemon's supervisor replayed on every column.

Candidates are ranked by the share of their runs that break a floor (a step with overshoot
> 5 % or a settled error > 0.1 mm, a sine with RMS > 0.5 mm), then by the worst floor ratio: the
largest of (value / bound), with the overshoot and the sine's RMS at their worst over the seeds
and the settled error at its RMS over them. Where stick-slip lets the piston stop is chaotic in
the run (on issue 14's truth a 2 ppm change in the load moved the worst of six seeds from 0.086
to 0.26 mm), so the settled floor is a chance per run, not a margin: ranked on the ratio alone
(an upper quartile over 8 seeds, or the RMS over 16) the search traded it for overshoot margin
and chose gains that ended over 0.1 mm in 8-21 % of 24 runs on the truth, where the configured
gains of the time (k1 = k2 = 100 /s) did in 0-8 %. A faulted, diverged or unsettled candidate, or one that breaks a checkable
stability condition at the loop period (pneuservo.model.discrete_conditions), is out. The
configured gains are kept unless a candidate ranks lower.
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
# scored by its RMS over them; the sine's RMS barely moves with the seed.
SEEDS = {"step": tuple(range(4, 20)), "sine": (4, 5)}
FACTORS = (0.7, 1.0, 1.4)  # on each of the configured k1, k2, k3: 27 candidates
GAINS = ("k1", "k2", "k3")
# How each floor (prove.FLOORS) is taken over the seeds: the worst, except the settled error's
# RMS (the module docstring).
OVER_SEEDS = {"overshoot": np.max, "steady_state_error": lambda v: np.sqrt(np.mean(v * v)), "rms_error": np.max}


@dataclass(frozen=True)
class Candidate:
    gains: dict[str, float]  # k1, k2, k3 [1/s]
    failed: float  # share of the runs that break a floor (1: faulted)
    score: float  # worst floor ratio over the seeds (inf: faulted, diverged or unsettled)
    figures: dict[str, float]  # per floor metric, taken over the seeds (OVER_SEEDS), in the floor's unit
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


def _rank(c: Candidate) -> tuple[float, float]:
    return c.failed, c.score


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
        broken = {case: np.zeros(len(seeds[case]), bool) for case in res}
        for case, metric, scale, bound, _ in FLOORS:
            v = np.asarray(res[case][s.key].metrics[metric], float) * scale
            broken[case] |= ~(v <= bound)  # NaN (unsettled, diverged) breaks it too
            w = float(OVER_SEEDS[metric](v)) if np.all(np.isfinite(v)) else math.inf
            figures[metric] = w
            ratio = max(ratio, w / bound)
        faults = tuple(sorted({f for c in res.values() for fs in c[s.key].faults for f in fs}))
        failed = sum(int(b.sum()) for b in broken.values()) / sum(b.size for b in broken.values())
        scored.append(Candidate(g, 1.0 if faults else failed, math.inf if faults else ratio, figures, faults))
    best = min(scored, key=_rank)  # min keeps the first (configured) on a tie
    return Tuned(scored[0], best if _rank(best) < _rank(scored[0]) else scored[0], len(grid),
                 {k: tuple(v) for k, v in seeds.items()})


def _gains(c: Candidate) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in c.gains.items())


def describe(tuned: Tuned) -> str:
    """One line: the chosen gains, their score and the configured gains' on the same runs."""
    seeds = "seeds " + ", ".join(f"{s[0]}-{s[-1]} ({case})" for case, s in tuned.seeds.items())
    b, c = tuned.best, tuned.configured
    if tuned.candidates == 1:
        return (f"{_gains(b)} (configured, not tuned; on the model, {seeds}: {b.failed:.0%} of runs break a floor, "
                f"worst floor ratio {b.score:.3g})")
    what = "tuned" if tuned.improved else "configured, no candidate ranked lower"
    return (f"{_gains(b)} ({what} on the identified model over {tuned.candidates} candidates x {seeds}: "
            f"{b.failed:.0%} of runs break a floor, worst floor ratio {b.score:.3g}; configured {_gains(c)}: "
            f"{c.failed:.0%}, {c.score:.3g})")


def fragment(tuned: Tuned) -> dict:
    """The controller section the daemon reads: MDSC with the chosen surface gains."""
    return {"controller": {"kind": "mdsc", "mdsc": {k: float(v) for k, v in tuned.best.gains.items()}}}


def with_gains(cfg, tuned: Tuned):
    """``cfg`` with the chosen gains in controller.mdsc."""
    mdsc = dataclasses.replace(cfg.controller.mdsc, **tuned.best.gains)
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, kind="mdsc", mdsc=mdsc))
