"""Gain search for PID, DSC and MDSC by batch simulation, with Monte Carlo robustness.

Each candidate runs a set of scenarios (a step, a sine, a step under the paper's force
disturbance) on two kinds of plant: the linear plant with the identified model, drawn over
a Monte Carlo spread of that model's coefficients, and the nonlinear rig. Each run gives
two terms:

    c_run  = rms(e) / e_ref + w_u rms(u) / u_ref + w_slew slew_excess     (the whole run)
    c_tail = rms(e) over the second half / e_ref                          (tracking, steady state)

with e_ref = 1 mm, u_ref = 1 bar, so w_u reads "1 bar RMS of effort is worth w_u mm of
error". The output saturation is the controller's own (controller.limits); the regulator's
slew limit enters as slew_excess = mean(max(0, |du/dt| - slew)) / slew. A run that diverges
(non-finite, or more than 15 cm off) scores BAD. The cost is the mean log ratio of every
term to the configured gains' own:

    J = mean_i log(c_i / c_i,configured)      (J = 0 for the configured gains; < 0 is better)

so a scenario where the error is 0.02 mm weighs as much as one at 20 mm (a sum of raw RMS
would tune the slow step of the nonlinear plant and ignore precise tracking), and exp(J)
is the geometric mean ratio that the acceptance summary reports.

The Monte Carlo draws are fixed (common random numbers): every candidate meets the same
plants, so differences between candidates are differences of gains, not of draws. The
search is a (1, lambda) evolution strategy in log-gain space with elitism and a step that
shrinks when a generation does not improve (Beyer & Schwefel, "Evolution strategies: a
comprehensive introduction", Natural Computing 1, 2002), started from the configured gains;
each generation is one batch for a ProcessPoolExecutor. Robustness is then checked on fresh
draws (another seed), against the configured gains on the same draws.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from pneuservo import paper, sim
from pneuservo.config.schema import Config
from pneuservo.model import Coefficients, lyapunov_conditions

BAD = 1e3
E_REF = 1e-3  # m
U_REF = 1e5  # Pa

# name -> (low, high) of each searched gain; the others keep their configured values.
SPACES: dict[str, dict[str, tuple[float, float]]] = {
    "pid": {"kp": (1e5, 2e7), "ki": (0.0, 1e8), "kd": (1e3, 5e5), "kff_v": (0.0, 3e5)},
    "dsc": {"k1": (5.0, 500.0), "k2": (5.0, 500.0), "k3": (5.0, 500.0), "tau2": (0.002, 0.05), "tau3": (0.002, 0.05)},
    "mdsc": {"k1": (5.0, 500.0), "k2": (5.0, 500.0), "k3": (5.0, 200.0), "tau2": (0.002, 0.05), "tau3": (0.002, 0.05),
             "gamma_beta": (3e-7, 3e-3), "gamma_D": (20.0, 2e5), "eps": (0.1, 10.0)},
}


@dataclass(frozen=True)
class TuneScenario:
    label: str
    trajectory: str
    duration: float
    disturbance: str | None = None


SCENARIOS = (
    TuneScenario("step 5 cm", "step:height=0.05,time=0", 1.0),
    TuneScenario("sine 8 cm 3 Hz", "sine:amplitude=0.08,frequency=3", 1.0),
    TuneScenario("step 5 cm + Fw", "step:height=0.05,time=0", 1.0, paper.FW_PAPER),
)


@dataclass(frozen=True)
class Settings:
    w_u: float = 0.05  # weight of 1 bar RMS effort against 1 mm RMS error
    w_slew: float = 1.0
    slew: float = 5e7  # Pa/s: a regulator's full 6 bar range in 12 ms
    spread: float = 0.2  # relative std (log-normal) of A, B, C, K1 in the Monte Carlo draws
    draws: int = 3  # Monte Carlo draws of the linear plant per candidate
    nonlinear: bool = True  # also score on the nonlinear plant
    generations: int = 8
    population: int = 8
    step: float = 0.4  # initial std of the log-gain mutation
    seed: int = 0
    scenarios: tuple[TuneScenario, ...] = SCENARIOS


@dataclass
class Result:
    kind: str
    gains: object
    cost: float  # J against the configured gains
    history: list[float] = field(default_factory=list)
    evaluations: int = 0
    robustness: dict[str, float] = field(default_factory=dict)

    def lyapunov(self):
        if self.kind not in ("dsc", "mdsc"):
            return None
        g = self.gains
        return lyapunov_conditions(self.kind, g.k1, g.k2, g.k3, g.tau2, g.tau3)


def mismatches(n: int, spread: float, seed: int) -> list[dict[str, float]]:
    """n fixed draws of plant/model factors: the first is the model itself."""
    rng = np.random.default_rng(seed)
    out = [dict(A=1.0, B=1.0, C=1.0, K1=1.0)]
    for _ in range(n - 1):
        f = np.exp(spread * rng.standard_normal(4))
        out.append(dict(A=float(f[0]), B=float(f[1]), C=float(f[2]), K1=float(f[3])))
    return out


def with_gains(cfg: Config, kind: str, gains) -> Config:
    return sim.replace_path(cfg, f"controller.{kind}", gains)


def score(run: sim.Run, cfg: Config, s: Settings) -> tuple[float, float]:
    """(c_run, c_tail) of one run; see the module docstring."""
    d = run.data
    e, u = d["x_ref"] - d["x_true"], d["u"]
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(u))) or np.max(np.abs(e)) > 0.15:
        return BAD, BAD
    rms = float(np.sqrt(np.mean(e**2)))
    tail = float(np.sqrt(np.mean(e[e.size // 2:] ** 2)))
    effort = float(np.sqrt(np.mean(u**2)))
    du = np.abs(np.diff(u)) / cfg.loop.period
    slew = float(np.mean(np.maximum(0.0, du - s.slew))) / s.slew
    return min(BAD, rms / E_REF + s.w_u * effort / U_REF + s.w_slew * slew), min(BAD, tail / E_REF)


def plants(cfg: Config, s: Settings) -> list[tuple[str, tuple]]:
    """(plant, overrides) pairs every candidate is scored on."""
    if s.draws == 0:  # the cfg's own mismatch (robustness draws carry theirs)
        return [("linear", ())] + ([("nonlinear", ())] if s.nonlinear else [])
    out = []
    for m in mismatches(s.draws, s.spread, s.seed):
        out.append(("linear", tuple((f"simulator.linear.mismatch.{k}", v) for k, v in m.items())))
    if s.nonlinear:
        out.append(("nonlinear", ()))
    return out


def evaluate(args: tuple) -> np.ndarray:
    """The terms (c_run, c_tail per run) of one (cfg, kind, gains, settings). Picklable for a pool."""
    cfg, kind, gains, s = args
    cfg = with_gains(cfg, kind, gains)
    terms = []
    for plant, overrides in plants(cfg, s):
        for sc in s.scenarios:
            scen = sim.Scenario(controller=kind, plant=plant, feedback="estimated", trajectory=sc.trajectory,
                                disturbance=sc.disturbance, duration=sc.duration, overrides=overrides)
            try:
                terms += score(sim.run(cfg, scen), cfg, s)
            except (ValueError, ArithmeticError):
                terms += (BAD, BAD)
    return np.array(terms)


def cost(terms: np.ndarray, ref: np.ndarray, floor: float = 0.01) -> float:
    """J = mean log(c / c_configured). Terms are floored at 0.01 (10 um, the position sensor's
    resolution): below it an error is not measurable, and without the floor a steady-state
    error going from 30 to 0.1 um would outweigh a sine tracking error that doubles."""
    return float(np.mean(np.log(np.maximum(terms, floor) / np.maximum(ref, floor))))


def _valid(kind: str, gains, cfg: Config) -> bool:
    """Constraints the search must keep: taus of at least two periods; MDSC's (k3 + D_max/eps) dt < 1."""
    dt = cfg.loop.period
    if kind in ("dsc", "mdsc") and min(gains.tau2, gains.tau3) < 2 * dt:
        return False
    if kind == "mdsc" and (gains.k3 + gains.D_max / gains.eps) * dt >= 0.95:
        return False
    return True


