"""Validate a config file and print the derived model and the stability conditions.

Exits non-zero on an invalid file, with one line naming the file, the key and the reason:
gains that break a stability condition checkable at the loop period (k_i dt < 1, and
(k3 + D_max/eps) dt < 1 for MDSC) are refused unless forced (--force, or controller.force:
true in the file), and then reported on stderr as a warning. The Lyapunov conditions of
the paper are sufficient and conservative: reported, never enforced.
"""

from __future__ import annotations

import argparse
import math
import sys

from pneuservo import config as config_mod
from pneuservo.model import discrete_conditions, lyapunov_conditions, unstable


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", help="config file (default: the packaged default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    p.add_argument("--force", action="store_true",
                   help="accept gains that break the checkable stability conditions (controller.force)")


def main(args: argparse.Namespace) -> int:
    overrides = [*args.overrides, *(["controller.force=true"] if args.force else [])]
    cfg = config_mod.load(args.file, overrides)
    c = cfg.axis.linear()
    source = "axis.coefficients" if cfg.axis.coefficients is not None else "the axis model, eqs 14-16"
    if cfg.axis.file:
        source += f", filled from {cfg.axis.file}"
    print(f"{args.file or config_mod.DEFAULT_CONFIG}: valid")
    print(f"plant model (from {source}): x = K1/(A s^3 + B s^2 + C s) u - K2/(A s^3 + B s^2 + C s) Fw")
    print(f"  A  = {c.A:.4g}   B = {c.B:.4g}   C = {c.C:.4g}   K1 = {c.K1:.4g}   K2 = {c.K2:.4g}")
    wn = c.natural_frequency
    print(f"  natural frequency sqrt(C/A) = {wn:.2f} rad/s ({wn / (2 * math.pi):.2f} Hz), damping {c.damping:.3f}")
    print(f"  velocity gain K1/C = {c.velocity_gain * 1e5:.3f} m/s per bar, lambda = K1/A = {c.lam:.4g}")
    print(f"controller: {cfg.controller.kind}, loop period {cfg.loop.period * 1e3:g} ms")
    dt = cfg.loop.period
    for kind, label in (("dsc", "DSC, eqs 38-39"), ("mdsc", "MDSC, eqs 47-48, mu = 1")):
        g = cfg.controller.gains(kind)
        conds = discrete_conditions(kind, g, dt)
        held = sum(cd.holds for cd in conds)
        print(f"Stability conditions at the loop period ({kind.upper()}, enforced): {held}/{len(conds)} hold")
        for cd in conds:
            print(f"  [{'x' if cd.holds else ' '}] {cd.text}")
        why = unstable(kind, g, dt)
        if why:
            print(f"pneuservo check-config: warning: controller.{kind} {why}: accepted because forced",
                  file=sys.stderr)
        b, conds = lyapunov_conditions(kind, g.k1, g.k2, g.k3, g.tau2, g.tau3)
        name = "c" if kind == "mdsc" else "b"
        held = sum(cd.holds for cd in conds)
        void = ": void, the loop period breaks the conditions above" if why else ""
        print(f"Lyapunov sufficient conditions ({label}), {name} = {b:g}: {held}/{len(conds)} hold "
              f"in continuous time{void}")
        for cd in conds:
            print(f"  [{'x' if cd.holds else ' '}] {cd.text}")
    print("(sufficient, conservative conditions: reported, never enforced)")
    return 0
