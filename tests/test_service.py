"""The service process through its socket, on the real daemon (`pneuservo run` on the sim rig).

Every request here crosses the whole path: client -> Unix socket -> service process ->
pipes -> loop process -> Drive -> reply. The loop runs at its real 1 kHz rate with the
real-time measures off (a shared test machine).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import PNEUSERVO
from pneuservo.config import load
from pneuservo.config.loader import DEFAULT_CONFIG, parse_yaml
from pneuservo.daemon import ipc, service

GROUP = "nogroup"  # the socket's group; nobody (65534) is in it only when we say so
GID = 65534


def write_config(path: Path, sock: Path, records: Path, sections: dict | None = None, **daemon: object) -> None:
    data = parse_yaml(DEFAULT_CONFIG.read_text())
    data["realtime"] = {"enabled": False}
    data["daemon"] = {"socket": str(sock), "group": GROUP, "max_line": 4096, "max_clients": 16,
                      "reply_timeout": 0.5, **daemon}
    data["telemetry"] = {"directory": str(records), "flush_interval": 0.1, "fsync": False}
    # a shared test machine misses deadlines now and then; the overrun fault is tested elsewhere
    data["safety"] = {"overrun_max": 1_000_000}
    data.update(sections or {})
    path.write_text(yaml.safe_dump(data))


class Daemon:
    """`pneuservo run` in a subprocess, with its own config file and a socket it can share
    with a second uid (the directory is traversable, the socket file is 0660)."""

    def __init__(self, sections: dict | None = None, **daemon: object) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="pneuservo-test-", dir="/tmp"))
        os.chmod(self.dir, 0o711)
        self.sock, self.config, self.records = self.dir / "d.sock", self.dir / "d.yaml", self.dir / "rec"
        self.sock = Path(str(daemon.pop("socket", self.sock)))
        write_config(self.config, self.sock, self.records, sections, **daemon)
        self.proc = subprocess.Popen([*PNEUSERVO, "run", "--config", str(self.config), "--duration", "120"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.logs = ""
        deadline = time.monotonic() + 90  # a loaded 2-core PC can take tens of seconds to spawn and import
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"the daemon exited: {self.proc.communicate()[1][-2000:]}")
            try:
                if self.request("status")["ok"]:
                    return
            except OSError:
                pass
            time.sleep(0.1)
        self.stop()
        raise AssertionError("the daemon did not answer within 90 s")

    def connect(self) -> socket.socket:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(10)
        s.connect(str(self.sock))
        return s

    def request(self, cmd: str, args: dict | None = None, req_id: object = 1) -> dict:
        with self.connect() as s:
            s.sendall(json.dumps({"id": req_id, "cmd": cmd, "args": args or {}}).encode() + b"\n")
            return json.loads(s.makefile("rb").readline())

    def status(self) -> dict:
        reply = self.request("status")
        assert reply["ok"], reply
        return reply["result"]

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, self.logs = self.proc.communicate(timeout=30)
        self.socket_left = self.sock.exists()
        shutil.rmtree(self.dir, ignore_errors=True)
        return self.logs


@pytest.fixture(scope="module")
def daemon():
    d = Daemon()
    yield d
    d.stop()
    assert d.proc.returncode == 0, d.logs[-2000:]
    assert not d.socket_left, "the service left its socket behind"


def lines(s: socket.socket, n: int) -> list[dict]:
    f = s.makefile("rb")
    return [json.loads(f.readline()) for _ in range(n)]


def test_the_socket_has_the_configured_mode_and_group(daemon):
    st = daemon.sock.stat()
    assert st.st_mode & 0o777 == 0o660
    assert st.st_gid == GID


def probe_as(gid: int, groups: list[int], path: Path) -> str:
    """Connect as uid 65534 with these groups (a forked child): 'EACCES', or the status reply's ok."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: drop to the second uid, try, report, never return into pytest
        try:
            os.close(r)
            os.setgroups(groups)
            os.setgid(gid)
            os.setuid(65534)
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(10)
            try:
                s.connect(str(path))
            except PermissionError:
                os.write(w, b"EACCES")
            else:
                s.sendall(b'{"id": 1, "cmd": "status"}\n')
                os.write(w, str(json.loads(s.makefile("rb").readline())["ok"]).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        out = f.read().decode()
    os.waitpid(pid, 0)
    return out


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as a second uid")
def test_a_client_outside_the_group_is_refused_and_one_inside_is_served(daemon):
    assert probe_as(1, [], daemon.sock) == "EACCES"
    assert probe_as(GID, [GID], daemon.sock) == "True"


def test_garbage_and_oversized_lines_get_errors_and_the_connection_goes_on(daemon):
    with daemon.connect() as s:
        s.sendall(b"\x00\xffgarbage\n" + b"{" * 5000 + b"\n" + b'{"id": 2, "cmd": "statsu"}\n'
                  + b'{"id": 3, "cmd": "faults"}\n')
        r = lines(s, 4)
    assert r[0] == {"id": None, "ok": False, "error": "request is not UTF-8"}
    assert r[1] == {"id": None, "ok": False, "error": "request too long: more than 4096 bytes"}
    assert r[2] == {"id": 2, "ok": False, "error": "unknown command 'statsu' (did you mean 'status'?)"}
    assert r[3]["id"] == 3 and r[3]["ok"] and isinstance(r[3]["result"]["faults"], list)


def test_a_half_closed_client_gets_its_answers(daemon):
    with daemon.connect() as s:
        s.sendall(b'{"id": "a", "cmd": "faults"}\n{"id": "b", "cmd": "status"}')  # the last without newline
        s.shutdown(socket.SHUT_WR)
        f = s.makefile("rb")
        got = [json.loads(line) for line in f]
    # status is answered by the service at once, faults by the loop: match replies by id
    assert sorted((r["id"], r["ok"]) for r in got) == [("a", True), ("b", True)]


def test_many_clients_at_once_are_all_answered_and_the_excess_refused(daemon):
    socks = [daemon.connect() for _ in range(20)]
    files = [s.makefile("rb") for s in socks]
    time.sleep(0.3)  # let the service accept them all before anyone writes
    try:
        for i, s in enumerate(socks):
            try:
                s.sendall(json.dumps({"id": i, "cmd": "faults"}).encode() + b"\n"
                          + json.dumps({"id": 100 + i, "cmd": "status"}).encode() + b"\n")
            except BrokenPipeError:
                pass  # one of the excess: told and closed already
        served, refused = 0, 0
        for i, f in enumerate(files):
            first = json.loads(f.readline())
            if first.get("error") == "faults: too many clients (16): this reserved connection may only " \
                                     "disable, quick-stop or ask the status":
                assert first["id"] == i and f.readline() == b""  # its one request answered, then closed
                refused += 1
                continue
            second = json.loads(f.readline())
            assert sorted([(first["id"], first["ok"]), (second["id"], second["ok"])]) == [(i, True), (100 + i, True)]
            served += 1
    finally:
        for f in files:
            f.close()  # a socket with an open makefile() stays open after close(): the next test would find 16
        for s in socks:
            s.close()
    assert (served, refused) == (16, 4)


def test_enable_move_and_motion_complete(daemon):
    assert daemon.request("enable")["ok"]
    reply = daemon.request("move", {"position": 0.2, "tolerance": 0.002, "dwell": 0.05}, req_id=11)
    assert reply["id"] == 11 and reply["ok"], reply
    time.sleep(0.15)  # past the status published in the move's own cycle (it predates the move)
    deadline = time.monotonic() + 10
    while not (st := daemon.status())["motion_done"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert st["motion_done"] and st["state"] == "enabled"
    assert abs(st["x"] - 0.2) < 0.002
    assert st["age"] < 1.0  # the loop's status is fresh
    refused = daemon.request("move", {"position": 0.5})
    assert refused == {"id": 1, "ok": False,
                       "error": "move: position 0.5 m is outside the software end positions [0.005, 0.295] m"}
    assert daemon.request("disable")["result"]["state"] == "disabled"


def test_bad_gains_are_refused_with_the_reason_and_good_ones_apply(daemon):
    bad = daemon.request("gains", {"kind": "mdsc", "values": {"k1": -1}})
    assert bad["error"] == "gains: mdsc.k1: must be > 0 1/s, got -1.0"
    bad = daemon.request("gains", {"kind": "dsc", "values": {"tau3": 0.001}})
    assert "controller.dsc.tau3: filter time constant 0.001 s is below two sample periods" in bad["error"]
    good = daemon.request("gains", {"kind": "mdsc", "values": {"k1": 80}})
    assert good["ok"], good


def test_a_second_daemon_on_a_live_socket_refuses_to_start(daemon):
    cfg = load(daemon.config)
    loop_end, service_end = ipc.make_channels(0)
    try:
        with pytest.raises(ipc.ServiceError, match=f"another daemon is listening on {daemon.sock}"):
            service.spawn(loop_end, service_end, cfg)
    finally:
        loop_end.close()
    assert daemon.status()["state"]  # the first one is untouched


def test_a_stale_socket_file_is_replaced_and_removed_on_exit(tmp_path):
    path = tmp_path / "stale.sock"
    dead = socket.socket(socket.AF_UNIX)
    dead.bind(str(path))
    dead.close()  # the file stays, nobody listens
    cfg = load()
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, socket=str(path), mode=0o600))
    loop_end, service_end = ipc.make_channels(0)
    proc = service.spawn(loop_end, service_end, cfg)
    assert path.stat().st_mode & 0o777 == 0o600
    loop_end.close()  # the loop side closing is the service's stop
    proc.join(20)
    assert proc.exitcode == 0
    assert not path.exists()


