"""Tune PID, DSC and MDSC gains on the identified model and the nonlinear plant; write a controller YAML.

The model is the config's axis model, or --model FILE over it (an axis file, e.g. what
`pneuservo identify --out` wrote). The result goes to --out only, never to the live config. With --acceptance, the
control core's acceptance scenarios (the `pneuservo paper` runs) are played with the default
and the tuned gains and compared.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import yaml

from pneuservo import config as config_mod
from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.commission import acceptance, tune
from pneuservo.config.loader import load_section, with_axis_file
from pneuservo.config.schema import ControllerConfig
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--model", metavar="FILE.yaml", help="an axis file (axis: {...}, what identify --out writes) "
                                                       "over the config's axis model")
    p.add_argument("--controllers", default="pid,dsc,mdsc", help="comma-separated laws to tune")
    p.add_argument("--out", required=True, metavar="FILE.yaml", help="where the controller section is written")
    p.add_argument("--kind", choices=["pid", "dsc", "mdsc"], help="controller.kind written (default: the configured)")
    p.add_argument("--quick", action="store_true", help="a small search for tests (under 30 s)")
    p.add_argument("--generations", type=int, help="search generations (default 6, quick 1)")
    p.add_argument("--population", type=int, help="candidates per generation (default 6, quick 3)")
    p.add_argument("--draws", type=int, help="linear-plant models per case: the model and draws - 1 Monte Carlo "
                                             "draws (default 2, quick 1)")
    p.add_argument("--seeds", type=int, help="sensor-noise seeds 0..n-1 of the nonlinear runs (default 3)")
    p.add_argument("--spread", type=finite, default=0.2, help="relative std of the model's A, B, C, K1 (default 0.2)")
    p.add_argument("--no-nonlinear", action="store_true", help="score on the linear plant only")
    p.add_argument("--acceptance", action="store_true",
                   help="compare default and tuned gains on paper.jobs() and the claims over paper.SEEDS")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seed", type=int, default=0)


def load_model(cfg, path: str | None):
    return with_axis_file(cfg, path) if path else cfg


def settings(args: argparse.Namespace) -> tune.Settings:
    q = args.quick
    s = tune.Settings(generations=args.generations if args.generations is not None else (1 if q else 6),
                      population=args.population or (3 if q else 6),
                      draws=args.draws if args.draws is not None else (1 if q else 2), spread=args.spread,
                      seeds=tuple(range(args.seeds if args.seeds is not None else 3)),
                      nonlinear=not (args.no_nonlinear or q), seed=args.seed)
    if q:  # the sine, step and disturbance families, shortened: the test of the machinery, not a tuning
        s = dataclasses.replace(s, figures=tuple(f for f in s.figures if f.key in ("fig3", "fig5", "model")),
                                duration=0.6)
    if s.generations < 0 or s.population < 1 or s.draws < 1 or not s.seeds or not 0 <= s.spread < 1:
        raise CommandError("--generations >= 0, --population >= 1, --draws >= 1, --seeds >= 1 and 0 <= --spread < 1")
    return s


def main(args: argparse.Namespace) -> int:
    cfg = load_model(config_mod.load(args.config, args.overrides), args.model)
    kinds = [k.strip() for k in args.controllers.split(",") if k.strip()]
    for k in kinds:
        if k not in tune.SPACES:
            raise CommandError(f"--controllers: {k!r} is not tunable (known: {', '.join(tune.SPACES)})")
    out = Path(args.out)
    if args.config and out.resolve() == Path(args.config).resolve():
        raise CommandError("--out must not be the live config")
    s = settings(args)
    start = time.perf_counter()
    m = cfg.axis.linear()
    print(f"model: A={m.A:.5g} B={m.B:.5g} C={m.C:.5g} K1={m.K1:.5g}; spread {s.spread:.0%}, {s.draws} models per "
          f"linear case{f' + nonlinear plant over seeds {list(s.seeds)}' if s.nonlinear else ''}; "
          f"{s.generations} x {s.population} candidates per law")
    results = {}
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        base = tune.baseline(cfg, s, pool)
        print(f"baseline: {sum(len(r) for r in base.runs.values())} runs of the configured gains "
              f"in {time.perf_counter() - start:.1f} s")
        for k in sorted(kinds, key=tune.ORDER.index):  # the claims' dependencies
            r = tune.search(cfg, k, s, pool, log=print, base=base)
            r.robustness = tune.robustness(cfg, k, r.gains, s, n=4 if args.quick else 12, pool=pool)
            if r.robustness["mean"] >= 0.0 and r.cost < 0.0:
                # Better on the draws it was tuned on, not on fresh ones: an overfit. Keep the configured.
                r.robustness["kept"] = f"tuned gains not better on fresh draws (J {r.robustness['mean']:+.4f}, " \
                                       f"{r.evaluations} candidates tried): the configured gains are written"
                r.gains, r.cost = cfg.controller.gains(k), 0.0
                base.current[k] = base.configured[k]
            results[k] = r
        # J is relative to each law's own configured gains: it does not rank the laws.
        best = args.kind or (cfg.controller.kind if cfg.controller.kind in results else kinds[0])
        section = tune.controller_section(cfg, results, best)
        lines = report(results)
        if args.acceptance:
            tuned_cfg = dataclasses.replace(cfg, controller=load_section(ControllerConfig, section, "tuned", "controller"))
            acc = acceptance.acceptance(cfg, tuned_cfg, pool)
            lines += acceptance_lines(acc)
    header = f"# pneuservo tune: {', '.join(kinds)}; kind {best}. Not the live config: merge it by hand.\n"
    out.write_text(header + yaml.safe_dump({"controller": section}, sort_keys=False))
    lines.append(f"wrote {out} (controller.kind = {best}) in {time.perf_counter() - start:.1f} s")
    print("\n".join(lines))
    return 0


def report(results: dict) -> list[str]:
    lines = []
    for k, r in results.items():
        g = {f.name: getattr(r.gains, f.name) for f in dataclasses.fields(r.gains) if f.name in tune.SPACES[k]}
        rb = r.robustness
        lines.append(f"{k}: J = {r.cost:+.4f} (terms x{math.exp(r.cost):.3f} of the configured gains') after "
                     f"{r.evaluations} candidates ({r.rejected} rejected by a claim or divergence); " + ", ".join(f"{n}={v:.4g}" for n, v in g.items()))
        if r.broke:
            lines.append("  rejected for: " + "; ".join(f"{t} ({n})" for t, n in sorted(r.broke.items(), key=lambda x: -x[1])))
        if rb:
            lines.append(f"  Monte Carlo, {rb['draws']} fresh draws at {rb['spread']:.0%} spread: J mean "
                         f"{rb['mean']:+.4f}, worst {rb['worst']:+.4f}, better than configured on {rb['better']}; "
                         f"diverged {rb['diverged']} (configured: {rb['diverged_configured']})")
            if "kept" in rb:
                lines.append(f"  {rb['kept']}")
        lyap = r.lyapunov()
        if lyap:
            b, conds = lyap
            lines.append(f"  Lyapunov sufficient conditions ({'c' if k == 'mdsc' else 'b'} = {b:.4g}; conservative):")
            lines += [f"    [{'x' if c.holds else ' '}] {c.text}" for c in conds]
    return lines


def acceptance_lines(acc: dict) -> list[str]:
    lines = ["acceptance scenarios (paper.jobs, seed 0), RMS error [mm], default -> tuned:",
             "| figure | case | law | plant | feedback | default | tuned |", "|---|---|---|---|---|---|---|"]
    for fig, case, kind, plant, fb, a, b in acc["rows"]:
        lines.append(f"| {fig} | {case} | {kind} | {plant} | {fb} | {a * 1e3:.3f} | {b * 1e3:.3f} |")
    held = {n: sum(c.holds for c in acc["claims"].get(n, [])) for n in ("default", "tuned")}
    total = len(acc["claims"].get("default", []))
    lines.append("| law | runs | tuned better | geometric mean tuned/default | claims holding default/tuned |")
    lines.append("|---|---|---|---|---|")
    for kind, n, wins, gm in acceptance.summarise(acc["rows"]):
        lines.append(f"| {kind} | {n} | {wins} | {gm:.3f} | {held['default']}/{total} -> {held['tuned']}/{total} |")
    for name in ("default", "tuned"):
        cs = acc["claims"].get(name, [])
        lines.append(f"control-core claims with {name} gains (seed 0): {held[name]}/{len(cs)} hold")
        lines += [f"  [{'x' if c.holds else ' '}] {c.text}: {c.value:.4g}" for c in cs]
    seeds = acc.get("seeds", {})
    if seeds.get("default"):
        lines.append("claims holding per sensor-noise seed (nonlinear runs; the tuning used the first --seeds):")
        lines.append("| seed | " + " | ".join("mean" if k == tune.MEAN else str(k) for k in seeds["default"]) + " |")
        lines.append("|---|" + "---|" * len(seeds["default"]))
        for name in ("default", "tuned"):
            lines.append(f"| {name} | " + " | ".join(f"{sum(c.holds for c in cs)}/{len(cs)}"
                                                    for cs in seeds[name].values()) + " |")
    return lines
