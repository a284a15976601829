"""`pneuservo run` as a real process on the built-in simulated rig: it runs, it is commanded
through `pneuservo ctl`, and every way it stops leaves the rig in its safe state.

The evidence of the safe state comes from two places the loop does not control: the
in-process DSP's own outputs (in the run's JSON summary) and the telemetry recording the
service wrote (its last record is the safe command the stop path sent)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

from conftest import PNEUSERVO, REPO, finish, last_json
from hal.config import RigConfig
from pneuservo.daemon.drive import DriveState
from pneuservo.daemon.loop import STATE_CODES
from pneuservo.daemon.telemetry import load

RIG = RigConfig()
SAFE_VALVE = 0.0 if RIG.valve.safe == "B" else 1.0
DISABLED = STATE_CODES[DriveState.DISABLED]
ENABLED = STATE_CODES[DriveState.ENABLED]
# For the real-time runs: a shared CI machine stalls its vCPUs for ms at a time, SCHED_FIFO or not,
# and a burst of overruns would quick-stop the motion these tests look at (the supervisor's own
# tests provoke that on purpose).
CALM = ["--set", "safety.overrun_max=1000"]


@pytest.fixture
def rundir() -> Iterator[Path]:
    """A short directory (AF_UNIX paths are limited to 107 bytes) for the socket and recordings."""
    d = Path(tempfile.mkdtemp(prefix="psrun-", dir="/tmp"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def start_run(d: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(PNEUSERVO + ["run", "--socket", str(d / "s.sock"), *extra], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def ctl(d: Path, *args: str, ok: bool = True) -> dict:
    res = subprocess.run(PNEUSERVO + ["ctl", "--socket", str(d / "s.sock"), "--json", *args], cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    if ok:
        assert res.returncode == 0, res.stderr
    return json.loads(res.stdout) if res.stdout.strip() else {"ok": False, "error": res.stderr}


def wait_for(d: Path, proc: subprocess.Popen, pred: Callable[[dict], bool], timeout: float = 30.0) -> dict:
    """Poll `ctl status` until pred(result) holds; the result."""
    deadline = time.monotonic() + timeout
    st: dict = {}
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        if (d / "s.sock").exists():
            reply = ctl(d, "status", ok=False)
            st = reply.get("result") or {}
            if reply.get("ok") and pred(st):
                return st
        time.sleep(0.1)
    raise AssertionError(f"status never satisfied the condition; last: {st}")


def check_safe_end(summary: dict, rec: np.ndarray) -> None:
    """The DSP was left safe, and the recording ends with the safe command, the drive disabled."""
    assert summary["dsp"]["state"] == "SAFE"
    assert summary["dsp"]["voltage"] == RIG.regulator.v_min == 0.0
    assert summary["dsp"]["valve"] == summary["dsp"]["safe_valve"] == RIG.valve.safe
    assert summary["state"] == "disabled" and summary["rig"]["voltage"] == 0.0
    last = rec[-1]
    assert last["voltage"] == 0.0 and last["valve"] == SAFE_VALVE and last["u"] == 0.0
    assert last["state"] == DISABLED
    assert np.all(np.diff(rec["seq"]) == 1)  # nothing lost between the ring and the file


def test_run_for_2_s_enabled_exits_0_with_the_rig_safe(rundir):
    proc = start_run(rundir, "--duration", "2", "--enable", "--trajectory", "sine:amplitude=0.03,frequency=1",
                     "--set", f"telemetry.directory={rundir}", "--record", "run.npy", *CALM)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
    summary = last_json(out)
    assert summary["reason"] == "duration" and 2.0 <= summary["t"] < 2.01
    loop = summary["loop"]
    assert loop["cycles"] + loop["missed"] == round(summary["t"] / 0.001)  # every 1 ms slot, run or skipped
    assert set(loop["phases"]) >= {"read", "control", "write", "telemetry", "commands"}
    assert 0 < loop["phases"]["control"]["p50"] < 1e-3
    assert summary["faults"] == []
    rec = load(rundir / "run.npy")
    check_safe_end(summary, rec)
    assert rec["seq"][0] == 0 and rec["t"][0] < 0.002  # --record keeps the run from its first cycle
    moving = rec[rec["state"] == ENABLED]
    assert len(moving) > 1500
    assert np.ptp(moving["x"]) > 0.04  # the 30 mm sine moved the piston, both ways
    assert np.abs(moving["x"] - moving["x_ref"])[200:].max() < 0.005
    assert np.any(moving["voltage"] > 0.5)
    assert '"event": "start"' in err and '"sched_fifo"' in err  # the measures were reported at start-up


def test_sigterm_during_motion_writes_the_safe_output_and_exits_0(rundir):
    proc = start_run(rundir, "--enable", "--trajectory", "sine:amplitude=0.05,frequency=2",
                     "--set", f"telemetry.directory={rundir}", "--record", "run.npy", "--no-realtime")
    try:
        st = wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        assert st["controller"] == "mdsc"
        time.sleep(0.3)  # some motion to interrupt
    finally:
        proc.send_signal(signal.SIGTERM)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
    summary = last_json(out)
    assert summary["reason"] == "SIGTERM"
    rec = load(rundir / "run.npy")
    check_safe_end(summary, rec)
    # It was driving until the signal: enabled in the last cycle before the safe end, with the
    # regulator commanded while enabled (the last cycle's own u can be ~0 so soon after enable).
    enabled = rec["state"] == ENABLED
    assert rec[-2]["state"] == ENABLED and (rec["voltage"][enabled] > 0.0).any()


def test_repeated_stop_signals_end_in_one_clean_stop(rundir):
    """systemd sends SIGTERM to the whole group, a user presses Ctrl-C twice: the signals that
    come while the stop runs, to its last line, change nothing (before, one that came after the
    loop had put the default handlers back killed the process, exit -15, and lost its summary)."""
    proc = start_run(rundir, "--enable", *CALM)
    try:
        wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
    finally:
        proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                break
            time.sleep(0.002)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
    summary = last_json(out)
    assert summary["reason"] == "SIGTERM" and summary["state"] == "disabled"
    assert "pneuservo run: stopped after" in err


def test_ctl_move_moves_the_piston_and_sighup_reloads(rundir):
    cfg = rundir / "rig.yaml"
    base = "safety: {overrun_max: 1000}\n"
    cfg.write_text(base + "controller:\n  kind: mdsc\n")
    proc = start_run(rundir, "--config", str(cfg), "--enable")
    try:
        st = wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        x0 = st["x"]
        target = x0 + 0.06
        reply = ctl(rundir, "move", f"{target}", "--tolerance", "0.002", "--dwell", "0.05", "--wait",
                    "--wait-timeout", "20")
        # --wait prints the status that showed the move done, not the move's reply from its start
        assert reply["ok"] and reply["result"]["motion_done"] is True and reply["result"]["target"] == target
        st = ctl(rundir, "status")["result"]  # --wait returned: the motion is done now, not later
        assert st["motion_done"] and st["mode"] == "move" and st["target"] == target
        assert st["x"] == pytest.approx(target, abs=0.002) and st["rig"]["x"] == pytest.approx(target, abs=0.002)
        assert st["loop"]["cycles"] > 0 and "wake_p99" in st["loop"]
        refused = ctl(rundir, "move", "0.4", ok=False)  # beyond the software end position
        assert not refused["ok"] and "move" in refused["error"]
        cfg.write_text(base + "controller:\n  kind: mdsc\n  mdsc: {k1: -5}\n")  # invalid: refused whole
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        cfg.write_text(base + "controller:\n  kind: mdsc\n")
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        st = wait_for(rundir, proc, lambda s: True)
        assert st["state"] == "enabled" and st["x"] == pytest.approx(target, abs=0.002)  # no bump
    finally:
        proc.send_signal(signal.SIGTERM)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
    assert "reload_refused" in err and "controller.mdsc.k1" in err
    assert '"event": "reloaded"' in err
    check_summary = last_json(out)
    assert check_summary["dsp"]["voltage"] == 0.0 and check_summary["state"] == "disabled"


def test_bad_arguments_are_one_line_errors(rundir):
    res = subprocess.run(PNEUSERVO + ["run", "--duration", "-1"], cwd=REPO, capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and "--duration" in res.stderr
    res = subprocess.run(PNEUSERVO + ["run", "--duration", "1", "--trajectory", "sine:amplitude=x"], cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and "trajectory" in res.stderr


def test_sd_notify_ready_watchdog_status_stopping(rundir):
    """systemd's side of Type=notify, on a real AF_UNIX datagram socket read while the daemon runs
    in real time (as systemd does: the loop's sends never block, and a socket queues only
    net.unix.max_dgram_qlen datagrams, so one read too slowly drops them)."""
    import socket
    import threading

    path = rundir / "notify.sock"
    msgs: list[str] = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(str(path))
        srv.settimeout(0.2)
        env = {**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "200000"}
        proc = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(rundir / "s.sock"), "--duration", "2",
                                             "--enable", *CALM], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def receive() -> None:
            while proc.poll() is None or not msgs or msgs[-1] != "STOPPING=1":
                try:
                    msgs.append(srv.recv(4096).decode())
                except TimeoutError:
                    if proc.poll() is not None:
                        return

        reader = threading.Thread(target=receive)
        reader.start()
        rc, _, err = finish(proc, timeout=60)
        reader.join(10)
    assert rc == 0, err[-3000:]
    assert msgs[0].startswith("READY=1")  # with the first sensor frame, before anything else
    assert msgs[-1] == "STOPPING=1"
    # WATCHDOG=1 at half of WatchdogSec: 2 s / 0.1 s, less any interval with overruns in it
    assert 15 <= sum(m == "WATCHDOG=1" for m in msgs) <= 20
    status = [m for m in msgs if m.startswith("STATUS=")]
    assert status[-1].startswith("STATUS=enabled")


def test_a_dead_service_stops_the_loop_safely_with_an_error(rundir):
    proc = start_run(rundir, "--enable", "--trajectory", "sine:amplitude=0.03,frequency=1", *CALM)
    try:
        wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        # the service, and multiprocessing's resource tracker (for the shared-memory ring)
        service = [int(c) for c in children if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert len(service) == 1
        os.kill(service[0], signal.SIGKILL)
        rc, out, err = finish(proc, timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert rc == 2
    assert err.strip().splitlines()[-1] == ("pneuservo run: the service process died: the rig was put "
                                            "in its safe state and the loop stopped")
    summary = last_json(out)
    assert summary["dsp"]["state"] == "SAFE" and summary["dsp"]["voltage"] == 0.0
    assert summary["state"] == "disabled"
