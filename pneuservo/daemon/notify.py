"""sd_notify without a dependency: one datagram to $NOTIFY_SOCKET.

systemd's protocol (sd_notify(3)): newline-separated ``KEY=VALUE`` assignments in one
AF_UNIX datagram to the path in $NOTIFY_SOCKET; a leading '@' names an abstract socket.
Without the variable every call is a no-op, so the loop calls it unconditionally. The
socket is opened once and kept: a send is one non-blocking syscall, cheap enough for the
loop's rate-limited WATCHDOG=1. Errors are swallowed (and counted): systemd going away must
never stop the loop.
"""

from __future__ import annotations

import os
import socket

_sock: socket.socket | None = None
_addr: str | bytes | None = None
_env: str | None = None
failures = 0


def _address(path: str) -> str | bytes:
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


def _socket() -> socket.socket | None:
    global _sock, _addr, _env
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return None
    if _sock is None or path != _env:
        if _sock is not None:
            _sock.close()
        _sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        _sock.setblocking(False)
        _addr, _env = _address(path), path
    return _sock


def sd_notify(state: str) -> bool:
    """Send ``state`` (e.g. 'READY=1', 'WATCHDOG=1', 'STATUS=enabled'); True if it was sent."""
    global failures
    try:
        sock = _socket()
        if sock is None:
            return False
        sock.sendto(state.encode(), _addr)
        return True
    except OSError:
        failures += 1
        return False


def watchdog_interval() -> float | None:
    """The period [s] at which to send WATCHDOG=1: half of $WATCHDOG_USEC (as sd_watchdog_enabled(3)
    advises), or None when systemd asked for no watchdog or it is meant for another process."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


def close() -> None:
    global _sock, _env
    if _sock is not None:
        _sock.close()
    _sock, _env = None, None
