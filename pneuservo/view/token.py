"""The command token: a shared secret the daemon writes at start, the view asks the browser for.

The service process generates a fresh token each time it starts (``write_token``) and puts
it in a file of mode 0640, owned by the service's group (``daemon.group``), so only that
group can read it. ``pneuservo view`` reads it at every command (a restarted daemon has a
new token: the old one stops working at once) and refuses a command whose token does not
match. The file sits next to the command socket (``pneuservo.token`` beside
``pneuservo.sock``) unless ``daemon.token_file`` names it.

Socket access is already limited to that group (daemon.mode 0660); the token adds the
browser's side: a page is only as trusted as whoever could read the file.
"""

from __future__ import annotations

import grp
import hmac
import os
import secrets
from pathlib import Path

MODE = 0o640
MAX_TOKEN = 256  # bytes: a longer presented token is refused before any comparison


def token_path(dcfg, socket_path: Path | str | None = None) -> Path:
    """Where the token lives: daemon.token_file, else beside the socket with suffix .token."""
    from pneuservo.daemon import paths

    return paths.token_path(dcfg, socket_path if socket_path is not None else paths.client_path(dcfg))


def write_token(path: Path, group: str = "") -> str:
    """A new random token, written atomically to ``path`` with mode 0640 (and the group's
    ownership when ``group`` is set); no reader ever sees the file wider or half-written."""
    token = secrets.token_urlsafe(32)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    old = os.umask(0o777 & ~MODE)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, MODE)
    finally:
        os.umask(old)
    try:
        if group:
            os.fchown(fd, -1, grp.getgrnam(group).gr_gid)
        os.fchmod(fd, MODE)
        os.write(fd, token.encode() + b"\n")
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    os.replace(tmp, path)
    return token


def read_token(path: Path) -> str | None:
    """The token in ``path``, or None if there is none we may read."""
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_TOKEN + 2).decode("ascii", "replace").strip()
    except OSError:
        return None
    return text or None


def check(presented: str | None, path: Path) -> tuple[bool, str]:
    """(True, "") if ``presented`` is the daemon's current token, else (False, why)."""
    if not presented:
        return False, "no token: this page is read-only"
    if len(presented) > MAX_TOKEN:
        return False, "token too long"
    expected = read_token(path)
    if expected is None:
        return False, f"cannot read the daemon's token file {path} (needs the daemon's group)"
    if not hmac.compare_digest(presented.encode("utf-8", "replace"), expected.encode()):
        return False, "wrong token (the daemon writes a new one at each start)"
    return True, ""


def remove_token(path: Path, token: str) -> None:
    """Remove the file if it still holds our token (a successor daemon may have replaced it)."""
    if read_token(path) == token:
        Path(path).unlink(missing_ok=True)
