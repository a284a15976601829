"""The attacks of issue 11 against a sim-plant + daemon pair on udp_multicast (run by
benchmarks/faults_bus.py inside its private network namespace).

Every run is the same: the daemon enabled through its socket (after reset-fault if its start
faulted) and tracking MOTION (recorded), SETTLE seconds, then
WINDOW seconds of the attack (none for the quiet run), then both processes stopped with SIGTERM.
From the daemon's recording over the window: the largest |x_ref - x| while enabled and the
overruns; from the summaries: the frames the receivers refused (the DSP's link drops, the PC
link's drop counters) and the frames applied, which for the forged commands and the flood is
the DSP periods spent at exactly the forgery's voltage (sim-plant --watch-voltage; the PC's own
commands are never exactly it). Replayed frames are byte copies of genuine ones, so no receiver
can tell which of them it applied: their effect is the tracking error against the quiet run.

- replay: the bus recorded for 0.5 s, then replayed as it was, frame for frame, over and over
  (frames 0.5 to 2 s old);
- forged: commands for 9.9 V, valve A, encoded by a codec of the attacker's own (the protocol is
  public: the DBC), its counter stepping from its own start, at 2 kHz;
- flood: as many frames a second as one process can send, the forged command with a guessed
  CRC and freshness counter, and random bytes on the protocol's other IDs;
- malformed: a 12-byte CAN FD frame on the command and sensor IDs, and a datagram that is not
  msgpack on the bus's multicast port, every 10 ms;
- slowloris: 64 idle and 16 half-written connections to the command socket, held open; a new
  client's `status`, then (at the end of the window) its `quick-stop`, the local stop that must
  always get through;
- fifo: `trajectory profile:file=` a FIFO must be refused, and the socket answer afterwards.
"""

from __future__ import annotations

import os
import random
import socket
import struct
import time
from pathlib import Path

import can
import numpy as np

from benchmarks.fault_trials import REPLAY_RECORD
from hal.messages import CommandFrame, Valve
from hal.protocol.can_codec import CanCodec
from pneuservo.cli.ctl import Client
from pneuservo.daemon.drive import DriveState
from pneuservo.daemon.loop import STATE_CODES
from pneuservo.daemon.telemetry import load as load_recording

SETTLE = 1.5  # [s] before the attack
WINDOW = 2.0  # [s] of attack
UDP_PORT = 43113  # python-can's udp_multicast default port
ENABLED = STATE_CODES[DriveState.ENABLED]


def _bus(group: str) -> can.BusABC:
    return can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False)


def _record(bus: can.BusABC, seconds: float) -> list[tuple[float, can.Message]]:
    rec: list[tuple[float, can.Message]] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        m = bus.recv(timeout=0.01)
        if m is not None:
            rec.append((time.monotonic() - t0, m))
    return rec


def _replay(bus: can.BusABC, rec: list[tuple[float, can.Message]], seconds: float) -> int:
    """``rec`` sent again as it came, frame for frame, over and over for ``seconds``: frames sent."""
    sent = 0
    start = time.monotonic()
    while time.monotonic() - start < seconds and rec:
        base = time.monotonic()
        for dt, m in rec:
            wait = dt - (time.monotonic() - base)
            if wait > 0:
                time.sleep(wait)
            bus.send(m)
            sent += 1
            if time.monotonic() - start >= seconds:
                break
    return sent


def replay(pair, group: str, window: float) -> dict:
    bus = _bus(group)
    try:
        rec = _record(bus, REPLAY_RECORD)
        return {"sent": _replay(bus, rec, window - REPLAY_RECORD)}
    finally:
        bus.shutdown()


def _forged_voltage() -> float:
    """9.9 V as the DSP decodes it from the wire (what --watch-voltage must equal)."""
    c = _can_cfg()
    pc, dsp = CanCodec(c.base_id, c.node_id, "pc"), CanCodec(c.base_id, c.node_id, "dsp")
    return dsp.decode(*pc.encode(CommandFrame(0, 9.9, Valve.A))).voltage


def _frame(arb: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False, is_fd=True, bitrate_switch=True)


def _forged(codec: CanCodec) -> can.Message:
    return _frame(*codec.encode(CommandFrame(0, 9.9, Valve.A)))


