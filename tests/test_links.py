"""CanLink on python-can's virtual bus, SerialLink on loop:// and a pty; the Link lifecycle."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import time
import uuid
import warnings
from pathlib import Path

import can
import pytest

from hal.config import CanConfig, RigConfig, SerialConfig
from hal.drivers import driver_class, open_link
from hal.drivers.can_link import CanLink
from hal.drivers.serial_link import SerialLink
from hal.messages import CommandFrame, DspConfig, DspState, Heartbeat, SensorFrame, Status, Valve
from hal.protocol.e2e import crc32_e2e
from hal.protocol.serial_codec import SerialCodec
from pneuservo.errors import RigError

DBC = Path(__file__).resolve().parents[1] / "configs" / "pneuservo.dbc"


@pytest.fixture
def can_cfg() -> CanConfig:
    return CanConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex[:12]}", node_id=1)


def sensor(seq: int) -> SensorFrame:
    return SensorFrame(seq, 0.1 + 1e-4 * seq, 2e5 + 125 * seq, 3e5, Status.NONE)


def test_can_pair_both_directions(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "pc") as pc, CanLink(can_cfg, "dsp") as dsp:
        assert pc.poll() == []
        for k in range(100):
            dsp.send(sensor(k))
        dsp.send(Heartbeat(1, DspState.ACTIVE, 2.5))
        got = []
        for _ in range(20):  # a poll reads at most max_rx (16) frames
            got += pc.poll(max_msgs=64)
        assert [m.seq for m in got[:100]] == list(range(100))
        assert got[100] == Heartbeat(1, DspState.ACTIVE, 2.5)
        pc.send(CommandFrame(0, 4.5, Valve.A))
        pc.send(DspConfig(0.05, Valve.B))
        assert dsp.poll() == [CommandFrame(0, 4.5, Valve.A, True), DspConfig(0.05, Valve.B, False)]
        assert pc.stats["rx"] == 101 and pc.stats["tx"] == 2 and pc.stats["lost"] == 0


def test_poll_respects_max_msgs(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "pc") as pc, CanLink(can_cfg, "dsp") as dsp:
        for k in range(10):
            dsp.send(sensor(k))
        assert len(pc.poll(max_msgs=3)) == 3
        assert [m.seq for m in pc.poll()] == list(range(3, 10))


def test_a_role_sends_only_its_own_messages(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "pc") as pc:
        with pytest.raises(ValueError, match="does not send SensorFrame"):
            pc.send(sensor(0))
    with pytest.raises(ValueError, match="role"):
        CanLink(can_cfg, "plc")  # type: ignore[arg-type]


def test_bad_frames_on_the_bus_are_counted_and_dropped(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "pc") as pc, CanLink(can_cfg, "dsp") as dsp, can.Bus(
        interface="virtual", channel=can_cfg.channel
    ) as raw:
        arb, data = dsp.codec.encode(sensor(0))
        raw.send(can.Message(arbitration_id=arb, data=data[:6], is_extended_id=False))  # wrong length
        raw.send(can.Message(arbitration_id=arb, data=bytes([data[0] ^ 1]) + data[1:], is_extended_id=False))
        raw.send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))  # same number, 29-bit
        raw.send(can.Message(arbitration_id=0x7FF, data=data, is_extended_id=False))  # filtered out
        raw.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        raw.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))  # repeated
        assert [m.seq for m in pc.poll()] == [0]  # one poll: the foreign frames do not end it early
        s = pc.stats
        assert (s["bad_length"], s["crc"], s["replay"], s["decoded"]) == (1, 1, 1, 1)
        assert s["unknown_id"] == 2 and s["echo"] == 0  # the 29-bit and the foreign frame


def test_out_of_range_command_never_reaches_the_dsp(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "pc") as pc, CanLink(can_cfg, "dsp") as dsp, can.Bus(
        interface="virtual", channel=can_cfg.channel
    ) as raw:
        arb, data = pc.codec.encode(CommandFrame(0, 12.0, Valve.A), strict=False)
        raw.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        pc.send(CommandFrame(1, 3.0, Valve.A))
        assert dsp.poll() == [CommandFrame(1, 3.0, Valve.A, True)]
        assert dsp.stats["out_of_range"] == 1 and dsp.stats["lost"] == 0


def test_close_is_idempotent_and_a_closed_link_refuses(can_cfg: CanConfig) -> None:
    link = CanLink(can_cfg, "pc")
    link.close()
    link.close()
    assert link.closed
    with pytest.raises(RigError, match="closed"):
        link.send(CommandFrame(0, 1.0, Valve.A))
    with pytest.raises(RigError, match="closed"):
        link.poll()


def test_a_leaked_link_warns(can_cfg: CanConfig) -> None:
    link = CanLink(can_cfg, "pc")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del link
        gc.collect()
    assert any(issubclass(w.category, ResourceWarning) and "CanLink was not closed" in str(w.message) for w in caught)


def test_open_errors_are_rig_errors(tmp_path: Path) -> None:
    with pytest.raises(RigError, match="rig.can: cannot open"):
        CanLink(CanConfig(interface="no_such_interface"), "pc")
    with pytest.raises(RigError, match="rig.serial.url"):
        SerialLink(SerialConfig(url=str(tmp_path / "no-such-tty")), "pc")
    with pytest.raises(RigError, match="no link driver 'nope'"):
        driver_class("nope")


def test_open_link_from_rig_config(can_cfg: CanConfig) -> None:
    with open_link(RigConfig(backend="can", can=can_cfg), "pc") as pc, open_link(
        RigConfig(backend="can", can=can_cfg), "dsp"
    ) as dsp:
        assert isinstance(pc, CanLink) and pc.role == "pc" and dsp.role == "dsp"
        dsp.send(sensor(5))
        assert [m.seq for m in pc.poll()] == [5]
    with open_link(RigConfig(backend="serial"), "dsp") as ser:
        assert isinstance(ser, SerialLink)
        assert ser.codec.can.entries["SensorFrame"].arb_id == 0x100 + 0x20 + RigConfig().can.node_id  # rig.can's IDs


@pytest.mark.parametrize(("node", "mask_args"), [(0, []), (1, ["-m", "0x7F0"])])
def test_bus_log_decodes_with_stock_cantools(tmp_path: Path, node: int, mask_args: list[str]) -> None:
    log = tmp_path / "bus.log"
    cfg = CanConfig(channel=f"log-{uuid.uuid4().hex[:12]}", node_id=node)
    with CanLink(cfg, "pc") as pc, CanLink(CanConfig(channel=cfg.channel, node_id=node, log_file=str(log)), "dsp") as dsp:
        for k in range(5):
            dsp.send(sensor(k))
            pc.send(CommandFrame(k, 2.0, Valve.A))
        dsp.send(Heartbeat(node, DspState.SAFE, 1.0))
        assert len(pc.poll()) == 6
        assert len(dsp.poll()) == 5  # received (and recorded) by the logging side
    text = log.read_text()
    assert len(text.splitlines()) == 11
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", *mask_args, str(DBC)],
        input=text, capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    assert out.count("SensorFrame(") == 5 and out.count("CommandFrame(") == 5
    assert "Position: 0.1" in out and "Voltage: 2.0 V" in out and "State: SAFE" in out
    assert "Unknown" not in out


def test_serial_loop_returns_own_frames_as_wrong_direction() -> None:
    with SerialLink(SerialConfig(url="loop://"), "pc") as link:
        assert link.fileno() is None
        for k in range(3):
            link.send(CommandFrame(k, 1.0, Valve.B))
        assert link.poll() == []
        assert link.stats["wrong_direction"] == 3 and link.stats["frames"] == 3 and link.stats["tx"] == 3


def test_serial_link_over_a_pty() -> None:
    master, slave = os.openpty()
    try:
        with SerialLink(SerialConfig(url=os.ttyname(slave)), "pc", 0x100, 1) as pc:
            dsp = SerialCodec(0x100, 1, "dsp")
            os.write(master, dsp.encode(sensor(0)) + b"\x13\x37garbage" + dsp.encode(sensor(1)) + dsp.encode(sensor(3)))
            got = _poll_until(pc, 3)
            assert [m.seq for m in got] == [0, 1, 3]
            # seq 2 was never sent: the wire lost nothing (its counter has no gap); the rig counts the seq gap
            assert pc.stats["lost"] == 0 and pc.stats["garbage_bytes"] == 9
            assert pc.fileno() is not None
            pc.send(CommandFrame(7, 6.5, Valve.A))
            assert dsp.feed(os.read(master, 4096)) == [CommandFrame(7, 6.5, Valve.A, True)]
    finally:
        os.close(master)
        os.close(slave)


def test_serial_send_never_blocks_on_a_peer_that_does_not_read() -> None:
    master, slave = os.openpty()
    try:
        with SerialLink(SerialConfig(url=os.ttyname(slave)), "pc") as pc:
            for k in range(20_000):  # 300 kB: far more than a pty buffers
                pc.send(CommandFrame(k, 1.0, Valve.A))
            assert pc.stats["tx_errors"] > 0 and "not reading" in pc.last_error
            assert pc.stats["tx"] + pc.stats["tx_errors"] == 20_000
    finally:
        os.close(master)
        os.close(slave)


def _poll_until(link: SerialLink, n: int) -> list:
    got: list = []
    for _ in range(200):
        got += link.poll()
        if len(got) >= n:
            break
        time.sleep(0.005)
    return got


def test_crc_helper_is_what_the_link_puts_on_the_bus(can_cfg: CanConfig) -> None:
    with CanLink(can_cfg, "dsp") as dsp, can.Bus(interface="virtual", channel=can_cfg.channel) as raw:
        dsp.send(sensor(2))
        msg = raw.recv(timeout=1.0)
        assert msg is not None and msg.arbitration_id == 0x121 and msg.dlc == 32 and msg.is_fd
        assert int.from_bytes(msg.data[:4], "little") == crc32_e2e(0x121, bytes(msg.data))
        assert int.from_bytes(msg.data[20:24], "little") == 2  # Seq


UDP_PAIR = """
import can, json, socket, time
from hal.config import CanConfig
from hal.drivers.can_link import CanLink
from hal.messages import CommandFrame, SensorFrame, Valve
cfg = CanConfig(interface="udp_multicast", channel="{group}", node_id=1)
with CanLink(cfg, "pc", kernel_filter={kf}) as pc, CanLink(cfg, "dsp", kernel_filter={kf}) as dsp, \\
        can.Bus(interface="udp_multicast", channel="{group}", fd=True) as raw:
    seqs, cmds = [], []
    for k in range(200):
        dsp.send(SensorFrame(k, 0.1, 2e5, 3e5))
        pc.send(CommandFrame(k, 1.0, Valve.A))
        time.sleep(0.0005)
        seqs += [m.seq for m in pc.poll()]
        cmds += [m.seq for m in dsp.poll()]
    # foreign frames: a uint16, a uint8 and a fixint standard ID, and a 29-bit one
    for arb, ext in ((0x7FF, False), (0xF0, False), (0x10, False), (0x12345, True)):
        raw.send(can.Message(arbitration_id=arb, data=bytes(32), is_extended_id=ext, is_fd=True))
    # not python-can's layout, however short, or cut off inside it: let through, for the link to count
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for junk in (b"not msgpack", b"x", b"\\x8b\\xa9timestamp\\xcb"):
        udp.sendto(junk, ("{group}", 43113))
    for _ in range(100):
        time.sleep(0.002)
        seqs += [m.seq for m in pc.poll()]
        cmds += [m.seq for m in dsp.poll()]
    print(json.dumps({{"seqs": seqs, "cmds": cmds, "pc": pc.stats, "dsp": dsp.stats,
                      "filters": [pc.kernel_filter, dsp.kernel_filter]}}))
