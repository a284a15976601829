"""Serve the live view: a scope of the running daemon in the browser, with its controls.

A process of its own (never the loop's): it reads the daemon's telemetry ring read-only,
decimates it for display, and sends the page's commands through the daemon's command
socket, validated like `pneuservo ctl`'s. It binds 127.0.0.1 by default. The page is
read-only until it is given the token the daemon writes at each start (the file beside the
socket, readable by the daemon's group only): open the printed URL with #token=TOKEN, or
paste it into the page. Stops on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading

from pneuservo.cli.main import add_config_arguments, finite
from pneuservo.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this PC only)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free port)")
    p.add_argument("--socket", metavar="PATH",
                   help="the daemon's socket (default: as pneuservo ctl finds it; a daemon started later is found)")
    p.add_argument("--rate", type=finite, default=200.0, metavar="HZ",
                   help="display rows per second (the loop's 1 kHz decimated; default 200)")
    p.add_argument("--history", type=finite, default=60.0, metavar="S",
                   help="seconds of telemetry a page can scroll back over (default 60)")


def main(args: argparse.Namespace) -> int:
    from pneuservo.config.loader import load
    from pneuservo.view.feed import Feed, Hub
    from pneuservo.view.link import DaemonLink
    from pneuservo.view.server import ViewServer, is_loopback

    if not 0 <= args.port <= 65535:
        raise CommandError(f"--port {args.port}: must be 0..65535")
    if not 1.0 <= args.rate <= 1000.0:
        raise CommandError(f"--rate {args.rate:g}: must be 1..1000 Hz")
    if not 1.0 <= args.history <= 600.0:
        raise CommandError(f"--history {args.history:g}: must be 1..600 s")
    cfg = load(args.config, args.overrides)
    from pneuservo.daemon import paths

    dcfg = dataclasses.replace(cfg.daemon, socket=args.socket) if args.socket else cfg.daemon
    socks = paths.candidates(dcfg)
    factor = max(1, round(1.0 / (cfg.loop.period * args.rate)))
    hub = Hub(args.history)
    feed = Feed(hub, factor)
    link = DaemonLink(hub, feed, socks, timeout=cfg.daemon.reply_timeout + 1.0)
    try:
        server = ViewServer((args.host, args.port), hub, link, cfg, 1.0 / (cfg.loop.period * factor))
    except OSError as exc:
        raise CommandError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}") from None
    if not is_loopback(args.host):
        print(f"pneuservo view: warning: serving on {args.host}, beyond this PC, over plain HTTP",
              file=sys.stderr)
    feed.start()
    link.start()
    stop = threading.Event()

    def on_signal(_signum: int, _frame: object) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
    thread.start()
    sock = paths.client_path(dcfg)  # where a daemon listens now, else the first candidate
    print(json.dumps({"url": server.url, "socket": str(sock), "token_file": str(paths.token_path(dcfg, sock))}),
          flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        hub.close()
        server.shutdown()
        server.server_close()
        feed.stop()
        link.stop()
        feed.join(2.0)
        link.join(cfg.daemon.reply_timeout + 2.0)
        for s, h in old.items():
            signal.signal(s, h)
    return 0
