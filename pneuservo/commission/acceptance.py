"""Tuned against default gains on the control core's acceptance scenarios, and its summary.

What `pneuservo tune --acceptance` reports: every acceptance run (pneuservo.paper.jobs) with
both gain sets, by batch runs, and the paper's claims on each sensor-noise seed.
"""

from __future__ import annotations

import math
from concurrent.futures import Executor

import numpy as np

from pneuservo import paper
from pneuservo.commission.tune import SPACES, Settings, claims, simulate, trials
from pneuservo.config.schema import Config


def acceptance(default: Config, tuned: Config, pool: Executor | None = None,
               seeds: tuple[int, ...] = paper.SEEDS, figures: tuple[paper.Figure, ...] = paper.FIGURES) -> dict:
    """The control core's acceptance scenarios (paper.jobs, seed 0) with default and tuned gains, by batch
    runs (which tests/test_batch.py ties to sim.run), and the claims over the sensor-noise ``seeds``.

    Returns {"rows": [(figure, case, controller, plant, feedback, default_rms, tuned_rms)],
    "claims": {"default": [...], "tuned": [...]} (paper.Claim lists, seed 0),
    "seeds": {"default": {seed: [...]}, "tuned": {...}} (every seed, the linear runs being seed 0's)};
    the claims are [] when ``figures`` lacks a case they read.
    """
    s = Settings(seeds=tuple(dict.fromkeys((0, *seeds))), draws=1, figures=figures)  # the model itself
    runs = {k: trials(k, s) for k in SPACES}
    tables = {name: {k: (runs[k], simulate(cfg, k, [cfg.controller.gains(k)], runs[k], s, pool)[0]) for k in SPACES}
              for name, cfg in (("default", default), ("tuned", tuned))}
    rows = []
    for j in paper.jobs(figures):
        k = j.scenario.controller
        if k not in SPACES:
            continue
        key = (j.figure, j.case.label, j.scenario.plant, j.scenario.feedback)
        i = next(i for i, t in enumerate(runs[k]) if t.key == key and t.seed == 0)
        rows.append((j.figure, j.case.label, k, key[2], key[3], tables["default"][k][1][i, 0],
                     tables["tuned"][k][1][i, 0]))
    per_seed = {name: claims(t, s.seeds) for name, t in tables.items()}
    return {"rows": rows, "claims": {name: c[0] for name, c in per_seed.items()}, "seeds": per_seed}


def summarise(rows: list[tuple]) -> list[tuple[str, int, int, float]]:
    """Per controller: (kind, runs, runs where tuned RMS < default RMS, geometric mean of tuned/default).

    A run whose tuned error is not finite counts as lost; the mean is over the runs finite in both.
    """
    out = []
    for kind in SPACES:
        pairs = [(a, b) for (*k, a, b) in rows if k[2] == kind]
        if not pairs:
            continue
        wins = sum(1 for a, b in pairs if math.isfinite(b) and (not math.isfinite(a) or b < a))
        ratios = np.array([b / a for a, b in pairs if math.isfinite(a) and math.isfinite(b) and a > 0])
        gm = float(np.exp(np.mean(np.log(np.maximum(ratios, 1e-12))))) if ratios.size else math.nan
        out.append((kind, len(pairs), wins, gm))
    return out
