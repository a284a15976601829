"""A bench attacker: what someone who can reach the bus does to it, for the E2E tests and reports.

    python -m hal.bench.attack -i udp_multicast -c GROUP replay --record 0.5 --duration 1
    python -m hal.bench.attack -i udp_multicast -c GROUP forge --voltage 9.9 --duration 0.5 [--sniff]
    python -m hal.bench.attack -i udp_multicast -c GROUP malformed --count 100
    python -m hal.bench.attack -i udp_multicast -c GROUP flood --rate 38000 --duration 2

- replay: records every protocol frame for ``--record`` s, then sends the recording again,
  in a loop at its own pace, for ``--duration`` s (a capture ``--record`` s old and older);
- forge: once the PC is heard, sends CommandFrames (``--voltage``, valve A) built by a codec
  of its own, so with a valid CRC but its own counter; ``--sniff`` takes the PC's current counter from the bus and
  sends the next one, as an observer who knows the protocol would (no key: no valid MAC);
- malformed: 12-byte frames on the sensor and command IDs, datagrams that are not msgpack
  (udp_multicast only) and random 32-byte frames, ``--count`` of each;
- flood: random 32-byte frames on the protocol's IDs at ``--rate`` per second.

Prints one JSON object: what was sent, by kind. Raw python-can, no hal.link: it is not a
well-behaved node. On udp_multicast, use it only inside the bench's network namespace.
"""

from __future__ import annotations

import argparse
import json
import random
import socket
import time

import can

from hal.messages import CommandFrame, Valve
from hal.protocol.can_codec import FRAME_LENGTH, CanCodec

UDP_PORT = 43113  # python-can's udp_multicast default port


def _send(bus: can.BusABC, arb: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False, is_fd=len(data) > 8,
                         bitrate_switch=len(data) > 8))


def _paced(duration: float, rate: float):
    """Yield the index of each send, ``rate`` per second for ``duration`` s (spinning between)."""
    t0 = time.perf_counter()
    k = 0
    while (now := time.perf_counter() - t0) < duration:
        if now >= k / rate:
            yield k
            k += 1


def replay(bus: can.BusABC, codec: CanCodec, record: float, duration: float) -> dict:
    ids = {e.arb_id for e in codec.entries.values()}
    frames: list[tuple[float, int, bytes]] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < record:
        msg = bus.recv(0.01)
        if msg is not None and msg.arbitration_id in ids:
            frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
    if not frames:
        return {"recorded": 0, "sent": 0}
    span = max(frames[-1][0] - frames[0][0], 1e-3)
    sent = 0
    for k in _paced(duration, len(frames) / span):
        _, arb, data = frames[k % len(frames)]
        _send(bus, arb, data)
        sent += 1
    return {"recorded": len(frames), "sent": sent}


def forge(bus: can.BusABC, codec: CanCodec, voltage: float, duration: float, sniff: bool) -> dict:
    pc_ids = {e.arb_id for e in codec.entries.values() if e.sender == "pc"}
    sent = sniffed = 0
    own: set[int] = set()
    for k in _paced(duration, 1000.0):
        if sniff:  # the PC's newest counter, from any of its frames on the bus (ours come back too)
            for _ in range(64):  # bounded: a backlog must not eat the sending time
                if (msg := bus.recv(0)) is None:
                    break
                if msg.arbitration_id in pc_ids and len(msg.data) == FRAME_LENGTH:
                    c = int.from_bytes(msg.data[4:8], "little")
                    if c not in own:  # the PC's, not our own frame heard back
                        codec.tx_counter = c
                        sniffed += 1
        _send(bus, *codec.encode(CommandFrame(k, voltage, Valve.A)))
        own.add(codec.tx_counter)
        sent += 1
    return {"sent": sent, "sniffed": sniffed}


def malformed(bus: can.BusABC, codec: CanCodec, channel: str, count: int) -> dict:
    rng = random.Random(11)
    ids = [codec.entries[n].arb_id for n in ("SensorFrame", "CommandFrame")]
    out = {"short": 0, "not_msgpack": 0, "random": 0}
    udp = None
    if bus.__class__.__name__ == "UdpMulticastBus":
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    for k in range(count):
        _send(bus, ids[k % 2], rng.randbytes(12))
        out["short"] += 1
        if udp is not None:
            udp.sendto(rng.randbytes(rng.randrange(1, 64)), (channel, UDP_PORT))
            out["not_msgpack"] += 1
        _send(bus, ids[k % 2], rng.randbytes(FRAME_LENGTH))
        out["random"] += 1
        time.sleep(0.0005)
    if udp is not None:
        udp.close()
    return out


def flood(bus: can.BusABC, codec: CanCodec, rate: float, duration: float) -> dict:
    rng = random.Random(13)
    ids = sorted(e.arb_id for e in codec.entries.values())
    payload = [rng.randbytes(FRAME_LENGTH) for _ in range(256)]
    sent = 0
    t0 = time.perf_counter()
    for k in _paced(duration, rate):
        _send(bus, ids[k % len(ids)], payload[k % 256])
        sent += 1
    return {"sent": sent, "rate": round(sent / (time.perf_counter() - t0), 1)}


def wait_for(bus: can.BusABC, codec: CanCodec, sender: str = "dsp", timeout: float = 20.0) -> bool:
    """Wait until ``sender`` is on the bus (one of its frames heard): attacks need a victim."""
    dsp_ids = {e.arb_id for e in codec.entries.values() if e.sender == sender}
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id in dsp_ids:
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hal.bench.attack", description=__doc__.split("\n")[0])
    p.add_argument("-i", "--interface", default="udp_multicast")
    p.add_argument("-c", "--channel", required=True)
    p.add_argument("--base-id", type=lambda s: int(s, 0), default=0x100)
    p.add_argument("--node-id", type=int, default=0)
    sub = p.add_subparsers(dest="attack", required=True)
    r = sub.add_parser("replay")
    r.add_argument("--record", type=float, default=0.5)
    r.add_argument("--duration", type=float, default=1.0)
    f = sub.add_parser("forge")
    f.add_argument("--voltage", type=float, default=9.9)
    f.add_argument("--duration", type=float, default=0.5)
    f.add_argument("--sniff", action="store_true")
    m = sub.add_parser("malformed")
    m.add_argument("--count", type=int, default=100)
    fl = sub.add_parser("flood")
    fl.add_argument("--rate", type=float, default=38000.0)
    fl.add_argument("--duration", type=float, default=2.0)
    args = p.parse_args(argv)
    codec = CanCodec(args.base_id, args.node_id, "pc")
    with can.Bus(interface=args.interface, channel=args.channel, fd=True) as bus:
        for sender in ("dsp", "pc") if args.attack == "forge" else ("dsp",):  # forge: into a live PC stream
            if not wait_for(bus, codec, sender):
                print(json.dumps({"attack": args.attack, "error": f"no {sender} frame heard"}), flush=True)
                return 1
        if args.attack == "replay":
            rep = replay(bus, codec, args.record, args.duration)
        elif args.attack == "forge":
            rep = forge(bus, codec, args.voltage, args.duration, args.sniff)
        elif args.attack == "malformed":
            rep = malformed(bus, codec, args.channel, args.count)
        else:
            rep = flood(bus, codec, args.rate, args.duration)
    print(json.dumps({"attack": args.attack, **rep}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
