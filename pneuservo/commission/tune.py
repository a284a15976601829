"""Gain search for PID, DSC and MDSC by batch simulation, with the control core's claims as constraints.

The tuning set is the control core's acceptance families (pneuservo.paper.FIGURES: sines at
1-5 Hz, steps, ramps, the force disturbance, feedback noise, a K1 model error, a force
impulse), each on both plants and both kinds of feedback:
- the linear plant with the identified model, as it is (draw 0) and over ``draws - 1`` fixed
  Monte Carlo draws of its A, B, C, K1 (log-normal, ``spread``), for the cases that do not set
  a model error of their own;
- the nonlinear rig over the sensor-noise ``seeds``: stick-slip makes its settled error
  depend on where the piston sticks, so every metric is the mean over the seeds.

Each run gives the metrics the acceptance report and the claims read (pneuservo.metrics):
RMS and max error; for steps the overshoot, 2 % settling time and steady-state error; the RMS
effort and the valve switchings (chatter). The cost is their weighted mean log ratio to the
configured gains' on the same runs (w: WEIGHTS, f: FLOORS, below which a metric does not count):

    J = sum_r sum_m w_m log(max(m_r, f_m) / max(m_r,0, f_m)) / sum_r sum_m w_m

J = 0 for the configured gains and exp(J) is a geometric-mean ratio: a 0.02 mm error weighs as
much as a 20 mm one, as in the acceptance count. Hard constraints (keeps_claims): a candidate
that diverges, or breaks a pneuservo.paper claim on the mean over the seeds or on a seed where
the configured gains keep it, is rejected. The claims compare laws (PID/DSC, MDSC/DSC,
PID/MDSC), so the laws are tuned in the order ORDER, each against the others as tuned so far:
MDSC's gains only help its ratios, DSC's are checked against the tuned MDSC, PID's against both.

Every candidate meets the same draws and seeds (common random numbers). The search is a
(1, lambda) evolution strategy in log-gain space with elitism and a shrinking step (Beyer &
Schwefel, Natural Computing 1, 2002), started from the configured gains; a generation is one
pneuservo.batch run per plant, feedback and duration, spread over a process pool.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from pneuservo import batch, paper
from pneuservo.config.schema import Config
from pneuservo.model import Coefficients, lyapunov_conditions
from pneuservo.sim import Scenario, replace_path

ORDER = ("mdsc", "dsc", "pid")  # the claims' dependencies; see the module docstring
# pneuservo.metrics.Metrics' fields, and slew_excess = mean(max(0, |du/dt| - slew)) / slew: the
# regulator's slew limit, which the controller's output does not know about.
METRICS = ("rms_error", "max_error", "overshoot", "settling_time", "steady_state_error", "effort",
           "valve_switchings", "slew_excess")
WEIGHTS = np.array([1.0, 0.5, 0.25, 0.25, 0.25, 0.1, 0.1, 0.1])
# 1 um; 1 um; 0.5 % overshoot; 20 ms settling; 1 um; 0.1 bar RMS; one valve switching; 0.1 %.
FLOORS = np.array([1e-6, 1e-6, 5e-3, 0.02, 1e-6, 1e4, 1.0, 1e-3])
DIVERGED = 0.15  # m of max error

# name -> (low, high) of each searched gain; the others keep their configured values.
SPACES: dict[str, dict[str, tuple[float, float]]] = {
    "pid": {"kp": (1e5, 2e7), "ki": (0.0, 1e8), "kd": (1e3, 5e5), "kff_v": (0.0, 3e5)},
    "dsc": {"k1": (5.0, 500.0), "k2": (5.0, 500.0), "k3": (5.0, 500.0), "tau2": (0.002, 0.05), "tau3": (0.002, 0.05)},
    "mdsc": {"k1": (5.0, 500.0), "k2": (5.0, 500.0), "k3": (5.0, 200.0), "tau2": (0.002, 0.05), "tau3": (0.002, 0.05),
             "gamma_beta": (3e-7, 3e-3), "gamma_D": (20.0, 2e5), "eps": (0.1, 10.0)},
}

# Initial std of the log-gain mutation. MDSC's defaults sit on the claims' boundary (the 50 mm
# step's overshoot and settled error on the nonlinear plant): at 0.3, 3 in 4 candidates break one.
STEP = {"pid": 0.3, "dsc": 0.3, "mdsc": 0.12}


@dataclass(frozen=True)
class Trial:
    """One run of the tuning set: an acceptance case on a plant and feedback, a seed and a model draw."""

    figure: str
    case: paper.Case
    plant: str
    feedback: str
    seed: int = 0
    draw: int = 0  # index into the Monte Carlo factors; 0 is the model itself

    @property
    def key(self) -> tuple[str, str, str, str]:
        return self.figure, self.case.label, self.plant, self.feedback


@dataclass(frozen=True)
class Settings:
    seeds: tuple[int, ...] = (0, 1, 2)  # sensor-noise seeds of the nonlinear runs
    draws: int = 2  # linear-plant models per case: the model itself and draws - 1 Monte Carlo draws
    spread: float = 0.2  # relative std (log-normal) of A, B, C, K1 in the draws
    nonlinear: bool = True  # also score on the nonlinear plant
    generations: int = 6
    population: int = 6
    step: float | None = None  # initial std of the log-gain mutation; None: STEP[kind]
    seed: int = 0
    figures: tuple[paper.Figure, ...] = paper.FIGURES
    duration: float | None = None  # shorten every case to this (the quick search); None keeps theirs
    slew: float = 5e7  # Pa/s: a regulator's full 6 bar range in 12 ms


@dataclass
class Result:
    kind: str
    gains: object
    cost: float  # J against the configured gains
    history: list[float] = field(default_factory=list)
    evaluations: int = 0
    rejected: int = 0  # candidates that broke a claim or diverged
    broke: dict[str, int] = field(default_factory=dict)  # claim text -> candidates rejected for it
    robustness: dict[str, float] = field(default_factory=dict)

    def lyapunov(self):
        if self.kind not in ("dsc", "mdsc"):
            return None
        g = self.gains
        return lyapunov_conditions(self.kind, g.k1, g.k2, g.k3, g.tau2, g.tau3)


def mismatches(n: int, spread: float, seed: int) -> list[dict[str, float]]:
    """n fixed draws of plant/model factors: the first is the model itself."""
    f = np.exp(spread * np.random.default_rng(seed).standard_normal((n - 1, 4)))
    keys = ("A", "B", "C", "K1")
    return [dict.fromkeys(keys, 1.0)] + [dict(zip(keys, r)) for r in f.tolist()]


def trials(kind: str, s: Settings, linear_only: bool = False) -> list[Trial]:
    """The tuning set of ``kind``: every acceptance case of a figure it plays in (see the module docstring)."""
    out = []
    for fig in s.figures:
        if kind not in fig.controllers:
            continue
        for case in fig.cases:
            if s.duration is not None:
                case = dataclasses.replace(case, duration=min(case.duration, s.duration),
                                           eval_from=None if case.eval_from is None else
                                           min(case.eval_from, 0.5 * s.duration))
            for fb in paper.FEEDBACKS:
                draws = 1 if case.overrides else s.draws
                out += [Trial(fig.key, case, "linear", fb, 0, d) for d in range(draws)]
                if s.nonlinear and not linear_only:
                    out += [Trial(fig.key, case, "nonlinear", fb, seed) for seed in s.seeds]
    return out


def scenario(kind: str, t: Trial, factors: list[dict[str, float]]) -> Scenario:
    c = t.case
    draw = () if t.draw == 0 else tuple((f"simulator.linear.mismatch.{k}", v) for k, v in factors[t.draw].items())
    return Scenario(controller=kind, plant=t.plant, feedback=t.feedback, trajectory=c.trajectory,
                    disturbance=c.disturbance, noise=c.noise, duration=c.duration, seed=t.seed,
                    overrides=draw + c.overrides)


def _simulate(args: tuple) -> np.ndarray:
    """Metrics (P, len(group), len(METRICS)) of P gain sets on one batch-compatible group of trials."""
    cfg, kind, gains_list, group, factors, slew = args
    names = list(SPACES[kind])
    P, T = len(gains_list), len(group)
    params = {f"controller.{kind}.{n}": np.repeat([float(getattr(g, n)) for g in gains_list], T) for n in names}
    scen = [scenario(kind, t, factors) for t in group] * P
    try:
        res = batch.run(cfg, scen, params)
    except (ValueError, ArithmeticError):  # one candidate's arithmetic failed: find it, it diverged
        if P == 1:
            return np.full((1, T, len(METRICS)), np.nan)
        return np.concatenate([_simulate((cfg, kind, [g], group, factors, slew)) for g in gains_list])
    m = res.metrics(group[0].case.eval_from)
    du = np.abs(np.diff(res["u"], axis=0)) / cfg.loop.period
    excess = np.mean(np.maximum(0.0, du - slew), axis=0) / slew
    out = np.stack([np.asarray(getattr(m, n), float) for n in METRICS[:-1]] + [excess], axis=1)  # (P*T, M)
    return out.reshape(P, T, len(METRICS))


def simulate(cfg: Config, kind: str, gains_list: list, runs: list[Trial], s: Settings,
             pool: Executor | None = None, factors: list[dict[str, float]] | None = None) -> np.ndarray:
    """Metrics (P, len(runs), len(METRICS)) of every gain set on every trial, by batch runs."""
    factors = factors or mismatches(s.draws, s.spread, s.seed)
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, t in enumerate(runs):
        groups[(t.plant, t.feedback, t.case.duration, t.case.eval_from)].append(i)
    # Nonlinear groups first: they are the long ones, and the pool then fills in with the rest.
    order = sorted(groups, key=lambda g: (g[0] != "nonlinear", -g[2] * len(groups[g])))
    jobs = [(cfg, kind, list(gains_list), [runs[i] for i in groups[g]], factors, s.slew) for g in order]
    mapper = pool.map if pool is not None else map
    out = np.full((len(gains_list), len(runs), len(METRICS)), np.nan)
    for g, res in zip(order, mapper(_simulate, jobs)):
        out[:, groups[g], :] = res
    return out


def aggregate(runs: list[Trial], metrics: np.ndarray) -> tuple[list[tuple], np.ndarray]:
    """Mean over the seeds of each (key, draw): keys and (P, n_keys, M). Inf settling counts as the run's length."""
    index: dict[tuple, list[int]] = defaultdict(list)
    for i, t in enumerate(runs):
        index[(*t.key, t.draw)].append(i)
    keys = list(index)
    m = metrics.copy()
    settle = METRICS.index("settling_time")
    dur = np.array([t.case.duration for t in runs])
    m[:, :, settle] = np.where(np.isinf(m[:, :, settle]), dur, m[:, :, settle])
    return keys, np.stack([m[:, index[k], :].mean(axis=1) for k in keys], axis=1)