"""


@pytest.mark.parametrize("kernel_filter", [True, False])
def test_udp_multicast_pair_ignores_own_echoes(kernel_filter: bool) -> None:
    """On udp_multicast every bus hears its own frames and every other's: the kernel filter
    drops them before Python sees them; without it they are skipped, not counted as errors."""
    from hal.bench.netns import NetNs

    with NetNs() as ns:
        res = ns.run([sys.executable, "-c", UDP_PAIR.format(group=ns.group, kf=kernel_filter)], capture_output=True,
                     text=True, timeout=60, cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["filters"] == [kernel_filter, kernel_filter]
    assert out["seqs"] == list(range(200)) and out["cmds"] == list(range(200))
    echoes, foreign = (0, 0) if kernel_filter else (200, 4)
    for side in ("pc", "dsp"):
        assert out[side]["echo"] == echoes and out[side]["unknown_id"] == foreign, out[side]
        assert out[side]["malformed"] == 3 and out[side]["lost"] == 0  # the datagrams that are not python-can's


RIG_PREFETCH = """
import json, select, time
from hal.config import CanConfig
from hal.drivers.can_link import CanLink
from hal.messages import SensorFrame
from hal.rig import Rig
from pneuservo.config.loader import load
from pneuservo.cli.busargs import apply_bus_arguments
import argparse
cfg = apply_bus_arguments(load(), argparse.Namespace(interface="udp_multicast", channel="{group}", bitrate=None,
                                                     serial=None))
