"""The same bench on kernel CAN (socketcan vcan0), for a rig or bench PC that has it.

Set up vcan0 with systemd/vcan-bench.service (or `ip link add vcan0 type vcan; ip link set
vcan0 up`). Where the kernel has no AF_CAN, or vcan0 is missing, these skip with that reason;
nothing else in the suite needs kernel CAN.
"""

from __future__ import annotations

import signal
import socket
import subprocess

import pytest

from conftest import PNEUSERVO, PROBE, REPO, RT, finish, last_json
from test_bench_udp import check_motion, check_stream, check_watchdog

CHANNEL = "vcan0"


def _socketcan_reason() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"AF_CAN is not supported by this kernel ({exc.strerror})"
    try:
        s.bind((CHANNEL,))
    except OSError as exc:
        return f"no {CHANNEL} interface ({exc.strerror}): see systemd/vcan-bench.service"
    finally:
        s.close()
    return None


REASON = _socketcan_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")


def run_bench(duration: str, silence: str) -> tuple[dict, dict]:
    bus = ["-i", "socketcan", "-c", CHANNEL]
    dsp = subprocess.Popen(PNEUSERVO + ["sim-plant", *bus, *RT], cwd=REPO, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        res = subprocess.run(PROBE + [*bus, *RT, "--duration", duration, "--silence", silence], cwd=REPO,
                             capture_output=True, text=True, timeout=40)
        assert res.returncode == 0, res.stderr
    finally:
        dsp.send_signal(signal.SIGTERM)
        rc, out, err = finish(dsp)
    assert rc == 0, err
    return last_json(res.stdout), last_json(out)


def test_watchdog_trips_on_vcan():
    rep, summary = run_bench("0.6", "0.2")
    check_stream(rep, rate=False)
    check_watchdog(rep, summary)


@pytest.mark.slow
def test_sim_plant_and_a_client_for_5_s_on_vcan():
    rep, summary = run_bench("5", "0.3")
    check_stream(rep)
    check_motion(rep)
    check_watchdog(rep, summary)