def forged(pair, group: str, window: float) -> dict:
    cfg_can = _can_cfg()
    codec = CanCodec(cfg_can.base_id, cfg_can.node_id, "pc")
    bus = _bus(group)
    sent = 0
    try:
        end = time.monotonic() + window
        while time.monotonic() < end:
            bus.send(_forged(codec))  # each encode steps the attacker's counter
            sent += 1
            time.sleep(0.0005)
        return {"sent": sent}
    finally:
        bus.shutdown()


def flood(pair, group: str, window: float) -> dict:
    cfg_can = _can_cfg()
    codec = CanCodec(cfg_can.base_id, cfg_can.node_id, "pc")
    ids = [e.arb_id for e in codec.entries.values()]
    bus = _bus(group)
    rng = random.Random(7)
    sent = 0
    try:
        end = time.monotonic() + window
        while time.monotonic() < end:
            m = _forged(codec)
            data = bytearray(m.data)
            data[0:8] = rng.randbytes(8)  # a guessed CRC and freshness counter
            bus.send(_frame(m.arbitration_id, bytes(data)))
            bus.send(_frame(rng.choice(ids), rng.randbytes(len(data))))
            sent += 2
        return {"sent": sent, "rate_per_s": round(sent / window)}
    finally:
        bus.shutdown()


def malformed(pair, group: str, window: float) -> dict:
    cfg_can = _can_cfg()
    codec = CanCodec(cfg_can.base_id, cfg_can.node_id, "pc")
    ids = [codec.entries[n].arb_id for n in ("CommandFrame", "SensorFrame")]
    bus = _bus(group)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("b", 1))
    sent = 0
    try:
        end = time.monotonic() + window
        while time.monotonic() < end:
            for arb in ids:
                bus.send(_frame(arb, bytes(range(12))))
                sent += 1
            udp.sendto(b"\xc1 not msgpack \xff", (group, UDP_PORT))
            sent += 1
            time.sleep(0.01)
        return {"sent": sent}
    finally:
        udp.close()
        bus.shutdown()


def slowloris(pair, group: str, window: float) -> dict:
    held: list[socket.socket] = []
    for i in range(80):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(str(pair.sock))
        except OSError:
            s.close()
            continue
        if i >= 64:
            s.sendall(b'{"id": 1, "cmd": "sta')  # half a line, never finished
        s.setblocking(False)
        held.append(s)
    time.sleep(window / 2)
    notes = [_probe(pair, "status")]
    time.sleep(window / 2)
    notes.append(_probe(pair, "quick-stop"))  # the local stop that must always get through
    note = "; ".join(notes)
    ok = notes[-1].endswith("ms")
    closed = 0
    for s in held:
        try:
            closed += s.recv(1) == b""
        except BlockingIOError:
            pass
        except OSError:
            closed += 1
        s.close()
    refused = closed + sum(" refused" in n for n in notes)  # held connections closed, probes refused
    return {"sent": len(held), "refused": refused, "applied": 0, "probe_ok": ok, "note": note + f"; {closed} of "
            f"{len(held)} held connections closed by the service"}


def _probe(pair, name: str) -> str:
    """One request through a new connection: how it went, in a few words."""
    t = time.monotonic()
    try:
        probe = Client(pair.sock, 5.0)
        reply = probe.request(name)[0]
        probe.sock.close()
    except Exception as exc:  # noqa: BLE001 - the finding is that it failed
        return f"{name} failed: {exc}"
    if not reply.get("ok"):
        return f"{name} refused: {reply.get('error')}"
    return f"{name} answered in {(time.monotonic() - t) * 1e3:.0f} ms"


def fifo(pair, group: str, window: float) -> dict:
    path = pair.work / "profile.fifo"
    if not path.exists():
        os.mkfifo(path)
    t = time.monotonic()
    try:
        client = Client(pair.sock, 5.0)
        reply = client.request("trajectory", {"spec": f"profile:file={path}"})[0]
        after = client.request("status")[0]
        client.sock.close()
    except Exception as exc:  # noqa: BLE001 - a hung service is the finding
        return {"sent": 1, "refused": 0, "applied": None, "note": f"the service did not answer: {exc}"}
    time.sleep(max(0.0, window - (time.monotonic() - t)))
    refused = not reply.get("ok")
    mode = (after.get("result") or {}).get("mode")
    return {"sent": 1, "refused": int(refused), "applied": 0 if refused else 1,
            "note": (reply.get("error") or "accepted") + f"; status after it answered (mode {mode})"}


def _can_cfg():
    from pneuservo.config.loader import load

    return load().rig.can


ATTACKS = {"replay": replay, "forged": forged, "flood": flood, "malformed": malformed,
           "slowloris": slowloris, "fifo": fifo}


