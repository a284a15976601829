"""A re-enable after a fault tracks as well as before (issue 10, part 3), through the real
`pneuservo run` process and `pneuservo ctl` on the built-in simulated rig.

enable, move to 250 mm, a 20 mm 1 Hz sine (recorded), a fault provoked through the commands
(a 60 mm step past a 10 mm following-error limit), reset-fault, enable, and the same sine:
the two tracking RMS values are within 1.5 times of each other. Before the bias estimate,
MDSC's th1^ x1 was learnt about the first enable position and the second sine limit-cycled
(+-20 mm with u banging +-6 bar)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from conftest import finish
from pneuservo.daemon.telemetry import load
from test_daemon_run import CALM, ctl, rundir, start_run, wait_for  # noqa: F401  (rundir: the fixture)

SINE = "sine:amplitude=0.02,frequency=1"


def sine_rms(d, proc, name: str) -> tuple[float, float]:
    """Run the sine for 4 s, recording it; (RMS of x_ref - x over its last 3 s [m], max |u| [Pa])."""
    assert ctl(d, "record", "start", name)["ok"]
    assert ctl(d, "trajectory", SINE)["ok"]
    time.sleep(4.0)
    assert ctl(d, "record", "stop")["ok"]
    time.sleep(0.3)
    rec = load(d / name)
    enabled = rec[rec["state"] == rec["state"][-1]]
    t = enabled["t"]
    tail = enabled[t >= t[-1] - 3.0]
    assert t[-1] - t[0] >= 3.5 and ctl(d, "status")["result"]["state"] == "enabled"
    return float(np.sqrt(np.mean((tail["x_ref"] - tail["x"]) ** 2))), float(np.max(np.abs(tail["u"])))


@pytest.mark.slow
def test_the_same_sine_after_fault_reset_and_enable(rundir):  # noqa: F811
    proc = start_run(rundir, *CALM, "--set", f"telemetry.directory={rundir}", "--set", "safety.following_error=0.01",
                     "--set", "safety.following_time=0.03", "--enable")
    try:
        wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        assert ctl(rundir, "move", "0.25", "--wait", "--wait-timeout", "20")["ok"]
        rms1, u1 = sine_rms(rundir, proc, "first.npy")
        assert ctl(rundir, "trajectory", "step:height=-0.06")["ok"]  # the fault: a step past the limit
        st = wait_for(rundir, proc, lambda s: s.get("state") == "fault", timeout=20)
        assert st["fault"] != 0
        time.sleep(0.5)
        assert ctl(rundir, "reset-fault")["ok"]
        wait_for(rundir, proc, lambda s: s.get("state") == "disabled")
        assert ctl(rundir, "enable")["ok"]
        wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        rms2, u2 = sine_rms(rundir, proc, "second.npy")
    finally:
        proc.send_signal(signal.SIGTERM)
    rc, _, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
    ratio = max(rms1, rms2) / min(rms1, rms2)
    print(f"sine RMS before the fault {rms1 * 1e3:.3f} mm, after reset and enable {rms2 * 1e3:.3f} mm: ratio {ratio:.2f}")
    assert ratio <= 1.5, (rms1, rms2, u1, u2)
    assert rms2 < 1e-3 and u2 < 5.9e5  # no limit cycle, no bang-bang at the regulator's limits


def _poll(client, pred, timeout: float = 20.0) -> dict:
    """The daemon's status, polled in-process (a `ctl` process costs 0.6 s), until pred holds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = client.request("status")[0]["result"]
        if pred(st):
            return st
        time.sleep(0.05)
    raise AssertionError(f"status never satisfied the condition; last: {st}")


@pytest.mark.slow
def test_a_fault_that_coasts_into_the_end_stop_is_recovered_by_enable_and_a_move_inside(rundir):  # noqa: F811
    """The user's path that was stuck: on a heavier piston than the model's (1.5 kg), a fault
    during a step toward the chamber-1 end leaves the outputs safe and the piston coasts into
    its end stop, outside safety.x_min. enable there is a recovery: trajectories and moves
    outward are refused, a move inside is not, and from inside the drive is as before."""
    from pneuservo.cli.ctl import Client

    proc = start_run(rundir, *CALM, "--set", "simulator.nonlinear.cylinder.mass=1.5",
                     "--set", "safety.following_error=0.01", "--set", "safety.following_time=0.03", "--enable")
    try:
        wait_for(rundir, proc, lambda s: s.get("state") == "enabled")
        c = Client(rundir / "s.sock", 5.0)
        assert c.request("move", {"position": 0.08})[0]["ok"]
        _poll(c, lambda s: s["motion_done"])
        assert c.request("trajectory", {"spec": "step:height=-0.07"})[0]["ok"]  # a fault: past the limit
        _poll(c, lambda s: s["state"] == "fault")
        st = _poll(c, lambda s: abs(s["x2"]) < 1e-3 and s["x"] < 0.005)  # coasted to the end stop
        assert ctl(rundir, "reset-fault")["ok"]
        st = ctl(rundir, "enable")["result"]
        assert st["state"] == "enabled" and st["recovering"] is True and st["x"] < 0.005, st
        for args, why in ((("trajectory", SINE), "move it inside first"),
                          (("move", "0.002"), "outside the software end positions")):
            reply = ctl(rundir, *args, ok=False)
            assert not reply["ok"] and why in reply["error"], reply
        assert ctl(rundir, "move", "0.05", "--wait", "--wait-timeout", "20")["ok"]
        st = c.request("status")[0]["result"]
        assert st["state"] == "enabled" and st["recovering"] is False and abs(st["x"] - 0.05) < 1e-3
        assert c.request("trajectory", {"spec": SINE})[0]["ok"]
        time.sleep(2.0)
        st = c.request("status")[0]["result"]
        assert st["state"] == "enabled" and st["active_faults"] == [], st
        c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
    rc, _, err = finish(proc, timeout=60)
    assert rc == 0, err[-3000:]
