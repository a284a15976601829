"""The command socket's server side: the 'daemon' config section, binding, and the clients.

Non-blocking and single-threaded (one selector), so no client can stall another, the
service, or (through it) the loop: a line is bounded (an over-long one is answered with an
error and skipped to its newline), a line must be complete within daemon.line_timeout of
its first byte and a silent connection is closed after daemon.idle_timeout, a client that
does not read its replies is dropped, and a half-closed client gets its answers before the
connection closes. Beyond daemon.max_clients, daemon.reserved_clients more places are kept
for a local stop: such a connection may only disable, quick-stop or ask the status, once, and a newer one
takes the place of the oldest that has not sent a whole line, so a flood of idle or
half-written connections cannot keep a stop out. Beyond that, clients are told and closed. The socket file is bound under a umask, so it
never exists with more permissions than daemon.mode. Service (service.py) adds what the
lines mean.
"""

from __future__ import annotations

import grp
import json
import os
import selectors
import signal
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from pneuservo.config.typed import Invalid, spec
from pneuservo.daemon import paths, peer
from pneuservo.daemon.ipc import ServiceError

OUT_LIMIT = 1 << 20  # bytes of replies a client may leave unread before it is dropped


@dataclass(frozen=True)
class DaemonConfig:
    """The command socket and the service process."""

    socket: str = spec("", doc="socket path; empty: $XDG_RUNTIME_DIR, /run/pneuservo, /tmp, the first writable "
                                   "(pneuservo.daemon.paths)")
    mode: int = spec(0o660, ge=0, le=0o777, doc="socket file mode (YAML 0660 is octal)")
    group: str = spec("", doc="group to own the socket (empty: the service's own group)")
    max_line: int = spec(65536, ge=256, le=16 << 20, unit="B", doc="longest request line")
    max_clients: int = spec(64, ge=1, le=4096, doc="connections served at once; more are refused")
    reserved_clients: int = spec(4, ge=1, le=64, doc="connections beyond max_clients kept for a local stop: "
                                                     "they may only disable, quick-stop or ask the status")
    idle_timeout: float = spec(60.0, gt=0, le=86400.0, unit="s",
                               doc="a connection with nothing sent, pending or unread this long is closed")
    line_timeout: float = spec(5.0, gt=0, le=600.0, unit="s",
                               doc="a request line must be complete this long after its first byte")
    reply_timeout: float = spec(2.0, gt=0, le=600.0, unit="s", doc="wait for the loop's answer")
    state_directory: str = spec("", doc="what survives a restart (the fault history, faults.json); empty: "
                                        "$STATE_DIRECTORY, else $XDG_STATE_HOME/pneuservo, else ~/.local/state/pneuservo")
    token_file: str = spec("", doc="the browser view's command token, new at each start, mode 0640 "
                                   "(pneuservo.view.token); empty: beside the socket, NAME.token")

    def check(self) -> None:
        if self.mode & 0o600 != 0o600:
            raise Invalid("mode", f"{self.mode:#o} would lock the service out of its own socket (needs 0600)")
        if "\0" in self.socket or len(self.socket.encode()) > 107:
            raise Invalid("socket", "must be a path of at most 107 bytes (AF_UNIX limit)")

    def candidates(self) -> list[Path]:
        return paths.candidates(self)

    def socket_path(self, server: bool = False) -> Path:
        """The socket the daemon binds (server), or the one a client would use now
        (pneuservo.daemon.paths)."""
        return paths.server_path(self) if server else paths.client_path(self)


def bind_socket(dcfg: DaemonConfig, warn=lambda message: None) -> tuple[socket.socket, Path]:
    """The listening socket with the configured mode and group; ServiceError if it cannot be
    created, its directory is not safe, or another daemon is already listening on it
    (pneuservo.daemon.peer.claim; ``warn`` hears of a squatted socket it removed)."""
    path = dcfg.socket_path(server=True)
    why = peer.claim(path, warn)
    if why:
        raise ServiceError(why)
    gid = -1
    if dcfg.group:
        try:
            gid = grp.getgrnam(dcfg.group).gr_gid
        except KeyError:
            raise ServiceError(f"daemon.group: no group {dcfg.group!r}") from None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o777 & ~dcfg.mode)  # created with no more than the mode: no window
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise ServiceError(f"cannot create the command socket {path}: {exc.strerror or exc}") from None
    finally:
        os.umask(old)
    try:
        if gid >= 0:
            os.chown(path, -1, gid)
        os.chmod(path, dcfg.mode)
    except OSError as exc:
        sock.close()
        path.unlink(missing_ok=True)
        raise ServiceError(f"cannot set the owner or mode of {path}: {exc.strerror or exc}") from None
    sock.listen(max(128, dcfg.max_clients))  # room to tell the excess "too many clients"
    sock.setblocking(False)
    return sock, path


def error_line(message: str) -> bytes:
    """A reply to a request whose id could not be read."""
    return json.dumps({"id": None, "ok": False, "error": message}).encode() + b"\n"


