"""The HAL's cost per control cycle: codecs and bus calls, median and p99 in microseconds.

A benchmark, not a test: it measures this machine (a shared one gives noisy p99s).

    python benchmarks/hal_cost.py               # codecs, serial framing, virtual bus, udp_multicast
    python benchmarks/hal_cost.py --no-udp      # skip udp_multicast (it needs a network namespace)

udp_multicast runs in a private network namespace (hal.bench.netns.NetNs, needs root or user
namespaces): the script re-runs itself inside it with ``--udp-only``. Results are printed
as a table and written to benchmarks/hal_cost.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rt_env import finish, provenance  # noqa: E402

from hal.config import CanConfig
from hal.drivers.can_link import CanLink
from hal.messages import CommandFrame, SensorFrame, Status, Valve
from hal.protocol.can_codec import CanCodec, load_db
from hal.protocol.serial_codec import SerialCodec

OUT = Path(__file__).with_name("hal_cost.json")
Row = dict[str, float | int | str]


def timed(name: str, n: int, call: Callable[[int], object], setup: Callable[[int], object] | None = None) -> Row:
    """Time ``call(i)`` alone, once per i; ``setup(i)`` runs before it, untimed."""
    clock = time.perf_counter_ns
    samples = []
    for i in range(n):
        if setup is not None:
            setup(i)
        t0 = clock()
        call(i)
        samples.append(clock() - t0)
    samples.sort()
    return {"name": name, "n": n, "median_us": statistics.median(samples) / 1e3,
            "p99_us": samples[int(0.99 * (n - 1))] / 1e3}  # fmt: skip


def codec_rows(n: int) -> list[Row]:
    pc, dsp = CanCodec(0x100, 1, "pc"), CanCodec(0x100, 1, "dsp")
    frames = [dsp.encode(SensorFrame(k, 0.1 + 1e-6 * k, 2e5 + k, 3e5, Status.NONE)) for k in range(n)]
    cmds = [CommandFrame(k, 5.0 + 1e-4 * (k % 1000), Valve.A) for k in range(n)]
    db = load_db()
    sensor_db, cmd_db = db.get_message_by_name("SensorFrame"), db.get_message_by_name("CommandFrame")
    cmd_sig = {"CRC": 0, "Counter": 1, "Timestamp": 0.5, "MAC": 0, "Valve": 1, "Enable": 1, "Voltage": 5.0, "Seq": 7}
    s_pc, s_dsp = SerialCodec(0x100, 1, "pc"), SerialCodec(0x100, 1, "dsp")
    wires = [s_dsp.encode(SensorFrame(k, 0.1, 2e5, 3e5)) for k in range(n)]
    layout, to_values, _ = pc.entries["CommandFrame"].layouts[None]
    cmd_values = [to_values(c) for c in cmds]
    rows = [
        timed("decode SensorFrame (CanCodec, E2E checked)", n, lambda i: pc.decode(*frames[i])),
        timed("encode CommandFrame (CanCodec, counter+CRC)", n, lambda i: pc.encode(cmds[i])),
        timed("  pack CommandFrame's signals (Layout.pack)", n, lambda i: layout.pack(cmd_values[i])),
        timed("  ref: the same field by field (Layout.pack_fields)", n, lambda i: layout.pack_fields(cmd_values[i])),
        timed("  ref: cantools decode SensorFrame (no E2E)", n, lambda i: sensor_db.decode(frames[i][1], False)),
        timed("  ref: cantools encode CommandFrame (no E2E)", n, lambda i: cmd_db.encode(cmd_sig)),
        timed("serial: feed one SensorFrame (COBS+CRC16+CAN)", n, lambda i: s_pc.feed(wires[i])),
        timed("serial: encode CommandFrame", n, lambda i: s_pc.encode(cmds[i])),
    ]
    assert pc.stats["decoded"] == n and s_pc.stats["decoded"] == n, "benchmark decoded less than it sent"
    return rows


def bus_rows(interface: str, channel: str, n: int, kernel_filter: bool = True) -> list[Row]:
    cfg = CanConfig(interface=interface, channel=channel, node_id=1)
    with CanLink(cfg, "pc", kernel_filter=kernel_filter) as pc, CanLink(cfg, "dsp", kernel_filter=kernel_filter) as dsp:
        if interface == "udp_multicast":
            interface += " (kernel filter)" if pc.kernel_filter else " (no kernel filter)"
        cmds = [CommandFrame(k, 5.0, Valve.A) for k in range(n)]
        sensors = [SensorFrame(k, 0.1, 2e5, 3e5) for k in range(n)]
        rows = [timed(f"{interface}: send CommandFrame", n, lambda i: pc.send(cmds[i]))]
        drain(dsp)
        drain(pc)  # udp_multicast without the kernel filter: the PC hears its own commands back
        rows.append(timed(f"{interface}: poll, nothing waiting", n, lambda i: pc.poll()))

        def wait_arrival(i: int) -> None:
            dsp.send(sensors[i])
            wait_readable(pc)

        got: list = []
        rows.append(timed(f"{interface}: poll, one SensorFrame waiting", n, lambda i: got.extend(pc.poll()),
                          setup=wait_arrival))  # fmt: skip

        def cycle_arrival(i: int) -> None:  # what a control cycle finds: the sensor frame and its own command
            dsp.send(sensors[i])
            pc.send(cmds[i])
            wait_readable(pc)

        rows.append(timed(f"{interface}: poll after own command sent, one SensorFrame waiting", n,
                          lambda i: pc.poll(), setup=cycle_arrival))  # fmt: skip
        drain(dsp)
        lat: list = []
        rows.append(timed(f"{interface}: send -> poll returns it (latency)", n,
                          lambda i: (dsp.send(sensors[i]), spin(pc, lat))))  # fmt: skip
        lost = n - len(got)
        if lost:
            print(f"warning: {interface}: {lost} of {n} frames did not arrive in time", file=sys.stderr)
    return rows


def recv_rows(channel: str, n: int) -> list[Row]:
    """The A/B of one udp_multicast datagram's receive, alternating call by call: python-can's
    ``bus.recv(0)`` (select, recvmsg with its timestamp, unpack, the receive wrapper) against
    the link's own read of the bus's socket with python-can's ``unpack_message`` (CanLink)."""
    cfg = CanConfig(interface="udp_multicast", channel=channel, node_id=1)
    with CanLink(cfg, "pc") as pc, CanLink(cfg, "dsp") as dsp:
        drain(pc)
        frame = SensorFrame(0, 0.1, 2e5, 3e5)
        ways = {"python-can bus.recv(0)": lambda i: pc._bus.recv(0),
                "CanLink: socket recv + python-can unpack_message": lambda i: pc._recv_raw()}
        rows = {name: [] for name in ways}
        clock = time.perf_counter_ns
        for i in range(n):
            name = list(ways)[i % 2]
            dsp.send(frame)
            wait_readable(pc)
            t0 = clock()
            got = ways[name](i)
            rows[name].append(clock() - t0)
            if got is None:
                print(f"warning: {name}: nothing received", file=sys.stderr)
    return [{"name": f"udp_multicast: receive one datagram, {name}", "n": len(v),
             "median_us": statistics.median(v) / 1e3, "p99_us": sorted(v)[int(0.99 * (len(v) - 1))] / 1e3}
            for name, v in rows.items()]


