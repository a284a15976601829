"""The mismatch bench: every nonlinear-plant claim on rigs that differ from the axis model.

Each scenario changes the simulated truth (``simulator.nonlinear``, ``simulator.sensor``) and
leaves the axis model, and so the controller and the estimator, as configured: the controller
does not know. Every scenario runs the cases of the paper's Fig. 10 (the 50 mm step and the
1 Hz, 50 mm sine, paper.py) with MDSC and PID on estimated states over the noise seeds, on the
batch engine (one batch per case and law, one column per scenario and seed). The position-only
(Kalman) estimator is run on the nominal plant beside them.

"No fault" replays the daemon's own supervisor (pneuservo.daemon.supervisor) on every cycle
of a run: the readings, the estimates, the reference and u as the drive would hand them over.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np

from hal.devices import PositionSensor, PressureSensor
from hal.rig import Sample
from pneuservo import batch, paper
from pneuservo.batch.metrics import compute
from pneuservo.config.schema import Config
from pneuservo.daemon.supervisor import Supervisor
from pneuservo.sim import Scenario

SEEDS = paper.SEEDS
# The at-rest window: MDSC's step run goes on to REST_TO, and its valve switchings are counted over
# the 3 s from REST_FROM, when `pneuservo paper`'s rest case starts counting too (the step at 0.1 s
# has settled: 2 % within 0.1 s, and the last 0.1 mm of stick-slip hunting ends by 1.05 s on every
# scenario that settles), so that one switching reads 0.33 a second, not 2 as over the former 0.5 s.
# The step's own metrics stay those of its 1.5 s (paper.py's case), on the same samples.
REST_FROM, REST_TO = 1.5, 4.5  # s
# The sustained sine: MDSC's sine run goes on to SUSTAIN_TO and its valve switchings are counted
# from SUSTAIN_FROM too. The 2nd second alone hid a drift: D^, pumped by the reversals, took
# 15 s to bring the valve from 2 to 100 switchings a second (docs/control.md 4.6).
SUSTAIN_FROM, SUSTAIN_TO = 10.0, 20.0  # s
RECORD = ("x_ref", "x", "x_true", "u", "x1_fb", "x2_fb", "x3_fb", "p1", "p2", "valve")


@dataclass(frozen=True)
class Mismatch:
    """One named scenario: the truth's config paths and values, computed from the nominal config."""

    key: str
    label: str
    truth: Callable[[Config], dict[str, object]]


def _scale(*paths: str, factor: float) -> Callable[[Config], dict[str, object]]:
    def truth(cfg: Config) -> dict[str, object]:
        out = {}
        for path in paths:
            node = cfg
            for part in path.split("."):
                node = getattr(node, part)
            out[path] = factor * node
        return out
    return truth


def _supply(factor: float) -> Callable[[Config], dict[str, object]]:
    def truth(cfg: Config) -> dict[str, object]:  # the gauge supply scaled (the shop-line figure)
        nl = cfg.simulator.nonlinear
        return {"simulator.nonlinear.p_supply": nl.p_atm + factor * (nl.p_supply - nl.p_atm)}
    return truth


def _all(*truths: Callable[[Config], dict[str, object]]) -> Callable[[Config], dict[str, object]]:
    return lambda cfg: {path: value for truth in truths for path, value in truth(cfg).items()}


