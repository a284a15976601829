"""Run one closed loop offline, faster than real time: CSV, PNG and metrics.

The CSV's first four columns are t,x_ref,x,u (SI); positions are relative to the piston's
start (mid stroke on the nonlinear plant).
"""

from __future__ import annotations

import argparse
import json
import math
import textwrap
from pathlib import Path

import numpy as np

from pneuservo import config as config_mod
from pneuservo import metrics, sim, trajectory
from pneuservo.cli.main import add_config_arguments, finite, output_file
from pneuservo.errors import CommandError


TITLE_WIDTH = 80  # characters of the PNG title per line: what fits 8 in at 10 pt


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--controller", choices=["pid", "dsc", "mdsc", "ffopid"], help="default: controller.kind")
    p.add_argument("--plant", choices=["linear", "nonlinear"], help="default: simulator.plant")
    p.add_argument("--feedback", choices=["ideal", "estimated"], default="estimated")
    p.add_argument("--trajectory", default="step:height=0.05,time=0.1", metavar="KIND:key=value,...")
    p.add_argument("--disturbance", metavar="KIND:key=value,...", help="external force Fw [N]")
    p.add_argument("--noise", type=finite, metavar="M", help="position sensor noise [m RMS]")
    p.add_argument("--duration", type=finite, default=1.0, metavar="S")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-from", type=finite, metavar="S", help="RMS/max error from this time (default: half)")
    p.add_argument("--out", metavar="FILE.csv")
    p.add_argument("--plot", metavar="FILE.png")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")


def scenario_from_args(args: argparse.Namespace, cfg) -> sim.Scenario:
    if not (args.duration > 0 and math.isfinite(args.duration)) or args.duration > 3600:
        raise CommandError(f"--duration {args.duration}: must be a number of seconds in (0, 3600]")
    if args.noise is not None and not (0 <= args.noise < 0.01):
        raise CommandError(f"--noise {args.noise}: must be in [0, 0.01) m RMS")
    for spec in (args.trajectory, args.disturbance):
        if spec:
            trajectory.parse(spec)  # refuse a bad spec before anything runs
    return sim.Scenario(
        controller=args.controller or cfg.controller.kind,
        plant=args.plant or cfg.simulator.plant,
        feedback=args.feedback,
        trajectory=args.trajectory,
        disturbance=args.disturbance,
        noise=args.noise,
        duration=args.duration,
        seed=args.seed,
    )


def write_csv(path: str | Path, result: sim.Run) -> None:
    names = list(sim.COLUMNS) + [f"ctrl_{k}" for k in result.signals]
    cols = [result.data[n] for n in sim.COLUMNS] + list(result.signals.values())
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def plot(path: str | Path, result: sim.Run, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result.data
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    ax[0].plot(d["t"], d["x_ref"] * 1e3, "k--", label="reference")
    ax[0].plot(d["t"], d["x"] * 1e3, label="position")
    ax[0].set_ylabel("x [mm]")
    ax[0].legend(loc="best")
    ax[1].plot(d["t"], d["e"] * 1e3)
    ax[1].set_ylabel("error [mm]")
    ax[2].plot(d["t"], d["u"] / 1e5)
    ax[2].set_ylabel("u [bar]")
    ax[2].set_xlabel("t [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(textwrap.fill(title, TITLE_WIDTH), fontsize=10)  # a long spec wraps instead of clipping
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def describe(s: sim.Scenario) -> str:
    dist = f", Fw {s.disturbance}" if s.disturbance else ""
    return f"{s.controller.upper()} on the {s.plant} plant, {s.feedback} feedback: {s.trajectory}{dist}"


def main(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config, args.overrides)
    for path, option in ((args.out, "--out"), (args.plot, "--plot")):  # before the run, not after
        if path:
            output_file(path, option)
    scenario = scenario_from_args(args, cfg)
    result = sim.run(cfg, scenario)
    d = result.data
    m = metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"], args.eval_from, cfg.rig.valve.follow_band)
    if args.out:
        write_csv(args.out, result)
    if args.plot:
        plot(args.plot, result, describe(scenario))
    if args.json:
        from pneuservo.daemon.commands import jsonable

        print(json.dumps(jsonable(m.as_dict()), allow_nan=False))  # a run that never settled: null
    else:
        print(describe(scenario))
        for key, value in m.as_dict().items():
            print(f"  {key:20s} {format_metric(key, value)}")
    return 0


def format_metric(key: str, value) -> str:
    if value is None:
        return "-"
    if key in ("rms_error", "max_error", "steady_state_error"):
        return f"{value * 1e3:.4f} mm"
    if key == "overshoot":
        return f"{value * 100:.2f} %"
    if key == "settling_time":
        return f"{value:.3f} s"
    if key == "effort":
        return f"{value / 1e5:.3f} bar RMS"
    if key == "switchings_per_s":
        return f"{value:.1f} /s"
    return str(value)
