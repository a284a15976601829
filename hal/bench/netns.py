"""A private network namespace for the cross-process bench on python-can's udp_multicast.

The namespace has only ``lo``, up, with multicast on and a route for 224.0.0.0/4, so that
multicast CAN frames between the processes started in it never reach a real network. A
sleeper process holds it open; every bench process enters it with
``nsenter --net=/proc/PID/ns/net``. It is torn down (its processes terminated, the sleeper
killed, the namespace gone with it) by ``close()``, which is safe to call twice.

    with NetNs() as ns:
        dsp = ns.popen(["pneuservo", "sim-plant", "-i", "udp_multicast", "-c", ns.group])
        ...

Needs CAP_SYS_ADMIN (root); as a normal user it uses a user namespace as well.
The shell equivalent for one command is hal/bench/netns.sh.
"""

from __future__ import annotations

import os
import subprocess
from typing import Any, Sequence

from pneuservo.errors import RigError

SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
# python-can's own IPv4 default group; a namespace is private, so every one can use it.
GROUP = "239.74.163.2"


class NetNs:
    """A network namespace held by a sleeper; ``popen``/``run`` start processes inside it."""

    def __init__(self, group: str = GROUP) -> None:
        self.group = group
        self._user = os.geteuid() != 0
        outer = ["unshare", "--user", "--map-root-user", "--net"] if self._user else ["unshare", "--net"]
        self._holder = subprocess.Popen(outer + ["sh", "-c", f"{SETUP} && echo ready && exec sleep infinity"],
                                        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)
        line = self._holder.stdout.readline().strip() if self._holder.stdout else ""
        if line != "ready":
            err = self._holder.stderr.read().strip() if self._holder.stderr else ""
            self._holder.kill()
            self._holder.wait()
            raise RigError(f"cannot create a network namespace: {err.splitlines()[-1] if err else 'no reason given'}")
        self.pid = self._holder.pid
        self._children: list[subprocess.Popen] = []
        self._closed = False
        self.closed_cleanly = True  # False once close() had to kill a process

    @property
    def enter(self) -> list[str]:
        """The command prefix that runs a program inside the namespace."""
        ns = f"/proc/{self.pid}/ns"
        if self._user:
            return ["nsenter", f"--user={ns}/user", f"--net={ns}/net", "--preserve-credentials", "--"]
        return ["nsenter", f"--net={ns}/net", "--"]

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen:
        """Start ``argv`` inside the namespace; it is terminated at ``close()`` if still running."""
        if self._closed:
            raise RigError("the network namespace is closed")
        proc = subprocess.Popen(self.enter + list(argv), **kwargs)
        self._children.append(proc)
        return proc

    def run(self, argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
        """Run ``argv`` inside the namespace to completion."""
        return subprocess.run(self.enter + list(argv), **kwargs)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for proc in self._children:
            if proc.poll() is None:
                proc.terminate()
        for proc in self._children:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.closed_cleanly = False
                proc.kill()
                proc.wait()
        self._holder.kill()
        self._holder.wait()
        for f in (self._holder.stdout, self._holder.stderr):
            if f is not None:
                f.close()

    def __enter__(self) -> "NetNs":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
