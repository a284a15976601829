"""Does the valve figure last? MDSC's sines run for 30 s, counted in windows (docs/control.md 4.6).

    python -m benchmarks.valve_life [--seeds 8] [--out FILE.md]     # about 15 minutes
    python -m benchmarks.valve_life --duration 90 --scenarios position_noise --sines 3   # longer

`pneuservo paper` used to count the sine's switchings in its 2nd second only. Run on, the robust
term's D^ was pumped by every reversal of the sine and climbed for 15 s, until the S3 loop rang
through the valve 100 times a second. This runs the 1 Hz 50 mm sine at mid stroke and the 20 mm
1 Hz sine about 50, 150 and 250 mm (after a move there, as `paper`'s "anywhere in the stroke"),
MDSC on the nonlinear plant with estimated states, nominal and with 10 um position noise, for
30 s, and reports the switchings a second and the RMS error in four windows, worst over the
seeds, for three forms of the law in the same run: the fixed layer sat(S3/eps) with
eta_D = 2.5e-4 (before 4.6), the layer phi = max(eps, D^/lambda_D) with beta^ learning at any
speed (4.6), and the shipped law, where beta^ learns only while |x2| >= v_b (4.7).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.tables import emit
from pneuservo import batch, paper
from pneuservo import config as config_mod
from pneuservo import robustness as rb
from pneuservo.sim import Scenario

WINDOWS = ((1.0, 2.0), (4.0, 8.0), (10.0, 20.0), (20.0, 30.0))  # s; then 30 s each to --duration
SINES = (("1 Hz 50 mm, mid stroke", "sine:amplitude=0.05,frequency=1"),
         *((f"20 mm about {x * 1e3:.0f} mm", paper.move_then(x, paper.SINE_20)) for x in paper.STROKE))
FORMS = (("fixed layer eps, eta_D 2.5e-4 (before)", ("controller.mdsc.lambda_D=1e6", "controller.mdsc.eta_D=2.5e-4",
                                                     "controller.mdsc.beta_dead_zone=false",
                                                     "controller.mdsc.beta_speed=0")),
         ("layer max(eps, D^/lambda_D), beta^ at any speed (4.6)", ("controller.mdsc.beta_speed=0",)),
         ("and beta^ only while moving, abs(x2) >= v_b (shipped, 4.7)", ()))
SCENARIOS = ("nominal", "position_noise")


def spans(duration: float) -> list[tuple[float, float]]:
    out = [w for w in WINDOWS if w[1] <= duration]
    while out[-1][1] + 30.0 <= duration:
        out.append((out[-1][1], out[-1][1] + 30.0))
    return out


def windows(t: np.ndarray, x_ref: np.ndarray, x: np.ndarray, valve: np.ndarray,
            duration: float) -> list[tuple[float, float]]:
    """(worst switchings a second, worst RMS error [mm]) over the columns, per window."""
    out = []
    for a, b in spans(duration):
        w = (t >= a - 1e-12) & (t < b - 1e-12)
        sw = np.count_nonzero(np.diff(valve[w], axis=0), axis=0) / (b - a)
        rms = np.sqrt(np.mean((x[w] - x_ref[w]) ** 2, axis=0)) * 1e3
        out.append((float(sw.max()), float(rms.max())))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=len(rb.SEEDS), help="noise seeds 0..N-1 (default 8)")
    ap.add_argument("--out", type=Path, help="also write the table to this markdown file")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of each sine (default 30, at least 30)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"mismatch scenarios (default {','.join(SCENARIOS)})")
    ap.add_argument("--sines", default=",".join(str(i) for i in range(len(SINES))),
                    help="which sines, by index: " + ", ".join(f"{i} {s[0]}" for i, s in enumerate(SINES)))
    args = ap.parse_args(argv)
    if args.duration < 30.0:
        ap.error("--duration: at least 30 s")
    seeds = list(range(args.seeds))
    sines = [SINES[int(i)] for i in args.sines.split(",")]
    t0 = time.time()
    cols = spans(args.duration)
    head = " | ".join(f"{a:g}-{b:g} s" for a, b in cols)
    lines = [f"# The valve over {args.duration:g} s: switchings a second / RMS error [mm], worst of seeds "
             f"0-{seeds[-1]}", "", f"| form | scenario | sine | {head} |", "|---|---|---|" + "---|" * len(cols)]
    for name, over in FORMS:
        cfg = config_mod.load(None, list(over))
        for key in args.scenarios.split(","):
            truth = rb.scenario(key).truth(cfg)
            for label, traj in sines:
                scen = [Scenario(controller="mdsc", plant="nonlinear", feedback="estimated", trajectory=traj,
                                 duration=args.duration, seed=s) for s in seeds]
                res = batch.run(cfg, scen, {p: [v] * len(seeds) for p, v in truth.items()},
                                record=("x_ref", "x_true", "valve"))
                cells = " | ".join(f"{sw:.1f} / {rms:.3f}" for sw, rms in
                                   windows(res.t, res["x_ref"], res["x_true"], res["valve"], args.duration))
                lines.append(f"| {name} | {key} | {label} | {cells} |")
    lines += ["", f"{time.time() - t0:.0f} s, `python -m benchmarks.valve_life{' '.join([''] + (argv or sys.argv[1:]))}`."]
    return emit(lines, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