NL = "simulator.nonlinear"
NOISE_10UM = {"simulator.sensor.noise": 10e-6, "simulator.sensor.resolution": 1e-6}  # position_noise's truth
SCENARIOS = (
    Mismatch("nominal", "nominal (the truth is the model)", lambda cfg: {}),
    Mismatch("mass_x0.5", "moving mass x0.5", _scale(f"{NL}.cylinder.mass", factor=0.5)),
    Mismatch("mass_x2", "moving mass x2", _scale(f"{NL}.cylinder.mass", factor=2.0)),
    Mismatch("friction_x0.5", "Coulomb and breakaway friction x0.5",
             _scale(f"{NL}.coulomb", f"{NL}.breakaway", factor=0.5)),
    Mismatch("friction_x2", "Coulomb and breakaway friction x2", _scale(f"{NL}.coulomb", f"{NL}.breakaway", factor=2.0)),
    Mismatch("Kv_x0.5", "viscous K_v x0.5", _scale(f"{NL}.K_v", factor=0.5)),
    Mismatch("Kv_x2", "viscous K_v x2", _scale(f"{NL}.K_v", factor=2.0)),
    Mismatch("supply_-20%", "supply pressure -20 % (gauge: 6 -> 4.8 bar)", _supply(0.8)),
    Mismatch("regulator_60ms", "regulator lag 30 -> 60 ms", lambda cfg: {f"{NL}.regulator_tau": 0.060}),
    Mismatch("dead_volumes_x2", "dead volumes x2",
             _scale(f"{NL}.cylinder.dead_volume_1", f"{NL}.cylinder.dead_volume_2", factor=2.0)),
    Mismatch("position_noise", "position noise 10 um RMS, 1 um resolution",
             lambda cfg: dict(NOISE_10UM)),
    Mismatch("pressure_sensor", "pressure sensors: offset 0.05 bar, gain +3 %",
             lambda cfg: {"simulator.sensor.pressure_offset": 5000.0, "simulator.sensor.pressure_gain": 1.03}),
    # A rig off in several ways at once, each by less than its own scenario (chosen before it was
    # run, not tuned to pass): a real axis is never off in one parameter only.
    Mismatch("combined", "several at once: mass x1.5, friction x1.5, regulator 45 ms, supply -10 %, 10 um noise",
             _all(_scale(f"{NL}.cylinder.mass", factor=1.5), _scale(f"{NL}.coulomb", f"{NL}.breakaway", factor=1.5),
                  lambda cfg: {f"{NL}.regulator_tau": 0.045}, _supply(0.9), lambda cfg: dict(NOISE_10UM))),
)
KALMAN = "nominal_kalman"  # the nominal plant with the position-only estimator


def scenario(key: str) -> Mismatch:
    for m in SCENARIOS:
        if m.key == key:
            return m
    raise KeyError(key)


def cases() -> tuple[paper.Case, paper.Case]:
    fig = next(f for f in paper.FIGURES if f.key == "fig10")
    step, sine = fig.cases
    return step, sine


@dataclass
class Result:
    """Per-seed figures of one (scenario, case, controller); arrays over the seeds."""

    metrics: dict[str, np.ndarray]
    faults: list[list[str]]  # per seed: the fault codes the supervisor raised (names)
    trace: dict[str, np.ndarray]  # seed 0's t, x_ref, x_true (for the plots, decimated)


def _faults(cfg: Config, t: np.ndarray, data: dict[str, np.ndarray], i: int, x0: float) -> list[str]:
    """The daemon's supervisor replayed on column i: the distinct fault codes it raises."""
    sup = Supervisor(cfg.safety, cfg.loop.period, cfg.controller.limits)
    pos, prs = PositionSensor(cfg.rig.position), PressureSensor(cfg.rig.pressure)
    s = Sample(fresh=True, age=0.0)
    v_ref = np.gradient(data["x_ref"][:, i], cfg.loop.period)
    # Python floats, column by column: indexing numpy scalars cost as much as the checks themselves
    cols = [t] + [data[k][:, i] + x0 for k in ("x", "x_ref", "x1_fb")] + [data[k][:, i] for k in
                                                                       ("p1", "p2", "x2_fb", "x3_fb", "u")]
    seen: list[str] = []
    for tk, x, x_ref, x1, p1, p2, x2, x3, u, vr in zip(*(c.tolist() for c in cols), v_ref.tolist()):
        s.x, s.p1, s.p2 = x, p1, p2
        s.valid = pos.in_range(x) and prs.in_range(p1) and prs.in_range(p2)
        rec = sup.check(tk, s, x_ref, x1, x2, x3, u, 0, True, math.nan, 0, vr)
        if rec is not None and rec.code.name not in seen:
            seen.append(rec.code.name)
    return seen