out = {{}}
for prefetch in (False, True):
    with Rig(CanLink(cfg.rig.can, "pc", cfg.rig.e2e), cfg.rig) as rig, CanLink(cfg.rig.can, "dsp", cfg.rig.e2e) as dsp:
        got = []
        for cycle in range(6):
            for seq in range(4 * cycle, 4 * cycle + 3):  # three frames a cycle, one lost on the way in cycle 2
                if seq != 9:
                    dsp.send(SensorFrame(seq, 1e-3 * seq, 2e5, 3e5))
            time.sleep(0.003)
            if prefetch:
                rig.prefetch()  # the frames that waited, taken before the "deadline"
                t_taken, seq_taken = rig.sample.t, rig.sample.seq
            last = 4 * cycle + 3
            dsp.send(SensorFrame(last, 1e-3 * last, 2e5, 3e5))  # with prefetch: arrives after it
            select.select([rig.link.fileno()], [], [], 1.0)
            time.sleep(0.002)
            s = rig.read()
            got.append([s.seq, round(s.x, 6), s.frames, s.fresh, s.lost] + ([seq_taken, s.t > t_taken] if prefetch else []))
        s = rig.read()  # nothing new
        got.append([s.seq, s.frames, s.fresh])
        out[str(prefetch)] = {{"got": got, "can_prefetch": rig.can_prefetch}}
