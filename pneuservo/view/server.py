"""The view's HTTP server: the page, a Server-Sent Events stream, and the command endpoint.

Standard library only (http.server, one thread per connection): SSE is plain HTTP, so a
WebSocket dependency buys nothing for a stream that only goes to the browser; commands are
ordinary POSTs.

    GET  /                 the page (static/index.html), /static/... its files (a fixed list)
    GET  /api/stream       SSE: 'hello', then 'data' (decimated telemetry), 'status', 'faults'
    GET  /api/status       the daemon's latest status, as the stream sends it
    POST /api/command      a socket request {"id", "cmd", "args"}; the token in X-Pneuservo-Token
    POST /api/auth         is the X-Pneuservo-Token header the daemon's current token?

Every request is bounded and checked before anything else: the Host header must name this
server (so a DNS-rebinding page cannot reach it), a POST must be application/json from this
origin (so no other site's form or script can send one without a CORS preflight, which is
never granted), at most MAX_BODY bytes, carry the daemon's token (pneuservo.view.token)
unless it is read-only, and only then be validated like a socket line (link.validate).
"""

from __future__ import annotations

import ipaddress
import json
import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from pneuservo.config.schema import Config
from pneuservo.daemon.commands import RequestError
from pneuservo.errors import CommandError
from pneuservo.view import token
from pneuservo.view.feed import COLUMNS, Hub, dumps
from pneuservo.view.link import MAX_BODY, READ_ONLY, WEB_COMMANDS, DaemonLink, validate

STATIC = Path(__file__).with_name("static")
FILES = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
         "style.css": "text/css; charset=utf-8", "vendor/uplot/uPlot.iife.min.js": "text/javascript; charset=utf-8",
         "vendor/uplot/uPlot.min.css": "text/css; charset=utf-8", "vendor/uplot/LICENSE": "text/plain; charset=utf-8"}
MAX_STREAMS = 16  # pages streaming at once
MAX_CONNECTIONS = 64  # connections served at once; more are closed unanswered
KEEPALIVE = 15.0  # s: an SSE comment this often, so a dead page is noticed
TOKEN_HEADER = "X-Pneuservo-Token"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff", "X-Frame-Options": "DENY", "Referrer-Policy": "no-referrer",
}


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def peek(body: bytes) -> tuple[Any, str]:
    """(id, cmd name) of a request body, or (None, "") where they are not plain values: read
    before the token check, so nothing is built and nothing is opened."""
    try:
        obj = json.loads(body)
    except (ValueError, RecursionError):
        return None, ""
    if not isinstance(obj, dict):
        return None, ""
    req_id, name = obj.get("id"), obj.get("cmd")
    req_id = req_id if isinstance(req_id, (int, str)) and not isinstance(req_id, bool) and len(str(req_id)) <= 64 else None
    return req_id, name[:40] if isinstance(name, str) else ""


class ViewServer(ThreadingHTTPServer):
    """The server object the handlers reach through ``self.server``."""

    daemon_threads = True
    request_queue_size = 32

    def __init__(self, address: tuple[str, int], hub: Hub, link: DaemonLink, cfg: Config | None,
                 rate: float) -> None:
        self.hub, self.link, self.cfg, self.rate = hub, link, cfg, rate
        self.files = {name: ((STATIC / name).read_bytes(), ctype) for name, ctype in FILES.items()}
        self.streams = threading.BoundedSemaphore(MAX_STREAMS)
        self.connections = threading.BoundedSemaphore(MAX_CONNECTIONS)
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, Handler)
        host, port = address[0], self.server_address[1]
        names = {host, "127.0.0.1", "localhost", "[::1]"} if is_loopback(host) else None
        self.hosts = None if names is None else {f"{n}:{port}" for n in names}  # None: any Host
        self.url = f"http://{'[' + host + ']' if ':' in host else host}:{port}/"

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.connections.acquire(blocking=False):
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.connections.release()

    def token_file(self) -> Path:
        """The daemon's published token file, else where its config puts it."""
        if self.link.token_file is not None:
            return self.link.token_file
        return token.token_path((self.cfg or Config()).daemon, self.link.socket_path)


