"""What bounds each miss of the mismatch bench (issue 10): the same runs, one cause changed at a time.

    python -m benchmarks.mismatch_bounds [--seeds 0-7] [--out FILE.md]     # about 2 minutes

Every row is `pneuservo robustness`'s step and sine (MDSC, nonlinear plant, seeds over the
sensor noise, pneuservo.robustness.run_case) on one mismatch scenario, with one thing changed
against the shipped configuration: the true states fed to the law instead of the estimates (is it
the law or the estimator?), the axis model told the truth (is it the estimator's model?), one
gain, adaptation rate or leakage (is it the law's tuning?). Worst over the seeds, as the bench
judges. The docstrings of pneuservo/control/mdsc.py and
docs/control.md section 4.3 quote these rows; rerun this to check them.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from pneuservo import config as config_mod
from pneuservo import robustness as rb
from pneuservo import sim

OLD = ("controller.mdsc.k1=100", "controller.mdsc.k2=100")  # the gains before the braking margin
# (question, scenario keys, overrides, feedback)
ROWS = (
    ("shipped, estimated states", ("nominal", "mass_x0.5", "mass_x2", "Kv_x0.5", "friction_x2"), (), "estimated"),
    ("shipped, true states", ("nominal", "mass_x0.5", "mass_x2", "Kv_x0.5", "friction_x2"), (), "ideal"),
    ("k1 = k2 = 100 (before), estimated", ("nominal", "mass_x2", "Kv_x0.5"), OLD, "estimated"),
    ("k1 = k2 = 100 (before), true states", ("mass_x2", "Kv_x0.5"), OLD, "ideal"),
    ("k1 = 100, k2 = 100, beta^ 100 x faster, true states", ("mass_x2",),
     OLD + ("controller.mdsc.gamma_beta=2e-3",), "ideal"),
    ("k1 = 100, k2 = 100, k3 = 400 (D_max = 500), true states", ("mass_x2",),
     OLD + ("controller.mdsc.k3=400", "controller.mdsc.D_max=500"), "ideal"),
    ("k1 = 70, true states", ("mass_x2",), ("controller.mdsc.k1=70",), "ideal"),
    ("k1 = 60, true states", ("mass_x2",), ("controller.mdsc.k1=60",), "ideal"),
    ("k1 = 50, k2 = 100, estimated", ("nominal",), ("controller.mdsc.k2=100",), "estimated"),
    ("axis model told the mass (0.5 kg), estimated", ("mass_x0.5",), ("axis.cylinder.mass=0.5",), "estimated"),
    ("beta^ not adapted (gamma_beta = 0), estimated", ("mass_x0.5", "mass_x2"),
     ("controller.mdsc.gamma_beta=0",), "estimated"),
    ("axis model told the friction (16 N / 24 N), estimated", ("friction_x2",),
     ("axis.coulomb=16", "axis.breakaway=24"), "estimated"),
    ("d0^ leakage / 10 (eta_0 = 8e-5), true states", ("friction_x2", "nominal"),
     ("controller.mdsc.eta_0=8e-5",), "ideal"),
    ("d0^ leakage / 10 (eta_0 = 8e-5), estimated", ("friction_x2", "nominal"),
     ("controller.mdsc.eta_0=8e-5",), "estimated"),
    ("pressure estimator's bias q_b x100 (1e5), estimated", ("friction_x2", "mass_x0.5", "nominal"),
     ("estimator.pressure.q_b=1e5",), "estimated"),
)
HEAD = ("| question | scenario | overshoot [%] | sse [mm] | settling [s] | sine RMS [mm] |\n"
        "|---|---|---|---|---|---|")
BETA_KEYS = ("nominal", "mass_x0.5", "mass_x2")  # beta^ after the sine, true beta = A/K1 x mass factor


def worst(a: np.ndarray, scale: float = 1.0) -> float:
    a = np.asarray(a, float)
    return math.inf if not np.all(np.isfinite(a)) else float(np.max(a)) * scale


def measure(question: str, keys: tuple[str, ...], overrides: tuple[str, ...], feedback: str,
            seeds: list[int]) -> list[str]:
    cfg = config_mod.load(None, overrides)
    step, sine = rb.cases()
    scen = [rb.scenario(k) for k in keys]
    s = rb.run_case(cfg, scen, step, "mdsc", seeds, feedback=feedback)
    n = rb.run_case(cfg, scen, sine, "mdsc", seeds, feedback=feedback)
    lines = []
    for k in keys:
        sm, nm = s[k].metrics, n[k].metrics
        lines.append(f"| {question} | {k} | {worst(sm['overshoot'], 100):.2f} | {worst(sm['steady_state_error'], 1e3):.3f} "
                     f"| {worst(sm['settling_time']):.3f} | {worst(nm['rms_error'], 1e3):.3f} |")
    return lines


def beta_drift(key: str, feedback: str) -> float:
    """beta^ / (A/K1) at the end of the 1 Hz sine, seed 0 (pneuservo.sim.run keeps the law's signals)."""
    cfg = config_mod.load()
    for path, value in rb.scenario(key).truth(cfg).items():
        cfg = sim.replace_path(cfg, path, value)
    _, case = rb.cases()
    run = sim.run(cfg, sim.Scenario(controller="mdsc", plant="nonlinear", feedback=feedback,
                                    trajectory=case.trajectory, duration=case.duration, seed=0))
    c = cfg.axis.linear()
    return float(run.signals["beta"][-1] / (c.A / c.K1))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0-7", help="noise seeds, a range A-B (default 0-7)")
    p.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = p.parse_args(argv)
    a, _, b = args.seeds.partition("-")
    try:
        seeds = list(range(int(a), int(b or a) + 1))
    except ValueError:
        print(f"mismatch_bounds: --seeds {args.seeds}: expected A-B, e.g. 0-7", file=sys.stderr)
        return 2
    start = time.perf_counter()
    lines = [HEAD]
    for row in ROWS:
        lines += measure(*row, seeds)
        print(lines[-1], flush=True)
    lines += ["", "beta^ / (A/K1) at the end of the 1 Hz sine, seed 0 (the truth's beta is the mass factor):", "",
              "| scenario | estimated states | true states |", "|---|---|---|"]
    lines += [f"| {k} | {beta_drift(k, 'estimated'):.2f} | {beta_drift(k, 'ideal'):.2f} |" for k in BETA_KEYS]
    text = (f"# What bounds the mismatch misses\n\n`python -m benchmarks.mismatch_bounds --seeds {args.seeds}` "
            f"({time.perf_counter() - start:.0f} s). MDSC, worst over seeds {args.seeds}"
            ".\n\n" + "\n".join(lines) + "\n")
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
