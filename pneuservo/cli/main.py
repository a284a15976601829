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
}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--config FILE and repeatable --set key.path=value, shared by every subcommand."""
    parser.add_argument("--config", metavar="FILE", help="config file (default: the packaged default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override one config value (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pneuservo", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in SUBCOMMANDS.items():
        mod = importlib.import_module(f"pneuservo.cli.{module}")
        p = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__)
        mod.add_arguments(p)
        p.set_defaults(func=mod.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