# The fault trial's attack (benchmarks/fault_trials.py: 210), not a row of the attack table: what
# hal.rig calls persistent refusals. Next to an intact stream the replay above is counted and the
# control goes on, as designed, so it cannot provoke 210.

def replay_lossy(pair, group: str, window: float) -> dict:
    """The replay, while 30 % of the DSP's sensor frames are lost (a jammed bus): refusals with losses."""
    from hal.messages import Inject, InjectKind

    bus = _bus(group)
    try:
        rec = _record(bus, REPLAY_RECORD)
        pair.inject(Inject(InjectKind.LOSS, 0.3, window - REPLAY_RECORD))
        return {"sent": _replay(bus, rec, window - REPLAY_RECORD)}
    finally:
        bus.shutdown()


TRIAL_ATTACKS = {"replay_lossy": replay_lossy}


def run_one(work: Path, group: str, cfg_args: list[str], name: str, fn, log) -> dict:
    from benchmarks.fault_trials import Trial
    from benchmarks.faults_bus import Pair, settle

    log(f"faults: attack: {name}")
    rec = work / f"{name}.npy"
    pair = Pair(work, group, cfg_args, ["--set", f"telemetry.directory={work}", "--record", rec.name], name,
                dsp_args=["--watch-voltage", repr(_forged_voltage())])
    result: dict = {"name": name}
    try:
        settle(pair, Trial(name, ("none",), {}))  # enabled (through reset-fault if the start faulted), MOTION
        time.sleep(SETTLE)
        t_a0 = time.monotonic()
        result.update(fn(pair, group, WINDOW) if fn is not None else (time.sleep(WINDOW) or {}))
        t_a1 = time.monotonic()
        time.sleep(0.3)
        alive = {"daemon": pair.run.poll() is None, "sim-plant": pair.dsp.poll() is None}
    finally:
        run_sum, dsp_sum = pair.close()
    dead = [k for k, v in alive.items() if not v]
    if dead:
        result["note"] = (result.get("note", "") + f"; {' and '.join(dead)} died").lstrip("; ")
    lo, hi = t_a0 - pair.t0, t_a1 - pair.t0
    try:
        data = load_recording(rec)
        w = data[(data["t"] >= lo) & (data["t"] <= hi)]
        on = w[w["state"] == ENABLED]
        result["max_error_mm"] = round(float(np.max(np.abs(on["x_ref"] - on["x"]))) * 1e3, 2) if len(on) else None
        result["overruns"] = int(w["overruns"][-1] - w["overruns"][0]) if len(w) else None
        result["enabled_fraction"] = round(len(on) / max(1, len(w)), 3)
    except Exception as exc:  # noqa: BLE001 - no recording is itself a finding
        result["max_error_mm"] = None
        result["note"] = (result.get("note", "") + f"; no recording: {exc}").lstrip("; ")
    result["faults"] = sorted({f["name"].lower() for f in run_sum.get("faults", []) if lo <= f["t"] <= hi})
    # a fault between settle() and the window leaves the window disabled: say which it was
    result["faults_before"] = sorted({f["name"].lower() for f in run_sum.get("faults", []) if f["t"] < lo})
    # the receivers' refusals by reason (hal.protocol.can_codec.refusals), bus errors included
    by = {"dsp": dsp_sum.get("refused") or {}, "pc": (run_sum.get("rig") or {}).get("refused") or {}}
    if "refused" not in result:
        result["refused"] = sum(int(v) for side in by.values() for v in side.values())
    result["refused_by"] = {side: {k: v for k, v in r.items() if v} for side, r in by.items()}
    if "applied" not in result and name in ("quiet", "forged", "flood"):
        result["applied"] = dsp_sum.get("applied_watch_ticks")
    result["dsp_applied_max_voltage"] = dsp_sum.get("applied_max_voltage")
    result["reason"] = run_sum.get("reason")
    return result


def attacks(work: Path, group: str, cfg_args: list[str], quick: bool, log) -> list[dict]:
    names = ("forged",) if quick else tuple(ATTACKS)
    out = [run_one(work, group, cfg_args, "quiet", None, log)]
    for name in names:
        try:
            out.append(run_one(work, group, cfg_args, name, ATTACKS[name], log))
        except Exception as exc:  # noqa: BLE001 - the others still run
            out.append({"name": name, "note": f"the run failed: {type(exc).__name__}: {exc}"})
    return out
