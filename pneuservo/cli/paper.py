"""Reproduce the paper's experiments: one PNG per figure, report.md and metrics.json.

Every scenario of control.md section 6 for PID, DSC and MDSC (and FFOPID for Fig. 7), on
ideal and estimated feedback, on the linear and the nonlinear plant.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from pneuservo import config as config_mod
from pneuservo import metrics, paper, sim
from pneuservo.cli.main import add_config_arguments, output_dir
from pneuservo.daemon.commands import jsonable

DECIMATE = 5  # samples kept for the plots


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--out", default="paper", metavar="DIR", help="output directory (default: ./paper)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")


def _run(args: tuple) -> dict:
    cfg, job = args
    result = sim.run(cfg, job.scenario)
    d = result.data
    m = metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"], job.case.eval_from, cfg.rig.valve.follow_band)
    return {"metrics": m.as_dict(), "t": d["t"][::DECIMATE], "x_ref": d["x_ref"][::DECIMATE],
            "x": d["x_true"][::DECIMATE], "u": d["u"][::DECIMATE]}


def key(job: paper.Job) -> tuple[str, str, str, str, str]:
    s = job.scenario
    return job.figure, job.case.label, s.controller, s.plant, s.feedback


def plot_figure(path: Path, fig: paper.Figure, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(p, f) for p in paper.PLANTS for f in paper.FEEDBACKS]
    cols = len(fig.cases)
    f, axes = plt.subplots(len(rows), cols, figsize=(6 * cols, 2.6 * len(rows)), squeeze=False, sharex="col")
    for r, (plant, fb) in enumerate(rows):
        for c, case in enumerate(fig.cases):
            ax = axes[r][c]
            first = results[(fig.key, case.label, fig.controllers[0], plant, fb)]
            ax.plot(first["t"], first["x_ref"] * 1e3, "k--", lw=1, label="reference")
            for ctrl in fig.controllers:
                res = results[(fig.key, case.label, ctrl, plant, fb)]
                ax.plot(res["t"], res["x"] * 1e3, lw=1, label=ctrl.upper())
            ax.set_title(f"{case.label}: {plant} plant, {fb} feedback", fontsize=9)
            ax.set_ylabel("x [mm]")
            ax.grid(True, alpha=0.3)
            if r == len(rows) - 1:
                ax.set_xlabel("t [s]")
    axes[0][0].legend(fontsize=8, loc="best")
    f.suptitle(fig.title)
    f.tight_layout()
    f.savefig(path, dpi=90)
    plt.close(f)


def fmt(v, scale=1.0, digits=3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v * scale:.{digits}f}"


def spread_lines(rows: list[tuple[str, str, int, dict]]) -> list[str]:
    """Median and worst over the seeds, per case and controller, of the nonlinear-plant claims."""
    lines = ["", "## The claims on the nonlinear plant, over sensor-noise seeds", "",
             f"Seeds {paper.SEEDS[0]}-{paper.SEEDS[-1]}, estimated feedback: stick-slip makes the settled error "
             "depend on where the piston sticks, so the median and the worst seed are given.", "",
             "| case | controller | metric | median | worst | seeds within the claim's bound |", "|---|---|---|---|---|---|"]
    bounds = {"overshoot": (100, "%", 2.0), "settling_time": (1, "s", 0.5),
              "steady_state_error": (1e3, "mm", 0.1), "rms_error": (1e3, "mm", 1.0)}
    cases = dict.fromkeys((label, ctrl) for label, ctrl, _, _ in rows)
    for label, ctrl in cases:
        ms = [m for lb, c, _, m in rows if (lb, c) == (label, ctrl)]
        keys = ("rms_error",) if "sine" in label else ("overshoot", "settling_time", "steady_state_error")
        for k in keys:
            scale, unit, bound = bounds[k]
            vals = np.array([m[k] if m[k] is not None else math.inf for m in ms]) * scale
            ok = int(np.sum(vals <= bound))
            lines.append(f"| {label} | {ctrl.upper()} | {k} [{unit}] | {np.median(vals):.4g} | {np.max(vals):.4g} "
                         f"| {ok}/{len(vals)} (bound {bound:g}) |")
    return lines


def dt_lines(dt_table: dict) -> list[str]:
    """The discretisation check: DSC at 1 kHz and 20 kHz, plain and with the lead option."""
    lines = ["", "## Discretisation: DSC at 1 kHz against the same law at 20 kHz", "",
             "Linear plant, ideal feedback, 10 cm sines. The plain law (forward-Euler filters, the derivative "
             "fed forward is the filters' own rate) converges to the continuous law; `controller.dsc.lead` "
             "(off by default) feeds forward the instantaneous slope next to the exact filter update, a delay "
             "compensation of 1.27 at tau = 2 dt.", "",
             "| case | filter | RMS 1 kHz [mm] | RMS 20 kHz [mm] | 1 kHz / 20 kHz |", "|---|---|---|---|---|"]
    for label in paper.DT_CASES:
        for lead in (False, True):
            a, b = dt_table[(label, False, lead)]["rms_error"], dt_table[(label, True, lead)]["rms_error"]
            lines.append(f"| {label} | {'lead (option)' if lead else 'plain (default)'} | {a * 1e3:.4g} "
                         f"| {b * 1e3:.4g} | {a / b:.3f} |")
    return lines


def write_report(out: Path, results: dict, claims: list[paper.Claim], spread: list, elapsed: float,
                 dt_table: dict) -> None:
    lines = ["# pneuservo: the paper's experiments in numbers", "",
             f"Generated by `pneuservo paper` in {elapsed:.1f} s on {platform.node()} "
             f"({platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}), "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", "",
             "Errors are against the true piston position. RMS and max error over the second half of each run "
             "(Fig. 11: after the impulse); steady-state error: mean |e| over the last 10 %.", "",
             "## What the paper claims, measured here", "", "| claim | measured | bound | holds |", "|---|---|---|---|"]
    for c in claims:
        rel = ">=" if c.at_least else "<="
        lines.append(f"| {c.text} | {c.value:.4g} | {rel} {c.bound:g} | {'yes' if c.holds else 'NO'} |")
    lines += spread_lines(spread)
    lines += dt_lines(dt_table)
    for fig in paper.FIGURES:
        lines += ["", f"## {fig.title}", "", f"![{fig.key}]({fig.key}.png)", "",
                  "| case | plant | feedback | controller | RMS [mm] | max [mm] | overshoot [%] | settling [s] "
                  "| steady-state [mm] | effort [bar] | valve switchings | switchings/s |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for case in fig.cases:
            for plant in paper.PLANTS:
                for fb in paper.FEEDBACKS:
                    for ctrl in fig.controllers:
                        m = results[(fig.key, case.label, ctrl, plant, fb)]["metrics"]
                        lines.append(
                            f"| {case.label} | {plant} | {fb} | {ctrl.upper()} | {fmt(m['rms_error'], 1e3)} "
                            f"| {fmt(m['max_error'], 1e3)} | {fmt(m['overshoot'], 100, 2)} "
                            f"| {fmt(m['settling_time'])} | {fmt(m['steady_state_error'], 1e3, 4)} "
                            f"| {fmt(m['effort'], 1e-5)} | {m['valve_switchings']} | {fmt(m['switchings_per_s'], 1.0, 1)} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")


def main(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config, args.overrides)
    out = output_dir(args.out, "--out")
    start = time.perf_counter()
    todo = paper.jobs()
    seeded = paper.seed_jobs()
    dts = paper.dt_jobs()
    floors = paper.floor_jobs()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        done = list(pool.map(_run, [(cfg, j) for j in todo + seeded + dts + floors], chunksize=2))
    n, m, f = len(todo), len(todo) + len(seeded), len(todo) + len(seeded) + len(dts)
    done, spread, dt_done, floor_done = done[:n], [r["metrics"] for r in done[n:m]], done[m:f], done[f:]
    floor_table: dict[tuple[str, str], list[dict]] = {}
    for j, r in zip(floors, floor_done):
        floor_table.setdefault((j.case.label, j.scenario.controller), []).append(r["metrics"])
    results = {key(j): r for j, r in zip(todo, done)}
    table = {k: r["metrics"] for k, r in results.items()}
    dt_table = {paper.dt_key(j): r["metrics"] for j, r in zip(dts, dt_done)}
    claims = paper.claims(table, dt_table) + paper.floor_claims(floor_table)
    for fig in paper.FIGURES:
        plot_figure(out / f"{fig.key}.png", fig, results)
    elapsed = time.perf_counter() - start
    spread_rows = [(j.case.label, j.scenario.controller, j.scenario.seed, m) for j, m in zip(seeded, spread)]
    write_report(out, results, claims, spread_rows, elapsed, dt_table)
    doc = {"elapsed_s": elapsed,
           "claims": [{"text": c.text, "value": c.value, "bound": c.bound, "at_least": c.at_least,
                       "holds": c.holds} for c in claims],
           "runs": [{"figure": k[0], "case": k[1], "controller": k[2], "plant": k[3], "feedback": k[4], **m}
                    for k, m in table.items()],
           "floors": [{"case": k[0], "controller": k[1], "seeds": ms} for k, ms in floor_table.items()],
           "discretisation": [{"case": k[0], "period": paper.FINE_PERIOD if k[1] else cfg.loop.period,
                               "lead": k[2], **m} for k, m in dt_table.items()]}
    (out / "metrics.json").write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False))
    held = sum(c.holds for c in claims)
    print(f"{len(todo)} runs in {elapsed:.1f} s; {held}/{len(claims)} claims hold; report: {out / 'report.md'}")
    for c in claims:
        print(f"  [{'x' if c.holds else ' '}] {c.text}: {c.value:.4g} ({'>=' if c.at_least else '<='} {c.bound:g})")
    return 0
