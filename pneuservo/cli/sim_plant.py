"""Run the emulated DSP and its simulated plant as a process, on a bus or a serial port.

It streams sensor frames at 1 kHz on its own clock and obeys command frames, exactly as
the rig's DSP does (hal.sim). The link is the configured one (rig.backend can or serial;
'sim' means CAN here), overridden by -i/-c/-b or --serial URL; --serial-pty creates a pty
pair and prints the path a client connects to. SIGTERM or SIGINT stops it cleanly; on exit
it prints a one-line JSON summary (ticks, watchdog trips, dropped frames, final outputs).
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import math
import os
import sys
import tty
from typing import TYPE_CHECKING

from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.errors import CommandError, RigError

if TYPE_CHECKING:  # imported when run, not when the CLI builds its parser
    from hal.link import Link


PTMX = "/dev/ptmx"  # opening it creates a pty pair; the DSP keeps the master end


def pty_slave(link: "Link") -> tuple[str, int]:
    """The slave path of the pty whose master ``link`` opened, unlocked and held open in raw mode.

    os.openpty() would give the same pair, but pyserial can only open a path, so the DSP
    opens /dev/ptmx itself. Holding the slave open keeps the master readable before a client
    connects, and raw mode keeps the line discipline from echoing frames back to the DSP.
    """
    fd = link.fileno()
    if fd is None:
        raise RigError("--serial-pty: the serial link has no file descriptor")
    libc = ctypes.CDLL(None, use_errno=True)
    libc.ptsname.restype = ctypes.c_char_p
    if libc.grantpt(fd) != 0 or libc.unlockpt(fd) != 0:
        raise RigError(f"--serial-pty: cannot unlock the pty: {os.strerror(ctypes.get_errno())}")
    path = libc.ptsname(fd).decode()
    slave = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(slave)
    return path, slave


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    add_bus_arguments(p)
    p.add_argument("--serial-pty", action="store_true", help="create a pty pair and serve on it (prints the path)")
    p.add_argument("--duration", type=finite, metavar="S", help="stop after S seconds (default: run until signalled)")
    p.add_argument("--seed", type=int, help="plant and injection seed (default: simulator.seed)")
    p.add_argument("--realtime", type=int, metavar="PRIO", help="run under SCHED_FIFO at this priority (1-99)")
    p.add_argument("--events", metavar="FILE",
                   help="write the DSP's injections, state changes and safe requests to FILE (JSON lines)")
    p.add_argument("--inject-stdin", action="store_true",
                   help="take injections from stdin, one a line: KIND[:MAGNITUDE[:DURATION[:FREQUENCY]]] "
                        "(the bench's hand on the DSP, not a bus message)")
    p.add_argument("--watch-voltage", type=float, default=math.nan, metavar="V",
                   help="count the periods the DSP applies exactly V (a bench attack's forged command)")


def main(args: argparse.Namespace) -> int:
    from hal.drivers import open_link
    from hal.sim.dsp import EmulatedDSP
    from hal.sim.server import serve, set_realtime
    from pneuservo.config.loader import load

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CommandError(f"--duration {args.duration}: must be a positive number of seconds")
    if args.serial_pty and (args.serial or args.interface or args.channel):
        raise CommandError("--serial-pty cannot be combined with --serial or -i/-c")
    cfg = apply_bus_arguments(load(args.config, args.overrides), args)
    if args.realtime is not None:
        set_realtime(args.realtime)
    rig = cfg.rig
    if args.serial_pty:
        rig = dataclasses.replace(rig, backend="serial", serial=dataclasses.replace(rig.serial, url=PTMX))
    elif rig.backend == "sim":
        rig = dataclasses.replace(rig, backend="can")  # a process needs a bus: the configured CAN one
    cfg = dataclasses.replace(cfg, rig=rig)
    try:
        events = open(args.events, "w", encoding="utf-8") if args.events else None
    except OSError as exc:
        raise CommandError(f"--events {args.events}: {exc.strerror}") from None
    dsp = EmulatedDSP(cfg, seed=args.seed)
    link = open_link(rig, role="dsp")
    slave = -1
    try:
        if args.serial_pty:
            path, slave = pty_slave(link)
            where = f"serial pty {path}"
            print(f"pty: {path}", flush=True)
        elif rig.backend == "serial":
            where = f"serial {rig.serial.url}"
        else:
            where = f"CAN {rig.can.interface}:{rig.can.channel}"
        print(f"sim-plant: serving on {where}, node {rig.can.node_id}", file=sys.stderr, flush=True)
        summary = serve(dsp, link, args.duration, events, args.watch_voltage,
                        sys.stdin.fileno() if args.inject_stdin else None)
    finally:
        link.close()
        if events is not None:
            events.close()
        if slave >= 0:
            os.close(slave)
    from pneuservo.daemon.commands import jsonable

    print(json.dumps(jsonable(summary), allow_nan=False), flush=True)  # null, never a bare NaN
    return 0
