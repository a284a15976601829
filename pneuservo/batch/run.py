"""N closed loops stepped together: the engine of tuning sweeps and Monte Carlo runs.

``run(cfg, scenarios, params)`` plays N columns at once. Column i is exactly the scalar run
``pneuservo.sim.run(replace_path(cfg, path, params[path][i]) for every path, scenarios[i])``:
the same order of plant, sensors, estimator and controller per cycle, the same seeds. Every
column shares the duration, the loop period, the plant fidelity, the feedback and the
controller kind (and the substeps of the plant); their parameters, trajectories,
disturbances, noise and seeds may all differ. Trajectories are sampled before the loop into
(n_steps, N) arrays, each distinct spec once.

The per-column objects (plant constants, estimator gains) are built by the scalar classes,
once per distinct parameter set; the loop itself is numpy on arrays of shape (N,).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, get_type_hints

import numpy as np

from pneuservo import trajectory
from pneuservo.actuation import ValveSelectorBatch
from pneuservo.batch.controllers import make_batch_controller
from pneuservo.batch.estimators import make_batch_estimator
from pneuservo.batch.metrics import BatchMetrics, compute
from pneuservo.batch.plants import LinearBatch, NonlinearBatch, SensorBatch, stack
from pneuservo.config.schema import Config
from pneuservo.config.typed import BuildError, Invalid, convert
from pneuservo.control.base import Reference
from pneuservo.errors import ConfigError
from pneuservo.estimator import estimator_kind, make_estimator
from pneuservo.sim import COLUMNS, Run, Scenario, replace_path

RECORD = ("x_ref", "x", "x_true", "u")  # what metrics need; see run(record=...)


@dataclass
class BatchRun:
    """Recorded signals of N columns: ``t`` (n_steps,), each other column (n_steps, N), SI.

    Names are those of pneuservo.sim.COLUMNS (x: the measured position, x_true: the true one,
    both relative to the start). ``configs[i]`` is the config column i ran on.
    """

    scenarios: list[Scenario]
    configs: list[Config]
    t: np.ndarray
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.t if name == "t" else self.data[name]

    def __len__(self) -> int:
        return len(self.scenarios)

    def metrics(self, eval_from: float | None = None, position: str = "x_true",
                hysteresis: float | np.ndarray | None = None) -> BatchMetrics:
        """pneuservo.metrics.compute of every column on ``position`` (as the simulate CLI does);
        the valve hysteresis defaults to each column's rig.valve.follow_band."""
        if hysteresis is None:
            hysteresis = np.array([c.rig.valve.follow_band for c in self.configs])
        return compute(self.t, self.data["x_ref"], self.data[position], self.data["u"], eval_from, hysteresis)

    def column(self, i: int) -> Run:
        """Column i as a scalar pneuservo.sim.Run (its recorded signals only)."""
        data = {"t": self.t.copy(), **{k: v[:, i].copy() for k, v in self.data.items()}}
        return Run(self.scenarios[i], data)


