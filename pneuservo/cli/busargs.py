"""The bus arguments every bus-opening command shares, as python-can's own tools have them.

``-i/--interface`` and ``-c/--channel`` override the configured CAN bus (and select the CAN
backend), ``-b/--bitrate`` adds a bitrate, ``--serial URL`` selects the serial backend on a
pyserial URL or device path.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import TYPE_CHECKING

from pneuservo.errors import CommandError

if TYPE_CHECKING:  # the schema imports every controller: not needed to build the parser
    from pneuservo.config.schema import Config


def add_bus_arguments(parser: argparse.ArgumentParser, serial: bool = True) -> None:
    group = parser.add_argument_group("bus", "override the configured link (rig.can / rig.serial)")
    group.add_argument("-i", "--interface", metavar="NAME",
                       help="python-can interface, e.g. socketcan, virtual, udp_multicast")
    group.add_argument("-c", "--channel", metavar="CHANNEL",
                       help="python-can channel, e.g. vcan0 or a multicast group")
    group.add_argument("-b", "--bitrate", type=int, metavar="BPS", help="CAN bitrate [bit/s]")
    if serial:
        group.add_argument("--serial", metavar="URL", help="serial link: device path or pyserial URL")


def apply_bus_arguments(cfg: Config, args: argparse.Namespace) -> Config:
    """The config with the command line's bus choice applied (a new Config; cfg is frozen)."""
    rig = cfg.rig
    can_given = args.interface is not None or args.channel is not None or args.bitrate is not None
    serial = getattr(args, "serial", None)
    if can_given and serial is not None:
        raise CommandError("give either -i/-c/-b (CAN) or --serial, not both")
    if can_given:
        can = rig.can
        options = dict(can.options)
        if args.bitrate is not None:
            if args.bitrate <= 0:
                raise CommandError(f"--bitrate must be > 0, got {args.bitrate}")
            options["bitrate"] = args.bitrate
        can = dataclasses.replace(can, interface=args.interface or can.interface,
                                  channel=args.channel or can.channel, options=options)
        rig = dataclasses.replace(rig, backend="can", can=can)
    elif serial is not None:
        rig = dataclasses.replace(rig, backend="serial", serial=dataclasses.replace(rig.serial, url=serial))
    else:
        return cfg
    return dataclasses.replace(cfg, rig=rig)
