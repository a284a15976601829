"""Command a running daemon over its Unix socket (status, enable, move, gains, record, ...).

Positions in m (absolute, from the chamber-1 end), speeds in m/s, times in s: SI, as in
the config; replies are shown with their units (--human: mm, bar and ms). The daemon
validates every request; a refusal prints its one-line reason and exits 1. Exit 2 if the
daemon cannot be reached. --json prints the daemon's raw reply. move --wait returns once
the reference has finished and the piston has stayed within --tolerance of the target
for --dwell, and prints the status that showed it (not the reply from the move's start).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from pneuservo.cli.main import finite
from pneuservo.daemon.commands import COMMANDS, format_request
from pneuservo.errors import CommandError

WAIT_POLL = 0.05  # s between status polls of move --wait
# A status published in the very cycle that ran the move still carries the previous step's
# motion_done (the loop publishes after commands): count only those published this much
# later than the move's reply (the loop publishes every 0.1 s).
FRESH_AFTER = 0.01  # s


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", metavar="PATH",
                   help="the daemon's socket (default: --config's daemon.socket, else the standard places "
                        "in the order pneuservo run binds them: $XDG_RUNTIME_DIR, /run/pneuservo, /tmp)")
    p.add_argument("--config", metavar="FILE", help="config file to take daemon.socket from")
    add_output_arguments(p, False)
    p.add_argument("--timeout", type=finite, default=5.0, metavar="S", help="reply timeout (default 5 s)")
    # --json and --human also after the command (`ctl status --human`), as users type them
    after = argparse.ArgumentParser(add_help=False)
    add_output_arguments(after, argparse.SUPPRESS)
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def add(name: str, **kw) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[after], **kw)

    for name in ("status", "enable", "disable", "quick-stop", "reset-fault", "reset-estimates", "faults", "reload"):
        add(name, help=COMMANDS[name].doc)
    move = add("move", help=COMMANDS["move"].doc)
    move.add_argument("position", type=finite, help="target [m], absolute")
    for opt, unit in (("vmax", "m/s"), ("amax", "m/s^2"), ("jmax", "m/s^3"), ("tolerance", "m"), ("dwell", "s")):
        move.add_argument(f"--{opt}", type=finite, metavar=unit.upper().replace("^", ""), help=f"[{unit}]")
    move.add_argument("--wait", action="store_true", help="return when the motion is complete")
    move.add_argument("--wait-timeout", type=finite, default=60.0, metavar="S", help="give up after (default 60 s)")
    traj = add("trajectory", help=COMMANDS["trajectory"].doc)
    traj.add_argument("spec", help="KIND:key=value,... e.g. sine:amplitude=0.05,frequency=1")
    ctrl = add("controller", help=COMMANDS["controller"].doc)
    ctrl.add_argument("kind")
    gains = add("gains", help=COMMANDS["gains"].doc)
    gains.add_argument("kind")
    gains.add_argument("values", nargs="+", metavar="NAME=VALUE", help="value in YAML syntax, e.g. k1=80")
    gains.add_argument("--force", action="store_true",
                       help="apply gains that break the checkable stability conditions (logged at warning)")
    from pneuservo.daemon.telemetry import RECORD_RULE

    rec = add("record", help=COMMANDS["record"].doc,
                         description=f"{COMMANDS['record'].doc}. Paths: {RECORD_RULE}, as for pneuservo run --record.")
    rec.add_argument("action", choices=("start", "stop"))
    rec.add_argument("path", nargs="?", help="recording file inside telemetry.directory "
                                             "(default: run-YYYYmmdd-HHMMSS.npy)")


def add_output_arguments(p: argparse.ArgumentParser, default) -> None:
    p.add_argument("--json", action="store_true", default=default,
                   help="print the raw JSON reply (SI units, null for none)")
    p.add_argument("--human", action="store_true", default=default,
                   help="show lengths in mm, pressures in bar, times in ms (default: SI units, m, Pa, s)")


def request_args(args: argparse.Namespace) -> dict[str, Any]:
    """The request's args from the command line (the daemon validates them)."""
    if args.cmd == "move":
        out = {"position": args.position}
        out.update({k: getattr(args, k) for k in ("vmax", "amax", "jmax", "tolerance", "dwell")
                    if getattr(args, k) is not None})
        return out
    if args.cmd == "trajectory":
        return {"spec": args.spec}
    if args.cmd == "controller":
        return {"kind": args.kind}
    if args.cmd == "gains":
        return {"kind": args.kind, "values": parse_values(args.values), **({"force": True} if args.force else {})}
    if args.cmd == "record":
        return {"action": args.action, **({"path": args.path} if args.path else {})}
    return {}


def parse_values(items: list[str]) -> dict[str, Any]:
    from pneuservo.config.loader import parse_yaml

    values: dict[str, Any] = {}
    for item in items:
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise CommandError(f"gains: expected NAME=VALUE, got {item!r}")
        if key.strip() in values:  # as trajectory specs refuse theirs: which one was meant?
            raise CommandError(f"gains: {key.strip()} given twice")
        try:
            values[key.strip()] = parse_yaml(raw)
        except Exception:  # noqa: BLE001 - yaml's errors: one line is enough
            raise CommandError(f"gains: {key.strip()}: value {raw!r} is not valid YAML") from None
    return values