def diverged(metrics: np.ndarray) -> np.ndarray:
    """(P,) True where a gain set has a non-finite run or one more than DIVERGED off."""
    rms, mx = metrics[:, :, 0], metrics[:, :, 1]
    return ~np.all(np.isfinite(rms), axis=1) | np.any(~(mx <= DIVERGED), axis=1)


def cost(agg: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """J (P,) of aggregated metrics (P, K, M) against the reference's (K, M); NaN metrics (a step
    metric on a sine) do not count."""
    a, r = np.maximum(agg, FLOORS), np.maximum(ref[None], FLOORS)
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(a / r)
    w = np.where(np.isfinite(lr), WEIGHTS, 0.0)
    return np.sum(np.nan_to_num(lr, nan=0.0, posinf=0.0, neginf=0.0) * w, axis=(1, 2)) / np.sum(w, axis=(1, 2))


MEAN = -1  # the "seed" of paper.claims on the mean over the seeds


def _table(kind: str, runs: list[Trial], metrics: np.ndarray, seed: int) -> dict:
    """paper.claims' table entries of one law: the model itself on the linear plant, ``seed`` (or the
    mean over the seeds, MEAN) on the nonlinear."""
    rows: dict[tuple, list] = defaultdict(list)
    for t, m in zip(runs, metrics):
        if t.draw == 0 and (t.plant == "linear" or seed in (MEAN, t.seed)):
            rows[(t.figure, t.case.label, kind, t.plant, t.feedback)].append(m)
    return {k: dict(zip(METRICS, np.mean(v, axis=0).tolist())) for k, v in rows.items()}


def claims(tables: dict[str, tuple[list[Trial], np.ndarray]], seeds: tuple[int, ...]) -> dict[int, list]:
    """paper.claims per seed (and MEAN) from each law's (runs, metrics (len(runs), M)); [] where a case is missing."""
    out = {}
    for seed in (*seeds, MEAN):
        table = {}
        for kind, (runs, m) in tables.items():
            table.update(_table(kind, runs, m, seed))
        try:
            out[seed] = paper.claims(table)
        except (KeyError, TypeError, ZeroDivisionError):
            out[seed] = []
    return out


def broken(now: dict[int, list], configured: dict[int, list]) -> list[str]:
    """The claims ``now`` breaks: on the mean over the seeds (MEAN), or on a seed where the configured
    gains keep them. A claim the configured gains break on one seed is left to the mean there: the
    settled error of a stick-slip stop is chaotic in the gains, and "no worse on that seed" would
    reject candidates by chance."""
    out = set()
    for seed, cs in configured.items():
        if len(now.get(seed, [])) != len(cs):  # a case that did not run
            out.add(f"seed {seed}: claims not computed")
        for c0, c in zip(cs, now.get(seed, [])):
            if (seed == MEAN or c0.holds) and not (c.holds and math.isfinite(c.value)):
                out.add(c.text)
    return sorted(out)


def keeps_claims(now: dict[int, list], configured: dict[int, list]) -> bool:
    return not broken(now, configured)


def with_gains(cfg: Config, kind: str, gains) -> Config:
    return replace_path(cfg, f"controller.{kind}", gains)


def _valid(kind: str, gains, cfg: Config) -> bool:
    """Constraints the search must keep: taus of at least two periods; MDSC's (k3 + D_max/eps) dt < 1."""
    dt = cfg.loop.period
    if kind in ("dsc", "mdsc") and min(gains.tau2, gains.tau3) < 2 * dt:
        return False
    if kind == "mdsc" and (gains.k3 + gains.D_max / gains.eps) * dt >= 0.95:
        return False
    return True


def mutate(kind: str, gains, rng: np.random.Generator, step: float):
    """A log-normal move of about half the gains (at least one): moving all eight of MDSC's at once
    breaks a claim more often than not, near gains that already keep them."""
    values = {}
    space = SPACES[kind]
    moved = rng.random(len(space)) < 0.5
    moved[rng.integers(len(space))] = True
    for (name, (lo, hi)), m in zip(space.items(), moved):
        v = getattr(gains, name)
        if not m:
            continue
        if lo == 0.0 and v <= 0.0:
            v = hi * 1e-3  # let a zero gain come alive
        v = v * math.exp(step * rng.standard_normal())
        values[name] = min(hi, max(lo, v))
    return dataclasses.replace(gains, **values)


@dataclass
class Baseline:
    """What every law's search is measured against: the configured gains' runs, and the laws' current ones."""

    runs: dict[str, list[Trial]]
    configured: dict[str, np.ndarray]  # kind -> metrics (len(runs), M) with the configured gains
    current: dict[str, np.ndarray]  # kind -> metrics with the gains as tuned so far
    claims: dict[int, list]  # with the configured gains, per seed


def baseline(cfg: Config, s: Settings, pool: Executor | None = None) -> Baseline:
    runs = {k: trials(k, s) for k in SPACES}
    conf = {k: simulate(cfg, k, [cfg.controller.gains(k)], runs[k], s, pool)[0] for k in SPACES}
    return Baseline(runs, conf, dict(conf), claims({k: (runs[k], conf[k]) for k in SPACES}, s.seeds))


def search(cfg: Config, kind: str, s: Settings, pool: Executor | None = None, log=None,
           base: Baseline | None = None) -> Result:
    """Tune ``kind``'s gains on ``cfg`` (its axis model holds the identified coefficients); ``base.current``
    holds the other laws' metrics for the claims and is updated with the chosen gains' own."""
    base = base or baseline(cfg, s, pool)
    rng = np.random.default_rng([s.seed, list(SPACES).index(kind)])
    runs = base.runs[kind]
    ref = aggregate(runs, base.configured[kind][None])[1][0]
    best = cfg.controller.gains(kind)
    best_cost, best_m = 0.0, base.configured[kind]
    res = Result(kind, best, best_cost, [best_cost], 1)
    step = STEP[kind] if s.step is None else s.step
    for gen in range(s.generations):
        cands = []
        while len(cands) < s.population:
            c = mutate(kind, best, rng, step)
            if _valid(kind, c, cfg):
                cands.append(c)
        m = simulate(cfg, kind, cands, runs, s, pool)
        J = cost(aggregate(runs, m)[1], ref)
        bad = diverged(m)
        for i in range(len(cands)):
            if not bad[i]:
                tables = {k: (base.runs[k], base.current[k]) for k in SPACES if k != kind}
                tables[kind] = (runs, m[i])
                why = broken(claims(tables, s.seeds), base.claims)
                bad[i] = bool(why)
                for text in why:
                    res.broke[text] = res.broke.get(text, 0) + 1
        J = np.where(bad, np.inf, J)
        res.evaluations += len(cands)
        res.rejected += int(bad.sum())
        i = int(np.argmin(J))
        if J[i] < best_cost:
            best, best_cost, best_m = cands[i], float(J[i]), m[i]
        else:
            step *= 0.6
        res.history.append(best_cost)
        if log:
            log(f"  {kind} generation {gen + 1}/{s.generations}: J = {best_cost:+.4f} (x{math.exp(best_cost):.3f} "
                f"of the configured gains' metrics), {int(bad.sum())}/{len(cands)} rejected, step {step:.3f}")
    res.gains, res.cost = best, best_cost
    base.current[kind] = best_m
    return res


def robustness(cfg: Config, kind: str, gains, s: Settings, n: int = 12, pool: Executor | None = None) -> dict:
    """Fresh Monte Carlo draws (another seed) of the linear plant: J of ``gains`` against the
    configured gains on each draw (the linear tuning cases), and the draws where either diverged."""
    fresh = dataclasses.replace(s, draws=n + 1)
    runs = [t for t in trials(kind, fresh, linear_only=True) if t.draw > 0]
    m = simulate(cfg, kind, [cfg.controller.gains(kind), gains], runs, fresh, pool,
                 mismatches(n + 1, s.spread, s.seed + 7919))
    agg = aggregate(runs, m)[1]  # one run per key on the linear plant: the runs' own order
    draws = [[i for i, t in enumerate(runs) if t.draw == d] for d in range(1, n + 1)]
    J = np.array([cost(agg[1:, c], agg[0, c])[0] for c in draws])
    return {"draws": n, "spread": s.spread, "mean": float(J.mean()), "worst": float(J.max()),
            "better": int(np.sum(J < 0)), "diverged": int(sum(diverged(m[1:, c])[0] for c in draws)),
            "diverged_configured": int(sum(diverged(m[:1, c])[0] for c in draws))}


def controller_section(cfg: Config, results: dict[str, Result], kind: str | None = None) -> dict:
    """The ``controller`` section (plain data) with the tuned gains; limits and other laws as configured."""
    from pneuservo.config.typed import to_dict

    ctrl = cfg.controller
    for k, r in results.items():
        ctrl = dataclasses.replace(ctrl, **{k: r.gains})
    if kind:
        ctrl = dataclasses.replace(ctrl, kind=kind)
    return to_dict(ctrl)


def model_config(cfg: Config, coeffs: Coefficients) -> Config:
    """cfg with its axis model's coefficients replaced by ``coeffs`` (e.g. the identified ones)."""
    return replace_path(cfg, "axis.coefficients", coeffs)