def test_reload_sighup_recording_and_a_loop_that_does_not_answer():
    d = Daemon()
    try:
        good = d.config.read_text()
        bad = yaml.safe_load(good)
        bad["controller"]["mdsc"] = {"k1": 50.0, "k2": -5.0}  # one bad value: the file is refused whole
        d.config.write_text(yaml.safe_dump(bad))
        r = d.request("reload")
        assert r == {"id": 1, "ok": False, "error": f"reload: refused, nothing changed: {d.config}: "
                                                    "controller.mdsc.k2: must be > 0 1/s, got -5.0"}
        d.config.write_text(good)
        assert d.request("reload")["result"] == {"reloaded": True}
        d.proc.send_signal(signal.SIGHUP)  # the loop forwards it; the service reloads

        for outside in ("/tmp/elsewhere.npy", "../escape.npy"):  # a client never picks where the service writes
            refused = d.request("record", {"action": "start", "path": outside})
            assert not refused["ok"] and refused["error"] == (
                f"record: {outside}: outside telemetry.directory ({d.records}): "
                "a recording path is relative to it and stays inside it")
        start = d.request("record", {"action": "start", "path": "run1.npy"})
        assert start["ok"] and start["result"]["path"] == str(d.records / "run1.npy")
        assert not d.request("record", {"action": "start"})["ok"]  # already recording
        time.sleep(0.5)
        stop = d.request("record", {"action": "stop"})["result"]
        data = np.load(d.records / "run1.npy")
        assert stop["records"] == len(data) > 100
        assert np.all(np.diff(data["t"]) > 0)

        os.kill(d.proc.pid, signal.SIGSTOP)  # the loop stops answering; the service does not
        try:
            r = d.request("enable")
        finally:
            os.kill(d.proc.pid, signal.SIGCONT)
        assert r == {"id": 1, "ok": False, "error": "enable: no answer from the loop within 0.5 s"}
        time.sleep(0.3)
    finally:
        logs = d.stop()
    events = [json.loads(line) for line in logs.splitlines() if line.startswith("{")]
    names = [e["event"] for e in events]
    assert names.count("reloaded") == 2, names  # the command, then SIGHUP
    assert "record_start" in names and "record_stop" in names and "late_reply" in names
    assert d.proc.returncode == 0


def test_the_daemon_section_refuses_bad_values_in_one_line():
    from pneuservo.errors import ConfigError

    assert load(None, ["daemon.mode=0640"]).daemon.mode == 0o640  # YAML 0640 is octal
    with pytest.raises(ConfigError, match=r"daemon.mode: 0o60 would lock the service out of its own socket"):
        load(None, ["daemon.mode=0060"])
    with pytest.raises(ConfigError, match=r"daemon.socket: must be a path of at most 107 bytes"):
        load(None, ["daemon.socket=/" + "x" * 120])
    with pytest.raises(ConfigError, match=r"daemon.max_line: must be >= 256 B, got 10"):
        load(None, ["daemon.max_line=10"])