def merge(a: Row, b: Row) -> Row:
    """Two halves of one measurement (interleaved with the other side of an A/B): their medians'
    mean and the worse p99."""
    return {"name": a["name"], "n": a["n"] + b["n"], "median_us": (a["median_us"] + b["median_us"]) / 2,
            "p99_us": max(a["p99_us"], b["p99_us"])}


def drain(link: CanLink) -> None:
    """Until nothing has arrived for 50 ms."""
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 0.05:
        before = link.stats
        if link.poll(256) or link.stats != before:
            quiet_since = time.monotonic()


def wait_readable(link: CanLink) -> None:
    """Until a frame is there to poll (virtual: at once; udp: after the kernel delivered it)."""
    fd = link.fileno()
    if fd is not None:
        import select

        select.select([fd], [], [], 1.0)


def spin(link: CanLink, out: list) -> None:
    deadline = time.perf_counter() + 1.0
    while time.perf_counter() < deadline:
        msgs = link.poll()
        if msgs:
            out.extend(msgs)
            return


def udp_in_netns(n: int) -> list[Row]:
    from hal.bench.netns import GROUP, NetNs

    with NetNs() as ns:
        res = ns.run([sys.executable, __file__, "--udp-only", "-n", str(n), "--group", GROUP],
                     capture_output=True, text=True, timeout=600)  # fmt: skip
    if res.returncode != 0:
        raise RuntimeError(f"udp_multicast benchmark failed: {res.stderr.strip()}")
    return json.loads(res.stdout)


def table(rows: list[Row]) -> str:
    w = max(len(str(r["name"])) for r in rows)
    lines = [f"{'':{w}}  {'median us':>10}  {'p99 us':>8}"]
    lines += [f"{r['name']:{w}}  {r['median_us']:10.2f}  {r['p99_us']:8.2f}" for r in rows]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=20_000, help="calls per measurement")
    ap.add_argument("--no-udp", action="store_true", help="skip udp_multicast")
    ap.add_argument("--udp-only", action="store_true", help=argparse.SUPPRESS)  # inside the namespace
    ap.add_argument("--group", default="239.74.163.2", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    meta = provenance("benchmarks/hal_cost.py", sys.argv[1:])
    if args.udp_only:  # the A/B of the kernel filter, interleaved twice (same machine state)
        rows = [bus_rows("udp_multicast", args.group, args.n // 2, kf) for kf in (False, True, False, True)]
        print(json.dumps([merge(a, b) for a, b in zip(rows[0] + rows[1], rows[2] + rows[3])]
                         + recv_rows(args.group, args.n)))
        return 0
    rows = codec_rows(args.n) + bus_rows("virtual", f"bench-{uuid.uuid4().hex[:8]}", args.n)
    if not args.no_udp:
        rows += udp_in_netns(args.n)
    print(table(rows))
    res = {**finish(meta), "n": args.n, "note": "per call, perf_counter_ns; shared machine, p99 is noisy",
           "rows": rows}
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
