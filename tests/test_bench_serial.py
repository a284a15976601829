"""The cross-process bench over a serial pty pair: `pneuservo sim-plant --serial-pty` and a client."""

from __future__ import annotations

import re
import signal
import subprocess
import textwrap

import pytest

from conftest import PNEUSERVO, PROBE, REPO, RT, STALL_TOLERANT, finish, last_json
from test_bench_udp import LONG_RUN, LONG_RUN_WATCHDOG, check_motion, check_stream, check_watchdog


@pytest.fixture
def dsp_pty():
    """`pneuservo sim-plant --serial-pty` running; yields (process, pty path)."""
    proc = subprocess.Popen(PNEUSERVO + ["sim-plant", "--serial-pty", *RT], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        line = proc.stdout.readline()
        m = re.fullmatch(r"pty: (/dev/\S+)\n", line)
        assert m, f"expected 'pty: PATH', got {line!r} ({proc.stderr.read() if proc.poll() is not None else ''})"
        yield proc, m.group(1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def stop(proc: subprocess.Popen) -> dict:
    proc.send_signal(signal.SIGINT)
    rc, out, err = finish(proc)
    assert rc == 0, err
    return last_json(out)


def probe(path: str, *args: str) -> dict:
    res = subprocess.run(PROBE + ["--serial", path, *RT, *STALL_TOLERANT, *args], cwd=REPO, capture_output=True, text=True, timeout=40)
    assert res.returncode == 0, res.stderr
    return last_json(res.stdout)


@pytest.mark.slow
def test_sim_plant_and_a_client_for_5_s_on_a_pty(dsp_pty):
    proc, path = dsp_pty
    rep = probe(path, "--duration", "5", "--silence", "0.3", *LONG_RUN)
    summary = stop(proc)
    check_stream(rep)
    check_motion(rep)
    check_watchdog(rep, summary, LONG_RUN_WATCHDOG)
    assert summary["link_drops"] == 0 and rep["link"]["bad_frames"] == 0


def test_watchdog_trips_over_the_pty(dsp_pty):
    proc, path = dsp_pty
    rep = probe(path, "--duration", "0.6", "--silence", "0.2")
    summary = stop(proc)
    check_stream(rep, rate=False)
    check_watchdog(rep, summary)


GARBAGE = textwrap.dedent('''
    import json, random, sys, time
    import serial
    from hal.messages import CommandFrame, SensorFrame, Valve
    from hal.protocol.serial_codec import SerialCodec, frame
    path, n = sys.argv[1], int(sys.argv[2])
    rng = random.Random(7)
    port = serial.serial_for_url(path, timeout=0)
    codec = SerialCodec(0x100, 0, "pc")  # the default rig.can.node_id
    dsp_side = SerialCodec(0x100, 0, "dsp")
    while not port.read(64):
        time.sleep(0.01)
    sent = dict.fromkeys(["valid", "random_bytes", "bad_crc16", "out_of_range", "wrong_direction"], 0)
    seq = 0
    for i in range(n):
        seq += 1
        port.write(codec.encode(CommandFrame(seq, 1.0, Valve.A))); sent["valid"] += 1
        junk = rng.randbytes(rng.randrange(1, 40)); port.write(junk); sent["random_bytes"] += len(junk)
        bad = bytearray(codec.encode(CommandFrame(seq + 1, 9.0, Valve.B))); bad[2] ^= 0x40  # the ID: COBS-valid
        port.write(bad); sent["bad_crc16"] += 1
        seq += 1
        port.write(codec.encode(CommandFrame(seq, 12.5, Valve.B), strict=False)); sent["out_of_range"] += 1
        port.write(dsp_side.encode(SensorFrame(i, 0.1, 2e5, 2e5))); sent["wrong_direction"] += 1
        time.sleep(0.001)
        port.read(4096)
    end = time.monotonic() + 0.3
    status = None
    while time.monotonic() < end:
        for m in codec.feed(port.read(4096)):
            if type(m).__name__ == "DspStatus":
                status = m
        time.sleep(0.005)
    sent["status_rx_bad"] = status.rx_bad
    port.close()
    print(json.dumps(sent))
''')


def test_random_bytes_on_the_line_are_counted_dropped_and_never_applied(dsp_pty):
    proc, path = dsp_pty
    res = subprocess.run(PNEUSERVO[:1] + ["-c", GARBAGE, path, "400"], cwd=REPO, capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    sent = last_json(res.stdout)
    summary = stop(proc)
    link = summary["link"]
    assert summary["rx_ok"] == sent["valid"] == 400  # every valid frame found again after the junk
    assert link["out_of_range"] == sent["out_of_range"]
    assert link["wrong_direction"] == sent["wrong_direction"]
    assert link["bad_frames"] >= sent["bad_crc16"] and link["bad_crc16"] >= sent["bad_crc16"]
    assert link["garbage_bytes"] > 0.5 * sent["random_bytes"]
    assert summary["link_drops"] == link["bad_frames"] + link["out_of_range"] + link["wrong_direction"] \
        + link["crc"] + link["replay"] + link["gap"] + link["stale"] + link["unknown_id"] + link["bad_length"]
    assert sent["status_rx_bad"] == summary["link_drops"] & 0xFFFF  # reported in DspStatus
    assert summary["applied_max_voltage"] == pytest.approx(1.0, abs=1e-3)
    assert summary["applied_ticks"]["B"] == 0 and summary["applied_ticks"]["A"] > 100
