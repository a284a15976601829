"""MDSC's robust term: eq 46 as printed, its dead zone and its widening layer (docs/control.md 4.5-4.6).

    python -m benchmarks.robust_term [--seeds 8] [--out FILE.md]     # about 2 minutes

Three forms of the robust term side by side, in the same run: eq 46 as printed (D^ sat(S3/eps),
D^' = g_D (|S3| - eta_D D^): any S3, noise included, pumps D^), the dead zone delta_D of 4.5 with
that fixed layer, and the shipped law: 4.6's (the layer max(eps, D^/lambda_D), D^ learning beyond
it, eta_D 1e-3) with beta^ learning only while the piston moves (4.7). The first two keep 4.5's
eta_D = 2.5e-4, and beta^ learns at any speed.
For each, `pneuservo robustness`'s step and sine (MDSC, nonlinear plant, estimated states,
pneuservo.robustness.run_case) on the scenarios where the valve switched most on the sine, worst
over the seeds; then the delay margin: the nominal plant with the sensors' readings 0-3 periods
late (simulator.sensor.delay: the truth's, the controller is not told), with the pressure-aided
and the position-only (Kalman) estimator. D^ at the end of seed 0's sine shows where it sits.
Last, the step's 0.1 mm steady-state floor over three times the seeds: where stick-slip leaves
the piston is chaotic in the run, and each form breaks the floor on a seed now and then.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.tables import emit
from pneuservo import config as config_mod
from pneuservo import robustness as rb
from pneuservo import sim

SCENARIOS = ("nominal", "Kv_x0.5", "regulator_60ms", "position_noise")
DELAYS = (0, 1, 2, 3)  # periods of extra sensor delay
FIXED = ("controller.mdsc.lambda_D=1e6", "controller.mdsc.eta_D=2.5e-4",  # the layer stays eps
         "controller.mdsc.beta_dead_zone=false", "controller.mdsc.beta_speed=0")
FORMS = (("eq 46 as printed (delta_D = 0)", ("controller.mdsc.delta_D=0", *FIXED)), ("dead zone (4.5)", FIXED),
         ("widening layer, beta^ only while moving (shipped, 4.7)", ()))


def _delay(n: int) -> rb.Mismatch:
    return rb.Mismatch(f"delay_{n}", f"sensors {n} periods late", lambda cfg: {"simulator.sensor.delay": n})


def _worst(a, scale: float = 1.0) -> float:
    a = np.asarray(a, float) * scale
    return float(np.max(np.where(np.isfinite(a), a, np.inf)))


def _D_end(cfg, key: str) -> float:
    """D^ at the end of seed 0's sine on scenario ``key`` (the scalar run, which records it)."""
    for path, value in rb.scenario(key).truth(cfg).items():
        cfg = sim.replace_path(cfg, path, value)
    _, sine = rb.cases()
    r = sim.run(cfg, sim.Scenario(controller="mdsc", plant="nonlinear", trajectory=sine.trajectory,
                                  duration=sine.duration, seed=0))
    return float(r.signals["D"][-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=len(rb.SEEDS), help="noise seeds 0..N-1 (default 8)")
    ap.add_argument("--out", type=Path, help="also write the tables to this markdown file")
    args = ap.parse_args(argv)
    seeds = list(range(args.seeds))
    step, sine = rb.cases()
    t0 = time.time()
    lines = [f"# The robust term: eq 46 as printed, its dead zone, the widening layer (seeds 0-{seeds[-1]}, worst seed)", "",
             "| form | scenario | step sse [mm] | at rest [1/s] | sine RMS [mm] | sine switchings [1/s] | "
             "D^ end of sine, seed 0 |", "|---|---|---|---|---|---|---|"]
    for name, over in FORMS:
        cfg = config_mod.load(None, over)
        mm = [rb.scenario(k) for k in SCENARIOS]
        s, n = rb.run_case(cfg, mm, step, "mdsc", seeds), rb.run_case(cfg, mm, sine, "mdsc", seeds)
        for k in SCENARIOS:
            sm, nm = s[k].metrics, n[k].metrics
            lines.append(f"| {name} | {k} | {_worst(sm['steady_state_error'], 1e3):.3f} | "
                         f"{_worst(sm['rest_switchings_per_s']):.2f} | {_worst(nm['rms_error'], 1e3):.3f} | "
                         f"{_worst(nm['switchings_per_s']):.0f} | {_D_end(cfg, k):.0f} |")
    lines += ["", "Delay margin: the nominal plant, the sensors' readings late by n periods (1 Hz 50 mm sine).", "",
              "| form | estimator | extra delay [periods] | sine RMS [mm] | sine switchings [1/s] | runs with a fault |",
              "|---|---|---|---|---|---|"]
    for name, over in FORMS:
        cfg = config_mod.load(None, over)
        for est in ("auto", "kalman"):
            res = rb.run_case(cfg, [_delay(d) for d in DELAYS], sine, "mdsc", seeds, est)
            for d in DELAYS:
                r = res[f"delay_{d}"]
                faults = sum(bool(f) for f in r.faults)
                lines.append(f"| {name} | {'pressure-aided' if est == 'auto' else 'position-only'} | {d} | "
                             f"{_worst(r.metrics['rms_error'], 1e3):.3f} | {_worst(r.metrics['switchings_per_s']):.0f} | "
                             f"{faults}/{len(seeds)} |")
    # The steady-state floor is where stick-slip leaves the piston: chaotic in the run, so the
    # worst of seeds 0-7 is a draw. Over more seeds each form breaks it now and then.
    wide = list(range(3 * len(seeds)))
    lines += ["", f"The 0.1 mm steady-state floor over seeds 0-{wide[-1]} (50 mm step, worst and runs over it):", "",
              "| form | position-only, nominal | moving mass x0.5 | mass x0.5 at rest over 1 a second |",
              "|---|---|---|---|"]
    for name, over in FORMS:
        cfg = config_mod.load(None, over)
        k = rb.run_case(cfg, [rb.scenario("nominal")], step, "mdsc", wide, "kalman")["nominal"].metrics
        m = rb.run_case(cfg, [rb.scenario("mass_x0.5")], step, "mdsc", wide)["mass_x0.5"].metrics
        ks, ms = 1e3 * k["steady_state_error"], 1e3 * m["steady_state_error"]
        lines.append(f"| {name} | {ks.max():.3f} mm, {int((ks > 0.1).sum())}/{len(wide)} | {ms.max():.3f} mm, "
                     f"{int((ms > 0.1).sum())}/{len(wide)} | {int((m['rest_switchings_per_s'] > 1).sum())}/{len(wide)} |")
    lines += ["", f"{time.time() - t0:.0f} s, `python -m benchmarks.robust_term`."]
    return emit(lines, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