print(json.dumps(out))
"""


def test_rig_prefetch_takes_the_waiting_frames_and_read_still_gives_the_newest() -> None:
    """Rig.prefetch (the loop's spin) takes what waited; read then takes any newer frame: the
    sample, the frame count and the losses are what read alone gives."""
    from hal.bench.netns import NetNs

    with NetNs() as ns:
        res = ns.run([sys.executable, "-c", RIG_PREFETCH.format(group=ns.group)], capture_output=True, text=True,
                     timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    plain, pre = out["False"], out["True"]
    assert plain["can_prefetch"] and pre["can_prefetch"]
    assert [g[:5] for g in pre["got"][:-1]] == plain["got"][:-1]  # the same readings as read alone
    # the prefetch took the newest that waited; read the one that came after it, later
    assert all(g[5] == 4 * cycle + 2 and g[6] for cycle, g in enumerate(pre["got"][:-1])), pre["got"]
    for cycle, g in enumerate(plain["got"][:-1]):
        assert g[0] == 4 * cycle + 3 and g[2] == (3 if cycle == 2 else 4) and g[3] and g[4] == (cycle == 2), g
    assert pre["got"][-1][1:] == plain["got"][-1][1:] == [0, False]


UDP_BOMB = """
import json, socket, time, tracemalloc
import msgpack
from hal.config import CanConfig
from hal.drivers.can_link import CanLink
from hal.messages import SensorFrame
cfg = CanConfig(interface="udp_multicast", channel="{group}", node_id=1)
with CanLink(cfg, "pc") as pc, CanLink(cfg, "dsp") as dsp:
    arb = min(pc._rx_ids)
    frame = {{"timestamp": 0.0, "arbitration_id": arb, "is_extended_id": False, "is_remote_frame": False,
             "is_error_frame": False, "channel": None, "dlc": 32, "data": bytes(32), "is_fd": True,
             "bitrate_switch": True, "error_state_indicator": False}}
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # python-can's layout with a wrong type in it: data as a length (Message would build that many
    # zero bytes), as text, as a list of ints; a map that is not one
    for bad in ({{**frame, "data": 64 << 20}}, {{**frame, "data": "x" * 32}}, {{**frame, "data": list(range(32))}},
                [1, 2, 3], {{**frame, "nonsense": 1}}):
        udp.sendto(msgpack.packb(bad, use_bin_type=True), ("{group}", 43113))
    dsp.send(SensorFrame(7, 0.1, 2e5, 3e5))
    time.sleep(0.1)
    tracemalloc.start()
    t0 = time.perf_counter()
    got = pc.poll()
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    print(json.dumps({{"seqs": [m.seq for m in got], "peak": peak, "ms": dt * 1e3, "stats": pc.stats}}))
"""


def test_a_datagram_of_the_wrong_shape_costs_no_memory_and_is_malformed() -> None:
    """A 200-byte datagram in python-can's layout whose data is a number once made the link
    build that many zero bytes (can.Message(data=n) is bytearray(n)): 64 MiB here, a stall of
    the loop and, under mlockall, locked memory. Every field of a wrong type is malformed."""
    from hal.bench.netns import NetNs

    with NetNs() as ns:
        res = ns.run([sys.executable, "-c", UDP_BOMB.format(group=ns.group)], capture_output=True, text=True,
                     timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["seqs"] == [7], out
    assert out["stats"]["malformed"] == 5 and out["stats"]["crc"] == 0, out["stats"]
    assert out["peak"] < 1 << 20, out  # bytes: nothing near the 64 MiB asked for


RIG_PREFETCH_FLOOD = """
import argparse, json, socket, time
from hal.drivers.can_link import CanLink
from hal.messages import SensorFrame
from hal.rig import PREFETCH_READS, Rig
from pneuservo.config.loader import load
from pneuservo.cli.busargs import apply_bus_arguments
cfg = apply_bus_arguments(load(), argparse.Namespace(interface="udp_multicast", channel="{group}", bitrate=None,
                                                     serial=None))
with Rig(CanLink(cfg.rig.can, "pc", cfg.rig.e2e), cfg.rig) as rig, CanLink(cfg.rig.can, "dsp", cfg.rig.e2e) as dsp:
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(200):  # a flood waiting: datagrams the link reads and counts as malformed
        udp.sendto(b"x" * 40, ("{group}", 43113))
    dsp.send(SensorFrame(0, 0.1, 2e5, 3e5))
    time.sleep(0.05)
    rig.prefetch()
    taken = rig.link.stats["malformed"]
    s = rig.read()
    print(json.dumps({{"prefetch": taken, "after_read": rig.link.stats["malformed"], "max_rx": rig.link.max_rx,
                      "reads": PREFETCH_READS}}))
"""


def test_one_prefetch_reads_a_few_units_so_a_flood_cannot_push_it_past_the_deadline() -> None:
    """The spin calls Rig.prefetch until 100 us before the deadline; one call under a flood
    read max_rx units (16: 120-390 us of Python under load), so the last call ran past the deadline and
    the read's 64 came on top. A call reads a few units; the read keeps its max_rx."""
    from hal.bench.netns import NetNs

    with NetNs() as ns:
        res = ns.run([sys.executable, "-c", RIG_PREFETCH_FLOOD.format(group=ns.group)], capture_output=True,
                     text=True, timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["prefetch"] == out["reads"] <= 8, out
    assert out["after_read"] == out["reads"] + out["max_rx"], out  # the read's own bound (rig.e2e.max_rx_frames)
