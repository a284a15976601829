"""Gains and limits bounded: schema bounds, the safety limits against the stroke, the supply
and the sensors, and the stability conditions at the loop period (refused unless forced)."""

from __future__ import annotations

import json
import os
import time

import pytest
import yaml

from pneuservo.cli.main import main
from pneuservo.config.loader import load
from pneuservo.daemon.commands import make_command
from pneuservo.errors import CommandError, ConfigError
from pneuservo.model import discrete_conditions, unstable
from test_service import Daemon


@pytest.mark.parametrize("override,why", [
    ("safety.x_max=5.0", "safety.x_max: 5.0 m is beyond the stroke (0.3 m)"),
    ("safety.following_error=10", "safety.following_error: must be <= 5 m, got 10.0"),
    ("safety.following_error=0.2", "safety.following_error: 0.2 m is over half the stroke"),
    ("safety.p_max=1e7", "safety.p_max: 1e+07 Pa abs is over twice the supply"),
    ("safety.p_max=1.3e6", "the pressure sensor's range"),
    ("safety.p_max=5e5", "must lie between the largest command plus p_atm"),
    ("controller.limits.u_max=1e6", "beyond the regulator's range"),
    ("controller.mdsc.k1=1e300", "controller.mdsc.k1: must be <= 1000000.0 1/s, got 1e+300"),
    ("controller.mdsc.k1=1e6", "controller.mdsc: breaks the stability condition k1 dt < 1"),
    ("controller.dsc.k3=1000", "controller.dsc: breaks the stability condition k3 dt < 1"),
    ("controller.mdsc.D_max=2000", "(k3 + D_max/eps) dt < 1"),
])
def test_check_config_refuses_in_one_line(capsys, override, why):
    assert main(["check-config", "--set", override]) == 2
    err = capsys.readouterr().err
    assert why in err and err.count("\n") == 1


def test_forced_unstable_gains_are_accepted_with_a_warning(capsys):
    assert main(["check-config", "--set", "controller.mdsc.k1=1e6", "--force"]) == 0
    out, err = capsys.readouterr()
    assert "[ ] k1 dt < 1  (k1 = 1e+06 1/s: 1e+03)" in out
    assert "void, the loop period breaks the conditions above" in out  # no more "5/5 hold" alone
    assert err.startswith("pneuservo check-config: warning: controller.mdsc breaks the stability condition")
    assert load(None, ["controller.mdsc.k1=1e6", "controller.force=true"]).controller.mdsc.k1 == 1e6


def test_the_discrete_conditions():
    cfg = load()
    assert all(c.holds for c in discrete_conditions("mdsc", cfg.controller.mdsc, 1e-3))
    assert unstable("mdsc", cfg.controller.mdsc, 1e-3) == ""
    assert "k1 dt < 1" in unstable("dsc", cfg.controller.dsc, 0.011)  # 100/s at an 11 ms period
    assert discrete_conditions("pid", cfg.controller.pid, 1e-3) == []  # nothing checkable


def test_gains_command_refuses_unstable_gains_unless_forced():
    with pytest.raises(CommandError, match=r"^gains: controller.mdsc: breaks the stability condition k1 dt < 1"):
        make_command("gains", {"kind": "mdsc", "values": {"k1": 1e6}}, load())
    cmd = make_command("gains", {"kind": "mdsc", "values": {"k1": 1e6}, "force": True}, load())
    assert cmd.args["gains"].k1 == 1e6 and cmd.args["force"] is True
    with pytest.raises(CommandError, match="must be <= 1000000.0"):  # the schema's bound is never forced
        make_command("gains", {"kind": "mdsc", "values": {"k1": 1e7}, "force": True}, load())


def test_reload_refuses_the_impossible_and_warns_on_forced_gains_and_changed_limits():
    d = Daemon()
    try:
        good = yaml.safe_load(d.config.read_text())
        bad = json.loads(json.dumps(good))
        bad["safety"]["x_max"] = 5.0
        d.config.write_text(yaml.safe_dump(bad))
        r = d.request("reload")
        assert not r["ok"] and r["error"].endswith("safety.x_max: 5.0 m is beyond the stroke (0.3 m)")
        unstable_file = json.loads(json.dumps(good))
        unstable_file.setdefault("controller", {})["mdsc"] = {"k1": 1e6}
        d.config.write_text(yaml.safe_dump(unstable_file))
        r = d.request("reload")
        assert not r["ok"] and "breaks the stability condition k1 dt < 1" in r["error"]
        unstable_file["controller"]["force"] = True
        unstable_file["safety"]["following_error"] = 0.05
        d.config.write_text(yaml.safe_dump(unstable_file))
        assert d.request("reload")["ok"]
        r = d.request("gains", {"kind": "dsc", "values": {"k2": 2000.0}, "force": True})
        assert r["ok"] and "k2 dt < 1" in r["result"]["unstable"]
        # not a regular UTF-8 file: refused unread, and the service goes on answering
        d.config.unlink()
        os.mkfifo(d.config)  # a read would wait for a writer, and every client with it
        r = d.request("reload")
        assert not r["ok"] and r["error"].endswith(f"{d.config}: cannot read: it is a FIFO: only a regular file is read")
        d.config.unlink()
        d.config.write_bytes(b"safety: {x_min: 0.01}\n\xe9\n")
        r = d.request("reload")
        assert not r["ok"] and r["error"].endswith(f"{d.config}: cannot read: not UTF-8 text")
        assert d.status()["state"] in ("disabled", "enabled")
    finally:
        logs = d.stop()
    events = [json.loads(line) for line in logs.splitlines() if line.startswith("{")]
    warned = {e["event"]: e for e in events if e.get("level") == "warning"}
    assert warned["reload_limits_changed"]["changes"] == {"following_error": [0.02, 0.05]}
    assert "k1 dt < 1" in warned["reload_gains_forced"]["reason"]
    assert "k2 dt < 1" in warned["gains_forced"]["reason"]


def test_forced_unstable_gains_on_the_daemon_fault_405_with_the_outputs_safe():
    """The issue's case on a running daemon: `ctl gains mdsc k1=1.0e6` is refused, with --force
    the drive oscillates at the next move and the supervisor latches OSCILLATION (the time bound is
    asserted in process, tests/test_plausibility.py: here the machine's load sets the pace). Held
    at rest the forced gains can sit still: the held reading gives S1 = 0, and since beta^ learns
    only while the piston moves (docs/control.md 4.7) nothing else excites the loop."""
    d = Daemon()
    try:
        deadline = time.monotonic() + 10
        while not d.request("enable")["ok"] and time.monotonic() < deadline:  # the rig may not answer yet
            time.sleep(0.1)
        while d.status()["state"] != "enabled" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert d.status()["state"] == "enabled"
        r = d.request("gains", {"kind": "mdsc", "values": {"k1": 1.0e6}})
        assert not r["ok"] and "breaks the stability condition k1 dt < 1" in r["error"]
        assert d.request("gains", {"kind": "mdsc", "values": {"k1": 1.0e6}, "force": True})["ok"]
        d.request("move", {"position": 0.16})  # refused or not, the faulted drive ends the loop below
        deadline = time.monotonic() + 10
        while (st := d.status())["state"] == "enabled" and time.monotonic() < deadline:
            time.sleep(0.05)
        faults = d.request("faults")["result"]["faults"]
        assert st["state"] == "fault" and st["fault"] == 405, (st["state"], faults)
        assert st["rig"]["voltage"] == 0.0
        assert 302 not in [f["code"] for f in faults]  # before the following-error check's 200 ms
    finally:
        d.stop()


def test_reload_names_what_it_does_not_apply():
    """A reload applies gains, limits and the drive's settings; a changed key of the rig,
    realtime (realtime.prefetch, phase_cpu), the estimator or the running law waits for the
    next start: it was reloaded without a word (the daemon section alone was named)."""
    d = Daemon()
    try:
        cfg = yaml.safe_load(d.config.read_text()) or {}
        cfg.setdefault("realtime", {}).update(prefetch=0.0, phase_cpu=True)
        cfg.setdefault("estimator", {}).setdefault("pressure", {})["q_s"] = 0.0
        cfg.setdefault("controller", {})["kind"] = "dsc"
        cfg.setdefault("safety", {})["following_error"] = 0.05  # applied: not in the list
        d.config.write_text(yaml.safe_dump(cfg))
        assert d.request("reload")["ok"]
    finally:
        logs = d.stop()
    events = [json.loads(line) for line in logs.splitlines() if line.startswith("{")]
    ignored = [e for e in events if e["event"] == "reload_ignored"]
    assert len(ignored) == 1 and ignored[0]["level"] == "warning", ignored
    assert ignored[0]["keys"] == ["controller.kind", "estimator.pressure.q_s", "realtime.phase_cpu",
                                  "realtime.prefetch"], ignored[0]
