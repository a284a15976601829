"""Run the daemon: the 1 kHz control loop on the configured rig, with its command socket.

On the built-in simulated rig (rig.backend: sim) it needs nothing else; -i/-c (or --serial)
put it on a bus, e.g. next to `pneuservo sim-plant`. It starts disabled unless --enable is
given; `pneuservo ctl` commands it while it runs. At the end it prints every final figure as
one JSON line on stdout and a short summary on stderr (duration, tracking error while enabled,
valve switchings, overruns, faults, recording). SIGTERM or SIGINT (or the end of
--duration) puts the rig in its safe state and exits 0; SIGHUP reloads gains and limits
from the config file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    add_bus_arguments(p)
    p.add_argument("--duration", type=finite, metavar="S", help="stop after S seconds (default: until signalled)")
    p.add_argument("--no-realtime", action="store_true",
                   help="take no real-time measures (SCHED_FIFO, mlockall, ...); the loop still keeps time")
    p.add_argument("--socket", metavar="PATH", help="command socket path (default: daemon.socket)")
    p.add_argument("--enable", action="store_true", help="enable the drive once the rig answers")
    p.add_argument("--trajectory", metavar="SPEC",
                   help="after enabling, run this trajectory relative to the start position "
                        "(e.g. 'sine:amplitude=0.05,frequency=1'; implies --enable)")
    p.add_argument("--record", metavar="PATH",
                   help="record the telemetry of the whole run to PATH, taken relative to telemetry.directory "
                        "(default recordings/) and refused outside it, as for ctl record")


def main(args: argparse.Namespace) -> int:
    from pneuservo.config.loader import load
    from pneuservo.daemon.commands import jsonable
    from pneuservo.daemon.loop import run_loop
    from pneuservo.daemon.summary import human
    from pneuservo.daemon.telemetry import recording_target

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CommandError(f"--duration {args.duration}: must be a positive number of seconds")
    cfg = apply_bus_arguments(load(args.config, args.overrides), args)
    recording = None
    if args.record is not None:  # refused here, before the rig is opened, under ctl record's rule
        try:
            target, create = recording_target(cfg.telemetry.directory, args.record, "")
        except ValueError as exc:
            raise CommandError(f"--record {exc}") from None
        if create:  # here, not in the service after the rig opened: a directory that cannot be is a refusal
            try:
                Path(cfg.telemetry.directory).mkdir(parents=True)
            except OSError as exc:
                raise CommandError(f"--record {args.record}: cannot create telemetry.directory "
                                   f"{cfg.telemetry.directory}: {exc.strerror or exc}") from None
        recording = {"path": str(target), "created": cfg.telemetry.directory if create else None}
    summary: dict = {}
    try:
        return run_loop(cfg, duration=args.duration, realtime=not args.no_realtime, socket=args.socket,
                        enable=args.enable or args.trajectory is not None, trajectory=args.trajectory,
                        record=args.record, config_path=args.config, overrides=tuple(args.overrides),
                        summary=summary, restore_signals=False)
    finally:
        # the run's final figures, also when it stopped on an error; none when the loop never
        # ran (the service could not start: its one line says why, the rig was made safe)
        if "reason" in summary:
            summary["recording"] = recording
            print(json.dumps(jsonable(summary)), flush=True)  # all of them, one JSON line on stdout
            print(human(summary), file=sys.stderr, flush=True)  # the few a user reads
