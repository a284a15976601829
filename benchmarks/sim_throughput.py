"""Simulation throughput: simulated seconds per wall second, scalar against batch against solve_ivp.

A benchmark, not a test: it measures this machine, which is shared and noisy, so every figure
is the median of repeated runs and each comparison is a ratio taken in the same run.

    python benchmarks/sim_throughput.py                 # full: about 4 minutes on 2 cores (quiet)
    python benchmarks/sim_throughput.py --quick         # smoke run: N up to 10, 1 repeat, under a minute

A loaded machine does not make it unbounded: --budget (480 s) bounds the scalar and batch
measurements, and a size predicted not to fit in what is left is skipped and listed under
"skipped" in the JSON (with the larger sizes after it), never extrapolated.

Measured (closed loop MDSC, estimated feedback, a 5 cm step, 2 s per loop unless stated):
- scalar: pneuservo.sim.run, one loop, linear and nonlinear plant (setup included);
- batch: pneuservo.batch.run for N = 1, 10, 100, 1000 columns (Coulomb friction or K1
  mismatch swept across columns, one noise seed each), against N separate scalar runs of
  the same N columns, each measured (one pneuservo.sim.run per column, its parameter and
  seed), wall and CPU time both;
- batch_1000x2s_wall_s: N = 1000 nonlinear loops of 2 s (target <= 60 s), with a profile;
- single_nonlinear_realtime_factor: one scalar nonlinear loop (target >= 10), with a profile;
- solve_ivp: the linear plant under DSC at a 1 kHz zero-order hold, integrated by
  scipy.integrate.solve_ivp once per control period (u held, the controller between calls:
  the only way to keep the hold exact), against pneuservo's RK4 (LinearPlant.step) in the same
  loop, and solve_ivp on the stacked 3N-state ODE against the batch for N = 100. Accuracy is
  the largest position error against the exact ZOH solution (matrix exponential); the
  cheapest method and tolerance at least as accurate as RK4 is the one compared.

Everything runs on one BLAS/OpenMP thread (the variables below are set before numpy is
imported): the scalar runs' small matrix products otherwise spread over both cores and use
about twice their wall time in CPU. CPU time (process_time) is reported beside wall time.

Results are printed as a table and written to benchmarks/sim_throughput.json.
"""

from __future__ import annotations

import os

BLAS_THREADS = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                 "BLIS_NUM_THREADS", "NUMEXPR_NUM_THREADS")}
os.environ.update(BLAS_THREADS)  # before numpy: one thread, whatever the caller's environment

import argparse
import cProfile
import io
import json
import pstats
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from pneuservo import batch, trajectory
from pneuservo.config.schema import Config
from pneuservo.control.base import Reference
from pneuservo.control.dsc import DSC
from pneuservo.plant.linear import LinearPlant
from pneuservo.plant.sensors import SensorParams
from pneuservo.sim import Scenario, replace_path, run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rt_env import finish, provenance  # noqa: E402

OUT = Path(__file__).with_name("sim_throughput.json")
DURATION = 2.0
STEP = "step:height=0.05,time=0"
SWEEP = {"linear": ("simulator.linear.mismatch.K1", 0.6, 1.4),
         "nonlinear": ("simulator.nonlinear.coulomb", 4.0, 12.0)}


CPU: dict[int, float] = {}  # id(fn) -> median CPU time of the last median_wall(fn)


def median_wall(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``repeats`` calls; the median CPU time (process_time, which leaves out
    the time other processes held the core) is kept in CPU[id(fn)]."""
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    CPU[id(fn)] = statistics.median(cpus)
    return statistics.median(walls)


def profile_top(fn: Callable[[], object], lines: int = 8) -> list[str]:
    """The functions with the most own time, one line each: 'tottime s  calls  where'."""
    prof = cProfile.Profile()
    prof.runcall(fn)
    st = pstats.Stats(prof, stream=io.StringIO())
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:lines]  # type: ignore[attr-defined]
    out = []
    for (file, line, name), (_, ncalls, tottime, _, _) in rows:
        where = f"{Path(file).parent.name}/{Path(file).name}:{line}({name})" if line else name
        out.append(f"{tottime:7.3f} s  {ncalls:>8}  {where}")
    return out


def scenario(plant: str, seed: int = 0, duration: float = DURATION) -> Scenario:
    return Scenario("mdsc", plant, "estimated", STEP, duration=duration, seed=seed)


def batch_args(plant: str, n: int, duration: float = DURATION):
    path, lo, hi = SWEEP[plant]
    return [scenario(plant, i, duration) for i in range(n)], {path: np.linspace(lo, hi, n)}


def bench_scalar(cfg: Config, repeats: int) -> dict:
    out = {}
    for plant in ("linear", "nonlinear"):
        run(cfg, scenario(plant, duration=0.01))  # imports and first-call costs out of the timing
        fn = lambda: run(cfg, scenario(plant))  # noqa: E731
        wall = median_wall(fn, repeats)
        out[plant] = {"repeats": repeats, "wall_s": wall, "cpu_s": CPU[id(fn)], "sim_s_per_wall_s": DURATION / wall,
                      "sim_s_per_cpu_s": DURATION / CPU[id(fn)]}
    return out


def separate_runs(cfg: Config, plant: str, n: int) -> Callable[[], None]:
    """The batch's N columns as N separate scalar runs: each its swept parameter and seed."""
    scen, params = batch_args(plant, n)
    (path, values), = params.items()
    cfgs = [replace_path(cfg, path, float(v)) for v in values]

    def fn() -> None:
        for c, sc in zip(cfgs, scen):
            run(c, sc)
    return fn


class Budget:
    """The script's wall-time bound: a measurement whose predicted time (its size's share of
    the one before it, which scales with N) would not fit in what is left is skipped, and
    the JSON says so, never an extrapolated figure."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.t_end = seconds, time.monotonic() + seconds

    def left(self) -> float:
        return self.t_end - time.monotonic()

    def refusal(self, predicted: float) -> str:
        left = self.left()
        return "" if predicted <= left else (f"skipped: predicted {predicted:.0f} s, {max(left, 0):.0f} s left "
                                             f"of --budget {self.seconds:g} s")


def bench_batch(cfg: Config, sizes: list[int], repeats: int, budget: Budget) -> list[dict]:
    rows = []
    for plant in ("linear", "nonlinear"):
        last: dict | None = None
        for n in sizes:
            scen, params = batch_args(plant, n)
            reps = repeats if n * (10 if plant == "nonlinear" else 1) <= 1000 else max(1, min(repeats, 3))
            sep_reps = repeats if n <= 10 else 1  # N >= 100 separate runs are a median in themselves
            if last is not None:  # the batch's and the separate runs' time scale with N
                grow = n / last["N"]
                why = budget.refusal(grow * (reps * last["wall_s"] + sep_reps * last["separate_runs_wall_s"]))
                if why:
                    rows.append({"plant": plant, "N": n, "skipped": why})
                    break
            fn = lambda: batch.run(cfg, scen, params)  # noqa: E731
            wall = median_wall(fn, reps)
            sep = separate_runs(cfg, plant, n)
            sep_wall = median_wall(sep, sep_reps)
            rows.append({"plant": plant, "N": n, "repeats": reps, "wall_s": wall, "cpu_s": CPU[id(fn)],
                         "sim_s_per_wall_s": n * DURATION / wall, "separate_runs_repeats": sep_reps,
                         "separate_runs_wall_s": sep_wall, "separate_runs_cpu_s": CPU[id(sep)],
                         "speedup_vs_separate": sep_wall / wall,
                         "speedup_vs_separate_cpu": CPU[id(sep)] / CPU[id(fn)]})
            last = rows[-1]
    return rows


# --- solve_ivp on the same closed-loop ODE -----------------------------------------------------

def dsc_closed_loop(cfg: Config, duration: float, advance: Callable[[np.ndarray, float], np.ndarray]) -> np.ndarray:
    """The linear plant under DSC with true states, as pneuservo.sim.run orders one cycle;
    ``advance(x, u)`` integrates the plant over one period with u held. Returns x1 per cycle."""
    dt = cfg.loop.period
    n = int(round(duration / dt)) + 1
    ctrl = DSC(cfg.axis.linear(), cfg.controller.dsc, cfg.controller.limits)
    traj, ref = trajectory.parse(TRACK), Reference()
    x = np.zeros(3)
    out = np.empty(n)
    for k in range(n):
        traj.sample_into(k * dt, ref)
        if k == 0:
            ctrl.reset(x[0], x[1], x[2], ref, 0.0)
        u = ctrl.update(k * dt, dt, float(x[0]), float(x[1]), float(x[2]), ref)
        out[k] = x[0]
        x = advance(x, u)
    return out


TRACK = "sine:amplitude=0.1,frequency=5"


def bench_solve_ivp(repeats: int) -> dict:
    cfg = replace_path(Config(), "simulator.sensor", SensorParams.ideal())
    c, dt, dur = cfg.axis.linear(), cfg.loop.period, 1.0
    Ac = np.array([[0, 1, 0], [0, 0, 1], [0, -c.C / c.A, -c.B / c.A]])
    bu = np.array([0.0, 0.0, c.K1 / c.A])
    aug = np.zeros((4, 4))
    aug[:3, :3], aug[:3, 3] = Ac, bu
    E = expm(aug * dt)
    Phi, Gam = E[:3, :3], E[:3, 3]
    exact = dsc_closed_loop(cfg, dur, lambda x, u: Phi @ x + Gam * u)

    sc = Scenario("dsc", "linear", "ideal", TRACK, duration=dur)
    rk4 = run(cfg, sc)["x_true"]
    rk4_err = float(np.max(np.abs(rk4 - exact)))
    sim_wall = median_wall(lambda: run(cfg, sc), repeats)
    # The reference: pneuservo's RK4 (LinearPlant.step) in the very loop solve_ivp runs in.
    plant = LinearPlant(c, dt)

    def rk4_advance(x: np.ndarray, u: float) -> np.ndarray:
        plant.x = [float(x[0]), float(x[1]), float(x[2])]
        plant.step(u)
        return np.array(plant.x)

    rk4_loop_err = float(np.max(np.abs(dsc_closed_loop(cfg, dur, rk4_advance) - exact)))
    rk4_wall = median_wall(lambda: dsc_closed_loop(cfg, dur, rk4_advance), repeats)
    bN = 100
    b_scen = [sc] * bN
    b_params = {"simulator.linear.mismatch.K1": np.linspace(0.6, 1.4, bN)}
    batch_wall = median_wall(lambda: batch.run(cfg, b_scen, b_params), repeats)

    def ivp(method: str, rtol: float, atol: float, counter: list[int] | None = None):
        def advance(x: np.ndarray, u: float) -> np.ndarray:
            sol = solve_ivp(lambda t, s: Ac @ s + bu * u, (0.0, dt), x, method=method, rtol=rtol, atol=atol)
            if counter is not None:
                counter[0] += sol.nfev
            return sol.y[:, -1]
        return advance

    # The cheapest method and tolerance that is at least as accurate as RK4 at one step per period.
    tried = []
    for method, rtol in (("RK23", 1e-3), ("RK23", 1e-6), ("RK45", 1e-3), ("RK45", 1e-6), ("RK45", 1e-9)):
        nfev = [0]
        err = float(np.max(np.abs(dsc_closed_loop(cfg, dur, ivp(method, rtol, rtol * 1e-4, nfev)) - exact)))
        tried.append({"method": method, "rtol": rtol, "atol": rtol * 1e-4, "max_error_m": err,
                      "rhs_evaluations_per_period": nfev[0] / (int(round(dur / dt)) + 1)})
        if err <= rk4_err:
            break
    for row in tried:  # the cost of each, the last being as accurate as RK4 or more
        adv = ivp(row["method"], row["rtol"], row["atol"])
        row["wall_s"] = median_wall(lambda: dsc_closed_loop(cfg, dur, adv), repeats)
        row["wall_over_rk4_same_loop"] = row["wall_s"] / rk4_wall
    chosen = tried[-1]
    ivp_wall = chosen["wall_s"]

    # N loops in one solve_ivp call per period: the stacked ODE (3N states), same controller law.
    K1s = b_params["simulator.linear.mismatch.K1"]
    ctrls = [DSC(c, cfg.controller.dsc, cfg.controller.limits) for _ in range(bN)]
    traj, ref = trajectory.parse(TRACK), Reference()
    bu_n = np.outer(K1s, bu)  # (N, 3)

    def stacked() -> None:
        X = np.zeros((bN, 3))
        for k in range(int(round(dur / dt)) + 1):
            traj.sample_into(k * dt, ref)
            if k == 0:
                for ctl in ctrls:
                    ctl.reset(0.0, 0.0, 0.0, ref, 0.0)
            U = np.array([ctl.update(k * dt, dt, *map(float, X[i]), ref) for i, ctl in enumerate(ctrls)])
            rhs = lambda t, s: (s.reshape(bN, 3) @ Ac.T + bu_n * U[:, None]).ravel()  # noqa: E731
            X = solve_ivp(rhs, (0.0, dt), X.ravel(), method=chosen["method"], rtol=chosen["rtol"],
                          atol=chosen["atol"]).y[:, -1].reshape(bN, 3)

    stacked_wall = median_wall(stacked, max(1, repeats // 2))
    return {
        "ode": "linear plant (worked default) under DSC, true states, 1 kHz ZOH, 5 Hz 10 cm sine, 1 s",
        "solve_ivp_mode": "one solve_ivp call per control period (u held), controller between calls",
        "exact_reference": "matrix exponential of the ZOH (exact up to rounding)",
        "rk4_max_error_m": rk4_err,
        "rk4_rhs_evaluations_per_period": 4 * cfg.simulator.linear.substeps,
        "solve_ivp_tolerances_tried": tried,
        "solve_ivp_chosen": chosen,
        "rk4_same_loop_max_error_m": rk4_loop_err,
        "pneuservo_rk4_same_loop_wall_s": rk4_wall,
        "pneuservo_sim_run_wall_s": sim_wall,
        "solve_ivp_scalar_wall_s": ivp_wall,
        "solve_ivp_over_rk4_same_loop_wall": ivp_wall / rk4_wall,
        "batch_N": bN,
        "pneuservo_batch_wall_s": batch_wall,
        "solve_ivp_stacked_wall_s": stacked_wall,
        "solve_ivp_stacked_over_batch_wall": stacked_wall / batch_wall,
    }


def versions() -> dict:
    return {"numpy": np.__version__, "scipy": scipy.__version__}


def blas_threads() -> dict | str:
    """The thread pools numpy's BLAS actually runs, by threadpoolctl if it is installed."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return {k: os.environ[k] for k in BLAS_THREADS}
    return {p.get("internal_api", "?"): p.get("num_threads") for p in threadpool_info()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N up to 10, one repeat (a smoke run)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--budget", type=float, default=480.0, metavar="S",
                    help="wall time for the scalar and batch measurements: a size predicted not to fit is "
                         "skipped and named so in the JSON (default 480 s; about 200 s on a quiet machine)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    meta = provenance("benchmarks/sim_throughput.py", argv)
    repeats = 1 if args.quick else args.repeats
    sizes = [1, 10] if args.quick else [1, 10, 100, 1000]
    if args.budget <= 0:
        ap.error("--budget must be > 0")
    cfg = Config()
    budget = Budget(args.budget)

    scalar = bench_scalar(cfg, repeats)
    rows = bench_batch(cfg, sizes, repeats, budget)
    measured = [r for r in rows if r["plant"] == "nonlinear" and "skipped" not in r]
    big = measured[-1]
    big_n = big["N"]
    p_scen, p_params = batch_args("nonlinear", big_n, duration=0.2)
    threads = blas_threads()
    batch_profile = profile_top(lambda: batch.run(cfg, p_scen, p_params))
    single_profile = profile_top(lambda: run(cfg, scenario("nonlinear")))
    ivp = bench_solve_ivp(repeats)

    result = {
        **finish(meta),
        "versions": versions(),
        "blas_threads": threads,
        "budget_s": args.budget,
        "skipped": [f"{r['plant']} N={r['N']}: {r['skipped']}" for r in rows if "skipped" in r],
        "batch_1000x2s_wall_s": big["wall_s"] if big_n == 1000 else None,
        "batch_1000x2s_cpu_s": big["cpu_s"] if big_n == 1000 else None,
        "single_nonlinear_realtime_factor": scalar["nonlinear"]["sim_s_per_wall_s"],
        "single_nonlinear_realtime_factor_cpu": scalar["nonlinear"]["sim_s_per_cpu_s"],
        "scalar": scalar,
        "batch": rows,
        "solve_ivp": ivp,
        "profile_batch_nonlinear_0.2s": {"N": big_n, "top_tottime": batch_profile},
        "profile_single_nonlinear_2s": {"top_tottime": single_profile},
        "targets": {"batch_1000x2s_wall_s": "<= 60", "single_nonlinear_realtime_factor": ">= 10"},
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    return 0


def print_table(r: dict) -> None:
    print(f"# sim_throughput  {r['date']}  {r['commit']}  ({r['machine']['cores']} cores, BLAS threads "
          f"{r['blas_threads']})")
    print(f"{'plant':10} {'mode':8} {'N':>5} {'wall s':>8} {'cpu s':>8} {'sim s/wall s':>13} {'x separate':>11}")
    for plant, s in r["scalar"].items():
        print(f"{plant:10} {'scalar':8} {1:5d} {s['wall_s']:8.3f} {s['cpu_s']:8.3f} {s['sim_s_per_wall_s']:13.2f}"
              f" {1.0:11.2f}")
    for row in r["batch"]:
        if "skipped" in row:
            print(f"{row['plant']:10} {'batch':8} {row['N']:5d} {row['skipped']}")
            continue
        print(f"{row['plant']:10} {'batch':8} {row['N']:5d} {row['wall_s']:8.3f} {row['cpu_s']:8.3f}"
              f" {row['sim_s_per_wall_s']:13.2f} {row['speedup_vs_separate']:11.2f}")
    print(f"batch_1000x2s_wall_s              {r['batch_1000x2s_wall_s']}  (target <= 60)")
    print(f"single_nonlinear_realtime_factor  {r['single_nonlinear_realtime_factor']:.2f}  (target >= 10)")
    v = r["solve_ivp"]
    print(f"solve_ivp {v['solve_ivp_chosen']['method']} rtol={v['solve_ivp_chosen']['rtol']:g}: max error "
          f"{v['solve_ivp_chosen']['max_error_m']:.3g} m vs RK4 {v['rk4_max_error_m']:.3g} m; wall x"
          f"{v['solve_ivp_over_rk4_same_loop_wall']:.1f} of pneuservo's RK4 in the same loop, stacked N={v['batch_N']} x"
          f"{v['solve_ivp_stacked_over_batch_wall']:.1f} of the batch")
    for key in ("profile_batch_nonlinear_0.2s", "profile_single_nonlinear_2s"):
        print(f"{key}:")
        for line in r[key]["top_tottime"][:5]:
            print("   ", line)


if __name__ == "__main__":
    sys.exit(main())