STOP_COMMANDS = frozenset({"disable", "quick-stop"})  # ahead of every other command
RESERVED_COMMANDS = STOP_COMMANDS | {"status"}  # what a reserved connection may send (status: the service's own)


class Client:
    """One connection: a bounded input line buffer and an output buffer flushed as it drains.

    ``stop_only``: it holds one of the reserved places (every ordinary one was taken): it may
    send disable or quick-stop, is closed after its first answer, and gives its place up to a
    newer connection if it has not sent a whole line yet."""

    def __init__(self, sock: socket.socket, max_line: int, now: float, stop_only: bool = False) -> None:
        self.sock, self.max_line = sock, max_line
        self.inbuf, self.out = bytearray(), bytearray()
        self.discarding = False  # inside an over-long line, skipping to its newline
        self.eof = False  # the client shut down its sending side (half-closed), or we stop reading
        self.dead = False
        self.waiting = 0  # its commands the loop has not answered yet
        self.stop_only = stop_only
        self.lines_seen = 0
        self.active = now  # last time it completed a line or had an answer
        self.line_start = 0.0  # when the first byte of its incomplete line arrived (0: none)
        self.events = 0  # what it is registered for in the selector (0: not registered)
        self.unread = False  # dropped for leaving more than OUT_LIMIT of replies unread

    def send(self, data: bytes) -> None:
        if self.dead:
            return
        self.out += data
        if len(self.out) > OUT_LIMIT:  # it does not read its replies
            self.dead = True
            self.unread = True
            return
        self.active = time.monotonic()
        self.flush()

    def flush(self) -> None:
        while self.out and not self.dead:
            try:
                n = self.sock.send(self.out)
            except BlockingIOError:
                return
            except OSError:
                self.dead = True
                return
            del self.out[:n]

    def lines(self, now: float) -> list[bytes | None]:
        """Complete request lines; None stands for a line over max_line (skipped whole)."""
        out: list[bytes | None] = []
        while True:
            i = self.inbuf.find(b"\n")
            if i < 0:
                if len(self.inbuf) > self.max_line:
                    if not self.discarding:
                        out.append(None)
                    self.discarding = True
                    self.inbuf.clear()
                if not (self.inbuf or self.discarding):
                    self.line_start = 0.0
                elif not self.line_start:
                    self.line_start = now
                self.lines_seen += len(out)
                if out:
                    self.active = now
                return out
            line = bytes(self.inbuf[:i]).rstrip(b"\r")
            del self.inbuf[:i + 1]
            if self.discarding:
                self.discarding = False
            elif len(line) > self.max_line:
                out.append(None)
            else:
                out.append(line)