def mutate(kind: str, gains, rng: np.random.Generator, step: float):
    values = {}
    for name, (lo, hi) in SPACES[kind].items():
        v = getattr(gains, name)
        if lo == 0.0 and v <= 0.0:
            v = hi * 1e-3  # let a zero gain come alive
        v = v * math.exp(step * rng.standard_normal())
        values[name] = min(hi, max(lo, v))
    return dataclasses.replace(gains, **values)


def search(cfg: Config, kind: str, s: Settings, pool: Executor | None = None, log=None) -> Result:
    """Tune ``kind``'s gains on ``cfg`` (its plant_model is the identified model)."""
    rng = np.random.default_rng([s.seed, list(SPACES).index(kind)])
    mapper = pool.map if pool is not None else map
    best = cfg.controller.gains(kind)
    ref = evaluate((cfg, kind, best, s))
    best_cost = 0.0
    res = Result(kind, best, best_cost, [best_cost], 1)
    step = s.step
    for gen in range(s.generations):
        cands = []
        while len(cands) < s.population:
            c = mutate(kind, best, rng, step)
            if _valid(kind, c, cfg):
                cands.append(c)
        costs = [cost(t, ref) for t in mapper(evaluate, [(cfg, kind, c, s) for c in cands])]
        res.evaluations += len(cands)
        i = int(np.argmin(costs))
        if costs[i] < best_cost:
            best, best_cost = cands[i], costs[i]
        else:
            step *= 0.6
        res.history.append(best_cost)
        if log:
            log(f"  {kind} generation {gen + 1}/{s.generations}: J = {best_cost:+.4f} "
                f"(x{math.exp(best_cost):.3f} of the configured gains' terms), step {step:.3f}")
    res.gains, res.cost = best, best_cost
    return res