def run_case(cfg: Config, mismatches: Sequence[Mismatch], case: paper.Case, controller: str,
             seeds: Sequence[int], estimator: str = "auto", feedback: str = "estimated",
             sustain: bool = False) -> dict[str, Result]:
    """One batch: every (scenario, seed) column of ``case`` with ``controller``; ``feedback``
    "ideal" feeds the true states instead (benchmarks/mismatch_bounds.py: law or estimator?).
    MDSC's step runs on to REST_TO for the valve's count at rest; with ``sustain`` its sine runs on to
    SUSTAIN_TO for the sustained count (NaN without it: the bench's claims need it, a tuning search
    does not pay for it).
    """
    scen, params = [], {}
    rows = [(m, seed) for m in mismatches for seed in seeds]
    truths = [m.truth(cfg) for m, _ in rows]
    for path in sorted({p for t in truths for p in t}):
        nominal = cfg
        for part in path.split("."):
            nominal = getattr(nominal, part)
        params[path] = [t.get(path, nominal) for t in truths]
    rest = controller == "mdsc" and case.trajectory.startswith("step")
    sustain = sustain and controller == "mdsc" and not rest
    duration = max(case.duration, REST_TO if rest else SUSTAIN_TO if sustain else 0.0)
    for _, seed in rows:
        scen.append(Scenario(controller=controller, plant="nonlinear", feedback=feedback,
                             trajectory=case.trajectory, duration=duration, seed=seed,
                             overrides=(("estimator.kind", estimator),)))
    res = batch.run(cfg, scen, params, record=RECORD)
    hyst = np.array([c.rig.valve.follow_band for c in res.configs])
    t = res.t
    n = int(round(case.duration / cfg.loop.period)) + 1  # the case's own samples (noise drawn alike)
    # switchings_per_s stays metrics.compute's: inside the evaluation window (the sine's 2nd
    # second), as `pneuservo paper` counts it, past the start-up transient
    m = compute(t[:n], *(res.data[k][:n] for k in ("x_ref", "x_true", "u")), case.eval_from, hyst).as_dict()
    for name, on, t0, t1 in (("rest_switchings_per_s", rest, REST_FROM, REST_TO),
                             ("sustained_switchings_per_s", sustain, SUSTAIN_FROM, SUSTAIN_TO)):
        valve = res.data["valve"][t >= t0 - 1e-12]
        m[name] = np.count_nonzero(np.diff(valve, axis=0), axis=0) / (t1 - t0) if on else np.full(len(rows), np.nan)
    out: dict[str, Result] = {}
    x0 = 0.5 * cfg.simulator.nonlinear.cylinder.stroke  # the nonlinear plant starts at mid stroke
    for j, mm in enumerate(mismatches):
        cols = [i for i, (m_, _) in enumerate(rows) if m_ is mm]
        i0 = cols[0]
        out[mm.key] = Result(
            {k: np.asarray(v, float)[cols] for k, v in m.items()},
            [_faults(res.configs[i], t, res.data, i, x0) for i in cols],  # the whole run, rest included
            {"t": t[:n:5], "x_ref": res.data["x_ref"][:n:5, i0], "x_true": res.data["x_true"][:n:5, i0]})
    return out


def _job(args: tuple) -> tuple[tuple, dict[str, Result]]:
    cfg, keys, case, ctrl, seeds, estimator = args
    return (case.label, ctrl, estimator), run_case(cfg, [scenario(k) for k in keys], case, ctrl, seeds, estimator,
                                                   sustain=True)


def run_all(cfg: Config, keys: Sequence[str] = tuple(m.key for m in SCENARIOS), seeds: Sequence[int] = SEEDS,
            kalman: bool = True, pool: Executor | None = None) -> dict[tuple[str, str, str], Result]:
    """Results keyed (scenario key, case label, controller); KALMAN is MDSC with position-only
    estimates on the nominal plant. One batch per case and law, run on ``pool`` if given."""
    todo = [(cfg, tuple(keys), case, ctrl, tuple(seeds), "auto") for case in cases() for ctrl in ("mdsc", "pid")]
    if kalman:
        todo += [(cfg, ("nominal",), case, "mdsc", tuple(seeds), "kalman") for case in cases()]
    done = pool.map(_job, todo) if pool is not None else map(_job, todo)
    out: dict[tuple[str, str, str], Result] = {}
    for (label, ctrl, estimator), results in done:
        for key, r in results.items():
            out[(KALMAN if estimator == "kalman" else key, label, ctrl)] = r
    return out