class SocketServer:
    """The non-blocking socket side: accept, read lines, write replies, signal wake-ups."""

    def __init__(self, dcfg: DaemonConfig) -> None:
        self.dcfg = dcfg
        self.sel = selectors.DefaultSelector()
        self.clients: dict[socket.socket, Client] = {}
        # what the protections did, for `ctl status` (and the fault report's attacks)
        self.counters = dict.fromkeys(("accepted", "reserved", "evicted", "refused", "idle_timeouts",
                                       "line_timeouts", "too_long", "unread_dropped", "peer_refused"), 0)
        self.listener: socket.socket | None = None
        self.path: Path | None = None
        self._ino = 0
        self._loop_fds: set[int] = set()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._old_wakeup = signal.set_wakeup_fd(self._wake_w.fileno())
        for s in (signal.SIGHUP, signal.SIGTERM):
            signal.signal(s, lambda signum, _frame: self.on_signal(signum))

    def on_signal(self, signum: int) -> None:
        raise NotImplementedError

    def on_line(self, client: Client, line: bytes) -> None:
        raise NotImplementedError

    def listen(self, sock: socket.socket, path: Path) -> None:
        self.listener, self.path, self._ino = sock, path, os.stat(path).st_ino
        self.gid = peer.group_id(self.dcfg.group)  # bind_socket has checked that it exists
        self.sel.register(sock, selectors.EVENT_READ, "listen")

    def serve(self, timeout: float, loop_fds: list[int]) -> None:
        """One select round (at most ``timeout`` s); loop_fds only wake it."""
        for fd in self._loop_fds - set(loop_fds):
            self.sel.unregister(fd)
        for fd in set(loop_fds) - self._loop_fds:
            self.sel.register(fd, selectors.EVENT_READ, "loop")
        self._loop_fds = set(loop_fds)
        pending_accept = False
        for key, mask in self.sel.select(timeout):
            if key.data == "listen":
                pending_accept = True  # after the clients: one that just hung up frees its place first
            elif key.data == "wake":
                try:
                    self._wake_r.recv(4096)
                except BlockingIOError:
                    pass
            elif isinstance(key.data, Client):
                if mask & selectors.EVENT_READ:
                    self.read(key.data)
                if mask & selectors.EVENT_WRITE:
                    key.data.flush()
        self.sweep(time.monotonic())
        if pending_accept:
            self.accept()

    def sweep(self, now: float) -> None:
        """Drop what is finished, dead or timed out; register the rest for what it waits on."""
        d = self.dcfg
        for c in list(self.clients.values()):
            if c.dead or (c.eof and not c.waiting and not c.out):
                self.drop(c)
                continue
            why = ""
            if c.line_start and now - c.line_start > d.line_timeout:
                why, key = f"request line incomplete after {d.line_timeout:g} s", "line_timeouts"
            elif c.stop_only and not c.lines_seen and now - c.active > d.line_timeout:
                why, key = f"no request within {d.line_timeout:g} s on a reserved connection", "line_timeouts"
            elif not (c.waiting or c.out or c.inbuf) and now - c.active > d.idle_timeout:
                why, key = f"idle for {d.idle_timeout:g} s", "idle_timeouts"
            if why:
                self.counters[key] += 1
                c.send(error_line(f"{why}: connection closed"))
                self.drop(c)
                continue
            self._register(c, (0 if c.eof else selectors.EVENT_READ) | (selectors.EVENT_WRITE if c.out else 0))

    def _register(self, c: Client, want: int) -> None:
        # An EOF or stop-only client is not read again: left registered for reading, its
        # readable socket would wake every select at once.
        if want == c.events:
            return
        if not want:
            self.sel.unregister(c.sock)
        elif not c.events:
            self.sel.register(c.sock, want, c)
        else:
            self.sel.modify(c.sock, want, c)
        c.events = want

    def accept(self) -> None:
        assert self.listener is not None
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. EMFILE: leave it queued, try at the next round
                return
            sock.setblocking(False)
            if not self.admit(sock):
                sock.close()
                continue
            stop_only = len(self.clients) - self.reserved_open() >= self.dcfg.max_clients
            if stop_only and not self.make_room():
                self.counters["refused"] += 1
                try:
                    sock.send(error_line(f"too many clients ({self.dcfg.max_clients}), "
                                         f"and every reserved place is busy"))
                except OSError:
                    pass
                sock.close()
                continue
            self.counters["reserved" if stop_only else "accepted"] += 1
            c = self.clients[sock] = Client(sock, self.dcfg.max_line, time.monotonic(), stop_only)
            self._register(c, selectors.EVENT_READ)
            self.read(c)  # a local stop sends at once: its line is usually here already

    def admit(self, sock: socket.socket) -> bool:
        """Whether this peer may talk to us at all: root, us, or the socket's group (SO_PEERCRED)."""
        ok, why = peer.peer_allowed(sock, self.gid)
        if not ok:
            self.counters["peer_refused"] += 1
            try:
                sock.send(error_line(why))
            except OSError:
                pass
        return ok

    def reserved_open(self) -> int:
        return sum(1 for c in self.clients.values() if c.stop_only)

    def make_room(self) -> bool:
        """Whether a reserved place is free, freeing the oldest one that has sent nothing whole
        when all are held: a flood of connections cannot keep a stop out, since the stop's
        line is read the moment it is accepted."""
        held = [c for c in self.clients.values() if c.stop_only]
        if len(held) < self.dcfg.reserved_clients:
            return True
        idle = [c for c in held if not c.lines_seen and not c.waiting]
        if not idle:
            return False
        oldest = min(idle, key=lambda c: c.active)
        self.counters["evicted"] += 1
        oldest.send(error_line("reserved place taken by a newer connection: closed"))
        self.drop(oldest)
        return True

    def read(self, c: Client) -> None:
        if c.eof:
            return
        try:
            data = c.sock.recv(1 << 16)
        except BlockingIOError:
            return
        except OSError:
            c.dead = True
            return
        if not data:
            c.eof = True  # answer what it asked, then close
            data = b"\n" if c.inbuf and not c.discarding else b""  # a last line without newline
        c.inbuf += data
        lines = [line for line in c.lines(time.monotonic()) if line is None or line.strip()]
        if c.stop_only and lines:
            del lines[1:]  # a reserved connection's first request is its only one
            c.eof = True
        for line in lines:
            if line is None:
                self.counters["too_long"] += 1
                c.send(error_line(f"request too long: more than {self.dcfg.max_line} bytes"))
            else:
                self.on_line(c, line)

    def drop(self, c: Client) -> None:
        self.counters["unread_dropped"] += c.unread
        self.clients.pop(c.sock, None)
        if c.events:
            self.sel.unregister(c.sock)
            c.events = 0
        c.sock.close()

    def close(self) -> None:
        for c in list(self.clients.values()):
            c.flush()
            self.drop(c)
        if self.listener is not None:
            self.sel.unregister(self.listener)
            self.listener.close()
            self.listener = None
            try:  # only our own socket file: a successor may have bound the path since
                if self.path is not None and os.stat(self.path).st_ino == self._ino:
                    self.path.unlink()
            except OSError:
                pass
        signal.set_wakeup_fd(self._old_wakeup)
        self._wake_r.close()
        self._wake_w.close()
        self.sel.close()
