"""Where the command socket, its token and its lock live: one list, one order, for every command.

`pneuservo run` binds, and `pneuservo ctl` and `pneuservo view` connect, through the same
candidates (``candidates``):

1. ``daemon.socket`` (or ``--socket``) when set: that path and no other;
2. ``$XDG_RUNTIME_DIR/pneuservo.sock``, when that variable is set (a login session's own daemon);
3. ``/run/pneuservo/pneuservo.sock`` (systemd's RuntimeDirectory for the service);
4. ``/tmp/pneuservo-UID.sock`` (anyone, anywhere).

The daemon binds the first candidate whose directory it may write (``server_path``); a client
connects to the first that answers (``connect``), trying them in the same order, and its error
names every path tried and why each failed. The view calls ``connect`` at every attempt, so a
view started before the daemon finds it once it is up. The token (``token_path``) is beside
the socket unless ``daemon.token_file`` names it, and the lock (``lock_path``) beside the socket.
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from pneuservo.daemon import peer
from pneuservo.errors import CommandError

NAME = "pneuservo.sock"
RUNTIME_DIR = Path("/run/pneuservo")
TMP_DIR = Path("/tmp")


def candidates(dcfg) -> list[Path]:
    """The socket paths, in the order every command tries them (module docstring)."""
    if dcfg.socket:
        return [Path(dcfg.socket)]
    out = []
    if os.environ.get("XDG_RUNTIME_DIR"):
        out.append(Path(os.environ["XDG_RUNTIME_DIR"]) / NAME)
    out += [RUNTIME_DIR / NAME, TMP_DIR / f"pneuservo-{os.getuid()}.sock"]
    return out


def server_path(dcfg) -> Path:
    """The socket the daemon binds: the first candidate whose directory it may write and is
    safe (pneuservo.daemon.peer.dir_problem: no one else may replace a file in it)."""
    paths = candidates(dcfg)
    for p in paths:
        if p.parent.is_dir() and os.access(p.parent, os.W_OK | os.X_OK) and not peer.dir_problem(p.parent):
            return p
    return paths[-1]  # binding it fails with a message naming it


def client_path(dcfg) -> Path:
    """The candidate a client would use now: the first socket file that exists, else the first
    candidate (to show in a message before any daemon runs)."""
    paths = candidates(dcfg)
    return next((p for p in paths if p.exists()), paths[0])


def token_path(dcfg, sock: Path | str) -> Path:
    """The view's command token: daemon.token_file, else beside the socket, NAME.token."""
    if dcfg.token_file:
        return Path(dcfg.token_file)
    sock = Path(sock)
    return sock.with_name(sock.stem + ".token")


def lock_path(sock: Path | str) -> Path:
    return Path(f"{sock}.lock")


def _why(exc: OSError) -> str:
    if isinstance(exc, FileNotFoundError):
        return "no such file"
    if isinstance(exc, ConnectionRefusedError):
        return "nothing listens"
    if isinstance(exc, PermissionError):
        return "permission denied: commanding needs the daemon's group"
    return exc.strerror or str(exc)


def connect(paths: list[Path], timeout: float) -> tuple[socket.socket, Path]:
    """A connected socket to the first of ``paths`` that answers, and its path; CommandError
    naming each path tried and why, when none does."""
    tried = []
    for p in paths:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(str(p))
        except OSError as exc:
            sock.close()
            tried.append(f"{p} ({_why(exc)})")
            continue
        why = peer.server_problem(sock)  # before anything is sent: a squatter gets nothing
        if why:
            sock.close()
            tried.append(f"{p} ({why})")
            continue
        return sock, p
    raise CommandError("no daemon answers: tried " + ", ".join(tried))


def _open_lock(path: Path) -> int:
    """The lock file, opened without following a link, in a safe directory, and ours: another
    user's file there is removed where we may (as peer.claim does for the socket)."""
    why = peer.dir_problem(path.parent)
    if why:
        raise CommandError(f"refusing to put the lock file in {path.parent}: {why}")
    for _ in range(2):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        except OSError as exc:
            raise CommandError(f"cannot create the lock file {path}: {exc.strerror or exc}") from None
        owner = peer.squatter(path, os.fstat(fd))
        if not owner:
            return fd
        os.close(fd)
        if not peer.may_remove(path):
            break
        path.unlink(missing_ok=True)
    raise CommandError(f"{owner}: remove it, or give this daemon its own --socket")


def hold_lock(sock: Path) -> int:
    """Lock ``sock``'s lock file for the life of this process (the fd is returned, to close at
    exit); CommandError if another daemon holds it. Taken before the rig is opened, so that a
    second daemon never touches a rig the first one drives."""
    path = lock_path(sock)
    fd = _open_lock(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise CommandError(f"another daemon (pid {pid}) holds {path}: "
                           "stop it, or give this one its own --socket") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd
