"""Attacks on the bus across processes, on the udp_multicast bench in a private namespace:
`pneuservo sim-plant`, `pneuservo run` (or the bench probe) and `hal.bench.attack` as the attacker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import PNEUSERVO, PROBE, REPO, RT, STALL_TOLERANT, finish, last_json
from test_daemon_run import ctl, rundir  # noqa: F401, F811 - rundir is a fixture
from test_daemon_run import wait_for as _wait_for


def wait_for(d, proc, pred, timeout: float = 90.0) -> dict:
    """As test_daemon_run's, with the time a loaded machine needs to start a daemon and its service."""
    return _wait_for(d, proc, pred, timeout)

ATTACK = [sys.executable, "-m", "hal.bench.attack"]
# A loaded 2-core machine stalls vCPUs for tens of ms: that must not end these runs as stale sensors.
TOLERANT = ["--set", "safety.overrun_max=1000", "--set", "safety.sensor_timeout=0.25",
            "--set", "rig.sensor_timeout=0.25", "--set", "rig.watchdog_timeout=0.2"]


def start(ns, *argv: str) -> subprocess.Popen:
    return ns.popen(PNEUSERVO + list(argv), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def attack(ns, *argv: str) -> dict:
    res = ns.run(ATTACK + ["-c", ns.group, *argv], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return last_json(res.stdout)


def stop(proc: subprocess.Popen) -> dict:
    proc.send_signal(signal.SIGTERM)
    rc, out, err = finish(proc, 30)
    assert rc == 0, err[-2000:]
    return last_json(out)


@pytest.mark.slow
def test_a_replayed_capture_is_refused_and_the_loop_holds_position(netns, rundir):
    dsp = start(netns, "sim-plant", "-i", "udp_multicast", "-c", netns.group, "--realtime", "70", *TOLERANT)
    run = start(netns, "run", "-i", "udp_multicast", "-c", netns.group, "--socket", str(rundir / "s.sock"),
                "--enable", *TOLERANT)
    try:
        st = wait_for(rundir, run, lambda s: s.get("state") == "enabled")
        target = st["x"] - 0.03
        assert ctl(rundir, "move", f"{target}", "--tolerance", "0.002", "--wait", "--wait-timeout", "20")["ok"]
        before = wait_for(rundir, run, lambda s: s.get("motion_done"))["rig"]["refused"]
        # both directions recorded for 0.5 s, then replayed for 1.5 s: frames 0.5-2 s old
        sent = attack(netns, "replay", "--record", "0.5", "--duration", "1.5")
        assert sent["recorded"] > 500 and sent["sent"] > 1000
        st = wait_for(rundir, run, lambda s: True)
        assert st["state"] == "enabled", st  # no fault: the replay took nobody's place
        assert st["x"] == pytest.approx(target, abs=0.002)  # the loop held its position
        refused = st["rig"]["refused"]
        # every replayed sensor frame (about half of the recording) refused as stale or too old
        assert refused["replay"] - before["replay"] > 0.3 * sent["sent"], refused
        # the replayed commands carry the PC's own ID: the kernel filter drops them with its
        # echoes (hal.drivers.udp_filter), as socketcan's would; they never count as sensor frames
        assert refused["crc"] == refused["mac"] == refused["bus_error"] == 0, str(refused)
        assert refused["malformed"] - before["malformed"] <= sent["sent"], str(refused)
    finally:
        run.send_signal(signal.SIGTERM)
        run.communicate(timeout=30)
    summary = stop(dsp)
    assert summary["refused"]["replay"] > 0.3 * sent["sent"], summary["refused"]  # the replayed commands


@pytest.mark.slow
def test_a_replay_while_sensor_frames_go_missing_is_a_fault_with_the_outputs_safe(netns, rundir):
    """hal.rig's persistent refusals: the same replay while 30 % of the DSP's sensor frames are lost
    (sim-plant's LOSS injection, as on a jammed bus) faults the drive with 210 E2E_REFUSED and
    puts the outputs safe; next to an intact stream (the test above) it is only counted."""
    dsp = netns.popen(PNEUSERVO + ["sim-plant", "-i", "udp_multicast", "-c", netns.group, "--realtime", "70",
                                   "--inject-stdin", *TOLERANT],
                      cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = start(netns, "run", "-i", "udp_multicast", "-c", netns.group, "--socket", str(rundir / "s.sock"),
                "--enable", *TOLERANT)
    try:
        wait_for(rundir, run, lambda s: s.get("state") == "enabled")
        replay = netns.popen(ATTACK + ["-c", netns.group, "replay", "--record", "0.5", "--duration", "1.5"],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(0.7)  # past the recording: the replay has begun
        dsp.stdin.write("LOSS:0.3:1.2\n")
        dsp.stdin.flush()
        rc, out, err = finish(replay, 60)
        assert rc == 0, err[-2000:]
        st = wait_for(rundir, run, lambda s: s.get("state") == "fault", timeout=30)
        assert st["fault"] == 210 and "frames were refused" in st["fault_message"], st
        from hal.messages import Valve
        assert st["rig"]["voltage"] == 0.0 and st["rig"]["valve"] == int(Valve.B), st["rig"]  # the safe command
    finally:
        run.send_signal(signal.SIGTERM)
        run.communicate(timeout=30)
    stop(dsp)


def key_file(tmp_path) -> str:
    path = tmp_path / "bus.key"
    path.write_text(os.urandom(32).hex())
    path.chmod(0o600)
    return str(path)


@pytest.mark.slow
def test_a_forged_command_is_not_applied_by_sim_plant(netns, tmp_path):
    key = ["--set", f"rig.e2e.key_file={key_file(tmp_path)}"]
    dsp = start(netns, "sim-plant", "-i", "udp_multicast", "-c", netns.group, *RT, *TOLERANT, *key)
    probe = netns.popen(PROBE + ["-i", "udp_multicast", "-c", netns.group, *RT, *STALL_TOLERANT, *key,
                                 "--duration", "2"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                        text=True)
    time.sleep(1.0)  # the probe commands the DSP; the attacker sees its counter and sends the next one
    forged = attack(netns, "forge", "--voltage", "9.9", "--duration", "0.5", "--sniff")
    rc, out, err = finish(probe, 60)
    assert rc == 0, err
    rep = last_json(out)
    summary = stop(dsp)
    assert forged["sent"] > 200 and forged["sniffed"] > 0  # it did follow the PC's counter
    # valid CRC, the PC's next counter, no valid MAC: refused (all that reached it: on a loaded machine
    # the kernel drops datagrams a stalled DSP did not read in time)
    assert forged["sent"] >= summary["refused"]["mac"] > 0, (summary["refused"], forged)
    assert summary["applied_max_voltage"] < 1.0  # the probe's few hundred mV, never the forged 9.9 V
    assert rep["rig"]["commands"] > 1000 and summary["rx_ok"] > 1000  # the genuine PC was served throughout


@pytest.mark.slow
def test_a_blind_forgery_without_a_key_is_refused_by_its_counter(netns):
    dsp = start(netns, "sim-plant", "-i", "udp_multicast", "-c", netns.group, *RT, *TOLERANT)
    probe = netns.popen(PROBE + ["-i", "udp_multicast", "-c", netns.group, *RT, *STALL_TOLERANT, "--duration", "2"],
                        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    forged = attack(netns, "forge", "--voltage", "9.9", "--duration", "0.5")
    rc, out, err = finish(probe, 60)
    assert rc == 0, err
    summary = stop(dsp)
    refused = summary["refused"]
    assert forged["sent"] >= refused["gap"] + refused["replay"] > 0, (refused, forged)
    assert summary["applied_max_voltage"] < 1.0


@pytest.mark.slow
def test_malformed_frames_and_datagrams_are_counted_and_both_processes_keep_running(netns, rundir):
    dsp = start(netns, "sim-plant", "-i", "udp_multicast", "-c", netns.group, "--realtime", "70", *TOLERANT)
    run = start(netns, "run", "-i", "udp_multicast", "-c", netns.group, "--socket", str(rundir / "s.sock"),
                "--enable", *TOLERANT)
    try:
        wait_for(rundir, run, lambda s: s.get("state") == "enabled")
        sent = attack(netns, "malformed", "--count", "200")
        assert sent == {"attack": "malformed", "short": 200, "not_msgpack": 200, "random": 200}
        # short frames on the sensor ID, every datagram, random frames fail their CRC; those on
        # the PC's own (command) ID the kernel filter drops with its echoes (hal.drivers.udp_filter)
        st = wait_for(rundir, run, lambda s: s["rig"]["refused"]["malformed"] >= 100 + 200
                      and s["rig"]["refused"]["crc"] >= 100)
        assert st["state"] == "enabled" and run.poll() is None and dsp.poll() is None
    finally:
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=30)
    assert run.returncode == 0, err[-2000:]
    summary = stop(dsp)
    assert summary["refused"]["malformed"] >= 100 + 200 and summary["refused"]["crc"] >= 100, summary["refused"]
    assert summary["applied_max_voltage"] < 10.0
