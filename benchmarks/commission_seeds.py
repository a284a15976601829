"""`pneuservo commission` on issue 14's truth over several noise seeds: the floors, per seed.

    python -m benchmarks.commission_seeds --out DIR                 # seeds 0-3, a few minutes
    python -m benchmarks.commission_seeds --out DIR --seeds 0 --settle-seeds 8

The truth differs from the packaged axis model: mass x1.5, Coulomb and breakaway friction
x1.6, K_v x0.7, regulator lag 45 ms, a 10 N load (an inclination), 10 um position noise and
0.01 bar pressure noise. Each seed (``simulator.seed``: the in-process emulated DSP's noise) is
one `pneuservo commission --no-realtime` as a user runs it, its own process, timed wall clock;
it writes DIR/seedN/ (run.npy, axis.yaml, controller.yaml, report.md/json). The table is read
from those reports: each identified parameter's error against the truth, the excitation's
range against the soft end positions, faults, and the proof on the configured rig (the truth)
with the written model and gains over the proof's noise seeds 0-3.

The settled error after the step is chaotic in the run (where stick-slip stops the piston), so
the proof's worst over four seeds is a draw. Afterwards each seed's written model and gains are
played on the truth over ``--settle-seeds`` more noise seeds (100 up), and, as the reference in
the same run, the configured gains on the same model: the fraction of runs that end over 0.1 mm
and the chance that four seeds all hold. Writes DIR/commission_seeds.json beside the table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

G = 9.80665
TRUTH = {"mass": 1.5, "K_v": 28.0, "coulomb": 12.8, "breakaway": 19.2, "regulator_tau": 0.045, "load": 10.0}
SETS = [f"simulator.nonlinear.cylinder.mass={TRUTH['mass']}", f"simulator.nonlinear.coulomb={TRUTH['coulomb']}",
        f"simulator.nonlinear.breakaway={TRUTH['breakaway']}", f"simulator.nonlinear.K_v={TRUTH['K_v']}",
        f"simulator.nonlinear.regulator_tau={TRUTH['regulator_tau']}",
        f"simulator.nonlinear.alpha={math.asin(-TRUTH['load'] / (TRUTH['mass'] * G))!r}",
        "simulator.sensor.noise=1e-5", "simulator.sensor.pressure_noise=1000"]
# (parameter, floor, relative?) of issue 14: within 10 % (load within 1 N), the lag within 20 %.
IDENT_FLOORS = (("mass", 0.10, True), ("K_v", 0.10, True), ("coulomb", 0.10, True), ("load", 1.0, False),
                ("regulator_tau", 0.20, True), ("breakaway", None, True))
SETTLE_BOUND = 1e-4  # m: the steady-state error floor


def commission(out: Path, seed: int, socket: Path) -> tuple[int, float, str]:
    # Its own command socket: a daemon already on the default one (another user's) refuses a second.
    cmd = [sys.executable, "-m", "pneuservo.cli.main", "commission", "--out", str(out), "--no-realtime",
           "--set", f"simulator.seed={seed}", "--set", f"daemon.socket={socket}"]
    for s in SETS:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "MPLBACKEND": "Agg"})
    return p.returncode, time.perf_counter() - t0, p.stdout + p.stderr


def seed_row(out: Path, seed: int, code: int, wall: float) -> dict:
    doc = json.loads((out / "report.json").read_text())
    row: dict = {"seed": seed, "exit": code, "wall_s": wall, "accepted": doc["accepted"],
                 "refusals": doc["refusals"], "errors": {}, "floors": {}}
    for name, bound, rel in IDENT_FLOORS:
        e = doc["estimates"].get(name)
        v = None if e is None else e["value"]
        err = None if v is None else (v / TRUTH[name] - 1.0 if rel else v - TRUTH[name])
        row["errors"][name] = err
        row["floors"][name] = None if bound is None else (err is not None and abs(err) <= bound)
    data = np.load(out / "run.npy")
    on = data["state"] == data["state"][-1000]  # enabled (the run ends enabled, then disables)
    row["x_range"] = [float(data["x"][on].min()), float(data["x"][on].max())]
    row["faults"] = sorted({int(f) for f in data["fault"] if f})
    rig = doc.get("robustness", {}).get("configured_rig")
    row["truth"] = {r["metric"]: r["worst"] for r in rig["floors"]} if rig else None
    row["truth_holds"] = rig["holds"] if rig else None
    row["gains"] = doc.get("gains", {}).get("chosen")
    return row


def settle_spread(out: Path, seeds: int) -> dict:
    """The written model and gains, and the configured gains on that model, on the truth over
    ``seeds`` noise seeds (100 up): the step's settled error, overshoot and faults."""
    from pneuservo import config as config_mod, robustness
    from pneuservo.config.loader import with_axis_file

    cfg = with_axis_file(config_mod.load(None, SETS), out / "axis.yaml")
    chosen = json.loads((out / "report.json").read_text())["gains"]["chosen"]
    configured = {k: getattr(cfg.controller.mdsc, k) for k in chosen}
    mism = [robustness.Mismatch(name, name, lambda c, g=g: {f"controller.mdsc.{k}": v for k, v in g.items()})
            for name, g in (("written", chosen), ("configured", configured))]
    step, _ = robustness.cases()
    res = robustness.run_case(cfg, mism, step, "mdsc", tuple(range(100, 100 + seeds)))
    spread = {}
    for m in mism:
        sse, os_ = res[m.key].metrics["steady_state_error"], res[m.key].metrics["overshoot"]
        over = float(np.mean(~(sse <= SETTLE_BOUND)))
        spread[m.key] = {"gains": chosen if m.key == "written" else configured,
                         "sse_median_mm": float(np.nanmedian(sse) * 1e3), "sse_worst_mm": float(np.nanmax(sse) * 1e3),
                         "over_0.1mm": over, "p_four_hold": (1.0 - over) ** 4,
                         "overshoot_worst_pct": float(np.nanmax(os_) * 100),
                         "faulted_runs": sum(bool(f) for f in res[m.key].faults)}
    return spread


