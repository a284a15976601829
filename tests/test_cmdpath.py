"""The command path that nothing can lock: the attacks of issue 11 against a real daemon.

Slowloris (idle and half-written connections holding every place), a local stop that
still gets through, and the time-outs that free the places again; each protection is
counted in `ctl status` (service.connections), which the fault report reads.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time

import pytest

from conftest import PNEUSERVO
from test_service import Daemon


def hold(path, n: int, half: bool) -> list[socket.socket]:
    """n connections to the socket, idle (nothing sent) or half-written (a line never ended)."""
    out = []
    for i in range(n):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5)
        s.connect(str(path))
        if half:
            s.sendall(b'{"id": %d, "cmd": "sta' % i)
        out.append(s)
    return out


@pytest.fixture(scope="module")
def daemon():
    # the defaults (64 places, 4 reserved), with time-outs short enough to watch
    d = Daemon(max_clients=64, idle_timeout=5.0, line_timeout=3.0)
    yield d
    d.stop()
    assert d.proc.returncode == 0, d.logs[-2000:]


def enable(daemon) -> None:
    daemon.request("reset-fault")  # an earlier test may have left a load-induced fault
    reply = daemon.request("enable")
    assert reply["ok"] and reply["result"]["state"] == "enabled", reply


def ctl(daemon, *args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run([*PNEUSERVO, "ctl", "--socket", str(daemon.sock), *args], capture_output=True,
                          text=True, timeout=timeout)


def test_a_local_stop_gets_through_slowloris_and_the_places_come_back(daemon):
    enable(daemon)
    deadline = time.monotonic() + 10
    while (st := daemon.status())["service"]["clients"] > 1 and time.monotonic() < deadline:
        time.sleep(0.05)  # the service has seen our earlier connections close: every place is free
    before = st["service"]["connections"]
    attackers = hold(daemon.sock, 40, half=False) + hold(daemon.sock, 40, half=True)  # > 64 + 4
    try:
        time.sleep(0.3)  # the service has accepted them all: every place is held ...
        attackers += hold(daemon.sock, 8, half=True)  # ... even one our last request left as it closed
        time.sleep(0.1)
        # a reserved place takes a stop only, and says so in one line
        refused = daemon.request("enable")
        assert refused == {"id": 1, "ok": False, "error": "enable: too many clients (64): this reserved "
                                                          "connection may only disable or quick-stop"}, \
            (refused, daemon.request("status")["result"]["service"])
        t0 = time.monotonic()
        stop = daemon.request("quick-stop")  # a stop on a raw connection: no interpreter start-up in the time
        took = time.monotonic() - t0
        assert stop["ok"], stop
        res = ctl(daemon, "disable")  # and as a user types it
        assert res.returncode == 0, res.stderr
        # disabled, or already in fault (a loaded PC can starve the sim's DSP heartbeat): safe either way
        assert "state: disabled" in res.stdout or "state: fault" in res.stdout, res.stdout
        # the half-written lines time out first (line_timeout), then the idle ones (idle_timeout)
        for s in attackers:
            s.settimeout(10)
            try:
                data = s.recv(4096)
            except OSError:
                data = b""
            assert data == b"" or json.loads(data.splitlines()[0])["error"].endswith("closed"), data
        st = daemon.status()
        after = st["service"]["connections"]
        assert st["state"] in ("disabled", "fault")
        delta = {k: after[k] - before[k] for k in after}
        # every attacker was closed one way, counted: the 40 idle ones held ordinary places;
        # of the 48 half-written ones, 24 held the rest, and 24 passed through the 4 reserved places
        assert delta["idle_timeouts"] == 40 and delta["line_timeouts"] + delta["evicted"] == 48, delta
        assert delta["evicted"] >= 19 and delta["reserved"] >= 23, delta
        assert after["reserved_open"] == 0 and st["service"]["clients"] == 1
    finally:
        for s in attackers:
            s.close()
    assert took < 1.0, f"quick-stop took {took:.2f} s"  # no wait for a place


def test_a_half_line_is_closed_with_one_line_after_the_line_timeout(daemon):
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(10)
        s.connect(str(daemon.sock))
        s.sendall(b'{"id": 1, "cmd": "status"}\n')  # a whole request resets nothing: it is answered
        f = s.makefile("rb")
        assert json.loads(f.readline())["ok"]
        t0 = time.monotonic()
        for ch in b'{"id": 2, "cmd"':  # slowloris: one byte at a time, never a newline
            s.sendall(bytes([ch]))
            time.sleep(0.05)
            if time.monotonic() - t0 > 1.0:
                break
        line = f.readline()
        took = time.monotonic() - t0
        assert json.loads(line) == {"id": None, "ok": False,
                                    "error": "request line incomplete after 3 s: connection closed"}
        assert f.readline() == b"" and 2.9 < took < 6.0
        f.close()


def test_a_flood_of_requests_does_not_delay_a_stop(daemon):
    """64 connections pipelining loop commands: a stop still jumps the queue."""
    enable(daemon)
    socks = hold(daemon.sock, 30, half=False)
    try:
        burst = b"".join(json.dumps({"id": i, "cmd": "faults"}).encode() + b"\n" for i in range(32))
        for s in socks:
            s.sendall(burst)
        t0 = time.monotonic()
        reply = daemon.request("disable")
        took = time.monotonic() - t0
        assert reply["ok"] and reply["result"]["state"] in ("disabled", "fault"), reply
        assert took < 1.0, f"disable waited {took:.2f} s behind the flood"
    finally:
        for s in socks:
            s.close()
