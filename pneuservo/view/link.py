"""The view's side of the daemon's command socket: the status poller and the command path.

The browser sends the socket's own request form, ``{"id": 3, "cmd": "move", "args":
{"position": 0.2}}``; ``validate`` runs commands.parse_request on it, exactly what the
service runs on a socket line (the daemon then validates it again: the view is never the
only check), and refuses commands the page has no business sending (record and reload
touch files on the daemon's side). Commands go over the socket with pneuservo.cli.ctl's
Client, each on a connection of its own, so a slow reply never holds up the status poll.

``DaemonLink`` polls ``status`` (answered by the service from the loop's last published
status: it costs the loop nothing) and, when the state or the faults change, ``faults``
(a cheap loop command). The status names the telemetry ring; the Feed attaches it.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

from pneuservo.cli.ctl import Client
from pneuservo.config.schema import Config
from pneuservo.daemon.commands import RequestError, parse_request
from pneuservo.errors import CommandError
from pneuservo.view.feed import Feed, Hub

# What the page may send; status and faults are read-only and need no token.
WEB_COMMANDS = ("status", "faults", "enable", "disable", "quick-stop", "reset-fault", "move", "trajectory",
                "controller", "gains")
READ_ONLY = ("status", "faults")
MAX_BODY = 4096  # bytes of one command request from the page
FAULTS_PERIOD = 10.0  # s: the fault history is re-read at least this often


def validate(body: bytes, cfg: Config | None) -> tuple[Any, str, dict]:
    """(request id, command name, JSON args) of a page's request, validated like a socket
    line; raises RequestError with the one-line reason."""
    req_id, cmd = parse_request(body, MAX_BODY, cfg)
    if cmd.name not in WEB_COMMANDS:
        raise RequestError(f"{cmd.name}: not available from the view (use pneuservo ctl)", req_id)
    args = json.loads(body).get("args") or {}  # parse_request accepted it: valid JSON, an object
    return req_id, cmd.name, args


class DaemonLink(threading.Thread):
    """Keeps the hub's status and fault history current; ``command()`` sends one command."""

    def __init__(self, hub: Hub, feed: Feed, socket_paths: Path | list[Path], timeout: float = 5.0,
                 period: float = 0.2) -> None:
        super().__init__(name="pneuservo-view-link", daemon=True)
        self.hub, self.feed = hub, feed
        # every connection tries these in order (pneuservo.daemon.paths), so a daemon that comes
        # up after the view, on any of them, is found
        self.socket_paths = [Path(socket_paths)] if isinstance(socket_paths, (str, Path)) else list(socket_paths)
        self.socket_path = self.socket_paths[0]  # the one that answered last
        self.timeout, self.period = timeout, period
        self.token_file: Path | None = None  # from the daemon's status
        self._client: Client | None = None
        self._halt = threading.Event()
        self._faults_due = threading.Event()
        self._faults_due.set()
        self._key: tuple = ()
        self._faults_at = 0.0

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            wait = self.period if self.poll() else max(self.period, 1.0)  # back off while unreachable
            self._halt.wait(wait)
        if self._client is not None:
            self._client.close()

    def poll(self, now: float | None = None) -> bool:
        """One status request (and a faults request when due); False if the daemon is unreachable."""
        now = time.monotonic() if now is None else now
        try:
            if self._client is None:
                self._client = Client(self.socket_paths, self.timeout)
                self.socket_path = self._client.path
            reply, _ = self._client.request("status")
            if not reply.get("ok"):
                self.hub.set_status({"daemon": "starting", "error": reply.get("error", "")})
                return True
            st = reply.get("result") or {}
            service = st.get("service") or {}
            self.feed.use(service.get("telemetry"))
            if service.get("token_file"):
                self.token_file = Path(service["token_file"])
            key = (st.get("state"), st.get("fault"), tuple(st.get("active_faults") or ()))
            if key != self._key or now - self._faults_at > FAULTS_PERIOD:
                self._key = key
                self._faults_due.set()
            if self._faults_due.is_set():
                self._faults_due.clear()
                self._faults_at = now
                freply, _ = self._client.request("faults")
                if freply.get("ok"):
                    self.hub.set_faults(freply.get("result") or {})
            self.hub.set_status({"daemon": "connected", "telemetry_error": self.feed.error, **st})
            return True
        except CommandError as exc:
            if self._client is not None:
                self._client.close()
                self._client = None
            self.feed.use(None)
            self.hub.set_status({"daemon": "unreachable", "error": str(exc)})
            return False

    def command(self, name: str, args: dict) -> dict:
        """Send one validated command on a connection of its own; the daemon's reply
        ({"ok", "result"} or {"ok": False, "error"}). Raises CommandError if it cannot be reached."""
        client = Client(self.socket_paths, self.timeout)
        try:
            reply, _ = client.request(name, args)
        finally:
            client.close()
        self._faults_due.set()
        return {"ok": bool(reply.get("ok")), "result": reply.get("result"), "error": reply.get("error", "")}