def fmt(v, spec: str = ".3g", none: str = "-") -> str:
    return none if v is None else format(v, spec)


def table(rows: list[dict]) -> list[str]:
    lines = ["| seed | exit | mass | K_v | Coulomb | load [N] | lag | breakaway | x range [m] | faults | "
             "overshoot [%] | settled [mm] | sine RMS [mm] | floors | wall [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = r["errors"]
        pct = [f"{e[n] * 100:+.1f} %" if e[n] is not None else "-" for n in ("mass", "K_v", "coulomb")]
        t = r["truth"] or {}
        lines.append(
            f"| {r['seed']} | {r['exit']} | {' | '.join(pct)} | {fmt(e['load'], '+.2f')} | "
            f"{fmt(None if e['regulator_tau'] is None else e['regulator_tau'] * 100, '+.1f')} % | "
            f"{fmt(None if e['breakaway'] is None else e['breakaway'] * 100, '+.1f')} % | "
            f"{r['x_range'][0]:.4f}-{r['x_range'][1]:.4f} | {','.join(map(str, r['faults'])) or '-'} | "
            f"{fmt(t.get('overshoot'))} | {fmt(t.get('steady_state_error'))} | {fmt(t.get('rms_error'))} | "
            f"{'hold' if r['all_hold'] else 'FAIL'} | {r['wall_s']:.0f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", default="0,1,2,3", help="simulator.seed values, comma-separated")
    ap.add_argument("--settle-seeds", type=int, default=24, help="noise seeds of the settled-error spread (0: none)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    from pneuservo.config.loader import load

    s = load(None, SETS).safety
    rows = []
    for seed in seeds:
        out = args.out / f"seed{seed}"
        with tempfile.TemporaryDirectory() as tmp:
            code, wall, log = commission(out, seed, Path(tmp) / "commission.sock")
        if not (out / "report.json").exists():
            print(f"seed {seed}: exit {code}, no report:\n{log[-2000:]}", file=sys.stderr)
            return 1
        row = seed_row(out, seed, code, wall)
        row["inside_soft_ends"] = s.x_min < row["x_range"][0] and row["x_range"][1] < s.x_max
        row["all_hold"] = (code == 0 and all(v for v in row["floors"].values() if v is not None)
                           and row["inside_soft_ends"] and not row["faults"] and bool(row["truth_holds"]))
        if args.settle_seeds and (out / "controller.yaml").exists():
            row["settle_spread"] = settle_spread(out, args.settle_seeds)
        rows.append(row)
        print(f"seed {seed}: exit {code} in {wall:.0f} s", flush=True)
    lines = [f"Issue 14's truth, `pneuservo commission --no-realtime`, simulator.seed {args.seeds}: identified "
             "against the truth (floors: mass, K_v, Coulomb 10 %, load 1 N, lag 20 %), the enabled piston's range "
             f"(soft ends {s.x_min}-{s.x_max} m), and the proof on the truth with the written model and gains, "
             "worst over noise seeds 0-3 (floors: overshoot 5 %, settled 0.1 mm, sine 0.5 mm).", ""] + table(rows)
    if any("settle_spread" in r for r in rows):
        lines += ["", f"The settled error over {args.settle_seeds} more noise seeds (100 up) on the truth, the written "
                  "model with its gains and with the configured gains (the reference, same runs):", "",
                  "| seed | gains | k1, k2, k3 | settled median [mm] | worst [mm] | runs over 0.1 mm | "
                  "P(4 seeds hold) | overshoot worst [%] | faulted runs |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            for name, v in r.get("settle_spread", {}).items():
                lines.append(f"| {r['seed']} | {name} | {', '.join(f'{g:.4g}' for g in v['gains'].values())} | "
                             f"{v['sse_median_mm']:.3f} | {v['sse_worst_mm']:.3f} | {v['over_0.1mm']:.0%} | "
                             f"{v['p_four_hold']:.2f} | {v['overshoot_worst_pct']:.2f} | {v['faulted_runs']} |")
    walls = [r["wall_s"] for r in rows]
    lines += ["", f"Wall time per command: median {np.median(walls):.0f} s, max {max(walls):.0f} s "
              f"(1-min load average {os.getloadavg()[0]:.1f} at the end). Seeds holding every floor: "
              f"{sum(r['all_hold'] for r in rows)} of {len(rows)}."]
    print("\n".join(lines))
    (args.out / "commission_seeds.json").write_text(json.dumps({"rows": rows, "load_end": os.getloadavg()},
                                                               indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