def _leaf(cfg: Config, path: str) -> tuple[Any, Any, dataclasses.Field]:
    """The section holding the dotted ``path``, its type hint and its field, or ConfigError."""
    obj: Any = cfg
    parts = path.split(".")
    for depth, name in enumerate(parts):
        if not dataclasses.is_dataclass(obj):
            raise ConfigError(f"{'.'.join(parts[:depth])}: not a config section (in params {path!r})")
        known = {f.name: f for f in dataclasses.fields(obj)}
        if name not in known:
            hint = difflib.get_close_matches(name, list(known), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else f" (known: {', '.join(known)})"
            raise ConfigError(f"{'.'.join(parts[:depth + 1])}: unknown key{extra}")
        if depth == len(parts) - 1:
            return obj, get_type_hints(type(obj))[name], known[name]
        obj = getattr(obj, name)
    raise ConfigError("params: empty path")


def _values(cfg: Config, path: str, values: Any, n: int) -> list[Any]:
    """The n values of one parameter, converted and bounds-checked as the config loader does."""
    _, hint, f = _leaf(cfg, path)
    arr = np.asarray(values)
    if arr.ndim == 0:  # one value for every column
        arr = np.repeat(arr[None], n, axis=0)
    if arr.shape[0] != n:
        raise ConfigError(f"{path}: {arr.shape[0]} values for {n} columns")
    out = []
    for i, v in enumerate(arr.tolist()):
        try:
            out.append(convert(hint, v, f"{path}[{i}]", f.metadata))
        except BuildError as exc:
            raise ConfigError(str(exc)) from None
    return out


def _check_sections(cfg: Config, path: str, i: int) -> None:
    """Run check() of every section along ``path`` (cross-field rules, e.g. breakaway >= coulomb)."""
    obj: Any = cfg
    prefix = ""
    for name in [""] + path.split(".")[:-1]:
        if name:
            obj = getattr(obj, name)
            prefix = f"{prefix}.{name}" if prefix else name
        check = getattr(obj, "check", None)
        if check is not None:
            try:
                check()
            except Invalid as exc:
                key = f"{prefix}.{exc.key}" if prefix else exc.key
                raise ConfigError(f"{key} (column {i}): {exc.reason}") from None


def columns(cfg: Config, scenarios: Sequence[Scenario] | Scenario,
            params: Mapping[str, Any] | None = None, n: int | None = None) -> tuple[list[Scenario], list[Config]]:
    """Each column's scenario and config: params applied to cfg, then the scenario's own settings."""
    scen = [scenarios] if isinstance(scenarios, Scenario) else list(scenarios)
    params = dict(params or {})
    sizes = {len(scen)} if len(scen) > 1 else set()
    sizes |= {np.shape(v)[0] for v in params.values() if np.ndim(v) >= 1}
    if n is not None:
        sizes.add(n)
    if len(sizes) > 1:
        raise ValueError(f"batch: scenarios, params and n disagree on the number of columns: {sorted(sizes)}")
    N = sizes.pop() if sizes else 1
    if not scen or N < 1:
        raise ValueError("batch: no columns to run")
    if len(scen) == 1:
        scen = scen * N
    values = {path: _values(cfg, path, v, N) for path, v in params.items()}
    cfgs = []
    for i in range(N):
        c = cfg
        for path, vals in values.items():
            c = replace_path(c, path, vals[i])
        for path in values:
            _check_sections(c, path, i)
        cfgs.append(scen[i].configure(c))
    return scen, cfgs


def _shared(scen: list[Scenario], cfgs: list[Config]) -> None:
    for what, get in (("duration", lambda s, c: s.duration), ("plant", lambda s, c: s.plant),
                      ("feedback", lambda s, c: s.feedback), ("controller", lambda s, c: s.controller),
                      ("loop.period", lambda s, c: c.loop.period),
                      ("estimator kind", lambda s, c: estimator_kind(c) if s.feedback == "estimated" else "")):
        seen = {get(s, c) for s, c in zip(scen, cfgs)}
        if len(seen) > 1:
            raise ValueError(f"batch: every column must share the {what}, got {sorted(map(str, seen))}")


def _sample(specs: Sequence[str | None], t: np.ndarray, derivative: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """x (and v) of each column's trajectory at t, (n_steps, N); None specs give 0."""
    cache: dict[str | None, tuple[np.ndarray, np.ndarray]] = {}
    for s in specs:
        if s in cache:
            continue
        x, v = np.zeros(t.shape[0]), np.zeros(t.shape[0])
        if s is not None:
            traj, ref = trajectory.parse(s), Reference()
            for k, tk in enumerate(t.tolist()):
                traj.sample_into(tk, ref)
                x[k], v[k] = ref.x, ref.v
        cache[s] = (x, v)
    xs = np.stack([cache[s][0] for s in specs], axis=1)
    return xs, np.stack([cache[s][1] for s in specs], axis=1) if derivative else None


def _cached(key_of, build, cfgs: list[Config]) -> list[Any]:
    """build(cfg) once per distinct key_of(cfg): a sweep over friction keeps one Kalman design."""
    cache: dict[Any, Any] = {}
    return [cache[k] if (k := key_of(c)) in cache else cache.setdefault(k, build(c)) for c in cfgs]


def _plant(scen: list[Scenario], cfgs: list[Config], n_samples: int) -> LinearBatch | NonlinearBatch:
    dt = cfgs[0].loop.period
    seeds = [s.seed for s in scen]
    sensors = [c.simulator.sensor for c in cfgs]
    if scen[0].plant == "linear":
        subs = {c.simulator.linear.substeps for c in cfgs}
        if len(subs) != 1:
            raise ValueError(f"simulator.linear.substeps must be the same in every column, got {sorted(subs)}")
        coeffs = [c.axis.linear().scaled(**dataclasses.asdict(c.simulator.linear.mismatch)) for c in cfgs]
        return LinearBatch(coeffs, dt, subs.pop(), SensorBatch(sensors, seeds, n_samples, pressure=False))
    return NonlinearBatch([c.simulator.nonlinear for c in cfgs], dt, [c.rig.valve.follow_band for c in cfgs],
                          SensorBatch(sensors, seeds, n_samples, pressure=True, skip=1))


def run(cfg: Config, scenarios: Sequence[Scenario] | Scenario, params: Mapping[str, Any] | None = None,
        n: int | None = None, *, record: Sequence[str] = RECORD) -> BatchRun:
    """Play N closed loops together; column i equals pneuservo.sim.run on its own config.

    ``scenarios``: one (repeated) or N. ``params``: dotted config path -> N values (or one),
    checked like the config file. ``n``: the number of columns when neither gives it.
    ``record``: the signals kept, names from pneuservo.sim.COLUMNS ("t" is always kept).
    """
    unknown = set(record) - set(COLUMNS)
    if unknown:
        raise ValueError(f"batch: unknown record names {sorted(unknown)} (known: {', '.join(COLUMNS)})")
    scen, cfgs = columns(cfg, scenarios, params, n)
    _shared(scen, cfgs)
    s0, dt = scen[0], cfgs[0].loop.period
    n_steps = int(round(s0.duration / dt)) + 1
    N = len(scen)
    t = np.arange(n_steps) * dt
    x_ref, v_ref = _sample([s.trajectory for s in scen], t, derivative=True)
    dists = [s.disturbance for s in scen]
    Fw_all = _sample(dists, t, derivative=False)[0] if any(dists) else np.zeros((n_steps, N))

    plant = _plant(scen, cfgs, n_steps + 1)
    plant.reset()
    x0 = plant.x_start
    kind = s0.controller
    coeffs = _cached(lambda c: c.axis, lambda c: c.axis.linear(), cfgs)
    ctrl = make_batch_controller(kind, coeffs, [c.controller.gains(kind) for c in cfgs],
                                 [c.controller.limits for c in cfgs], dt)
    if hasattr(ctrl, "origin"):
        ctrl.origin = np.asarray(x0, float) * np.ones(N)
    est = None
    if s0.feedback == "estimated":
        ekind = estimator_kind(cfgs[0])
        # The axis model's friction is an input of the pressure filter, not part of its design:
        # columns that differ only in it share one design (a Riccati solve costs ms).
        no_friction = {"coulomb": 0.0, "breakaway": 0.0, "stribeck_velocity": 1.0}
        ests = _cached(lambda c: (dataclasses.replace(c.axis, **no_friction), c.loop, c.estimator),
                       make_estimator, cfgs)
        est = make_batch_estimator(ekind, ests)
        if hasattr(ctrl, "adapt_beta"):  # as sim.run
            ctrl.adapt_beta = not ests[0].model_x3
        if ekind == "pressure":  # PressureEstimator.__init__'s fc, fs and v_st, per column
            est.fc = np.array([c.axis.coulomb / c.axis.cylinder.mass for c in cfgs])
            est.fs = np.array([c.axis.breakaway / c.axis.cylinder.mass for c in cfgs])
            est.v_st = np.array([c.axis.stribeck_velocity for c in cfgs])
            if hasattr(ctrl, "mass_scale"):  # as sim.run: s caps beta^
                ctrl.mass_scale = est
    valve = None
    if s0.plant == "nonlinear":  # sim.run's valve rule, per column
        model_x3 = est is not None and ests[0].model_x3
        vcs = [c.rig.valve for c in cfgs]
        valve = ValveSelectorBatch([v.band(model_x3) for v in vcs], [v.dwell for v in vcs],
                                   [v.hold_band for v in vcs], [c.drive.dwell for c in cfgs], N)
    # The HAL's conversion of the readings (rig.position, rig.pressure), per column.
    x_scale, x_off = stack([c.rig.position for c in cfgs], "scale"), stack([c.rig.position for c in cfgs], "offset")
    p_scale, p_off = stack([c.rig.pressure for c in cfgs], "scale"), stack([c.rig.pressure for c in cfgs], "offset")

    per_step = [name for name in record if name not in ("t", "x_ref", "e", "Fw")]
    need_x = "e" in record or "x" in per_step
    out = {name: np.empty((n_steps, N)) for name in per_step}
    if need_x and "x" not in out:
        out["x"] = np.empty((n_steps, N))
    u = np.zeros(N)
    for k in range(n_steps):
        xr, vr, Fw = x_ref[k], v_ref[k], Fw_all[k]
        ym, p1, p2 = plant.measure()
        y = x_scale * ym + x_off - x0
        if p1 is not None:
            p1, p2 = p_scale * p1 + p_off, p_scale * p2 + p_off
        if est is None:
            _, x2, x3 = plant.states
            x1 = y
        else:
            if k == 0:
                est.reset(y, np.zeros(N))
            x1, x2, x3 = est.update(y, u, p1, p2)
        if k == 0:
            ctrl.reset(x1, x2, x3, xr, vr)
        u = ctrl.update(x1, x2, x3, xr, vr)
        if valve is not None:
            u = valve.apply(u, dt, x1 - xr, vr == 0.0)
            ctrl.applied(u)
        if out:
            _record(out, k, plant, x0, y, u, x1, x2, x3, p1, p2, valve)
        plant.step(u, Fw)
    data: dict[str, np.ndarray] = {}
    for name in record:
        if name == "x_ref":
            data[name] = x_ref
        elif name == "e":
            data[name] = x_ref - out["x"]
        elif name == "Fw":
            data[name] = Fw_all
        elif name != "t":
            data[name] = out[name]
    return BatchRun(scen, cfgs, t, data)


def _record(out: dict[str, np.ndarray], k: int, plant: LinearBatch | NonlinearBatch, x0: np.ndarray,
            y: np.ndarray, u: np.ndarray, x1: np.ndarray, x2: np.ndarray, x3: np.ndarray,
            p1: np.ndarray | None, p2: np.ndarray | None, valve: ValveSelectorBatch | None) -> None:
    """One row of the recorded signals, as pneuservo.sim.run records them (before the step)."""
    for name, row in out.items():
        if name == "x":
            row[k] = y
        elif name == "u":
            row[k] = u
        elif name == "x_true":
            row[k] = plant.position - x0
        elif name == "v":
            row[k] = plant.velocity
        elif name == "a":
            row[k] = plant.states[2]
        elif name in ("x1_fb", "x2_fb", "x3_fb"):
            row[k] = (x1, x2, x3)[int(name[1]) - 1]
        elif name in ("p1", "p2"):
            p = p1 if name == "p1" else p2
            row[k] = np.nan if p is None else p
        elif name == "valve":
            row[k] = 0.0 if valve is None else np.where(valve.valve_a, 1.0, -1.0)
