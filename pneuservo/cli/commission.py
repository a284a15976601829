"""Commission a new axis: excite it, identify its physics, write the axis model, tune, prove.

On the configured rig (the in-process emulated DSP by default, a bus with -i/-c, a serial
line with --serial) the excitation runs through the daemon's own loop with the supervisor
active; with --recording an earlier run's telemetry is used instead. Writes into --out: the
excitation (excitation.csv), the run (run.npy), the fit report (report.md, report.json,
fit.png) and, only when the fit is accepted, the axis model (axis.yaml) that `axis.file`
reads and MDSC's gains tuned on it (controller.yaml, the daemon's controller section). A
faulted run, a degenerate fit or too wide an interval ends with exit 1, one line per reason,
and neither file (docs/commissioning.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from pneuservo import config as config_mod
from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.commission import gains, procedure, prove, report
from pneuservo.config.loader import with_axis_file
from pneuservo.daemon.faultlog import write_atomic
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    add_bus_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the run, the report and axis.yaml")
    p.add_argument("--recording", metavar="FILE.npy", help="identify from this daemon recording instead of a run")
    p.add_argument("--no-realtime", action="store_true", help="on the in-process sim: run in simulated time")
    p.add_argument("--no-tune", action="store_true", help="keep the configured MDSC gains (written to controller.yaml)")
    p.add_argument("--no-prove", action="store_true", help="write the model and gains without the robustness verdict")
    p.add_argument("--margin", type=finite, default=0.02, help="kept clear of each soft end position [m] (default 0.02)")


def main(args: argparse.Namespace) -> int:
    cfg = apply_bus_arguments(config_mod.load(args.config, args.overrides), args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out}: not a directory")
    out.mkdir(parents=True, exist_ok=True)
    axis_file, gains_file = out / "axis.yaml", out / "controller.yaml"
    for old in (axis_file, gains_file):
        if old.exists():
            old.unlink()  # an earlier run's model must not look like this run's
    if args.recording:
        data, source = procedure.load_recording(args.recording), args.recording
    else:
        data, source = procedure.run_excitation(cfg, out, args.margin, not args.no_realtime), str(out / "run.npy")
    rec = procedure.to_recording(cfg, data)
    ident = procedure.identify(rec, procedure.known_from(cfg.axis))
    verdict = procedure.judge(ident)
    doc = report.write(out, source, cfg.axis, ident, verdict)
    if not verdict.ok:
        for line in verdict.refusals:
            print(f"commission: {line}")
        print(f"commission: no model written; the fit report is {out / 'report.md'}")
        return 1
    frag = procedure.axis_fragment(ident)
    write_atomic(axis_file, (f"# pneuservo commission: identified from {source}\n"
                             + yaml.safe_dump(frag, sort_keys=False)).encode(), mode=0o644)
    # The file's keys over the configured axis model: through axis.file the config's own axis
    # keys (the packaged default gives them all) would win and the proof would be on the prior.
    model_cfg = with_axis_file(cfg, axis_file.resolve())
    tuned = gains.tune(model_cfg, ident, factors=(1.0,) if args.no_tune else gains.FACTORS)
    write_atomic(gains_file, (f"# pneuservo commission: MDSC gains {gains.describe(tuned)}\n"
                              + yaml.safe_dump(gains.fragment(tuned), sort_keys=False)).encode(), mode=0o644)
    report.write_gains(out, doc, tuned)
    print(f"gains: {gains.describe(tuned)}")
    if args.no_prove:
        print(f"wrote {axis_file}, {gains_file} and {out / 'report.md'}")
        return 0
    proved_cfg = gains.with_gains(model_cfg, tuned)
    verdict_doc = prove.prove(proved_cfg, ident, on_sim=cfg.rig.backend == "sim")
    report.write_verdict(out, doc, verdict_doc, proved_cfg)
    for key, v in verdict_doc.items():
        figures = ", ".join(f"{r['case']} {r['metric']} {r['worst']:.3g} {r['unit']}" if r["worst"] is not None
                            else f"{r['case']} {r['metric']} diverged" for r in v["floors"])
        print(f"{'holds' if v['holds'] else 'FAILS'}: {v['label']}: {figures}"
              + (f"; faults {', '.join(v['faults'])}" if v["faults"] else ""))
    print(f"wrote {axis_file}, {gains_file} and {out / 'report.md'}")
    return 0
