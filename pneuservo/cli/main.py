"""The ``pneuservo`` command: one module per subcommand, each with add_arguments and main."""

from __future__ import annotations

import argparse
import importlib
import sys

from pneuservo.errors import PneuservoError

# name -> module under pneuservo.cli, imported only when chosen.
SUBCOMMANDS = {
    "simulate": "simulate",
    "paper": "paper",
    "check-config": "check_config",
    "sim-plant": "sim_plant",
    "identify": "identify",
    "tune": "tune",
    "bode": "bode",
    "ctl": "ctl",
    "run": "run",
    "plot": "plot",
    "view": "view",
}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--config FILE and repeatable --set key.path=value, shared by every subcommand."""
    parser.add_argument("--config", metavar="FILE", help="config file (default: the packaged default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override one config value (repeatable)")


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named on the command line, if any (the first word that is one)."""
    return next((a for a in argv if a in SUBCOMMANDS), None)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """Only the chosen subcommand's module is imported, so one command's imports never cost
    (or break) another; the full listing for --help imports them all."""
    parser = argparse.ArgumentParser(
        prog="pneuservo", description="Real-time DSC/MDSC position control of a pneumatic cylinder servo.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = _chosen(argv)
    for name, module in SUBCOMMANDS.items():
        if chosen is not None and name != chosen:
            sub.add_parser(name)
            continue
        mod = importlib.import_module(f"pneuservo.cli.{module}")
        p = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(func=mod.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PneuservoError as exc:
        if args.debug:
            raise
        print(f"pneuservo {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
