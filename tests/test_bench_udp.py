"""The cross-process bench on python-can's udp_multicast, inside a private network namespace.

`pneuservo sim-plant` runs in one process, a client (hal.bench.probe, or a garbage sender)
in another; both enter the test's own namespace, so no frame leaves it.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import PNEUSERVO, PROBE, REPO, RT, STALL_TOLERANT, finish, last_json
from hal.config import RigConfig
from hal.sim.dsp import FaultCode

RIG = RigConfig()
DT = 0.001


def start_dsp(ns, *extra: str) -> subprocess.Popen:
    return ns.popen(PNEUSERVO + ["sim-plant", "-i", "udp_multicast", "-c", ns.group, *RT, *extra],
                    cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_dsp(proc: subprocess.Popen) -> dict:
    proc.send_signal(signal.SIGTERM)
    rc, out, err = finish(proc)
    assert rc == 0, err
    return last_json(out)


def probe(ns, *args: str, timeout: float = 40.0) -> dict:
    res = ns.run(PROBE + ["-i", "udp_multicast", "-c", ns.group, *RT, *STALL_TOLERANT, *args], cwd=REPO,
                 capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr
    return last_json(res.stdout)


def check_stream(rep: dict, rate: bool = True) -> None:
    """Every frame accounted for, the codec and the rig agree, and (over a run long enough to
    tell, on this shared machine) the sensor rate is within 1 % of 1 kHz."""
    span = rep["seq_last"] - rep["seq_first"] + 1
    assert rep["frames"] + rep["lost"] == span
    assert rep["lost"] == rep["link"]["lost"]  # the rig's gap count is the codec's
    if rate:
        assert rep["rate"] == pytest.approx(1000.0, rel=0.01)
        assert span > 0.99 * 1000 * rep["duration"]


# The 5 s runs check the stream and the motion; a vCPU stall of more than the default 50 ms
# between two commands would trip the DSP's watchdog early there (it did, once in ~15 runs).
# They run with this timeout; test_watchdog_trips_cross_process keeps the default.
LONG_RUN_WATCHDOG = 0.2
LONG_RUN = ["--set", f"rig.watchdog_timeout={LONG_RUN_WATCHDOG}"]


def check_watchdog(rep: dict, dsp: dict, timeout: float = RIG.watchdog_timeout) -> None:
    """Commands stopped: the DSP went safe within its timeout and said so."""
    assert rep["dsp_watchdog_trips"] == 1 and dsp["watchdog_trips"] == 1
    code, after = rep["faults"][-1]
    assert code == FaultCode.WATCHDOG and after <= timeout + DT  # by the DSP's own clock
    assert rep["watchdog_after"] is not None
    # Seen by the client: transport and the scheduling of a shared machine on top.
    assert rep["watchdog_after"] < timeout + 0.1
    assert rep["dsp_state"] == "SAFE" and rep["dsp_flags"] & 1  # Status.WATCHDOG
    assert dsp["voltage"] == 0.0 and dsp["valve"] == dsp["safe_valve"] == RIG.valve.safe


def check_motion(rep: dict) -> None:
    """+u for the first half extends, -u for the second retracts."""
    assert rep["x_mid"] > rep["x0"] + 0.02
    assert rep["x_end"] < rep["x_mid"] - 0.02


@pytest.mark.slow
def test_sim_plant_and_a_client_for_5_s(netns):
    dsp = start_dsp(netns)
    rep = probe(netns, "--duration", "5", "--silence", "0.3", *LONG_RUN)
    summary = stop_dsp(dsp)
    check_stream(rep)
    check_motion(rep)
    check_watchdog(rep, summary, LONG_RUN_WATCHDOG)
    assert summary["rx_bad"] == 0 and summary["link_drops"] == 0
    assert summary["applied_ticks"]["A"] > 2000 and summary["applied_ticks"]["B"] > 2000


def test_watchdog_trips_cross_process(netns):
    dsp = start_dsp(netns)
    rep = probe(netns, "--duration", "0.6", "--silence", "0.2")
    summary = stop_dsp(dsp)
    check_stream(rep, rate=False)
    check_watchdog(rep, summary)


def test_injected_loss_is_accounted_for_over_the_bus(netns):
    dsp = start_dsp(netns, "--seed", "3")
    rep = probe(netns, "--duration", "1", "--inject", "loss:0.2")
    stop_dsp(dsp)
    span = rep["seq_last"] - rep["seq_first"] + 1
    assert rep["frames"] + rep["lost"] == span, rep
    assert 0.15 < rep["lost"] / span < 0.25
    assert rep["link"]["lost"] == 0  # the DSP dropped them before sending: the wire's counter has no gap


GARBAGE = textwrap.dedent('''
    import json, sys, time
    import can
    from hal.messages import CommandFrame, SensorFrame, Status, Valve
    from hal.protocol.can_codec import CanCodec
    group, n = sys.argv[1], int(sys.argv[2])
    codec = CanCodec(0x100, 0, "pc")  # the default rig.can.node_id
    bus = can.Bus(interface="udp_multicast", channel=group)
    def send(aid, data):
        bus.send(can.Message(arbitration_id=aid, data=bytes(data), is_extended_id=False, is_fd=len(data) > 8))
    while bus.recv(1.0) is None:  # the DSP is up and has joined the group
        pass
    sent = dict.fromkeys(["valid", "bad_crc", "bad_length", "unknown_id", "out_of_range"], 0)
    seq = 0
    for i in range(n):
        seq += 1
        send(*codec.encode(CommandFrame(seq, 1.0, Valve.A))); sent["valid"] += 1
        aid, data = codec.encode(CommandFrame(seq + 1, 9.0, Valve.B))
        data = bytearray(data); data[3] ^= 0x10
        send(aid, data); sent["bad_crc"] += 1
        aid, data = codec.encode(CommandFrame(seq + 1, 9.0, Valve.B))
        send(aid, data[:7]); sent["bad_length"] += 1
        send(0x7F0, b"\\x00" * 8); sent["unknown_id"] += 1
        seq += 1
        send(*codec.encode(CommandFrame(seq, 12.5, Valve.B), strict=False)); sent["out_of_range"] += 1
        time.sleep(0.001)
    status = None
    end = time.monotonic() + 0.3
    while time.monotonic() < end:  # the DSP's own report
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == codec.entries["DspStatus"].arb_id:
            status = codec.decode(msg.arbitration_id, msg.data) or status
    bus.shutdown()
    sent["status_rx_bad"] = status.rx_bad
    sent["status_flags"] = int(status.flags)
    print(json.dumps(sent))
''')


def test_garbage_on_the_bus_is_counted_reported_and_never_applied(netns):
    dsp = start_dsp(netns)
    res = netns.run(PNEUSERVO[:1] + ["-c", GARBAGE, netns.group, "300"], cwd=REPO,
                    capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    sent = last_json(res.stdout)
    summary = stop_dsp(dsp)
    link = summary["link"]
    assert link["crc"] == sent["bad_crc"] == 300
    assert link["bad_length"] == sent["bad_length"]
    assert link["unknown_id"] == 0  # the kernel filter drops IDs the DSP does not receive (hal.drivers.udp_filter)
    assert link["out_of_range"] == sent["out_of_range"]
    assert summary["link_drops"] == 3 * 300
    assert sent["status_rx_bad"] == 3 * 300  # reported in DspStatus (a 16-bit counter)
    assert summary["rx_ok"] == sent["valid"]  # every valid command taken, none of the rest
    # Only the valid command (1 V, valve A) was ever applied; the garbage asked for 9-12.5 V on B.
    assert summary["applied_max_voltage"] == pytest.approx(1.0, abs=1e-3)
    assert summary["applied_ticks"]["B"] == 0 and summary["applied_ticks"]["A"] > 100


def test_bus_arguments_override_the_configured_link():
    import argparse

    from pneuservo import config
    from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
    from pneuservo.errors import CommandError

    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    cfg = config.load()
    assert apply_bus_arguments(cfg, p.parse_args([])) is cfg
    can = apply_bus_arguments(cfg, p.parse_args(["-i", "socketcan", "-c", "vcan0", "-b", "500000"])).rig
    assert (can.backend, can.can.interface, can.can.channel, can.can.options) == \
        ("can", "socketcan", "vcan0", {"bitrate": 500000})
    assert apply_bus_arguments(cfg, p.parse_args(["-c", "239.1.1.1"])).rig.can.interface == "virtual"
    ser = apply_bus_arguments(cfg, p.parse_args(["--serial", "/dev/ttyUSB0"])).rig
    assert (ser.backend, ser.serial.url) == ("serial", "/dev/ttyUSB0")
    with pytest.raises(CommandError, match="not both"):
        apply_bus_arguments(cfg, p.parse_args(["-i", "virtual", "--serial", "loop://"]))


@pytest.mark.parametrize("args, message", [
    (["-i", "nosuch", "-c", "x"], "rig.can: cannot open nosuch bus 'x'"),
    (["--serial-pty", "-i", "virtual"], "--serial-pty cannot be combined"),
    (["--serial", "/dev/does-not-exist"], "rig.serial.url: cannot open '/dev/does-not-exist'"),
    (["--duration", "-1"], "--duration -1.0: must be a positive number"),
    (["--set", "rig.watchdog_timeout=0"], "rig.watchdog_timeout: must be > 0"),
])
def test_sim_plant_errors_are_one_line(args: list[str], message: str):
    res = subprocess.run(PNEUSERVO + ["sim-plant", *args], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2
    assert res.stderr.startswith("pneuservo sim-plant: ") and message in res.stderr
    assert res.stderr.count("\n") == 1


def test_the_namespace_has_only_lo_with_multicast_routed_on_it(netns):
    links = netns.run(["ip", "-o", "link"], capture_output=True, text=True, check=True).stdout
    assert [line.split(":")[1].strip() for line in links.splitlines()] == ["lo"]
    assert "MULTICAST" in links and "UP" in links
    routes = netns.run(["ip", "route"], capture_output=True, text=True, check=True).stdout
    assert routes.split() == ["224.0.0.0/4", "dev", "lo", "scope", "link"]
    # No route out: a UDP connect (which sends nothing) to a TEST-NET address is refused.
    code = "import socket; socket.socket(socket.AF_INET, socket.SOCK_DGRAM).connect(('192.0.2.1', 9))"
    res = netns.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode != 0 and "Network is unreachable" in res.stderr


def test_netns_script_and_teardown():
    from hal.bench.netns import NetNs

    res = subprocess.run([str(REPO / "hal/bench/netns.sh"), "ip", "route"], capture_output=True, text=True)
    assert res.returncode == 0 and "224.0.0.0/4 dev lo" in res.stdout
    ns = NetNs()
    sleeper = ns.popen(["sleep", "60"])
    holder = ns.pid
    ns.close()
    ns.close()  # safe twice
    assert sleeper.poll() is not None and not Path(f"/proc/{holder}").exists()