def robustness(cfg: Config, kind: str, gains, s: Settings, n: int = 12, pool: Executor | None = None) -> dict:
    """Fresh Monte Carlo draws (another seed) of the linear plant: J of ``gains`` against the
    configured gains on each draw, and the draws where either diverged."""
    mapper = pool.map if pool is not None else map
    fresh = dataclasses.replace(s, draws=0, nonlinear=False)
    cfgs = []
    for m in mismatches(n + 1, s.spread, s.seed + 7919)[1:]:
        c = cfg
        for k, v in m.items():
            c = sim.replace_path(c, f"simulator.linear.mismatch.{k}", v)
        cfgs.append(c)
    configured = cfg.controller.gains(kind)
    both = list(mapper(evaluate, [(c, kind, g, fresh) for c in cfgs for g in (configured, gains)]))
    J = np.array([cost(both[2 * i + 1], both[2 * i]) for i in range(n)])
    return {"draws": n, "spread": s.spread, "mean": float(J.mean()), "worst": float(J.max()),
            "better": int(np.sum(J < 0)),
            "diverged": int(sum(np.any(t >= BAD) for t in both[1::2])),
            "diverged_configured": int(sum(np.any(t >= BAD) for t in both[0::2]))}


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
    """cfg with its controller model replaced by ``coeffs`` (e.g. the identified one)."""
    return sim.replace_path(cfg, "plant_model", dataclasses.replace(cfg.plant_model, coefficients=coeffs,
                                                                    physical=None))


def _acceptance_run(args: tuple) -> dict:
    from pneuservo import metrics

    cfg, job = args
    d = sim.run(cfg, job.scenario).data
    return metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"], job.case.eval_from,
                           cfg.rig.valve.hysteresis).as_dict()


def acceptance(default: Config, tuned: Config, pool: Executor | None = None) -> dict:
    """The control core's acceptance scenarios (paper.jobs) with default and tuned gains.

    Returns {"rows": [(figure, case, controller, plant, feedback, default_rms, tuned_rms)],
    "claims": {"default": [...], "tuned": [...]}} (claims as paper.Claim lists).
    """
    mapper = pool.map if pool is not None else map
    jobs = [j for j in paper.jobs() if j.scenario.controller in SPACES]
    out = {}
    for name, cfg in (("default", default), ("tuned", tuned)):
        out[name] = list(mapper(_acceptance_run, [(cfg, j) for j in jobs]))
    rows = []
    tables = {"default": {}, "tuned": {}}
    for j, a, b in zip(jobs, out["default"], out["tuned"]):
        s = j.scenario
        key = (j.figure, j.case.label, s.controller, s.plant, s.feedback)
        tables["default"][key], tables["tuned"][key] = a, b
        rows.append((*key, a["rms_error"], b["rms_error"]))
    claims = {}
    for name, table in tables.items():
        try:
            claims[name] = paper.claims(table)
        except (KeyError, TypeError, ZeroDivisionError):
            claims[name] = []
    return {"rows": rows, "claims": claims}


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
