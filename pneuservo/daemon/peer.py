"""Who may be at either end of the command socket: its directory, its file, and the process
at the other end (SO_PEERCRED), checked the way ssh-agent and systemd check theirs.

- The directory (``dir_problem``): a real directory (not a symlink), owned by root or by
  us, and if the group or others may write it, sticky (so nobody else can remove or replace
  a file in it: /tmp is root's, mode 1777). The daemon binds nowhere else, and a client
  skips a candidate in such a directory.
- A socket file someone else left at our path (``squatter``): in a sticky directory only its
  owner, the directory's owner or root may remove it. The daemon removes it if it may (root,
  or its own directory) and says so; otherwise it refuses to start in one line.
- The server checks each connection's credentials (``peer_allowed``): root, the daemon's own
  uid, or a member of the socket's group (primary or supplementary, SO_PEERGROUPS), so a
  socket mode or directory made too wide by mistake still admits only the group.
- A client checks the server before it sends anything (``server_problem``): the process
  listening must run as root, as the daemon's user (DAEMON_USER, systemd's User=) or as the
  client itself, so a socket squatted by another user cannot take a command or answer a
  fake 'ok'.
"""

from __future__ import annotations

import grp
import os
import pwd
import socket
import stat
import struct
from pathlib import Path

DAEMON_USER = "pneuservo"  # systemd/pneuservo.sysusers and the unit's User=
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)  # Linux >= 4.13
_UCRED = struct.Struct("3i")  # pid, uid, gid


def dir_problem(d: Path) -> str:
    """"" if ``d`` is a safe home for the socket, else the reason (module docstring)."""
    try:
        st = os.lstat(d)
    except OSError as exc:
        return f"{d}: {exc.strerror or exc}"
    if stat.S_ISLNK(st.st_mode):
        return f"{d} is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return f"{d} is not a directory"
    if st.st_uid not in (0, os.geteuid()):
        return f"{d} is owned by uid {st.st_uid}, not by root or by us (uid {os.geteuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        return f"{d} is writable by others (mode {stat.S_IMODE(st.st_mode):04o}) without the sticky bit"
    return ""


def squatter(path: Path, st: os.stat_result) -> str:
    """"" if the existing file ``path`` (lstat ``st``) is ours to replace, else whose it is."""
    if st.st_uid in (0, os.geteuid()):
        return ""
    return f"{path} belongs to uid {st.st_uid}, not to us (uid {os.geteuid()})"


def may_remove(path: Path) -> bool:
    """Whether we may unlink another user's file at ``path``: root, or the directory is ours."""
    try:
        return os.geteuid() == 0 or os.lstat(path.parent).st_uid == os.geteuid()
    except OSError:
        return False


def peer_cred(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a connected Unix socket."""
    return _UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))


def peer_groups(sock: socket.socket) -> set[int]:
    """The peer's supplementary groups (empty where the kernel cannot tell)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, 1024)  # 256 groups: Python's largest buffer
    except OSError:
        return set()
    return set(struct.unpack(f"{len(raw) // 4}I", raw[: len(raw) // 4 * 4]))


def group_id(group: str) -> int:
    """The gid of daemon.group ('' is our own group); KeyError if there is no such group."""
    return grp.getgrnam(group).gr_gid if group else os.getegid()


def peer_allowed(sock: socket.socket, gid: int) -> tuple[bool, str]:
    """(True, "") if the peer is root, us, or in group ``gid``; else (False, why)."""
    try:
        _, uid, pgid = peer_cred(sock)
    except OSError as exc:
        return False, f"cannot read the peer's credentials: {exc.strerror or exc}"
    if uid in (0, os.geteuid()) or pgid == gid or gid in peer_groups(sock):
        return True, ""
    try:
        name = grp.getgrgid(gid).gr_name
    except KeyError:
        name = str(gid)
    return False, f"uid {uid} is not in the daemon's group {name}: refused"


def trusted_uids() -> set[int]:
    """Whom a client accepts as the daemon: root, DAEMON_USER (if it exists) and itself."""
    out = {0, os.geteuid()}
    try:
        out.add(pwd.getpwnam(DAEMON_USER).pw_uid)
    except KeyError:
        pass
    return out


def server_problem(sock: socket.socket) -> str:
    """"" if the process listening on the connected ``sock`` is one a client may trust."""
    try:
        pid, uid, _ = peer_cred(sock)
    except OSError as exc:
        return f"cannot read the daemon's credentials: {exc.strerror or exc}"
    if uid in trusted_uids():
        return ""
    return (f"served by uid {uid} (pid {pid}), not by root, {DAEMON_USER} or you: "
            "refusing to send (a squatted socket?)")


def claim(path: Path, warn=lambda message: None) -> str:
    """Make ``path`` free for the daemon's socket: "" when it is, else the one-line reason.
    A stale socket of ours is removed, a squatted one too when we may (``warn`` is told)."""
    why = dir_problem(path.parent)
    if why:
        return f"refusing to put the command socket in {path.parent}: {why}"
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return ""
    except OSError as exc:
        return f"{path}: {exc.strerror or exc}"
    if not stat.S_ISSOCK(st.st_mode):
        return f"{path} exists and is not a socket: refusing to replace it"
    owner = squatter(path, st)
    if owner:
        if not may_remove(path):
            return f"{owner} and we may not remove it: remove it, or set daemon.socket"
        path.unlink(missing_ok=True)  # whoever listens on it keeps an inode nobody can reach
        warn(f"removed {owner} (a squatted socket)")
        return ""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except (ConnectionRefusedError, FileNotFoundError):
        path.unlink(missing_ok=True)  # stale: nobody is listening
        return ""
    except OSError as exc:
        return f"{path} exists and cannot be probed: {exc.strerror or exc}"
    finally:
        probe.close()
    return f"another daemon is listening on {path}"
