"""The command path that nothing can lock: the attacks of issue 11 against a real daemon.

Slowloris (idle and half-written connections holding every place), a local stop that
still gets through, and the time-outs that free the places again; each protection is
counted in `ctl status` (service.connections), which the fault report reads.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest

from conftest import PNEUSERVO
from pneuservo.daemon import peer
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
    d = Daemon(max_clients=64, idle_timeout=5.0, line_timeout=3.0, reply_timeout=5.0)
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
                                                          "connection may only disable, quick-stop or ask the status"}, \
            (refused, daemon.request("status")["result"]["service"])
        assert daemon.request("status")["result"]["service"]["connections"]["reserved_open"] >= 1  # status: allowed
        stop = daemon.request("quick-stop")  # a stop on a raw connection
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
        assert f.readline() == b"" and 2.9 < took < 30.0  # never before the time-out
        f.close()


def test_a_flood_of_requests_does_not_delay_a_stop(daemon):
    """30 connections pipeline 32 moves each, then a disable: the stop goes ahead of the
    flood, so most of the moves reach a disabled drive and are refused (queued behind them,
    all 960 would have been applied first)."""
    enable(daemon)
    socks = hold(daemon.sock, 30, half=False)
    try:
        burst = b"".join(json.dumps({"id": i, "cmd": "move", "args": {"position": 0.15}}).encode() + b"\n"
                         for i in range(32))
        for s in socks:
            s.sendall(burst)
        t0 = time.monotonic()
        reply = daemon.request("disable")
        took = time.monotonic() - t0
        assert reply["ok"] and reply["result"]["state"] in ("disabled", "fault"), reply
        applied = 0
        for s in socks:
            s.settimeout(60)
            f = s.makefile("rb")
            replies = [json.loads(f.readline()) for _ in range(32)]
            f.close()
            applied += sum(r["ok"] for r in replies)
    finally:
        for s in socks:
            s.close()
    # the order is the test; the time (a loaded PC's service parsing 960 lines) is for benchmarks
    assert applied < 480, f"{applied} of 960 moves ran before the disable ({took:.2f} s)"


# --- who is at either end: the socket's directory, squatters, SO_PEERCRED -----------------------

NOBODY = 65534


def as_nobody(fn, *args, gid: int = NOBODY) -> str:
    """Run fn(*args) in a forked child as uid 65534, group gid, no other groups; what it returns."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(gid)
            os.setuid(NOBODY)
            os.write(w, str(fn(*args)).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        out = f.read().decode()
    os.waitpid(pid, 0)
    return out


def squat(path: Path, ready: Path) -> str:
    """A fake daemon: answers every line 'ok' and reports what it was sent."""
    srv = socket.socket(socket.AF_UNIX)
    srv.bind(str(path))
    srv.listen(4)
    ready.touch()
    srv.settimeout(60)  # ctl starts slowly on a loaded PC
    got = b""
    try:
        conn, _ = srv.accept()
        conn.settimeout(3)
        try:
            got = conn.recv(4096)
            conn.sendall(b'{"id": 1, "ok": true, "result": {"state": "disabled"}}\n')
        except OSError:
            pass
    except OSError:
        pass
    return repr(got)


def sticky_dir() -> Path:
    d = Path(tempfile.mkdtemp(prefix="pneuservo-sticky-", dir="/tmp"))
    os.chmod(d, 0o1777)  # like /tmp: anyone may create, only the owner may remove
    return d


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a second uid")
def test_a_squatted_socket_gets_no_command_and_the_root_daemon_takes_its_path_back():
    d = sticky_dir()
    path, ready = d / "pneuservo.sock", d / "ready"
    result: dict = {}
    t = threading.Thread(target=lambda: result.setdefault("sent", as_nobody(squat, path, ready)))
    t.start()
    deadline = time.monotonic() + 10
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    res = subprocess.run([*PNEUSERVO, "ctl", "--socket", str(path), "disable"], capture_output=True, text=True,
                         timeout=30)
    t.join(90)
    assert res.returncode != 0 and "ok" not in res.stdout
    assert f"served by uid {NOBODY}" in res.stderr and "refusing to send" in res.stderr and \
        res.stderr.count("\n") == 1, res.stderr
    assert result["sent"] == "b''"  # the squatter was sent nothing
    assert path.stat().st_uid == NOBODY  # its file is still there: now the root daemon starts anyway
    daemon = Daemon(socket=str(path))
    try:
        assert path.stat().st_uid == 0
        res = subprocess.run([*PNEUSERVO, "ctl", "--socket", str(path), "disable"], capture_output=True,
                             text=True, timeout=30)
        assert res.returncode == 0, res.stderr
    finally:
        logs = daemon.stop()
        shutil.rmtree(d, ignore_errors=True)
    squatted = [json.loads(line) for line in logs.splitlines() if '"socket_squatted"' in line]
    assert squatted and squatted[0]["level"] == "warning" and f"uid {NOBODY}" in squatted[0]["detail"]


def test_the_daemon_refuses_a_directory_anyone_may_replace_its_socket_in(tmp_path):
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)  # world-writable, not sticky
    res = subprocess.run([*PNEUSERVO, "run", "--socket", str(open_dir / "s.sock"), "--duration", "1"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0
    assert f"{open_dir} is writable by others (mode 0777) without the sticky bit" in res.stderr
    assert not (open_dir / "s.sock").exists()
    assert peer.dir_problem(open_dir) != ""
    os.chmod(open_dir, 0o1777)
    assert peer.dir_problem(open_dir) == ""  # sticky and ours: like /tmp
    link = tmp_path / "link"
    link.symlink_to(open_dir)
    assert "symbolic link" in peer.dir_problem(link)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a second uid")
def test_the_server_checks_each_peers_credentials_against_the_group():
    """A socket made world-accessible by mistake (mode 0666) still serves only the group."""
    from test_service import GID, probe_as

    d = Daemon(mode=0o666)  # group nogroup (GID), as the module's other daemons
    try:
        def status_as_nobody() -> str:
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(30)  # a loaded PC
            s.connect(str(d.sock))
            try:
                s.sendall(b'{"id": 1, "cmd": "status"}\n')
            except OSError:
                pass  # refused and closed before we sent: the refusal is still there to read
            return s.makefile("rb").readline().decode()

        refused = json.loads(as_nobody(status_as_nobody, gid=1))  # uid nobody, group daemon
        assert refused == {"id": None, "ok": False, "error": f"uid {NOBODY} is not in the daemon's group nogroup: "
                                                               "refused"}
        assert probe_as(1, [GID], d.sock) == "True"  # a supplementary member (SO_PEERGROUPS)
        assert d.status()["service"]["connections"]["peer_refused"] == 1
    finally:
        d.stop()
