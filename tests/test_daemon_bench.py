"""The cross-process bench: `pneuservo sim-plant` and `pneuservo run -i udp_multicast` in one
private network namespace. The daemon is commanded with `pneuservo ctl`, then killed with
SIGKILL, and the emulated DSP's own watchdog must put its outputs safe, one watchdog time-out
after the kill (measured on CLOCK_MONOTONIC by the DSP's event log, from the moment of the kill)."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from conftest import PNEUSERVO, REPO, finish, last_json
from hal.config import RigConfig
from test_daemon_run import ctl, rundir, wait_for  # noqa: F401, F811 - rundir is a fixture

RIG = RigConfig()


def start(ns, d, *argv: str, stdin=None) -> subprocess.Popen:
    return ns.popen(PNEUSERVO + list(argv), cwd=REPO, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                    text=True)


def start_bench(ns, d, *dsp_args: str, inject: bool = False,
                run_args: tuple[str, ...] = ()) -> tuple[subprocess.Popen, subprocess.Popen]:
    """sim-plant and `run --enable` over udp_multicast in the namespace: (dsp, run)."""
    # the plant under SCHED_FIFO too (below the loop's 80): on a loaded 2-core machine a
    # SCHED_OTHER plant bunches its frames past the 10 ms sensor time-out
    dsp = start(ns, d, "sim-plant", "-i", "udp_multicast", "-c", ns.group, "--realtime", "70", *dsp_args,
                *(("--inject-stdin",) if inject else ()), stdin=subprocess.PIPE if inject else None)
    # Overrun supervision is the supervisor's tests' business; here a burst of them (a shared CI
    # machine stalls its vCPUs for ms at a time, SCHED_FIFO or not) must not stop the transport check.
    run = start(ns, d, "run", "-i", "udp_multicast", "-c", ns.group, "--socket",
                str(d / "s.sock"), "--enable", "--set", "safety.overrun_max=1000",
                # and a vCPU stall of tens of ms must not end it as a stale sensor either
                "--set", "safety.sensor_timeout=0.25", "--set", "rig.sensor_timeout=0.25", *run_args)
    return dsp, run


@pytest.mark.slow
def test_run_on_sim_plant_over_udp_multicast_then_sigkill(netns, rundir):
    events = rundir / "dsp-events.jsonl"
    dsp, run = start_bench(netns, rundir, "--events", str(events))
    try:
        st = wait_for(rundir, run, lambda s: s.get("state") == "enabled")
        x0 = st["x"]
        target = x0 - 0.05
        assert ctl(rundir, "move", f"{target}", "--tolerance", "0.002", "--wait", "--wait-timeout", "20")["ok"]
        st = wait_for(rundir, run, lambda s: s.get("motion_done"))
        assert st["x"] == pytest.approx(target, abs=0.002)
        # the bus delivered: nothing refused. Frames the kernel dropped while a loaded machine stalled
        # the loop are counted (rig.lost, from the full 32-bit Seq) but not judged here.
        refused = st["rig"]["refused"]
        assert {k: v for k, v in refused.items() if k != "gap"} == dict.fromkeys(
            ("crc", "mac", "replay", "stale", "malformed", "bus_error"), 0), refused
        assert st["loop"]["cycles"] > 1000
        assert ctl(rundir, "trajectory", "sine:amplitude=0.03,frequency=1")["ok"]
        time.sleep(0.3)  # in motion
    finally:
        t_kill = time.monotonic()  # the same clock as the DSP's events (one machine, CLOCK_MONOTONIC)
        run.send_signal(signal.SIGKILL)
    run.communicate(timeout=20)
    assert run.returncode == -signal.SIGKILL
    time.sleep(max(0.5, 3 * RIG.watchdog_timeout))
    dsp.send_signal(signal.SIGTERM)
    rc, out, err = finish(dsp)
    assert rc == 0, err[-2000:]
    summary = last_json(out)
    # the DSP's watchdog, not the dead PC, made the outputs safe
    assert summary["watchdog_trips"] == 1
    assert summary["voltage"] == 0.0 and summary["valve"] == summary["safe_valve"] == RIG.valve.safe
    log = [json.loads(line) for line in events.read_text().splitlines()]
    safe = [e["t"] - t_kill for e in log if e["event"] == "state SAFE" and e["t"] > t_kill - 1.0]
    # The last command left at most a period before the kill, so the watchdog trips one time-out
    # after it; the margin is the DSP's own scheduling (SCHED_FIFO) on a loaded machine.
    assert len(safe) == 1 and RIG.watchdog_timeout - 0.005 <= safe[0] <= RIG.watchdog_timeout + 0.025, safe


@pytest.mark.slow
def test_the_daemon_keeps_control_on_position_only_after_a_pressure_sensor_fails(netns, rundir):
    """The daemon on the emulated DSP over the bus: the pressure readings freeze mid-motion (an
    injection through the bench's hand on the DSP), the drive raises the warning 105 and falls
    back to the position-only Kalman filter, and the following 4 cm moves each complete at their
    target, with nothing else going wrong.

    The bus adds up to a period of delay between the sample and the command's application,
    with a phase set by the two clocks; with MDSC's beta^ adapting on the Kalman's x3 (which
    moves with u by the model's own gain) that delay pumped beta^ to twice nominal and the
    loop hunted into the oscillation fault 405 in about 3 runs of 8. beta^ is now held under
    position-only estimates (MDSC.adapt_beta); tests/test_drive.py reproduces the delay in
    process."""
    # The DSP's watchdog (50 ms) is the SIGKILL test's business: here a loaded machine's stall of
    # the loop (seen: 202 in 1 run of 8) must not end the run before the control is judged.
    dsp, run = start_bench(netns, rundir, inject=True, run_args=("--set", "rig.watchdog_timeout=0.25"))
    try:
        st = wait_for(rundir, run, lambda s: s.get("state") == "enabled")
        x0 = st["x"]
        assert ctl(rundir, "trajectory", "sine:amplitude=0.03,frequency=1")["ok"]
        time.sleep(0.3)  # in motion
        # the bench's hand on the DSP: an Inject frame from a second sender on the bus is refused
        # by E2E (it is not the PC's stream), as it must be
        dsp.stdin.write("STUCK:1\n")
        dsp.stdin.flush()
        st = wait_for(rundir, run, lambda s: "pressure_fallback" in s.get("active_faults", []), timeout=10)
        for target in (x0 - 0.04, x0 + 0.04):
            # judged on the status below (it carries the estimates), not on the wait's own reply
            ctl(rundir, "move", f"{target}", "--tolerance", "0.002", "--wait", "--wait-timeout", "15", ok=False)
            st = wait_for(rundir, run, lambda s: s.get("motion_done") or s.get("state") == "fault")
            why = {k: st.get(k) for k in ("state", "fault", "active_faults", "x", "beta", "D", "d0")}
            assert st["state"] == "enabled" and st["x"] == pytest.approx(target, abs=0.002), why
        codes = [f["code"] for f in ctl(rundir, "faults")["result"]["faults"]]
        assert codes == [105], codes
    finally:
        run.send_signal(signal.SIGTERM)
        rc, out, err = finish(run, timeout=60)
        dsp.send_signal(signal.SIGTERM)
        finish(dsp)
    assert rc == 0, err[-3000:]
