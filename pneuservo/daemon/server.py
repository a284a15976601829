"""The command socket's server side: the 'daemon' config section, binding, and the clients.

Non-blocking and single-threaded (one selector), so no client can stall another, the
service, or (through it) the loop: a line is bounded (an over-long one is answered with an
error and skipped to its newline), a client that does not read its replies is dropped, a
half-closed client gets its answers before the connection closes, and clients beyond
daemon.max_clients are told so and closed. The socket file is bound under a umask, so it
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
import stat
from dataclasses import dataclass
from pathlib import Path

from pneuservo.config.typed import Invalid, spec
from pneuservo.daemon import paths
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
    reply_timeout: float = spec(2.0, gt=0, le=600.0, unit="s", doc="wait for the loop's answer")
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


def bind_socket(dcfg: DaemonConfig) -> tuple[socket.socket, Path]:
    """The listening socket with the configured mode and group; ServiceError if it cannot be
    created or another daemon is already listening on it."""
    path = dcfg.socket_path(server=True)
    try:
        st = path.lstat()
    except FileNotFoundError:
        st = None
    if st is not None:
        if not stat.S_ISSOCK(st.st_mode):
            raise ServiceError(f"{path} exists and is not a socket: refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            path.unlink(missing_ok=True)  # stale: nobody is listening
        except PermissionError:
            raise ServiceError(f"{path} exists and is not ours to replace") from None
        else:
            raise ServiceError(f"another daemon is listening on {path}")
        finally:
            probe.close()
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


class Client:
    """One connection: a bounded input line buffer and an output buffer flushed as it drains."""

    def __init__(self, sock: socket.socket, max_line: int) -> None:
        self.sock, self.max_line = sock, max_line
        self.inbuf, self.out = bytearray(), bytearray()
        self.discarding = False  # inside an over-long line, skipping to its newline
        self.eof = False  # the client shut down its sending side (half-closed)
        self.dead = False
        self.waiting = 0  # its commands the loop has not answered yet

    def send(self, data: bytes) -> None:
        if self.dead:
            return
        self.out += data
        if len(self.out) > OUT_LIMIT:  # it does not read its replies
            self.dead = True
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

    def lines(self) -> list[bytes | None]:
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
        for c in list(self.clients.values()):
            if c.dead or (c.eof and not c.waiting and not c.out):
                self.drop(c)
            else:
                want = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.out else 0)
                if self.sel.get_key(c.sock).events != want:
                    self.sel.modify(c.sock, want, c)
        if pending_accept:
            self.accept()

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
            if len(self.clients) >= self.dcfg.max_clients:
                try:
                    sock.send(error_line(f"too many clients ({self.dcfg.max_clients})"))
                except OSError:
                    pass
                sock.close()
                continue
            c = self.clients[sock] = Client(sock, self.dcfg.max_line)
            self.sel.register(sock, selectors.EVENT_READ, c)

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
            try:
                self.sel.modify(c.sock, selectors.EVENT_WRITE, c)
            except (KeyError, ValueError):
                pass
            data = b"\n" if c.inbuf and not c.discarding else b""  # a last line without newline
        c.inbuf += data
        for line in c.lines():
            if line is None:
                c.send(error_line(f"request too long: more than {self.dcfg.max_line} bytes"))
            elif line.strip():
                self.on_line(c, line)

    def drop(self, c: Client) -> None:
        self.clients.pop(c.sock, None)
        try:
            self.sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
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