def socket_candidates(args: argparse.Namespace) -> list[Path]:
    """--socket, else the candidates of pneuservo.daemon.paths for --config's daemon section."""
    from pneuservo.config.loader import load
    from pneuservo.daemon import paths

    dcfg = load(args.config).daemon
    return paths.candidates(dataclasses.replace(dcfg, socket=args.socket) if args.socket else dcfg)


class Client:
    """One connection to the daemon: request() sends a line and returns the decoded reply.
    ``paths`` are tried in order (pneuservo.daemon.paths.connect); ``path`` is the one that answered."""

    def __init__(self, paths: Path | list[Path], timeout: float) -> None:
        from pneuservo.daemon.paths import connect

        self.timeout = timeout
        self.sock, self.path = connect([paths] if isinstance(paths, (str, Path)) else list(paths), timeout)
        self.file = self.sock.makefile("rb")
        self.next_id = 1

    def request(self, name: str, args: dict | None = None) -> tuple[dict, bytes]:
        req_id, self.next_id = self.next_id, self.next_id + 1
        try:
            self.sock.sendall(format_request(req_id, name, args))
            line = self.file.readline()
        except TimeoutError:
            raise CommandError(f"{name}: no reply from the daemon within {self.timeout:g} s") from None
        except OSError as exc:
            raise CommandError(f"{name}: connection to the daemon lost: {exc.strerror or exc}") from None
        if not line:
            raise CommandError(f"{name}: the daemon closed the connection")
        try:
            reply = json.loads(line)
        except ValueError:
            raise CommandError(f"{name}: unreadable reply from the daemon: {line[:80]!r}") from None
        if not isinstance(reply, dict) or reply.get("id") != req_id:
            raise CommandError(f"{name}: reply for another request: {line[:80]!r}")
        return reply, line

    def close(self) -> None:
        self.file.close()
        self.sock.close()


# --human: the SI unit of a field -> (shown unit, factor)
HUMAN = {"m": ("mm", 1e3), "m/s": ("mm/s", 1e3), "m/s^2": ("mm/s^2", 1e3), "Pa gauge": ("bar gauge", 1e-5),
         "s": ("ms", 1e3)}


def fmt(value: Any, unit: str | None = None, human: bool = False) -> str:
    if value == "" or value is None:
        return "-"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if unit and human and unit in HUMAN:
        unit, factor = HUMAN[unit]
        value = value * factor
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f"{text} {unit}" if unit else text


def render(result: Any, indent: str = "", human: bool = False, section: str = "") -> list[str]:
    """Readable lines: 'key: value unit', nested mappings indented, lists of records one a line.
    Units are SI (pneuservo.daemon.status.unit); human shows mm, bar and ms instead."""
    from pneuservo.daemon.status import unit

    lines: list[str] = []
    if isinstance(result, dict):
        for k, v in result.items():
            if isinstance(v, dict) and v:
                lines.append(f"{indent}{k}:")
                lines += render(v, indent + "  ", human, k)
            elif isinstance(v, list) and v and all(isinstance(i, dict) for i in v):
                lines.append(f"{indent}{k}:")
                lines += [f"{indent}  - " + ", ".join(f"{a}={fmt(b)}" for a, b in i.items()) for i in v]
            elif isinstance(v, list):
                lines.append(f"{indent}{k}: {', '.join(fmt(i) for i in v) or '-'}")
            else:
                lines.append(f"{indent}{k}: {fmt(v, unit(section, k), human)}")
    else:
        lines.append(f"{indent}{fmt(result)}")
    return lines


def wait_motion(client: Client, timeout: float) -> tuple[bool, str, tuple[dict, bytes] | None]:
    """Poll status until the move is complete; (done, reason it is not, the status reply and
    its line that showed it). Only a status the loop published after the move's reply counts
    (the service caches it, 10 Hz)."""
    since = time.monotonic()
    deadline = since + timeout
    while time.monotonic() < deadline:
        reply, line = client.request("status")
        if not reply.get("ok"):
            return False, reply.get("error", "status refused"), None
        st = reply.get("result") or {}
        age = st.get("age")
        if isinstance(age, (int, float)) and time.monotonic() - age >= since + FRESH_AFTER:
            if st.get("motion_done"):
                return True, "", (reply, line)
            if st.get("state") != "enabled":
                return False, f"move: drive is {st.get('state')} ({st.get('fault_message') or 'no fault'})", None
        time.sleep(WAIT_POLL)
    return False, f"move: not complete within {timeout:g} s", None


def main(args: argparse.Namespace) -> int:
    client = Client(socket_candidates(args), args.timeout)
    try:
        return _run(client, args)
    except BrokenPipeError:  # `ctl status | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    finally:
        client.close()


def _run(client: Client, args: argparse.Namespace) -> int:
    """Send the command, print the reply, wait for the motion if asked; the exit code."""
    reply, line = client.request(args.cmd, request_args(args))
    if not reply.get("ok"):
        if args.json:
            sys.stdout.write(line.decode(errors="replace"))
        print(f"pneuservo ctl: {reply.get('error') or 'refused'}", file=sys.stderr)
        return 1
    if args.cmd == "move" and args.wait:  # what is printed is the status that showed the move done
        done, why, final = wait_motion(client, args.wait_timeout)
        if not done:
            print(f"pneuservo ctl: {why}", file=sys.stderr)
            return 1
        reply, line = final
    if args.json:
        sys.stdout.write(line.decode(errors="replace"))
    else:
        print("\n".join(render(reply.get("result") or {"ok": True}, human=args.human)))
        if args.cmd == "move" and args.wait:
            print("motion complete")
    return 0