@dataclass(frozen=True)
class Claim:
    """A floor over the seeds: ``agg`` (worst or median) of the per-seed values against the bound."""

    scenario: str
    text: str
    values: tuple[float, ...]
    bound: float
    unit: str
    agg: str = "worst"
    at_least: bool = False

    @property
    def median(self) -> float:
        return float(np.median(self.values))

    @property
    def worst(self) -> float:
        v = np.asarray(self.values)
        return float(np.min(v) if self.at_least else np.max(v))

    @property
    def value(self) -> float:
        return self.worst if self.agg == "worst" else self.median

    @property
    def holds(self) -> bool:
        v = self.value
        return bool(v >= self.bound if self.at_least else v <= self.bound)


def _vals(a: np.ndarray, scale: float = 1.0) -> tuple[float, ...]:
    """Per-seed values; a step that never settled (NaN) counts as infinitely bad."""
    return tuple(float(x) * scale if math.isfinite(x) else math.inf for x in np.asarray(a, float))


def claims(results: dict[tuple[str, str, str], Result]) -> list[Claim]:
    """The paper's nonlinear-plant claims and issue 10's floors, per scenario present in results."""
    step, sine = (c.label for c in cases())
    out: list[Claim] = []
    keys = list(dict.fromkeys(k[0] for k in results))
    for key in keys:
        s, n = results.get((key, step, "mdsc")), results.get((key, sine, "mdsc"))
        if s is None or n is None:
            continue
        sm, nm = s.metrics, n.metrics
        who = "position-only (Kalman)" if key == KALMAN else "MDSC, estimated"
        out += [
            Claim(key, f"{who}, 50 mm step: overshoot [%]", _vals(sm["overshoot"], 100), 5.0, "%"),
            Claim(key, f"{who}, 50 mm step: overshoot [%] (the paper's claim)", _vals(sm["overshoot"], 100), 2.0, "%"),
            Claim(key, f"{who}, 50 mm step: 2 % settling time [s]", _vals(sm["settling_time"]), 0.5, "s"),
            Claim(key, f"{who}, 50 mm step: steady-state error [mm]", _vals(sm["steady_state_error"], 1e3), 0.1, "mm"),
            Claim(key, f"{who}, 1 Hz 50 mm sine: RMS error [mm]", _vals(nm["rms_error"], 1e3), 1.0, "mm"),
            Claim(key, f"{who}: runs with a supervisor fault", tuple(float(bool(a or b)) for a, b in
                                                                   zip(s.faults, n.faults)), 0.0, "runs"),
        ]
        if key == "nominal":
            out += [
                Claim(key, f"{who}, 50 mm step: steady-state error [mm], median", _vals(sm["steady_state_error"], 1e3),
                      0.05, "mm", agg="median"),
                Claim(key, f"{who}, 1 Hz 50 mm sine: RMS error [mm] (nominal floor)", _vals(nm["rms_error"], 1e3),
                      0.3, "mm"),
            ]
        if key != KALMAN:
            out += [
                Claim(key, f"{who}, at rest after the step: valve switchings per second",
                      _vals(sm["rest_switchings_per_s"]), 1.0, "1/s"),
                Claim(key, f"{who}, 1 Hz 50 mm sine: valve switchings per second (2nd second)",
                      _vals(nm["switchings_per_s"]), 10.0, "1/s"),
                Claim(key, f"{who}, 1 Hz 50 mm sine: valve switchings per second ({SUSTAIN_FROM:g}-{SUSTAIN_TO:g} s)",
                      _vals(nm["sustained_switchings_per_s"]), 10.0, "1/s"),
            ]
        ps, pn = results.get((key, step, "pid")), results.get((key, sine, "pid"))
        if ps is not None and pn is not None:
            out += [
                Claim(key, "50 mm step: PID / MDSC steady-state error",
                      _vals(ps.metrics["steady_state_error"] / sm["steady_state_error"]), 1.0, "", at_least=True),
                Claim(key, "1 Hz sine: PID / MDSC RMS error",
                      _vals(pn.metrics["rms_error"] / nm["rms_error"]), 1.0, "", at_least=True),
            ]
    return out
