"""Bode plot and margins: the model (or --model FILE) against a recording's ETFE, and each loop.

Writes a PNG (--png) and prints the text report (also written beside the PNG as .txt).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pneuservo import config as config_mod
from pneuservo.cli.main import add_config_arguments
from pneuservo.cli.tune import load_model
from pneuservo.commission import frequency, identify
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("recording", nargs="?", help="CSV or daemon recording for the empirical transfer function")
    p.add_argument("--model", metavar="FILE.yaml", help="an axis file (axis: {...}, what identify --out writes) over the config's axis model")
    p.add_argument("--png", metavar="FILE.png", help="write the plot here")


def main(args: argparse.Namespace) -> int:
    cfg = load_model(config_mod.load(args.config, args.overrides), args.model)
    data = None
    if args.recording:
        try:
            data = frequency.etfe(identify.load_recording(args.recording))
        except (OSError, ValueError) as exc:
            raise CommandError(str(exc).splitlines()[0]) from None
    c = cfg.axis.linear()
    gains = {k: cfg.controller.gains(k) for k in ("pid", "dsc", "mdsc")}
    lines, _ = frequency.report(c, gains, cfg.loop.period, data)
    print("\n".join(lines))
    if args.png:
        frequency.plot(args.png, c, gains, cfg.loop.period, data, args.recording or "model")
        Path(args.png).with_suffix(".txt").write_text("\n".join(lines) + "\n")
    return 0
