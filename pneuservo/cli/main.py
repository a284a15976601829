"""The ``pneuservo`` command: one module per subcommand, each with add_arguments and main."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import sys
from pathlib import Path

from pneuservo.errors import CommandError, PneuservoError

# name -> module under pneuservo.cli, imported only when chosen.
SUBCOMMANDS = {
    "simulate": "simulate",
    "paper": "paper",
    "robustness": "robustness",
    "check-config": "check_config",
    "sim-plant": "sim_plant",
    "identify": "identify",
    "tune": "tune",
    "commission": "commission",
    "bode": "bode",
    "ctl": "ctl",
    "run": "run",
    "plot": "plot",
    "view": "view",
}


def version() -> str:
    from pneuservo import __version__

    return __version__


def plain(text: str) -> str:
    """A docstring as help text: reST/Markdown literals (``x``, `x`) shown as plain x."""
    return re.sub(r"``([^`]*)``|`([^`]*)`", lambda m: m.group(1) if m.group(1) is not None else m.group(2), text)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--config FILE and repeatable --set key.path=value, shared by every subcommand."""
    parser.add_argument("--config", metavar="FILE", help="config file (default: the packaged default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override one config value (repeatable)")


def finite(text: str) -> float:
    """An argparse type: a finite float. ``float`` alone takes "nan" and "inf", which would reach
    the daemon as JSON null (strict JSON has no such numbers) and be refused as "got None"."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return value


def output_file(path: str | Path, option: str) -> Path:
    """An output file the command will write: its directory must exist and be writable, checked
    before any work is done; CommandError in one line otherwise."""
    path = Path(path)
    parent = path.parent
    if not parent.is_dir():
        raise CommandError(f"{option} {path}: no directory {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CommandError(f"{option} {path}: directory {parent} is not writable")
    if path.is_dir():
        raise CommandError(f"{option} {path}: is a directory, expected a file name")
    return path


def output_dir(path: str | Path, option: str) -> Path:
    """An output directory, created if missing (with its parents); CommandError in one line if it
    cannot be created or written."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"{option} {path}: cannot create it: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise CommandError(f"{option} {path}: directory is not writable")
    return path


class OneLineParser(argparse.ArgumentParser):
    """argparse's refusal in one line, like every other refusal here: the usage block it prints
    by default is what --help is for. Subparsers inherit the class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named on the command line, if any (the first word that is one)."""
    return next((a for a in argv if a in SUBCOMMANDS), None)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """Only the chosen subcommand's module is imported, so one command's imports never cost
    (or break) another; the full listing for --help imports them all."""
    parser = OneLineParser(
        prog="pneuservo", description="Real-time DSC/MDSC position control of a pneumatic cylinder servo.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--version", action="version", version=f"pneuservo {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = _chosen(argv)
    for name, module in SUBCOMMANDS.items():
        if chosen is not None and name != chosen:
            sub.add_parser(name)
            continue
        mod = importlib.import_module(f"pneuservo.cli.{module}")
        doc = plain(mod.__doc__)
        p = sub.add_parser(name, help=doc.splitlines()[0], description=doc,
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
    except BrokenPipeError:  # `pneuservo check-config | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
    except OSError as exc:  # a file a user named that cannot be read or written: one line
        if args.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"pneuservo {args.command}: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