class Handler(BaseHTTPRequestHandler):
    server: ViewServer
    server_version = "pneuservo-view"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    timeout = 10.0  # s: a client that stalls mid-request is dropped

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's signature
        pass  # a page polls often; the daemon's log is where commands are recorded

    # --- replies ------------------------------------------------------------------------

    def _headers(self, code: int, ctype: str, length: int | None, cache: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()

    def send_json(self, code: int, obj: Any) -> None:
        body = dumps(obj).encode()
        self._headers(code, "application/json", len(body))
        if getattr(self, "command", "") != "HEAD":  # a HEAD reply has no body
            self.wfile.write(body)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """The base class's own refusals (an unknown method such as HEAD or TRACE: 501; a bad
        request line: 400; headers too long: 431) as the view's other errors are: one line of
        JSON, not an HTML page."""
        try:
            phrase = HTTPStatus(code).phrase
        except ValueError:
            phrase = "error"
        self.refuse(code, (message or phrase)[:200], close=True)

    def refuse(self, code: int, error: str, req_id: Any = None, close: bool = False) -> None:
        if close:
            self.close_connection = True
        self.send_json(code, {"id": req_id, "ok": False, "error": error})

    def host_ok(self) -> bool:
        hosts = self.server.hosts
        if hosts is None or self.headers.get("Host", "") in hosts:
            return True
        self.refuse(HTTPStatus.MISDIRECTED_REQUEST, "unknown Host: open the view by the address it printed",
                    close=True)
        return False

    # --- GET ----------------------------------------------------------------------------

    def do_GET(self) -> None:
        if not self.host_ok():
            return
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self.send_file("index.html")
        elif path.startswith("/static/") and path[8:] in self.server.files:
            self.send_file(path[8:])
        elif path == "/api/status":
            self.send_json(HTTPStatus.OK, self.server.hub.status)
        elif path == "/api/stream":
            self.stream()
        elif path == "/favicon.ico":
            self._headers(HTTPStatus.NO_CONTENT, "image/x-icon", 0, cache=True)
        else:
            self.refuse(HTTPStatus.NOT_FOUND, f"no such page: {path[:80]}")

    def send_file(self, name: str) -> None:
        body, ctype = self.server.files[name]
        self._headers(HTTPStatus.OK, ctype, len(body), cache=name.startswith("vendor/"))
        self.wfile.write(body)

    def stream(self) -> None:
        srv = self.server
        if not srv.streams.acquire(blocking=False):
            self.refuse(HTTPStatus.SERVICE_UNAVAILABLE, f"too many pages open (at most {MAX_STREAMS})")
            return
        try:
            self.close_connection = True
            self._headers(HTTPStatus.OK, "text/event-stream", None)
            self._stream(srv.hub)
        except (OSError, ValueError):
            pass  # the page went away (or timed out on a write)
        finally:
            srv.streams.release()

    def _event(self, name: str, data: Any) -> None:
        self.wfile.write(f"event: {name}\ndata: {dumps(data)}\n\n".encode())

    def _stream(self, hub: Hub) -> None:
        self._event("hello", {"columns": list(COLUMNS), "history": hub.history, "rate": self.server.rate,
                              "commands": list(WEB_COMMANDS), "read_only": list(READ_ONLY)})
        epoch, last, status_ver, faults_ver = -1, 0, 0, 0
        while True:
            with hub.cond:
                hub.cond.wait_for(lambda: hub.closed or hub.chunk_id != last or hub.epoch != epoch
                                  or hub.status_ver != status_ver or hub.faults_ver != faults_ver, KEEPALIVE)
                if hub.closed:
                    return
                status, sv, faults, fv = hub.status, hub.status_ver, hub.faults, hub.faults_ver
            sent = False
            if hub.epoch != epoch:
                epoch, last = hub.epoch, 0
                self._event("reset", {"epoch": epoch})
                sent = True
            epoch_now, newest, cols = hub.since(last)
            if cols is not None and epoch_now == epoch:
                self._event("data", {"epoch": epoch, "id": newest, "cols": cols})
                sent = True
            last = newest
            if sv != status_ver:
                status_ver = sv
                self._event("status", status)
                sent = True
            if fv != faults_ver:
                faults_ver = fv
                self._event("faults", faults)
                sent = True
            if not sent:
                self.wfile.write(b": keepalive\n\n")
            self.wfile.flush()

    # --- POST ---------------------------------------------------------------------------

    def do_POST(self) -> None:
        if not self.host_ok():
            return
        path = self.path.split("?", 1)[0]
        if path not in ("/api/command", "/api/auth"):
            self.refuse(HTTPStatus.NOT_FOUND, f"no such endpoint: {path[:80]}", close=True)
            return
        body = self.read_body()
        if body is None:
            return
        presented = self.headers.get(TOKEN_HEADER)
        if path == "/api/auth":
            ok, why = token.check(presented, self.server.token_file())
            self.send_json(HTTPStatus.OK if ok else HTTPStatus.FORBIDDEN, {"ok": ok, "error": why})
            return
        if not self.authorised(body, presented):
            return
        try:
            req_id, name, args = validate(body, self.server.cfg)
        except RequestError as exc:
            self.refuse(HTTPStatus.BAD_REQUEST, str(exc), exc.req_id)
            return
        try:
            reply = self.server.link.command(name, args)
        except CommandError as exc:
            self.refuse(HTTPStatus.SERVICE_UNAVAILABLE, str(exc), req_id)
            return
        self.send_json(HTTPStatus.OK, {"id": req_id, **reply})

    def authorised(self, body: bytes, presented: str | None) -> bool:
        """The token is checked before the request is validated: validation builds the
        command, and a trajectory's profile opens a file, whose errors must not reach a page
        without the token. Without a token only a read-only command passes: its name (and
        id, for the reply) is all that is read of the body before the check."""
        if presented:
            ok, why = token.check(presented, self.server.token_file())
            if not ok:
                req_id, name = peek(body)
                self.refuse(HTTPStatus.FORBIDDEN, f"{name or 'command'}: refused: {why}", req_id)
            return ok
        req_id, name = peek(body)
        if name in READ_ONLY:
            return True
        _, why = token.check(None, self.server.token_file())
        self.refuse(HTTPStatus.UNAUTHORIZED, f"{name or 'command'}: refused: {why}", req_id)
        return False

    def read_body(self) -> bytes | None:
        """The request body if it is a bounded JSON body from this origin; else refused (None)."""
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{self.headers.get('Host', '')}":
            self.refuse(HTTPStatus.FORBIDDEN, f"cross-origin request from {origin[:80]} refused", close=True)
            return None
        if self.headers.get("Content-Type", "").split(";")[0].strip().lower() != "application/json":
            self.refuse(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "Content-Type must be application/json", close=True)
            return None
        try:
            length = int(self.headers.get("Content-Length", ""))
        except ValueError:
            self.refuse(HTTPStatus.LENGTH_REQUIRED, "Content-Length required", close=True)
            return None
        if length < 0:
            self.refuse(HTTPStatus.BAD_REQUEST, f"Content-Length {length}: must be >= 0", close=True)
            return None
        if length > MAX_BODY:
            self.refuse(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"request too long: more than {MAX_BODY} bytes",
                        close=True)
            return None
        body = self.rfile.read(length)
        if len(body) != length:
            self.close_connection = True
            return None
        return body

    def do_PUT(self) -> None:
        self.refuse(HTTPStatus.METHOD_NOT_ALLOWED, "method not allowed", close=True)

    do_DELETE = do_PATCH = do_OPTIONS = do_PUT  # CORS preflights included: never granted
