"""Faults you can find afterwards: logged at error level with everything, persisted in the
state directory across a restart, and a systemd watchdog that a latched fault does not stop."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from conftest import PNEUSERVO
from pneuservo.daemon import faultlog
from pneuservo.daemon.faultlog import FaultLog, state_directory
from test_service import Daemon

RT = {"realtime": {"enabled": True, "priority": 50, "spin": 0.0, "mlockall": False}}
REC = {"t": 1.5, "code": 201, "name": "dsp_heartbeat", "level": "disable", "message": "no DSP heartbeat", "value": 0.4}


def test_the_history_is_written_atomically_bounded_and_read_back_as_earlier(tmp_path):
    path = tmp_path / "state" / "faults.json"
    log = FaultLog(path, keep=5)
    assert log.load() == "" and log.earlier() == []
    for i in range(8):
        log.add({**REC, "t": float(i)}, wall=1.7e9 + i)
    assert log.flush(0.0) == "" and not log.dirty
    assert log.flush(0.5) == ""  # nothing new: no write
    data = json.loads(path.read_text())
    assert [r["t"] for r in data["faults"]] == [3.0, 4.0, 5.0, 6.0, 7.0]  # the newest 5
    assert data["faults"][0]["time"] == "2023-11-14T22:13:23.000Z" and data["faults"][0]["run"] == log.run
    assert oct(path.stat().st_mode & 0o777) == "0o640"
    assert [p.name for p in path.parent.iterdir()] == ["faults.json"]  # no temporary left behind
    later = FaultLog(path)
    later.run = "a later run"
    assert later.load() == ""
    assert [r["code"] for r in later.earlier()] == [201] * 5
    s = later.summary()
    assert s["earlier"] == 5 and s["this_run"] == 0 and s["last_earlier"]["code"] == 201


def test_a_broken_history_is_set_aside_and_the_daemon_starts_empty(tmp_path):
    path = tmp_path / "faults.json"
    path.write_text('{"faults": [1, 2')
    log = FaultLog(path)
    why = log.load()
    assert "unreadable fault history" in why and "\n" not in why and log.records == []
    assert (tmp_path / "faults.json.bad").exists() and not path.exists()
    os.mkfifo(path)  # not a regular file: never opened (a FIFO would block the service)
    assert "not a regular file" in FaultLog(path).load()


def test_a_write_that_fails_is_reported_not_raised(tmp_path):
    (tmp_path / "file").write_text("")
    log = FaultLog(tmp_path / "file" / "faults.json")  # below a regular file: fails even for root
    log.add(REC, 0.0)
    why = log.flush(0.0, force=True)
    assert why.startswith(f"cannot write {tmp_path}/file/faults.json: ") and log.error == why
    assert log.summary()["error"] == why


def test_the_state_directory_follows_systemd_then_xdg(monkeypatch):
    from pneuservo.daemon.server import DaemonConfig

    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/pneuservo")
    assert state_directory(DaemonConfig()) == Path("/var/lib/pneuservo")
    assert state_directory(DaemonConfig(state_directory="/srv/x")) == Path("/srv/x")
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("XDG_STATE_HOME", "/home/a/.state")
    assert state_directory(DaemonConfig()) == Path("/home/a/.state/pneuservo")


def notify_socket(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(0.2)
    return s


def messages(s: socket.socket, until: float) -> list[str]:
    out = []
    while time.monotonic() < until:
        try:
            out.append(s.recv(4096).decode())
        except TimeoutError:
            pass
    return out


def fault_by_stopping(d: Daemon) -> dict:
    """A real fault on the in-process rig: the loop stopped for 1 s misses the DSP's heartbeat."""
    os.kill(d.proc.pid, signal.SIGSTOP)
    time.sleep(1.0)
    os.kill(d.proc.pid, signal.SIGCONT)
    deadline = time.monotonic() + 10
    while (st := d.status())["state"] != "fault" and time.monotonic() < deadline:
        time.sleep(0.05)
    return st


@pytest.mark.slow
def test_a_fault_is_logged_at_error_kept_across_a_restart_and_the_watchdog_goes_on(monkeypatch):
    state = Path(tempfile.mkdtemp(prefix="pneuservo-state-", dir="/tmp"))
    wd = notify_socket(state / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", str(state / "notify"))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # WATCHDOG=1 every 1 s while the loop is healthy
    # SCHED_FIFO without the spin: the loop keeps its rate on a shared, loaded PC, so the
    # watchdog's overrun criterion holds and only the fault could stop it (it must not)
    d = Daemon(RT, state_directory=str(state))
    try:
        st = fault_by_stopping(d)
        assert st["state"] == "fault" and st["fault"], st
        code = st["fault"]
        # latched, and the watchdog still fed: systemd would not kill and restart it
        got = messages(wd, time.monotonic() + 3.5)
        assert sum("WATCHDOG=1" in m for m in got) >= 2, got
        assert d.status()["state"] == "fault"
    finally:
        logs = d.stop()
        wd.close()
    events = [json.loads(line) for line in logs.splitlines() if line.startswith("{")]
    faults = [e for e in events if e["event"] == "fault"]
    assert faults and faults[0]["level"] == "error" and faults[0]["code"] == code
    assert {"name", "message", "value", "t", "fault_level"} <= set(faults[0]) and faults[0]["message"]
    saved = json.loads((state / faultlog.FILE).read_text())["faults"]
    assert code in [r["code"] for r in saved]

    monkeypatch.delenv("NOTIFY_SOCKET")
    d2 = Daemon(RT, state_directory=str(state))
    try:
        assert d2.status()["state"] != "enabled"  # a restart never moves on its own
        hist = d2.status()["service"]["fault_history"]
        assert hist["earlier"] >= 1 and hist["error"] == "" and hist["last_earlier"]["code"] == code
        res = subprocess.run([*PNEUSERVO, "ctl", "--socket", str(d2.sock), "--json", "faults"], capture_output=True,
                             text=True, timeout=30)
        reply = json.loads(res.stdout)["result"]
        assert code in [r["code"] for r in reply["earlier"]]
        assert all(r["time"].endswith("Z") for r in reply["earlier"])
        assert len({r["run"] for r in reply["earlier"]}) == 1  # one earlier run
        res = subprocess.run([*PNEUSERVO, "ctl", "--socket", str(d2.sock), "faults"], capture_output=True,
                             text=True, timeout=30)
        assert "earlier:" in res.stdout and f"code={code}" in res.stdout, res.stdout
    finally:
        d2.stop()
