"""Identify K1/(A s^3 + B s^2 + C s) (and K2 when a force is recorded) from an excitation run.

RECORDING is a `pneuservo simulate` CSV (t,x_ref,x,u[,Fw]) or a daemon recording. With
--simulate instead, the excitation run is played on the offline simulator first (a multisine
reference under the PID, inside the stroke) and can be saved with --record; with --rig it is
played on the configured rig by the daemon's loop and recorded to --record. --out writes
an axis file, the config fragment axis: {...} with the identified coefficients (and the
regulator lag the frequency fit finds), never the live config: name it in a config as
axis.file, or pass it to tune/bode --model.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import yaml

from pneuservo import config as config_mod
from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.commission import frequency, identify
from pneuservo.commission.excitation import Excitation, record, rig_run, stroke_of, write_profile
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("recording", nargs="?", help="CSV or daemon recording (omit with --simulate)")
    p.add_argument("--simulate", choices=["linear", "nonlinear"], help="record an excitation run on this plant first")
    p.add_argument("--rig", action="store_true",
                   help="perform the excitation run on the configured rig through the daemon's loop (needs --record)")
    p.add_argument("--write-profile", metavar="FILE.csv",
                   help="only write the excitation as a t,x profile (for pneuservo ctl trajectory profile:file=...)")
    p.add_argument("--no-realtime", action="store_true", help="with --rig on the in-process sim: simulated time")
    p.add_argument("--amplitude", type=finite, default=0.02, help="excitation peak [m] (default 0.02)")
    p.add_argument("--f0", type=finite, default=0.5, help="lowest excitation line [Hz]")
    p.add_argument("--f1", type=finite, default=25.0, help="highest excitation line [Hz]")
    p.add_argument("--duration", type=finite, default=10.0, help="excitation run [s] (default 10)")
    p.add_argument("--noise", type=finite, help="position noise of the simulated run [m RMS]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", metavar="FILE.csv", help="save the simulated excitation run")
    p.add_argument("--holdout", type=finite, default=0.3, help="fraction of the record held out (default 0.3)")
    p.add_argument("--segment", type=finite, default=2.0, help="simulation segment [s] (default 2)")
    p.add_argument("--method", choices=["time", "frequency"], default="time",
                   help="time: output error on u -> x (default; exact for a linear axis); frequency: fit to the "
                        "closed-loop ETFE with an actuator lag (the nonlinear rig, at a large --amplitude)")
    p.add_argument("--no-lag", action="store_true", help="with --method frequency: fit no actuator lag")
    p.add_argument("--out", metavar="FILE.yaml", help="write an axis file (axis: {coefficients, regulator_tau}) here")
    p.add_argument("--bode", metavar="FILE.png", help="Bode plot: model vs ETFE, and the loops")


def main(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config, args.overrides)
    if args.write_profile:
        exc = Excitation(amplitude=args.amplitude, f0=args.f0, f1=args.f1, duration=args.duration)
        exc.check_stroke(stroke_of(cfg))
        write_profile(exc, args.write_profile, cfg.loop.period)
        print(f"wrote {args.write_profile}: {exc.spec()}")
        return 0
    if (bool(args.recording) + bool(args.simulate) + bool(args.rig)) != 1:
        raise CommandError("give one of RECORDING, --simulate PLANT or --rig")
    if args.rig and not args.record:
        raise CommandError("--rig needs --record PATH (the daemon's recording of the run)")
    if not 0.05 <= args.holdout <= 0.5:
        raise CommandError(f"--holdout {args.holdout}: must be in [0.05, 0.5]")
    if args.simulate:
        exc = Excitation(amplitude=args.amplitude, f0=args.f0, f1=args.f1, duration=args.duration)
        run = record(cfg, exc, args.simulate, args.noise, args.seed)
        d = run.data
        if args.record:
            cols = ("t", "x_ref", "x", "u", "Fw")
            np.savetxt(args.record, np.column_stack([d[c] for c in cols]), delimiter=",",
                       header=",".join(cols), comments="", fmt="%.9g")
        rec = identify.from_columns(d, f"simulated {args.simulate} plant, {exc.spec()}")
    else:
        if args.rig:
            exc = Excitation(amplitude=args.amplitude, f0=args.f0, f1=args.f1, duration=args.duration)
            rig_run(cfg, exc, args.record, str(Path(args.record).with_suffix(".profile.csv")), not args.no_realtime)
            args.recording = args.record
        try:
            rec = identify.load_recording(args.recording)
        except (OSError, ValueError) as exc:
            raise CommandError(str(exc).splitlines()[0]) from None
    prior = cfg.axis.linear()
    try:
        if args.method == "frequency":
            fit = frequency.identify_frequency(rec, prior, args.holdout, args.segment, lag=not args.no_lag)
        else:
            fit = identify.identify(rec, prior, args.holdout, args.segment)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    why = identify.degenerate(fit)
    if why:
        raise CommandError(f"the fit is degenerate, nothing written: {why}")
    print(f"recording: {rec.source}, {rec.x.size} samples at {1 / rec.dt:.0f} Hz")
    lines = identify.report(fit, prior, "prior")
    gains = {k: cfg.controller.gains(k) for k in ("pid", "dsc", "mdsc")}
    data = frequency.etfe(rec)
    lines += frequency.report(fit.coefficients, gains, cfg.loop.period, data)[0]
    print("\n".join(lines))
    if args.bode:
        frequency.plot(args.bode, fit.coefficients, gains, cfg.loop.period, data, f"identified: {rec.source}")
        Path(args.bode).with_suffix(".txt").write_text("\n".join(lines) + "\n")
    if args.out:
        co = fit.coefficients
        axis: dict = {"coefficients": {k: float(getattr(co, k)) for k in ("A", "B", "C", "K1", "K2")}}
        if fit.tau_r:  # the regulator lag the frequency fit found beside the paper's model
            axis["regulator_tau"] = float(fit.tau_r)
        doc = {"axis": axis}  # an axis file: axis.file in a config, or tune/bode --model
        head = "".join(f"# {line}\n" for line in lines[: len(fit.ratios) + 4])
        Path(args.out).write_text(f"# pneuservo identify: {rec.source}\n{head}" + yaml.safe_dump(doc, sort_keys=False))
        print(f"wrote {args.out}")
    return 0
